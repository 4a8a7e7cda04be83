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
    assert str(f) in err and "mass must be > 0" in err


def test_python_plan_api_batches_tasks():
    from torchcontact.evaluate import plan
    from torchcontact.planners.factory import load_planner_config
    from torchcontact.tasks import load_task

    t = load_task(ROOT / "configs/tasks/push_box.yaml")
    import dataclasses

    t2 = dataclasses.replace(t, goal=(0.2, -0.1, 0.0), name="push_box_b")
    out = plan([t, t2], load_planner_config("mppi", ["mppi.num_samples=64"]), iterations=2)
    assert [o["task"] for o in out] == ["push_box", "push_box_b"] and out[0]["batched_with"] == 2
