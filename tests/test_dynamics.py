"""Quasi-static pushing: known motions, the motion cone's stick/slide switch, penetration, gradients."""
import math

import pytest
import torch

from torchcontact.dynamics import LimitSurface, PlanarPushing, Pusher, face_model_step, sdf_normal_model_step
from torchcontact.sdf import Box2D, Circle, Ellipse, Polygon, Tee

D64 = torch.float64
BOX = Box2D([0.1, 0.1])
LS = LimitSurface(mass=1.0, friction=0.5, radius=math.hypot(0.05, 0.05))


def model(sdf=BOX, pusher=None, **kw):
    return PlanarPushing(sdf, LS, pusher or Pusher.disk(0.01), **kw)


def test_limit_surface_constants():
    ls = LimitSurface(mass=2.0, friction=0.4, radius=0.1, c=0.3, gravity=9.8)
    assert ls.f_max == pytest.approx(0.4 * 2 * 9.8)
    assert ls.tau_max == pytest.approx(ls.f_max * 0.1 * 0.3)
    v, w = ls.twist(torch.tensor([ls.f_max, 0.0]), torch.tensor(ls.tau_max))
    assert torch.allclose(v, torch.tensor([1 / ls.f_max, 0.0])) and torch.allclose(w, torch.tensor(1 / ls.tau_max))
    with pytest.raises(ValueError, match="mass"):
        LimitSurface(mass=-1.0, friction=0.5, radius=0.1)


def test_centre_push_translates_without_rotation():
    m = model()
    x0 = torch.tensor([0.0, 0.0, 0.0, -0.07, 0.0], dtype=D64)
    X = m.rollout(x0, torch.tensor([[0.2, 0.0]], dtype=D64).expand(40, 2))
    assert X[-1, 2].abs() < 1e-12 and X[-1, 1].abs() < 1e-12
    # the box moves with the pusher once touching: pusher moved 0.4 m, the gap was 0.01 m
    assert X[-1, 0] == pytest.approx(0.39, abs=1e-9)
    # a circle pushed through its centre in any direction also translates
    mc = model(Circle(0.05))
    d = torch.tensor([math.cos(1.0), math.sin(1.0)], dtype=D64)
    x0 = torch.cat((torch.zeros(3, dtype=D64), -0.07 * d))
    X = mc.rollout(x0, (0.2 * d).expand(20, 2))
    assert X[-1, 2].abs() < 1e-12
    assert torch.allclose(X[-1, :2] / X[-1, :2].norm(), d)


@pytest.mark.parametrize("offset, sign", [(0.03, -1.0), (-0.03, 1.0)])
def test_off_centre_push_rotates_with_right_sign(offset, sign):
    m = model()
    x0 = torch.tensor([0.0, 0.0, 0.0, -0.07, offset], dtype=D64)
    X = m.rollout(x0, torch.tensor([[0.2, 0.0]], dtype=D64).expand(10, 2))
    # pushing +x above the centre turns the box clockwise (negative theta)
    assert torch.sign(X[-1, 2]) == sign and X[-1, 2].abs() > 0.05


def test_no_contact_no_motion_and_no_pulling():
    m = model()
    x0 = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.4], dtype=D64)
    X = m.rollout(x0, torch.randn(20, 2, dtype=D64) * 0.05)
    assert torch.equal(X[:, :3], x0[:3].expand(21, 3))
    # pusher touching the face and moving away: no adhesion
    x1 = torch.tensor([0.0, 0.0, 0.0, -0.06, 0.0], dtype=D64)
    X = m.rollout(x1, torch.tensor([[-0.2, 0.05]], dtype=D64).expand(10, 2))
    assert torch.equal(X[:, :3], torch.zeros(11, 3, dtype=D64))


def _cone_edges(m, c, n):
    """Contact-point velocities at the friction-cone edges: M f_edge (independent construction)."""
    k = 1 / m.ls.rho**2
    cp = torch.stack((-c[1], c[0]))
    M = torch.eye(2, dtype=D64) + k * torch.outer(cp, cp)
    t = torch.stack((-n[1], n[0]))
    return [M @ (n + s * m.mu_p * t) for s in (-1.0, 1.0)], M


def test_stick_slide_switch_follows_motion_cone():
    m = model(pusher_friction=0.3)
    c = torch.tensor([-0.05, 0.02], dtype=D64)
    n = torch.tensor([1.0, 0.0], dtype=D64)
    (v_lo, v_hi), M = _cone_edges(m, c, n)
    a_lo, a_hi = torch.atan2(v_lo[1], v_lo[0]), torch.atan2(v_hi[1], v_hi[0])
    for a in torch.linspace(-1.2, 1.2, 49, dtype=D64):
        vc = 0.001 * torch.stack((torch.cos(a), torch.sin(a)))
        f, dth = m.motion_cone(c, n, vc)
        # contact point displacement of the object: translation + rotation about the COM
        moved = f + dth * torch.stack((-c[1], c[0]))
        inside = bool(a_lo + 1e-9 < a < a_hi - 1e-9)
        outside = bool(a < a_lo - 1e-9 or a > a_hi + 1e-9)
        if inside:  # sticking: the contact point moves with the pusher
            assert torch.allclose(moved, vc, atol=1e-15)
        if outside:  # sliding: force on a cone edge, normal motion matched, tangential slip
            t = torch.stack((-n[1], n[0]))
            ratio = (f @ t) / (f @ n)
            assert abs(abs(float(ratio)) - m.mu_p) < 1e-9
            assert float(moved @ n) == pytest.approx(float(vc @ n), abs=1e-15)
            assert not torch.allclose(moved, vc, atol=1e-7)


@pytest.mark.parametrize("project, tol", [(None, 5e-4), (2, 1e-6)])
def test_penetration_bounded(project, tol):
    for sdf in (BOX, Tee(), Circle(0.05), Ellipse([0.07, 0.03]), Polygon([[0, 0], [0.1, 0], [0.1, 0.03], [0.03, 0.03], [0.03, 0.08], [0, 0.08]])):
        m = model(sdf, max_speed=0.3, project=project)
        g = torch.Generator().manual_seed(1)
        B, T = 256, 60
        ang = torch.rand(B, generator=g, dtype=D64) * 2 * math.pi
        start = torch.stack((torch.cos(ang), torch.sin(ang)), -1) * 0.12
        x0 = torch.cat((torch.zeros(B, 3, dtype=D64), start), -1)
        # head for the centre at full speed with random wiggles
        u = (-start / start.norm(dim=-1, keepdim=True) * 0.3)[:, None, :] + 0.1 * torch.randn(B, T, 2, generator=g, dtype=D64)
        u = u.clamp(-0.3, 0.3)
        X = m.rollout(x0, u)
        gap = m.contact(X)[0]
        assert gap.min() > -tol, (type(sdf).__name__, float(gap.min()))
        assert (X[:, -1, :2].norm(dim=-1) > 0.01).float().mean() > 0.5  # objects were actually pushed


def test_thin_object_is_not_tunnelled():
    thin = Box2D([0.005, 0.2])
    m = model(thin, max_speed=0.5, dt=0.1)  # 5 cm per step: sub-steps keep moves below the pusher radius
    assert m.substeps == 5
    x0 = torch.tensor([0.0, 0.0, 0.0, -0.03, 0.0], dtype=D64)
    X = m.rollout(x0, torch.tensor([[0.5, 0.0]], dtype=D64).expand(4, 2))
    assert X[-1, 0] > 0.1 and X[-1, 3] < X[-1, 0]  # the wall went ahead of the pusher


def test_cube_pusher_pushes_a_face_flat():
    m = model(pusher=Pusher.cube(0.02))
    x0 = torch.tensor([0.0, 0.0, 0.0, -0.08, 0.0], dtype=D64)
    X = m.rollout(x0, torch.tensor([[0.1, 0.0]], dtype=D64).expand(20, 2))
    assert X[-1, 0] == pytest.approx(0.1 - 0.01, abs=2e-3)  # pusher moved 0.1 m, gap 0.01 m
    assert X[:, 2].abs().max() < 1e-9
    assert m.contact(X)[0].min() > -2e-4


def test_step_matches_rollout_and_batches():
    m = model(Tee())
    x0 = torch.tensor([0.0, 0.0, 0.3, -0.05, -0.09], dtype=D64).expand(3, 4, 5)
    U = 0.2 * torch.randn(3, 4, 15, 2, dtype=D64)
    X = m.rollout(x0, U)
    assert X.shape == (3, 4, 16, 5)
    x = x0
    for t in range(15):
        x = m.step(x, U[..., t, :])
    assert torch.allclose(x, X[..., -1, :], atol=1e-12)
    assert torch.allclose(m.rollout(x0[1, 2], U[1, 2]), X[1, 2], atol=1e-12)


def test_rollout_gradients_match_finite_differences():
    m = model()
    x0 = torch.tensor([0.0, 0.0, 0.0, -0.062, 0.012], dtype=D64)
    U = torch.tensor([[0.2, 0.03]], dtype=D64).expand(6, 2).clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda u: m.rollout(x0, u)[-1, :3], (U,), eps=1e-7, atol=1e-6)
    J = torch.autograd.functional.jacobian(lambda u: m.rollout(x0, u)[-1, :3], U)
    assert J.abs().max() > 1e-3  # contact is active: the object responds to the controls


def test_face_model_is_crisp_push_box():
    ls = LimitSurface(mass=1.0, friction=0.5, radius=math.hypot(0.5, 0.25), c=0.4, gravity=9.8)
    x = torch.tensor([0.1, 0.2, 0.5], dtype=D64)
    u = torch.tensor([0.3, -0.1, 1.0, 2.0, 0.5, 0.0], dtype=D64)
    x1 = face_model_step(x, u, ls, dt=0.02)
    F = torch.tensor([2.0 + 0.0, 1.0 + 0.5], dtype=D64)
    R = torch.tensor([[math.cos(0.5), -math.sin(0.5)], [math.sin(0.5), math.cos(0.5)]], dtype=D64)
    mmg = 0.5 * 1.0 * 9.8
    tau = 0.3 * F[1] - (-0.1) * F[0]
    ref = x + 0.02 * torch.cat((R @ F / mmg, (tau / (mmg * 0.4 * math.hypot(0.5, 0.25)))[None]))
    assert torch.allclose(x1, ref)


def test_sdf_normal_model_agrees_with_face_model_and_differentiates():
    box = Box2D([1.0, 0.5])
    ls = LimitSurface(mass=1.0, friction=0.5, radius=math.hypot(0.5, 0.25))
    x = torch.tensor([[0.0, 0.0, 0.3]], dtype=D64)
    # contact on the -x face pushes along +x: lambda_2 in the face model
    x_sdf = sdf_normal_model_step(x, torch.tensor([[-0.5, 0.1, 2.0]], dtype=D64), box, ls, 0.02)
    x_face = face_model_step(x, torch.tensor([[-0.5, 0.1, 0.0, 2.0, 0.0, 0.0]], dtype=D64), ls, 0.02)
    assert torch.allclose(x_sdf, x_face)
    # on a curved outline the force direction depends on the contact point: check that derivative too
    t = 2.2
    u = torch.tensor([[0.5 * math.cos(t), 0.25 * math.sin(t), 1.5]], dtype=D64, requires_grad=True)
    ell = Ellipse([0.5, 0.25])
    assert torch.autograd.gradcheck(lambda u: sdf_normal_model_step(x, u, ell, ls, 0.02), (u,), eps=1e-6, atol=1e-6)
    J = torch.autograd.functional.jacobian(lambda u: sdf_normal_model_step(x, u, ell, ls, 0.02), u)
    assert J[0, :2, 0, :2].abs().max() > 1e-4


def test_bad_input():
    m = model()
    with pytest.raises(ValueError, match="state must be finite"):
        m.rollout(torch.tensor([0.0, float("nan"), 0, 0, 0]), torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"state must have shape \(\.\.\., 5\)"):
        m.rollout(torch.zeros(4), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="controls"):
        m.rollout(torch.zeros(5), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="pusher_friction"):
        model(pusher_friction=-0.1)
    with pytest.raises(ValueError, match="radius"):
        Pusher.disk(0.0)
    with pytest.raises(ValueError, match="2D SDF"):
        from torchcontact.sdf import Sphere
        PlanarPushing(Sphere(0.1), LS, Pusher.disk(0.01))


def test_pusher_support_reaches_farther_towards_a_cube_corner():
    from torchcontact.dynamics.pushing import Pusher

    d = torch.tensor([[1.0, 0.0], [0.0, -1.0], [math.sqrt(0.5), math.sqrt(0.5)]], dtype=torch.float64)
    assert torch.allclose(Pusher.disk(0.015).support(d), torch.full((3,), 0.015, dtype=torch.float64))
    cube = Pusher.cube(0.02)
    s = cube.support(d)
    # a face's centre is half a side out; towards the corner the outer disks reach r + |offset| = 0.0241
    assert torch.allclose(s[:2], torch.full((2,), 0.02, dtype=torch.float64))
    assert abs(float(s[2]) - (0.01 + 0.01 * math.sqrt(2))) < 1e-12


def test_rollout_is_stored_fields_first():
    # (..., T+1, 5) as a view of (5, ..., T+1): every cost reads one field over the whole trajectory
    m = model()
    X = m.rollout(torch.zeros(3, 4, 5, dtype=D64) + torch.tensor([0, 0, 0, -0.07, 0.0], dtype=D64),
                  torch.full((3, 4, 6, 2), 0.1, dtype=D64))
    assert X.shape == (3, 4, 7, 5) and X.movedim(-1, 0).is_contiguous()
    x = X[0, 0, 0]
    for t in range(6):
        x = m.step(x, torch.tensor([0.1, 0.1], dtype=D64))
        assert torch.allclose(X[0, 0, t + 1], x, atol=1e-12)


def test_controls_beyond_max_speed_are_clamped_per_axis_in_step_and_rollout():
    m = model(max_speed=0.3)
    x0 = torch.tensor([[0.0, 0.0, 0.0, -0.07, 0.01]], dtype=D64)
    fast, limit = torch.tensor([[100.0, -5.0]], dtype=D64), torch.tensor([[0.3, -0.3]], dtype=D64)
    assert torch.equal(m.step(x0, fast), m.step(x0, limit))
    assert torch.equal(m.rollout(x0, fast[:, None].expand(1, 4, 2)), m.rollout(x0, limit[:, None].expand(1, 4, 2)))
    assert float(m.step(x0, fast)[0, 3] - x0[0, 3]) == pytest.approx(0.3 * m.dt)
