"""MPPI: a known optimum, bounds, determinism, batching, splines, annealing and config validation."""
import numpy as np
import pytest
import torch

from torchcontact.planners import MPPI, ControlSpline, MPPIConfig, StepModel
from torchcontact.planners.noise import gaussian
from torchcontact.planners.splines import interpolation_matrix

DT, T = 0.1, 20
Q, R, QF = np.diag([1.0, 0.1]), 0.01, np.diag([10.0, 1.0])
A = np.array([[1.0, DT], [0.0, 1.0]])
Bm = np.array([[0.5 * DT**2], [DT]])


def di_step(x, u):
    p, v = x[..., 0], x[..., 1]
    a = u[..., 0]
    return torch.stack((p + DT * v + 0.5 * DT**2 * a, v + DT * a), -1)


def di_objective(states, controls, ctx):
    x = states[..., 1:, :]
    q = torch.tensor(np.diag(Q), dtype=states.dtype)
    stage = (x[..., :-1, :] ** 2 * q).sum((-1, -2)) + R * (controls**2).sum((-1, -2))  # x_1 .. x_{T-1}
    term = (x[..., -1, :] ** 2 * torch.tensor(np.diag(QF), dtype=states.dtype)).sum(-1)
    return {"lqr": stage + term}


def lqr_first_action(x0):
    """Finite-horizon discrete LQR (backward Riccati) for sum_{t=1..T-1} x'Qx + sum u'Ru + x_T' Qf x_T."""
    P = QF
    K = None
    for t in reversed(range(T)):
        K = np.linalg.solve(R + Bm.T @ P @ Bm, Bm.T @ P @ A)
        P = (Q if t > 0 else np.zeros((2, 2))) + A.T @ P @ (A - Bm @ K)
    return float(-(K @ x0)[0])


def make(cfg_kw=None, **kw):
    cfg = dict(num_samples=4096, horizon=T, dt=DT, temperature=0.01, normalize_costs=False, noise_sigma=1.0,
               iterations=1, spline="none", anneal=False, dtype="float64")
    cfg.update(cfg_kw or {})
    cfg.update(kw)
    return MPPI(StepModel(di_step, 2, 1), di_objective, MPPIConfig(**cfg))


def test_converges_to_lqr_optimum():
    x0 = np.array([1.0, -0.5])
    u_star = lqr_first_action(x0)
    mppi = make(temperature=0.002)
    x = torch.tensor(x0)[None]
    sched = [1.0, 0.5, 0.25, 0.1, 0.05]
    for s in sched:
        mppi.sigma = torch.tensor([s], dtype=torch.float64)
        mppi._sigma_sched = mppi.sigma.expand(1, T, 1).clone()
        for _ in range(6):
            res = mppi.command(x, shift=False)
    assert res.action.shape == (1, 1)
    assert abs(float(res.action) - u_star) < 0.03 * abs(u_star) + 0.02, (float(res.action), u_star)


def test_respects_bounds_for_every_spline():
    for spline, knots in (("none", None), ("zero", 5), ("linear", 5), ("cubic", 5)):
        mppi = make(num_samples=256, u_min=-0.3, u_max=0.2, spline=spline, num_knots=knots, noise_sigma=2.0)
        res = mppi.command(torch.tensor([[5.0, 0.0]]))
        assert float(res.plan.min()) >= -0.3 - 1e-12 and float(res.plan.max()) <= 0.2 + 1e-12
        assert float(res.action) < -0.15  # far from the goal: push hard towards it


def test_same_seed_same_result_other_seed_differs():
    x = torch.tensor([[1.0, 0.0]])
    a = make(num_samples=128, seed=3).command(x)
    b = make(num_samples=128, seed=3).command(x)
    c = make(num_samples=128, seed=4).command(x)
    assert torch.equal(a.plan, b.plan) and not torch.equal(a.plan, c.plan)


def test_batched_problems_equal_single_calls():
    xs = torch.tensor([[1.0, 0.0], [-0.5, 0.3], [0.2, -1.0]])
    cfg = dict(num_samples=256, spline="linear", num_knots=5, iterations=2, anneal=True)
    batched = make(cfg, seed=10)
    plans = [batched.command(xs).plan for _ in range(3)]  # includes two warm-started shifts
    for b in range(3):
        single = make(cfg, seed=0)
        single.reset(1, seeds=[10 + b])
        for k in range(3):
            p = single.command(xs[b:b + 1]).plan
            assert torch.allclose(p, plans[k][b:b + 1], atol=1e-12)


def test_context_and_diagnostics():
    mppi = make(num_samples=64)
    res = mppi.command(torch.tensor([[1.0, 0.0], [0.0, 0.0]]))
    assert res.plan.shape == (2, T, 1) and res.states.shape == (2, T + 1, 2)
    assert set(res.terms) == {"lqr"} and res.terms["lqr"].shape == (2,)
    assert ((res.ess >= 1) & (res.ess <= 64)).all()
    assert (res.cost_min <= res.cost_mean).all()
    with pytest.raises(ValueError, match="leading dim B=2"):
        mppi.command(torch.zeros(2, 2), {"goal": torch.zeros(3, 3)})


def test_a_dataclass_context_reaches_the_objective_with_a_sample_axis_on_each_field():
    from dataclasses import dataclass

    @dataclass
    class Target:
        centre: torch.Tensor        # (B, 2)
        spread: torch.Tensor | None  # (B,) or None

    seen = {}

    def objective(states, controls, ctx):
        seen["target"] = ctx["target"]
        return {"target": ((states[..., 1:, :] - ctx["target"].centre[..., None, :]) ** 2).sum((-1, -2))}

    mppi = MPPI(StepModel(di_step, 2, 1), objective, MPPIConfig(num_samples=32, horizon=T, dt=DT, dtype="float64"))
    target = Target(torch.tensor([[0.5, 0.0], [-0.5, 0.0]]), None)
    mppi.command(torch.zeros(2, 2), {"target": target})
    assert seen["target"].centre.shape == (2, 1, 2) and seen["target"].spread is None
    assert target.centre.shape == (2, 2)  # the caller's copy is not changed
    with pytest.raises(ValueError, match=r"context\['target'\].spread must have leading dim B=2"):
        mppi.command(torch.zeros(2, 2), {"target": Target(target.centre, torch.zeros(3))})


def test_warm_start_shifts_plan():
    mppi = make(num_samples=64)
    first = mppi.command(torch.tensor([[1.0, 0.0]])).plan.clone()
    mean_before = mppi.mean.clone()
    shifted = mppi.spline.shift(mean_before)
    assert torch.allclose(shifted[:, :-1], mean_before[:, 1:]) and torch.allclose(shifted[:, -1], mean_before[:, -1])
    assert first.shape == (1, T, 1)


def test_interpolation_matrices():
    tk = np.linspace(0, 1, 5)
    tq = np.linspace(0, 1, 23)
    for kind in ("linear", "cubic"):
        W = interpolation_matrix(kind, tk, tq)
        np.testing.assert_allclose(W @ (2 * tk + 1), 2 * tq + 1, atol=1e-12)  # reproduces linear functions
        np.testing.assert_allclose(W.sum(1), 1.0, atol=1e-12)
        np.testing.assert_allclose(interpolation_matrix(kind, tk, tk), np.eye(5), atol=1e-12)  # interpolates
    Wz = interpolation_matrix("zero", tk, tq)
    assert set(np.unique(Wz)) <= {0.0, 1.0}
    sp = ControlSpline("cubic", 10, 4, dt=0.1)
    knots = torch.randn(3, 4, 2, dtype=torch.float64)
    assert sp.controls(knots).shape == (3, 10, 2)
    assert torch.allclose(sp.controls(knots)[:, 0], knots[:, 0]) and torch.allclose(sp.controls(knots)[:, -1], knots[:, -1])


def test_anneal_schedule_shrinks_over_iterations_and_grows_along_horizon():
    mppi = make(num_samples=8, iterations=4, anneal=True, spline="linear", num_knots=6)
    s = mppi._sigma_sched[..., 0]
    assert (s[1:] < s[:-1]).all() and (s[:, 1:] > s[:, :-1]).all()
    assert float(s.max()) <= 1.0 + 1e-12


def test_noise_statistics_and_independence():
    z = gaussian(torch.tensor([0, 1]), 0, (20000,))
    assert abs(float(z.mean())) < 0.02 and abs(float(z.std()) - 1) < 0.02
    assert abs(float((z[0] * z[1]).mean())) < 0.03  # streams of different seeds are uncorrelated
    assert not torch.equal(gaussian(torch.tensor([0]), 0, (8,)), gaussian(torch.tensor([0]), 1, (8,)))
    assert abs(float(((z[0] ** 4).mean())) - 3.0) < 0.15


def test_noise_hash_with_tensor_constants_matches_python_constants_and_compiles():
    from torchcontact.planners.noise import hash_constants, splitmix64

    def reference(v):  # SplitMix64 on Python integers modulo 2^64, as int64
        m = (1 << 64) - 1
        z = (v + 0x9E3779B97F4A7C15) & m
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & m
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & m
        z ^= z >> 31
        return z - (1 << 64) if z >= 1 << 63 else z

    vals = [0, 1, -5, 2**62, -(2**63)]
    x = torch.tensor(vals, dtype=torch.int64)
    assert torch.equal(splitmix64(x), splitmix64(x, hash_constants("cpu")))
    assert splitmix64(x).tolist() == [reference(v & ((1 << 64) - 1)) for v in vals]
    assert splitmix64(torch.tensor(0)).item() == -2152535657050944081  # SplitMix64(seed 0)'s first output
    seeds, counter = torch.tensor([3, 4]), torch.tensor(7)
    # the compiled MPPI step draws its noise inside the graph; with tensor constants inductor
    # compiles the hash in seconds (with Python int constants it took minutes)
    fn = torch.compile(lambda s, c, k: gaussian(s, c, (64, 3), consts=k), dynamic=False)
    z = fn(seeds, counter, hash_constants("cpu"))
    assert torch.allclose(z, gaussian(seeds, 7, (64, 3)), atol=1e-5)


@pytest.mark.parametrize("kw, match", [
    (dict(noise_sigma=0.0), "noise_sigma"),
    (dict(noise_sigma=[0.1, -1.0]), "noise_sigma"),
    (dict(temperature=-1.0), "temperature"),
    (dict(num_samples=0), "num_samples"),
    (dict(horizon=2.5), "horizon"),
    (dict(spline="bezier"), "spline"),
    (dict(spline="linear", num_knots=50), "num_knots"),
    (dict(u_min=1.0, u_max=-1.0), "u_min"),
    (dict(sample_chunk=0), "sample_chunk"),
    (dict(seed=2**70), r"seed must be an integer in \[0, 2\*\*62\)"),
    (dict(seed=-1), "seed"),
])
def test_bad_config_raises(kw, match):
    with pytest.raises(ValueError, match=match):
        make(**kw)


def test_nan_state_raises():
    with pytest.raises(ValueError, match="state must be finite"):
        make(num_samples=8).command(torch.tensor([[float("nan"), 0.0]]))
    with pytest.raises(ValueError, match=r"state must have shape \(\.\.\., 2\)"):
        make(num_samples=8).command(torch.zeros(1, 3))


def test_command_without_diagnostics_gives_the_same_plan():
    x = torch.tensor([[1.0, 0.0]])
    a = make(num_samples=64, seed=1).command(x)
    b = make(num_samples=64, seed=1).command(x, diagnostics=False)
    assert torch.equal(a.plan, b.plan) and torch.equal(a.action, b.action)
    assert b.states is None and b.terms is None


def test_samples_rolled_out_in_chunks_give_the_same_update():
    # 100 samples in chunks of 32 (the last one 4): the same draws, costs and plans as all at once
    xs = torch.tensor([[1.0, 0.0], [-0.5, 0.3]])
    cfg = dict(num_samples=100, spline="linear", num_knots=5, iterations=2)
    whole, chunked = make(cfg, seed=5), make(cfg, seed=5, sample_chunk=32)
    for _ in range(3):
        a, b = whole.command(xs), chunked.command(xs)
        assert torch.equal(a.plan, b.plan) and torch.equal(a.ess, b.ess) and torch.equal(a.cost_min, b.cost_min)
    assert torch.equal(whole._last[1], chunked._last[1])  # every sample's cost


def test_memory_estimate_scales_with_the_batch_and_samples_and_a_batch_that_cannot_fit_is_refused():
    x = torch.zeros(4, 2, dtype=torch.float64)
    small, chunked = make(num_samples=256), make(num_samples=256, sample_chunk=32)
    e4 = small.memory_estimate(x)
    assert e4 > 4 * 256 * T * 8  # at least the controls of every sample
    assert small.memory_estimate(torch.zeros(8, 2, dtype=torch.float64)) == pytest.approx(2 * e4, rel=0.01)
    assert chunked.memory_estimate(x) < 0.5 * e4  # rollouts of 32 samples at a time
    huge = make(num_samples=10**9)
    with pytest.raises(ValueError, match=r"num_samples=1000000000 .* needs about \d+\.\d GiB, more than the"):
        huge.command(torch.zeros(1, 2, dtype=torch.float64))
    assert small.command(x).action.shape == (4, 1)


def test_peak_bytes_counts_live_intermediates_once():
    from torchcontact.planners.memory import peak_bytes

    n = 1 << 16
    a = torch.ones(n, dtype=torch.float64)
    assert peak_bytes(lambda v: (v * 2).sum(), a) >= 8 * n  # the product lives until the sum
    assert peak_bytes(lambda v: v[: n // 2].view(-1) + 0, a) <= 8 * n // 2 + 64  # a view adds nothing
