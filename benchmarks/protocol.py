"""The evaluation protocol in one command: every shipped planner on the shipped tasks and the unseen ones.

    python benchmarks/protocol.py                      # everything, resumable: run it again to go on
    python benchmarks/protocol.py --list               # the cells, and which are done
    python benchmarks/protocol.py --tasks push_box --planners mppi,crisp-mppi --goals task
    python benchmarks/protocol.py --summary --compare OTHER/summary.json   # tables only, against a baseline
    python benchmarks/protocol.py --set crisp.engage_distance=0.05 --out OUT --compare benchmarks/results/protocol/summary.json

A cell is one task x planner x goal mode (``task``: the task's goal; ``around``: the goal turned about
the start, a different direction per trial) of ``--trials`` seeded trials in MuJoCo, the shipped
config (the robot's own where it has one). Each finished cell is written at once to
``OUT/cells/TASK__PLANNER__GOALS.json`` (records, the resolved config, commit, machine, versions); a
rerun skips finished cells of the same trials, so an interrupted protocol loses at most the cell it was
in. ``OUT/summary.md`` and ``OUT/summary.json`` are rebuilt from the cells after each one. With
``--compare`` each row also shows the baseline's figures and whether the protocol's bar holds: success
within one trial of the baseline or better, median time to goal at most 10 % longer.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PUSHER_TASKS = ("push_box", "push_rectangle", "push_circle", "pull_circle", "push_cube_with_cube", "push_tee")
ARM_TASKS = ("xarm6_push_cube", "xarm6_push_tee")
PLANNERS = ("mppi", "crisp-mppi", "crisp-ik", "gcs-mppi")
GOALS = ("task", "around")


def cells(tasks, planners, goals):
    """``[(task path, planner, goals)]`` in a fixed order: shipped tasks, then the unseen ones."""
    return [(t, p, g) for t in tasks for p in planners for g in goals]


def task_paths(names=None):
    """The shipped pusher and arm tasks and ``benchmarks/unseen_tasks/``, or those named (stem or path)."""
    every = [ROOT / "configs" / "tasks" / f"{n}.yaml" for n in PUSHER_TASKS + ARM_TASKS]
    every += sorted((ROOT / "benchmarks" / "unseen_tasks").glob("*.yaml"))
    if not names:
        return every
    by_stem = {p.stem: p for p in every}
    out = []
    for n in names:
        p = by_stem.get(n, Path(n))
        if not p.is_file():
            raise SystemExit(f"protocol: no task {n!r}: expected one of {sorted(by_stem)} or a task file")
        out.append(p)
    return out


def cell_path(out: Path, task: Path, planner: str, goals: str) -> Path:
    return out / "cells" / f"{task.stem}__{planner}__{goals}.json"


def done(path: Path, trials: int, seed: int, overrides=()) -> bool:
    """A finished cell of the same trials at ``path``."""
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return d.get("trials") == trials and d.get("seed") == seed and d.get("set", []) == list(overrides)


def applicable(overrides, planner: str) -> list[str]:
    """The ``--set`` overrides whose section ``planner`` reads (``crisp.X`` reaches the hybrids, not mppi)."""
    from torchcontact.planners.factory import SECTIONS

    return [o for o in overrides if o.split("=", 1)[0].split(".")[0] in SECTIONS.get(planner, ())]


def run_cell(task_path: Path, planner: str, goals: str, trials: int, seed: int, overrides=()) -> dict:
    """One cell: its records, or why the planner does not apply to the task (``skipped``)."""
    from torchcontact.config import ConfigError
    from torchcontact.evaluate import validate
    from torchcontact.metadata import run_metadata
    from torchcontact.planners.factory import load_planner_config, make_planner, resolved_config
    from torchcontact.tasks import load_task

    task = load_task(task_path)
    sets = applicable(overrides, planner)
    cfg = load_planner_config(planner, sets, robot=task.robot.kind)
    base = dict(task=task.name, planner=planner, goals=goals, trials=trials, seed=seed, config=cfg.source, set=sets)
    try:
        made = make_planner(task, cfg)
    except ConfigError as e:  # gcs-mppi on a disk, say
        return dict(base, skipped=str(e), meta=run_metadata())
    t0 = time.perf_counter()
    records, _, _ = validate(task, cfg, trials, seed, progress=False, goals=goals, planner=made)
    return dict(base, wall_s=time.perf_counter() - t0, records=records,
                meta=run_metadata(resolved_config(task, cfg), task))


def summarize_cell(d: dict) -> dict:
    """A cell's row: success count with its Wilson interval, median time to goal over the successes,
    median final position error (mm)."""
    from torchcontact.evaluate import wilson_interval

    row = {k: d[k] for k in ("task", "planner", "goals", "trials")}
    if "skipped" in d:
        return dict(row, skipped=d["skipped"])
    recs = d["records"]
    ok = [r for r in recs if r["success"]]
    lo, hi = wilson_interval(len(ok), len(recs))
    return dict(row, successes=len(ok), success_ci=[lo, hi],
                time_to_goal_median=statistics.median(r["time_to_goal"] for r in ok) if ok else None,
                final_position_error_mm_median=1e3 * statistics.median(r["final_position_error"] for r in recs),
                commit=d["meta"]["commit"], wall_s=d.get("wall_s"))


def verdict(row: dict, base: dict | None) -> str:
    """The protocol's bar against the baseline row: success within one trial or better, time to goal at
    most 10 % longer (where both succeed)."""
    if base is None or "skipped" in row or "skipped" in base:
        return ""
    bad = []
    if row["successes"] < base["successes"] - 1:
        bad.append("success")
    t, tb = row["time_to_goal_median"], base["time_to_goal_median"]
    if t is not None and tb is not None and t > 1.1 * tb:
        bad.append("time")
    return "ok" if not bad else "worse: " + ", ".join(bad)


def summary(out: Path, baseline: Path | None = None) -> list[dict]:
    """Rebuild ``summary.md`` and ``summary.json`` from the finished cells (atomically); the rows."""
    from torchcontact.files import write_json, write_text

    rows = [summarize_cell(json.loads(p.read_text())) for p in sorted((out / "cells").glob("*.json"))]
    base = {}
    if baseline is not None:
        base = {(r["task"], r["planner"], r["goals"]): r for r in json.loads(Path(baseline).read_text())["rows"]}
    commits = sorted({r["commit"][:10] for r in rows if "commit" in r})
    lines = ["# The protocol", "", f"`python benchmarks/protocol.py`; commits {', '.join(commits) or '-'}; "
             "success (95 % Wilson interval), median time to goal over the successes, median final position "
             "error over all trials.", ""]
    head = "| task | planner | goals | success | time to goal (s) | final error (mm) |"
    if base:
        head += " baseline | bar |"
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        key = (r["task"], r["planner"], r["goals"])
        if "skipped" in r:
            cols = [r["task"], r["planner"], r["goals"], "n/a", "-", "-"]
        else:
            t = "-" if r["time_to_goal_median"] is None else f"{r['time_to_goal_median']:.2f}"
            cols = [r["task"], r["planner"], r["goals"],
                    f"{r['successes']}/{r['trials']} ({100 * r['success_ci'][0]:.0f}-{100 * r['success_ci'][1]:.0f} %)",
                    t, f"{r['final_position_error_mm_median']:.1f}"]
        if base:
            b = base.get(key)
            bt = "-" if b is None or "skipped" in b or b["time_to_goal_median"] is None else f"{b['time_to_goal_median']:.2f}"
            cols += ["-" if b is None or "skipped" in b else f"{b['successes']}/{b['trials']}, {bt}",
                     verdict(r, b)]
        lines.append("| " + " | ".join(cols) + " |")
    write_text(out / "summary.md", "\n".join(lines) + "\n")
    write_json(out / "summary.json", dict(rows=rows, baseline=str(baseline) if baseline else None))
    return rows


def main(argv=None) -> int:
    sys.path.insert(0, str(ROOT))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="", help="comma-separated task stems or files (default: all)")
    ap.add_argument("--planners", default=",".join(PLANNERS))
    ap.add_argument("--goals", default=",".join(GOALS), help="task, around or both")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "protocol"))
    ap.add_argument("--list", action="store_true", help="list the cells and whether each is done")
    ap.add_argument("--summary", action="store_true", help="only rebuild the summary from the finished cells")
    ap.add_argument("--compare", default=None, help="a baseline summary.json to hold the rows against")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="a config override for every planner that reads SECTION (repeatable)")
    a = ap.parse_args(argv)
    from tqdm import tqdm

    if a.trials < 1:
        raise SystemExit(f"protocol: --trials must be >= 1, got {a.trials}")
    planners = [p for p in a.planners.split(",") if p]
    goals = [g for g in a.goals.split(",") if g]
    for p in planners:
        if p not in PLANNERS:
            raise SystemExit(f"protocol: unknown planner {p!r}: expected some of {', '.join(PLANNERS)}")
    for g in goals:
        if g not in GOALS:
            raise SystemExit(f"protocol: unknown goals {g!r}: expected task and/or around")
    out = Path(a.out)
    todo = cells(task_paths([t for t in a.tasks.split(",") if t]), planners, goals)
    if a.list:
        for t, p, g in todo:
            print(f"{'done' if done(cell_path(out, t, p, g), a.trials, a.seed, applicable(a.set, p)) else 'todo'}  "
                  f"{t.stem} {p} {g}")
        return 0
    if not a.summary:
        from torchcontact.files import write_json

        (out / "cells").mkdir(parents=True, exist_ok=True)
        left = [c for c in todo if not done(cell_path(out, *c), a.trials, a.seed, applicable(a.set, c[1]))]
        print(f"protocol: {len(todo) - len(left)} of {len(todo)} cells done, {len(left)} to run -> {out}",
              file=sys.stderr)
        for t, p, g in tqdm(left, desc="protocol cells"):
            tqdm.write(f"{t.stem} / {p} / goals {g} ...", file=sys.stderr)
            write_json(cell_path(out, t, p, g), run_cell(t, p, g, a.trials, a.seed, a.set))
            summary(out, a.compare)
    rows = summary(out, a.compare)
    print((out / "summary.md").read_text())
    print(f"-> {out / 'summary.md'}, {out / 'summary.json'} ({len(rows)} cells)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
