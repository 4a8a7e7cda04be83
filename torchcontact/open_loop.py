"""Open-loop plans in the torch model, no simulation: ``mppi``'s rollout, ``crisp``'s contact plan,
``gcs``'s mode sequence, and for the hybrids (``crisp-mppi``, ``gcs-mppi``) MPPI's rollout with the
plan it follows (``crisp-ik``'s plan is CRISP's). Each result is a JSON-ready dict."""
from __future__ import annotations

import sys
import time

import numpy as np
import torch
from tqdm import tqdm

from ._checks import check_device
from .config import ConfigError, from_dict
from .planners.factory import PlannerConfig, crisp_plan_config, make_planner, plan_section
from .tasks import Task


def plan(tasks: list[Task], cfg: PlannerConfig, iterations: int = 20, device: str = "cpu",
         progress: bool = False) -> list[dict]:
    """One open-loop plan per task from its start to its goal. Tasks with the same object, robot,
    obstacles and dt share one batched call. ``iterations``: MPPI ``command`` calls (each runs the
    config's own iterations); CRISP and GCS run to their own stopping rules.

    Returns per task a dict with ``task``, ``planner``, ``kind`` (``mppi``, ``crisp`` or ``gcs``) and:
    MPPI (and the hybrids): ``states (T+1, nx)``, ``controls (T, nu)``, ``dt``, ``cost``, ``terms``,
    ``iterations``, ``solve_time`` s, ``batched_with``; the hybrids add ``reference``, the CRISP or GCS
    plan they follow (as the ``crisp`` and ``gcs`` planners return it)."""
    check_device(device)
    if cfg.name in ("crisp", "crisp-ik"):
        return _grouped(tasks, lambda group: _crisp_plans(group, cfg, progress))
    if cfg.name == "gcs":
        return [_gcs_plan(t, cfg, progress) for t in tasks]
    return _grouped(tasks, lambda group: _mppi_plans(group, cfg, iterations, device, progress))


def _grouped(tasks, fn) -> list[dict]:
    """``fn`` on each group of tasks that can share a planner, results back in the tasks' order."""
    groups: dict = {}
    for i, t in enumerate(tasks):
        groups.setdefault((repr(t.object), repr(t.robot), repr(t.obstacles), t.dt), []).append(i)
    out: list = [None] * len(tasks)
    for idx in groups.values():
        for i, r in zip(idx, fn([tasks[i] for i in idx])):
            out[i] = r
    return out


def _mppi_plans(tasks, cfg, iterations, device, progress) -> list[dict]:
    if iterations < 1:
        raise ConfigError(f"iterations must be >= 1, got {iterations}")
    planner = make_planner(tasks[0], cfg, device)
    mppi = planner.mppi
    x = torch.tensor([t.start_state() for t in tasks], dtype=torch.float32, device=device)
    goal = torch.tensor([list(t.goal) for t in tasks], dtype=torch.float32, device=device)
    planner.reset(len(tasks))
    t0 = time.perf_counter()
    hybrid = hasattr(planner, "reference")
    ctx = planner.context(x, goal)  # a hybrid makes its first CRISP or GCS plan here
    t_ref = time.perf_counter() - t0
    if hybrid and progress:
        kind = type(planner.reference).__name__.replace("Reference", "")
        print(f"{cfg.name}: first {kind} plan in {t_ref:.2f} s; MPPI follows it", file=sys.stderr, flush=True)
    with torch.no_grad():
        for _ in tqdm(range(iterations), desc=f"{cfg.name}: MPPI iterations", disable=not progress, leave=False):
            res = mppi.command(x, ctx, shift=False)
    elapsed = time.perf_counter() - t0
    out = []
    for j, t in enumerate(tasks):
        r = dict(task=t.name, planner=cfg.name, kind="mppi", states=res.states[j].tolist(),
                 controls=res.plan[j].tolist(), dt=planner.model.dt, cost=float(res.cost[j]),
                 terms={k: float(v[j]) for k, v in res.terms.items()}, iterations=iterations,
                 solve_time=elapsed, batched_with=len(tasks))
        if hybrid:
            ref = planner.reference
            r["reference"] = dict(ref.record(j), plan_time=t_ref)
        out.append(r)
    return out


def _crisp_plans(tasks, cfg, progress: bool = False) -> list[dict]:
    """CRISP's first plans from the tasks' starts, as crisp-mppi and crisp-ik make them (the same
    guesses, detours round obstacles, and frame), one batched solve."""
    from .planners.crisp_mppi import CRISPPlanConfig
    from .planners.reference import CRISPReference

    task = tasks[0]
    plan_cfg = crisp_plan_config(task, cfg) if cfg.name == "crisp" else from_dict(
        CRISPPlanConfig, plan_section(task, cfg), "planner", "crisp")
    ref = CRISPReference(task, plan_cfg, task.planar_model())
    ref.reset(len(tasks))
    x = torch.tensor([t.planar_start() for t in tasks], dtype=torch.float64)
    goal = torch.tensor([list(t.goal) for t in tasks], dtype=torch.float64)
    if progress:
        print(f"crisp: solving {len(tasks)} plan(s) of {plan_cfg.horizon} knots ({type(ref.source.nlp).__name__}) ...",
              file=sys.stderr, flush=True)
    ref.update(x, goal, task.dt)
    return [dict(task=t.name, planner=cfg.name, kind="crisp", **ref.record(j)) for j, t in enumerate(tasks)]


def _gcs_plan(task, cfg, progress) -> dict:
    from .planners.gcs import GCSConfig, GCSPlanner
    from .planners.gcs_mppi import gcs_plan_record

    if task.robot.kind != "pusher":
        raise ConfigError(f"the gcs planner plans for a disk pusher; task {task.name!r} has robot.kind "
                          f"{task.robot.kind!r}")
    planner = GCSPlanner.from_task(task, from_dict(GCSConfig, dict(cfg.gcs), "planner", "gcs"))
    p = planner.plan(np.asarray(task.start.object, dtype=np.float64), np.asarray(task.start.robot, dtype=np.float64),
                     np.asarray(task.goal, dtype=np.float64), progress=progress)
    return dict(task=task.name, planner=cfg.name, kind="gcs", **gcs_plan_record(p))
