"""Sweeps in parts: trials run in chunks (here or on Ray) give the records of one whole run, the store
keeps every finished trial through a kill, and a part that fails is reported without stopping the rest."""
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from cli_cases import cli_command, run_cli, short_task

ROOT = Path(__file__).resolve().parents[1]
VOLATILE = {"wall_time", "latency_ms_mean", "latency_ms_p95"}  # timings: differ between any two runs


def _clean(records):
    return [{k: v for k, v in r.items() if k not in VOLATILE} for r in records]


def _records(folder):
    return _clean(json.loads((Path(folder) / "results.json").read_text())["records"])


def test_trials_run_in_parts_give_the_records_of_the_whole_run(tmp_path):
    """Start, goal, perturbed scene and planner seed belong to the trial, not to the batch it runs in."""
    from torchcontact.evaluate import validate
    from torchcontact.planners.factory import load_planner_config
    from torchcontact.tasks import load_task

    task = load_task(short_task(tmp_path, time_limit=0.6))
    cfg = load_planner_config("mppi", ["mppi.num_samples=32"])
    kw = dict(progress=False, goals="around", sim_perturb="friction=0.3")
    whole, _, _ = validate(task, cfg, 3, 5, **kw)
    parts = validate(task, cfg, 3, 5, trial_ids=[2], **kw)[0] + validate(task, cfg, 3, 5, trial_ids=[0, 1], **kw)[0]
    assert [r["trial"] for r in parts] == [2, 0, 1]
    assert _clean(sorted(parts, key=lambda r: r["trial"])) == _clean(whole)
    assert len({json.dumps(r["sim"]) for r in whole}) == 3  # three different scenes, each kept with its trial
    for bad in ([], [3], [0, 0], [0.5]):
        with pytest.raises(ValueError, match="trial_ids"):
            validate(task, cfg, 3, 5, trial_ids=bad, **kw)


def test_a_bench_in_chunks_stores_every_trial_and_equals_one_in_whole_cells(tmp_path):
    import torchcontact.evaluate as ev
    from torchcontact.tasks import load_task

    task = load_task(short_task(tmp_path, time_limit=0.3))
    args = dict(tasks=[task], planners=["mppi"], trials=3, seed=0, sweeps=["mppi.num_samples=8,16"], progress=False)
    whole = ev.bench(out=str(tmp_path / "whole"), **args)
    parts = ev.bench(out=str(tmp_path / "parts"), chunk=2, **args)
    assert _clean(parts) == _clean(whole) and len(whole) == 6
    stored = [json.loads(line) for line in (tmp_path / "parts" / ev.STORE).read_text().splitlines()]
    assert sorted((r["mppi.num_samples"], r["trial"]) for r in stored) == [(n, t) for n in (8, 16) for t in range(3)]
    assert _records(tmp_path / "parts") == _clean(whole)
    with pytest.raises(ev.ConfigError, match="--chunk"):
        ev.bench(out=str(tmp_path / "c0"), chunk=0, **args)


def test_a_failing_part_does_not_stop_the_others_and_resume_runs_only_what_is_missing(tmp_path, monkeypatch):
    import torchcontact.evaluate as ev
    from torchcontact.tasks import load_task

    task = load_task(short_task(tmp_path, time_limit=0.3))
    args = dict(tasks=[task], planners=["mppi"], trials=2, seed=0, sweeps=["mppi.num_samples=8,16,32"], progress=False)
    whole = ev.bench(out=str(tmp_path / "whole"), **args)
    real, calls = ev.validate, []

    def fails_on_16(task, cfg, *a, **kw):
        calls.append((cfg.mppi["num_samples"], kw["trial_ids"]))
        if cfg.mppi["num_samples"] == 16 and 1 in kw["trial_ids"]:
            raise RuntimeError("the solver gave up")
        return real(task, cfg, *a, **kw)

    monkeypatch.setattr(ev, "validate", fails_on_16)
    with pytest.raises(ev.BenchFailed, match="num_samples=16") as info:
        ev.bench(out=str(tmp_path / "cut"), chunk=1, **args)
    assert "RuntimeError: the solver gave up" in info.value.failures[0][1]  # its traceback
    assert len(calls) == 6  # the parts after the failure ran
    assert len(_records(tmp_path / "cut")) == 5
    calls.clear()

    def counts(task, cfg, *a, **kw):
        calls.append((cfg.mppi["num_samples"], kw["trial_ids"]))
        return real(task, cfg, *a, **kw)

    monkeypatch.setattr(ev, "validate", counts)
    resumed = ev.bench(out=str(tmp_path / "cut"), chunk=1, resume=True, **args)
    assert calls == [(16, [1])] and _clean(resumed) == _clean(whole)


def test_a_full_disk_stops_the_bench_with_a_message_and_keeps_what_was_stored(tmp_path, monkeypatch):
    import errno

    import torchcontact.evaluate as ev
    from torchcontact.tasks import load_task

    task = load_task(short_task(tmp_path, time_limit=0.2))
    real, writes = ev.append_jsonl, []

    def full_after_one(path, objs):
        writes.append(len(objs))
        if len(writes) > 1:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, objs)

    monkeypatch.setattr(ev, "append_jsonl", full_after_one)
    with pytest.raises(ev.ConfigError, match="No space left on device.*1 trials stored before.*--resume"):
        ev.bench([task], ["mppi"], 2, 0, str(tmp_path / "b"), sweeps=["mppi.num_samples=8"], chunk=1, progress=False)
    assert len((tmp_path / "b" / ev.STORE).read_text().splitlines()) == 1


def test_a_sweep_whose_update_cannot_fit_in_memory_is_refused_before_any_work(tmp_path):
    import torchcontact.evaluate as ev
    from torchcontact.tasks import load_task

    task = load_task(short_task(tmp_path, time_limit=0.2))
    with pytest.raises(ev.ConfigError, match=r"push_box / mppi: MPPI: one update of 3 problems x num_samples=10000000000 "
                                             r"x horizon=\d+ needs about \d+\.\d GiB"):
        ev.bench([task], ["mppi"], 3, 0, str(tmp_path / "b"), sweeps=["mppi.num_samples=8,10000000000"],
                 progress=False)
    assert not (tmp_path / "b").exists()


def test_the_store_drops_a_torn_last_line_and_refuses_a_corrupt_one(tmp_path):
    from torchcontact.config import ConfigError
    from torchcontact.files import append_jsonl, read_jsonl

    f = tmp_path / "records.jsonl"
    append_jsonl(f, [{"trial": 0}, {"trial": 1, "x": float("nan")}])
    with open(f, "a") as fh:
        fh.write('{"trial": 2, "succ')  # the writer was killed mid-line
    assert read_jsonl(f) == [{"trial": 0}, {"trial": 1, "x": None}]
    assert read_jsonl(f, repair=True) == read_jsonl(f) and f.read_text().endswith("}\n")
    append_jsonl(f, [{"trial": 2}])
    assert [r["trial"] for r in read_jsonl(f)] == [0, 1, 2]
    f.write_text('{"trial": 0}\nnot json\n{"trial": 2}\n')
    with pytest.raises(ConfigError, match="line 2"):
        read_jsonl(f)
    assert read_jsonl(tmp_path / "missing.jsonl") == []


try:
    import ray
except ImportError:
    ray = None
needs_ray = pytest.mark.skipif(ray is None, reason="the Ray tests need pip install 'torchcontact[ray]'")


def _bench_args(task, *extra):
    return ["bench", str(task), "--trials", "2", "--chunk", "1", "--set", "mppi.num_samples=8,16,32",
            "--threads", "1", *extra]


@pytest.mark.parametrize("sig, where", [
    ("SIGTERM", "local"), pytest.param("SIGKILL", "ray", marks=needs_ray),  # the default run: one of each
    pytest.param("SIGKILL", "local", marks=pytest.mark.slow),
    pytest.param("SIGTERM", "ray", marks=(needs_ray, pytest.mark.slow)),
])
def test_a_bench_killed_part_way_resumes_to_the_records_of_an_uninterrupted_run(tmp_path, where, sig):
    """Killed after some of its six chunks, then `bench --resume` (here, or on Ray): the records of a run
    that was never interrupted, no temporary file left behind; a used folder without --resume is refused."""
    task = short_task(tmp_path, time_limit=0.6)
    ray_flag = ["--ray"] if where == "ray" else []
    rc, _, err = run_cli(_bench_args(task, "--out", "whole"), cwd=tmp_path)
    assert rc == 0, err
    # its own session: SIGKILL takes the local Ray cluster the bench started with it, as a killed job's would
    p = subprocess.Popen(cli_command(_bench_args(task, "--out", "cut", *ray_flag)), cwd=tmp_path, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, env=dict(os.environ, OMP_NUM_THREADS="1"), start_new_session=True)
    store = tmp_path / "cut" / "records.jsonl"
    t0 = time.monotonic()
    while (not store.is_file() or len(store.read_text().splitlines()) < 2) and p.poll() is None \
            and time.monotonic() - t0 < 300:
        time.sleep(0.05)
    if sig == "SIGKILL":
        os.killpg(p.pid, signal.SIGKILL)
    else:
        p.send_signal(signal.SIGTERM)
    p.wait(timeout=120)
    done = len(store.read_text().splitlines())
    assert 2 <= done < 6, done  # stopped part-way, with its finished trials on disk
    rc, _, err = run_cli(_bench_args(task, "--out", "cut"), cwd=tmp_path)
    assert rc != 0 and "--resume" in err  # not mixed into, not overwritten
    rc, out, err = run_cli(_bench_args(task, "--out", "cut", "--resume", *ray_flag), cwd=tmp_path)
    assert rc == 0, err
    assert _records(tmp_path / "cut") == _records(tmp_path / "whole")
    assert len(store.read_text().splitlines()) == 6  # nothing run twice
    assert not [f for f in (tmp_path / "cut").iterdir() if f.name.startswith(".partial-")]


@needs_ray
def test_train_sdf_on_ray_writes_the_checkpoints_a_local_run_writes(tmp_path):
    import torch

    meshes = [str(ROOT / "data" / "meshes" / m) for m in ("box.obj", "tee.obj")]
    rc, _, err = run_cli(["train-sdf", *meshes, "--steps", "20", "--out", "local", "--threads", "1"], cwd=tmp_path)
    assert rc == 0, err
    rc, out, err = run_cli(["train-sdf", *meshes, "--steps", "20", "--out", "ray", "--ray"], cwd=tmp_path)
    assert rc == 0, err
    for name in ("box_2d.pt", "tee_2d.pt"):
        a, b = (torch.load(tmp_path / d / name) for d in ("local", "ray"))
        assert a["meta"]["mesh_hash"] == b["meta"]["mesh_hash"] and a["meta"]["shape"] == name.split("_")[0]
        assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    rc, _, err = run_cli(["train-sdf", *meshes, "--out", "one.pt"], cwd=tmp_path)
    assert rc == 2 and "need a folder" in err
    rc, _, err = run_cli(["train-sdf", meshes[0], str(tmp_path / "nope.obj"), "--out", "x"], cwd=tmp_path)
    assert rc == 2 and "nope.obj: no such file" in err


# the dispatcher itself, on a cluster in this process (after the tests above, which start their own)
def _dies_once(marker: str) -> str:
    """Kills its worker the first time (a lost machine), answers the second time."""
    if not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(1)
    return "answered"


@pytest.fixture(scope="module")
def cluster():
    from torchcontact.dispatch import ray_init

    here = str(Path(__file__).parent)  # so the workers import this module's _dies_once
    ray_init(num_cpus=2, runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(
        [here] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}})
    yield
    ray.shutdown()


@needs_ray
def test_ray_reports_a_failing_job_with_its_traceback_and_runs_the_others(cluster):
    import math

    from torchcontact.dispatch import RayOptions, run_ray

    out = {o.job: o for o in run_ray(math.sqrt, [4.0, -1.0, 9.0], RayOptions())}
    assert out[4.0].result == 2.0 and out[9.0].result == 3.0 and out[-1.0].result is None
    assert "ValueError: math domain error" in out[-1.0].error


@needs_ray
def test_ray_retries_a_job_whose_worker_was_lost(cluster, tmp_path):
    from torchcontact.dispatch import RayOptions, run_ray

    (o,) = run_ray(_dies_once, [str(tmp_path / "a")], RayOptions(retries=2))
    assert o.result == "answered" and o.error is None
    (o,) = run_ray(_dies_once, [str(tmp_path / "b")], RayOptions(retries=0))
    assert o.result is None and "WorkerCrashedError" in o.error


@needs_ray
def test_a_cluster_whose_workers_import_another_torchcontact_is_refused(cluster, monkeypatch):
    import torchcontact
    from torchcontact.config import ConfigError
    from torchcontact.dispatch import check_workers

    check_workers()  # the same install on both sides
    monkeypatch.setattr(torchcontact, "__version__", "0.0.0-driver")
    with pytest.raises(ConfigError, match=r"workers import torchcontact .*this driver 0.0.0-driver"):
        check_workers()


@needs_ray
def test_an_unreachable_ray_address_is_refused_with_a_message(tmp_path):
    task = short_task(tmp_path, time_limit=0.2)
    rc, _, err = run_cli(["bench", str(task), "--trials", "1", "--out", "b", "--ray", "127.0.0.1:9"], cwd=tmp_path,
                      timeout=300)
    assert rc == 2 and "cannot connect to the Ray cluster at 127.0.0.1:9" in err and "Traceback" not in err, err
    assert not (tmp_path / "b" / "results.json").exists()  # refused before the folder is taken
    rc, _, err = run_cli(["bench", str(task), "--trials", "1", "--out", "b", "--ray", "headnode"], cwd=tmp_path)
    assert rc == 2 and "expected a cluster address HOST:PORT" in err, err


def test_ray_options_are_checked():
    from torchcontact.config import ConfigError
    from torchcontact.dispatch import RayOptions

    for kw, field in ((dict(cpus=0), "--ray-cpus"), (dict(gpus=-1), "--ray-gpus"), (dict(retries=-1), "retries")):
        with pytest.raises(ConfigError, match=field):
            RayOptions(**kw)
    assert RayOptions(cpus=2.5).threads == 2 and RayOptions(cpus=0.5).threads == 1
