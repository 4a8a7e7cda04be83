"""The learned twist residual: exact where the physics leaves the object still, differentiable, fitted
when the data need it and refused when it is broken or belongs to another task."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcontact.config import ConfigError
from torchcontact.dynamics.residual import TwistResidual
from torchcontact.model_params import load_params, object_fingerprint, residual_path, save_params
from torchcontact.sysid import PushLog, fit, random_pushes
from torchcontact.tasks import load_task

ROOT = Path(__file__).resolve().parents[1]
BOX = ROOT / "configs" / "tasks" / "push_box.yaml"


def _net(task, scale=0.3, seed=1):
    """A residual with random weights of size ``scale`` (a world the physics does not explain)."""
    net = TwistResidual(0.05, task.robot.max_speed, task.dt, seed=seed)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * scale)
    return net.requires_grad_(False)


def _pushes(task, n, seed):
    starts, vels = random_pushes(task, n, np.random.default_rng(seed))
    steps = int(round(1.0 / task.dt))
    return torch.tensor(starts), torch.tensor(vels)[:, None].expand(-1, steps, 2).contiguous()


def _log(task, model, n, seed):
    x0, u = _pushes(task, n, seed)
    with torch.no_grad():
        s = model.rollout(x0, u).numpy()
    t = np.broadcast_to(np.arange(u.shape[1] + 1) * task.dt, (n, u.shape[1] + 1)).copy()
    return PushLog(t, s[..., 3:5].copy(), s[..., :3].copy(), task.name, object_fingerprint(task))


def test_a_new_residual_changes_nothing_and_a_trained_one_only_moves_a_pushed_object():
    task = load_task(BOX)
    m = task.planar_model()
    x0, u = _pushes(task, 6, 0)
    plain = m.rollout(x0, u)
    fresh = m.with_params(residual=TwistResidual(0.05, task.robot.max_speed, task.dt))
    torch.testing.assert_close(fresh.rollout(x0, u), plain, rtol=0, atol=1e-12)  # to round-off
    world = m.with_params(residual=_net(task))
    out = world.rollout(x0, u)
    assert (out[:, -1, :2] - plain[:, -1, :2]).norm(dim=-1).min() > 1e-4  # every push is changed
    x = x0
    for k in range(u.shape[1]):  # step and rollout are one model
        x = world.step(x, u[:, k])
    torch.testing.assert_close(x, out[:, -1])
    net = world.residual
    f = torch.randn(4, 6, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    uniform = net.mixed(torch.full((net.members, 1, 1), 1.0 / net.members, dtype=torch.float64))
    torch.testing.assert_close(net.matrix(f), uniform.matrix(f))  # the members side by side = their mean
    torch.testing.assert_close(net.matrix(f.float()), uniform.matrix(f).float())  # in float32 too
    away = x0.clone()
    away[:, 3:] = away[:, :2] + 0.3  # pusher far from the object, moving: the object stays where it is
    still = world.rollout(away, u)
    assert torch.equal(still[..., :3], away[:, None, :3].expand(-1, u.shape[1] + 1, -1))


def test_rollout_gradients_through_the_residual_match_finite_differences():
    task = load_task(BOX)
    net = _net(task, 0.2).requires_grad_(True)
    x0, u = _pushes(task, 3, 2)
    model = task.planar_model().with_params(residual=net)
    probe = torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def loss():
        return (model.rollout(x0, u[:, :8])[:, -1, :3] * probe).sum()

    loss().backward()
    g = torch.Generator().manual_seed(1)
    checked = 0
    for p in (net.w1, net.b1, net.w2, net.w3, net.b3):
        for k in torch.randperm(p.numel(), generator=g)[:4].tolist():
            with torch.no_grad():
                v = p.view(-1)[k].item()
                p.view(-1)[k] = v + 1e-6
                up = loss().item()
                p.view(-1)[k] = v - 1e-6
                down = loss().item()
                p.view(-1)[k] = v
            fd = (up - down) / 2e-6
            assert p.grad.view(-1)[k].item() == pytest.approx(fd, rel=1e-4, abs=1e-8)
            checked += abs(fd) > 1e-6
    assert checked >= 10  # most probes see a gradient: the residual acts on these pushes


def test_fit_keeps_a_residual_the_data_need_and_it_lowers_the_heldout_error(tmp_path):
    task = load_task(BOX)
    world = task.planar_model().with_params(residual=_net(task, 0.4))
    res = fit(task, _log(task, world, 16, 0), _log(task, world, 8, 1), steps=40, residual=True)
    assert res.residual == "kept" and res.residual_net is not None
    assert res.heldout_position_error_mm_residual < 0.8 * res.heldout_position_error_mm_physical
    assert res.heldout_position_error_mm_after == pytest.approx(res.heldout_position_error_mm_residual)
    assert res.residual_oob_mm < res.residual_oob_mm_physical
    save_params(tmp_path / "box.json", task, res)
    assert json.loads((tmp_path / "box.json").read_text())["residual"] == "box.residual.pt"
    (tmp_path / "t.yaml").write_text(BOX.read_text() + "model: box.json\n")
    fitted = load_task(tmp_path / "t.yaml").planar_model()
    x0, u = _pushes(task, 4, 3)
    with torch.no_grad():
        torch.testing.assert_close(fitted.rollout(x0, u), task.planar_model().with_params(
            rho=res.rho, pusher_friction=res.pusher_friction, residual=res.residual_net).rollout(x0, u))
    assert json.dumps(res.record())  # the report holds no network


def test_broken_or_foreign_residuals_are_refused(tmp_path):
    task = load_task(BOX)
    data = dict(format="torchcontact-model-params/1", task=task.name, object=object_fingerprint(task), rho=0.04,
                pusher_friction=0.3, residual="box.residual.pt")
    (tmp_path / "box.json").write_text(json.dumps(data))

    def refused(match):
        with pytest.raises(ConfigError, match=match) as e:
            load_params(tmp_path / "box.json", task)
        assert str(tmp_path / "box.json") in str(e.value)

    refused("does not exist")
    net = TwistResidual(0.05, task.robot.max_speed, task.dt, meta=dict(object=object_fingerprint(task)))
    net.save(residual_path(tmp_path / "box.json"))
    assert load_params(tmp_path / "box.json", task)["residual"] is not None
    with torch.no_grad():
        net.w2[0, 0, 0] = float("nan")
    net.save(residual_path(tmp_path / "box.json"))
    refused("holds NaN")
    TwistResidual(0.05, task.robot.max_speed, 2 * task.dt, meta=dict(object=object_fingerprint(task))).save(
        residual_path(tmp_path / "box.json"))
    refused("fitted at dt 0.1")
    TwistResidual(0.05, task.robot.max_speed, task.dt, meta=dict(object="0123456789abcdef")).save(
        residual_path(tmp_path / "box.json"))
    refused("another object")
    residual_path(tmp_path / "box.json").write_bytes(b"not a checkpoint")
    refused("could not be read")
    with pytest.raises(ValueError, match="length must be a finite number > 0"):
        TwistResidual(0.0, 0.3, 0.05)
    with pytest.raises(ValueError, match="this model's dt is"):
        task.planar_model().with_params(residual=TwistResidual(0.05, task.robot.max_speed, 0.1))


def test_the_arm_models_tip_pushes_through_the_same_residual():
    from torchcontact.robots.ik import reach

    task = load_task(ROOT / "configs" / "tasks" / "xarm6_push_tee.yaml")
    arm = task.model()
    kin = task.robot.kinematics(torch.float64)
    # the tip along straight lines from its start towards the object's centre and sideways past it (no touch)
    s = torch.linspace(0, 1, 16, dtype=torch.float64)[:, None]
    start = torch.tensor([*task.start.robot, task.push_height], dtype=torch.float64)
    ends = torch.tensor([[0.0, 0.0, task.push_height], [0.25, -0.12, task.push_height]], dtype=torch.float64)
    q = torch.stack([reach(kin, start + s * (e - start), "tip path") for e in ends])  # (2, 16, 6)
    qd = (q[:, 1:] - q[:, :-1]) / task.dt
    x0 = torch.cat((torch.tensor(task.start.object, dtype=torch.float64).expand(2, 3), q[:, 0]), -1)
    plain = arm.rollout(x0, qd)
    assert (plain[0, -1, :2] - x0[0, :2]).norm() > 0.02 and torch.equal(plain[1, :, :3], x0[1:, :3].expand(16, 3))
    net = TwistResidual(0.05, task.robot.max_speed, task.dt)
    torch.testing.assert_close(arm.with_params(residual=net).rollout(x0, qd), plain, rtol=0, atol=1e-12)
    with torch.no_grad():
        net.w3.normal_(0, 0.3, generator=torch.Generator().manual_seed(1))
    moved = arm.with_params(residual=net).rollout(x0, qd)
    assert (moved[0, -1, :3] - plain[0, -1, :3]).abs().max() > 1e-4  # the push is corrected
    assert torch.equal(moved[1], plain[1])  # the tip passing by moves nothing
