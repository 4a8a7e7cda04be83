"""The three things a user does after planning: an open-loop plan, closed-loop validation in
MuJoCo, and benchmarks over tasks x planners x parameter values. Results are written atomically."""
from __future__ import annotations

import itertools
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from .config import ConfigError
from .planners.factory import PlannerConfig, load_planner_config, make_planner
from .tasks import Task


def write_json(path, obj) -> None:
    """Write to a temporary file beside ``path`` and rename: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False, suffix=".tmp") as f:
        json.dump(obj, f, indent=1)
        tmp = f.name
    os.chmod(tmp, 0o644)  # NamedTemporaryFile makes it private
    os.replace(tmp, path)


def write_text(path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False, suffix=".tmp") as f:
        f.write(text)
        tmp = f.name
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def plan(tasks: list[Task], cfg: PlannerConfig, iterations: int = 20, device: str = "cpu") -> list[dict]:
    """Open-loop plans in the torch model, no simulation. Tasks with the same object and robot share
    one batched planner call. Returns per task: states ``(T+1, 5)``, controls ``(T, 2)``, and stats."""
    groups: dict = {}
    for i, t in enumerate(tasks):
        key = (repr(t.object), repr(t.robot), repr(t.obstacles), t.dt)
        groups.setdefault(key, []).append(i)
    out: list = [None] * len(tasks)
    for idx in groups.values():
        planner = make_planner(tasks[idx[0]], cfg, device)
        mppi = planner.mppi
        x = torch.tensor([tasks[i].start_state() for i in idx], dtype=torch.float32, device=device)
        goal = torch.tensor([list(tasks[i].goal) for i in idx], dtype=torch.float32, device=device)
        mppi.reset(len(idx))
        t0 = time.perf_counter()
        with torch.no_grad():
            for _ in range(iterations):
                res = mppi.command(x, {"goal": goal}, shift=False)
        elapsed = time.perf_counter() - t0
        for j, i in enumerate(idx):
            out[i] = dict(task=tasks[i].name, planner=cfg.name, states=res.states[j].tolist(),
                          controls=res.plan[j].tolist(), cost=float(res.cost[j]),
                          terms={k: float(v[j]) for k, v in res.terms.items()}, iterations=iterations,
                          solve_time=elapsed, batched_with=len(idx))
    return out


def validate(task: Task, cfg: PlannerConfig, trials: int = 20, seed: int = 0, render: bool = False,
             progress: bool = True, device: str = "cpu", goals: str = "task"):
    """Closed loop in MuJoCo: ``(records, history, frames)``; see ``sim.runner.run_closed_loop``.
    ``goals``: "task" (the task's goal in every trial) or "around" (``sim.goals.goals_around``: the
    goal turned about the start, a different direction per trial)."""
    from .sim.goals import make_goals
    from .sim.runner import run_closed_loop

    per_trial = None if goals == "task" else make_goals(task, trials, goals)  # checked by run_closed_loop
    planner = make_planner(task, cfg, device)
    return run_closed_loop(task, planner, cfg.name, trials=trials, seed=seed, render=render, progress=progress,
                           device=device, goals=per_trial)


def summarize(records: list[dict], keys=("task", "planner")) -> list[dict]:
    """Per group: success rate and medians of the metrics."""
    groups: dict = {}
    for r in records:
        groups.setdefault(tuple(r.get(k) for k in keys), []).append(r)
    rows = []
    for key, rs in groups.items():
        med = lambda f: statistics.median([r[f] for r in rs if r.get(f) is not None]) if any(r.get(f) is not None for r in rs) else None  # noqa: E731
        row = dict(zip(keys, key), trials=len(rs), success_rate=sum(r["success"] for r in rs) / len(rs),
                   time_to_goal=med("time_to_goal"), final_position_error=med("final_position_error"),
                   final_orientation_error=med("final_orientation_error"),
                   peak_penetration=med("peak_penetration"), latency_ms_p95=med("latency_ms_p95"),
                   object_path_length=med("object_path_length"), robot_path_length=med("robot_path_length"),
                   latency_ms_mean=med("latency_ms_mean"))
        if any("obstacle_clearance" in r for r in rs):  # tasks with obstacles: the worst trial matters
            row.update(obstacle_clearance=med("obstacle_clearance"),
                       obstacle_clearance_min=min(r["obstacle_clearance"] for r in rs),
                       pusher_obstacle_clearance_min=min(r["pusher_obstacle_clearance"] for r in rs))
        rows.append(row)
    return rows


def summary_markdown(rows: list[dict], keys) -> str:
    cols = list(keys) + ["trials", "success_rate", "time_to_goal", "final_position_error", "final_orientation_error",
                         "peak_penetration", "latency_ms_p95"]
    if any("obstacle_clearance" in r for r in rows):
        cols += ["obstacle_clearance", "obstacle_clearance_min", "pusher_obstacle_clearance_min"]
    fmt = lambda v: "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(f"{100 * r[c]:.0f} %" if c == "success_rate" else fmt(r.get(c)) for c in cols) + " |")
    note = " `_min`: the worst trial's closest approach to an obstacle (< 0: overlap)." if "obstacle_clearance" in cols else ""
    return ("\n".join(lines) + "\n\nMedians over trials (time to goal over successful trials)." + note
            + " Units: s, m, rad, ms.\n")


def parse_sweeps(items) -> list[tuple[str, list]]:
    """``["mppi.num_samples=128,512"]`` -> ``[("mppi.num_samples", [128, 512])]`` (YAML-parsed values)."""
    import yaml

    out = []
    for it in items or ():
        if "=" not in it:
            raise ConfigError(f"--set: expected KEY=V1,V2,..., got {it!r}")
        k, v = it.split("=", 1)
        out.append((k.strip(), [yaml.safe_load(x) for x in v.split(",")]))
    return out


def bench(tasks: list[Task], planners: list[str], trials: int, seed: int, out: str, sweeps=(), device="cpu",
          progress=True, goals: str = "task") -> list[dict]:
    """Every task x planner x combination of swept values. Writes ``results.json``, ``summary.md``,
    ``latency.png`` (planner latency per control step) and, per swept parameter, ``success_vs_<param>.png``.
    ``goals``: as in :func:`validate`."""
    sweeps = parse_sweeps(sweeps)
    names = [k for k, _ in sweeps]
    records = []
    combos = list(itertools.product(*[v for _, v in sweeps])) or [()]
    outdir = Path(out)
    for task in tasks:
        for pname in planners:
            for combo in combos:
                ov = [f"{k}={v}" for k, v in zip(names, combo)]
                cfg = load_planner_config(pname, ov)
                recs, _, _ = validate(task, cfg, trials, seed, progress=progress, device=device, goals=goals)
                for r in recs:
                    r.update({k: v for k, v in zip(names, combo)})
                records.extend(recs)
                write_json(outdir / "results.json", records)  # partial results survive an interruption
    keys = ("task", "planner") + tuple(names)
    rows = summarize(records, keys)
    write_text(outdir / "summary.md", f"# Benchmark\n\n{summary_markdown(rows, keys)}")
    from .viz import plot_latency

    plot_latency(summarize(records, ("task", "planner")), str(outdir / "latency.png"))
    for k in names:
        plot_sweeps(records, k, outdir)
    return records


def plot_sweeps(records: list[dict], param: str, outdir) -> None:
    """``success_vs_<param>.png`` and, for tasks with obstacles, ``obstacle_clearance_vs_<param>.png`` (the
    worst trial's closest approach) from records that carry ``param``."""
    from .viz import plot_sweep

    rows = summarize(records, ("task", "planner", param))
    name = param.replace(".", "_")
    plot_sweep(rows, param, str(Path(outdir) / f"success_vs_{name}.png"))
    clear = [r for r in rows if "obstacle_clearance_min" in r]
    if clear:
        plot_sweep(clear, param, str(Path(outdir) / f"obstacle_clearance_vs_{name}.png"), metric="obstacle_clearance_min",
                   ylabel="worst trial's closest approach to an obstacle (mm)", scale=1e3, ylim=None)
