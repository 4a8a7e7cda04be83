"""End to end in the torch model: batched MPPI pushes objects to goals."""

from torchcontact import demo


def test_batched_mppi_pushes_box_to_goals():
    task = dict(demo.DEMO)
    task["goals"] = [[0.2, 0.0, 0.0], [0.15, 0.08, 0.3]]
    task["time_limit"] = 8.0
    results, stats = demo.run(task, num_samples=256, seed=0, progress=False)
    assert stats["problems"] == 2
    assert all(r["success"] for r in results), results
    assert all(r["final_position_error"] < 0.02 for r in results)


def test_demo_cli_runs_in_mujoco_and_writes_pictures(capsys, tmp_path):
    import json

    from torchcontact.cli import main

    assert main(["demo", "--out", str(tmp_path)]) == 0  # succeeds in MuJoCo
    out = capsys.readouterr().out
    assert "success 1/1" in out
    rec = json.loads((tmp_path / "results.json").read_text())["records"][0]
    assert rec["success"] and rec["final_position_error"] < 0.02 and rec["peak_penetration"] < 0.005
    assert (tmp_path / "push_box.png").stat().st_size > 10_000 and (tmp_path / "push_box.gif").stat().st_size > 10_000
