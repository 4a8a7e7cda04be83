"""A box flipped up about a corner by a finger, in the vertical plane, executed in MuJoCo.

The plan comes from :mod:`torchcontact.planners.gcs.flipup` (the Shor relaxation of the quasi-static
flip-up, rounded by its first moments); MuJoCo then moves a finger (a sphere on two stiff position-servoed slides: a mocap body
would have no velocity, so its friction could not lift the face) through
the planned contact points, offset by its radius along the face's normal, and the box, free in the
x-z plane (slide x, slide z, hinge), answers with gravity, ground friction and contact. The quasi-static
plan ends short of the balance angle (past it a finger on that face cannot hold the box); the finger
then keeps turning its last point about the pivot by ``overturn`` rad, the box tips onto its end, and
the run succeeds when it
rests upright: turned by -pi/2 within ``tolerance``.

``torchcontact gcs-flipup --out DIR`` runs it and writes its report (:mod:`torchcontact.studies`).
"""
from __future__ import annotations

import math

import numpy as np

from ..planners.gcs.flipup import FlipUpProblem, balance_angle, default_flip, solve_flipup


def flipup_mjcf(half_x: float, half_z: float, mass: float, friction: float, finger_radius: float,
                com: np.ndarray) -> str:
    return f"""
<mujoco model="flipup">
  <option timestep="0.001" gravity="0 0 -9.81" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <worldbody>
    <geom name="ground" type="plane" size="2 2 0.1" friction="{friction} 0.005 0.0001" rgba="0.8 0.8 0.8 1"/>
    <body name="box" pos="{com[0]} 0 {com[1]}">
      <joint name="x" type="slide" axis="1 0 0" damping="0.01"/>
      <joint name="z" type="slide" axis="0 0 1" damping="0.01"/>
      <joint name="th" type="hinge" axis="0 -1 0" damping="0.001"/>
      <geom name="box" type="box" size="{half_x} 0.05 {half_z}" mass="{mass}" friction="{friction} 0.005 0.0001"
            rgba="0.2 0.5 0.8 1"/>
    </body>
    <body name="finger" pos="0 0 0" gravcomp="1">
      <joint name="fx" type="slide" axis="1 0 0" damping="0"/>
      <joint name="fz" type="slide" axis="0 0 1" damping="0"/>
      <geom name="finger" type="sphere" size="{finger_radius}" mass="0.2" friction="{friction} 0.005 0.0001"
            rgba="0.9 0.2 0.2 1"/>
    </body>
  </worldbody>
  <actuator>
    <position name="fx" joint="fx" kp="20000" kv="200"/>
    <position name="fz" joint="fz" kp="20000" kv="200"/>
  </actuator>
</mujoco>"""


def plan_flipup(size=(0.2, 0.1), mass: float = 1.0, finger_friction: float = 1.0, ground_friction: float = 0.6,
                knots: int = 8, fraction: float = 0.9, contact_margin: float = 0.02):
    """The flip-up plan of a ``size`` (width, height) m box lying on its long face: about its
    bottom-right corner to ``fraction`` of the balance angle. Returns (problem, result)."""
    a, b = size[0] / 2, size[1] / 2
    v = np.array([[-a, -b], [a, -b], [a, b], [-a, b]])
    pivot, face = default_flip(v)
    goal = fraction * balance_angle(v, pivot)
    pr = FlipUpProblem(v, pivot, face, mass=mass, finger_friction=finger_friction, ground_friction=ground_friction, knots=knots,
                       theta_goal=goal, contact_margin=contact_margin)
    return pr, solve_flipup(pr)


def execute_flipup(problem: FlipUpProblem, result, finger_radius: float = 0.01, plan_time: float = 4.0,
                   push_on: float = 1.5, settle: float = 1.5, tolerance: float = 0.1, frames: int = 0,
                   friction: float = 1.0, overturn: float = 0.4) -> dict:
    """Run the plan in MuJoCo; returns the final angle (rad), success, the box's angle and the finger's
    path over time, and ``frames`` rendered images if asked."""
    import mujoco

    g = problem.geom
    half_x = float(g.vertices[:, 0].max())
    half_z = float(g.vertices[:, 1].max())
    com0 = result.com_world[0]
    model = mujoco.MjModel.from_xml_string(flipup_mjcf(half_x, half_z, problem.mass, friction, finger_radius, com0))
    data = mujoco.MjData(model)
    away = np.array([-0.5, 0.3])
    data.qpos[3:5] = data.ctrl[:] = away  # the finger starts away from the box
    n_out = g.n[problem.face]
    th = np.unwrap(result.theta)
    R = np.stack((np.stack((np.cos(th), -np.sin(th)), -1), np.stack((np.sin(th), np.cos(th)), -1)), -2)
    centre = result.finger_world + (R @ n_out) * finger_radius  # the sphere's centre touching the face
    t_knots = np.linspace(0.0, plan_time, len(th))
    approach = 1.0
    start = centre[0] + 0.05 * (R[0] @ n_out)

    def finger_at(t):
        if t < approach / 2:  # to a point off the first contact, then in along the face's normal
            return away + (start - away) * (2 * t / approach)
        if t < approach:
            return start + (centre[0] - start) * (2 * t / approach - 1)
        t = t - approach
        if t <= plan_time:
            return np.array([np.interp(t, t_knots, centre[:, i]) for i in range(2)])
        # past the plan: keep turning the finger's last point about the pivot, as the box turns,
        # until the box is past its balance angle and falls onto its end
        a = -overturn * min(t - plan_time, push_on) / push_on
        Ra = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        return problem.pivot_world + Ra @ (centre[-1] - problem.pivot_world)

    total = approach + plan_time + push_on + settle
    steps = int(total / model.opt.timestep)
    log_t, log_th, log_f = [], [], []
    renderer = None
    imgs = []
    if frames:
        renderer = mujoco.Renderer(model, 240, 320)
        cam = mujoco.MjvCamera()
        cam.lookat[:] = [0.0, 0.0, 0.1]
        cam.distance, cam.azimuth, cam.elevation = 0.9, 90.0, 0.0
    every = max(1, steps // frames) if frames else 0
    for k in range(steps):
        t = k * model.opt.timestep
        f = finger_at(t)
        if t > approach + plan_time + push_on:  # the finger lifts off so the box rests on its own
            lift = min(1.0, (t - approach - plan_time - push_on) / 0.3)
            f = finger_at(approach + plan_time + push_on) + np.array([-0.03, 0.1]) * lift
        data.ctrl[:] = f
        mujoco.mj_step(model, data)
        if k % 20 == 0:
            log_t.append(t)
            log_th.append(float(data.qpos[2]))
            log_f.append(f.tolist())
        if frames and k % every == 0:
            renderer.update_scene(data, cam)
            imgs.append(renderer.render().copy())
    final = float(data.qpos[2])
    upright = -math.pi / 2
    return dict(final_angle=final, target_angle=upright, success=abs(final - upright) < tolerance and
                abs(float(data.qvel[2])) < 0.05, time=log_t, angle=log_th, finger=log_f,
                box_final=[float(data.qpos[0]), float(data.qpos[1])], frames=imgs)
