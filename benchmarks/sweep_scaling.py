"""One fixed sweep run here and on a local Ray cluster of 1 and 2 workers: wall time, Ray's overhead at
1 worker against the local run, the speed-up at 2 workers, and whether every run gave the same records.

    python benchmarks/sweep_scaling.py --out benchmarks/results/sweep_scaling
    python benchmarks/sweep_scaling.py --tasks push_box --planners mppi --trials 4 --repeats 1 --out /tmp/scaling

Each run is a fresh process (``torchcontact bench ... --chunk C``), timed from its start to its exit,
so Python's start, Ray's start and the workers' imports are counted. ``local``: one process, one torch
thread. ``ray N``: a cluster of N CPUs started by that process, one chunk per worker at a time, one
torch thread each. Runs of one repeat follow each other, nothing else runs beside them; the figures are
medians over ``--repeats``. Writes ``OUT/scaling.json`` (the runs, with the machine) and
``OUT/scaling.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("push_box", "push_rectangle", "push_circle", "pull_circle", "push_star", "push_tee")
PLANNERS = ("mppi", "crisp-mppi")
VOLATILE = {"wall_time", "latency_ms_mean", "latency_ms_p95"}


def _driver(argv) -> int:
    """``--driver N OUT BENCH_ARGS...`` (internal): the bench on a fresh cluster of N CPUs."""
    sys.path.insert(0, str(ROOT))
    from torchcontact.cli import main
    from torchcontact.dispatch import ray_init

    ray_init(num_cpus=int(argv[0]))
    return main(argv[1:] + ["--ray"])


def run(mode: str, bench_args: list[str], out: Path) -> float:
    """Wall seconds of one bench run in ``mode`` ("local" or "ray:N") into ``out``."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if mode == "local":
        cmd = [sys.executable, "-m", "torchcontact"] + bench_args + ["--threads", "1", "--out", str(out)]
    else:
        cmd = [sys.executable, __file__, "--driver", mode.split(":")[1]] + bench_args + ["--out", str(out)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"sweep_scaling: {mode} failed:\n{p.stderr[-3000:]}")
    return wall


def records(out: Path) -> list[dict]:
    data = json.loads((out / "results.json").read_text())
    return [{k: v for k, v in r.items() if k not in VOLATILE} for r in data["records"]]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--driver"]:
        return _driver(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default=",".join(TASKS), help="task names in configs/tasks")
    ap.add_argument("--planners", default=",".join(PLANNERS))
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--chunk", type=int, default=2, help="trials per chunk (the unit a worker runs)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--modes", default="local,ray:1,ray:2")
    ap.add_argument("--out", default="benchmarks/results/sweep_scaling")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from torchcontact.files import writable_dir, write_json, write_text
    from torchcontact.metadata import run_metadata

    out = writable_dir(a.out)
    tasks = [str(ROOT / "configs" / "tasks" / f"{t}.yaml") for t in a.tasks.split(",")]
    bench_args = ["bench", *tasks, "--planner", *a.planners.split(","), "--trials", str(a.trials),
                  "--chunk", str(a.chunk)]
    modes = a.modes.split(",")
    walls = {m: [] for m in modes}
    same = True
    scratch = Path(tempfile.mkdtemp(prefix="sweep_scaling-"))
    try:
        reference = None
        for rep in range(a.repeats):
            for m in modes:
                folder = scratch / f"{m.replace(':', '')}_{rep}"
                walls[m].append(run(m, bench_args, folder))
                recs = records(folder)
                reference = recs if reference is None else reference
                same &= recs == reference
                print(f"repeat {rep + 1}/{a.repeats} {m}: {walls[m][-1]:.1f} s, records "
                      f"{'equal to the first run' if recs == reference else 'DIFFER from the first run'}", flush=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    med = {m: statistics.median(w) for m, w in walls.items()}
    meta = run_metadata()
    result = dict(meta=meta, sweep=dict(tasks=a.tasks.split(","), planners=a.planners.split(","), trials=a.trials,
                                        chunk=a.chunk, cells=len(tasks) * len(a.planners.split(","))),
                  walls_s=walls, median_s=med, records_equal=same)
    if "local" in med and "ray:1" in med:
        result["ray1_overhead"] = med["ray:1"] / med["local"] - 1
    if "ray:1" in med and "ray:2" in med:
        result["speedup_2_workers"] = med["ray:1"] / med["ray:2"]
    if "local" in med and "ray:2" in med:
        result["speedup_2_workers_vs_local"] = med["local"] / med["ray:2"]
    write_json(out / "scaling.json", result)
    lines = [f"# Sweep scaling\n\ncommit {meta['commit']}, {meta['machine']['cpu']} ({meta['machine']['cores']} cores), "
             f"torch {meta['versions']['torch']}, ray {meta['versions'].get('ray', '?')}, {meta['date']}\n",
             f"{len(tasks)} tasks x {len(a.planners.split(','))} planners x {a.trials} trials in chunks of {a.chunk}; "
             f"median of {a.repeats} runs each; records equal across every run: {'yes' if same else 'NO'}\n",
             "| run | wall s (median) | runs |", "|---|---|---|"]
    lines += [f"| {m} | {med[m]:.1f} | {', '.join(f'{w:.1f}' for w in walls[m])} |" for m in modes]
    if "ray1_overhead" in result:
        lines.append(f"\nRay at 1 worker against the local run: {100 * result['ray1_overhead']:+.1f} %")
    if "speedup_2_workers" in result:
        lines.append(f"Speed-up at 2 workers: {result['speedup_2_workers']:.2f}x against Ray at 1 worker, "
                     f"{result['speedup_2_workers_vs_local']:.2f}x against the local run")
    write_text(out / "scaling.md", "\n".join(lines) + "\n")
    print("\n".join(lines[2:]))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
