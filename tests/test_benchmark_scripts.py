"""The benchmark scripts' own logic (medians, refusals), without running their workloads."""
from pathlib import Path

import pytest


def test_crisp_vs_ipopt_repeats_report_the_median_and_refuse_differing_solves():
    """benchmarks/crisp_vs_ipopt.py --repeat: a problem's repeated solves give one row with the median
    time; repeats that disagree on anything but the time are an error, not a row."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "crisp_vs_ipopt.py"
    spec = importlib.util.spec_from_file_location("crisp_vs_ipopt", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    run = dict(solver="crisp-piqp", status="converged", iterations=40, cost=9.2, success=True)
    row = script._median_run([dict(run, time_s=t) for t in (0.9, 0.5, 0.6)])
    assert row["time_s"] == 0.6 and row["times_s"] == [0.9, 0.5, 0.6] and row["iterations"] == 40
    with pytest.raises(RuntimeError, match="differ"):
        script._median_run([dict(run, time_s=0.5), dict(run, time_s=0.5, iterations=41)])


def _script(name):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def test_protocol_runs_cells_once_skips_planners_that_do_not_apply_and_holds_rows_to_the_baseline(tmp_path, capsys):
    """benchmarks/protocol.py: a finished cell is not run again, a planner that does not apply to a task
    is a skipped row with the reason, and --compare applies the bar (success within one trial, time to
    goal at most 10 % longer)."""
    import json

    proto = _script("protocol")
    args = ["--tasks", "push_circle", "--planners", "mppi,gcs-mppi", "--goals", "task", "--trials", "1",
            "--out", str(tmp_path)]
    assert proto.main(args) == 0
    cell = tmp_path / "cells" / "push_circle__mppi__task.json"
    first = json.loads(cell.read_text())
    assert len(first["records"]) == 1 and first["meta"]["commit"]
    assert "polygonal" in json.loads((tmp_path / "cells" / "push_circle__gcs-mppi__task.json").read_text())["skipped"]
    stamp = cell.stat().st_mtime_ns
    assert proto.main(args) == 0 and cell.stat().st_mtime_ns == stamp  # resumed: nothing to run
    assert "0 to run" in capsys.readouterr().err
    rows = json.loads((tmp_path / "summary.json").read_text())["rows"]
    assert [r["planner"] for r in rows] == ["gcs-mppi", "mppi"] and rows[1]["successes"] == 1
    base = dict(task="t", planner="p", goals="task", trials=20, successes=18, time_to_goal_median=5.0)
    assert proto.verdict(dict(base, successes=17, time_to_goal_median=5.4), base) == "ok"
    assert proto.verdict(dict(base, successes=16, time_to_goal_median=5.6), base) == "worse: success, time"
    with pytest.raises(SystemExit, match="unknown planner"):
        proto.main(["--planners", "mpc", "--out", str(tmp_path)])
    # --set reaches the planners that read its section, and a cell run without it is not taken for one with it
    sets = ["crisp.engage_distance=0.05", "mppi.num_samples=64"]
    assert proto.applicable(sets, "mppi") == ["mppi.num_samples=64"]
    assert proto.applicable(sets, "crisp-ik") == ["crisp.engage_distance=0.05"] and proto.applicable(sets, "crisp-mppi") == sets
    assert proto.done(cell, 1, 0) and not proto.done(cell, 1, 0, ["mppi.num_samples=64"])


def test_the_closed_loop_table_of_benchmarks_md_is_made_from_folders_that_exist():
    """benchmarks/tables.py: every source folder it names holds a results file, and each shipped task has
    a row with at least one measured cell (so pruning benchmarks/results cannot silently empty the table)."""
    import glob

    tables = _script("tables")
    for key, patterns in tables.LATEST.items():
        for pattern in patterns:
            found = [f for f in glob.glob(str(tables.RESULTS / pattern)) if tables.results_file(Path(f))]
            assert found, f"{key}: no results under {pattern}"
    text = tables.table()
    for task in tables.TASKS:
        row = next(line for line in text.splitlines() if line.startswith(f"| {task} |"))
        assert "/20," in row or "/3," in row, row
