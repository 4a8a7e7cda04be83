"""The GCS planner: the graph relaxation (direct Clarabel assembly against cvxpy), pruning, mode copies,
rounding by CRISP and its restarts, the bounds of chains, paths and lifted turns."""
import math
import warnings

import numpy as np
import pytest

pytest.importorskip("gcsopt")

from torchcontact.planners.gcs import ContactMode, GCSConfig, GCSPlanner, PolygonGeometry
from torchcontact.planners.gcs.relaxation import shortest_path_relaxation
from torchcontact.sdf import tee_vertices

from gcs_cases import BOX, F_MAX, TAU_MAX, box_planner, mode_constants


@pytest.fixture
def tick_clock(monkeypatch):
    """The GCS planner's clock advances 1 s per reading: its times count readings, not the machine's speed."""
    import types

    import torchcontact.planners.gcs.planner as planner_module

    ticks = iter(range(10 ** 9))
    monkeypatch.setattr(planner_module, "time", types.SimpleNamespace(perf_counter=lambda: float(next(ticks))))


# start pose, finger start, goal pose of the box_plan fixture
BOX_PLAN_PROBLEM = (np.array([0.0, 0, 0]), np.array([-0.2, 0.0]), np.array([0.3, 0.1, 0.5]))

@pytest.fixture(scope="module")
def box_plan():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = box_planner(candidates=2)
        return p, p.plan(*BOX_PLAN_PROBLEM)

def _restricted_values(p, plan):
    """``plan``'s modes, their relaxed values from its path's convex restriction, and the mode constants
    (the box_plan problem)."""
    from torchcontact.planners.gcs.planner import _relaxed_values

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        G, s, t, modes, handle, k = p.build(*BOX_PLAN_PROBLEM, path=plan.modes)
        shortest_path_relaxation(G, s, t, cycle_cuts=False)
    ms = [modes[n] for n in plan.modes]
    return ms, _relaxed_values(ms, handle), k

def _tee_planner(**cfg):
    v = np.asarray(tee_vertices())
    f_max = 0.5 * 0.5 * 9.81
    return GCSPlanner(v, 0.5, f_max, f_max * float(np.linalg.norm(v, axis=1).max()) * 0.4, 0.01, 0.3, GCSConfig(**cfg))

# a Tee pair of benchmarks/gcs_planar_pushing.py (pair 25 of seed 0) whose relaxation circulates flow
# round the non-collision modes' three-cycles without the subtour cuts
TEE_PAIR = (np.array([0.1874, 0.1007, 1.4401]), np.array([0.1910, 0.3007]), np.array([0.2554, 0.1489, 1.1332]))


def test_box_plan_reaches_the_goal_with_a_valid_gap(box_plan):
    p, plan = box_plan
    assert plan.success, plan.status
    assert plan.modes[-1].startswith("contact") and plan.modes[0].startswith("free")
    poses = plan.object_poses()
    np.testing.assert_allclose(poses[0], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(poses[-1], [0.3, 0.1, 0.5], atol=1e-5)
    np.testing.assert_allclose(plan.finger_world()[0], [-0.2, 0.0], atol=1e-9)
    # the relaxation is a lower bound on every rounded plan; the reported one is the tight relaxation's,
    # at least the candidates' own
    # (to the SDP solves' accuracy: Clarabel's AlmostSolved stops for the lifted chain graph here 0.17 %
    # above the plan, which satisfies every row of the lifted modes to 1e-8)
    assert plan.rounded_cost >= plan.relaxed_cost * (1 - 3e-3)
    assert plan.relaxed_cost >= plan.candidate_bound and np.isfinite(plan.candidate_bound)
    assert -3e-3 <= plan.gap < 0.5
    # the finger never enters the object: the disk stays outside every knot's pose
    g = PolygonGeometry(BOX)
    f = plan.states[:, 4:]
    dist = (f @ g.n.T - g.d).max(1)
    assert np.all(dist >= 0.01 - 1e-5)
    # the object moves only while the finger touches a face
    pose, finger = plan.sample(np.linspace(0, plan.times[-1], 7))
    assert pose.shape == (7, 3) and finger.shape == (7, 2)


@pytest.mark.parametrize("subtour_cuts", [False, True])
def test_direct_clarabel_assembly_matches_cvxpy(subtour_cuts):
    """The same relaxation through cvxpy and through the direct Clarabel assembly (a triangle, two
    knots per contact mode: small enough for cvxpy's compilation), with and without the subtour cuts
    (the triangle's three non-collision modes form a three-cycle)."""
    tri = 0.2 * np.array([[math.cos(a), math.sin(a)] for a in (-math.pi / 2, math.pi / 6, 5 * math.pi / 6)])
    p = GCSPlanner(tri, 1.0, F_MAX, TAU_MAX, 0.01, 0.5, GCSConfig(contact_knots=3, pin_start_pose=True))
    vals = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for backend in ("clarabel", "cvxpy"):
            G, src, tgt, *_ = p.build(np.zeros(3), np.array([0.0, -0.25]), np.array([0.0, 0.1, 0.1]))
            kw = dict(tol_gap_abs=1e-7, tol_gap_rel=1e-7, tol_feas=1e-7)
            if backend == "cvxpy":
                kw["solver"] = "CLARABEL"
            info = shortest_path_relaxation(G, src, tgt, backend=backend, subtour_cuts=subtour_cuts, **kw)
            assert info["status"] in ("optimal", "optimal_inaccurate")
            vals[backend] = (info["value"], {e.name: e.binary_variable.value for e in G.edges})
    # the two solves stop at slightly different points of a degenerate optimum: 1e-3 to 3.4e-3 apart at
    # this tolerance (cvxpy's reports optimal_inaccurate without the subtour cuts)
    assert vals["clarabel"][0] == pytest.approx(vals["cvxpy"][0], rel=5e-3)
    for name, y in vals["cvxpy"][1].items():
        assert vals["clarabel"][1][name] == pytest.approx(y, abs=2e-2)


def test_pinned_start_pose_exposes_a_relaxation_feasible_only_by_mixing(tick_clock):
    """One interval per push: every path's convex restriction is infeasible, so no plan exists. The
    graph's relaxation without the pinned start pose was still feasible (flow splitting in a
    non-collision mode hands its branches different poses that average to the start); with it the
    relaxation is infeasible too, and plan() says so instead of rounding."""
    tri = 0.2 * np.array([[math.cos(a), math.sin(a)] for a in (-math.pi / 2, math.pi / 6, 5 * math.pi / 6)])
    problem = (np.zeros(3), np.array([0.0, -0.25]), np.array([0.0, 0.1, 0.1]))
    kw = dict(tol_gap_abs=1e-6, tol_gap_rel=1e-6, tol_feas=1e-6)
    status = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for pin in (False, True):
            p = GCSPlanner(tri, 1.0, F_MAX, TAU_MAX, 0.01, 0.5, GCSConfig(contact_knots=2, pin_start_pose=pin))
            G, src, tgt, *_ = p.build(*problem)
            status[pin] = shortest_path_relaxation(G, src, tgt, **kw)["status"]
        for path in (["free_0", "contact_0"], ["free_0", "free_1", "contact_1"], ["free_0", "free_2", "contact_2"]):
            G, src, tgt, *_ = p.build(*problem, path=path)
            assert shortest_path_relaxation(G, src, tgt, **kw)["status"] == "PrimalInfeasible"
        once = GCSPlanner(tri, 1.0, F_MAX, TAU_MAX, 0.01, 0.5, GCSConfig(contact_knots=2, fallback_copies=0)).plan(*problem)
        twice = p.plan(*problem)  # then two pushes are tried (GCSConfig.fallback_copies)
    assert status == {False: "optimal", True: "PrimalInfeasible"}
    assert not once.success and once.status == "relaxation status PrimalInfeasible" and once.layers == 1
    assert twice.layers == 2 and twice.relaxation_time > once.relaxation_time  # the two graphs' times summed


def test_pruned_graph_and_implied_copies_keep_the_bound(monkeypatch):
    """The relaxation as solved (contact_i -> free_i left out, the edge copies that the other copies
    imply dropped) has the same bound and flows as the published graph with every copy enforced, and
    a smaller conic problem."""
    from torchcontact.planners.gcs import relaxation

    # the published graph's contact_i -> free_i reaches a first-layer non-collision mode after a push,
    # where the start pose no longer holds: both graphs leave the pose to the edges here
    p = box_planner(contact_knots=3, pin_start_pose=False)
    args = (np.zeros(3), np.array([-0.2, 0.0]), np.array([0.2, 0.1, 0.6]))
    kw = dict(tol_gap_abs=1e-7, tol_gap_rel=1e-7, tol_feas=1e-7)
    sizes = {}
    real_solve = relaxation._Conic.solve

    def solve(self, cost, settings):
        sizes[mode] = (self.m, sum(s * (s + 1) // 2 for k, s in self.cones if k == "psd"))
        return real_solve(self, cost, settings)

    monkeypatch.setattr(relaxation._Conic, "solve", solve)
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for mode in ("as solved", "published"):
            G, src, tgt, modes, handle, _ = p.build(*args)
            if mode == "published":
                monkeypatch.setattr(relaxation, "_implied_copies", lambda *a: set())
                for i in range(4):
                    ci, fi = f"contact_{i}", f"free_{i}"
                    e = G.add_edge(G.get_vertex(ci), G.get_vertex(fi))
                    e.add_constraint(modes[ci].boundary(handle[ci], "out") == modes[fi].boundary(handle[fi], "in"))
            info = shortest_path_relaxation(G, src, tgt, **kw)
            assert info["status"] in ("optimal", "optimal_inaccurate")
            out[mode] = (info["value"], {e.name: e.binary_variable.value for e in G.edges})
    # the same optimum; Clarabel stops within 3e-4 of it here (at 1e-9 both read 0.021650-0.021651)
    assert out["as solved"][0] == pytest.approx(out["published"][0], rel=1e-3)
    for name, y in out["as solved"][1].items():
        assert out["published"][1][name] == pytest.approx(y, abs=1e-2)  # 2e-3 apart at this tolerance
    for i in range(4):  # the left-out edge carried no flow: the two-cycle cut already held it at zero
        assert out["published"][1][(f"contact_{i}", f"free_{i}")] == pytest.approx(0.0, abs=1e-5)
    solved, published = sizes["as solved"], sizes["published"]  # (conic rows, PSD-cone entries)
    assert solved[0] < 0.6 * published[0] and solved[1] < 0.5 * published[1]


def test_relaxations_solved_at_once_match_one_after_the_other():
    """``shortest_path_relaxations`` with two threads (Clarabel releasing the GIL) gives each job the bound
    and flows it has alone; a job that fails to assemble returns its exception without stopping the rest;
    and the planner's bound does not depend on ``relaxation_threads``."""
    from torchcontact.planners.gcs.relaxation import shortest_path_relaxations

    args = (np.zeros(3), np.array([-0.2, 0.0]), np.array([0.2, 0.1, 0.6]))
    kw = dict(tol_gap_abs=1e-7, tol_gap_rel=1e-7, tol_feas=1e-7)
    p = box_planner(contact_knots=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = {}
        for threads in (1, 2):
            G, s_, t_, *_ = p.build(*args)
            Gc, sc, tc, *_ = p.build(*args, pin=True, chains=True)
            Gb, *_ = p.build(*args)
            jobs = [(G, s_, t_, dict(cycle_cuts=True)), (Gb, s_, t_, {}), (Gc, sc, tc, dict(cycle_cuts=False))]
            Gb.vertices = [v for v in Gb.vertices if v.name != "target"]  # (its edges into the target: no conic form)
            infos = shortest_path_relaxations(jobs, threads=threads, **kw)
            assert isinstance(infos[1], Exception)
            out[threads] = [(i["value"], {e.name: e.binary_variable.value for e in g.edges})
                            for i, g in ((infos[0], G), (infos[2], Gc))]
        for (v1, f1), (v2, f2) in zip(out[1], out[2]):
            assert v2 == pytest.approx(v1, rel=1e-9) and f2 == pytest.approx(f1, abs=1e-9)
        assert out[1][1][0] >= out[1][0][0] * (1 - 1e-6)  # (the chain graph's bound is the tighter)
        plans = [box_planner(contact_knots=2, relaxation_threads=n, ranked_paths=0, polish_starts=0).plan(*args[:2], args[2])
                 for n in (1, 2)]
    assert plans[1].relaxed_cost == pytest.approx(plans[0].relaxed_cost, rel=1e-9)
    assert plans[1].rounded_cost == pytest.approx(plans[0].rounded_cost, rel=1e-6)
    with pytest.raises(ValueError, match="relaxation_threads"):
        GCSConfig(relaxation_threads=0)


def test_mode_copies_layer_the_graph():
    """Two layers: every mode twice, a push leads into the next layer's non-collision mode of the
    same face, never back; one layer is the published graph less its unusable contact_i -> free_i."""
    tri = 0.2 * np.array([[math.cos(a), math.sin(a)] for a in (-math.pi / 2, math.pi / 6, 5 * math.pi / 6)])
    args = (np.zeros(3), np.array([0.0, -0.25]), np.array([0.0, 0.1, 0.1]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        G1, *_ = GCSPlanner(tri, 1.0, F_MAX, TAU_MAX, 0.01, 0.5, GCSConfig(contact_knots=2)).build(*args)
        p2 = GCSPlanner(tri, 1.0, F_MAX, TAU_MAX, 0.01, 0.5, GCSConfig(contact_knots=2, mode_copies=2))
        G2, _, _, modes, *_ = p2.build(*args)
    names1 = {v.name for v in G1.vertices}
    assert names1 == {"source", "target"} | {f"{m}_{i}" for m in ("contact", "free") for i in range(3)}
    assert {v.name for v in G2.vertices} == {"source", "target"} | {
        f"{m}_{i}#{c}" for m in ("contact", "free") for i in range(3) for c in (0, 1)}
    e1 = {(e.tail.name, e.head.name) for e in G1.edges}
    e2 = {(e.tail.name, e.head.name) for e in G2.edges}
    # a path reaches contact_i only from free_i, so contact_i -> free_i of the same layer is never built
    assert ("free_0", "contact_0") in e1 and ("contact_0", "free_0") not in e1
    assert ("contact_0#0", "free_0#1") in e2 and ("contact_0#1", "free_0#1") not in e2
    assert not any(t.endswith("#1") and h.endswith("#0") for t, h in e2)
    assert not any(t == "source" and h.endswith("#1") for t, h in e2)
    assert len(e2) == 2 * len(e1) - sum(t == "source" for t, _ in e1) + 3  # the three pushes into layer 1
    with pytest.raises(ValueError, match="mode_copies"):
        GCSConfig(mode_copies=0)


def test_bad_input_is_refused():
    p = box_planner()
    with pytest.raises(ValueError, match="finger_start"):
        p.plan([0, 0, 0], [0.0, 0.0], [0.3, 0.0, 0.0])
    with pytest.raises(ValueError, match="goal"):
        p.plan([0, 0, 0], [-0.2, 0.0], [0.3, float("nan"), 0.0])
    with pytest.raises(ValueError, match="contact_knots"):
        GCSConfig(contact_knots=1)
    with pytest.raises(ValueError, match="rounding_retries"):
        GCSConfig(rounding_retries=-1)
    with pytest.raises(ValueError, match="rotation_min_norm"):
        GCSConfig(rotation_min_norm=1.5)
    with pytest.raises(ValueError, match="mass"):
        GCSPlanner(BOX, -1.0, F_MAX, TAU_MAX, 0.01, 0.5)


def test_infeasible_relaxation_is_reported_not_planned():
    """A finger goal inside the object at its goal pose: no graph path exists; the plan says so with
    the solver's status and carries no trajectory."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = box_planner(candidates=1).plan([0, 0, 0], [-0.2, 0.0], [0.3, 0.0, 0.0], finger_goal=[0.3, 0.0])
    assert not plan.success
    assert "Infeasible" in plan.status and plan.states is None and plan.modes == []


def test_convex_restriction_bounds_its_path_between_relaxation_and_rounding():
    """The relaxation of one path alone lies between the whole graph's bound and that path's rounded
    cost; a path that is not a chain of the graph's modes is refused."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = box_planner(candidates=2, restriction=True)
        plan = p.plan([0, 0, 0], [-0.2, 0.0], [0.3, 0.1, 0.5])
    assert plan.success
    for c in plan.candidates:
        assert c["restricted_cost"] is not None
        # 0.2 %: at Clarabel's tolerance 1e-6 the whole graph's solve stopped about 0.5 % above its
        # optimum here (so above the path's own relaxation); at the default 1e-7 within 0.2 %. (Against the
        # candidates' graph: the restrictions' blocks are plain, the lifted chain graph's bound may be higher)
        assert c["restricted_cost"] >= plan.candidate_bound * (1 - 2e-3)
        if c["success"]:
            # 1e-3: a restriction solve can stop that far above its optimum (a ranked path's here: 1.8e-4)
            assert c["cost"] >= c["restricted_cost"] * (1 - 1e-3) - 1e-7
    with pytest.raises(ValueError, match="distinct modes"):
        p.build(np.array([0.0, 0, 0]), np.array([-0.2, 0.0]), np.array([0.3, 0.1, 0.5]), path=["free_0", "free_9"])


def test_guess_interpolates_mixed_rotations_and_keeps_clear_ones():
    """Where the relaxation's rotation is near the origin (opposite turns mixed), the rounding's guess
    takes its angle between the nearest clear knots; with min_norm = 0 it is only normalised."""
    from torchcontact.planners.gcs.rounding import guess_from_relaxation

    k = mode_constants()
    m = ContactMode(PolygonGeometry(BOX), 0, k, knots=4)
    # the relaxed rotations of a 1.43 rad turn of the box seen in the benchmark (pair 27)
    c = np.array([math.cos(0.08), 0.001, -0.181, math.cos(1.51)])
    s = np.array([math.sin(0.08), -0.002, 0.088, math.sin(1.51)])
    vals = dict(c=c, s=s, lam=np.full(4, 0.5), px=np.zeros(4), py=np.zeros(4), cn=np.ones(3), cf=np.zeros(3))
    st, co = guess_from_relaxation([m], [vals], min_norm=0.5)
    ang = np.arctan2(st[:, 3], st[:, 2])
    np.testing.assert_allclose(ang, np.linspace(0.08, 1.51, 4), atol=1e-9)
    np.testing.assert_allclose(np.hypot(st[:, 2], st[:, 3]), 1.0, atol=1e-12)
    plain, _ = guess_from_relaxation([m], [vals])
    np.testing.assert_allclose(plain[[0, 3]], st[[0, 3]])
    assert abs(np.arctan2(plain[2, 3], plain[2, 2]) - 1.0333) > 1.5  # the normalised mixture points elsewhere
    assert co.shape == (3, 2)


def test_rounding_retries_perturbed_starts_only_when_the_relaxed_guesses_fail(box_plan):
    p, plan = box_plan
    for c in plan.candidates:
        if c["success"]:
            assert not c["retried"]  # converged from the relaxed values: no retries paid for
    start, finger, goal = BOX_PLAN_PROBLEM
    ms, vals, k = _restricted_values(p, plan)
    starved = box_planner(crisp={"max_iterations": 2}, rounding_retries=3)
    r = starved.round(ms, vals, start, finger, goal, None, k)
    assert not r["success"] and r["retried"] and r["status"] == "iteration_limit"
    r0 = box_planner(crisp={"max_iterations": 2}, rounding_retries=0).round(ms, vals, start, finger, goal, None, k)
    assert not r0["success"] and not r0["retried"]
    # the perturbed starts: seeded, first knot kept, rotations on the circle
    x0 = np.array([0, 0, 1, 0, -0.2, 0.0])
    g = starved._guesses(ms, vals, x0)[-1]
    a, b = starved._perturbed(g, 3), starved._perturbed(g, 3)
    for (sa, ca), (sb, cb) in zip(a, b):
        np.testing.assert_array_equal(sa, sb)
        np.testing.assert_array_equal(ca, cb)
        np.testing.assert_array_equal(sa[0], x0)
        np.testing.assert_allclose(np.hypot(sa[:, 2], sa[:, 3]), 1.0, atol=1e-12)
        assert not np.allclose(sa, g[0])


def test_rounding_starts_join_the_batch_and_never_cost_more(box_plan):
    """Extra perturbed starts run in the same CRISP batch as the relaxed ones, whose results they leave
    as they are, so the kept rounding costs at most what the relaxed starts alone reach; the starts
    spread from the retries' scale to three times it."""
    p, plan = box_plan
    start, finger, goal = BOX_PLAN_PROBLEM
    ms, vals, k = _restricted_values(p, plan)
    plain = box_planner(candidates=2).round(ms, vals, start, finger, goal, None, k)
    extra = box_planner(candidates=2, rounding_starts=3).round(ms, vals, start, finger, goal, None, k)
    assert plain["success"] and extra["success"]
    assert extra["cost"] <= plain["cost"] * (1 + 1e-9)
    x0 = np.array([0, 0, 1, 0, -0.2, 0.0])
    g = p._guesses(ms, vals, x0)[-1]
    near, far = (np.abs(st[1:, [0, 1]] - g[0][1:, [0, 1]]).std() for st, _ in p._perturbed(g, 2, spread=3.0))
    assert far > 1.5 * near  # the last start is drawn at three times the first one's scale
    with pytest.raises(ValueError, match="rounding_starts"):
        GCSConfig(rounding_starts=-1)


def test_pruning_skips_only_candidates_whose_restriction_is_above_the_best_plan():
    """Branch and bound over the candidates (``prune_margin``): a path whose convex restriction costs more
    than (1 + margin) times the best plan is not rounded. Rounded anyway, such a path ends above its
    restriction and so above the plan; the plan and the candidates that are rounded do not change."""
    problem = (np.array([0.0, 0, 0]), np.array([-0.2, 0.0]), np.array([0.3, -0.15, -1.2]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        full = box_planner(candidates=5, polish_starts=0, prune_margin=None).plan(*problem)
        pruned = box_planner(candidates=5, polish_starts=0, prune_margin=0.02).plan(*problem)
    assert full.success and pruned.success
    assert [c["path"] for c in pruned.candidates] == [c["path"] for c in full.candidates]
    skipped = [i for i, c in enumerate(pruned.candidates) if c["status"].startswith("pruned")]
    assert skipped and len(skipped) < len(pruned.candidates)
    assert pruned.rounded_cost == pytest.approx(full.rounded_cost, rel=1e-9)
    assert pruned.modes == full.modes
    for i, (c, f) in enumerate(zip(pruned.candidates, full.candidates)):
        assert c["restricted_cost"] == pytest.approx(f["restricted_cost"], rel=1e-6)
        if i in skipped:
            assert not c["success"] and c["iterations"] == 0 and c["time"] == 0.0
            assert c["restricted_cost"] > 1.02 * pruned.rounded_cost
            # the soundness of the rule: rounded, the path costs at least its restriction (to the SDP's accuracy)
            assert not f["success"] or f["cost"] >= c["restricted_cost"] * (1 - 1e-3) > pruned.rounded_cost
        else:
            assert c["success"] == f["success"]
            if c["success"]:
                assert c["cost"] == pytest.approx(f["cost"], rel=1e-9)
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="prune_margin"):
            GCSConfig(prune_margin=bad)


def test_polishing_rounds_the_best_path_again_only_past_the_gap_and_never_costs_more(box_plan):
    """``polish_starts`` perturbations of the best plan, on its path, only where the gap exceeds
    ``polish_gap``; the plan kept is the cheaper one and still reaches the goal."""
    p, plan = box_plan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        polished = box_planner(candidates=2, polish_starts=3, polish_gap=0.0).plan(*BOX_PLAN_PROBLEM)
        skipped = box_planner(candidates=2, polish_starts=3, polish_gap=1e6).plan(*BOX_PLAN_PROBLEM)
    assert polished.success and polished.modes == plan.modes
    assert polished.relaxed_cost == pytest.approx(plan.relaxed_cost, rel=1e-9)
    assert polished.rounded_cost <= plan.rounded_cost * (1 + 1e-9)
    best = next(c for c in polished.candidates if c["path"] == polished.modes)
    assert "polished" in best
    np.testing.assert_allclose(polished.object_poses()[-1], [0.3, 0.1, 0.5], atol=1e-5)
    assert not any("polished" in c for c in skipped.candidates)  # within polish_gap: nothing spent
    assert skipped.rounded_cost == pytest.approx(plan.rounded_cost, rel=1e-12)
    for bad in ({"polish_starts": -1}, {"polish_gap": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            GCSConfig(**bad)


def test_fallback_graph_is_tried_once_when_no_candidate_rounds(tick_clock):
    """With CRISP starved (2 iterations) and rounding from the graph's values alone (the restriction's
    start of this small problem is nearly feasible and converges in 2) nothing rounds: the one-layer
    graph's candidates fail, the two-layer graph is planned once (its candidates appended, the times
    summed); fallback_copies=0 stops after the first graph."""
    tri = 0.2 * np.array([[math.cos(a), math.sin(a)] for a in (-math.pi / 2, math.pi / 6, 5 * math.pi / 6)])
    args = (np.zeros(3), np.array([0.0, -0.25]), np.array([0.0, 0.1, 0.1]))
    # (one interval per push, no tight relaxation: the relaxation is feasible only by mixing, and rounds
    # nowhere; test_pinned_start_pose_exposes_a_relaxation_feasible_only_by_mixing has the tight one)
    base = dict(contact_knots=2, candidates=1, rounding_retries=0, restriction_starts=False, crisp={"max_iterations": 2},
                tight_bound=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        once = GCSPlanner(tri, 1.0, F_MAX, TAU_MAX, 0.01, 0.5, GCSConfig(fallback_copies=0, **base)).plan(*args)
        twice = GCSPlanner(tri, 1.0, F_MAX, TAU_MAX, 0.01, 0.5, GCSConfig(**base)).plan(*args)
    assert once.status == twice.status == "rounding_failed"
    assert once.layers == 1 and [c["layers"] for c in once.candidates] == [1]
    assert twice.layers == 2 and [c["layers"] for c in twice.candidates] == [1, 2]
    assert all("#" in m for m in twice.candidates[1]["path"])  # the layered graph's mode names
    assert twice.candidates[0]["path"] == once.candidates[0]["path"]  # the first graph's attempt, carried over
    assert twice.relaxation_time > once.relaxation_time  # the two graphs' times summed (tick_clock)
    # the deeper graph's bound is its own (lower: it holds every one-layer path)
    assert twice.relaxed_cost <= once.relaxed_cost * (1 + 1e-3)
    with pytest.raises(ValueError, match="fallback_copies"):
        GCSConfig(fallback_copies=-1)


def test_restriction_starts_round_from_both_relaxations():
    """With ``restriction_starts`` every candidate is rounded from the graph's values and from its
    restriction's in one CRISP batch (each start solved as alone), so no candidate costs more than
    from either set of starts alone. (Every candidate rounded, ``prune_margin=None``: the comparison is
    per candidate.)"""
    problem = ([0, 0, 0], [-0.2, 0.0], [0.25, -0.1, -0.9])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plans = {name: box_planner(candidates=2, prune_margin=None, **cfg).plan(*problem)
                 for name, cfg in (("graph", {"restriction_starts": False}), ("restriction", {"restriction": True}),
                                   ("both", {"restriction_starts": True}))}
    assert all(p.success for p in plans.values())
    paths = {name: [c["path"] for c in p.candidates] for name, p in plans.items()}
    assert paths["both"] == paths["graph"] == paths["restriction"]
    for i, c in enumerate(plans["both"].candidates):
        assert c["restricted_cost"] == pytest.approx(plans["restriction"].candidates[i]["restricted_cost"], rel=1e-6)
        alone = [plans[n].candidates[i]["cost"] for n in ("graph", "restriction") if plans[n].candidates[i]["success"]]
        if alone:
            assert c["success"] and c["cost"] <= min(alone) * (1 + 1e-6) + 1e-9
    assert plans["both"].rounded_cost <= min(plans["graph"].rounded_cost, plans["restriction"].rounded_cost) * (1 + 1e-6)
    assert not any(c["from_restriction"] for c in plans["graph"].candidates)
    for c_both, c_graph in zip(plans["both"].candidates, plans["graph"].candidates):
        if c_both["from_restriction"]:  # then the restriction's start was the cheaper one
            assert not c_graph["success"] or c_both["cost"] <= c_graph["cost"] * (1 + 1e-6) + 1e-9


def test_subtour_cuts_hold_on_paths_and_tighten_the_tee_bound():
    from torchcontact.planners.gcs.relaxation import _subtour_sets

    p = _tee_planner(contact_knots=4)
    kw = dict(tol_gap_abs=1e-7, tol_gap_rel=1e-7, tol_feas=1e-7)
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for cuts in (False, True):
            G, src, tgt, modes, *_ = p.build(*TEE_PAIR)
            conic = G.to_conic()
            sets = _subtour_sets(conic.vertices, conic.edges, (conic.get_vertex("source"), conic.get_vertex("target")))
            info = shortest_path_relaxation(G, src, tgt, subtour_cuts=cuts, **kw)
            assert info["status"] in ("optimal", "optimal_inaccurate")
            y = {e.name: e.binary_variable.value for e in G.edges}
            yv = {v.name: v.binary_variable.value for v in G.vertices}
            out[cuts] = (info["value"], y, yv)
    names = [v.name for v in conic.vertices]
    # the sets lie in the non-collision modes (the only cycles), all subsets of 3 or more with enough edges
    assert sets and all(names[i].startswith("free") for S, _ in sets for i in S)
    assert len({len(S) for S, _ in sets}) == len(modes) // 2 - 2  # sizes 3..8 of the Tee's 8 free modes
    inner_flow = lambda S, ys: sum(ys[e] for e in ys if e[0] in S and e[1] in S)  # noqa: E731
    worst = {}
    for cuts, (_, y, yv) in out.items():
        worst[cuts] = max(inner_flow({names[i] for i in S}, y) - (sum(yv[names[i]] for i in S) - max(yv[names[i]] for i in S))
                          for S, _ in sets)
    assert worst[False] > 0.1      # circulating flow breaks a cut without them
    assert worst[True] < 1e-5      # and every cut holds with them
    assert out[True][0] > 1.1 * out[False][0]  # a tighter lower bound ...
    # ... and still a bound: a simple path's convex restriction meets every cut, so no path's restriction
    # may lie below the graph's value (the path with the most flow, and one through several free modes)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for path in (max(("free_3", "free_4", "contact_4"), ("free_3", "free_1", "free_2", "contact_2"),
                         key=lambda q: out[True][1].get((q[-2], q[-1]), 0.0)),
                     ("free_3", "free_2", "free_1", "free_0", "free_7", "contact_7")):
            G, src, tgt, *_ = p.build(*TEE_PAIR, path=path)
            r = shortest_path_relaxation(G, src, tgt, **kw)
            assert r["value"] >= out[True][0] * (1 - 2e-3), path


def test_first_layer_non_collision_modes_hold_the_start_pose():
    p = box_planner(mode_copies=2, contact_knots=3, pin_start_pose=True)
    start = np.array([0.05, -0.02, 0.3])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        G, src, tgt, modes, *_ = p.build(start, np.array([-0.2, 0.0]), np.array([0.2, 0.1, 0.6]))
        info = shortest_path_relaxation(G, src, tgt, tol_gap_abs=1e-7, tol_gap_rel=1e-7, tol_feas=1e-7)
    assert info["status"] in ("optimal", "optimal_inaccurate")
    pose0 = [0.05, -0.02, math.cos(0.3), math.sin(0.3)]
    visited = False
    for i in range(4):
        np.testing.assert_allclose(modes[f"free_{i}#0"].fixed_pose, pose0)
        assert modes[f"free_{i}#1"].fixed_pose is None  # after a push the pose is the push's end
        if G.get_vertex(f"free_{i}#0").binary_variable.value > 1e-3:
            np.testing.assert_allclose(modes[f"free_{i}#0"].pose.value, pose0, atol=1e-5)
            visited = True
    assert visited


def test_tight_candidates_add_only_new_paths_and_never_cost_more():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = box_planner(candidates=2, tight_candidates=False).plan(*BOX_PLAN_PROBLEM)
        both = box_planner(candidates=2, tight_candidates=True).plan(*BOX_PLAN_PROBLEM)
    assert not any(c["from_tight"] for c in plan.candidates)
    assert both.success and both.relaxed_cost == pytest.approx(plan.relaxed_cost, rel=1e-9)
    first = [c["path"] for c in both.candidates if not c["from_tight"]]
    extra = [c["path"] for c in both.candidates if c["from_tight"]]
    assert first == [c["path"] for c in plan.candidates]  # the first relaxation's candidates, as without
    assert not any(q in first for q in extra)           # the tight ones only where they differ
    assert both.rounded_cost <= plan.rounded_cost * (1 + 1e-9)


def test_one_push_paths_are_the_simple_chains_to_each_face_within_the_slack():
    """The box's non-collision regions meet at the corners only (opposite faces' half-planes are apart):
    from the region of face 0 the chains are a ring round the box."""
    p = box_planner()
    start, finger = np.zeros(3), np.array([0.0, -0.2])  # below face 0, in its region only
    shortest = {tuple(q) for q in p.one_push_paths(start, finger, np.array([0.1, 0.0, 0.2]), slack=0)}
    assert shortest == {("free_0", "contact_0"), ("free_0", "free_1", "contact_1"), ("free_0", "free_3", "contact_3"),
                        ("free_0", "free_1", "free_2", "contact_2"), ("free_0", "free_3", "free_2", "contact_2")}
    longer = {tuple(q) for q in p.one_push_paths(start, finger, np.array([0.1, 0.0, 0.2]), slack=2)}
    # face 1 the other way round (four modes, two more than its shortest); face 0 has no other chain
    assert longer - shortest == {("free_0", "free_3", "free_2", "free_1", "contact_1"),
                                 ("free_0", "free_1", "free_2", "free_3", "contact_3")}


def test_ranked_paths_add_the_cheapest_restrictions_and_never_cost_more():
    """Ranked paths are one-push paths the flows did not draw, the cheapest restrictions first, rounded
    from their own restriction; the flows' candidates are rounded as before, so the plan costs no more."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = box_planner(candidates=1, tight_candidates=False, polish_starts=0, ranked_paths=0).plan(*BOX_PLAN_PROBLEM)
        p = box_planner(candidates=1, tight_candidates=False, polish_starts=0, ranked_paths=2)
        ranked = p.plan(*BOX_PLAN_PROBLEM)
    drawn = [c for c in ranked.candidates if c["origin"] == "flows"]
    extra = [c for c in ranked.candidates if c["origin"] == "ranked"]
    assert [c["path"] for c in drawn] == [c["path"] for c in plain.candidates]
    assert len(extra) == 2 and not any(c["path"] in [d["path"] for d in drawn] for c in extra)
    everything = [q for q in p.one_push_paths(*BOX_PLAN_PROBLEM[:3], slack=p.cfg.chain_slack)
                  if q not in [d["path"] for d in drawn]]
    assert all(c["path"] in everything for c in extra)
    # the two cheapest restrictions among the paths not drawn, in order, each a bound below its plan
    assert extra[0]["restricted_cost"] <= extra[1]["restricted_cost"]
    for c in extra:
        if c["success"]:
            assert c["cost"] >= c["restricted_cost"] * (1 - 1e-3)
    assert ranked.success and ranked.rounded_cost <= plain.rounded_cost * (1 + 1e-9)
    # the cheapest restriction over every path: between the candidates' graph's relaxation and the plan (to
    # the SDP solves' accuracy: here the restriction of the plan's own path stopped 0.13 % below the graph's
    # value). The restrictions' blocks are plain, so the lifted chain graph's bound may lie above it
    assert math.isnan(plain.path_bound) and plain.certified_gap == pytest.approx(plain.gap)
    assert ranked.candidate_bound * (1 - 5e-3) <= ranked.path_bound <= ranked.rounded_cost * (1 + 1e-3)
    assert -3e-3 <= ranked.certified_gap <= ranked.gap + 1e-3  # (the bound to the solves' accuracy, above)


def test_chain_bound_is_the_shortest_free_motion_to_the_face():
    """One region: the finger straight out from face 0 at distance d from its contact line reaches the
    face in free_knots - 1 equal steps, k_f d^2 / (K - 1). Round the corner to face 1 with two knots
    per mode: the shared knot on the edge x = 0.11 of both regions, worked out by hand below (cheaper
    than the straight push: the motion is split in two). A chain through regions that do not meet is
    infinite."""
    f0 = np.array([0.02, -0.25])                     # below face 0 (y = -0.1), finger radius 0.01
    around = {}
    for K in (2, 3):
        p = box_planner(free_knots=K, finger_weight=2.0)
        k = p.constants(np.zeros(3), np.array([0.1, 0.0, 0.2]))
        d = 0.25 - 0.1 - 0.01
        assert p.chain_bound([0], 0, f0, k) == pytest.approx(2.0 * d ** 2 / (K - 1), rel=1e-5)
        around[K] = p.chain_bound([0, 1], 1, f0, k)
    # K = 2: f0 -> c = (0.11, y_c), y_c <= -0.11 -> e = (0.11, y_e), y_e >= -0.1 on face 1: the optimum
    # y_e = -0.1, y_c = -0.175, cost 2 (0.09^2 + 2 0.075^2)
    assert around[2] == pytest.approx(2.0 * (0.09 ** 2 + 2 * 0.075 ** 2), rel=1e-5)
    assert around[3] < around[2]  # more knots split the same motion further
    assert p.chain_bound([0, 2], 2, f0, k) == math.inf  # opposite faces' regions do not meet


def test_cheapest_restrictions_match_solving_every_path():
    """The bounded search returns what one restriction per path gives, with fewer restriction solves."""
    from torchcontact.planners.gcs.relaxation import shortest_path_relaxation

    p = box_planner(ranked_paths=2)
    start, finger, goal = BOX_PLAN_PROBLEM
    cache = {}

    def restrict(path):
        if path not in cache:
            G, s, t, m, h, _ = p.build(start, finger, goal, path=list(path))
            cache[path] = (shortest_path_relaxation(G, s, t, cycle_cuts=False, tol_gap_abs=1e-7, tol_gap_rel=1e-7,
                                                    tol_feas=1e-7, direct_solve_method="qdldl"), m, h)
        return cache[path]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        every = p.one_push_paths(start, finger, goal, slack=None)
        skip = {tuple(every[0])}
        got, bound = p.cheapest_restrictions(start, finger, goal, None, 2, restrict, skip=skip)
        searched = len(cache)
        brute = sorted((restrict(tuple(q))[0]["value"], q) for q in every
                       if tuple(q) not in skip and restrict(tuple(q))[0]["value"] is not None)
    assert [v for v, _ in got] == pytest.approx([v for v, _ in brute[:2]], rel=1e-6)
    assert bound == pytest.approx(brute[0][0], rel=1e-6)  # the cheapest, found without solving every path
    assert searched < len(cache)


def test_tee_path_bound_is_the_cheapest_restriction_solved():
    """On the Tee (pair 1 of the benchmark), where several orders of the same regions reach a face: the
    bound is the cheapest restriction solved (orders skipped for rounding are solved where their chain
    bound is below it)."""
    from torchcontact.planners.gcs.relaxation import shortest_path_relaxation
    from torchcontact.tasks import load_task

    p = GCSPlanner.from_task(load_task("configs/tasks/push_tee.yaml"), GCSConfig())
    start, finger, goal = np.array([0.1377, 0.0262, 1.3668]), np.array([0.3333, 0.0681]), np.array([0.1895, -0.2984, 1.1228])
    kw = dict(tol_gap_abs=1e-7, tol_gap_rel=1e-7, tol_feas=1e-7, direct_solve_method="qdldl")
    cache = {}

    def restrict(path):
        if path not in cache:
            G, s, t, m, h, _ = p.build(start, finger, goal, path=list(path))
            cache[path] = (shortest_path_relaxation(G, s, t, cycle_cuts=False, **kw), m, h)
        return cache[path]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        best, bound = p.cheapest_restrictions(start, finger, goal, None, 3, restrict, kw=kw)
    solved = [info["value"] for info, _, _ in cache.values() if info["value"] is not None]
    # (before the skipped orders were solved, one of their chain bounds, 8 % lower, was the bound)
    assert bound == pytest.approx(min(solved), rel=1e-9) and bound <= best[0][0]


def test_chain_graph_holds_every_chain_and_bounds_the_tee_at_its_cheapest_restriction():
    """The chain graph (a vertex per simple chain of non-collision modes) has exactly the one-layer graph's
    one-push paths. On the Tee pair, where the subtour-cut graph's flow splits and re-joins round the free
    modes, its relaxation is far tighter, and still a bound: no path's restriction lies below it."""
    from torchcontact.planners.gcs.planner import _unchain

    assert _unchain(["source", "chain_4-3", "enter_3", "contact_3", "target"]) == \
        ["source", "free_4", "free_3", "contact_3", "target"]
    p = _tee_planner(contact_knots=4, lifted_rotations=False)  # (the restrictions' plain blocks)
    kw = dict(tol_gap_abs=1e-7, tol_gap_rel=1e-7, tol_feas=1e-7, direct_solve_method="qdldl")
    cache = {}

    def restrict(path):
        if path not in cache:
            G2, s2, t2, m, h, _ = p.build(*TEE_PAIR, path=list(path))
            cache[path] = (shortest_path_relaxation(G2, s2, t2, cycle_cuts=False, **kw), m, h)
        return cache[path]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        G, src, tgt, *_ = p.build(*TEE_PAIR, pin=True)
        subtour = shortest_path_relaxation(G, src, tgt, subtour_cuts=True, **kw)["value"]
        G, src, tgt, *_ = p.build(*TEE_PAIR, chains=True)
        info = shortest_path_relaxation(G, src, tgt, cycle_cuts=False, **kw)
        _, bound = p.cheapest_restrictions(*TEE_PAIR, None, 1, restrict, kw=kw)
        every = p.one_push_paths(*TEE_PAIR, slack=None)
        with pytest.raises(ValueError, match="one-layer"):
            p.build(*TEE_PAIR, path=["free_3", "contact_3"], chains=True)
    chains = {tuple(_unchain([v.name])) for v in G.vertices if v.name.startswith("chain_")}
    assert chains == {tuple(q[:-1]) for q in every}
    assert info["status"] in ("optimal", "optimal_inaccurate")
    assert info["value"] > 1.5 * subtour                         # (0.0109 against 0.0062)
    assert info["value"] <= bound * (1 + 2e-3)                   # the cheapest of every path's restriction
    assert info["value"] >= bound * (1 - 2e-2)                   # and here it is tight at that path


def test_chain_relaxation_adds_its_bound_and_paths_and_never_costs_more():
    """The chain graph is solved besides the subtour-cut graph: every path rounded without it is rounded
    with it, the bound does not fall, and the plan costs no more."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        off = box_planner(candidates=2, chain_relaxation=False).plan(*BOX_PLAN_PROBLEM)
        on = box_planner(candidates=2).plan(*BOX_PLAN_PROBLEM)
    assert on.success and off.success
    assert on.relaxed_cost >= off.relaxed_cost * (1 - 1e-4)
    assert {tuple(c["path"]) for c in off.candidates} <= {tuple(c["path"]) for c in on.candidates}
    assert not any(c["origin"] == "chains" for c in off.candidates)
    assert all(c["origin"] in ("flows", "tight", "chains", "ranked") for c in on.candidates)
    assert on.rounded_cost <= off.rounded_cost * (1 + 1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        alone = box_planner(candidates=2, subtour_bound=False).plan(*BOX_PLAN_PROBLEM)
    # the chain graph alone: the same bound (it is the higher one), no subtour-graph candidates
    assert alone.relaxed_cost == pytest.approx(on.relaxed_cost, rel=1e-6)
    assert not any(c["origin"] == "tight" for c in alone.candidates)


def test_lifted_turns_tighten_the_chain_graph_bound_below_a_plan():
    """The chain graph's bound with lifted turns (the default, through ``GCSPlanner.bound``) against the
    plain blocks, on a box pair of benchmarks/gcs_planar_pushing.py whose push turns 63 degrees (pair 3 of
    seed 0): higher by more than 5 % (0.0477 -> 0.0513), and still below a rounded plan of the pair (0.0549)."""
    from torchcontact.planners.gcs.planner import _relaxed_values
    from torchcontact.tasks import load_task

    pair = (np.array([-0.22543, 0.102375, 0.462409]), np.array([-0.026878, 0.07835]),
            np.array([0.069231, -0.069793, 1.562031]))
    task = load_task("configs/tasks/push_box.yaml")
    kw = dict(tol_gap_abs=1e-7, tol_gap_rel=1e-7, tol_feas=1e-7, direct_solve_method="qdldl")
    value = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = GCSPlanner.from_task(task, GCSConfig(lifted_rotations=False))
        G, src, tgt, *_ = p.build(*pair, pin=True, chains=True)
        info = shortest_path_relaxation(G, src, tgt, cycle_cuts=False, **kw)
        assert info["status"] in ("optimal", "optimal_inaccurate")
        value[False] = info["value"]
        # the planner's bound alone: its three relaxations, the chain graph (lifted) last and highest
        p = GCSPlanner.from_task(task, GCSConfig())
        b = p.bound(*pair)
        assert len(b["values"]) == 3 and all(st in ("optimal", "optimal_inaccurate") for st in b["statuses"])
        assert b["bound"] == max(b["values"]) == b["values"][-1] and b["time"] > 0
        value[True] = b["values"][-1]
        path = ["free_0", "free_1", "free_2", "contact_2"]
        G2, s2, t2, modes, h2, k = p.build(*pair, path=path)
        shortest_path_relaxation(G2, s2, t2, cycle_cuts=False, **kw)
        ms = [modes[n] for n in path]
        plan = p.round(ms, _relaxed_values(ms, h2), *pair[:3], None, k)
    assert plan["success"]
    assert value[True] > 1.05 * value[False]
    assert value[True] <= plan["cost"] * (1 + 2e-3)
