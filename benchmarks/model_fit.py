"""fit-model on every pusher task shape: held-out final position error before and after the fit.

    python benchmarks/model_fit.py --json benchmarks/results/model_fit/model_fit.json

Per task: ``--pushes`` pushes recorded in MuJoCo with seed 0 are fitted, ``--heldout`` more with seed 1
are held out (the protocol of ``benchmarks/model_fidelity.py``: 1 s pushes at 0.05-0.2 m/s). Writes a
table and JSON with the run's metadata.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("push_box", "push_rectangle", "push_tee", "push_cube_with_cube", "push_circle")


def main(argv=None) -> int:
    sys.path.insert(0, str(ROOT))
    from torchcontact.files import write_json
    from torchcontact.metadata import run_metadata
    from torchcontact.sysid import fit, record
    from torchcontact.tasks import load_task

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pushes", type=int, default=50)
    ap.add_argument("--heldout", type=int, default=30)
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--json", default="benchmarks/results/model_fit/model_fit.json")
    a = ap.parse_args(argv)
    rows = []
    for name in a.tasks.split(","):
        task = load_task(ROOT / "configs" / "tasks" / f"{name}.yaml")
        log, held = record(task, a.pushes, seed=0), record(task, a.heldout, seed=1)
        res = fit(task, log, held)
        rows.append(dict(task=name, **{k: v for k, v in dataclasses.asdict(res).items() if k != "losses"},
                         steps=len(res.losses)))
        r = rows[-1]
        print(f"{name}: {r['heldout_position_error_mm_before']:.1f} -> {r['heldout_position_error_mm_after']:.1f} mm, "
              f"{r['heldout_orientation_error_deg_before']:.1f} -> {r['heldout_orientation_error_deg_after']:.1f} deg "
              f"held out, rho {1e3 * r['rho_task']:.1f} -> {1e3 * r['rho']:.1f} mm, mu {r['pusher_friction_task']:.2f} -> "
              f"{r['pusher_friction']:.2f}, {r['fit_seconds']:.1f} s ({r['status']})", flush=True)
    print("\n| task | held-out final position error, task file's model -> fitted: mean (mm) | median (mm) | "
          "orientation error (deg) | rho task -> fitted (mm) | pusher friction task -> fitted | fit s | status |\n"
          "|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['heldout_position_error_mm_before']:.1f} -> {r['heldout_position_error_mm_after']:.1f} | "
              f"{r['heldout_position_error_mm_median_before']:.1f} -> {r['heldout_position_error_mm_median_after']:.1f} | "
              f"{r['heldout_orientation_error_deg_before']:.1f} -> {r['heldout_orientation_error_deg_after']:.1f} | "
              f"{1e3 * r['rho_task']:.1f} -> {1e3 * r['rho']:.1f} | {r['pusher_friction_task']:.2f} -> "
              f"{r['pusher_friction']:.2f} | {r['fit_seconds']:.1f} | {r['status']} |")
    write_json(a.json, dict(meta=run_metadata(), pushes=a.pushes, heldout=a.heldout, rows=rows))
    print(f"-> {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
