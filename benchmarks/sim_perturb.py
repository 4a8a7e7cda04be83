"""Planners in a MuJoCo world that differs from their model: the task's model against a fitted one.

    python benchmarks/sim_perturb.py --planners mppi --tasks push_box,push_tee --trials 20 \
        --json benchmarks/results/sim_perturb/sim_perturb.json

Per task and planner, three closed-loop runs of ``--trials`` trials (goals around the start): the task's
world; every trial's world perturbed by ``--perturb`` (frictions +-30 % by default) with the task file's
model; the same worlds with the model fitted by ``fit-model`` to 50 pushes recorded in worlds drawn
from the same ranges (another seed). Writes success (with its Wilson interval) and median time to goal.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    sys.path.insert(0, str(ROOT))
    import yaml

    from torchcontact.evaluate import validate, wilson_interval, write_json
    from torchcontact.metadata import run_metadata
    from torchcontact.planners.factory import load_planner_config
    from torchcontact.model_params import save_params
    from torchcontact.sysid import fit, record
    from torchcontact.tasks import load_task

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planners", default="mppi")
    ap.add_argument("--tasks", default="push_box,push_rectangle,push_tee,push_circle")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--perturb", default="friction=0.3,pusher_friction=0.3")
    ap.add_argument("--json", default="benchmarks/results/sim_perturb/sim_perturb.json")
    ap.add_argument("--table", nargs="+", metavar="JSON", help="print one table of these runs' rows and stop")
    a = ap.parse_args(argv)
    if a.table:
        import json

        rows, commits = [], []
        for f in a.table:
            d = json.loads(Path(f).read_text())
            rows += d["rows"]
            commits.append(d["meta"]["commit"][:10])
        print(f"commits {', '.join(commits)}\n")
        _print_table(rows)
        return 0
    rows = []
    tmp = Path(tempfile.mkdtemp())
    for name in a.tasks.split(","):
        path = ROOT / "configs" / "tasks" / f"{name}.yaml"
        task = load_task(path)
        res = fit(task, record(task, 50, seed=100, sim_perturb=a.perturb), record(task, 20, seed=101,
                                                                               sim_perturb=a.perturb))
        params = tmp / f"{name}_model.json"
        save_params(params, task, res)
        data = yaml.safe_load(path.read_text())
        for key in ("path", "checkpoint"):
            if key in data["object"]:
                data["object"][key] = task.object.__dict__[key]
        data["model"] = str(params)
        fitted_path = tmp / f"{name}_fitted.yaml"
        fitted_path.write_text(yaml.safe_dump(data))
        fitted = load_task(fitted_path)
        for planner in a.planners.split(","):
            cfg = load_planner_config(planner, robot=task.robot.kind)
            for label, t, perturb in (("task world, task model", task, ""), ("perturbed world, task model", task, a.perturb),
                                      ("perturbed world, fitted model", fitted, a.perturb)):
                recs, _, _ = validate(t, cfg, a.trials, 0, progress=False, goals="around", sim_perturb=perturb)
                ok = sum(r["success"] for r in recs)
                lo, hi = wilson_interval(ok, len(recs))
                ttg = [r["time_to_goal"] for r in recs if r["success"]]
                rows.append(dict(task=name, planner=planner, condition=label, trials=len(recs), successes=ok,
                                 success_ci=[lo, hi], time_to_goal_median=statistics.median(ttg) if ttg else None,
                                 fitted_rho=res.rho, fitted_pusher_friction=res.pusher_friction,
                                 fit_heldout_mm=[res.heldout_position_error_mm_before, res.heldout_position_error_mm_after]))
                r = rows[-1]
                print(f"{name} / {planner} / {label}: {ok}/{len(recs)}, time to goal "
                      f"{r['time_to_goal_median'] if ttg else float('nan'):.2f} s", flush=True)
                write_json(a.json, dict(meta=run_metadata(), perturb=a.perturb, rows=rows))  # kept if cut short
    _print_table(rows)
    write_json(a.json, dict(meta=run_metadata(), perturb=a.perturb, rows=rows))
    print(f"-> {a.json}")
    return 0


def _print_table(rows) -> None:
    print("| task | planner | condition | success (95 % CI) | median time to goal (s) |\n|---|---|---|---|---|")
    for r in rows:
        t = "-" if r["time_to_goal_median"] is None else f"{r['time_to_goal_median']:.2f}"
        print(f"| {r['task']} | {r['planner']} | {r['condition']} | {r['successes']}/{r['trials']} "
              f"({100 * r['success_ci'][0]:.0f}-{100 * r['success_ci'][1]:.0f} %) | {t} |")


if __name__ == "__main__":
    sys.exit(main())
