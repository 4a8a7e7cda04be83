"""The xArm6: one description, read by pytorch-kinematics and by MuJoCo, and the two agree."""
import math

import numpy as np
import pytest
import torch

from torchcontact.robots import ArmKinematics, EndEffector
from torchcontact.robots.xarm6 import JOINTS, VELOCITY_LIMIT, lower_limits, mjcf_body, upper_limits

D64 = torch.float64


def _mujoco_arm(base_pos, base_yaw, ee=EndEffector()):
    import mujoco

    body, acts = mjcf_body(base_pos, base_yaw, ee)
    xml = f"""<mujoco><compiler angle="radian"/><worldbody>{body}</worldbody><actuator>{acts}</actuator></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def _random_q(n, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = np.maximum(lower_limits(), -math.pi), np.minimum(upper_limits(), math.pi)
    return rng.uniform(lo, hi, (n, 6))


def test_flange_at_zero_angles_is_ufactorys():
    k = ArmKinematics(dtype=D64)
    T = k.flange(torch.zeros(6, dtype=D64))
    assert torch.allclose(T[:3, 3], torch.tensor([0.207, 0.0, 0.112], dtype=D64), atol=1e-9)
    assert torch.allclose(k.tip(torch.zeros(6, dtype=D64)), torch.tensor([0.207, 0.0, 0.112 - 0.18], dtype=D64))


@pytest.mark.parametrize("ee", [EndEffector(), EndEffector(kind="plate", stick_length=0.15)])
def test_pytorch_kinematics_and_mujoco_agree_at_100_configurations(ee):
    import mujoco

    base, yaw = (0.3, -0.2, 0.05), 0.8
    m = _mujoco_arm(base, yaw, ee)
    d = mujoco.MjData(m)
    k = ArmKinematics(base, yaw, ee, dtype=D64)
    qs = _random_q(100)
    pk_frames = k.frames_pk(torch.tensor(qs))
    fused = k.frames(torch.tensor(qs))
    assert (pk_frames - fused).abs().max() < 1e-6  # the planners' fused pass is pytorch-kinematics'
    adr = [m.jnt_qposadr[m.joint(n).id] for n, *_ in JOINTS]
    fl, tp = m.site("flange").id, m.site("tip").id
    for i, q in enumerate(qs):
        d.qpos[adr] = q
        mujoco.mj_kinematics(m, d)
        assert np.abs(d.site_xpos[tp] - pk_frames[i, 7, :3, 3].numpy()).max() < 1e-6
        assert np.abs(d.site_xpos[fl] - pk_frames[i, 6, :3, 3].numpy()).max() < 1e-6
        assert np.abs(d.site_xmat[fl].reshape(3, 3) - pk_frames[i, 6, :3, :3].numpy()).max() < 1e-6


def test_limits_and_actuators_in_the_mjcf_are_the_tables():
    m = _mujoco_arm((0, 0, 0), 0.0)
    for n, _, _, _, _, lo, hi in JOINTS:
        j = m.joint(n)
        assert j.limited and np.allclose(j.range, [lo, hi])
        a = m.actuator(f"{n}_vel")
        assert np.allclose(a.ctrlrange, [-VELOCITY_LIMIT, VELOCITY_LIMIT])


def test_tip_jacobian_matches_finite_differences():
    k = ArmKinematics((0.1, 0.2, 0.0), 0.3, dtype=D64)
    q = torch.tensor(_random_q(5, seed=1))
    J = k.jacobian(q)
    eps = 1e-6
    for j in range(6):
        dq = torch.zeros(6, dtype=D64)
        dq[j] = eps
        fd = (k.tip(q + dq) - k.tip(q - dq)) / (2 * eps)
        assert torch.allclose(J[:, :3, j], fd, atol=1e-7), j
        # angular rows: the flange's rotation rate about the world axes
        Rp, Rm = k.flange(q + dq)[:, :3, :3], k.flange(q - dq)[:, :3, :3]
        W = (Rp - Rm) / (2 * eps) @ k.flange(q)[:, :3, :3].transpose(-1, -2)
        w = torch.stack((W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]), -1)
        assert torch.allclose(J[:, 3:, j], w, atol=1e-6), j
    # and the fused pass differentiates to the same tip Jacobian
    qq = q[0].clone().requires_grad_(True)
    Ja = torch.autograd.functional.jacobian(k.tip, qq)
    assert torch.allclose(Ja, J[0, :3], atol=1e-9)


def test_batch_shapes_and_bad_input():
    k = ArmKinematics()
    q = torch.zeros(4, 3, 6)
    assert k.tip(q).shape == (4, 3, 3) and k.frames(q).shape == (4, 3, 8, 4, 4)
    p0, p1 = k.capsules(q)
    assert p0.shape == p1.shape == (4, 3, len(k.capsule_radius), 3)
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 6\)"):
        k.tip(torch.zeros(5))
    with pytest.raises(ValueError, match="end effector kind"):
        EndEffector(kind="gripper")
