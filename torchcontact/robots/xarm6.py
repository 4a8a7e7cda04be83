"""The UFactory xArm6, written once: joints, limits, link geometry and end effector.

Both simulators read this module: :func:`urdf` feeds pytorch-kinematics (batched forward kinematics
and Jacobians for the planners), :func:`mjcf_body` feeds the MuJoCo scene. The joint table is
UFactory's ``xarm6.urdf.xacro`` (every joint revolute about its local z); the link capsules are
sized like the real arm. The end effector is a vertical stick (``stick_length`` from the flange to
the centre of its spherical tip), or a flat plate at the same place.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi

# name, parent, child, xyz (m), rpy (rad), lower, upper (rad)
JOINTS = (
    ("joint1", "link_base", "link1", (0.0, 0.0, 0.267), (0.0, 0.0, 0.0), -TWO_PI, TWO_PI),
    ("joint2", "link1", "link2", (0.0, 0.0, 0.0), (-math.pi / 2, 0.0, 0.0), -2.059, 2.0944),
    ("joint3", "link2", "link3", (0.0535, -0.2845, 0.0), (0.0, 0.0, 0.0), -3.927, 0.19198),
    ("joint4", "link3", "link4", (0.0775, 0.3425, 0.0), (-math.pi / 2, 0.0, 0.0), -TWO_PI, TWO_PI),
    ("joint5", "link4", "link5", (0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0), -1.69297, math.pi),
    ("joint6", "link5", "link6", (0.076, 0.097, 0.0), (-math.pi / 2, 0.0, 0.0), -TWO_PI, TWO_PI),
)
VELOCITY_LIMIT = 3.14  # rad/s, every joint (UFactory's URDF; MoveIt's config uses 2.14)
LINKS = ("link_base", "link1", "link2", "link3", "link4", "link5", "link6")

# Collision capsules per link frame: (link, p0, p1, radius), m. Sized from the real arm's housings.
CAPSULES = (
    ("link_base", (0.0, 0.0, 0.02), (0.0, 0.0, 0.16), 0.060),
    ("link1", (0.0, 0.0, -0.10), (0.0, 0.0, 0.02), 0.055),
    ("link2", (0.0, 0.0, 0.0), (0.0535, -0.2845, 0.0), 0.050),
    ("link3", (0.0, 0.0, 0.0), (0.0775, 0.0, 0.0), 0.045),
    ("link3", (0.0775, 0.0, 0.0), (0.0775, 0.30, 0.0), 0.042),
    ("link4", (0.0, 0.0, -0.02), (0.0, 0.0, 0.02), 0.040),
    ("link5", (0.0, 0.0, 0.0), (0.076, 0.097, 0.0), 0.038),
    ("link6", (0.0, 0.0, 0.0), (0.0, 0.0, 0.02), 0.038),
)


@dataclass(frozen=True)
class EndEffector:
    """``stick``: a rod of ``rod_radius`` along the flange's z axis ending in a sphere of ``tip_radius``
    centred ``stick_length`` from the flange; ``plate``: a flat plate of ``plate_size`` (full sides
    along the flange's x and z, thickness along y) centred there instead. Lengths m."""

    kind: str = "stick"
    stick_length: float = 0.18
    tip_radius: float = 0.012
    rod_radius: float = 0.008
    plate_size: tuple[float, float, float] = (0.06, 0.008, 0.04)

    def __post_init__(self):
        if self.kind not in ("stick", "plate"):
            raise ValueError(f"end effector kind must be 'stick' or 'plate', got {self.kind!r}")
        for k in ("stick_length", "tip_radius", "rod_radius"):
            if not getattr(self, k) > 0:
                raise ValueError(f"end effector {k} must be > 0 m, got {getattr(self, k)!r}")
        if not all(s > 0 for s in self.plate_size):
            raise ValueError(f"end effector plate_size must be positive, got {self.plate_size!r}")

    def capsules(self):
        """The rod as a link6 capsule (the tip itself is the pushing geometry)."""
        return (("link6", (0.0, 0.0, 0.02), (0.0, 0.0, self.stick_length - self.tip_radius), self.rod_radius),)


def rpy_matrix(rpy) -> np.ndarray:
    """URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def matrix_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> (w, x, y, z), MuJoCo's order."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def _f(v) -> str:
    return " ".join(f"{float(x):.12g}" for x in np.ravel(v))


def urdf(ee: EndEffector = EndEffector()) -> str:
    """The arm in the base frame, with a fixed ``tip`` link at the end effector's centre."""
    links = "".join(f'<link name="{n}"/>' for n in LINKS + ("tip",))
    joints = "".join(
        f'<joint name="{n}" type="revolute"><parent link="{p}"/><child link="{c}"/>'
        f'<origin xyz="{_f(xyz)}" rpy="{_f(rpy)}"/><axis xyz="0 0 1"/>'
        f'<limit lower="{lo:.12g}" upper="{hi:.12g}" velocity="{VELOCITY_LIMIT}" effort="50"/></joint>'
        for n, p, c, xyz, rpy, lo, hi in JOINTS)
    joints += (f'<joint name="tip_joint" type="fixed"><parent link="link6"/><child link="tip"/>'
               f'<origin xyz="0 0 {ee.stick_length:.12g}" rpy="0 0 0"/></joint>')
    return f'<?xml version="1.0"?><robot name="xarm6">{links}{joints}</robot>'


def mjcf_body(base_pos, base_yaw: float, ee: EndEffector = EndEffector(), prefix: str = "") -> tuple[str, str]:
    """The arm as nested MJCF bodies (``worldbody`` content) and its velocity actuators.

    Sites ``flange`` (the link6 frame) and ``tip`` (the end effector's centre); geoms
    ``{prefix}<link>_<i>`` for the link capsules and ``tip`` for the pushing geometry. Gravity is
    compensated on the arm's bodies, so the velocity servos only track commands.
    """
    caps = CAPSULES + ee.capsules()

    def geoms(link):
        out = []
        for i, (ln, p0, p1, r) in enumerate(c for c in caps if c[0] == link):
            out.append(f'<geom name="{prefix}{link}_{i}" type="capsule" fromto="{_f(p0)} {_f(p1)}" size="{r:.9g}" '
                       f'rgba="0.85 0.85 0.88 1" density="1000"/>')
        return "".join(out)

    tip = (f'<geom name="{prefix}tip" type="sphere" size="{ee.tip_radius:.9g}" pos="0 0 {ee.stick_length:.9g}" '
           f'rgba="0.2 0.4 0.9 1" density="1000"/>' if ee.kind == "stick" else
           f'<geom name="{prefix}tip" type="box" size="{_f(np.asarray(ee.plate_size) / 2)}" '
           f'pos="0 0 {ee.stick_length:.9g}" rgba="0.2 0.4 0.9 1" density="1000"/>')
    sites = (f'<site name="{prefix}flange" pos="0 0 0" size="0.005"/>'
             f'<site name="{prefix}tip" pos="0 0 {ee.stick_length:.9g}" size="0.005"/>')
    body = ""
    for n, p, c, xyz, rpy, lo, hi in reversed(JOINTS):
        inner = body
        extra = tip + sites if c == "link6" else ""
        body = (f'<body name="{prefix}{c}" pos="{_f(xyz)}" quat="{_f(matrix_quat(rpy_matrix(rpy)))}" gravcomp="1">'
                f'<joint name="{prefix}{n}" type="hinge" axis="0 0 1" range="{lo:.12g} {hi:.12g}" limited="true" '
                f'armature="0.05" damping="0.5"/>{geoms(c)}{extra}{inner}</body>')
    c, s = math.cos(base_yaw / 2), math.sin(base_yaw / 2)
    xml = (f'<body name="{prefix}link_base" pos="{_f(base_pos)}" quat="{_f([c, 0, 0, s])}">'
           f'{geoms("link_base")}{body}</body>')
    acts = "".join(f'<velocity name="{prefix}{n}_vel" joint="{prefix}{n}" kv="200" ctrllimited="true" '
                   f'ctrlrange="{-VELOCITY_LIMIT} {VELOCITY_LIMIT}"/>' for n, *_ in JOINTS)
    return xml, acts


def lower_limits() -> np.ndarray:
    return np.array([j[5] for j in JOINTS])


def upper_limits() -> np.ndarray:
    return np.array([j[6] for j in JOINTS])
