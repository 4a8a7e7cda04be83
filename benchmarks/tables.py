"""BENCHMARKS.md's closed-loop tables, made from the result folders they come from.

    python benchmarks/tables.py            # the latest 20-trial runs of each shipped planner, per task and goal mode
    python benchmarks/tables.py --sources  # and the folder behind every cell
    python benchmarks/tables.py --sdf      # the shipped neural SDFs' accuracy (data/sdf/summary.json)

``LATEST`` names, per planner and goal mode, the folders of ``torchcontact bench`` / ``validate`` runs
(``results.json``) that hold the latest measurement of the shipped config; ``benchmarks/protocol.py``
replaces them with one run of everything. A cell reads success over trials and the median time to goal
over the successes.
"""
from __future__ import annotations

import argparse
import glob
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
TASKS = ("push_box", "push_rectangle", "push_circle", "pull_circle", "push_cube_with_cube", "push_tee",
         "xarm6_push_cube", "xarm6_push_tee", "push_pentagon", "push_ellipse", "push_lbracket", "push_box_behind")
# (planner, goals) -> result folders (globs under benchmarks/results), later ones win for a task
LATEST = {
    ("mppi", "task"): ["approach_around/mppi_rest", "approach_around/tee_mppi_around", "xarm6_cube_20/k128",
                       "xarm6_tee_20", "approach_around/unseen_mppi", "protocol_contacts/cells/*__mppi__task.json"],
    ("mppi", "around"): ["goals_around/around_A", "goals_around/around_cube_mppi",
                         "protocol_contacts/cells/*__mppi__around.json"],
    ("crisp-mppi", "task"): ["xarm6_cube_20/realtime/arm_async5", "xarm6_tee_20", "xarm6_goal_weight/*_stall",
                             "replan_queue/own_*", "replan_queue/unseen",
                             "protocol_contacts/cells/*__crisp-mppi__task.json"],
    ("crisp-mppi", "around"): ["rescue_proximal/closed_loop/*", "protocol_contacts/cells/*__crisp-mppi__around.json"],
    ("crisp-ik", "task"): ["closed_loop_2026_12_20/crisp_ik", "xarm6_cube_20/k256_results.json", "unseen_tasks/*_crisp-ik"],
    ("crisp-ik", "around"): ["goals_around/around_A"],
    ("gcs-mppi", "task"): ["gcs_mppi_around_stall/*"],
}


def results_file(path: Path) -> Path | None:
    """The results file of a run folder (``results.json``), or the file itself."""
    f = path / "results.json" if path.is_dir() else path
    return f if f.is_file() else None


def _records(path: Path) -> list[dict]:
    d = json.loads(path.read_text())
    return d["records"] if isinstance(d, dict) else d


def latest(planner: str, goals: str) -> dict:
    """``{task: (successes, trials, median time to goal s or None, folder)}`` for one planner and goal mode."""
    out = {}
    for pattern in LATEST.get((planner, goals), []):
        for f in sorted(glob.glob(str(RESULTS / pattern))):
            res = results_file(Path(f))
            if res is None:
                continue
            by_task: dict[str, list] = {}
            for r in _records(res):
                if r["planner"] == planner:
                    by_task.setdefault(r["task"], []).append(r)
            for task, recs in by_task.items():
                ok = [r["time_to_goal"] for r in recs if r["success"]]
                out[task] = (len(ok), len(recs), statistics.median(ok) if ok else None,
                             str(Path(f).relative_to(RESULTS)))
    return out


def table(sources: bool = False) -> str:
    cols = [k for k in LATEST]
    cells = {k: latest(*k) for k in cols}
    head = "| task | " + " | ".join(f"{p}, {'own goal' if g == 'task' else 'goals around'}" for p, g in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    srcs = []
    for t in TASKS:
        row = []
        for k in cols:
            c = cells[k].get(t)
            if c is None:
                row.append("-")
                continue
            ttg = "-" if c[2] is None else f"{c[2]:.2f} s"
            row.append(f"{c[0]}/{c[1]}, {ttg}")
            srcs.append(f"- {t}, {k[0]}, goals {k[1]}: `{c[3]}`")
        lines.append(f"| {t} | " + " | ".join(row) + " |")
    text = "\n".join(lines)
    return text + ("\n\nSources (under `benchmarks/results/`):\n" + "\n".join(srcs) if sources else "")


def sdf_table() -> str:
    """The shipped checkpoints' accuracy as ``data/build.py`` recorded it (200,000 points, half near the surface)."""
    d = json.loads((ROOT / "data" / "sdf" / "summary.json").read_text())
    lines = ["| checkpoint | train s | MAE within 1 cm (mm) | MAE farther (mm) | sign accuracy % | normal error "
             "median (deg) | p95 (deg) | Chamfer (mm) |", "|---|---|---|---|---|---|---|---|"]
    for name, v in d.items():
        lines.append(f"| {name} | {v['seconds']:.1f} | {v['mae_near_mm']:.3f} | {v['mae_far_mm']:.2f} | "
                     f"{100 * v['sign_accuracy']:.3f} | {v['normal_error_median_deg']:.2f} | "
                     f"{v['normal_error_p95_deg']:.2f} | {v['chamfer_mm']:.4f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sources", action="store_true", help="list the folder behind every cell")
    ap.add_argument("--sdf", action="store_true", help="the neural SDF table instead")
    a = ap.parse_args(argv)
    print(sdf_table() if a.sdf else table(a.sources))
    return 0


if __name__ == "__main__":
    sys.exit(main())
