"""The console script: plan writes plan.json and a PNG; bad task files exit with a clear message."""
import json
from pathlib import Path

from torchcontact.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_plan_writes_json_and_png(tmp_path, capsys):
    rc = main(["plan", str(ROOT / "configs/tasks/push_box.yaml"), "--out", str(tmp_path), "--iterations", "5",
               "--set", "planner.mppi.num_samples=128"])
    assert rc == 0
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert len(plan["states"]) == 31 and len(plan["controls"]) == 30 and plan["iterations"] == 5
    assert all(abs(v) <= 0.3 + 1e-6 for u in plan["controls"] for v in u)
    assert plan["states"][-1][0] > 0.0  # the plan moves the box towards the goal at +x
    assert (tmp_path / "plan.png").stat().st_size > 5000


def test_bad_task_file_exits_with_message(tmp_path, capsys):
    f = tmp_path / "bad.yaml"
    f.write_text("name: x\nobject: {shape: box, size: [0.1, 0.1], mass: -2}\nrobot: {}\n"
                 "start: {object: [0, 0, 0], robot: [-0.1, 0]}\ngoal: [0.2, 0, 0]\n")
    assert main(["validate", str(f), "--trials", "1"]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and "mass must be in" in err


def test_python_plan_api_batches_tasks():
    from torchcontact.open_loop import plan
    from torchcontact.planners.factory import load_planner_config
    from torchcontact.tasks import load_task

    t = load_task(ROOT / "configs/tasks/push_box.yaml")
    import dataclasses

    t2 = dataclasses.replace(t, goal=(0.2, -0.1, 0.0), name="push_box_b")
    out = plan([t, t2], load_planner_config("mppi", ["mppi.num_samples=64"]), iterations=2)
    assert [o["task"] for o in out] == ["push_box", "push_box_b"] and out[0]["batched_with"] == 2


# --- through the console script, as a user runs it -------------------------------------------------
import os

import pytest
from cli_cases import run_cli, short_task


def test_cli_plan_from_another_folder_with_a_mesh_task(tmp_path):
    """A shipped mesh task planned from outside the repository: its files are found beside the task file."""
    rc, out, err = run_cli(["plan", str(ROOT / "configs/tasks/push_star.yaml"), "--out", "p", "--iterations", "2",
                         "--set", "mppi.num_samples=32"], cwd=tmp_path)
    assert rc == 0, err
    plan = json.loads((tmp_path / "p" / "plan.json").read_text())
    assert plan["kind"] == "mppi" and len(plan["states"]) == 31 and plan["meta"]["versions"]["torch"]
    assert "MPPI iterations" in err  # progress while it plans


@pytest.mark.parametrize("planner", ["crisp", "crisp-mppi"])
def test_cli_plan_writes_the_crisp_plan(tmp_path, planner):
    small = ["--set", "mppi.num_samples=32"] if planner == "crisp-mppi" else []  # crisp alone has no mppi section
    rc, out, err = run_cli(["plan", str(ROOT / "configs/tasks/push_box.yaml"), "--planner", planner, "--out", "p",
                         "--iterations", "2"] + small, cwd=tmp_path)
    assert rc == 0, err
    plan = json.loads((tmp_path / "p" / "plan.json").read_text())
    crisp = plan if planner == "crisp" else plan["reference"]
    assert plan["planner"] == planner and crisp["solver"] == "crisp" and crisp["status"] == "converged"
    assert len(crisp["object"]) == 31 and len(crisp["contact"]) == 30 and sum(crisp["active"]) > 0
    assert crisp["max_violation"] < 1e-6 and "CRISP converged" in out
    if planner == "crisp-mppi":  # MPPI's own plan beside it, not MPPI alone under the hybrid's name
        assert len(plan["states"]) == 31 and "crisp_track" in plan["terms"]
    assert (tmp_path / "p" / "plan.png").stat().st_size > 5000


def test_cli_plan_gcs_writes_modes_bound_and_gap(tmp_path):
    rc, out, err = run_cli(["plan", str(ROOT / "configs/tasks/push_box.yaml"), "--planner", "gcs", "--out", "p"],
                        cwd=tmp_path)
    assert rc == 0, err
    plan = json.loads((tmp_path / "p" / "plan.json").read_text())
    assert plan["kind"] == "gcs" and plan["success"] and plan["modes"][-1].startswith("contact")
    assert plan["relaxed_cost"] <= plan["rounded_cost"] * (1 + 1e-3) and plan["gap"] >= -1e-3
    assert len(plan["object"]) == len(plan["times"]) and "gap" in out
    assert "gcs: 1-layer mode graph" in err and "gcs: ok" in err  # progress by stage


def test_cli_refuses_what_a_command_cannot_honour(tmp_path):
    task = str(ROOT / "configs/tasks/push_box.yaml")
    rc, _, err = run_cli(["validate", task, "--planner", "crisp", "--trials", "1"], cwd=tmp_path)
    assert rc == 2 and "crisp-mppi or crisp-ik" in err and "Traceback" not in err
    rc, _, err = run_cli(["plan", task, "--planner", "mppi", "--planner", "crisp"], cwd=tmp_path)
    assert rc == 2 and "--planner given twice" in err
    rc, _, err = run_cli(["plan", task, "--device", "cuda"], cwd=tmp_path)
    if not __import__("torch").cuda.is_available():
        assert rc == 2 and "error: device 'cuda'" in err and "Traceback" not in err
    rc, _, err = run_cli(["plan", task, "--device", "gpu"], cwd=tmp_path)
    assert rc == 2 and "expected cpu, cuda, cuda:N or mps" in err and "Traceback" not in err
    rc, _, err = run_cli(["validate", task, "--trials", "0"], cwd=tmp_path)
    assert rc == 2 and "expected a whole number >= 1" in err
    rc, _, err = run_cli(["validate", task, "--seed", str(10**19)], cwd=tmp_path)
    assert rc == 2 and "--seed: expected a whole number in [0, 2**32)" in err and "Traceback" not in err
    rc, _, err = run_cli(["validate", task, "--set", f"mppi.seed={2**70}"], cwd=tmp_path)
    assert rc == 2 and "seed must be an integer in [0, 2**62)" in err and "Traceback" not in err
    rc, _, err = run_cli(["plan", str(ROOT / "configs/tasks/xarm6_push_cube.yaml"), "--planner", "gcs"], cwd=tmp_path)
    assert rc == 2 and "disk pusher" in err and "Traceback" not in err


def test_cli_help_documents_every_option_with_an_example_and_a_version(tmp_path):
    from torchcontact import __version__

    rc, out, _ = run_cli(["--version"], cwd=tmp_path)
    assert rc == 0 and out.strip() == f"torchcontact {__version__}"
    import argparse

    from torchcontact.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == {"demo", "plan", "validate", "bench", "train-sdf", "sdf-report", "record", "fit-model",
                                "gcs-tightness", "gcs-flipup", "view"}
    for cmd, parser in sub.choices.items():
        assert f"example:\n  torchcontact {cmd}" in parser.format_help()
        for action in parser._actions:  # every option and argument says what it is
            assert action.help and len(action.help) > 8, (cmd, action.dest)
    rc, out, _ = run_cli(["plan", "--help"], cwd=tmp_path)
    assert rc == 0 and "(default: 20)" in out and "example:" in out
    _, out, _ = run_cli(["bench", "--help"], cwd=tmp_path)
    assert "V1,V2" in out.replace(" ", "") or "comma list sweeps" in out
    assert "--planner A --planner B" in out.replace("\n", " ").replace("  ", " ")
    _, out, _ = run_cli(["gcs-tightness", "--help"], cwd=tmp_path)
    assert "default: out/gcs_tightness" in out


def test_cli_bench_takes_both_planner_forms_and_writes_results_fit_for_a_paper(tmp_path):
    task = short_task(tmp_path, time_limit=0.2)
    rc, out, err = run_cli(["bench", str(task), "--planner", "mppi", "--planner", "mppi", "--trials", "2", "--out", "b",
                         "--set", "mppi.num_samples=16,64"], cwd=tmp_path)
    assert rc == 0, err
    res = json.loads((tmp_path / "b" / "results.json").read_text())
    assert len(res["records"]) == 2 * 2 * 2  # both --planner flags ran, each at both values
    meta = res["meta"]
    assert meta["commit"] and meta["machine"]["cores"] and meta["versions"]["mujoco"] and "bench" in meta["command"]
    assert meta["planners"]["mppi (push_box)"]["mppi"]["horizon"] == 30 and meta["sweeps"]["mppi.num_samples"] == [16, 64]
    csv = (tmp_path / "b" / "results.csv").read_text().splitlines()
    assert len(csv) == 1 + 8 and "final_position_error" in csv[0] and "contact_smoothness.switches" in csv[0]
    summary = (tmp_path / "b" / "summary.md").read_text()
    assert "| n | success (95 % CI) |" in summary and "position error (mm)" in summary and "[" in summary
    assert "Wilson" in summary and "interquartile" in summary
    for png in ("latency.png", "success_vs_mppi_num_samples.png"):
        assert (tmp_path / "b" / png).stat().st_size > 1000


def test_cli_validate_writes_a_picture_per_trial_and_a_readable_gif(tmp_path):
    from PIL import Image

    task = short_task(tmp_path, time_limit=0.5)
    rc, out, err = run_cli(["validate", str(task), "--trials", "2", "--render", "--out", "v",
                         "--set", "mppi.num_samples=16"], cwd=tmp_path)
    assert rc == 0, err
    assert "pos. error mm" in out and "95 % CI" in out  # headers whole, with units
    assert (tmp_path / "v" / "trial0.png").is_file() and (tmp_path / "v" / "trial1.png").is_file()
    gif = Image.open(tmp_path / "v" / "trial0.gif")
    assert gif.size == (640, 480) and gif.n_frames >= 2
    res = json.loads((tmp_path / "v" / "results.json").read_text())
    assert len(res["records"]) == 2 and res["meta"]["planner"]["name"] == "mppi"
    assert len((tmp_path / "v" / "results.csv").read_text().splitlines()) == 3


def test_cli_validate_runs_crisp_mppi_on_the_arm(tmp_path):
    """A planner name serves the arm too: crisp-mppi on the xArm6 takes xarm6-crisp-mppi.yaml."""
    task = short_task(tmp_path, "xarm6_push_cube.yaml", time_limit=0.2)
    rc, out, err = run_cli(["validate", str(task), "--planner", "crisp-mppi", "--trials", "1", "--out", "v",
                         "--set", "mppi.num_samples=16"], cwd=tmp_path)
    assert rc == 0, err
    res = json.loads((tmp_path / "v" / "results.json").read_text())
    assert res["meta"]["planner"]["source"].endswith("xarm6-crisp-mppi.yaml")


def test_pusher_crisp_mppi_config_runs_on_the_arm():
    """The pusher's crisp-mppi config (approach_under_plan: when_blocked) also works on the arm: the
    routed approach term is the planar objective's, on the tip."""
    import torch

    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task(ROOT / "configs/tasks/xarm6_push_cube.yaml")
    cfg = load_planner_config(str(ROOT / "torchcontact/configs/planners/crisp-mppi.yaml"), ["mppi.num_samples=16",
                                                                                 "mppi.iterations=1"])
    planner = make_planner(task, cfg)
    planner.reset(1)
    u = planner.act(torch.tensor([task.start_state()]), torch.tensor([task.goal]))
    assert u.shape == (1, 6) and torch.isfinite(u).all()


def test_threads_auto_follows_the_environment_and_the_load(monkeypatch):
    import torch

    from torchcontact.runtime import auto_threads, set_threads

    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert auto_threads() == 3
    monkeypatch.delenv("OMP_NUM_THREADS")
    monkeypatch.delenv("TORCHCONTACT_THREADS", raising=False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    monkeypatch.setattr(os, "getloadavg", lambda: (0.2, 0.0, 0.0))
    assert auto_threads() == 4
    monkeypatch.setattr(os, "getloadavg", lambda: (2.7, 0.0, 0.0))
    assert auto_threads() == 1
    monkeypatch.setattr(os, "getloadavg", lambda: (9.0, 0.0, 0.0))
    assert auto_threads() == 1
    before = torch.get_num_threads()
    try:
        assert set_threads(2) == 2 and torch.get_num_threads() == 2
        with pytest.raises(ValueError, match="threads"):
            set_threads(0)
    finally:
        torch.set_num_threads(before)


def test_wilson_interval_and_summary_columns():
    from torchcontact.evaluate import summarize, summary_markdown, wilson_interval

    lo, hi = wilson_interval(20, 20)  # the textbook value for 20/20
    assert lo == pytest.approx(0.8389, abs=1e-4) and hi == 1.0
    lo, hi = wilson_interval(10, 20)
    assert lo == pytest.approx(0.2993, abs=1e-4) and hi == pytest.approx(0.7007, abs=1e-4)
    recs = [dict(task="t", planner="p", success=i < 3, time_to_goal=float(i) if i < 3 else None,
                 final_position_error=0.001 * i, final_orientation_error=0.5, orientation_goal=False,
                 peak_penetration=0.0, latency_ms_p95=10.0, latency_ms_mean=5.0, object_path_length=0.1,
                 robot_path_length=0.2) for i in range(4)]
    row = summarize(recs)[0]
    assert row["trials"] == 4 and row["successes"] == 3 and row["time_to_goal"] == 1.0
    assert row["time_to_goal_q1"] == 0.5 and row["time_to_goal_q3"] == 1.5
    assert row["final_orientation_error"] is None  # the goal has no orientation
    md = summary_markdown([row], ("task", "planner"))
    assert "| t | p | 4 | 3/4 = 75 % (30-95) | 1.00 [0.50, 1.50] |" in md


def test_bench_keeps_finished_cells_refuses_a_used_folder_and_resumes_only_the_missing_cells(tmp_path, monkeypatch):
    import torchcontact.evaluate as ev
    from torchcontact.config import ConfigError
    from torchcontact.tasks import load_task

    task = load_task(short_task(tmp_path, time_limit=0.2))
    args = dict(tasks=[task], planners=["mppi"], trials=2, seed=0, sweeps=["mppi.num_samples=8,16"], progress=False)
    volatile = {"wall_time", "latency_ms_mean", "latency_ms_p95"}
    clean = lambda recs: [{k: v for k, v in r.items() if k not in volatile} for r in recs]  # noqa: E731
    whole = clean(ev.bench(out=str(tmp_path / "whole"), **args))
    real, calls = ev.validate, []

    def dies_on_the_second_cell(*a, **kw):
        calls.append(a[1].mppi.get("num_samples"))
        if len(calls) == 2:
            raise KeyboardInterrupt  # the bench stopped part-way
        return real(*a, **kw)

    monkeypatch.setattr(ev, "validate", dies_on_the_second_cell)
    with pytest.raises(KeyboardInterrupt):
        ev.bench(out=str(tmp_path / "cut"), **args)
    kept = json.loads((tmp_path / "cut" / "results.json").read_text())["records"]
    assert [r["mppi.num_samples"] for r in kept] == [8, 8]  # the finished cell survived
    monkeypatch.setattr(ev, "validate", real)
    with pytest.raises(ConfigError, match="--resume"):  # no silent mixing or overwriting
        ev.bench(out=str(tmp_path / "cut"), **args)
    with pytest.raises(ConfigError, match="trials"):
        ev.bench(out=str(tmp_path / "cut"), resume=True, **dict(args, trials=3))
    resumed = ev.bench(out=str(tmp_path / "cut"), resume=True, **args)
    assert clean(resumed) == whole and len(resumed) == 4
    assert clean(json.loads((tmp_path / "cut" / "results.json").read_text())["records"]) == whole
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="not a folder"):
        ev.bench(out=str(tmp_path / "file"), **args)


def test_an_output_folder_that_cannot_be_written_is_refused_before_any_work(tmp_path):
    (tmp_path / "taken").write_text("a file, not a folder")
    task = short_task(tmp_path, time_limit=0.2)
    for cmd in (["validate", str(task), "--trials", "1", "--out", "taken"],
                ["plan", str(task), "--out", "taken"],
                ["record", str(task), "--pushes", "1", "--out", "taken/log.npz"]):
        rc, out, err = run_cli(cmd, cwd=tmp_path, timeout=120)
        assert rc != 0 and "taken" in err and "not a folder" in err and "Traceback" not in err, (cmd, err)
