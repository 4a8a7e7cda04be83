"""End to end in the torch model: batched MPPI pushes objects to goals."""
import torch

from torchcontact import demo


def test_batched_mppi_pushes_box_to_goals():
    task = dict(demo.DEFAULT_TASK)
    task["goals"] = [[0.2, 0.0, 0.0], [0.15, 0.08, 0.3]]
    task["time_limit"] = 8.0
    results, stats = demo.run(task, num_samples=256, seed=0, progress=False)
    assert stats["problems"] == 2
    assert all(r["success"] for r in results), results
    assert all(r["final_position_error"] < 0.02 for r in results)


def test_demo_cli_runs(capsys):
    from torchcontact.cli import main

    assert main(["demo", "--samples", "256"]) in (0, 1)
    out = capsys.readouterr().out
    assert "success" in out and "latency" in out
