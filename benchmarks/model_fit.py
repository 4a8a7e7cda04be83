"""fit-model on every pusher task shape: held-out final position error before and after the fit.

    python benchmarks/model_fit.py --json benchmarks/results/model_fit/model_fit.json

Per task: ``--pushes`` pushes recorded in MuJoCo with ``--seed`` (0) are fitted, ``--heldout`` more with the
next seed are held out (the protocol of ``benchmarks/model_fidelity.py``: 1 s pushes at 0.05-0.2 m/s). The fit is
``fit-model``'s default: rho and friction, then the learned residual, kept if it lowers the out-of-bag
error; both models' held-out errors are reported. Writes a table and JSON with the run's metadata.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("push_box", "push_rectangle", "push_tee", "push_cube_with_cube", "push_circle", "push_ellipse", "push_lbracket",
         "push_pentagon")  # the last three from benchmarks/unseen_tasks/


def best_pair(task, held, n: int = 25) -> float:
    """mm: the lowest held-out mean final position error of any (rho, pusher friction) on an ``n x n`` grid
    (rho 0.25-4x the task's, friction 0.03-0.6, both log-spaced): about what no fit of these two can beat."""
    import numpy as np
    import torch

    base = task.planar_model()
    r, m = np.meshgrid(base.rho * np.exp(np.linspace(-1.4, 1.4, n)), np.geomspace(0.03, 0.6, n), indexing="ij")
    r, m = torch.tensor(r.ravel())[:, None], torch.tensor(m.ravel())[:, None]
    x0, u = torch.tensor(held.states()[:, 0]), torch.tensor(held.controls())
    with torch.no_grad():
        end = base.with_params(rho=r, pusher_friction=m).rollout(x0.expand(len(r), -1, -1), u.expand(len(r), -1, -1, -1))
    err = (end[..., -1, :2] - torch.tensor(held.object[:, -1, :2])).norm(dim=-1).mean(-1)
    return 1e3 * float(err.min())


def rollout_ms(task, res, samples: int = 1024, horizon: int = 30, runs: int = 5) -> tuple[float, float]:
    """ms: the median time of a float32 rollout of ``samples`` x ``horizon`` (one MPPI problem's) with the fitted
    rho and friction, without and with ``res``'s kept residual."""
    import statistics
    import time

    import torch

    plain = task.planar_model().with_params(rho=res.rho, pusher_friction=res.pusher_friction)
    x0 = torch.tensor(task.planar_start(), dtype=torch.float32).expand(1, samples, 5)
    u = 0.1 * torch.randn(1, samples, horizon, 2, generator=torch.Generator().manual_seed(0))
    out = []
    for m in (plain, plain.with_params(residual=res.residual_net)):
        times = []
        with torch.no_grad():
            for _ in range(runs + 1):
                t0 = time.perf_counter()
                m.rollout(x0, u)
                times.append(1e3 * (time.perf_counter() - t0))
        out.append(statistics.median(times[1:]))
    return out[0], out[1]


def table(rows) -> str:
    """The markdown table of ``rows``: held-out mean final position errors (mm) of the task file's model, the
    default fit (rho and friction), and ``--residual``'s model (kept or not), with the fitted values."""
    out = ["| task | task file's model (mm) | fitted rho, friction (mm) | --residual: kept? | --residual's model (mm) "
           "| the residual, kept or not (mm) | out-of-bag, without -> with (mm) | rho task -> fitted (mm) | "
           "friction task -> fitted | fit s with the residual | best pair on a grid (mm) | rollout 1024 x 30 "
           "without -> with the residual (ms) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ms = f"{r['rollout_ms']:.1f} -> {r['rollout_ms_residual']:.1f}" if "rollout_ms" in r else "-"
        out.append(f"| {r['task']} | {r['heldout_position_error_mm_before']:.1f} | "
                   f"**{r['heldout_position_error_mm_physical']:.1f}** | {r['residual']} | "
                   f"{r['heldout_position_error_mm_after']:.1f} | {r['heldout_position_error_mm_residual']:.1f} | "
                   f"{r['residual_oob_mm_physical']:.1f} -> {r['residual_oob_mm']:.1f} | {1e3 * r['rho_task']:.1f} -> "
                   f"{1e3 * r['rho']:.1f} | {r['pusher_friction_task']:.2f} -> {r['pusher_friction']:.2f} | "
                   f"{r['fit_seconds']:.1f} | {r['heldout_position_error_mm_best_pair']:.1f} | {ms} |")
    return "\n".join(out)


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
    ap.add_argument("--seed", type=int, default=0, help="seed of the fitted pushes; the held-out ones use seed + 1")
    ap.add_argument("--json", default="benchmarks/results/model_fit/model_fit.json")
    ap.add_argument("--table", metavar="JSON", help="only print the table of a finished run's JSON")
    a = ap.parse_args(argv)
    if a.table:
        import json

        print(table(json.loads(Path(a.table).read_text())["rows"]))
        return 0
    rows = []
    for name in a.tasks.split(","):
        path = ROOT / "configs" / "tasks" / f"{name}.yaml"
        task = load_task(path if path.exists() else ROOT / "benchmarks" / "unseen_tasks" / f"{name}.yaml")
        log, held = record(task, a.pushes, seed=a.seed), record(task, a.heldout, seed=a.seed + 1)
        res = fit(task, log, held, residual=True)
        rows.append(dict(task=name, **{k: v for k, v in res.record().items() if k != "losses"},
                         steps=len(res.losses), heldout_position_error_mm_best_pair=best_pair(task, held)))
        if res.residual_net is not None:
            rows[-1]["rollout_ms"], rows[-1]["rollout_ms_residual"] = rollout_ms(task, res)
        r = rows[-1]
        print(f"{name}: {r['heldout_position_error_mm_before']:.1f} -> {r['heldout_position_error_mm_after']:.1f} mm, "
              f"{r['heldout_orientation_error_deg_before']:.1f} -> {r['heldout_orientation_error_deg_after']:.1f} deg "
              f"held out, rho {1e3 * r['rho_task']:.1f} -> {1e3 * r['rho']:.1f} mm, mu {r['pusher_friction_task']:.2f} -> "
              f"{r['pusher_friction']:.2f}, residual {r['residual']} ({r['heldout_position_error_mm_physical']:.1f} mm "
              f"without, {r['heldout_position_error_mm_residual']:.1f} with), {r['fit_seconds']:.1f} s ({r['status']})",
              flush=True)
    print("\n" + table(rows))
    write_json(a.json, dict(meta=run_metadata(), pushes=a.pushes, heldout=a.heldout, seed=a.seed, rows=rows))
    print(f"-> {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
