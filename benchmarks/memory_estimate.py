"""MPPI's memory estimate against the measured peak memory of one real update, on every task file.

    python benchmarks/memory_estimate.py --out benchmarks/results/memory_estimate

For each task, a fresh process builds the shipped mppi planner with ``num_samples`` K (and
``sample_chunk`` where given), runs one update for 1 problem, then one for B problems, and reports the
growth of its peak resident memory (``ru_maxrss``) during the second next to
``MPPI.memory_estimate`` for B problems. The check that refuses a batch (``bench``, ``validate``,
``MPPI.command``) compares that estimate with the device's memory. Writes ``OUT/memory.json`` (rows and
the run's metadata) and ``OUT/memory.md``.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASES = ((2048, 16, None), (8192, 16, None), (8192, 16, 512))  # (num_samples, batch, sample_chunk)


def _measure(task: str, k: int, b: int, chunk: int | None) -> dict:
    """One case in this process: ``{"measured_mib", "estimate_mib", "refused"}`` (a case the check refuses, as
    more than this machine's memory, is not run: ``measured_mib`` None)."""
    import resource

    import torch

    from torchcontact.planners.factory import PlannerConfig, make_planner
    from torchcontact.tasks import load_task

    torch.set_num_threads(1)
    t = load_task(task)
    mppi = {"num_samples": k} | ({"sample_chunk": chunk} if chunk else {})
    p = make_planner(t, PlannerConfig(mppi=mppi))
    s = torch.tensor(t.start_state(), dtype=torch.float32).expand(b, -1).clone()
    g = torch.tensor(t.goal, dtype=torch.float32).expand(b, -1).clone()
    p.reset(1)
    p.act(s[:1], g[:1])
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    p.reset(b)
    estimate = p.mppi.memory_estimate(s, p.context(s, g)) / 2**20
    try:
        p.act(s, g)
    except ValueError as e:
        if "GiB" not in str(e):
            raise
        return dict(measured_mib=None, estimate_mib=estimate, refused=True)
    grew = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024  # KiB on Linux
    return dict(measured_mib=grew / 2**20, estimate_mib=estimate, refused=False)


def write_table(out: Path, meta: dict, rows: list) -> str:
    """``OUT/memory.md`` from the rows and the run's metadata; returns its last line."""
    from torchcontact.files import write_text

    ratios = [r["ratio"] for r in rows if not r["refused"]]
    lines = [f"MPPI's memory estimate against the measured growth of peak RSS in one update "
             f"(commit {meta['commit']}, {meta['machine']['cpu']}, {meta['machine']['cores']} cores, one torch "
             f"thread; `python benchmarks/memory_estimate.py`).",
             "", "| task | K | B | sample_chunk | measured MiB | estimate MiB | measured / estimate |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['task']} | {r['num_samples']} | {r['batch']} | {r['sample_chunk'] or '-'} | "
              + (f"refused: over this machine's {meta['memory_gib']:.1f} GiB | {r['estimate_mib']:.0f} | - |"
                 if r["refused"] else f"{r['measured_mib']:.0f} | {r['estimate_mib']:.0f} | {r['ratio']:.2f} |")
              for r in rows]
    lines += ["", f"measured / estimate: median {statistics.median(ratios):.2f}, range {min(ratios):.2f} - "
                  f"{max(ratios):.2f} over {len(ratios)} cases run; {len(rows) - len(ratios)} refused by the "
                  f"check before they ran"]
    write_text(out / "memory.md", "\n".join(lines) + "\n")
    return lines[-1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/results/memory_estimate")
    ap.add_argument("--table", action="store_true", help="rewrite OUT/memory.md from OUT/memory.json")
    ap.add_argument("--one", nargs=4, help=argparse.SUPPRESS)  # internal: TASK K B CHUNK in a fresh process
    a = ap.parse_args(argv)
    if a.one:
        task, k, b, chunk = a.one
        print(json.dumps(_measure(task, int(k), int(b), int(chunk) or None)))
        return 0
    sys.path.insert(0, str(ROOT))
    import torch

    from torchcontact.files import writable_dir, write_json
    from torchcontact.metadata import run_metadata
    from torchcontact.planners.memory import device_memory

    if a.table:
        data = json.loads((Path(a.out) / "memory.json").read_text())
        print(write_table(Path(a.out), data["meta"], data["rows"]))
        return 0
    out = writable_dir(a.out)  # checked before the runs
    rows = []
    env = dict(os.environ, OMP_NUM_THREADS="1")
    for path in sorted(glob.glob(str(ROOT / "configs" / "tasks" / "*.yaml"))):
        for k, b, chunk in CASES:
            p = subprocess.run([sys.executable, __file__, "--one", path, str(k), str(b), str(chunk or 0)],
                               capture_output=True, text=True, env=env, check=True)
            r = dict(task=Path(path).stem, num_samples=k, batch=b, sample_chunk=chunk,
                     **json.loads(p.stdout.strip().splitlines()[-1]))
            r["ratio"] = None if r["refused"] else r["measured_mib"] / r["estimate_mib"]
            rows.append(r)
            got = "refused, not run" if r["refused"] else f"measured {r['measured_mib']:7.0f} MiB"
            print(f"{r['task']:<22} K={k:<5} B={b} chunk={chunk or '-':<4} {got}, estimate {r['estimate_mib']:7.0f} MiB"
                  + ("" if r["refused"] else f" ({r['ratio']:.2f}x)"), flush=True)
    meta = run_metadata()
    meta["memory_gib"] = device_memory(torch.device("cpu")) / 2**30
    write_json(out / "memory.json", dict(meta=meta, rows=rows))
    print(write_table(out, meta, rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
