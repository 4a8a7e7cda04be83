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
                    sim_perturb: dict | None = None, trial_ids=None):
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
    records as ``sim``. ``trial_ids``: the trials of the ``trials``-trial run to run here (default all),
    each with the start, goal, scene and planner seed it has in the whole run, so a run split into parts
    (:func:`chunks`) gives the whole run's records; their ``trial`` is the index in the whole run."""
    import mujoco

    ids = _check_ids(trial_ids, trials)
    goal_np = _goals(task, trials, goals)[ids]
    worlds = _Worlds(task, trials, seed, starts, sim_perturb, ids)
    trials = len(ids)
    planner.reset(trials, seeds=[seed * 1000 + int(i) for i in ids])
    goal = torch.tensor(goal_np, dtype=torch.float32, device=device)
    steps = int(round(task.time_limit / task.dt))
    hold = int(math.ceil(HOLD_S / task.dt))
    metrics = _Metrics(trials)
    inside = np.zeros(trials, dtype=int)
    done = np.full(trials, -1)  # the control step at which each trial succeeded; -1 while running
    frames = []
    renderer = mujoco.Renderer(worlds.model, 240, 320) if render else None
    history = [worlds.state]
    pos_err = np.linalg.norm(worlds.state[:, :2] - goal_np[:, :2], axis=1)
    ang_err = np.abs(_wrap(worlds.state[:, 2] - goal_np[:, 2]))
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
        u = planner.act(torch.tensor(worlds.state, dtype=torch.float32, device=device), goal)
        u = u.detach().cpu().numpy().astype(np.float64)
        metrics.latency.append((time.perf_counter() - t0) * 1e3)
        before, tips = worlds.state, worlds.tips
        worlds.step(u, active, metrics)
        metrics.paths(before, tips, worlds, active)
        history.append(worlds.state)
        pos_err, ang_err = (e.numpy() for e in task.goal_error(worlds.state, goal_np))
        ok = task.at_goal(worlds.state, goal_np).numpy()
        inside = np.where(ok & active, inside + 1, 0)
        done = np.where(active & (inside >= hold), k + 1, done)
        if renderer is not None and k % 2 == 0:
            renderer.update_scene(worlds.datas[0], camera="top")
            frames.append(renderer.render().copy())
    bar.close()
    wall = time.perf_counter() - t_start
    records = metrics.records(task, planner_name, seed, goal_np, done, steps, hold, pos_err, ang_err, wall,
                              worlds.drawn if sim_perturb else None, bool(task.obstacles), worlds.arm, ids)
    return records, np.stack(history), frames


def chunks(trials: int, size: int) -> list[list[int]]:
    """The trial indices ``0..trials-1`` cut into consecutive parts of at most ``size``."""
    if size < 1:
        raise ValueError(f"chunk size must be >= 1, got {size}")
    return [list(range(a, min(a + size, trials))) for a in range(0, trials, size)]


def _check_ids(trial_ids, trials: int) -> np.ndarray:
    """``trial_ids`` as distinct int indices in ``[0, trials)``, or all of them; a ValueError otherwise."""
    if trial_ids is None:
        return np.arange(trials)
    ids = np.asarray(trial_ids)
    if ids.ndim != 1 or len(ids) == 0 or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"trial_ids: expected a non-empty list of trial indices, got {trial_ids!r}")
    if ids.min() < 0 or ids.max() >= trials or len(set(ids.tolist())) != len(ids):
        raise ValueError(f"trial_ids: expected distinct indices in [0, {trials}), got {ids.tolist()}")
    return ids


def _goals(task: Task, trials: int, goals) -> np.ndarray:
    """The trials' goals ``(trials, 3)``: the task's in every trial, or ``goals`` checked."""
    if goals is None:
        return make_goals(task, trials)
    out = check_goals(task, goals)
    if len(out) != trials:
        raise ValueError(f"goals: expected one per trial ({trials}), got {len(out)}")
    return out


class _Worlds:
    """One MuJoCo world per trial (the task's scene, or each trial's perturbed one), stepped in lockstep;
    ``state (trials, 5)`` planar states read from them, ``tips (trials, 2)`` the arm's tip."""

    def __init__(self, task: Task, trials: int, seed: int, starts, sim_perturb, ids: np.ndarray):
        import mujoco

        from .perturb import perturbed_tasks

        scene_tasks, drawn = perturbed_tasks(task, trials, sim_perturb or {}, seed)
        scene_tasks, self.drawn = [scene_tasks[i] for i in ids], [drawn[i] for i in ids]
        self.model = build_scene(task).model()
        self.models = [build_scene(t).model() for t in scene_tasks] if sim_perturb else [self.model] * len(ids)
        self.datas = [mujoco.MjData(mi) for mi in self.models]
        self.arm = task.robot.kind == "xarm6"
        self.io = ArmSimState(self.model, task) if self.arm else SimState(self.model, task)
        starts = perturbed_starts(task, trials, seed) if starts is None else _check_starts(task, starts, trials)
        starts = starts[ids]
        for d, s, mi in zip(self.datas, starts, self.models):
            self.io.set_planar(d, s)
            mujoco.mj_forward(mi, d)
        self.n_sub = max(1, round(task.dt / TIMESTEP))
        self.vmax = task.robot.joint_speed if self.arm else task.robot.max_speed
        self.obstacles = bool(task.obstacles)
        self.state = np.stack([self.io.planar(d) for d in self.datas])
        self.tips = np.stack([self.io.tip(d) for d in self.datas]) if self.arm else None

    def step(self, u: np.ndarray, active: np.ndarray, metrics: "_Metrics") -> None:
        """One control step: ``u (trials, nu)`` applied in the active trials (zero in the others), their
        contacts, clearances and speeds recorded in ``metrics``, the states read again."""
        import mujoco

        io = self.io
        for i, d in enumerate(self.datas):
            if not active[i]:
                d.ctrl[:] = 0
                continue
            d.ctrl[:] = u[i]
            for _ in range(self.n_sub):
                mujoco.mj_step(self.models[i], d)
            metrics.contact(i, *io.contacts(d))
            if self.obstacles:
                metrics.clearance(i, *io.obstacle_clearance(d))
            v = d.qvel[io.pusher_dofs]
            metrics.violation[i] = max(metrics.violation[i], float(np.abs(v).max() - self.vmax),
                                       float(np.abs(u[i]).max() - self.vmax), 0.0)
            if self.arm:
                metrics.link_pen[i] = max(metrics.link_pen[i], io.link_table_penetration(d))
                metrics.joint_excess[i] = max(metrics.joint_excess[i], io.joint_limit_excess(d))
        self.state = np.stack([io.planar(d) for d in self.datas])
        if self.arm:
            self.tips = np.stack([io.tip(d) for d in self.datas])


class _Metrics:
    """What a trial's record reports, accumulated per control step: penetration, speed violations,
    contact switches and force variation, clearances, path lengths and the planner's latency."""

    def __init__(self, trials: int):
        z = lambda: np.zeros(trials)  # noqa: E731
        self.pen, self.violation, self.switches = z(), z(), z()
        self.force_tv, self.force_sum, self.prev_force = z(), z(), z()
        self.prev_touch = np.zeros(trials, dtype=bool)
        self.obj_path, self.rob_path, self.link_pen, self.joint_excess = z(), z(), z(), z()
        # the seed's clearance margin acts only near obstacles: its effect is read as the closest approach
        self.clear_obj, self.clear_tool = np.full(trials, np.inf), np.full(trials, np.inf)
        self.latency: list[float] = []

    def contact(self, i: int, pen_pusher: float, pen_obstacle: float, force: float) -> None:
        self.pen[i] = max(self.pen[i], pen_pusher, pen_obstacle)
        touch = force > 1e-3
        self.switches[i] += touch != self.prev_touch[i]
        self.force_tv[i] += abs(force - self.prev_force[i])
        self.force_sum[i] += force
        self.prev_touch[i], self.prev_force[i] = touch, force

    def clearance(self, i: int, obj: float, tool: float) -> None:
        self.clear_obj[i], self.clear_tool[i] = min(self.clear_obj[i], obj), min(self.clear_tool[i], tool)

    def paths(self, before: np.ndarray, tips_before, worlds: _Worlds, active: np.ndarray) -> None:
        """The object's and the robot's (pusher's or tip's) path lengths over the last step."""
        new = worlds.state
        self.obj_path += np.where(active, np.linalg.norm(new[:, :2] - before[:, :2], axis=1), 0)
        if worlds.arm:
            self.rob_path += np.where(active, np.linalg.norm(worlds.tips - tips_before, axis=1), 0)
        else:
            self.rob_path += np.where(active, np.linalg.norm(new[:, 3:] - before[:, 3:], axis=1), 0)

    def records(self, task, planner_name, seed, goal_np, done, steps, hold, pos_err, ang_err, wall, drawn,
                obstacles: bool, arm: bool, ids) -> list[dict]:
        lat = np.asarray(self.latency) if self.latency else np.zeros(1)
        out = []
        for i in range(len(done)):
            n = max(1, done[i] if done[i] > 0 else steps)
            out.append(dict(
                task=task.name, planner=planner_name, seed=seed, trial=int(ids[i]), goal=goal_np[i].tolist(),
                orientation_goal=bool(task.tolerance.orientation < math.pi), success=bool(done[i] > 0),
                # the goal was first entered hold steps before success was declared
                time_to_goal=float((done[i] - hold + 1) * task.dt) if done[i] > 0 else None,
                final_position_error=float(pos_err[i]), final_orientation_error=float(ang_err[i]),
                object_path_length=float(self.obj_path[i]), robot_path_length=float(self.rob_path[i]),
                peak_penetration=float(self.pen[i]), constraint_violation=float(self.violation[i]),
                contact_smoothness=dict(switches=int(self.switches[i]),
                                        force_variation=float(self.force_tv[i] / max(self.force_sum[i], 1e-9))),
                latency_ms_mean=float(lat.mean()), latency_ms_p95=float(np.percentile(lat, 95)),
                wall_time=float(wall), steps=int(n),
            ))
            if drawn is not None:
                out[-1]["sim"] = drawn[i]
            if obstacles:
                out[-1].update(obstacle_clearance=float(self.clear_obj[i]),
                               pusher_obstacle_clearance=float(self.clear_tool[i]))
            if arm:
                out[-1].update(link_table_penetration=float(self.link_pen[i]),
                               joint_limit_excess=float(self.joint_excess[i]))
        return out
