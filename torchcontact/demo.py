"""The main job: MPPI pushes a box to its goal in closed loop in MuJoCo (``main_mujoco``); and the
batched API in the torch model alone (``run``: one planner, several goals at once)."""
from __future__ import annotations

import math
import time

import torch
from tqdm import tqdm

from .dynamics import LimitSurface, PlanarPushing, Pusher
from .geometry import wrap_angle
from .planners import MPPI, MPPIConfig, PushingCostConfig, PushingObjective
from .sdf import Box2D

# The embedded default task: configs/tasks/push_box.yaml, so an installed package runs the demo.
DEFAULT_TASK = {
    "name": "push_box",
    "object": {"shape": "box", "size": [0.1, 0.1], "height": 0.05, "mass": 1.0, "friction": 0.5},
    "robot": {"kind": "pusher", "radius": 0.01, "friction": 0.3, "max_speed": 0.3},
    "start": {"object": [0.0, 0.0, 0.0], "robot": [-0.12, 0.0]},
    "goal": [0.3, 0.1, 0.5],
    "tolerance": {"position": 0.02, "orientation": 0.1},
    "time_limit": 20.0,
}
# the torch-model demo of the batched API: one planner, these goals at once
DEMO = dict(DEFAULT_TASK, goals=[[0.25, 0.0, 0.0], [0.2, 0.1, 0.3], [0.2, -0.1, -0.3], [0.3, 0.05, 0.0]],
            time_limit=12.0)


def build(task: dict = DEMO, num_samples: int = 512, seed: int = 0, device: str = "cpu"):
    o, r = task["object"], task["robot"]
    sdf = Box2D(o["size"])
    ls = LimitSurface(o["mass"], o["friction"], radius=math.hypot(*o["size"]) / 2)
    model = PlanarPushing(sdf, ls, Pusher.disk(r["radius"]), pusher_friction=r["friction"], dt=0.05,
                          max_speed=r["max_speed"])
    cfg = MPPIConfig(num_samples=num_samples, horizon=30, dt=0.05, temperature=0.1, noise_sigma=0.15,
                     u_min=-r["max_speed"], u_max=r["max_speed"], spline="linear", num_knots=6, iterations=2,
                     seed=seed, device=device)
    return model, MPPI(model, PushingObjective(model, PushingCostConfig()), cfg)


def run(task: dict = DEMO, num_samples: int = 512, seed: int = 0, device: str = "cpu", progress=True):
    """Closed loop in the torch model, all goals batched in one planner. Returns per-goal result dicts."""
    model, mppi = build(task, num_samples, seed, device)
    goals = torch.tensor(task["goals"], dtype=torch.float32, device=device)
    B = goals.shape[0]
    x = torch.tensor(task["start"]["object"] + task["start"]["robot"], dtype=torch.float32, device=device)
    x = x.expand(B, 5).clone()
    tol_p, tol_o = task["tolerance"]["position"], task["tolerance"]["orientation"]
    steps = int(round(task["time_limit"] / model.dt))
    done_at = torch.full((B,), -1)
    latencies = []
    for k in tqdm(range(steps), desc="closed loop", disable=not progress):
        t0 = time.perf_counter()
        with torch.no_grad():
            res = mppi.command(x, {"goal": goals})
        latencies.append(time.perf_counter() - t0)
        x = model.step(x, res.action)
        pos = (x[:, :2] - goals[:, :2]).norm(dim=-1)
        ang = wrap_angle(x[:, 2] - goals[:, 2]).abs()
        reached = ((pos < tol_p) & (ang < tol_o)).cpu()
        done_at = torch.where((done_at < 0) & reached, torch.tensor(k + 1), done_at)
        if bool((done_at >= 0).all()):
            break
    lat = torch.tensor(latencies) * 1e3
    results = []
    for b in range(B):
        results.append({
            "goal": [round(v, 3) for v in goals[b].tolist()],
            "success": bool(done_at[b] >= 0),
            "time_to_goal": float(done_at[b]) * model.dt if done_at[b] >= 0 else float("nan"),
            "final_position_error": float(pos[b]),
            "final_orientation_error": float(ang[b]),
        })
    return results, {"latency_ms_mean": float(lat.mean()), "latency_ms_p95": float(lat.quantile(0.95)),
                     "steps": len(latencies), "problems": B, "samples": num_samples}


def main_mujoco(out: str = "out/demo", trials: int = 1, seed: int = 0, device: str = "cpu") -> int:
    """push_box end to end: closed loop in MuJoCo, metrics printed, PNG and GIF written."""
    from pathlib import Path

    from .evaluate import records_table, validate, write_json
    from .metadata import run_metadata
    from .planners.factory import load_planner_config, resolved_config
    from .tasks import task_from_dict
    from .viz import plot_trajectory, write_gif

    task = task_from_dict(DEFAULT_TASK, "torchcontact.demo.DEFAULT_TASK")
    cfg = load_planner_config("mppi")
    resolved = resolved_config(task, cfg)
    print(f"{task.name}: push a {task.object.size[0]} m box from {list(task.start.object)} to {list(task.goal)} "
          f"with MPPI (K={resolved['mppi']['num_samples']}), verified in MuJoCo")
    records, history, frames = validate(task, cfg, trials, seed, render=True, device=device)
    print(records_table(records))
    o = Path(out)
    write_json(o / "results.json", dict(meta=run_metadata(resolved, task), records=records))
    n = int(records[0]["steps"]) + 1
    png = plot_trajectory(task, history[:n, 0], str(o / "push_box.png"), "push_box / mppi in MuJoCo", dt=task.dt)
    gif = write_gif(frames, str(o / "push_box.gif"), dt=2 * task.dt, goal=records[0]["goal"], states=history[::2, 0],
                    tolerance=(task.tolerance.position, task.tolerance.orientation)) if frames else None
    print(f"-> {o / 'results.json'}, {png}" + (f", {gif}" if gif else ""))
    return 0 if all(r["success"] for r in records) else 1
