"""CRISP's QPs: sparse derivative blocks and patterns, the QP back-ends taking the same steps,
exact bound rows."""
import numpy as np
import pytest
import torch

from torchcontact.dynamics.limit_surface import LimitSurface
from torchcontact.planners.crisp import CRISP, CRISPConfig, PolygonFaceNLP, PushBoxNLP, SDFPushNLP
from torchcontact.planners.crisp.nlp import SparsePattern, evaluate
from torchcontact.sdf import Circle

from crisp_cases import D64, Integrator, box_nlp


def _cost_torch(nlp, z, x0, params):
    s = nlp.steps(z, x0)
    bp = {k: v[:, None] for k, v in params.items()}
    return (nlp.stage_cost(s, bp).sum(-1) + nlp.terminal_cost(s[:, -1, nlp.nx + nlp.nu:], params)).sum()

# --- structural sparsity, deferred derivatives, constant Hessians ---------------------------------------------
_SPARSE_NLPS = [box_nlp, lambda: SDFPushNLP(Circle(0.1), LimitSurface(1.0, 0.5, 0.1), 0.05),
                lambda: PolygonFaceNLP([[0, 0], [0.2, 0], [0.2, 0.1], [0, 0.1]], LimitSurface(1.0, 0.5, 0.11), 0.05)]


@pytest.mark.parametrize("make", [box_nlp, lambda: SDFPushNLP(Circle(0.1), LimitSurface(1.0, 0.5, 0.1), 0.05),
                                  lambda: PolygonFaceNLP([[0, 0], [0.2, 0], [0.2, 0.1], [0, 0.1]],
                                                         LimitSurface(1.0, 0.5, 0.11), 0.05)])
def test_sparse_derivatives_match_finite_differences(make):
    nlp, N = make(), 4
    pat = SparsePattern(N, nlp.nx, nlp.nu, nlp.n_ineq)
    g = torch.Generator().manual_seed(0)
    z = torch.rand(1, pat.n, generator=g, dtype=D64) * 0.2 + 0.05
    x0 = torch.tensor([[0.01, -0.02, 0.1]], dtype=D64)
    params = {"goal": torch.tensor([[0.3, 0.1, 0.5]], dtype=D64)}
    ev = evaluate(nlp, z, x0, params, derivatives=True)
    Aeq = SparsePattern.assemble(pat.eq, ev.jac_eq[0]).toarray()
    Ain = SparsePattern.assemble(pat.inq, ev.jac_in[0]).toarray()
    H = SparsePattern.assemble(pat.hess, ev.hess[0]).toarray()
    eps = 1e-6
    fd_eq, fd_in, fd_g = np.zeros_like(Aeq), np.zeros_like(Ain), np.zeros(pat.n)
    for j in range(pat.n):
        dz = torch.zeros_like(z)
        dz[0, j] = eps
        a, b = (evaluate(nlp, z + s * dz, x0, params, derivatives=False) for s in (1, -1))
        fd_eq[:, j] = (a.c_eq[0] - b.c_eq[0]) / (2 * eps)
        fd_in[:, j] = (a.c_in[0] - b.c_in[0]) / (2 * eps)
        fd_g[j] = (a.cost[0] - b.cost[0]) / (2 * eps)
    assert np.allclose(Aeq, fd_eq, atol=1e-6) and np.allclose(Ain, fd_in, atol=1e-6)
    assert np.allclose(ev.grad[0], fd_g, atol=1e-5)
    fd_h = torch.autograd.functional.hessian(
        lambda zz: torch.as_tensor(0.0, dtype=D64) + _cost_torch(nlp, zz[None], x0, params), z[0])
    assert np.allclose(H, fd_h.numpy(), atol=1e-8)


@pytest.mark.parametrize("qp", ["osqp", "proxsuite", "piqp"])
def test_other_qp_solvers_agree_on_a_small_problem(qp):
    nlp = Integrator()
    ref = CRISP(nlp, 6).solve(torch.zeros(1, 1), {"goal": torch.ones(1, 1)})
    other = CRISP(nlp, 6, CRISPConfig(qp_solver=qp)).solve(torch.zeros(1, 1), {"goal": torch.ones(1, 1)})
    assert other.status == ["converged"]
    assert torch.allclose(ref.z, other.z, atol=1e-4)


@pytest.mark.parametrize("make,exact", zip(_SPARSE_NLPS, (True, False, True)))
def test_probed_pattern_drops_only_structural_zeros(make, exact):
    """At a fresh random point the probed pattern's matrices equal the dense blocks' matrices, with
    far fewer stored entries (the QP solvers factorise those). The disk's torque c x n is zero but
    for round-off, which the probes may miss: CRISP then grows the pattern, as here."""
    nlp, N = make(), 5
    dense = SparsePattern(N, nlp.nx, nlp.nu, nlp.n_ineq)
    params = {"goal": torch.tensor([[0.3, 0.1, 0.5]], dtype=D64)}
    x0 = torch.tensor([[0.01, -0.02, 0.1]], dtype=D64)
    probed = SparsePattern.probed(nlp, N, x0, params, probes=4, seed=1)
    g = torch.Generator().manual_seed(7)
    z = torch.randn(1, dense.n, generator=g, dtype=D64)
    ev = evaluate(nlp, z, x0, params, derivatives=True)
    assert probed.covers(ev) or not exact
    probed = probed if probed.covers(ev) else probed.grown(ev)
    for key, blocks in (("eq", ev.jac_eq[0]), ("inq", ev.jac_in[0]), ("hess", ev.hess[0])):
        a = SparsePattern.assemble(getattr(dense, key), blocks).toarray()
        b = SparsePattern.assemble(getattr(probed, key), blocks).toarray()
        assert np.array_equal(a, b), key
    assert probed.inq["nnz"] < 0.6 * dense.inq["nnz"] and probed.hess["nnz"] < 0.5 * dense.hess["nnz"]


def test_pattern_grows_when_an_evaluation_leaves_it():
    nlp, N = box_nlp(), 3
    pat = SparsePattern(N, nlp.nx, nlp.nu, nlp.n_ineq, masks={"inq": np.zeros((nlp.n_ineq, 2 * nlp.nx + nlp.nu), bool)})
    z = torch.randn(1, pat.n, generator=torch.Generator().manual_seed(0), dtype=D64)
    ev = evaluate(nlp, z, torch.zeros(1, 3, dtype=D64), {"goal": torch.zeros(1, 3, dtype=D64)}, derivatives=True)
    assert not pat.covers(ev)  # the inequality Jacobian is not all zero
    big = pat.grown(ev)
    assert big.covers(ev) and big.inq["nnz"] > 0
    dense = SparsePattern(N, nlp.nx, nlp.nu, nlp.n_ineq)
    assert np.array_equal(SparsePattern.assemble(big.inq, ev.jac_in[0]).toarray(),
                          SparsePattern.assemble(dense.inq, ev.jac_in[0]).toarray())


def test_deferred_derivatives_equal_immediate_ones():
    nlp, N = box_nlp(), 4
    z = torch.randn(2, N * (nlp.nx + nlp.nu), generator=torch.Generator().manual_seed(3), dtype=D64)
    x0 = torch.zeros(2, 3, dtype=D64)
    params = {"goal": torch.tensor([[0.3, 0.1, 0.5], [-0.2, 0.4, 1.0]], dtype=D64)}
    now = evaluate(nlp, z, x0, params, derivatives=True)
    later = evaluate(nlp, z, x0, params, derivatives="deferred")
    assert later.jac_eq is None and np.array_equal(later.cost, now.cost)
    later.derived()
    for key in ("grad", "jac_eq", "jac_in", "hess"):
        assert np.allclose(getattr(later, key), getattr(now, key), rtol=0, atol=1e-12), key
    fixed = evaluate(nlp, z, x0, params, derivatives=True, hessian=now.hess[0])
    assert np.allclose(fixed.grad, now.grad, atol=1e-12) and np.array_equal(fixed.hess, now.hess)
    with pytest.raises(ValueError, match="keeps no graph"):
        evaluate(nlp, z, x0, params, derivatives=False).derived()


def test_constant_hessian_is_checked_at_the_probes():
    class NotQuadratic(Integrator):
        constant_hessian = True

        def stage_cost(self, s, p):
            return (self.split(s)[1] ** 4).sum(-1)

    nlp = NotQuadratic()
    with pytest.raises(ValueError, match="constant_hessian"):
        CRISP(nlp, 5).solve(torch.zeros(1, 1, dtype=D64), {"goal": torch.ones(1, 1, dtype=D64)})


@pytest.mark.parametrize("qp_solver", ["clarabel", "piqp"])
def test_sparse_qps_take_the_same_steps_as_dense_blocks(qp_solver):
    """Leaving structural zeros out changes the QP solver's work, not the QPs: the SQP paths agree
    (for the first iterations: later the penalties' degenerate LP parts let the two factorisations
    pick different minimisers of the same QP, and the paths part)."""
    nlp = box_nlp(0.05)
    x0 = torch.zeros(1, 3, dtype=D64)
    params = {"goal": torch.tensor([[2.0, 0.5, 1.0]], dtype=D64)}
    # exact_bounds off: the bound rows are found at the probes, which the dense blocks do not take
    runs = [CRISP(nlp, 20, CRISPConfig(qp_solver=qp_solver, sparsity_probes=k, max_iterations=8,
                                       exact_bounds=False)).solve(x0, params)
            for k in (0, 4)]
    assert len(runs[0].merit_history[0]) == len(runs[1].merit_history[0]) == 8
    assert np.allclose(runs[0].merit_history[0], runs[1].merit_history[0], rtol=1e-6)
    assert runs[0].merit_history[0][1] < runs[0].merit_history[0][0]  # the steps moved
    # and the end state (the path to it is not unique: the LP parts are degenerate along it)
    assert torch.allclose(runs[0].states[:, -1], runs[1].states[:, -1], atol=1e-4)


@pytest.mark.parametrize("qp_solver", ["piqp", "proxsuite"])
def test_pattern_growth_mid_solve_keeps_the_sqp_path(qp_solver):
    """A pattern read at the all-zero start misses entries that appear once forces act; the solve grows
    it after its QP solvers were set up (they start anew on the new structure) and takes the same
    steps as with the probed pattern."""
    nlp, N = box_nlp(0.05), 10
    x0 = torch.zeros(1, 3, dtype=D64)
    params = {"goal": torch.tensor([[0.8, 0.3, 0.5]], dtype=D64)}
    cfg = CRISPConfig(qp_solver=qp_solver, max_iterations=6, exact_bounds=False)  # growth alone
    probed = CRISP(nlp, N, cfg)
    ref = probed.solve(x0, params)
    narrow = CRISP(nlp, N, cfg)
    at_zero = evaluate(nlp, torch.zeros(1, narrow.dims[0], dtype=D64), x0, params, derivatives=True)
    narrow.pattern = SparsePattern(N, nlp.nx, nlp.nu, nlp.n_ineq, masks=SparsePattern.nonzeros(at_zero))
    narrow._probed = True
    start_nnz = narrow.pattern.inq["nnz"]
    res = narrow.solve(x0, params)
    assert narrow.pattern.inq["nnz"] > start_nnz  # it grew during the solve
    assert res.qp_failures == [[]]
    assert np.allclose(res.merit_history[0], ref.merit_history[0], rtol=1e-6)


def test_clarabel_rows_from_the_layout_equal_the_stacked_ones():
    import scipy.sparse as sp

    nlp, N = box_nlp(0.05), 6
    solver = CRISP(nlp, N)
    x0 = torch.zeros(1, 3, dtype=D64)
    params = {"goal": torch.tensor([[0.3, 0.1, 0.2]], dtype=D64)}
    solver.solve(x0, params, max_iterations=1)  # probes the pattern
    z = torch.randn(1, solver.dims[0], generator=torch.Generator().manual_seed(2), dtype=D64)
    ev = evaluate(nlp, z, x0, params, derivatives=True)
    H, Aeq, Ain, Hq, A, C, G = solver._qp_matrices(ev.hess[0], ev.jac_eq[0], ev.jac_in[0])
    n, me, mi = solver.dims
    ones = np.ones(mi)
    _, _, lo, hi = solver._qp_vectors(ev.grad[0], ev.c_eq[0], ev.c_in[0], ones[:me], ones, 0.5)
    mi = len(solver._layout()["rows"])  # the QP's inequality rows: the bound rows are bounds on the step
    Ml, src, sign, fhi, _, _ = solver._layout()["clarabel"]
    fast = sp.csc_matrix((np.concatenate((A.data, C.data))[src] * sign, Ml.indices, Ml.indptr), shape=Ml.shape)
    stacked = sp.vstack((A, -C[lo > -1e19], C[hi < 1e19]), format="csc")
    assert np.array_equal(fhi, hi < 1e19)
    assert np.array_equal(fast.toarray(), stacked.toarray())
    assert np.array_equal(G.toarray(), C[:mi].toarray()) and np.array_equal(Hq[:n, :n].toarray(), sp.triu(H).toarray())


def test_proxsuite_rows_in_time_step_order_give_the_same_qp():
    """ProxSuite gets [A; C] as one block of rows sorted by time step: every row then touches only its
    own step's and the previous step's variables, and the reordered QP has Clarabel's optimum (two
    problems, so ProxSuite's parallel batch runs)."""
    nlp, N = box_nlp(0.05), 6
    solver = CRISP(nlp, N)
    x0 = torch.zeros(2, 3, dtype=D64)
    params = {"goal": torch.tensor([[0.3, 0.1, 0.2], [-0.2, 0.3, -0.4]], dtype=D64)}
    solver.solve(x0, params, max_iterations=1)  # probes the pattern
    n, me, mi = solver.dims
    z = 0.1 * torch.randn(2, n, generator=torch.Generator().manual_seed(3), dtype=D64)
    ev = evaluate(nlp, z, x0, params, derivatives=True)
    mats = {}
    for i in range(2):
        H, Aeq, Ain, Hq, A, C, G = solver._qp_matrices(ev.hess[i], ev.jac_eq[i], ev.jac_in[i])
        g, b, lo, hi = solver._qp_vectors(ev.grad[i], ev.c_eq[i], ev.c_in[i], np.full(me, 10.0), np.full(mi, 10.0), 0.5)
        mats[i] = (H, Aeq, Ain, Hq, g, A, b, C, lo, hi, G)
    rows = solver._layout()["rows"]
    mi = len(rows)  # the QP's inequality rows: the bound rows are bounds on the step
    _, _, E, _, M, l, u = solver._proxsuite_qp(*mats[0][3:10])
    assert E.shape[0] == 0 and M.shape[0] == me + mats[0][7].shape[0]
    col_step = np.concatenate([np.arange(n) // (n // N), np.arange(me) // nlp.nx, np.arange(me) // nlp.nx,
                               rows // nlp.n_ineq])
    R = M.tocsr()
    row_step = np.array([col_step[R.indices[R.indptr[r]:R.indptr[r + 1]]].max() for r in range(R.shape[0])])
    lowest = np.array([col_step[R.indices[R.indptr[r]:R.indptr[r + 1]]].min() for r in range(R.shape[0])])
    assert np.all(np.diff(row_step) >= 0) and np.all(row_step - lowest <= 1)
    assert np.array_equal(l[u == l], u[u == l]) and (u == l).sum() >= me  # the equalities
    steps = {}
    for qp in ("clarabel", "proxsuite"):
        solver.cfg = CRISPConfig(qp_solver=qp)
        out, ok, fail = {}, {}, {0: [], 1: []}
        solver._solve_qps([None, None], mats, [0, 1], out, ok, fail)
        assert ok == {0: True, 1: True}, fail
        assert all(np.abs(out[i]).max() <= 0.5 + 1e-5 for i in range(2))  # inside the trust region
        steps[qp] = out
    # the steps' linear-model merits agree (the QP's minimiser need not be unique)
    for i in range(2):
        H, Aeq, Ain = mats[i][:3]
        merit = {}
        for qp, out in steps.items():
            p = out[i]
            merit[qp] = (ev.grad[i] @ p + 0.5 * p @ (H @ p) + 10.0 * np.abs(ev.c_eq[i] + Aeq @ p).sum()
                         + 10.0 * np.maximum(0.0, -(ev.c_in[i] + Ain @ p)).sum())
        assert merit["proxsuite"] == pytest.approx(merit["clarabel"], rel=1e-4, abs=1e-6)


def test_qp_tolerance_default_follows_the_solver():
    """PIQP's steps are only as exact as its residuals: its default QP tolerance is a hundredth of the
    NLP's, so a converged SQP's violation is not set by the QPs; the others keep 1e-6; an explicit
    value wins, and a non-positive one is refused."""
    assert CRISPConfig(qp_solver="piqp").qp_eps_abs == pytest.approx(1e-8)
    assert CRISPConfig(qp_solver="piqp", tolerance=1e-4).qp_eps_abs == pytest.approx(1e-6)
    assert CRISPConfig().qp_eps_abs == pytest.approx(1e-8)  # PIQP is the default
    assert CRISPConfig(qp_solver="clarabel").qp_eps_abs == 1e-6 and CRISPConfig(qp_solver="proxsuite").qp_eps_abs == 1e-6
    assert CRISPConfig(qp_solver="piqp", qp_eps_abs=1e-5).qp_eps_abs == 1e-5
    with pytest.raises(ValueError, match="qp_eps_abs"):
        CRISPConfig(qp_eps_abs=0.0)


@pytest.mark.parametrize("make, per_step", [
    (lambda: PushBoxNLP((1.0, 0.5), LimitSurface(1.0, 0.5, 0.56), 0.05, max_force=5.0),
     list(range(8)) + list(range(18, 22))),  # force signs, contact ranges, force bounds
    (lambda: PolygonFaceNLP([[0, 0], [0.2, 0], [0.2, 0.1], [0, 0.1]], LimitSurface(1.0, 0.5, 0.11), 0.05),
     list(range(4))),  # lambda_i >= 0
    (lambda: SDFPushNLP(Circle(0.1), LimitSurface(1.0, 0.5, 0.1), 0.05), [1]),  # lambda >= 0, not the gap
])
def test_probes_find_the_bound_rows_and_only_them(make, per_step):
    """A bound row is affine in one variable of z: its value moves by coef * dz_j between any two
    points, and every other row (complementarity, exclusivity, the SDF's gap) is left to the penalties."""
    nlp, N = make(), 3
    x0 = torch.zeros(1, 3, dtype=D64)
    params = {"goal": torch.tensor([[0.3, 0.1, 0.2]], dtype=D64)}
    bd = SparsePattern.probed(nlp, N, x0, params, probes=4).bounds
    assert sorted(bd["row"].tolist()) == sorted(k * nlp.n_ineq + r for k in range(N) for r in per_step)
    g = torch.Generator().manual_seed(5)
    z1, z2 = (torch.randn(1, N * (nlp.nx + nlp.nu), generator=g, dtype=D64) for _ in range(2))
    c1, c2 = (evaluate(nlp, z, x0, params, derivatives=False).c_in[0] for z in (z1, z2))
    dz = (z2 - z1)[0].numpy()
    assert np.allclose(c2[bd["row"]] - c1[bd["row"]], bd["coef"] * dz[bd["col"]], atol=1e-12)


@pytest.mark.parametrize("qp", ["clarabel", "piqp", "osqp", "proxsuite"])
def test_exact_bounds_project_the_guess_and_hold_at_every_iterate(qp):
    """The integrator's u <= u_max is a bound row: the QP holds it on the step (no inequality rows are
    left), a guess beyond it is projected onto it, and the known optimum (u = u_max, active) is reached."""
    nlp, N = Integrator(u_max=0.5), 10
    solver = CRISP(nlp, N, CRISPConfig(qp_solver=qp))
    z0 = torch.full((1, N * 2), 2.0, dtype=D64)  # u = 2 > u_max everywhere
    res = solver.solve(torch.zeros(1, 1), {"goal": torch.ones(1, 1)}, z0=z0)
    assert len(solver._layout()["rows"]) == 0
    assert res.status == ["converged"]
    # OSQP stalls on some of these QPs with or without the bounds (BENCHMARKS.md); the rest solve every one
    assert res.qp_failures == [[]] or qp == "osqp"
    assert torch.allclose(res.controls[0, :, 0], torch.full((N,), 0.5, dtype=D64), atol=1e-4)
    assert (res.controls <= 0.5 + 1e-8).all()


def test_exact_bounds_keep_the_push_box_forces_signed_and_shrink_its_qp():
    """From zeros, every force keeps its sign and every contact its face's range (to the QP's round-off,
    not to the NLP's tolerance, as penalised rows do), and the QP keeps 10 of the 18 inequality rows a step."""
    nlp, N = box_nlp(dt=0.05), 20
    goal = torch.tensor([[1.8, 0.6, 0.8]], dtype=D64)  # far enough to leave the all-zero local minimum
    solver = CRISP(nlp, N)
    res = solver.solve(torch.zeros(1, 3), {"goal": goal})
    assert res.status == ["converged"] and res.max_violation[0] < 1e-6
    assert len(solver._layout()["rows"]) == 10 * N
    u = res.controls[0]
    mag = u[:, 2:] * torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=D64)
    assert (mag >= -1e-8).all() and (u[:, 0].abs() <= 0.5 + 1e-8).all() and (u[:, 1].abs() <= 0.25 + 1e-8).all()
    assert (res.states[0, -1, :2] - goal[0, :2]).norm() < 0.05
