"""Pushing with the xArm6: the joint-velocity model, the arm's costs, task validation and MuJoCo."""

import numpy as np
import pytest
import torch

from torchcontact.robots.ik import IKError, check_joint_targets, solve_ik
from torchcontact.tasks import load_task, task_from_dict

TASK = "configs/tasks/xarm6_push_cube.yaml"


@pytest.fixture(scope="module")
def task():
    return load_task(TASK)


def _towards(model, q, v_tip, steps):
    """Joint velocities that move the tip at v_tip (m/s, world) by resolved rates, stick kept vertical."""
    out = []
    v = torch.cat((torch.tensor(v_tip, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)))[:, None]
    for _ in range(steps):
        J = model.kin.jacobian(q).double()
        qd = torch.linalg.lstsq(J, v).solution[:, 0].float()
        out.append(qd)
        q = model.integrate(q, qd)
    return torch.stack(out)


def test_rollout_integrates_within_limits_and_appends_the_tip(task):
    m = task.model()
    x0 = torch.tensor(task.start_state())
    U = torch.zeros(3, 10, 6)
    U[1, :, 2] = 50.0  # joint3 driven far past its upper limit
    S = m.rollout(x0, U)
    assert S.shape == (3, 11, 12)
    assert torch.allclose(S[0, :, 3:9], x0[3:].expand(11, 6))
    assert float(S[1, -1, 5]) == pytest.approx(float(m.kin.upper[2]))
    assert torch.allclose(S[..., 9:], m.kin.tip(S[..., 3:9]), atol=1e-6)
    assert torch.allclose(m.step(x0, U[1, 0]), S[1, 1, :9])


def test_the_tip_pushes_the_cube_only_at_the_cube(task):
    m = task.model()
    x0 = torch.tensor(task.start_state())
    push = m.rollout(x0, _towards(m, x0[3:], [0.2, 0.0, 0.0], 20))
    assert float(push[-1, 0]) > 0.03 and abs(float(push[-1, 2])) < 0.05  # a centre push: straight on
    lift = _towards(m, x0[3:], [0.0, 0.0, 0.2], 8)
    up = m.rollout(x0, lift)[-1]
    over = m.rollout(up[:9], _towards(m, up[3:9], [0.2, 0.0, 0.0], 20))
    assert float(over[-1, 11]) > task.object.height + m.pusher.radius
    assert torch.allclose(over[:, :3], torch.zeros_like(over[:, :3]))  # over the top: no contact


def test_arm_costs_see_height_tilt_table_and_limits(task):
    from torchcontact.planners.factory import load_planner_config, make_planner

    planner = make_planner(task, load_planner_config("torchcontact/configs/planners/xarm6-mppi.yaml"))
    obj, m = planner.objective, planner.model
    x0 = torch.tensor(task.start_state())
    goal = torch.tensor(task.goal)[None, None]
    zero = torch.zeros(1, 1, 5, 6)  # (B, K, T, nu)
    t0 = obj(m.rollout(x0, zero), zero, {"goal": goal})
    assert all(torch.isfinite(v).all() for v in t0.values())
    for k in ("height", "rpy", "table_clearance", "joint_limit"):
        assert float(t0[k]) < 1e-3, k
    down = m.rollout(x0, _towards(m, x0[3:], [0.0, 0.0, -0.3], 5)[None, None])
    t1 = obj(down, zero, {"goal": goal})
    assert float(t1["height"]) > 0.1 and float(t1["table_clearance"]) > 0.0
    twist = torch.zeros(1, 1, 5, 6)
    twist[..., 4] = 1.0  # joint5 tilts the stick
    t2 = obj(m.rollout(x0, twist), twist, {"goal": goal})
    assert float(t2["rpy"]) > 0.01


def test_the_planar_projector_keeps_height_and_tilt(task):
    kin = task.robot.kinematics(torch.float64)
    q = torch.tensor(task.start_state()[3:], dtype=torch.float64)
    P = kin.planar_projector(q)
    J = kin.jacobian(q)
    dq = P @ torch.randn(6, 20, dtype=torch.float64)
    assert (J[[2, 3, 4]] @ dq).abs().max() < 1e-4
    assert (J[[0, 1]] @ dq).abs().max() > 1e-2


def test_unreachable_base_and_bad_joints_are_refused(task):
    import yaml

    data = yaml.safe_load(open(TASK))
    data["robot"]["base"] = [-1.5, 0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="out of the xArm6's reach"):
        task_from_dict(data)
    data["robot"]["base"] = [-0.42, 0.0, 0.0, 0.0]
    data["robot"]["joint_speed"] = 5.0
    with pytest.raises(ValueError, match="joint_speed"):
        task_from_dict(data)
    kin = task.robot.kinematics(torch.float64)
    with pytest.raises(IKError, match=r"joint3 = 1\.0000 rad is outside its limits"):
        check_joint_targets(kin, torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    q, err, tilt = solve_ik(kin, torch.tensor([[0.1, 0.05, 0.03]], dtype=torch.float64))
    assert float(err) < 1e-4 and float(tilt) < 1e-3
    check_joint_targets(kin, q)


def test_mujoco_scene_state_and_a_short_closed_loop(task):
    import mujoco

    from torchcontact.evaluate import validate
    from torchcontact.planners.factory import load_planner_config
    from torchcontact.sim.scene import ArmSimState, build_scene

    m = build_scene(task).model()
    d = mujoco.MjData(m)
    io = ArmSimState(m, task)
    s = np.asarray(task.start_state())
    io.set_planar(d, s)
    mujoco.mj_forward(m, d)
    assert np.allclose(io.planar(d), s, atol=1e-9)
    tip = task.robot.kinematics(torch.float64).tip(torch.tensor(s[3:])).numpy()
    assert np.abs(io.tip(d) - tip).max() < 1e-6
    assert io.link_table_penetration(d) == 0.0 and io.joint_limit_excess(d) == 0.0
    import dataclasses

    short = dataclasses.replace(task, time_limit=0.5)
    cfg = load_planner_config("torchcontact/configs/planners/xarm6-mppi.yaml", ["mppi.num_samples=32", "mppi.iterations=1"])
    records, history, _ = validate(short, cfg, trials=2, seed=0, progress=False)
    assert history.shape == (11, 2, 9)
    for r in records:
        assert r["link_table_penetration"] < 0.005 and r["joint_limit_excess"] == 0.0
    tips = task.robot.kinematics(torch.float64).tip(torch.tensor(history[-1, :, 3:])).numpy()
    assert np.abs(tips[:, 2] - task.push_height).max() < 0.01  # the servos hold the tip at pushing height


@pytest.mark.parametrize("planner", ["crisp-ik", "torchcontact/configs/planners/xarm6-crisp-mppi.yaml"])
def test_crisp_planners_drive_the_arm(task, planner):
    from torchcontact.planners.factory import load_planner_config, make_planner

    over = ["mppi.num_samples=32", "mppi.iterations=1"] if planner.endswith("yaml") else []
    p = make_planner(task, load_planner_config(planner, over))
    x = torch.tensor([task.start_state()] * 2)
    goal = torch.tensor([task.goal] * 2)
    p.reset(2)
    for _ in range(3):
        u = p.act(x, goal)
        assert u.shape == (2, 6) and float(u.abs().max()) <= task.robot.joint_speed + 1e-5
        x = p.model.step(x, u)
    assert p.reference.source.plans == 2  # one CRISP plan per problem, in the tip's planar frame
    tip = p.model.tip(x[:, 3:])
    assert (tip[:, 2] - task.push_height).abs().max() < 0.01


def test_resolved_rate_follows_tip_commands_and_stops_at_limits(task):
    from torchcontact.robots.ik import ResolvedRate

    kin = task.robot.kinematics(torch.float64)
    rr = ResolvedRate(kin, task.push_height, task.robot.joint_speed, task.dt)
    q = torch.tensor([task.start_state()[3:]], dtype=torch.float64)
    qd = rr.joint_velocities(q, torch.tensor([[0.1, -0.05]], dtype=torch.float64))
    v = (kin.jacobian(q) @ qd[..., None])[0, :, 0]
    assert torch.allclose(v[:2], torch.tensor([0.1, -0.05], dtype=torch.float64), atol=5e-3)
    assert v[2:].abs().max() < 5e-3  # height and tilt held
    assert rr.limit_stops == 0
    at_limit = q.clone()
    at_limit[0, 2] = float(kin.upper[2])  # joint3 at its upper limit
    free = ResolvedRate(kin, task.push_height, task.robot.joint_speed, task.dt)
    cmd = torch.tensor([[0.2, 0.0]], dtype=torch.float64)
    kin_free = task.robot.kinematics(torch.float64)
    kin_free.upper = kin_free.upper + 1.0  # the same arm with room past joint3's limit
    free.kin = kin_free
    if float(free.joint_velocities(at_limit, cmd)[0, 2]) < 0:
        cmd = -cmd  # the command that drives joint3 up, past its limit
    assert float(free.joint_velocities(at_limit, cmd)[0, 2]) > 0
    qd = rr.joint_velocities(at_limit, cmd)
    assert float(qd[0, 2]) == 0.0 and rr.limit_stops == 1
    assert ((at_limit + task.dt * qd) <= kin.upper + 1e-12).all()


def test_realtime_arm_config_is_the_crisp_mppi_config_compiled():
    from torchcontact.planners.factory import load_planner_config

    base = load_planner_config("torchcontact/configs/planners/xarm6-crisp-mppi.yaml")
    rt = load_planner_config("torchcontact/configs/planners/xarm6-crisp-mppi-realtime.yaml")
    assert rt.mppi.pop("compile") is True and "compile" not in base.mppi
    assert rt.mppi == base.mppi and rt.crisp == base.crisp and rt.costs == base.costs and rt.name == base.name
    assert rt.crisp["replan_async"] and rt.crisp["replan_iterations"] == 5


def test_planner_config_extends_is_checked(tmp_path):
    from torchcontact.config import ConfigError
    from torchcontact.planners.factory import load_planner_config

    bad = tmp_path / "bad.yaml"
    bad.write_text("extends: missing.yaml\nmppi: {compile: true}\n")
    with pytest.raises(ConfigError, match="missing.yaml"):
        load_planner_config(str(bad))
    loop = tmp_path / "loop.yaml"
    loop.write_text("extends: loop.yaml\n")
    with pytest.raises(ConfigError, match="deep"):
        load_planner_config(str(loop))
