"""Shared set-up for the benchmarks: the planar push problem, machine description, timing."""
from __future__ import annotations

import math
import os
import platform
import statistics
import time

import torch

from torchcontact.dynamics import LimitSurface, PlanarPushing, Pusher
from torchcontact.planners import PushingCostConfig, PushingObjective
from torchcontact.evaluate import write_json  # noqa: F401  (atomic: temp file, then rename)
from torchcontact.sdf import Box2D


def push_problem(device="cpu"):
    """The seed's push box: a 0.1 m box, a 1.5 cm disk pusher at up to 0.3 m/s, dt = 0.05 s (1 sub-step)."""
    box = Box2D([0.1, 0.1])
    model = PlanarPushing(box, LimitSurface(1.0, 0.5, math.hypot(0.05, 0.05)), Pusher.disk(0.015),
                          pusher_friction=0.3, dt=0.05, max_speed=0.3)
    return model, PushingObjective(model, PushingCostConfig())


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads"


def median_ms(fns: dict, repeats: int, warmup: int = 2, sync=None) -> dict:
    """Median wall time (ms) of each callable. Runs are interleaved round-robin, so a slow spell
    of a shared machine hits every contender alike instead of biasing one of them."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            if sync:
                sync()
            t = time.perf_counter()
            fn()
            if sync:
                sync()
            times[k].append((time.perf_counter() - t) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def finish(rows, json_path=None):
    """The benchmarks' epilogue: print the machine, write the records atomically if asked, return them."""
    print(f"machine: {machine()}")
    if json_path:
        write_json(json_path, rows)
    return rows
