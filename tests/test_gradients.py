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


def test_mppi_plan_is_differentiable_in_per_problem_cost_weights():
    from torchcontact.planners.costs import PushingCostConfig

    m = _model()
    cfg = MPPIConfig(num_samples=32, horizon=8, noise_sigma=0.1, u_min=-0.3, u_max=0.3, spline="linear", num_knots=4,
                     iterations=2, temperature=0.5, dtype="float64")
    x0 = torch.tensor([[0.0, 0.0, 0.0, -0.07, 0.0], [0.0, 0.0, 0.2, -0.07, 0.02]], dtype=D64)
    goal = torch.tensor([[0.2, 0.05, 0.3], [0.15, -0.05, 0.0]], dtype=D64)

    def plan(w):  # (B, 3): the goal, effort and approach weights of each problem
        c = PushingCostConfig(goal=w[:, :1], effort=w[:, 1:2], approach=w[:, 2:3])
        mppi = MPPI(m, PushingObjective(m, c), cfg)
        mppi.reset(2, seeds=[0, 1])
        return mppi.command(x0, {"goal": goal}, differentiable=True).plan

    w = torch.tensor([[1.0, 0.01, 5.0], [2.0, 0.02, 3.0]], dtype=D64)
    J, N = _jacobian(plan, w), _central(plan, w)
    assert J.abs().max() > 1e-3
    assert torch.allclose(J, N, atol=1e-7, rtol=1e-4), (J - N).abs().max()
    # a problem's plan does not depend on another problem's weights
    assert J.reshape(2, -1, 2, 3)[0, :, 1].abs().max() == 0 and J.reshape(2, -1, 2, 3)[1, :, 0].abs().max() == 0
    with pytest.raises(ValueError, match="effort must be finite and >= 0"):
        PushingCostConfig(effort=torch.tensor([[-1.0]]))
    with pytest.raises(ValueError, match="d_near must be a number"):
        PushingCostConfig(d_near=torch.tensor(0.03))


# --- CRISP: implicit differentiation of converged plans -------------------------------------------------

def _crisp_problem(task_name, goal, horizon=12):
    from torchcontact.planners.crisp import CRISP, CRISPConfig
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, object_nlp
    from torchcontact.tasks import load_task

    nlp = object_nlp(load_task(f"configs/tasks/{task_name}.yaml"), CRISPPlanConfig(horizon=horizon))
    solver = CRISP(nlp, horizon, CRISPConfig())
    theta = {"goal": torch.tensor([goal], dtype=D64), "x0": torch.zeros(1, 3, dtype=D64),
             "rho": torch.tensor([nlp.ls.rho], dtype=D64)}
    return nlp, solver, theta


CRISP_CASES = [("push_box", (0.12, 0.04, 0.4)), ("push_tee", (0.08, 0.04, 0.3)), ("push_circle", (0.12, 0.04, 0.0))]


@pytest.mark.parametrize("task_name,goal", CRISP_CASES, ids=["box", "tee", "sdf_normal"])
def test_crisp_plan_gradients_match_finite_differences_of_re_solved_plans(task_name, goal):
    """A converged plan's states and controls, as functions of the goal, x0 and rho, against central
    differences of the plan re-solved at perturbed values: by Newton on the KKT conditions from the plan
    (every entry), and by CRISP itself warm-started from it (the goal), where that re-solve stays on the
    plan's branch (a KKT point near it)."""
    from torchcontact.planners.crisp.sensitivity import polish

    nlp, solver, theta = _crisp_problem(task_name, goal)
    N = solver.N
    g = torch.Generator().manual_seed(0)
    ws = torch.randn(N + 1, 3, generator=g, dtype=D64)
    wc = torch.randn(N, nlp.nu, generator=g, dtype=D64)

    def loss(states, controls):  # a fixed random functional of the whole plan
        return (states[0] * ws).sum() + (controls[0] * wc).sum()

    leaves = {k: v.clone().requires_grad_(True) for k, v in theta.items()}
    z0 = nlp.initial_guess(theta["goal"], N)
    res = solver.solve(leaves["x0"], {"goal": leaves["goal"], "rho": leaves["rho"]}, z0=z0, differentiable=True)
    assert res.status == ["converged"] and res.differentiable == [True] and res.kkt_residual[0] < 1e-10
    assert res.max_violation[0] < 1e-9  # polished onto its active constraints
    plain = solver.solve(theta["x0"], {"goal": theta["goal"], "rho": theta["rho"]}, z0=z0)
    assert not plain.z.requires_grad and res.cost[0] <= plain.cost[0] + 1e-9  # a local optimum, not a saddle
    grads = dict(zip(leaves, torch.autograd.grad(loss(res.states, res.controls), list(leaves.values()))))
    z_star = res.z.detach()
    # moving x0 and the goal together by d (x, y) moves every state by d: the gradients sum to the states' weights
    scale = float(grads["x0"].abs().max())
    assert torch.allclose(grads["x0"][:, :2] + grads["goal"][:, :2], ws[:, :2].sum(0)[None], atol=1e-6 * scale)

    def at(name, delta):
        t = {k: (v + delta if k == name else v) for k, v in theta.items()}
        return t

    h = 1e-6
    for name, v in theta.items():
        fd = torch.zeros_like(v)
        for j in range(v.numel()):
            e = torch.zeros_like(v).flatten()
            e[j] = h
            vals = []
            for sign in (1, -1):
                t = at(name, sign * e.reshape(v.shape))
                z, f = polish(nlp, N, z_star, t["x0"], {"goal": t["goal"], "rho": t["rho"]}, 10 * solver.cfg.tolerance,
                              solver.cfg.tolerance)
                assert f.residual[0] < 1e-10 and f.violation[0] < 1e-10, (name, j, sign)
                vals.append(float(loss(*nlp.unpack(z, t["x0"]))))
            fd.flatten()[j] = (vals[0] - vals[1]) / (2 * h)
        assert torch.allclose(grads[name], fd, atol=1e-5 * max(1.0, float(fd.abs().max())), rtol=1e-4), \
            (name, grads[name], fd)
    # CRISP's own re-solves, warm-started at the plan with its penalties
    checked = 0
    for j in range(3):
        e = torch.zeros(1, 3, dtype=D64)
        e[0, j] = h
        vals = []
        for sign in (1, -1):
            t = at("goal", sign * e)
            q = solver.solve(t["x0"], {"goal": t["goal"], "rho": t["rho"]}, z0=z_star, penalties=res.penalties,
                             differentiable=True)
            if q.status == ["converged"] and q.kkt_residual[0] < 1e-10 and float((q.z - z_star).abs().max()) < 1e-3:
                vals.append(float(loss(q.states, q.controls)))
        if len(vals) == 2:
            checked += 1
            fd = (vals[0] - vals[1]) / (2 * h)
            assert abs(float(grads["goal"][0, j]) - fd) <= 1e-4 * max(1.0, abs(fd)), (j, grads["goal"], fd)
    assert checked >= 2


def test_crisp_plans_that_did_not_converge_are_detached_and_say_so():
    nlp, solver, theta = _crisp_problem("push_box", (0.12, 0.04, 0.4))
    goal = theta["goal"].repeat(2, 1).requires_grad_(True)
    z0 = nlp.initial_guess(goal.detach(), solver.N)
    with pytest.warns(UserWarning, match=r"problems \[0, 1\] did not converge \(iteration_limit"):
        res = solver.solve(torch.zeros(2, 3, dtype=D64), {"goal": goal}, z0=z0, max_iterations=2, differentiable=True)
    assert res.differentiable == [False, False]
    (dg,) = torch.autograd.grad(res.states[:, -1].sum(), goal)
    assert torch.equal(dg, torch.zeros_like(dg))
    # a batch: each converged plan's gradient is that of its own solve
    goals = torch.tensor([[0.12, 0.04, 0.4], [0.1, -0.05, -0.2]], dtype=D64, requires_grad=True)
    res = solver.solve(torch.zeros(2, 3, dtype=D64), {"goal": goals}, z0=nlp.initial_guess(goals.detach(), solver.N),
                       differentiable=True)
    assert res.status == ["converged"] * 2
    (dg,) = torch.autograd.grad(res.states[:, -1].sum(), goals)
    for i in range(2):
        gi = goals[i:i + 1].detach().clone().requires_grad_(True)
        one = solver.solve(torch.zeros(1, 3, dtype=D64), {"goal": gi}, z0=nlp.initial_guess(gi.detach(), solver.N),
                           differentiable=True)
        (d1,) = torch.autograd.grad(one.states[:, -1].sum(), gi)
        assert torch.allclose(dg[i], d1[0], atol=1e-6), (i, dg[i], d1)
