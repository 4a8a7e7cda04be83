"""Torch threads and OpenMP's wait policy for a batched MPPI step, alone and beside another torch job.

Each configuration runs in its own process (the wait policy is read when OpenMP starts); the
configurations are interleaved over ``--rounds`` so a slow spell of the machine hits them alike. Writes
the median step time per configuration and every time, with the run's metadata.

    python benchmarks/threads.py --json benchmarks/results/threads/threads.json
"""
from __future__ import annotations

import argparse
import itertools
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

STEP = r"""
import sys, time, torch
torch.set_num_threads(int(sys.argv[1]))
from torchcontact.tasks import load_task
from torchcontact.planners.factory import load_planner_config, make_planner
task = load_task(sys.argv[2])
p = make_planner(task, load_planner_config("mppi", robot=task.robot.kind))
B = int(sys.argv[3]); p.reset(B)
x = torch.tensor([task.start_state()] * B); g = torch.tensor([task.goal] * B)
p.act(x, g)
ts = []
for _ in range(int(sys.argv[4])):
    t = time.perf_counter(); p.act(x, g); ts.append(time.perf_counter() - t)
print(sorted(ts)[len(ts) // 2])
"""
BUSY = r"""
import sys, time, torch
torch.set_num_threads(2)
a = torch.randn(600, 600)
while True:
    a @ a
"""


def measure(threads: int, policy: str, task: str, batch: int, acts: int) -> float:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    env.pop("OMP_WAIT_POLICY", None)
    if policy != "default":
        env["OMP_WAIT_POLICY"] = policy
    out = subprocess.run([sys.executable, "-c", STEP, str(threads), task, str(batch), str(acts)], env=env,
                         capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from torchcontact.files import write_json
    from torchcontact.metadata import run_metadata

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default=str(Path(__file__).resolve().parents[1] / "configs/tasks/push_tee.yaml"))
    ap.add_argument("--batch", type=int, default=8, help="problems per MPPI call")
    ap.add_argument("--acts", type=int, default=4, help="timed control steps per process (median taken)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default="benchmarks/results/threads/threads.json")
    a = ap.parse_args(argv)
    configs = list(itertools.product(("idle", "beside a 2-thread torch job"), (1, 2), ("default", "PASSIVE")))
    times = {c: [] for c in configs}
    for r in range(a.rounds):
        for load in ("idle", "beside a 2-thread torch job"):
            busy = subprocess.Popen([sys.executable, "-c", BUSY]) if load != "idle" else None
            try:
                time.sleep(1.0 if busy else 0.0)
                for c in configs:
                    if c[0] == load:
                        times[c].append(measure(c[1], c[2], a.task, a.batch, a.acts))
                        print(f"round {r + 1}/{a.rounds} {load:>28}, {c[1]} thread(s), OMP_WAIT_POLICY {c[2]:>7}: "
                              f"{times[c][-1]:.3f} s", flush=True)
            finally:
                if busy:
                    busy.kill()
                    busy.wait()
    rows = [dict(load=c[0], threads=c[1], omp_wait_policy=c[2], median_s=statistics.median(v), times_s=v)
            for c, v in times.items()]
    print("\n| load | threads | OMP_WAIT_POLICY | median s per batched step |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['load']} | {r['threads']} | {r['omp_wait_policy']} | {r['median_s']:.3f} |")
    write_json(a.json, dict(meta=run_metadata(), task=a.task, batch=a.batch, samples=512, rows=rows))
    print(f"-> {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
