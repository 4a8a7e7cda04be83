"""The model fitted to logged pushes: the log format and its checks, recovering known parameters, the
parameter file a task names as ``model:``, and record / fit-model through the console script."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcontact.config import ConfigError
from torchcontact.model_params import load_params, object_fingerprint, save_params
from torchcontact.sysid import PushLog, final_errors, fit, load_log, random_pushes
from torchcontact.tasks import load_task

ROOT = Path(__file__).resolve().parents[1]
BOX = ROOT / "configs" / "tasks" / "push_box.yaml"


def _model_log(task, rho, mu, n=24, seed=0):
    """Pushes logged from the task's own model with parameters (rho, mu): a log whose truth is known."""
    starts, vels = random_pushes(task, n, np.random.default_rng(seed))
    model = task.planar_model().with_params(rho=rho, pusher_friction=mu)
    steps = int(round(1.0 / task.dt))
    with torch.no_grad():
        s = model.rollout(torch.tensor(starts), torch.tensor(vels)[:, None].expand(-1, steps, 2)).numpy()
    t = np.broadcast_to(np.arange(steps + 1) * task.dt, (n, steps + 1)).copy()
    return PushLog(t, s[..., 3:5].copy(), s[..., :3].copy(), task.name, object_fingerprint(task))


def test_fit_recovers_the_parameters_that_made_the_log():
    task = load_task(BOX)
    truth = (0.03, 0.6)
    res = fit(task, _model_log(task, *truth), _model_log(task, *truth, n=8, seed=1), steps=300, residual=True)
    assert res.status in ("converged", "iteration_limit")
    assert res.rho == pytest.approx(truth[0], rel=0.03) and res.pusher_friction == pytest.approx(truth[1], rel=0.1)
    assert res.heldout_position_error_mm_after < 0.2 * res.heldout_position_error_mm_before
    assert res.losses[-1] < res.losses[0]
    assert res.residual == "rejected" and res.residual_net is None  # the physics explains the log
    held = _model_log(task, *truth, n=8, seed=1)
    fitted = task.planar_model().with_params(rho=res.rho, pusher_friction=res.pusher_friction)
    assert res.heldout_position_error_mm_median_after == pytest.approx(1e3 * np.median(final_errors(fitted, held)))


def test_log_round_trip_and_bad_logs_are_refused(tmp_path):
    task = load_task(BOX)
    log = _model_log(task, 0.03, 0.3, n=3)
    log.save(tmp_path / "ok.npz")
    back = load_log(tmp_path / "ok.npz", task)
    assert np.array_equal(back.object, log.object) and back.dt == pytest.approx(task.dt)
    assert [p.name for p in tmp_path.iterdir()] == ["ok.npz"]  # no temporary file left

    def bad(name, **change):
        fields = dict(time=log.time, pusher=log.pusher, object=log.object, meta=np.array(json.dumps(
            dict(format="torchcontact-push-log/1", task=task.name, object=object_fingerprint(task)))))
        fields.update(change)
        np.savez(tmp_path / name, **{k: v for k, v in fields.items() if v is not None})
        return tmp_path / name

    nan = log.object.copy()
    nan[1, 4, 2] = np.nan
    back_in_time = log.time.copy()
    back_in_time[0, 5] = back_in_time[0, 3]
    cases = [(bad("nan.npz", object=nan), r"object holds NaN.*\[1, 4, 2\]"),
             (bad("shape.npz", pusher=log.pusher[:, :, :1]), r"pusher must have shape \(3, 21, 2\)"),
             (bad("missing.npz", object=None), "field 'object' missing"),
             (bad("time.npz", time=back_in_time), "time must rise"),
             (bad("rate.npz", time=log.time * 2), "the task's dt is 0.05 s"),
             (bad("mm.npz", pusher=log.pusher * 1000, object=np.concatenate((log.object[..., :2] * 1000,
                                                                           log.object[..., 2:]), -1)), "expected metres"),
             (bad("other.npz", meta=np.array(json.dumps(dict(task="x", object="0123456789abcdef")))), "another object")]
    for path, match in cases:
        with pytest.raises(ConfigError, match=match) as e:
            load_log(path, task)
        assert str(path) in str(e.value)


def test_a_task_names_its_fitted_model_and_refuses_another_objects(tmp_path):
    task = load_task(BOX)
    res = fit(task, _model_log(task, 0.03, 0.6, n=10), steps=40)
    save_params(tmp_path / "box.json", task, res)
    text = BOX.read_text() + "model: box.json\n"
    (tmp_path / "t.yaml").write_text(text)
    fitted = load_task(tmp_path / "t.yaml")
    assert fitted.planar_model().rho == pytest.approx(res.rho) and fitted.pusher_friction == pytest.approx(res.pusher_friction)
    assert fitted.limit_surface().rho == pytest.approx(res.rho)  # CRISP's and GCS's model too
    other = (ROOT / "configs" / "tasks" / "push_circle.yaml").read_text() + f"model: {tmp_path / 'box.json'}\n"
    (tmp_path / "c.yaml").write_text(other)
    with pytest.raises(ConfigError, match="another object"):
        load_task(tmp_path / "c.yaml")
    data = json.loads((tmp_path / "box.json").read_text())
    for field, value, match in (("pusher_friction", -0.1, "pusher_friction must be a finite number >= 0"),
                                ("rho", 0.0, "rho must be a finite number > 0"), ("format", "x", "format must be")):
        (tmp_path / "b.json").write_text(json.dumps(dict(data, **{field: value})))
        with pytest.raises(ConfigError, match=match):
            load_params(tmp_path / "b.json", task)


def test_record_and_fit_model_through_the_console_script(tmp_path):
    from cli_cases import run_cli

    rc, out, err = run_cli(["record", str(BOX), "--pushes", "12", "--seed", "0", "--out", "pushes.npz"], cwd=tmp_path)
    assert rc == 0, err
    rc, out, err = run_cli(["record", str(BOX), "--pushes", "6", "--seed", "1", "--out", "held.npz"], cwd=tmp_path)
    assert rc == 0, err
    rc, out, err = run_cli(["fit-model", str(BOX), "pushes.npz", "--heldout", "held.npz", "--out", "m.json", "--report",
                         "rep", "--steps", "60"], cwd=tmp_path)
    assert rc == 0, err
    rep = json.loads((tmp_path / "rep" / "fit.json").read_text())
    assert rep["residual"] == "not fitted" and not (tmp_path / "m.residual.pt").exists()
    for k in ("heldout_position_error_mm_before", "heldout_position_error_mm_after", "fit_seconds", "rho",
              "pusher_friction", "heldout_position_error_mm_median_before", "heldout_position_error_mm_median_after"):
        assert isinstance(rep[k], float)
    assert rep["heldout_position_error_mm_after"] < rep["heldout_position_error_mm_before"]
    assert load_params(tmp_path / "m.json", load_task(BOX))["rho"] == pytest.approx(rep["rho"])
    assert (tmp_path / "rep" / "fit.png").stat().st_size > 5000
    rc, _, err = run_cli(["fit-model", str(ROOT / "configs/tasks/push_circle.yaml"), "pushes.npz", "--out", "c.json"],
                      cwd=tmp_path)
    assert rc == 2 and "another object" in err and not (tmp_path / "c.json").exists()
