"""Task files: one source of truth for geometry, mass, friction, start and goal.

Both the torch model (:meth:`Task.model`) and the MuJoCo scene (``torchcontact.sim.scene``) are
built from a :class:`Task`. Object poses are those of the centre of mass: polygon vertices are
re-centred at their centroid when loaded.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .config import ConfigError, from_dict, load_yaml
from .dynamics import LimitSurface, PlanarPushing, Pusher
from .sdf import SDF, Box2D, Circle, Ellipse, NativeSDF, Polygon, Tee

MAX_CONTROL_STEPS = 100_000  # control steps a trial may take (time_limit / dt)
MAX_SUBSTEPS = 200  # model sub-steps per control step (max_speed dt / pusher radius)
MAX_LENGTH = 10.0  # m: the largest length a shape may have


def _native(sdf: SDF) -> SDF:
    """``NativeSDF(sdf)``: the same function, faster on a CPU; CUDA tensors and
    points that need a graph still take ``sdf``'s own path. Without a C compiler, ``sdf`` with a warning."""
    try:
        return NativeSDF(sdf)
    except (RuntimeError, OSError) as e:  # no compiler, or nowhere to put its output
        warnings.warn(f"NativeSDF unavailable ({e}); planning with the torch query instead", RuntimeWarning, stacklevel=3)
        return sdf


SHAPES = ("box", "circle", "ellipse", "polygon", "tee", "mesh")
ROBOTS = ("pusher", "cube_pusher", "xarm6")


@dataclass
class ShapeSpec:
    """A planar footprint. ``box``: ``size`` (full sides, m); ``circle``: ``radius``; ``ellipse``:
    ``radii`` (semi-axes); ``polygon``: ``vertices`` (counter-clockwise, m, may be non-convex);
    ``tee``: ``scale`` (m per Push-T pixel, default 0.001); ``mesh``: ``path`` to a mesh file whose
    footprint at the table is the outline, with ``sdf``: ``exact`` (the footprint polygon), ``grid``
    (a cached grid of it) or ``neural`` (a trained ``checkpoint``, see ``torchcontact train-sdf``); grid and
    neural SDFs answer through their generated C kernel (:class:`~torchcontact.sdf.NativeSDF`) where a C
    compiler is available."""

    shape: str
    size: Optional[list[float]] = None
    radius: Optional[float] = None
    radii: Optional[list[float]] = None
    vertices: Optional[list[list[float]]] = None
    scale: Optional[float] = None
    path: Optional[str] = None
    sdf_kind: Optional[str] = None  # YAML key 'sdf' (see Task loading): exact | grid | neural
    checkpoint: Optional[str] = None
    height: float = 0.05

    def __post_init__(self):
        if self.shape not in SHAPES:
            raise ValueError(f"shape must be one of {SHAPES}, got {self.shape!r}")
        need = {"box": "size", "circle": "radius", "ellipse": "radii", "polygon": "vertices", "mesh": "path"}
        key = need.get(self.shape)
        if key and getattr(self, key) is None:
            raise ValueError(f"shape '{self.shape}' needs the field '{key}'")
        uses = {"box": {"size"}, "circle": {"radius"}, "ellipse": {"radii"}, "polygon": {"vertices"}, "tee": {"scale"},
                "mesh": {"path", "sdf_kind", "checkpoint"}}[self.shape]
        for other in ("size", "radius", "radii", "vertices", "scale", "path", "sdf_kind", "checkpoint"):
            if other not in uses and getattr(self, other) is not None:
                name = "sdf" if other == "sdf_kind" else other
                raise ValueError(f"shape '{self.shape}' does not use the field '{name}' (it uses "
                                 f"{', '.join(sorted('sdf' if u == 'sdf_kind' else u for u in uses))}): remove it")
        if self.shape == "mesh":
            if self.sdf_kind not in (None, "exact", "grid", "neural"):
                raise ValueError(f"sdf must be one of exact, grid, neural, got {self.sdf_kind!r}")
            if self.sdf_kind == "neural" and not self.checkpoint:
                raise ValueError("sdf 'neural' needs the field 'checkpoint' (a file from torchcontact train-sdf)")
            if not Path(self.path).is_file():
                raise ValueError(f"path {self.path!r} does not exist")
        if not 1e-3 <= self.height <= MAX_LENGTH:  # thinner, MuJoCo's inertia check (A + B >= C) fails
            raise ValueError(f"height must be in [0.001, {MAX_LENGTH}] m, got {self.height}")
        for key in ("size", "radius", "radii", "vertices"):
            flat = np.asarray(getattr(self, key) if getattr(self, key) is not None else [], dtype=object).ravel()
            if any(isinstance(x, (int, float)) and not abs(x) <= MAX_LENGTH for x in flat):
                raise ValueError(f"{key} must be finite and at most {MAX_LENGTH} m, got {getattr(self, key)!r}")
        if self.shape == "tee" and self.scale is not None and not 1e-5 <= self.scale <= 0.01:
            raise ValueError(f"scale must be in [1e-5, 0.01] m per Push-T pixel (the block 2 mm to 2 m across), "
                             f"got {self.scale!r}")
        self.sdf()  # validates sizes, radii and vertices with the shape's own messages

    def polygon(self) -> Optional[np.ndarray]:
        """Vertices ``(V, 2)`` about the centroid for polygonal shapes, else None."""
        if self.shape == "box":
            a, b = self.size[0] / 2, self.size[1] / 2
            return np.array([[-a, -b], [a, -b], [a, b], [-a, b]])
        if self.shape == "tee":
            return self.sdf().vertices.numpy()  # the Tee's own outline, about its centroid
        if self.shape == "polygon":
            v = np.asarray(self.vertices, dtype=np.float64)
            Polygon(v)  # shape, finiteness, self-intersection and area checked before the centroid divides by it
            return v - polygon_centroid(v)
        if self.shape == "mesh":
            v = self._footprint().vertices.numpy()
            return v - polygon_centroid(v)
        return None

    def _mesh(self):
        if getattr(self, "_mesh_sdf", None) is None:
            from .sdf.mesh import MeshSDF

            self._mesh_sdf = MeshSDF(self.path)
        return self._mesh_sdf

    def _footprint(self):
        if getattr(self, "_fp", None) is None:
            self._fp = self._mesh().footprint()
        return self._fp

    def sdf(self) -> SDF:
        if self.shape == "box":
            return Box2D(self.size)
        if self.shape == "circle":
            return Circle(self.radius)
        if self.shape == "ellipse":
            return Ellipse(self.radii)
        if self.shape == "tee":
            return Tee(scale=(0.001 if self.scale is None else self.scale) / 0.001)
        if self.shape == "polygon":
            try:
                np.asarray(self.vertices, dtype=np.float64)
            except ValueError:
                raise ValueError(f"vertices must be a list of [x, y] pairs, got {self.vertices!r}") from None
            return Polygon(self.polygon())
        if self.shape == "mesh":
            # the body frame sits at the footprint's centroid (the centre of mass)
            c = polygon_centroid(self._footprint().vertices.numpy())
            kind = self.sdf_kind or "exact"
            if kind == "exact":
                return Polygon(self.polygon())
            if kind == "grid":
                from .sdf.mesh import GridSDF

                return _native(GridSDF(Polygon(self.polygon()), 256))
            from .sdf import Transformed
            from .sdf.neural import NeuralSDF

            model = NeuralSDF.load(self.checkpoint)
            if model.dim != 2:
                raise ValueError(f"checkpoint {self.checkpoint} is a {model.dim}D SDF; planar pushing needs a 2D one")
            trained_on, mesh = model.meta.get("mesh_hash"), self._mesh().hash
            if trained_on is not None and trained_on != mesh:
                raise ValueError(f"checkpoint {self.checkpoint} was trained on another mesh (hash {trained_on[:12]}..., "
                                 f"{model.meta.get('source', '?')}); path {self.path} has hash {mesh[:12]}...: the "
                                 f"planner would plan one shape while MuJoCo simulates another (retrain: torchcontact "
                                 f"train-sdf {self.path})")
            return Transformed(_native(model), [-c[0], -c[1], 0.0])
        raise ValueError(f"no SDF for shape {self.shape!r}")

    def exact_sdf(self) -> SDF:
        """The footprint's exact SDF (a mesh's footprint polygon, whatever ``sdf`` the planner uses):
        for the physics side, pressure and MuJoCo pads."""
        return Polygon(self.polygon()) if self.shape == "mesh" else self.sdf()

    def outline(self, n: int = 64) -> np.ndarray:
        """Closed outline ``(n', 2)`` in the body frame, for drawing and meshing."""
        poly = self.polygon()
        if poly is not None:
            return poly
        t = np.linspace(0, 2 * np.pi, n, endpoint=False)
        a, b = (self.radius, self.radius) if self.shape == "circle" else self.radii
        return np.stack((a * np.cos(t), b * np.sin(t)), 1)


def polygon_centroid(v: np.ndarray) -> np.ndarray:
    x, y = v[:, 0], v[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * area)


@dataclass
class ObjectSpec(ShapeSpec):
    """The manipulated object: a footprint plus ``mass`` (kg) and object-table ``friction``."""

    mass: float = 1.0
    friction: float = 0.5

    def __post_init__(self):
        if not 1e-6 <= self.mass <= 1e4:  # MuJoCo refuses bodies lighter than its mjMINVAL
            raise ValueError(f"mass must be in [1e-6, 1e4] kg, got {self.mass}")
        if not self.friction > 0:
            raise ValueError(f"friction must be > 0, got {self.friction}")
        super().__post_init__()

    def pressure_radius(self) -> float:
        """tau_max / f_max of the footprint under uniform pressure: the mean distance of its area from
        the centroid, m (0.77 a for a square of half side a, 2R/3 for a disk)."""
        sdf = self.exact_sdf()
        lo, hi = sdf.bounds()
        n = 200
        xs = torch.linspace(lo[0], hi[0], n, dtype=torch.float64)
        ys = torch.linspace(lo[1], hi[1], n, dtype=torch.float64)
        pts = torch.cartesian_prod(xs, ys)
        inside = sdf(pts) < 0
        return float(pts[inside].norm(dim=-1).mean())


@dataclass
class RobotSpec:
    """``pusher``: a disk of ``radius``; ``cube_pusher``: a square of half side ``radius``;
    ``xarm6``: the arm with its base at ``base`` (x, y, z m, yaw rad) and a vertical stick end
    effector of ``stick_length`` whose spherical tip has ``radius``, joint speeds bounded by
    ``joint_speed`` rad/s. ``friction``: pusher (tip)-object; ``max_speed`` m/s: of the pusher or tip."""

    kind: str = "pusher"
    radius: float = 0.01
    friction: float = 0.2
    max_speed: float = 0.3
    base: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    joint_speed: float = 1.0
    stick_length: float = 0.18
    end_effector: str = "stick"

    def __post_init__(self):
        if self.kind not in ROBOTS:
            raise ValueError(f"kind must be one of {ROBOTS}, got {self.kind!r}")
        for k in ("radius", "max_speed", "joint_speed", "stick_length"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be > 0, got {getattr(self, k)}")
        if not self.friction >= 0:
            raise ValueError(f"friction must be >= 0, got {self.friction}")
        if self.kind == "xarm6":
            from .robots.xarm6 import VELOCITY_LIMIT

            if self.joint_speed > VELOCITY_LIMIT:
                raise ValueError(f"joint_speed {self.joint_speed} rad/s exceeds the xArm6's limit {VELOCITY_LIMIT} rad/s")
            if not self.stick_length <= 1.0:
                raise ValueError(f"stick_length must be at most 1 m (the arm reaches 0.7 m), got {self.stick_length}")
            if len(self.base) != 4:
                raise ValueError(f"base must be [x, y, z, yaw] (m, rad), got {list(self.base)}")
            if self.end_effector != "stick":
                # the planar model pushes with a sphere; a plate would need a rotating pusher in it
                raise ValueError(f"end_effector {self.end_effector!r}: the planners support 'stick' (the MJCF and "
                                 f"kinematics also build 'plate', robots.EndEffector)")

    def kinematics(self, dtype=torch.float32, device="cpu"):
        """The xArm6's :class:`~torchcontact.robots.ArmKinematics` at its base pose."""
        from .robots import ArmKinematics, EndEffector

        x, y, z, yaw = self.base
        return ArmKinematics((x, y, z), yaw, EndEffector(stick_length=self.stick_length, tip_radius=self.radius),
                             dtype=dtype, device=device)

    def pusher(self) -> Pusher:
        return Pusher.cube(self.radius) if self.kind == "cube_pusher" else Pusher.disk(self.radius)


@dataclass
class StartSpec:
    object: tuple[float, float, float]
    robot: tuple[float, float]


@dataclass
class Tolerance:
    position: float = 0.02
    orientation: float = 0.1

    def __post_init__(self):
        if not (self.position > 0 and self.orientation > 0):
            raise ValueError(f"position and orientation tolerances must be > 0, got {self}")


@dataclass
class ObstacleSpec(ShapeSpec):
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class TableSpec:
    size: tuple[float, float] = (1.2, 1.2)  # full sides, centred at the origin, m

    def __post_init__(self):
        if not (self.size[0] > 0 and self.size[1] > 0):
            raise ValueError(f"size must be positive, got {self.size}")


@dataclass
class Task:
    name: str
    object: ObjectSpec
    robot: RobotSpec
    start: StartSpec
    goal: tuple[float, float, float]
    tolerance: Tolerance = field(default_factory=Tolerance)
    time_limit: float = 30.0
    obstacles: list[ObstacleSpec] = field(default_factory=list)
    table: TableSpec = field(default_factory=TableSpec)
    dt: float = 0.05  # control period, s (20 Hz)
    # YAML key 'model': a parameter file from torchcontact fit-model, whose values the planners' model uses
    model_params: Optional[str] = None
    source: str = "<task>"

    def __post_init__(self):
        if not self.time_limit > 0:
            raise ValueError(f"time_limit must be > 0 s, got {self.time_limit}")
        if not 0 < self.dt <= 0.5:
            raise ValueError(f"dt must be in (0, 0.5] s, got {self.dt}")
        steps = self.time_limit / self.dt
        if steps > MAX_CONTROL_STEPS:
            raise ValueError(f"time_limit {self.time_limit} s at dt {self.dt} s is {steps:.3g} control steps per trial "
                             f"(at most {MAX_CONTROL_STEPS}): raise dt or shorten time_limit")
        # the model's sub-steps keep each pusher move below its radius (a cube pusher's disks: half its half side,
        # Pusher.cube), so it cannot tunnel through the object
        sub = self.robot.max_speed * self.dt / self.robot.radius * (2 if self.robot.kind == "cube_pusher" else 1)
        if not sub <= MAX_SUBSTEPS:
            raise ValueError(f"robot.radius {self.robot.radius} m at robot.max_speed {self.robot.max_speed} m/s and dt "
                             f"{self.dt} s needs {sub:.3g} model sub-steps per control step (at most {MAX_SUBSTEPS}, "
                             f"each a batched SDF query): a larger radius, a lower max_speed or a shorter dt")
        hx, hy = self.table.size[0] / 2, self.table.size[1] / 2
        for what, xy in (("goal", self.goal[:2]), ("start.object", self.start.object[:2]),
                         ("start.robot", self.start.robot)):
            if abs(xy[0]) > hx or abs(xy[1]) > hy:
                raise ValueError(f"{what} {list(xy)} is outside the table (|x| <= {hx}, |y| <= {hy} m)")
        self._params = None
        if self.model_params is not None:
            from .model_params import load_params

            self._params = load_params(self.model_params, self)
        if self.robot.kind == "xarm6":
            self._check_reach()
        gap = float(self.planar_model().contact(torch.tensor(self.planar_start(), dtype=torch.float64))[0])
        if gap < 0:
            raise ValueError(f"start.robot overlaps the object at start.object (gap {gap:.4f} m); "
                             f"move the pusher at least {-gap:.4f} m away")
        self._check_obstacles()

    def _check_obstacles(self) -> None:
        """No obstacle on the object at its start or its goal, or on the pusher at its start (a trial
        could only run to its time limit)."""
        from .geometry import body_to_world2d, world_to_body2d

        if not self.obstacles:
            return
        f64 = dict(dtype=torch.float64)
        obj = self.object.sdf()
        outline = torch.cat((obj.boundary_points(96).double(), torch.zeros(1, 2, **f64)))  # and the centre
        for i, ob in enumerate(self.obstacles):
            osdf, opose = ob.sdf(), torch.tensor(ob.pose, **f64)
            o_outline = body_to_world2d(torch.cat((osdf.boundary_points(96).double(), torch.zeros(1, 2, **f64))), opose)
            for what, pose in (("start.object", self.start.object), ("goal", self.goal)):
                p = torch.tensor(pose, **f64)
                object_in = float(osdf(world_to_body2d(body_to_world2d(outline, p), opose)).min()) < 0
                if object_in or float(obj(world_to_body2d(o_outline, p)).min()) < 0:
                    raise ValueError(f"obstacles[{i}] (pose {list(ob.pose)}) overlaps the object at {what} "
                                     f"{np.round(np.asarray(pose, dtype=float), 4).tolist()}: move the obstacle or the "
                                     f"{what.split('.')[0]}")
            if self.robot.kind != "xarm6":
                pusher = world_to_body2d(torch.tensor(self.start.robot[:2], **f64)[None], opose)
                if float(osdf(pusher)[0]) < self.robot.radius:
                    raise ValueError(f"obstacles[{i}] (pose {list(ob.pose)}) overlaps the pusher at start.robot "
                                     f"{list(self.start.robot)}: move the obstacle or the pusher")

    # --- the torch side ---------------------------------------------------------------------------
    def limit_surface(self) -> LimitSurface:
        """The planners' limit surface: rho = tau_max / f_max from the footprint's pressure (uniform), or the
        fitted one of the task's ``model:`` file."""
        rho = self._params["rho"] if getattr(self, "_params", None) else self.object.pressure_radius()
        return LimitSurface(self.object.mass, self.object.friction, radius=rho, c=1.0)

    @property
    def pusher_friction(self) -> float:
        """Pusher-object friction of the planners' model: ``robot.friction``, or the fitted one of ``model:``."""
        return self._params["pusher_friction"] if getattr(self, "_params", None) else self.robot.friction

    def planar_model(self, **kw) -> PlanarPushing:
        """The quasi-static pusher model (for the arm: of its tip)."""
        kw.setdefault("dt", self.dt)
        kw.setdefault("max_speed", self.robot.max_speed)
        model = PlanarPushing(self.object.sdf(), self.limit_surface(), self.robot.pusher(),
                              pusher_friction=self.pusher_friction, **kw)
        net = self._params.get("residual") if getattr(self, "_params", None) else None
        return model if net is None else model.with_params(residual=net)

    def model(self, **kw):
        """The planners' model: :class:`PlanarPushing` for a pusher, :class:`~torchcontact.dynamics.ArmPushing`
        (joint velocities through the forward kinematics) for the xArm6."""
        if self.robot.kind != "xarm6":
            return self.planar_model(**kw)
        from .dynamics.arm_pushing import ArmPushing

        return ArmPushing(self.planar_model(**kw), self.robot.kinematics(), self.object.height)

    @property
    def push_height(self) -> float:
        """Height (m) of the tip's centre when it pushes the object's side."""
        return 0.5 * self.object.height

    def start_joints(self) -> list[float]:
        """The arm's start: the tip at ``start.robot`` at the pushing height, stick vertical (by IK)."""
        if getattr(self, "_q0", None) is None:
            from .robots.ik import reach

            kin = self.robot.kinematics(torch.float64)
            tgt = torch.tensor([[*self.start.robot, self.push_height]], dtype=torch.float64)
            self._q0 = reach(kin, tgt, "start.robot")[0].tolist()
        return list(self._q0)

    def _check_reach(self) -> None:
        """Every point the tip must reach to push the object from start to goal, before any run: the
        start, and the four sides of the object at its start and at its goal."""
        from .robots.ik import reach

        kin = self.robot.kinematics(torch.float64)
        lo, hi = self.object.sdf().bounds()
        r = max(abs(v) for v in lo + hi) + self.robot.radius + 0.01
        pts, what = [], []
        for name, (x, y) in (("start.object", self.start.object[:2]), ("goal", self.goal[:2])):
            for dx, dy in ((r, 0), (-r, 0), (0, r), (0, -r)):
                pts.append([x + dx, y + dy, self.push_height])
                what.append(f"a pushing point beside {name}")
        reach(kin, torch.tensor(pts, dtype=torch.float64), what)  # one batched IK for all of them
        self.start_joints()

    def planar_start(self) -> list[float]:
        """Object pose and pusher (tip) position ``(5,)``."""
        return list(self.start.object) + list(self.start.robot)

    def start_state(self) -> list[float]:
        """The model's start: object pose then pusher position, or for the arm its 6 joint angles."""
        if self.robot.kind == "xarm6":
            return list(self.start.object) + self.start_joints()
        return self.planar_start()

    def goal_error(self, state, goal=None):
        """Position (m) and orientation (rad, wrapped to [0, pi]) errors of the object poses in ``state
        (..., >= 3)`` from ``goal (..., 3)`` (default the task's): ``(position (...), orientation (...))``."""
        s = torch.as_tensor(state, dtype=torch.float64)
        g = torch.as_tensor(self.goal if goal is None else goal, dtype=torch.float64)
        pos = (s[..., :2] - g[..., :2]).norm(dim=-1)
        d = s[..., 2] - g[..., 2]
        ang = torch.atan2(torch.sin(d), torch.cos(d)).abs()
        return pos, ang

    def at_goal(self, state, goal=None) -> torch.Tensor:
        """``(...)`` bool: the object poses in ``state (..., >= 3)`` within the task's tolerance of ``goal``
        (default the task's); an orientation tolerance >= pi leaves the orientation free. (A trial's
        success also needs the object held there for 0.5 s; see ``sim.runner``.)"""
        pos, ang = self.goal_error(state, goal)
        ok = pos < self.tolerance.position
        if self.tolerance.orientation < math.pi:
            ok = ok & (ang < self.tolerance.orientation)
        return ok

    def obstacle_list(self):
        from .planners import Obstacle

        return [Obstacle(o.sdf(), o.pose) for o in self.obstacles]


def _rename_sdf_keys(data: dict) -> dict:
    """The YAML key ``sdf`` (a field name the SDF method takes in Python) becomes ``sdf_kind``."""
    for key in ("object",):
        if isinstance(data.get(key), dict) and "sdf" in data[key]:
            data[key] = dict(data[key])
            data[key]["sdf_kind"] = data[key].pop("sdf")
    if "model" in data:  # the YAML key 'model' (Task.model() builds the torch model) becomes model_params
        data["model_params"] = data.pop("model")
    return data


# the folder that holds the shipped data/ (meshes, checkpoints): a relative path's second place to look
DATA_ROOT = Path(__file__).resolve().parents[1]
FILE_FIELDS = ("path", "checkpoint")  # shape fields that name files


def resolve_file(value, field_name: str, base: Path, src: str) -> str:
    """A file named in a task: absolute as given; relative, in the task file's folder ``base`` and
    then under :data:`DATA_ROOT`. Raises :class:`ConfigError` naming the field and the folders searched."""
    p = Path(str(value)).expanduser()
    if p.is_absolute():
        places = [p]
    else:
        places = [base / p, DATA_ROOT / p]
    for q in places:
        if q.is_file():
            return str(q.resolve())
    where = ", ".join(str(q.parent) for q in places)
    what = "is a folder, not a file" if any(q.is_dir() for q in places) else "does not exist"
    raise ConfigError(f"{src}: {field_name}: {value!r} {what} (looked in {where})")


def _resolve_files(data: dict, base: Path, src: str) -> dict:
    """``data`` with the object's, the obstacles' and the ``model`` file fields resolved by :func:`resolve_file`."""
    def fix(spec, where):
        if not isinstance(spec, dict):
            return spec
        return {k: resolve_file(v, f"{where}.{k}", base, src) if k in FILE_FIELDS and isinstance(v, (str, Path)) else v
                for k, v in spec.items()}

    out = dict(data)
    if "object" in out:
        out["object"] = fix(out["object"], "object")
    if isinstance(out.get("obstacles"), list):
        out["obstacles"] = [fix(o, f"obstacles[{i}]") for i, o in enumerate(out["obstacles"])]
    if isinstance(out.get("model_params"), (str, Path)):
        out["model_params"] = resolve_file(out["model_params"], "model", base, src)
    return out


def load_task(path) -> Task:
    """Load and validate a task YAML file. Relative mesh and checkpoint paths are found in the file's
    folder, then under :data:`DATA_ROOT`."""
    path = Path(path)
    data = _rename_sdf_keys(dict(load_yaml(path)))
    data = _resolve_files(data, path.resolve().parent, str(path))
    data.setdefault("source", str(path))
    return from_dict(Task, data, str(path))


def task_from_dict(data: dict, src: str = "<dict>", base=None) -> Task:
    """A task from a mapping; relative file paths are found in ``base`` (default: the current folder),
    then under :data:`DATA_ROOT`."""
    data = _rename_sdf_keys(dict(data))
    data = _resolve_files(data, Path(base) if base is not None else Path.cwd(), src)
    return from_dict(Task, dict(data, source=data.get("source", src)), src)
