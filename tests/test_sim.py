"""MuJoCo scenes from task files: geometry, mass, friction and the planar state agree with the task,
and MuJoCo's outcome of a push agrees with the torch model."""
import re
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from torchcontact.sim import SimState, build_scene
from torchcontact.sim.scene import SOLIMP, SOLREF, ArmSimState
from torchcontact.polygons import convex_pieces
from torchcontact.sdf import tee_vertices
from torchcontact.tasks import load_task, task_from_dict

ROOT = Path(__file__).resolve().parents[1]
# the shipped tasks and the unseen ones of benchmarks/unseen_tasks (a polygon, an ellipse, a mesh)
TASKS = sorted((ROOT / "configs" / "tasks").glob("*.yaml")) + sorted((ROOT / "benchmarks" / "unseen_tasks").glob("*.yaml"))


def _area(p):
    return 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])


def test_convex_decomposition_covers_the_polygon():
    for v in (tee_vertices(), np.array([[0, 0], [0.1, 0], [0.1, 0.03], [0.03, 0.03], [0.03, 0.08], [0, 0.08]])):
        pieces = convex_pieces(v)
        assert len(pieces) >= 2
        assert sum(_area(p) for p in pieces) == pytest.approx(_area(v), rel=1e-12)
        for p in pieces:
            n = len(p)
            turns = []
            for i in range(n):
                a, b = p[(i + 1) % n] - p[i], p[(i + 2) % n] - p[(i + 1) % n]
                turns.append(a[0] * b[1] - a[1] * b[0])
            assert min(turns) >= -1e-12


@pytest.mark.parametrize("path", TASKS, ids=[p.stem for p in TASKS])
def test_scene_matches_task(path):
    task = load_task(path)
    m = build_scene(task).model()
    d = mujoco.MjData(m)
    arm = task.robot.kind == "xarm6"
    io = ArmSimState(m, task) if arm else SimState(m, task)
    if arm:  # the arm's joints start at zero in the MJCF: the task's start comes from IK
        io.set_planar(d, np.asarray(task.start_state()))
    mujoco.mj_forward(m, d)
    assert np.allclose(io.planar(d), task.start_state(), atol=1e-9)
    assert m.body("object").mass[0] == pytest.approx(task.object.mass)
    # object-table and pusher-object friction come from the task file
    kind = lambda g: re.sub(r"\d+$", "", m.geom(g).name.split("_")[0])  # noqa: E731
    fr = {frozenset((kind(g1), kind(g2))): m.pair_friction[i, 0] for i, (g1, g2) in enumerate(zip(m.pair_geom1, m.pair_geom2))}
    assert fr[frozenset(("pad", "table"))] == pytest.approx(task.object.friction)  # the table carries it on pads
    assert fr[frozenset(("object", "tip" if arm else "pusher"))] == pytest.approx(task.robot.friction)
    # every explicit pair has the scene's contact softness, not MuJoCo's pair defaults (0.02 s, 0.9-0.95)
    ref, imp = (np.array(v.split(), dtype=float) for v in (SOLREF, SOLIMP))
    assert m.npair > 0 and np.allclose(m.pair_solref, ref) and np.allclose(m.pair_solimp[:, :3], imp)
    # the object rests on the table and stays put without a push
    for _ in range(250):
        mujoco.mj_step(m, d)
    assert np.allclose(io.planar(d)[:3], task.start.object, atol=2e-4)
    s = np.array([0.05, -0.02, 0.4, *task.start_state()[3:]])
    io.set_planar(d, s)
    mujoco.mj_forward(m, d)
    assert np.allclose(io.planar(d), s, atol=1e-9)


def test_centre_push_in_mujoco_agrees_with_the_torch_model():
    task = load_task(next(p for p in TASKS if p.stem == "push_box"))
    m = build_scene(task).model()
    d = mujoco.MjData(m)
    io = SimState(m, task)
    mujoco.mj_forward(m, d)
    d.ctrl[:] = [0.15, 0.0]
    for _ in range(int(1.0 / m.opt.timestep)):
        mujoco.mj_step(m, d)
    sim = io.planar(d)
    model = task.model()
    x = torch.tensor(task.start_state(), dtype=torch.float64)
    pred = model.rollout(x, torch.tensor([[0.15, 0.0]], dtype=torch.float64).expand(20, 2))[-1].numpy()
    assert abs(sim[0] - pred[0]) < 0.01 and abs(sim[1]) < 0.005 and abs(sim[2]) < 0.05
    assert sim[0] > 0.07  # it was pushed (0.15 m of pusher travel, 0.06 m of it before contact)


def test_perturbed_starts_are_seeded_and_collision_free():
    from torchcontact.sim.runner import perturbed_starts

    task = load_task(next(p for p in TASKS if p.stem == "push_tee"))
    a = perturbed_starts(task, 12, seed=3)
    b = perturbed_starts(task, 12, seed=3)
    c = perturbed_starts(task, 12, seed=4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.allclose(a[0], task.start_state())
    gaps = task.model().contact(torch.tensor(a))[0]
    assert (gaps >= 0.005 - 1e-9).all()
    assert a[:, :3].std(0).max() > 0.005  # actually perturbed


def test_results_are_written_atomically(tmp_path):
    from torchcontact.files import write_json

    write_json(tmp_path / "r" / "results.json", [{"a": 1}])
    assert [p.name for p in (tmp_path / "r").iterdir()] == ["results.json"]


def test_bench_sweeps_write_tables_and_plots(tmp_path):
    import json

    import yaml

    from torchcontact.evaluate import bench
    from torchcontact.tasks import load_task

    data = yaml.safe_load(open("configs/tasks/push_box.yaml"))
    data["time_limit"] = 0.2  # four control steps: this checks the bookkeeping, not the planner
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "bench"
    records = bench([load_task(path)], ["mppi"], trials=2, seed=0, out=str(out),
                    sweeps=["mppi.num_samples=16,32"], progress=False)
    assert len(records) == 4 and sorted({r["mppi.num_samples"] for r in records}) == [16, 32]
    assert json.loads((out / "results.json").read_text())["records"] == records
    summary = (out / "summary.md").read_text()
    assert summary.count("| push_box | mppi |") == 2
    for png in ("latency.png", "success_vs_mppi_num_samples.png"):
        assert (out / png).stat().st_size > 1000


def test_obstacle_clearance_is_the_signed_distance_to_the_nearest_obstacle():
    # push_cube_with_cube: an 8 cm cube, a 2 cm-half pusher cube, a disk of radius 4 cm at (0.18, 0.1)
    # and a 6 cm box at (0.2, -0.12) turned 0.3 rad, at least 4 cm from the cube in every pose below
    task = load_task(ROOT / "configs" / "tasks" / "push_cube_with_cube.yaml")
    m = build_scene(task).model()
    d = mujoco.MjData(m)
    io = SimState(m, task)
    assert len(io.object_obstacle_pairs) == 2 and len(io.tool_obstacle_pairs) == 2  # no support pads
    # below the disk 2 cm apart, overlapping it by 3 cm, 1 cm to its right
    for (x, y), want in (((0.18, 0.0), 0.02), ((0.18, 0.05), -0.03), ((0.27, 0.1), 0.01)):
        io.set_planar(d, [x, y, 0.0, 0.18, 0.2])   # the pusher 4 cm above the disk's top
        mujoco.mj_forward(m, d)
        obj, tool = io.obstacle_clearance(d)
        assert obj == pytest.approx(want, abs=2e-4)
        assert tool == pytest.approx(0.04, abs=2e-4)
    # a task without obstacles has nothing to be near
    plain = load_task(ROOT / "configs" / "tasks" / "push_box.yaml")
    mp = build_scene(plain).model()
    assert SimState(mp, plain).obstacle_clearance(mujoco.MjData(mp)) == (np.inf, np.inf)


def test_bench_on_a_task_with_obstacles_reports_the_closest_approach(tmp_path):
    import yaml

    from torchcontact.evaluate import bench

    data = yaml.safe_load(open(ROOT / "configs" / "tasks" / "push_cube_with_cube.yaml"))
    data["time_limit"] = 0.2
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "bench"
    records = bench([load_task(path)], ["mppi"], trials=2, seed=0, out=str(out), sweeps=["costs.d_safe=0.01,0.03"],
                    progress=False)
    # the cube starts 0.112 m from the disk (its corner (0.04, 0.04) to (0.18, 0.1), less the radius)
    # and cannot close much of that in four control steps
    start = float(np.hypot(0.14, 0.06) - 0.04)
    for r in records:
        assert start - 0.02 < r["obstacle_clearance"] <= start + 0.01
        assert 0.0 < r["pusher_obstacle_clearance"] < 0.3
    summary = (out / "summary.md").read_text()
    assert "worst obstacle clearance (mm)" in summary and summary.count("| push_cube_with_cube | mppi |") == 2
    assert (out / "obstacle_clearance_vs_costs_d_safe.png").stat().st_size > 1000


def test_sim_perturb_draws_seeded_worlds_per_trial_and_records_them():
    import yaml

    from torchcontact.config import ConfigError
    from torchcontact.evaluate import validate
    from torchcontact.planners.factory import load_planner_config
    from torchcontact.sim.perturb import parse_perturb, perturbed_tasks

    task = load_task(ROOT / "configs" / "tasks" / "push_box.yaml")
    spec = parse_perturb("friction=0.3, pusher_friction=0.3,mass=0.2")
    tasks, drawn = perturbed_tasks(task, 4, spec, seed=3)
    assert drawn == perturbed_tasks(task, 4, spec, seed=3)[1] and drawn != perturbed_tasks(task, 4, spec, seed=4)[1]
    for t, d in zip(tasks, drawn):
        assert 0.35 <= t.object.friction == d["friction"] <= 0.65 and 0.8 <= t.object.mass <= 1.2
        assert t.robot.friction == d["pusher_friction"] and t.model().rho == task.model().rho  # the planner's model stays
    assert len({d["friction"] for d in drawn}) == 4
    for bad, match in (("friction", "expected FIELD=FRACTION"), ("mass=1.5", r"fraction in \[0, 1\)"),
                       ("gravity=0.1", "unknown field 'gravity'")):
        with pytest.raises(ConfigError, match=match):
            parse_perturb(bad)
    data = yaml.safe_load((ROOT / "configs" / "tasks" / "push_box.yaml").read_text())
    data["time_limit"] = 0.5
    short = task_from_dict(data)
    cfg = load_planner_config("mppi", ["mppi.num_samples=16"])
    plain, h0, _ = validate(short, cfg, 2, 0, progress=False)
    pert, h1, _ = validate(short, cfg, 2, 0, progress=False, sim_perturb="friction=0.5,pusher_friction=0.5")
    assert "sim" not in plain[0] and set(pert[0]["sim"]) == {"friction", "pusher_friction"}
    assert not np.allclose(h0, h1)  # the worlds differ, so the trials do
