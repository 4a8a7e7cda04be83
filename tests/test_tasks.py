"""Task files: every shipped task loads; bad files fail early with the file, the field and the expectation."""
from pathlib import Path

import pytest
import yaml

from torchcontact.config import ConfigError, apply_overrides
from torchcontact.planners.factory import load_planner_config
from torchcontact.sdf import Box2D, Circle, Polygon, Tee
from torchcontact.tasks import load_task, task_from_dict

TASKS = sorted((Path(__file__).resolve().parents[1] / "configs" / "tasks").glob("*.yaml"))
SEED_TASKS = {"push_box", "push_rectangle", "push_circle", "pull_circle", "push_tee", "push_cube_with_cube"}


def test_seed_tasks_ship_and_load():
    names = {load_task(p).name for p in TASKS}
    assert SEED_TASKS <= names
    kinds = {load_task(p).name: type(load_task(p).object.sdf()) for p in TASKS}
    assert kinds["push_box"] is Box2D and kinds["push_circle"] is Circle and kinds["push_tee"] is Tee


def test_pull_circle_goal_is_on_the_pushers_side():
    t = load_task(next(p for p in TASKS if p.stem == "pull_circle"))
    ox, px, gx = t.start.object[0], t.start.robot[0], t.goal[0]
    assert (gx - ox) * (px - ox) > 0  # goal and pusher on the same side: the pusher must go around


def test_polygon_is_recentred_at_its_centroid():
    t = task_from_dict(dict(BASE, object={"shape": "polygon", "vertices": [[0, 0], [0.1, 0], [0.1, 0.03], [0.03, 0.03],
                                                                           [0.03, 0.08], [0, 0.08]]},
                            start={"object": [0, 0, 0], "robot": [-0.15, 0.0]}))
    sdf = t.object.sdf()
    assert isinstance(sdf, Polygon)
    v = sdf.vertices.numpy()
    from torchcontact.tasks import polygon_centroid

    assert abs(polygon_centroid(v)).max() < 1e-12


BASE = {"name": "t", "object": {"shape": "box", "size": [0.1, 0.1]}, "robot": {},
        "start": {"object": [0.0, 0.0, 0.0], "robot": [-0.1, 0.0]}, "goal": [0.3, 0.1, 0.5]}


@pytest.mark.parametrize("patch, match", [
    ({"object": {"shape": "box", "size": [0.1, 0.1], "mas": 1.0}}, r"unknown field 'object.mas'; did you mean 'object.mass'"),
    ({"object": {"shape": "box", "size": [0.1, 0.1], "mass": -1.0}}, r"object: mass must be in \[1e-6, 1e4\] kg"),
    ({"object": {"shape": "blob"}}, r"shape must be one of"),
    ({"object": {"shape": "box"}}, r"needs the field 'size'"),
    ({"object": {"shape": "box", "size": "big"}}, r"object.size must be a list"),
    ({"object": {"shape": "box", "size": [0.1, -0.1]}}, r"size"),
    ({"start": {"object": [0, 0, 0], "robot": [-0.03, 0.0]}}, r"start.robot overlaps the object"),
    ({"goal": [3.0, 0.0, 0.0]}, r"goal \[3.0, 0.0\] is outside the table"),
    ({"goal": [0.1, 0.1]}, r"goal must have 3 entries"),
    ({"robot": {"kind": "arm"}}, r"kind must be one of"),
    ({"time_limit": "long"}, r"time_limit must be a finite number"),
])
def test_bad_task_files_fail_with_file_and_field(tmp_path, patch, match):
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump({**BASE, **patch}))
    with pytest.raises(ConfigError, match=match) as e:
        load_task(f)
    assert str(f) in str(e.value)


CUBE = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "tasks" / "push_cube_with_cube.yaml").read_text())


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["obstacles"][0].update(pose=[0.35, 0.0, 0.0]), r"obstacles\[0\] .* overlaps the object at goal"),
    (lambda d: d["obstacles"][0].pop("pose"), r"obstacles\[0\] \(pose \[0.0, 0.0, 0.0\]\) overlaps the object at start.object"),
    (lambda d: d["obstacles"][0].update(pose=[-0.1, 0.0, 0.0]), r"obstacles\[0\] .* overlaps the pusher at start.robot"),
    (lambda d: d["obstacles"][1].update(size=[0.01, 0.01], pose=[0.36, 0.01, 0.0]), r"obstacles\[1\] .* overlaps the object at goal"),
    (lambda d: d["robot"].update(radius=1e-5), r"robot.radius 1e-05 m .* needs 3e\+03 model sub-steps per control step"),
    (lambda d: d["robot"].update(radius=5e-324), r"robot.radius 5e-324 m .* sub-steps"),
    (lambda d: d["robot"].update(max_speed=1e6), r"sub-steps per control step"),
    (lambda d: d.update(dt=1e-7), r"time_limit 25.0 s at dt 1e-07 s is 2.5e\+08 control steps"),
    (lambda d: d["object"].update(mass=1e-20), r"mass must be in \[1e-6, 1e4\] kg"),  # MuJoCo's mjMINVAL
    (lambda d: d["object"].update(height=1e-6), r"height must be in \[0.001, 10.0\] m"),  # MuJoCo's A + B >= C
])
def test_tasks_that_could_only_run_to_their_limit_or_never_finish_are_refused(edit, match):
    import copy

    data = copy.deepcopy(CUBE)
    edit(data)
    with pytest.raises(ConfigError, match=match):
        task_from_dict(data, "cube.yaml")


def _polygon(vertices):
    return lambda d: (d["object"].pop("size"), d["object"].update(shape="polygon", vertices=vertices))


@pytest.mark.parametrize("edit, match", [
    (_polygon([[0, 0], [0.1, 0.1], [0.1, 0], [0, 0.1]]), r"self-intersecting: edge 0 crosses edge 2"),  # a bowtie
    (_polygon([[0, 0], [0.05, 0], [0.1, 0]]), r"enclose zero area"),  # collinear: the centroid would divide by 0
    (_polygon([]), r"vertices must have shape \(V, 2\)"),
])
def test_a_degenerate_polygon_is_refused_for_what_it_is(edit, match):
    import copy

    data = copy.deepcopy(CUBE)
    edit(data)
    with pytest.raises(ConfigError, match=match):
        task_from_dict(data, "cube.yaml")


def test_missing_field_and_unreadable_file(tmp_path):
    f = tmp_path / "t.yaml"
    f.write_text(yaml.safe_dump({k: v for k, v in BASE.items() if k != "goal"}))
    with pytest.raises(ConfigError, match="missing required field 'goal'"):
        load_task(f)
    f.write_text("name: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_task(f)
    with pytest.raises(ConfigError, match="no such file"):
        load_task(tmp_path / "nope.yaml")


def test_planner_overrides():
    cfg = load_planner_config("mppi", ["planner.mppi.num_samples=64", "costs.approach=2.5"])
    assert cfg.mppi["num_samples"] == 64 and cfg.costs["approach"] == 2.5
    cfg = load_planner_config("mppi", ["planner.num_samples=128", "planner.reach=0.5"])  # bare fields find their section
    assert cfg.mppi["num_samples"] == 128 and cfg.costs["reach"] == 0.5
    with pytest.raises(ConfigError, match="unknown field 'mppi.bogus'|unknown field"):
        from torchcontact.planners.factory import make_planner

        make_planner(load_task(TASKS[0]), load_planner_config("mppi", ["mppi.bogus=1"]))
    assert apply_overrides({"a": {"b": 1}}, ["a.c=[1, 2]"]) == {"a": {"b": 1, "c": [1, 2]}}


def test_numbers_in_scientific_notation_are_numbers_and_duplicate_keys_are_refused(tmp_path):
    # YAML 1.1 (PyYAML's default) reads 1e-3 as a string: every file and override here reads it as a float
    cfg = load_planner_config("mppi", ["mppi.temperature=1e-3", "mppi.noise_sigma=2E-2", "costs.goal=1e1"])
    assert (cfg.mppi["temperature"], cfg.mppi["noise_sigma"], cfg.costs["goal"]) == (1e-3, 2e-2, 10.0)
    from torchcontact.planners.factory import mppi_config

    task = load_task(TASKS[0])
    assert mppi_config(task, cfg).temperature == 1e-3
    f = tmp_path / "sci.yaml"
    base = dict(BASE, object={"shape": "box", "size": [0.1, 0.1], "mass": 1.0})
    f.write_text(yaml.safe_dump(base).replace("mass: 1.0", "mass: 1e-1"))
    assert "mass: 1e-1" in f.read_text() and load_task(f).object.mass == pytest.approx(0.1)
    f.write_text(yaml.safe_dump(BASE) + "name: u\n")  # name twice: the first would be silently lost
    with pytest.raises(ConfigError, match=r"sci.yaml: not valid YAML: duplicate key 'name'"):
        load_task(f)
    with pytest.raises(ConfigError, match="--set 'mppi.temperature=\\[1': not valid YAML"):
        load_planner_config("mppi", ["mppi.temperature=[1"])


MESH_TASK = dict(BASE, object={"shape": "mesh", "path": "data/meshes/star.obj", "sdf": "exact", "height": 0.03},
                 start={"object": [0, 0, 0], "robot": [-0.1, 0.0]})


@pytest.mark.parametrize("kind", ["exact", "grid", "neural"])
def test_mesh_task_sdfs_agree(kind, monkeypatch):
    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    obj = dict(MESH_TASK["object"], sdf=kind)
    if kind == "neural":
        obj["checkpoint"] = "data/sdf/star_2d.pt"
    t = task_from_dict(dict(MESH_TASK, object=obj))
    exact = task_from_dict(MESH_TASK).object.sdf()
    import torch

    p = (torch.rand(4000, 2, dtype=torch.float64) * 2 - 1) * 0.07
    d = t.object.sdf()(p).detach().double()
    near = exact(p).abs() < 0.01
    assert (d - exact(p)).abs()[near].mean() < 5e-4  # the body frame is the footprint's centroid in every case


def test_mesh_task_errors(monkeypatch):
    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    with pytest.raises(ConfigError, match=r"object.path: 'nope.obj' does not exist \(looked in .*, .*\)"):
        task_from_dict(dict(MESH_TASK, object=dict(MESH_TASK["object"], path="nope.obj")))
    with pytest.raises(ConfigError, match="needs the field 'checkpoint'"):
        task_from_dict(dict(MESH_TASK, object=dict(MESH_TASK["object"], sdf="neural")))
    with pytest.raises(ConfigError, match="sdf must be one of"):
        task_from_dict(dict(MESH_TASK, object=dict(MESH_TASK["object"], sdf="magic")))


def test_relative_files_resolve_against_the_task_file_then_the_data_root(tmp_path, monkeypatch):
    """A task file's mesh and checkpoint are found beside the file, whatever the current folder; then
    under the project's data root; a missing one names the field and the folders searched."""
    import shutil

    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(tmp_path)
    star = load_task(root / "configs" / "tasks" / "push_star.yaml")  # ../../data/... beside the file
    assert Path(star.object.path).is_file() and Path(star.object.checkpoint).is_file()
    (tmp_path / "mine").mkdir()
    shutil.copy(root / "data" / "meshes" / "star.obj", tmp_path / "mine" / "plus.obj")
    text = (root / "configs" / "tasks" / "push_star.yaml").read_text()
    f = tmp_path / "mine" / "t.yaml"
    f.write_text(text.replace("../../data/meshes/star.obj", "plus.obj").replace("../../data/sdf/star_2d.pt",
                                                                                "data/sdf/star_2d.pt"))
    monkeypatch.chdir(root / "tests")
    t = load_task(f)  # plus.obj beside the file, the checkpoint under the data root
    assert Path(t.object.path) == (tmp_path / "mine" / "plus.obj").resolve()
    assert Path(t.object.checkpoint) == (root / "data" / "sdf" / "star_2d.pt").resolve()
    f.write_text(text.replace("../../data/meshes/star.obj", "gone.obj"))
    with pytest.raises(ConfigError) as e:
        load_task(f)
    msg = str(e.value)
    assert str(f) in msg and "object.path: 'gone.obj' does not exist" in msg
    assert str(tmp_path / "mine") in msg and str(root) in msg
    f.write_text(text.replace("../../data/meshes/star.obj", "."))
    with pytest.raises(ConfigError, match="is a folder, not a file"):
        load_task(f)


def test_fields_a_shape_does_not_use_and_sections_a_planner_does_not_read_are_refused():
    import copy

    data = copy.deepcopy(BASE)
    data["object"] = {"shape": "box", "size": [0.1, 0.1], "radius": 0.05}
    with pytest.raises(ConfigError, match="shape 'box' does not use the field 'radius' .*uses size"):
        task_from_dict(data, "t.yaml")
    with pytest.raises(ConfigError, match="planner 'mppi' does not read a 'crisp' section"):
        load_planner_config("mppi", ["crisp.bogus=1"])
    with pytest.raises(ConfigError, match="planner 'crisp-ik' does not read a 'mppi' section"):
        load_planner_config("crisp-ik", ["mppi.num_samples=8"])
