"""Gradients in the user's hands: the pushing rollout and MPPI's plan against central finite differences
in float64, to the initial state, the controls, the physical parameters and a neural SDF's weights."""
import pytest
import torch

from torchcontact import LimitSurface, MPPI, MPPIConfig, PlanarPushing, Pusher, PushingObjective, sdf

D64 = torch.float64


def _model(mu=0.3):
    return PlanarPushing(sdf.Box2D([0.1, 0.1]), LimitSurface(1.0, 0.5, 0.07), Pusher.disk(0.01), pusher_friction=mu,
                         dt=0.05)


def _central(f, x, eps=1e-6):
    """Central differences of ``f`` (a tensor function) at ``x`` -> ``(f.numel(), x.numel())``."""
    x = x.detach()
    cols = []
    for i in range(x.numel()):
        d = torch.zeros_like(x).flatten()
        d[i] = eps
        d = d.reshape(x.shape)
        cols.append(((f(x + d) - f(x - d)) / (2 * eps)).flatten())
    return torch.stack(cols, -1)


def _jacobian(f, x):
    return torch.autograd.functional.jacobian(f, x.detach()).reshape(-1, x.numel())


# pusher 2 mm from the box's -x face, 1 cm off centre: it touches during the first step
STICK = (torch.tensor([0.0, 0.0, 0.0, -0.062, 0.01], dtype=D64), torch.tensor([[0.25, 0.0]] * 4, dtype=D64), 0.8)
SLIDE = (torch.tensor([0.0, 0.0, 0.0, -0.062, 0.01], dtype=D64), torch.tensor([[0.2, 0.15]] * 4, dtype=D64), 0.05)
FREE = (torch.tensor([0.0, 0.0, 0.3, -0.15, 0.1], dtype=D64), torch.tensor([[-0.1, 0.05]] * 4, dtype=D64), 0.3)


@pytest.mark.parametrize("case", [STICK, SLIDE, FREE], ids=["sticking", "sliding", "free"])
def test_rollout_gradients_match_central_differences(case):
    x0, u, mu = case
    m = _model(mu)
    rho0, mu0 = torch.tensor(m.rho, dtype=D64), torch.tensor(mu, dtype=D64)

    def final(x=x0, c=u, rho=rho0, f=mu0):
        return m.with_params(rho=rho, pusher_friction=f).rollout(x, c)[-1]

    states = final()
    body = torch.stack(((states[3] - states[0]) * torch.cos(states[2]) + (states[4] - states[1]) * torch.sin(states[2]),
                        (states[4] - states[1]) * torch.cos(states[2]) - (states[3] - states[0]) * torch.sin(states[2])))
    moved = ((states[:3] - x0[:3]).abs() > 1e-4).any()
    if case is FREE:
        assert not moved
    else:
        assert moved
        # sticking: the contact stays near where it was on the body (y = 1 cm; the rotation's second-order
        # correction moves it 2 mm in 4 steps); sliding: it slides along the face, several times as far
        slid = abs(float(body[1]) - 0.01)
        assert (slid < 3e-3) if case is STICK else (slid > 5e-3)
    for name, x in (("x0", x0), ("controls", u), ("rho", rho0), ("pusher_friction", mu0)):
        f = {"x0": lambda v: final(x=v), "controls": lambda v: final(c=v), "rho": lambda v: final(rho=v),
             "pusher_friction": lambda v: final(f=v)}[name]
        J, N = _jacobian(f, x), _central(f, x)
        assert torch.allclose(J, N, atol=1e-6, rtol=1e-4), (name, (J - N).abs().max())
    if case is FREE:  # nothing touches: the object does not depend on the pusher's controls
        assert _jacobian(lambda v: final(c=v)[:3], u).abs().max() == 0


def test_parameters_differ_per_problem_in_a_batch():
    """B problems, B parameter sets: each row rolls out as its own model does."""
    m = _model()
    x0, u, _ = STICK
    rho = torch.tensor([0.02, 0.04, 0.08], dtype=D64)
    mu = torch.tensor([0.05, 0.3, 0.8], dtype=D64)
    batch = m.with_params(rho=rho, pusher_friction=mu).rollout(x0.expand(3, 5), u.expand(3, 4, 2))
    for i in range(3):
        alone = m.with_params(rho=float(rho[i]), pusher_friction=float(mu[i])).rollout(x0, u)
        assert torch.allclose(batch[i], alone, atol=1e-12)
    assert not torch.allclose(batch[0], batch[2])
    with pytest.raises(ValueError, match="rho must be finite and > 0"):
        m.with_params(rho=torch.tensor([0.02, -1.0]))
    with pytest.raises(ValueError, match="pusher_friction must be finite and >= 0"):
        m.with_params(pusher_friction=torch.tensor(float("nan")))


def test_rollout_is_differentiable_in_a_neural_sdfs_weights():
    """A trained neural SDF of the box, being fine-tuned: the rollout's gradient to its last layer's weights."""
    from pathlib import Path

    from torchcontact.sdf.neural import NeuralSDF

    net = NeuralSDF.load(Path(__file__).resolve().parents[1] / "data" / "sdf" / "box_2d.pt").double()
    net.requires_grad_(True)
    m = PlanarPushing(net, LimitSurface(1.0, 0.5, 0.07), Pusher.disk(0.01), dt=0.05)
    x0, u, _ = STICK
    w = [p for p in net.parameters() if p.ndim == 2][-1]  # the last linear layer
    w0 = w.detach().clone()
    idx = [(0, 0), (0, 1), (0, 2)]

    def final(delta):
        with torch.no_grad():
            w.copy_(w0)
            for k, i in enumerate(idx):
                w[i] += delta[k]
        return m.rollout(x0, u)[-1, :3]

    out = final(torch.zeros(3, dtype=D64))
    assert out[0] > 0.01  # the learned box is pushed
    rows = torch.tensor([i for i, _ in idx]), torch.tensor([j for _, j in idx])
    g = torch.stack([torch.autograd.grad(out[j], w, retain_graph=True)[0][rows] for j in range(3)])
    N = _central(final, torch.zeros(3, dtype=D64))
    with torch.no_grad():
        w.copy_(w0)
    assert g.abs().max() > 0 and torch.allclose(g, N, atol=1e-6, rtol=1e-3), (g, N)


def test_mppi_plan_is_differentiable_with_the_noise_held_fixed():
    m = _model()
    obj = PushingObjective(m)
    cfg = MPPIConfig(num_samples=32, horizon=8, noise_sigma=0.1, u_min=-0.3, u_max=0.3, spline="linear", num_knots=4,
                     iterations=2, temperature=0.5, dtype="float64")
    mppi = MPPI(m, obj, cfg)
    x0 = torch.tensor([[0.0, 0.0, 0.0, -0.07, 0.0], [0.0, 0.0, 0.2, -0.07, 0.02]], dtype=D64)
    goal = torch.tensor([[0.2, 0.05, 0.3], [0.15, -0.05, 0.0]], dtype=D64)

    def plan(x=x0, g=goal, rho=None):
        mppi.model = m if rho is None else m.with_params(rho=rho)
        mppi.reset(2, seeds=[0, 1])  # the same noise in every call
        return mppi.command(x, {"goal": g}, differentiable=True).plan

    p = plan(g=goal.clone().requires_grad_(True))
    assert p.requires_grad and not mppi.mean.requires_grad  # the stored warm start is a constant
    for name, x, f in (("goal", goal, lambda v: plan(g=v)), ("x0", x0, lambda v: plan(x=v)),
                       ("rho", torch.tensor(m.rho, dtype=D64), lambda v: plan(rho=v))):
        J, N = _jacobian(f, x), _central(f, x)
        assert J.abs().max() > 0, name
        assert torch.allclose(J, N, atol=1e-6, rtol=1e-3), (name, (J - N).abs().max())
    mppi.model = m
    mppi.reset(2, seeds=[0, 1])
    plain = mppi.command(x0, {"goal": goal})
    assert not plain.plan.requires_grad and torch.allclose(plain.plan, p.detach())


def test_arm_rollout_is_differentiable_in_the_pushing_parameters():
    """The xArm6's tip pushes the cube off centre: the object's final pose against central differences
    in rho and the tip-object friction, through ArmPushing.with_params."""
    from pathlib import Path

    from torchcontact.tasks import load_task

    task = load_task(Path(__file__).resolve().parents[1] / "configs" / "tasks" / "xarm6_push_cube.yaml")
    m = task.model()
    kin = task.robot.kinematics(D64)
    q = torch.tensor(task.start_state()[3:], dtype=D64)
    qd = []
    v = torch.tensor([0.2, 0.03, 0.0, 0.0, 0.0, 0.0], dtype=D64)[:, None]  # tip velocity, m/s: in, slightly sideways
    for _ in range(15):
        qd.append(torch.linalg.lstsq(kin.jacobian(q), v).solution[:, 0])
        q = kin.clamp(q + m.dt * qd[-1])
    u = torch.stack(qd)
    x0 = torch.tensor(task.start_state(), dtype=D64)
    m.kin = kin

    def final(rho=torch.tensor(m.planar.rho, dtype=D64), mu=torch.tensor(m.planar.mu_p, dtype=D64)):
        return m.with_params(rho=rho, pusher_friction=mu).rollout(x0, u)[-1, :3]

    assert (final() - x0[:3]).abs().max() > 0.01  # the tip pushed the cube
    for f, x in ((lambda r: final(rho=r), torch.tensor(m.planar.rho, dtype=D64)),
                 (lambda f_: final(mu=f_), torch.tensor(m.planar.mu_p, dtype=D64))):
        J, N = _jacobian(f, x), _central(f, x)
        assert J.abs().max() > 0 and torch.allclose(J, N, atol=1e-6, rtol=1e-4), (J, N)
