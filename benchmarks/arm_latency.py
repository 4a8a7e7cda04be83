"""Planner latency per control step for the xArm6 (one problem, as a 20 Hz closed loop runs it).

    python benchmarks/arm_latency.py [--steps 80] [--planners torchcontact/configs/planners/xarm6-mppi.yaml,...]
        [--threads 1,2] [--set KEY=VALUE ...] [--json out.json]

Each planner drives the torch model of ``configs/tasks/xarm6_push_cube.yaml`` from its start for
``--steps`` control steps (the first 3 calls are warm-up, not timed); reported: the median and 95th
percentile of ``planner.act`` per step. crisp planners include their CRISP re-plans in the steps
that make them. ``--set`` overrides planner fields as ``torchcontact bench --set`` does (for
example ``--set mppi.compile=true --set crisp.replan_async=true``); a compiled planner's first call
compiles (minutes cold) and is one of the untimed warm-up calls.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import finish  # noqa: E402

from torchcontact.planners.factory import load_planner_config, make_planner  # noqa: E402
from torchcontact.tasks import load_task  # noqa: E402


def run(task, planner_name, steps, threads, overrides=()):
    torch.set_num_threads(threads)
    planner = make_planner(task, load_planner_config(planner_name, list(overrides)))
    x = torch.tensor([task.start_state()])
    goal = torch.tensor([task.goal])
    planner.reset(1)
    lat = []
    for k in range(steps + 3):
        t = time.perf_counter()
        u = planner.act(x, goal)
        if k >= 3:
            lat.append(1e3 * (time.perf_counter() - t))
        x = planner.model.step(x, u)
    return dict(planner=planner_name, threads=threads, steps=steps, overrides=list(overrides),
                ms_median=float(np.median(lat)),
                ms_p95=float(np.percentile(lat, 95)), ms_max=float(np.max(lat)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="configs/tasks/xarm6_push_cube.yaml")
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--planners", default="torchcontact/configs/planners/xarm6-mppi.yaml,crisp-ik,torchcontact/configs/planners/xarm6-crisp-mppi.yaml")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    task = load_task(a.task)
    rows = []
    for p in a.planners.split(","):
        for th in (int(v) for v in a.threads.split(",")):
            r = run(task, p, a.steps, th, a.set)
            rows.append(r)
            print(f"{p:45s} threads {th}  median {r['ms_median']:7.1f} ms  p95 {r['ms_p95']:7.1f} ms  "
                  f"max {r['ms_max']:7.1f} ms", flush=True)
    return finish(rows, a.json)


if __name__ == "__main__":
    main()
