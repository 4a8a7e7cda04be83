"""Per-trial goals: the task's goal turned about the start, checked like a task's, and each trial of
the closed loop scored against its own goal."""
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from torchcontact.sim.goals import check_goals, goals_around, make_goals
from torchcontact.tasks import load_task

ROOT = Path(__file__).resolve().parents[1]


def _task(tmp_path, name="push_box", **changes):
    data = yaml.safe_load(open(ROOT / "configs" / "tasks" / f"{name}.yaml"))
    data.update(changes)
    path = tmp_path / f"{name}_changed.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_task(path)


def test_goals_around_keep_the_distance_and_turn_in_every_direction():
    task = load_task(ROOT / "configs" / "tasks" / "push_tee.yaml")
    g = goals_around(task, 8)
    assert g.shape == (8, 3) and np.array_equal(g[0], task.goal)
    d = g[:, :2] - np.asarray(task.start.object[:2])
    assert np.allclose(np.linalg.norm(d, axis=1), math.hypot(0.1, 0.15))
    assert np.allclose(g[:, 2], task.goal[2])
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    assert np.allclose(np.diff(heading), 2 * math.pi / 8)
    assert np.array_equal(make_goals(task, 3, "task"), np.tile(task.goal, (3, 1)))
    with pytest.raises(ValueError, match="goals must be one of"):
        make_goals(task, 3, "random")


def test_bad_goals_are_refused_naming_the_trial(tmp_path):
    # on a 1.0 x 0.6 m table 0.45 m east is on it, 0.45 m north is not
    edge = _task(tmp_path, goal=[0.45, 0.0, 0.0], table={"size": [1.0, 0.6]})
    with pytest.raises(ValueError, match=r"trial 1's goal \[.*outside the table"):
        check_goals(edge, goals_around(edge, 4))
    # a disk 1 cm into the 10 cm box where its goal lands when turned by 180 deg
    blocked = _task(tmp_path, goal=[0.3, 0.0, 0.0],
                    obstacles=[{"shape": "circle", "radius": 0.04, "height": 0.05, "pose": [-0.38, 0.0, 0.0]}])
    with pytest.raises(ValueError, match=r"trial 1's goal \[-0.3, 0.0, 0.0\]: obstacles\[0\] .* overlaps the object at goal"):
        check_goals(blocked, goals_around(blocked, 2))
    with pytest.raises(ValueError, match="trial 1's goal .* is not finite"):
        check_goals(blocked, [[0.3, 0.0, 0.0], [0.1, math.nan, 0.0]])
    with pytest.raises(ValueError, match=r"shape \(trials, 3\)"):
        check_goals(blocked, [0.3, 0.0, 0.0])


class _Still:
    """A planner that never moves and keeps the goals it was given."""

    def reset(self, trials, seeds=None):
        self.goals = []

    def act(self, state, goal):
        self.goals.append(goal.clone())
        return torch.zeros(len(state), 2)


def test_each_trial_is_scored_against_its_own_goal(tmp_path):
    from torchcontact.sim.runner import perturbed_starts, run_closed_loop

    task = _task(tmp_path, "push_circle", time_limit=1.0)
    starts = perturbed_starts(task, 2, seed=0)
    # trial 0 keeps the task's goal, 0.32 m away; trial 1's goal is where its object already stands
    goals = np.array([task.goal, starts[1][:3]])
    planner = _Still()
    records, _, _ = run_closed_loop(task, planner, "still", trials=2, seed=0, progress=False, goals=goals)
    assert torch.allclose(planner.goals[0], torch.tensor(goals, dtype=torch.float32))
    assert [r["goal"] for r in records] == goals.tolist()
    assert not records[0]["success"] and records[0]["final_position_error"] == pytest.approx(math.hypot(0.3, 0.1), abs=1e-3)
    assert records[1]["success"] and records[1]["final_position_error"] < 1e-3
    with pytest.raises(ValueError, match="one per trial"):
        run_closed_loop(task, planner, "still", trials=3, seed=0, progress=False, goals=goals)


class _Drift:
    """A planner that pushes every problem the same way, at a speed set by its MPPI-style seed."""

    def reset(self, trials, seeds=None):
        self.speed = 0.05 + 0.01 * torch.tensor(seeds if seeds is not None else [0] * trials, dtype=torch.float32)

    def act(self, state, goal):
        return torch.stack((self.speed, 0.5 * self.speed), -1)


def test_a_trial_given_its_batch_start_runs_as_in_the_batch(tmp_path):
    from torchcontact.sim.runner import perturbed_starts, run_closed_loop

    task = _task(tmp_path, "push_circle", time_limit=1.0)
    starts = perturbed_starts(task, 3, seed=0)
    _, batch, _ = run_closed_loop(task, _Drift(), "drift", trials=3, seed=0, progress=False)

    class _AsTrial2(_Drift):
        def reset(self, trials, seeds=None):
            super().reset(trials, seeds=[2])

    _, alone, _ = run_closed_loop(task, _AsTrial2(), "drift", trials=1, seed=0, progress=False, starts=starts[2:])
    # the task's scene with trial 2's start: trial 2 of the batch, to the last bit
    assert np.array_equal(alone[:, 0], batch[:, 2]) and not np.allclose(batch[0, 2], batch[0, 0])
    with pytest.raises(ValueError, match=r"starts: expected shape \(2, 5\)"):
        run_closed_loop(task, _Drift(), "drift", trials=2, seed=0, progress=False, starts=starts)
    bad = starts[:2].copy()
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="starts: trial 1 is not finite"):
        run_closed_loop(task, _Drift(), "drift", trials=2, seed=0, progress=False, starts=bad)


def test_bench_around_gives_every_trial_its_direction(tmp_path):
    from torchcontact.evaluate import bench

    task = _task(tmp_path, "push_box", time_limit=0.2)
    records = bench([task], ["mppi"], trials=4, seed=0, out=str(tmp_path / "bench"), progress=False, goals="around")
    assert [r["goal"] for r in records] == goals_around(task, 4).tolist()


def test_closed_loop_trial_script_reruns_a_batch_trial_alone(tmp_path):
    """benchmarks/closed_loop_trial.py: trial i alone, with the batch's MPPI seed and start, is the
    batch's trial i, state for state (its trace against the batch's history)."""
    import importlib.util
    import json

    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.sim.runner import run_closed_loop

    task = _task(tmp_path, "push_circle", time_limit=0.5)
    sets = ["mppi.num_samples=16", "mppi.iterations=1"]
    planner = make_planner(task, load_planner_config("mppi", sets))
    _, history, _ = run_closed_loop(task, planner, "mppi", trials=3, seed=0, progress=False, goals=goals_around(task, 3))
    spec = importlib.util.spec_from_file_location("closed_loop_trial", ROOT / "benchmarks" / "closed_loop_trial.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    base = [str(tmp_path / "push_circle_changed.yaml"), "mppi", "2", "--of", "3"] + [a for s in sets for a in ("--set", s)]

    def states(extra):
        trace = tmp_path / "trace.json"
        script.main(base + extra + ["--trace", str(trace)])
        return np.array([row["state"] for row in json.loads(trace.read_text())["log"]])

    batch = history[:-1, 2].astype(np.float32)
    assert np.array_equal(states(["--batch-seeds"]), batch)
    assert not np.array_equal(states([]), batch)  # another MPPI seed: another rollout
    # a run of --seed 1 (other starts, other MPPI seeds): its trial 2 with --seeds 1 --batch-seeds
    planner = make_planner(task, load_planner_config("mppi", sets))
    _, history1, _ = run_closed_loop(task, planner, "mppi", trials=3, seed=1, progress=False, goals=goals_around(task, 3))
    assert not np.allclose(history1[0, 2], history[0, 2])
    assert np.array_equal(states(["--seeds", "1", "--batch-seeds"]), history1[:-1, 2].astype(np.float32))
