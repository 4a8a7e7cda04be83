"""The MuJoCo scene of a task, generated from the same task file as the torch model.

The object is a free body resting on the table (mass and inertia from the file, uniform density)
on a grid of small support pads, so friction acts over the whole footprint; convex footprints
become one geom, non-convex ones are split into convex prisms. The pusher moves
on two slide joints driven by velocity actuators at mid-height of the object. All contacts are
explicit pairs, so each pair gets exactly the friction the task file gives, and the softness
``SOLREF``/``SOLIMP`` through the default class (a pair does not inherit a geom's).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..tasks import ShapeSpec, Task
from ..polygons import convex_pieces

TIMESTEP = 0.002
KV = 2000.0  # N s/m: the pusher follows its velocity command to about 3 mm/s under 5 N
SOLREF = "0.004 1"  # contact time constant s and damping ratio, for every geom and explicit pair
SOLIMP = "0.95 0.99 0.001"  # contact impedance: MuJoCo's (dmin, dmax, width m)


def _fmt(a) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(a))


def _prism_vertices(poly: np.ndarray, height: float) -> np.ndarray:
    lo = np.column_stack((poly, np.full(len(poly), -height / 2)))
    hi = np.column_stack((poly, np.full(len(poly), height / 2)))
    return np.vstack((lo, hi))


def shape_geoms(spec: ShapeSpec, prefix: str, assets: list[str], rgba: str, extra: str = "") -> list[str]:
    """MJCF geoms (centred at the body origin, body frame) for a footprint of ``spec.height``."""
    h = spec.height
    if spec.shape == "box":
        return [f'<geom name="{prefix}0" type="box" size="{_fmt([spec.size[0] / 2, spec.size[1] / 2, h / 2])}" '
                f'rgba="{rgba}" {extra}/>']
    if spec.shape == "circle":
        return [f'<geom name="{prefix}0" type="cylinder" size="{_fmt([spec.radius, h / 2])}" rgba="{rgba}" {extra}/>']
    pieces = convex_pieces(spec.outline(64))
    geoms = []
    for i, piece in enumerate(pieces):
        mesh = f"{prefix}mesh{i}"
        assets.append(f'<mesh name="{mesh}" vertex="{_fmt(_prism_vertices(piece, h))}"/>')
        geoms.append(f'<geom name="{prefix}{i}" type="mesh" mesh="{mesh}" rgba="{rgba}" {extra}/>')
    return geoms


PAD_R = 0.001  # m


def support_pads(task: Task, n: int = 7) -> np.ndarray:
    """Body-frame points of a grid inside the footprint where the object rests on the table.

    The table carries the object through these small spheres, so MuJoCo's friction acts spread
    over the footprint (uniform pressure, as the torch model's limit surface assumes), not at
    whatever few corner contacts a box- or mesh-plane collision would produce.
    """
    import torch

    sdf = task.object.exact_sdf()
    lo, hi = sdf.bounds()
    xs = np.linspace(lo[0], hi[0], n + 2)[1:-1]
    ys = np.linspace(lo[1], hi[1], n + 2)[1:-1]
    grid = np.array([(x, y) for x in xs for y in ys])
    inside = sdf(torch.tensor(grid)).numpy() < -PAD_R
    return grid[inside]


def _inertia(task: Task) -> np.ndarray:
    """Principal inertia of a uniform prism with the task's footprint, about its centroid (kg m^2)."""
    o = task.object
    m, h = o.mass, o.height
    pts = o.outline(256)
    x, y = pts[:, 0], pts[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    area = cr.sum() / 2
    ixx_a = ((y * y + y * yn + yn * yn) * cr).sum() / 12  # second moments of area
    iyy_a = ((x * x + x * xn + xn * xn) * cr).sum() / 12
    ixx = m * (ixx_a / area + h * h / 12)
    iyy = m * (iyy_a / area + h * h / 12)
    return np.array([ixx, iyy, m * (ixx_a + iyy_a) / area])


@dataclass
class Scene:
    """A compiled scene: the model, the XML and the names the runner reads."""

    xml: str
    task: Task

    def model(self):
        import mujoco

        return mujoco.MjModel.from_xml_string(self.xml)


def build_scene(task: Task) -> Scene:
    o, r = task.object, task.robot
    assets: list[str] = []
    obj_geoms = shape_geoms(o, "object_", assets, "0.85 0.45 0.2 1")
    x, y, th = task.start.object
    inertia = _inertia(task)
    ph = o.height * 0.45  # pusher half height: it never touches the table
    if r.kind == "pusher":
        pusher_geom = f'<geom name="pusher" type="cylinder" size="{_fmt([r.radius, ph])}" rgba="0.2 0.4 0.9 1" mass="1"/>'
    else:
        pusher_geom = f'<geom name="pusher" type="box" size="{_fmt([r.radius, r.radius, ph])}" rgba="0.2 0.4 0.9 1" mass="1"/>'
    arm_links: list[str] = []
    if r.kind == "xarm6":
        from ..robots.xarm6 import CAPSULES, EndEffector, mjcf_body

        ee = EndEffector(stick_length=r.stick_length, tip_radius=r.radius)
        bx, by, bz, byaw = r.base
        arm_xml, arm_acts = mjcf_body((bx, by, bz), byaw, ee)
        per_link: dict = {}
        for c in CAPSULES + ee.capsules():
            per_link[c[0]] = per_link.get(c[0], 0) + 1
        arm_links = [f"{ln}_{i}" for ln, n in per_link.items() for i in range(n)]
    obstacles = []
    obstacle_geoms = []
    for i, ob in enumerate(task.obstacles):
        gs = shape_geoms(ob, f"obstacle{i}_", assets, "0.5 0.5 0.5 1")
        obstacle_geoms += [g.split('name="', 1)[1].split('"', 1)[0] for g in gs]
        ox, oy, oth = ob.pose
        obstacles.append(f'<body name="obstacle{i}" pos="{_fmt([ox, oy, ob.height / 2])}" euler="0 0 {oth:.9g}">'
                         + "".join(gs) + "</body>")
    names = [g.split('name="', 1)[1].split('"', 1)[0] for g in obj_geoms]
    pads = support_pads(task)
    obj_geoms += [f'<geom name="pad{i}" type="sphere" size="{PAD_R}" pos="{_fmt([px, py, -o.height / 2 + PAD_R])}" '
                  f'rgba="0 0 0 0" mass="0"/>' for i, (px, py) in enumerate(pads)]
    mu, mup = o.friction, r.friction
    pairs = []
    for i in range(len(pads)):
        pairs.append(f'<pair geom1="pad{i}" geom2="table" condim="3" friction="{mu} {mu} 0.001 0.0001 0.0001"/>')
    tool = "tip" if r.kind == "xarm6" else "pusher"
    for g in names:
        pairs.append(f'<pair geom1="{g}" geom2="{tool}" condim="3" friction="{mup} {mup} 0.001 0.0001 0.0001"/>')
        for lg in arm_links:  # the arm's links touch the object too, if the planner lets them
            pairs.append(f'<pair geom1="{g}" geom2="{lg}" condim="3" friction="0.1 0.1 0.001 0.0001 0.0001"/>')
    for lg in arm_links + (["tip"] if arm_links else []):
        if not lg.startswith("link_base"):  # the base stands on the table
            pairs.append(f'<pair geom1="{lg}" geom2="table" condim="3" friction="0.1 0.1 0.001 0.0001 0.0001"/>')
        for og in obstacle_geoms:
            pairs.append(f'<pair geom1="{g}" geom2="{og}" condim="3" friction="{mu} {mu} 0.001 0.0001 0.0001"/>')
    for og in obstacle_geoms:
        pairs.append(f'<pair geom1="{tool}" geom2="{og}" condim="3" friction="0.1 0.1 0.001 0.0001 0.0001"/>')
    gx, gy, gth = task.goal
    ghost = shape_geoms(o, "goal_", assets, "0.2 0.8 0.3 0.35", 'mass="0"')
    ghost = [g.replace('<geom name="goal_', '<geom group="1" name="goal_') for g in ghost]
    hx, hy = task.table.size[0] / 2, task.table.size[1] / 2
    cx, cy = (x + gx) / 2, (y + gy) / 2  # the camera looks down on the middle of start and goal
    span = max(math.hypot(gx - x, gy - y) + 0.3, 0.4)
    if r.kind == "xarm6":
        pusher_body, actuators = arm_xml, arm_acts
    else:
        pusher_body = f"""<body name="pusher" pos="{_fmt([task.start.robot[0], task.start.robot[1], o.height / 2])}">
      <joint name="pusher_x" type="slide" axis="1 0 0"/>
      <joint name="pusher_y" type="slide" axis="0 1 0"/>
      {pusher_geom}
    </body>"""
        f = f"{20.0 * max(1.0, o.mass * o.friction * 9.81):.6g}"
        actuators = f"""<velocity name="vx" joint="pusher_x" kv="{KV}" forcelimited="true" forcerange="-{f} {f}"/>
    <velocity name="vy" joint="pusher_y" kv="{KV}" forcelimited="true" forcerange="-{f} {f}"/>"""
    xml = f"""<mujoco model="{task.name}">
  <compiler angle="radian"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <default><geom contype="0" conaffinity="0" solref="{SOLREF}" solimp="{SOLIMP}"/><pair solref="{SOLREF}" solimp="{SOLIMP}"/></default>
  <visual><global offwidth="640" offheight="480"/><headlight ambient="0.3 0.3 0.3" diffuse="0.3 0.3 0.3"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.75 0.75 0.75" rgb2="0.65 0.65 0.65" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="12 12"/>
    {"".join(assets)}
  </asset>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" diffuse="0.4 0.4 0.4"/>
    <camera name="top" pos="{cx:.6g} {cy:.6g} {1.1 * span:.6g}" xyaxes="1 0 0 0 1 0" fovy="50"/>
    <body name="goal" pos="{_fmt([gx, gy, o.height / 2])}" euler="0 0 {gth:.9g}">{"".join(ghost)}</body>
    <geom name="table" type="box" size="{hx:.9g} {hy:.9g} 0.01" pos="0 0 -0.01" material="grid"/>
    <body name="object" pos="{_fmt([x, y, o.height / 2])}" euler="0 0 {th:.9g}">
      <freejoint name="object"/>
      <inertial pos="0 0 0" mass="{o.mass:.9g}" diaginertia="{_fmt(inertia)}"/>
      {"".join(obj_geoms)}
    </body>
    {pusher_body}
    {"".join(obstacles)}
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
  <contact>{"".join(pairs)}</contact>
</mujoco>"""
    return Scene(xml=xml, task=task)


def yaw_from_quat(q: np.ndarray) -> np.ndarray:
    """Yaw of (w, x, y, z) quaternions ``(..., 4) -> (...)`` rad."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class SimState:
    """Reads and writes one trial's planar state in a MuJoCo ``MjData``."""

    def __init__(self, model, task: Task):
        import mujoco

        self.m = model
        self.obj_q = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "object")]
        self.px = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "pusher_x")]
        self.py = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "pusher_y")]
        self.pusher0 = np.asarray(task.start.robot, dtype=np.float64)
        self.pusher_dofs = [model.jnt_dofadr[model.joint(n).id] for n in ("pusher_x", "pusher_y")]
        gid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
        self.object_geoms = {i for i in range(model.ngeom) if model.geom_bodyid[i] == model.body("object").id}
        self.pusher_geom = gid("pusher")
        self.table_geom = gid("table")
        self._obstacle_pairs(model)

    def _obstacle_pairs(self, model) -> None:
        """The (object geom, obstacle geom) and (tool geom, obstacle geom) pairs the clearance is read on.
        The object's support pads are left out: they are invisible spheres under its footprint."""
        obstacles = [i for i in range(model.ngeom) if model.body(model.geom_bodyid[i]).name.startswith("obstacle")]
        shape = [g for g in sorted(self.object_geoms) if not model.geom(g).name.startswith("pad")]
        self.object_obstacle_pairs = [(g, o) for g in shape for o in obstacles]
        self.tool_obstacle_pairs = [(self.pusher_geom, o) for o in obstacles]

    def obstacle_clearance(self, d, distmax: float = 1.0) -> tuple[float, float]:
        """Smallest signed distances (m) from the object and from the pusher (the arm: its tip) to any
        obstacle, negative when they overlap, at most ``distmax``; ``(inf, inf)`` without obstacles."""
        import mujoco

        def smallest(pairs):
            return min((mujoco.mj_geomDistance(self.m, d, a, b, distmax, None) for a, b in pairs), default=math.inf)

        return smallest(self.object_obstacle_pairs), smallest(self.tool_obstacle_pairs)

    def object_pose(self, d) -> list[float]:
        """The object's planar pose (x, y, yaw) from its free joint."""
        q = d.qpos[self.obj_q:self.obj_q + 7]
        return [q[0], q[1], yaw_from_quat(q[3:7])]

    def set_object_pose(self, d, pose) -> None:
        """Place the object at planar ``pose`` (x, y, yaw), keeping its height; velocities zeroed."""
        x, y, th = pose
        q = d.qpos
        q[self.obj_q:self.obj_q + 3] = (x, y, q[self.obj_q + 2])
        q[self.obj_q + 3:self.obj_q + 7] = (math.cos(th / 2), 0.0, 0.0, math.sin(th / 2))
        d.qvel[:] = 0

    def planar(self, d) -> np.ndarray:
        """``(5,)``: object x, y, yaw and pusher x, y (world)."""
        return np.array(self.object_pose(d) + [self.pusher0[0] + d.qpos[self.px], self.pusher0[1] + d.qpos[self.py]])

    def set_planar(self, d, state) -> None:
        self.set_object_pose(d, state[:3])
        d.qpos[self.px], d.qpos[self.py] = state[3] - self.pusher0[0], state[4] - self.pusher0[1]

    def contacts(self, d):
        """Deepest penetrations (m, >= 0) of pusher-object and of object-anything-but-table contacts,
        and the total pusher-object normal force (N)."""
        import mujoco

        pen_p, pen_o, force = 0.0, 0.0, 0.0
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g = {c.geom1, c.geom2}
            if self.pusher_geom in g and g & self.object_geoms:
                pen_p = max(pen_p, -c.dist)
                mujoco.mj_contactForce(self.m, d, i, f6)
                force += abs(f6[0])
            elif g & self.object_geoms and self.table_geom not in g:
                pen_o = max(pen_o, -c.dist)
        return pen_p, pen_o, force


class ArmSimState(SimState):
    """:class:`SimState` for the xArm6: the state is the object pose and the 6 joint angles ``(9,)``;
    adds the worst link-table penetration and joint-limit excess."""

    def __init__(self, model, task: Task):
        import mujoco

        from ..robots.xarm6 import JOINTS

        self.m = model
        self.obj_q = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "object")]
        self.q_adr = np.array([model.jnt_qposadr[model.joint(n).id] for n, *_ in JOINTS])
        self.pusher_dofs = [model.jnt_dofadr[model.joint(n).id] for n, *_ in JOINTS]
        self.lower = np.array([j[5] for j in JOINTS])
        self.upper = np.array([j[6] for j in JOINTS])
        self.object_geoms = {i for i in range(model.ngeom) if model.geom_bodyid[i] == model.body("object").id}
        self.pusher_geom = model.geom("tip").id
        self.table_geom = model.geom("table").id
        self._obstacle_pairs(model)
        arm_bodies = {model.body(n).id for n in ("link1", "link2", "link3", "link4", "link5", "link6")}
        self.link_geoms = [i for i in range(model.ngeom) if model.geom_bodyid[i] in arm_bodies
                           and i != self.pusher_geom]
        self.tip_site = model.site("tip").id

    def planar(self, d) -> np.ndarray:
        return np.concatenate((self.object_pose(d), d.qpos[self.q_adr]))

    def set_planar(self, d, state) -> None:
        self.set_object_pose(d, state[:3])
        d.qpos[self.q_adr] = state[3:9]

    def tip(self, d) -> np.ndarray:
        return d.site_xpos[self.tip_site].copy()

    def link_table_penetration(self, d) -> float:
        """Deepest point of any link capsule below the table top (m, >= 0), from the geometry itself."""
        worst = 0.0
        for g in self.link_geoms:
            r, half = self.m.geom_size[g, 0], self.m.geom_size[g, 1]
            axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
            low = d.geom_xpos[g, 2] - abs(axis[2]) * half - r
            worst = max(worst, -low)
        return worst

    def joint_limit_excess(self, d) -> float:
        q = d.qpos[self.q_adr]
        return float(max(0.0, (self.lower - q).max(), (q - self.upper).max()))
