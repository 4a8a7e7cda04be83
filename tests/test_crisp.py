"""CRISP's solver: known optima, the push box converging to a feasible contact plan, batched = single
solves, statuses for infeasible problems, bad input, penalties, the stopping rules and their rescue."""
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from torchcontact.dynamics.limit_surface import LimitSurface
from torchcontact.planners.crisp import CRISP, CRISPConfig, PolygonFaceNLP

from crisp_cases import D64, Integrator, box_nlp


class SinIntegrator(Integrator):
    """x' = x + dt sin(u): a nonlinear defect whose linearisation leaves a violation of O(step^3)."""

    def defect(self, s, p):
        x, u, xn = self.split(s)
        return xn - x - self.dt * torch.sin(u)


def test_integrator_reaches_the_known_optimum():
    # min sum u^2 + w (x_N - 1)^2 with x_N = dt sum u: u_k = u* for all k, u* = w dt / (1 + w dt^2 N)
    nlp, N = Integrator(), 10
    res = CRISP(nlp, N).solve(torch.zeros(1, 1), {"goal": torch.ones(1, 1)})
    assert res.status == ["converged"] and res.max_violation[0] < 1e-6
    u_star = 100 * 0.1 / (1 + 100 * 0.01 * N)
    assert torch.allclose(res.controls[0, :, 0], torch.full((N,), u_star, dtype=D64), atol=1e-4)
    # an active bound: u <= 0.5 everywhere
    nlp.u_max = 0.5
    res = CRISP(nlp, N).solve(torch.zeros(1, 1), {"goal": torch.ones(1, 1)})
    assert res.status == ["converged"]
    assert torch.allclose(res.controls[0, :, 0], torch.full((N,), 0.5, dtype=D64), atol=1e-4)


@pytest.mark.parametrize("guess", ["zero", "behind"])
def test_push_box_converges_to_a_feasible_contact_plan(guess):
    # from all zeros (the paper's guess) on a goal 1.9 m away; a near goal from zeros is a local minimum
    # (no force can act while the contact point sits inside the box, and the linearised complementarity
    # -lambda gap >= 0 prices any force at mu gap), so there the guess is a push from behind, as the
    # closed-loop planners start (benchmarks/crisp_near_goals.py: of 60 near goals PIQP reached 23 from
    # zeros and 31 so, Clarabel 21 and 29)
    nlp = box_nlp(dt=0.05)
    N = 20
    goal = torch.tensor([[1.8, 0.6, 0.8]] if guess == "zero" else [[0.6, 0.2, 0.8]], dtype=D64)
    z0 = None if guess == "zero" else nlp.initial_guess(goal, N)
    res = CRISP(nlp, N).solve(torch.zeros(1, 3), {"goal": goal}, z0=z0)
    assert res.status == ["converged"], res.status
    assert res.max_violation[0] < 1e-6
    xN = res.states[0, -1]
    assert (xN[:2] - goal[0, :2]).norm() < 0.05 and abs(float(xN[2] - goal[0, 2])) < 0.1
    u = res.controls[0]
    mag = u[:, 2:] * torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=D64)
    assert (mag > -1e-6).all()
    # force only at contact and one face at a time
    gaps = torch.stack((u[:, 1] + 0.25, u[:, 0] + 0.5, 0.25 - u[:, 1], 0.5 - u[:, 0]), -1)
    assert ((mag * gaps).abs() < 1e-5).all()
    assert ((mag > 1e-4).sum(-1) <= 1).all()
    # no QP failed, so every iteration recorded its merit
    assert res.qp_failures == [[]] and res.iterations[0] == len(res.merit_history[0])


def test_batched_problems_match_single_solves():
    nlp = Integrator()
    goals = torch.tensor([[1.0], [-0.5], [2.0]])
    batch = CRISP(nlp, 8).solve(torch.zeros(3, 1), {"goal": goals})
    for i in range(3):
        one = CRISP(nlp, 8).solve(torch.zeros(1, 1), {"goal": goals[i:i + 1]})
        assert batch.status[i] == one.status[0] == "converged"
        assert torch.allclose(batch.z[i], one.z[0], atol=1e-6)


def test_infeasible_constraints_end_with_a_status_not_an_exception():
    class Contradiction(Integrator):
        n_ineq = 2

        def inequalities(self, s, p):  # u >= 1 and u <= -1
            u = self.split(s)[1]
            return torch.cat((u - 1.0, -1.0 - u), dim=-1)

    res = CRISP(Contradiction(), 5, CRISPConfig(penalty_max=1e4)).solve(torch.zeros(1, 1), {"goal": torch.ones(1, 1)})
    assert res.status == ["penalty_maxed"] and res.max_violation[0] > 0.5


def test_bad_input_is_refused():
    nlp = Integrator()
    solver = CRISP(nlp, 5)
    with pytest.raises(ValueError, match="x0 must be finite"):
        solver.solve(torch.tensor([[float("nan")]]), {"goal": torch.ones(1, 1)})
    with pytest.raises(ValueError, match="x0 must have shape"):
        solver.solve(torch.zeros(1, 2), {"goal": torch.ones(1, 1)})
    with pytest.raises(ValueError, match="params\\['goal'\\] must be finite"):
        solver.solve(torch.zeros(1, 1), {"goal": torch.tensor([[float("inf")]])})
    with pytest.raises(ValueError, match="leading batch dimension"):
        solver.solve(torch.zeros(2, 1), {"goal": torch.ones(1, 1)})
    with pytest.raises(ValueError, match="qp_solver must be one of"):
        CRISPConfig(qp_solver="gurobi")
    with pytest.raises(ValueError, match="zero-length face"):
        PolygonFaceNLP([[0, 0], [0, 0], [1, 1]], LimitSurface(1.0, 0.5, 0.1), 0.05)


def test_penalties_carry_over_to_a_re_solve():
    nlp = box_nlp(dt=0.05)
    solver = CRISP(nlp, 20)
    goal = {"goal": torch.tensor([[0.6, 0.2, 0.8]], dtype=D64)}
    first = solver.solve(torch.zeros(1, 3), goal)
    mu_eq, mu_in = first.penalties
    assert mu_eq.shape == (1, 20 * 3) and mu_in.shape == (1, 20 * 18) and mu_eq.max() > 10  # rounds happened
    again = solver.solve(torch.zeros(1, 3), goal, z0=first.z, penalties=first.penalties)
    assert again.status == ["converged"] and again.iterations[0] < first.iterations[0]
    with pytest.raises(ValueError, match="penalties must be finite arrays"):
        solver.solve(torch.zeros(1, 3), goal, penalties=(mu_eq[:, :5], mu_in))


def test_crisp_iteration_limit_per_solve():
    nlp = box_nlp(dt=0.1)
    solver = CRISP(nlp, 6)
    x0 = torch.zeros(2, 3, dtype=D64)
    goal = torch.tensor([[0.3, 0.0, 0.0], [0.2, 0.1, 0.3]], dtype=D64)
    res = solver.solve(x0, {"goal": goal}, max_iterations=2)
    assert res.iterations == [2] * len(res.iterations) and set(res.status) == {"iteration_limit"}
    with pytest.raises(ValueError, match="max_iterations"):
        solver.solve(x0, {"goal": goal}, max_iterations=0)


def test_near_feasible_stall_at_the_penalty_cap_goes_on_with_tighter_qps():
    """With every step 'tiny' (min_relative_step 0.5) and no room to raise the penalties, the first step's
    small violation used to end the solve penalty_maxed; now it goes on, QPs at a hundredth of the
    tolerance, until feasible. A violation far above tolerance still ends penalty_maxed at once."""
    cfg = CRISPConfig(min_relative_step=0.5, penalty_max=10.0, qp_solver="clarabel")  # QPs at 1e-6 by default
    res = CRISP(SinIntegrator(), 10, cfg).solve(torch.zeros(1, 1), {"goal": torch.full((1, 1), 0.3)})
    assert res.status == ["converged"] and res.max_violation[0] < 1e-6
    assert res.qp_tolerance == [pytest.approx(1e-8)]
    far = CRISP(SinIntegrator(), 10, cfg).solve(torch.zeros(1, 1), {"goal": torch.full((1, 1), 0.5)})
    assert far.status == ["penalty_maxed"] and far.max_violation[0] > 1e-3 and far.qp_tolerance == [1e-6]
    # switched off, the near-feasible solve ends penalty_maxed as the paper's rule has it
    off = replace(cfg, near_feasible_rescue=False)
    plain = CRISP(SinIntegrator(), 10, off).solve(torch.zeros(1, 1), {"goal": torch.full((1, 1), 0.3)})
    assert plain.status == ["penalty_maxed"] and 1e-6 < plain.max_violation[0] < 1e-3 and plain.qp_tolerance == [1e-6]


def test_a_projected_guess_starts_the_solve_where_the_projection_lands():
    """The guess beyond a bound row is projected first, and the first QP is built at the projected point:
    one iteration from u = 2 equals one iteration from u = u_max = 0.5 (states as given)."""
    nlp, N = Integrator(u_max=0.5), 10
    beyond = torch.full((1, N * 2), 2.0, dtype=D64)
    onto = beyond.clone().reshape(1, N, 2)
    onto[..., 0] = 0.5
    onto = onto.reshape(1, -1)
    runs = [CRISP(nlp, N).solve(torch.zeros(1, 1), {"goal": torch.ones(1, 1)}, z0=z0, max_iterations=1)
            for z0 in (beyond, onto)]
    assert torch.allclose(runs[0].z, runs[1].z, atol=1e-9)
    assert runs[0].merit_history[0] == pytest.approx(runs[1].merit_history[0], rel=1e-9)


def test_no_second_order_correction_for_a_step_that_predicts_no_decrease():
    """A step whose merit model predicts no decrease is rejected whatever its trial merit, so it gets
    no second-order correction (a second QP). From zeros the push box reaches such steps; every
    correction made is for a step predicting a decrease, read back from the QP it re-solves."""
    nlp, N = box_nlp(dt=0.05), 30
    solver = CRISP(nlp, N, CRISPConfig(qp_solver="piqp"))
    preds = []
    orig = solver._second_order_correction

    def recorded(qps, i, mat, p, c_eq_t, c_in_t, failures):
        H, Aeq, Ain, _, g, _, b, _, lo, _, _ = mat
        n, me, _ = solver.dims
        rows = solver._layout()["rows"]
        c_eq, c_in = -b, -lo[:len(rows)]  # the bound rows hold exactly: no penalty term
        mu_eq, mu_in = g[n:n + me], g[n + 2 * me:]
        pred = (-(g[:n] @ p + 0.5 * p @ (H @ p)) + mu_eq @ (np.abs(c_eq) - np.abs(c_eq + Aeq @ p))
                + mu_in @ (np.maximum(0, -c_in) - np.maximum(0, -(c_in + Ain[rows] @ p))))
        preds.append(pred)
        return orig(qps, i, mat, p, c_eq_t, c_in_t, failures)

    solver._second_order_correction = recorded
    res = solver.solve(torch.zeros(1, 3), {"goal": torch.tensor([[1.0, 0.3, 1.0]], dtype=D64)})
    assert res.status == ["converged"] and len(preds) > 0
    assert min(preds) > 0
    # rejected steps that predicted no decrease still count as iterations and repeat the merit
    hist = res.merit_history[0]
    assert len(hist) == res.iterations[0] and any(a == b for a, b in zip(hist, hist[1:]))


def test_near_feasible_rescue_takes_the_smallest_step_on_a_curved_surface():
    """crisp-mppi's first plan of the circle (SDF-normal model, PIQP). The SQP's path depends on its
    QPs' solutions to their tolerance, so on the last bits of the derivatives: torch's AVX2 and scalar
    kernels differ by 2e-16 in one Jacobian entry here, and one plan then ends penalty_maxed on one CPU
    and converged on another. So the claim is tested over copies whose initial guesses differ by 1e-10
    (relative, seeded), a stand-in for any machine's rounding: with the proximal term every copy
    converges; without, the rescue's steps slide contacts along the circle and most end penalty_maxed
    just above the tolerance; the typical (median) cost is the same either way."""
    from pathlib import Path

    import scipy.sparse

    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, object_nlp
    from torchcontact.tasks import load_task

    task = load_task(Path(__file__).resolve().parents[1] / "configs" / "tasks" / "push_circle.yaml")
    plan = CRISPPlanConfig()
    nlp = object_nlp(task, plan)
    B = 8
    goal = torch.tensor([[0.1 * math.cos(0.3), 0.1 * math.sin(0.3), 0.8]], dtype=D64).expand(B, 3).clone()
    x0, z0 = torch.zeros(B, 3, dtype=D64), nlp.initial_guess(goal, plan.horizon)
    noise = torch.randn(z0.shape, generator=torch.Generator().manual_seed(0), dtype=D64)
    z0 = z0 * (1 + 1e-10 * noise)
    res = {eps: CRISP(nlp, plan.horizon, CRISPConfig(qp_solver="piqp", rescue_proximal=eps)).solve(
        x0, {"goal": goal}, z0=z0) for eps in (0.0, 1.0)}
    assert res[1.0].status == ["converged"] * B and max(res[1.0].max_violation) < 1e-6
    without = res[0.0]
    assert sum(s == "penalty_maxed" for s in without.status) > B // 2
    assert all(v < 1e-3 for v, s in zip(without.max_violation, without.status) if s == "penalty_maxed")
    med = {eps: float(np.median(r.cost)) for eps, r in res.items()}
    assert abs(med[1.0] - med[0.0]) < 1e-3 * med[0.0]
    with pytest.raises(ValueError, match="rescue_proximal"):
        CRISPConfig(rescue_proximal=-1.0)
    # the term keeps the Hessian's stored zeros: one structure whatever the values (PIQP updates in place)
    solver = CRISP(nlp, plan.horizon)
    n = solver.dims[0]
    Hq = scipy.sparse.csc_matrix(([0.0], ([0], [1])), shape=(n + 3, n + 3))  # a stored zero off the diagonal
    P = solver._proximal(Hq, 0.5)
    assert P.nnz == n + 1 and P[0, 1] == 0.0 and np.array_equal(P.diagonal(), [0.5] * n + [0.0] * 3)
