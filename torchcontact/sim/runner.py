"""Closed loop in MuJoCo: read the state, plan, apply the first control, step; metrics from MuJoCo.

Trials run in lockstep, one ``MjData`` each, so one batched planner call serves every trial of a
control step.
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch
from tqdm import tqdm

from ..tasks import Task
from .goals import check_goals, make_goals
from .scene import TIMESTEP, ArmSimState, SimState, build_scene

HOLD_S = 0.5  # success: within tolerance for this long


def perturbed_starts(task: Task, trials: int, seed: int, pos_sigma=0.01, ang_sigma=0.1, min_gap=0.005):
    """Seeded random start perturbations ``(trials, 5)``: object pose and pusher position; the first
    trial is the task's own start. Draws that put the pusher within ``min_gap`` of the object are redrawn."""
    rng = np.random.default_rng(seed)
    model = task.planar_model()
    base = np.asarray(task.start_state(), dtype=np.float64)
    arm = task.robot.kind == "xarm6"
    kin = task.robot.kinematics(torch.float64) if arm else None
    out = [base]
    while len(out) < trials:
        obj = base[:3] + np.concatenate((rng.normal(0, pos_sigma, 2), rng.normal(0, ang_sigma, 1)))
        if arm:  # joint noise of about pos_sigma at the tip, kept within the limits
            q = np.clip(base[3:] + rng.normal(0, pos_sigma / 0.5, 6), kin.lower.numpy(), kin.upper.numpy())
            s = np.concatenate((obj, q))
            tip = kin.tip(torch.tensor(q)).numpy()
            planar = np.concatenate((obj, tip[:2]))
        else:
            s = planar = np.concatenate((obj, base[3:5] + rng.normal(0, pos_sigma, 2)))
        if float(model.contact(torch.tensor(planar))[0]) >= min_gap:
            out.append(s)
    return np.stack(out[:trials])


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _check_starts(task: Task, starts, trials: int) -> np.ndarray:
    """``starts (trials, d)`` as float64, or a ValueError naming what is wrong."""
    out = np.asarray(starts, dtype=np.float64)
    d = len(task.start_state())
    if out.shape != (trials, d):
        raise ValueError(f"starts: expected shape ({trials}, {d}) (one start state per trial, laid out as "
                         f"task.start_state()), got {out.shape}")
    bad = ~np.isfinite(out).all(axis=1)
    if bad.any():
        raise ValueError(f"starts: trial {int(bad.nonzero()[0][0])} is not finite: {out[bad][0].tolist()}")
    return out


def run_closed_loop(task: Task, planner, planner_name: str = "mppi", trials: int = 20, seed: int = 0,
                    render: bool = False, progress: bool = True, device: str = "cpu", goals=None, starts=None,
                    sim_perturb: dict | None = None):
    """Run ``trials`` closed-loop trials. Returns ``(records, history, frames)``: one metrics dict per
    trial, the planar states ``(steps+1, trials, 5)`` read from MuJoCo, and with ``render`` RGB frames
    of trial 0 (``(H, W, 3)`` uint8, every other control step). ``goals``: ``(trials, 3)`` per-trial
    goals (see :mod:`.goals`), or None for the task's goal in every trial. ``starts``: ``(trials, d)``
    per-trial start states laid out as ``task.start_state()`` (object pose, then the pusher's position
    or the arm's joints), or None for :func:`perturbed_starts` (the task's start, then seeded noise).
    The scene is the task's either way, so a trial given the start it had in a batch runs as it did
    there (a scene built round another start rounds the poses differently). ``sim_perturb``: ``{field:
    fraction}`` (:func:`~torchcontact.sim.perturb.parse_perturb`): each trial's scene gets its own
    frictions and mass, drawn from ``seed`` (the planner keeps the task's model); the values go into the
    records as ``sim``."""
    import mujoco

    from .perturb import perturbed_tasks

    scene_tasks, drawn = perturbed_tasks(task, trials, sim_perturb or {}, seed)
    m = build_scene(task).model()
    models = [build_scene(t).model() for t in scene_tasks] if sim_perturb else [m] * trials
    datas = [mujoco.MjData(mi) for mi in models]
    arm = task.robot.kind == "xarm6"
    io = ArmSimState(m, task) if arm else SimState(m, task)
    starts = perturbed_starts(task, trials, seed) if starts is None else _check_starts(task, starts, trials)
    for d, s, mi in zip(datas, starts, models):
        io.set_planar(d, s)
        mujoco.mj_forward(mi, d)
    planner.reset(trials, seeds=[seed * 1000 + i for i in range(trials)])
    if goals is None:
        goal_np = make_goals(task, trials)
    else:
        goal_np = check_goals(task, goals)
        if len(goal_np) != trials:
            raise ValueError(f"goals: expected one per trial ({trials}), got {len(goal_np)}")
    goal = torch.tensor(goal_np, dtype=torch.float32, device=device)
    n_sub = max(1, round(task.dt / TIMESTEP))
    steps = int(round(task.time_limit / task.dt))
    hold = int(math.ceil(HOLD_S / task.dt))
    vmax = task.robot.joint_speed if arm else task.robot.max_speed
    link_pen = np.zeros(trials)
    # the seed's clearance margin acts only near obstacles: its effect is read as the closest approach
    has_obstacles = bool(task.obstacles)
    clear_obj = np.full(trials, np.inf)
    clear_tool = np.full(trials, np.inf)
    joint_excess = np.zeros(trials)

    inside = np.zeros(trials, dtype=int)
    done = np.full(trials, -1)
    obj_path = np.zeros(trials)
    rob_path = np.zeros(trials)
    pen = np.zeros(trials)
    viol = np.zeros(trials)
    switches = np.zeros(trials)
    force_tv = np.zeros(trials)
    force_sum = np.zeros(trials)
    prev_force = np.zeros(trials)
    prev_touch = np.zeros(trials, dtype=bool)
    lat = []
    frames = []
    renderer = mujoco.Renderer(m, 240, 320) if render else None
    state = np.stack([io.planar(d) for d in datas])
    tips = np.stack([io.tip(d) for d in datas]) if arm else None
    history = [state]
    pos_err = np.linalg.norm(state[:, :2] - goal_np[:, :2], axis=1)
    ang_err = np.abs(_wrap(state[:, 2] - goal_np[:, 2]))
    t_start = time.perf_counter()
    # the bar counts control steps up to the time limit; it ends where the last trial ends
    bar = tqdm(total=steps, desc=f"{task.name} / {planner_name}", unit="step", disable=not progress, leave=False)
    for k in range(steps):
        active = done < 0
        if not active.any():
            bar.total = k
            break
        bar.set_postfix_str(f"{int((done > 0).sum())}/{trials} at goal", refresh=False)
        bar.update(1)
        t0 = time.perf_counter()
        u = planner.act(torch.tensor(state, dtype=torch.float32, device=device), goal)
        u = u.detach().cpu().numpy().astype(np.float64)
        lat.append((time.perf_counter() - t0) * 1e3)
        for i, d in enumerate(datas):
            if not active[i]:
                d.ctrl[:] = 0
                continue
            d.ctrl[:] = u[i]
            for _ in range(n_sub):
                mujoco.mj_step(models[i], d)
            pp, po, f = io.contacts(d)
            pen[i] = max(pen[i], pp, po)
            if has_obstacles:
                co, ct = io.obstacle_clearance(d)
                clear_obj[i], clear_tool[i] = min(clear_obj[i], co), min(clear_tool[i], ct)
            touch = f > 1e-3
            switches[i] += touch != prev_touch[i]
            force_tv[i] += abs(f - prev_force[i])
            force_sum[i] += f
            prev_touch[i], prev_force[i] = touch, f
            v = d.qvel[io.pusher_dofs]
            viol[i] = max(viol[i], float(np.abs(v).max() - vmax), float(np.abs(u[i]).max() - vmax), 0.0)
            if arm:
                link_pen[i] = max(link_pen[i], io.link_table_penetration(d))
                joint_excess[i] = max(joint_excess[i], io.joint_limit_excess(d))
        new = np.stack([io.planar(d) for d in datas])
        obj_path += np.where(active, np.linalg.norm(new[:, :2] - state[:, :2], axis=1), 0)
        if arm:
            tips_new = np.stack([io.tip(d) for d in datas])
            rob_path += np.where(active, np.linalg.norm(tips_new - tips, axis=1), 0)
            tips = tips_new
        else:
            rob_path += np.where(active, np.linalg.norm(new[:, 3:] - state[:, 3:], axis=1), 0)
        state = new
        history.append(state)
        pos_err, ang_err = (e.numpy() for e in task.goal_error(state, goal_np))
        ok = task.at_goal(state, goal_np).numpy()
        inside = np.where(ok & active, inside + 1, 0)
        done = np.where(active & (inside >= hold), k + 1, done)
        if renderer is not None and k % 2 == 0:
            renderer.update_scene(datas[0], camera="top")
            frames.append(renderer.render().copy())
    bar.close()
    wall = time.perf_counter() - t_start
    lat = np.asarray(lat) if lat else np.zeros(1)
    records = []
    for i in range(trials):
        n = max(1, done[i] if done[i] > 0 else steps)
        records.append(dict(
            task=task.name, planner=planner_name, seed=seed, trial=i, goal=goal_np[i].tolist(),
            orientation_goal=bool(task.tolerance.orientation < math.pi), success=bool(done[i] > 0),
            # the goal was first entered hold steps before success was declared
            time_to_goal=float((done[i] - hold + 1) * task.dt) if done[i] > 0 else None,
            final_position_error=float(pos_err[i]), final_orientation_error=float(ang_err[i]),
            object_path_length=float(obj_path[i]), robot_path_length=float(rob_path[i]),
            peak_penetration=float(pen[i]), constraint_violation=float(viol[i]),
            contact_smoothness=dict(switches=int(switches[i]),
                                    force_variation=float(force_tv[i] / max(force_sum[i], 1e-9))),
            latency_ms_mean=float(lat.mean()), latency_ms_p95=float(np.percentile(lat, 95)),
            wall_time=float(wall), steps=int(n),
        ))
        if sim_perturb:
            records[-1]["sim"] = drawn[i]
        if has_obstacles:
            records[-1].update(obstacle_clearance=float(clear_obj[i]), pusher_obstacle_clearance=float(clear_tool[i]))
        if arm:
            records[-1].update(link_table_penetration=float(link_pen[i]), joint_limit_excess=float(joint_excess[i]))
    return records, np.stack(history), frames
