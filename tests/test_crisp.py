"""CRISP: derivatives against finite differences, known optima, the push box converging to a
feasible contact plan, batched = single solves, statuses for infeasible problems, bad input."""
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from torchcontact.dynamics.limit_surface import LimitSurface
from torchcontact.planners.crisp import CRISP, CRISPConfig, PolygonFaceNLP, PushBoxNLP, SDFPushNLP, TrajectoryNLP
from torchcontact.planners.crisp.nlp import SparsePattern, evaluate
from torchcontact.sdf import Box2D, Circle

D64 = torch.float64


class Integrator(TrajectoryNLP):
    """x' = x + dt u (1-D), u <= u_max, cost sum u^2 + w (x_N - goal)^2: a QP with a known optimum."""

    nx, nu, n_ineq = 1, 1, 1

    def __init__(self, dt=0.1, u_max=10.0, w=100.0):
        self.dt, self.u_max, self.w = dt, u_max, w

    def defect(self, s, p):
        x, u, xn = self.split(s)
        return xn - x - self.dt * u

    def inequalities(self, s, p):
        return self.u_max - self.split(s)[1]

    def stage_cost(self, s, p):
        return (self.split(s)[1] ** 2).sum(-1)

    def terminal_cost(self, x, p):
        return self.w * ((x - p["goal"]) ** 2).sum(-1)


def _box_nlp(dt=0.02):
    ls = LimitSurface(mass=1.0, friction=0.5, radius=math.hypot(0.5, 0.25), c=0.4, gravity=9.8)
    return PushBoxNLP((1.0, 0.5), ls, dt)


@pytest.mark.parametrize("make", [_box_nlp, lambda: SDFPushNLP(Circle(0.1), LimitSurface(1.0, 0.5, 0.1), 0.05),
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


def _cost_torch(nlp, z, x0, params):
    s = nlp.steps(z, x0)
    bp = {k: v[:, None] for k, v in params.items()}
    return (nlp.stage_cost(s, bp).sum(-1) + nlp.terminal_cost(s[:, -1, nlp.nx + nlp.nu:], params)).sum()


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
    nlp = _box_nlp(dt=0.05)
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


@pytest.mark.parametrize("qp", ["osqp", "proxsuite", "piqp"])
def test_other_qp_solvers_agree_on_a_small_problem(qp):
    nlp = Integrator()
    ref = CRISP(nlp, 6).solve(torch.zeros(1, 1), {"goal": torch.ones(1, 1)})
    other = CRISP(nlp, 6, CRISPConfig(qp_solver=qp)).solve(torch.zeros(1, 1), {"goal": torch.ones(1, 1)})
    assert other.status == ["converged"]
    assert torch.allclose(ref.z, other.z, atol=1e-4)


def test_crisp_mppi_reference_alignment_and_planners():
    from torchcontact.planners.crisp_mppi import crisp_tracking
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    # the tracking cost is zero on the reference and grows with the offset; contact only counts while active
    ref = torch.tensor([[[0.1, 0.0, 0.2], [0.2, 0.0, 0.3]]])
    pose, contact = crisp_tracking(ref, torch.zeros(1, 2, 2), ref, torch.ones(1, 2, 2), torch.tensor([[1.0, 0.0]]), 0.1)
    assert pose.max() < 1e-5 and abs(float(contact[0, 0]) - math.sqrt(2)) < 1e-5 and float(contact[0, 1]) == 0.0
    # in the body frame: the object at (1, 0) turned by pi/2, the pusher at world (1, 0.5) is body (0.5, 0)
    obj = torch.tensor([[[1.0, 0.0, math.pi / 2]]])
    _, on = crisp_tracking(obj, torch.tensor([[[1.0, 0.5]]]), obj, torch.tensor([[[0.5, 0.0]]]), torch.ones(1, 1), 0.1,
                           in_body=True)
    _, off = crisp_tracking(obj, torch.tensor([[[1.5, 0.0]]]), obj, torch.tensor([[[0.5, 0.0]]]), torch.ones(1, 1), 0.1,
                            in_body=True)
    assert float(on) < 1e-5 and abs(float(off) - math.sqrt(0.5)) < 1e-5

    task = load_task("configs/tasks/push_box.yaml")
    # synchronous, uncapped re-plans (the shipped config solves them in the background)
    cfg = load_planner_config("crisp-mppi", ["crisp.horizon=12", "crisp.dt=0.25", "crisp.replan_min=0", "mppi.num_samples=64",
                                             "mppi.iterations=1", "crisp.replan_async=false",
                                             "crisp.replan_iterations=null", "crisp.window_waits=false"])
    planner = make_planner(task, cfg)
    planner.reset(2, [0, 1])
    state = torch.tensor([task.start_state()] * 2)
    state[1, 1] += 0.01
    goal = torch.tensor([task.goal] * 2)
    u = planner.act(state, goal)
    ref = planner.reference
    assert u.shape == (2, 2) and torch.isfinite(u).all() and ref.last_status == ["converged", "converged"]
    assert ref.planned.all()  # CRISP always gives a reference (the planner keeps J_CRISP on)
    # the plan starts at the current pose, ends near the goal, and is time-aligned: the window starts one step on
    assert torch.allclose(ref.obj[:, 0], state[:, :3].double(), atol=1e-9)
    # (from 0.32 m away; CRISP finds local optima, 1-5 cm short or past the goal here)
    assert (ref.obj[:, -1, :2] - goal[:, :2].double()).norm(dim=-1).max() < 0.06
    # the pusher starts centimetres from the planned contact: the plan's clock waits for it
    assert (ref.age == 0).all() and (ref.since == 1).all()
    win = ref.window(4, task.dt, torch.float64, "cpu")
    assert torch.allclose(win["crisp_obj"][:, 0], ref._at(torch.full((2, 1), task.dt, dtype=torch.float64))[0][:, 0])
    assert not ref.ever_engaged.any()
    # the pushers start behind the box, on the plan's side: nothing blocks the way to the contact
    assert not ref.blocked.any()
    far = state.clone()
    far[:, 3] = -far[:, 3]  # the pushers moved to the far side: the box stands in the way
    ref.update(far, goal, task.dt)
    assert ref.blocked.all()
    ref.update(state, goal, task.dt)
    near = state.clone()
    near[:, 3:5] = ref.contact[:, 0].float()
    planner.act(near, goal)
    assert (ref.age == 1).all()
    assert ref.ever_engaged.all()  # at the planned contact while the plan pushes: the latch is set
    # planned pushes sit on the object's surface, one pusher radius out
    act = ref.active > 0
    assert act.any()
    th = ref.obj[:, :-1, 2]
    from torchcontact.geometry import rotate2d

    q_body = rotate2d(ref.contact - ref.obj[:, :-1, :2], torch.cos(th), -torch.sin(th))
    phi = planner.model.sdf(q_body)
    assert (phi[act] - planner.model.pusher.radius).abs().max() < 2e-3
    # no re-plan while on the plan; a drifted object triggers one, warm-started
    n = ref.plans
    planner.act(state, goal)
    assert ref.plans == n
    state[:, 0] += 0.05
    planner.act(state, goal)
    assert ref.plans == n + 2 and ref.last_status == ["converged", "converged"]
    ik = make_planner(task, load_planner_config("crisp-ik", ["crisp.horizon=8", "crisp.dt=0.2"]))
    ik.reset(1)
    v = ik.act(state[:1], goal[:1])
    assert v.shape == (1, 2) and float(v.norm()) <= task.robot.max_speed + 1e-6


def test_push_box_dynamics_is_the_face_model_of_the_dynamics_module():
    from torchcontact.dynamics.object_models import face_model_step, sdf_normal_model_step

    nlp = _box_nlp()
    s = torch.randn(50, 12, dtype=D64)
    x, u, xn = nlp.split(s)
    assert torch.allclose(nlp.defect(s, {}), xn - face_model_step(x, u, nlp.ls, nlp.dt))
    circ = SDFPushNLP(Circle(0.1), LimitSurface(1.0, 0.5, 0.1), 0.05)
    s = torch.randn(50, 9, dtype=D64) * 0.1
    x, u, xn = circ.split(s)
    assert torch.allclose(circ.defect(s, {}), xn - sdf_normal_model_step(x, u, Circle(0.1), circ.ls, 0.05))


def test_face_rows_are_crisps_written_out_formulas_to_the_bit():
    """The push box's and the polygon's rows, and their rotation, are computed with selection matrices
    (fewer ops to differentiate); they must stay CRISP's formulas written out, row by row."""
    g = torch.Generator().manual_seed(3)
    nlp = _box_nlp()
    s = torch.randn(7, 5, 12, dtype=D64, generator=g)
    x, u, xn = nlp.split(s)
    cx, cy, lam = u[..., 0], u[..., 1], u[..., 2:]
    mag = lam * torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=D64)
    gap = torch.stack((cy + nlp.b, cx + nlp.a, nlp.b - cy, nlp.a - cx), -1)
    excl = torch.stack([-mag[..., i] * mag[..., j] for i in range(4) for j in range(i + 1, 4)], -1)
    assert torch.equal(nlp.inequalities(s, {}), torch.cat((mag, gap, -mag * gap, excl), -1))
    fx, fy = lam[..., 1] + lam[..., 3], lam[..., 0] + lam[..., 2]
    c, sn = torch.cos(x[..., 2]), torch.sin(x[..., 2])
    step = torch.stack((c * fx - sn * fy, sn * fx + c * fy, (cx * fy - cy * fx) / nlp.ls.rho), -1) / nlp.ls.f_max
    assert torch.equal(nlp.defect(s, {}), xn - (x + nlp.dt * step))
    assert torch.equal(nlp.stage_cost(s, {}), nlp.w_force * (lam ** 2).sum(-1))
    tee = PolygonFaceNLP([[0, 0], [0.2, 0], [0.2, 0.1], [0.1, 0.1], [0.1, 0.2], [0, 0.2]],
                         LimitSurface(1.0, 0.5, 0.2), 0.05)
    s = torch.randn(4, 3, 3 + tee.nu + 3, dtype=D64, generator=g)
    lam = tee.split(s)[1][..., 2:]
    rows = tee.inequalities(s, {})
    pairs = [(i, j) for i in range(6) for j in range(i + 1, 6)]
    assert rows.shape[-1] == 5 * 6 + len(pairs)
    assert torch.equal(rows[..., 30:], torch.stack([-lam[..., i] * lam[..., j] for i, j in pairs], -1))


def test_sdf_model_plans_the_pull_circle_from_behind():
    # the goal is on the pusher's side: the plan must push from the far side of the disk
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, CRISPReference
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/pull_circle.yaml")
    ref = CRISPReference(task, CRISPPlanConfig(), task.model())
    ref.reset(1)
    state = torch.tensor([task.start_state()], dtype=D64)
    goal = torch.tensor([task.goal], dtype=D64)
    ref.update(state, goal, task.dt)
    assert ref.last_status == ["converged"]
    assert (ref.obj[0, -1, :2] - goal[0, :2]).norm() < 0.01
    pushing = ref.active[0] > 0
    assert pushing.any() and (ref.contact[0, pushing, 0] > ref.obj[0, :-1][pushing, 0]).all()


def test_path_guess_follows_the_path_with_pushes_along_it():
    nlp = _box_nlp(dt=0.1)
    N = 4
    # +x, +x, +y in the world unturned, then +y turned a quarter (the object's own +x)
    xy = torch.tensor([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.2, 0.1], [0.2, 0.2]], dtype=D64)
    th = torch.tensor([0.0, 0.0, 0.0, math.pi / 2, math.pi / 2], dtype=D64)
    path = torch.cat((xy, th[:, None]), -1)[None]
    w = nlp.path_guess(path).reshape(1, N, -1)
    assert torch.allclose(w[..., nlp.nu:], path[:, 1:])
    fb = nlp.forces(w[..., :nlp.nu])[0][0]  # the body-frame force of each step's control
    along = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0]], dtype=D64)
    assert (torch.nn.functional.cosine_similarity(fb, along, dim=-1) > 0.99).all()


def test_detours_go_round_the_first_obstacle_on_the_line_and_the_best_plan_is_kept():
    from torchcontact.planners.crisp.solver import CRISPResult
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, CRISPReference
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_cube_with_cube.yaml")  # a circle r 4 cm at (0.18, 0.1), a box at (0.2, -0.12)
    ref = CRISPReference(task, CRISPPlanConfig(detour_clearance=0.02), task.model())
    r_obj, r_obs = ref._object_radius, ref._obstacle_radii
    assert r_obj == pytest.approx(0.04 * math.sqrt(2), abs=1e-3) and float(r_obs[0]) == pytest.approx(0.04, abs=1e-3)
    obstacles = ref.obstacle_poses[None].expand(4, -1, -1)
    goal = torch.tensor([[0.36, 0.2, 0.0],    # through the circle
                         [0.36, 0.2, 0.0],    # the same, but not started from the straight guess
                         [0.35, 0.0, 0.0],    # between the two: clear
                         [0.08, 0.05, 0.0]],  # stops short of the circle
                        dtype=D64)
    straight = torch.tensor([True, False, True, True])
    owner, z = ref._detours(goal, obstacles, straight)
    assert owner.tolist() == [0, 0]
    states = z.reshape(2, ref.cfg.horizon, -1)[..., ref.nlp.nu:]
    assert torch.allclose(states[:, -1], goal[0].expand(2, -1))
    # the waypoint: the circle's centre moved sideways by both radii and the clearance, either way
    e = goal[0, :2] / goal[0, :2].norm()
    n = torch.stack((-e[1], e[0]))
    side = ((states[..., :2] - ref.obstacle_poses[0, :2]) @ n)
    far = side.abs().amax(-1)
    assert far.tolist() == pytest.approx([float(r_obj + r_obs[0] + 0.02)] * 2, abs=0.02)
    assert side[0].amax() > 0.1 and side[1].amin() < -0.1  # one left, one right
    # the best of each problem's plans: the feasible one of least cost, the straight one on a tie
    res = CRISPResult(z=torch.arange(5.0)[:, None], states=torch.zeros(5, 2, 3), controls=torch.zeros(5, 1, 6),
                      status=["penalty_maxed", "converged", "converged", "converged", "converged"],
                      iterations=[1, 2, 3, 4, 5], merit_history=[[]] * 5, max_violation=[1e-6, 1e-7, 0.5, 1e-7, 1e-7],
                      cost=[4.0, 1.0, 0.1, 0.5, 1.0], time=[0.0] * 5, penalties=(np.arange(5)[:, None], np.zeros((5, 1))))
    best = ref._best(res, torch.tensor([0, 1, 0, 0, 1]), 2)
    assert best.z[:, 0].tolist() == [3.0, 1.0] and best.iterations == [4, 2] and best.penalties[0][:, 0].tolist() == [3, 1]
    with pytest.raises(ValueError, match="detour_clearance"):
        CRISPReference(task, CRISPPlanConfig(detour_clearance=-0.01), task.model())


def test_crisp_mppi_plans_keep_j_sdf_s_obstacle_clearance():
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_cube_with_cube.yaml")
    p = make_planner(task, load_planner_config("crisp-mppi", ["costs.d_safe=0.03"]))
    assert p.plan_cfg.obstacle_margin == 0.03 and p.reference.nlp.obstacle_margin == 0.03
    p = make_planner(task, load_planner_config("crisp-mppi", ["costs.d_safe=0.03", "crisp.obstacle_margin=0.01"]))
    assert p.reference.nlp.obstacle_margin == 0.01


def test_with_obstacles_settings_apply_to_scenes_with_obstacles_only():
    from torchcontact.config import ConfigError
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    cube, box = load_task("configs/tasks/push_cube_with_cube.yaml"), load_task("configs/tasks/push_box.yaml")
    with_obs, plain = make_planner(cube, load_planner_config("crisp-mppi")), make_planner(box, load_planner_config("crisp-mppi"))
    assert (with_obs.plan_cfg.stall_replans, with_obs.plan_cfg.window_waits, with_obs.plan_cfg.goal_while_waiting) == (1, True, False)
    assert (plain.plan_cfg.stall_replans, plain.plan_cfg.window_waits, plain.plan_cfg.goal_while_waiting) == (0, True, False)
    # a with_obstacles setting wins over the same setting outside it, in scenes with obstacles only
    over = ["crisp.window_waits=false", "crisp.with_obstacles.window_waits=true"]
    assert make_planner(cube, load_planner_config("crisp-mppi", over)).plan_cfg.window_waits
    assert not make_planner(box, load_planner_config("crisp-mppi", over)).plan_cfg.window_waits
    with pytest.raises(ConfigError, match="with_obstacles"):
        make_planner(cube, load_planner_config("crisp-mppi", ["crisp.with_obstacles=3"]))


def test_a_goal_behind_an_obstacle_is_planned_round_it():
    # from the straight push CRISP stops in front of the obstacle (penalty maxed, 25 cm short); the
    # detours' plans reach the goal, clear of both obstacles
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, CRISPReference
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_cube_with_cube.yaml")
    goal = torch.tensor([[0.2832, 0.2057, 0.0]], dtype=D64)  # the task's goal turned 36 degrees: behind the circle
    state = torch.tensor([task.start_state()], dtype=D64)
    ends = {}
    for clearance in (0.02, None):
        ref = CRISPReference(task, CRISPPlanConfig(detour_clearance=clearance), task.model())
        ref.reset(1)
        ref.update(state, goal, task.dt)
        ends[clearance] = float((ref.obj[0, -1, :2] - goal[0, :2]).norm())
        if clearance is not None:
            assert ref.last_status == ["converged"]
            for ob in task.obstacles:
                pose = torch.tensor(ob.pose, dtype=D64)
                assert _clearance(ref.obj[0], task.object.sdf(), ob.sdf(), pose) > 0.01 - 3e-3
    assert ends[0.02] < 0.005 and ends[None] > 0.1


def test_penalties_carry_over_to_a_re_solve():
    nlp = _box_nlp(dt=0.05)
    solver = CRISP(nlp, 20)
    goal = {"goal": torch.tensor([[0.6, 0.2, 0.8]], dtype=D64)}
    first = solver.solve(torch.zeros(1, 3), goal)
    mu_eq, mu_in = first.penalties
    assert mu_eq.shape == (1, 20 * 3) and mu_in.shape == (1, 20 * 18) and mu_eq.max() > 10  # rounds happened
    again = solver.solve(torch.zeros(1, 3), goal, z0=first.z, penalties=first.penalties)
    assert again.status == ["converged"] and again.iterations[0] < first.iterations[0]
    with pytest.raises(ValueError, match="penalties must be finite arrays"):
        solver.solve(torch.zeros(1, 3), goal, penalties=(mu_eq[:, :5], mu_in))


def _hybrid_case(**cfg):
    """A hybrid objective on the push box and random rollouts of 2 problems: the first under its
    plan (crisp_on 1), the second handed over (crisp_on 0). -> (hybrid terms, J_SDF terms)."""
    from torchcontact.planners.costs import PushingObjective
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, HybridObjective
    from torchcontact.tasks import load_task

    sdf_obj = PushingObjective(load_task("configs/tasks/push_box.yaml").model())
    hyb = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5, **cfg))
    states = torch.randn(2, 4, 6, 5) * 0.05
    controls = torch.randn(2, 4, 5, 2) * 0.1
    ctx = {"goal": torch.tensor([[[0.3, 0.1, 0.5]], [[0.2, 0.0, 0.0]]]),
           "crisp_obj": torch.zeros(2, 1, 5, 3), "crisp_contact": torch.zeros(2, 1, 5, 2),
           "crisp_active": torch.ones(2, 1, 5), "crisp_on": torch.tensor([[1.0], [0.0]])}
    return hyb(states, controls, ctx), sdf_obj(states, controls, ctx)


def test_hybrid_objective_hands_over_to_the_sdf_terms_near_the_goal():
    h, s = _hybrid_case(approach_under_plan=True)
    for k in s:
        assert torch.allclose(h[k][0], 0.5 * s[k][0]) and torch.allclose(h[k][1], s[k][1])
    assert (h["crisp_track"][0] > 0).all() and (h["crisp_track"][1] == 0).all()


def test_goal_term_can_wait_for_the_pusher_to_reach_the_plan():
    # problem 0 under its plan with the pusher on its way: no goal term; problem 1 under its plan and
    # engaged: the goal term at (1 - alpha)
    from torchcontact.planners.costs import PushingObjective
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, HybridObjective
    from torchcontact.tasks import load_task

    sdf_obj = PushingObjective(load_task("configs/tasks/push_box.yaml").model())
    states = torch.randn(2, 4, 6, 5) * 0.05
    controls = torch.randn(2, 4, 5, 2) * 0.1
    ctx = {"goal": torch.tensor([[[0.3, 0.1, 0.5]], [[0.2, 0.0, 0.0]]]), "crisp_on": torch.ones(2, 1),
           "crisp_waiting": torch.tensor([[1.0], [0.0]])}
    plain = sdf_obj(states, controls, ctx)
    waits = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5, goal_while_waiting=False))(states, controls, ctx)
    assert (waits["goal"][0] == 0).all() and torch.allclose(waits["goal"][1], 0.5 * plain["goal"][1])
    assert torch.allclose(waits["reach"], 0.5 * plain["reach"])  # the other terms as before
    on = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5))(states, controls, ctx)
    assert torch.allclose(on["goal"], 0.5 * plain["goal"])
    ctx["crisp_on"] = torch.tensor([[0.0], [1.0]])  # handed over: J_SDF's goal term, whatever the pusher does
    off = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5, goal_while_waiting=False))(states, controls, ctx)
    assert torch.allclose(off["goal"][0], plain["goal"][0])


def test_approach_term_can_wait_for_the_handover():
    h, s = _hybrid_case(approach_under_plan=False)
    assert (h["approach"][0] == 0).all() and torch.allclose(h["approach"][1], s["approach"][1])
    assert (s["approach"][0] > 0).all()


def test_a_near_goal_is_planned_from_a_push_not_from_zero():
    # from zero forces and an interior contact CRISP stops at once (a stationary point); the
    # reference starts such plans from a push behind the object
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, CRISPReference
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    ref = CRISPReference(task, CRISPPlanConfig(), task.model())
    ref.reset(2)
    goal = torch.tensor([task.goal] * 2, dtype=D64)
    x = goal.clone()
    x[0, 0] -= 0.035
    x[1, 1] -= 0.035
    state = torch.cat((x, x[:, :2] - torch.tensor([[0.1, 0.0], [0.0, 0.1]], dtype=D64)), -1)
    ref.update(state, goal, task.dt)
    assert (ref.active.sum(-1) > 0).all()
    assert ((ref.obj[:, -1, :2] - goal[:, :2]).norm(dim=-1) < 0.015).all()
    z = torch.zeros(2, 30 * (ref.nlp.nu + 3), dtype=D64)
    res = ref.solver.solve(torch.zeros(2, 3, dtype=D64), {"goal": torch.tensor([[0.035, 0, 0], [0, 0.035, 0]],
                                                                                dtype=D64)}, z0=z)
    assert (res.states[:, -1, :2].abs().max(-1).values < 1e-6).all()  # the all-zero start does not move


def test_goal_weight_scales_the_plan_cost_by_the_tolerance_and_brings_small_pushes_home():
    # CRISP's absolute 100 per m^2 barely pulls a 6 cm cube 2 cm: the plan stops short; the same
    # weight per tolerance squared reaches the goal
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, object_nlp
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/xarm6_push_cube.yaml")
    tol = task.tolerance
    nlp = object_nlp(task, CRISPPlanConfig(goal_weight=4.0))
    assert nlp.w_goal == pytest.approx(4.0 / tol.position ** 2)
    assert nlp.w_theta == pytest.approx(4.0 / tol.orientation ** 2)
    assert object_nlp(task, CRISPPlanConfig()).w_goal == 100.0
    with pytest.raises(ValueError, match="goal_weight"):
        object_nlp(task, CRISPPlanConfig(goal_weight=0.0))
    goal = torch.tensor([[0.02 * math.cos(0.5), 0.02 * math.sin(0.5), 0.0]], dtype=D64)
    ends = {}
    for gw in (None, 4.0):
        nlp = object_nlp(task, CRISPPlanConfig(goal_weight=gw))
        res = CRISP(nlp, 30).solve(torch.zeros(1, 3, dtype=D64), {"goal": goal}, z0=nlp.initial_guess(goal, 30))
        ends[gw] = float((res.states[0, -1, :2] - goal[0, :2]).norm())
        # both end penalty-maxed: the cube's rotation rate, tau / (mu m g (c r)^2), makes the heading's
        # defect 1e4 times more sensitive to the contact than on CRISP's 1 m box
        assert res.max_violation[0] < 1e-3
    assert ends[4.0] < 0.1 * tol.position
    assert ends[4.0] < ends[None]


def test_approach_term_guides_the_pusher_until_it_engages():
    """'until_engaged': the approach term stays on for a problem whose pusher has not reached the
    plan's contact, and is off for one that has (both under their plan)."""
    from torchcontact.planners.costs import PushingObjective
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, HybridObjective
    from torchcontact.tasks import load_task

    sdf_obj = PushingObjective(load_task("configs/tasks/push_box.yaml").model())
    hyb = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5, approach_under_plan="until_engaged"))
    states = torch.randn(2, 4, 6, 5) * 0.05
    controls = torch.randn(2, 4, 5, 2) * 0.1
    ctx = {"goal": torch.tensor([[[0.3, 0.1, 0.5]], [[0.2, 0.0, 0.0]]]),
           "crisp_obj": torch.zeros(2, 1, 5, 3), "crisp_contact": torch.zeros(2, 1, 5, 2),
           "crisp_active": torch.ones(2, 1, 5), "crisp_on": torch.ones(2, 1),
           "crisp_engaged": torch.tensor([[0.0], [1.0]])}
    h, s = hyb(states, controls, ctx), sdf_obj(states, controls, ctx)
    assert torch.allclose(h["approach"][0], 0.5 * s["approach"][0]) and (s["approach"][0] > 0).all()
    assert (h["approach"][1] == 0).all()
    hyb = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5, approach_under_plan="when_blocked"))
    point = torch.tensor([[[-0.06, 0.0]], [[0.0, 0.06]]])
    h = hyb(states, controls, {**ctx, "crisp_blocked": torch.tensor([[1.0], [0.0]]), "crisp_contact_body": point})
    # blocked: routed to the plan's contact (not J_SDF's pushing point); not blocked: off
    routed = sdf_obj.approach_to(states, ctx["goal"], point)
    assert torch.allclose(h["approach"][0], 0.5 * routed[0]) and not torch.allclose(routed[0], s["approach"][0])
    assert (h["approach"][1] == 0).all()
    with pytest.raises(ValueError, match="approach_under_plan"):
        HybridObjective(sdf_obj, CRISPPlanConfig(approach_under_plan="sometimes"))


def test_crisp_mppi_asynchronous_replan_is_taken_up_after_its_delay():
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    base = ["crisp.horizon=12", "crisp.dt=0.25", "crisp.replan_min=0", "crisp.replan_every=2", "mppi.num_samples=32",
            "mppi.iterations=1", "crisp.replan_iterations=4"]

    def run(extra):
        planner = make_planner(task, load_planner_config("crisp-mppi", base + extra))
        planner.reset(2, [0, 1])
        ref = planner.reference
        x = torch.tensor([task.start_state()] * 2)
        x[1, 1] += 0.01
        goal = torch.tensor([task.goal] * 2)
        plans, objs, us = [], [], []
        for k in range(10):
            if k == 2:  # the object is knocked 5 mm before the re-plan is asked for: it must differ
                x[:, 0] += 0.005
            u = planner.act(x, goal)
            us.append(u)
            plans.append(ref.plans)
            objs.append(ref.obj.clone())
            x = planner.model.step(x, u)
        return plans, objs, us, ref

    # the first plan is solved at once; a re-plan asked at step 2 (the plan is 2 steps old) runs in the
    # background while the old plan stays in force, and is taken up at step 2 + 3
    plans, objs, us, ref = run(["crisp.replan_async=true", "crisp.replan_delay=3"])
    assert plans[:6] == [2, 2, 2, 2, 2, 4]
    for k in (3, 4):
        assert torch.equal(objs[k], objs[2])
    assert not torch.equal(objs[5], objs[4])
    # taken up, it is as old as the steps since it was asked for (3): the next one is asked for at the
    # next step (6) and taken up at 9
    assert plans[6:] == [4, 4, 4, 6]
    # the same run again: the same actions, however long the solves took
    plans2, _, us2, _ = run(["crisp.replan_async=true", "crisp.replan_delay=3"])
    assert plans2 == plans and all(torch.equal(a, b) for a, b in zip(us, us2))
    # the synchronous loop re-plans at step 2 itself
    plans_sync, _, _, _ = run(["crisp.replan_async=false"])
    assert plans_sync[:3] == [2, 2, 4]
    ref.reset(2)  # nothing pending any more
    assert ref._jobs == []
    with pytest.raises(ValueError, match="replan_delay"):
        make_planner(task, load_planner_config("crisp-mppi", ["crisp.replan_async=true", "crisp.replan_delay=0"]))
    with pytest.raises(ValueError, match="replan_iterations"):
        make_planner(task, load_planner_config("crisp-mppi", ["crisp.replan_iterations=0"]))


def test_queued_replans_keep_each_problem_as_it_is_alone():
    """With ``replan_queue`` a problem's asynchronous re-plans are asked for when it needs them, whatever
    the batch's other problems have pending: its plans and actions in a batch are those it gets alone.
    Without, its re-plan waits for another problem's to be taken up, and the batch changes its loop."""
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    base = ["crisp.horizon=12", "crisp.dt=0.25", "crisp.replan_min=0", "crisp.replan_every=4", "mppi.num_samples=32",
            "mppi.iterations=1", "crisp.replan_iterations=4", "crisp.replan_async=true", "crisp.replan_delay=5"]

    def run(queue: bool, rows):
        planner = make_planner(task, load_planner_config("crisp-mppi", base + [f"crisp.replan_queue={queue}"]))
        planner.reset(len(rows), rows)  # each problem's MPPI seed is its row's
        ref = planner.reference
        x = torch.tensor([task.start_state()] * len(rows))
        x[:, 1] += 0.01 * torch.tensor(rows)
        goal = torch.tensor([task.goal] * len(rows))
        us, objs, jobs = [], [], []
        for k in range(32):
            if k == 1:  # problem 1's object is knocked 4 cm: it asks for a re-plan at once
                x[torch.tensor(rows) == 1, 1] += 0.04
            u = planner.act(x, goal)
            us.append(u[0])
            objs.append(ref.obj[0].clone())
            jobs.append(len(ref._jobs))
            x = planner.model.step(x, u)
        return torch.stack(us), torch.stack(objs), jobs

    u_alone, obj_alone, _ = run(True, [0])
    u_batch, obj_batch, jobs = run(True, [0, 1])
    assert max(jobs) == 2  # both problems' re-plans pending at once
    assert torch.equal(obj_batch, obj_alone) and torch.equal(u_batch, u_alone)
    # one re-plan at a time: problem 0's waits for problem 1's, and its plans and actions change
    u_one, obj_one, jobs = run(False, [0, 1])
    assert max(jobs) == 1
    assert not torch.equal(obj_one, obj_alone) and not torch.equal(u_one, u_alone)
    # (alone the two rules are the same)
    u_single, _, _ = run(False, [0])
    assert torch.equal(u_single, u_alone)


def test_crisp_iteration_limit_per_solve():
    nlp = _box_nlp(dt=0.1)
    solver = CRISP(nlp, 6)
    x0 = torch.zeros(2, 3, dtype=D64)
    goal = torch.tensor([[0.3, 0.0, 0.0], [0.2, 0.1, 0.3]], dtype=D64)
    res = solver.solve(x0, {"goal": goal}, max_iterations=2)
    assert res.iterations == [2] * len(res.iterations) and set(res.status) == {"iteration_limit"}
    with pytest.raises(ValueError, match="max_iterations"):
        solver.solve(x0, {"goal": goal}, max_iterations=0)


def _clearance(states, obj_sdf, obs_sdf, obs_pose, n=128):
    """Smallest distance (m) from the object's boundary at every knot to an obstacle, densely sampled."""
    pts = obj_sdf.boundary_points(n).double()
    c, s = torch.cos(states[..., 2]), torch.sin(states[..., 2])
    wx = states[..., None, 0] + c[..., None] * pts[:, 0] - s[..., None] * pts[:, 1]
    wy = states[..., None, 1] + s[..., None] * pts[:, 0] + c[..., None] * pts[:, 1]
    loc = torch.stack((wx - obs_pose[0], wy - obs_pose[1]), -1)
    return float(obs_sdf(loc).min())


def test_crisp_plan_keeps_clear_of_obstacles():
    from torchcontact.sdf import Box2D

    ls = LimitSurface(mass=0.5, friction=0.5, radius=0.07, c=0.6)
    obj, obs = Box2D((0.1, 0.1)), Circle(0.03)
    pose = torch.tensor([[[0.15, 0.065, 0.0]]], dtype=D64)
    goal = torch.tensor([[0.3, 0.0, 0.0]], dtype=D64)
    x0 = torch.zeros(1, 3, dtype=D64)

    def plan(with_obstacle):
        nlp = PushBoxNLP((0.1, 0.1), ls, 0.1, max_force=0.5 * ls.f_max, rotation="limit_surface")
        params = {"goal": goal}
        if with_obstacle:
            nlp.set_obstacles(obj, [obs], margin=0.01)
            params["obstacles"] = pose[0][None]
        res = CRISP(nlp, 15).solve(x0, params, z0=nlp.initial_guess(goal, 15))
        return nlp, res

    nlp, res = plan(True)
    assert nlp.n_ineq == 22 + 16  # 18 contact rows, 4 force bounds; 8 object points against the circle, 8 circle points against the box
    # the rows: the clearance minus the margin, negative for a pose that overlaps the obstacle
    s = torch.zeros(1, 1, 9 + 3, dtype=D64)
    s[..., 9:] = torch.tensor([0.15, 0.0, 0.0])  # the box straight under the circle: 1.5 cm overlap
    rows = nlp.inequalities(s, {"obstacles": pose})[..., 22:]
    assert float(rows.min()) == pytest.approx(-0.015 - 0.01, abs=2e-3)
    with pytest.raises(ValueError, match="obstacles"):
        nlp.inequalities(s, {})
    # the planned box keeps (about) the margin at every knot, where the plan without it runs through
    assert res.max_violation[0] < 1e-3
    assert _clearance(res.states[0], obj, obs, pose[0, 0]) > 0.01 - 3e-3
    _, free = plan(False)
    assert _clearance(free.states[0], obj, obs, pose[0, 0]) < 0.0


def test_obstacle_rows_jacobian_matches_finite_differences():
    from torchcontact.sdf import Box2D

    nlp = SDFPushNLP(Circle(0.05), LimitSurface(0.5, 0.5, 0.05), 0.1)
    nlp.set_obstacles(Circle(0.05), [Box2D((0.06, 0.04)), Circle(0.03)], margin=0.01)
    N = 3
    pat = SparsePattern(N, nlp.nx, nlp.nu, nlp.n_ineq)
    g = torch.Generator().manual_seed(1)
    z = torch.rand(1, pat.n, generator=g, dtype=D64) * 0.1
    x0 = torch.tensor([[0.0, 0.0, 0.1]], dtype=D64)
    params = {"goal": torch.tensor([[0.3, 0.0, 0.0]], dtype=D64),
              "obstacles": torch.tensor([[[0.12, 0.05, 0.4], [0.1, -0.09, 0.0]]], dtype=D64)}
    ev = evaluate(nlp, z, x0, params, derivatives=True)
    Ain = SparsePattern.assemble(pat.inq, ev.jac_in[0]).toarray()
    fd = np.zeros_like(Ain)
    for j in range(pat.n):
        dz = torch.zeros_like(z)
        dz[0, j] = 1e-6
        a, b = (evaluate(nlp, z + s * dz, x0, params, derivatives=False) for s in (1, -1))
        fd[:, j] = (a.c_in[0] - b.c_in[0]) / 2e-6
    assert nlp.n_ineq == 3 + 2 * 8 + 2 * 8
    assert np.allclose(Ain, fd, atol=1e-5)


def test_crisp_reference_places_a_cube_pusher_by_its_reach():
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.geometry import rotate2d
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_cube_with_cube.yaml")
    p = make_planner(task, load_planner_config("crisp-mppi", ["crisp.horizon=10", "crisp.dt=0.2", "mppi.num_samples=16",
                                                             "mppi.iterations=1"]))
    p.reset(1)
    x = torch.tensor([[0.0, 0.0, 0.3, -0.1, 0.0]])
    ref = p.reference
    ref.update(x, torch.tensor([task.goal]), task.dt)
    act = ref.active[0] > 0
    assert act.any()
    # the planned centre of the (unturning) cube pusher sits its support off the face, not its disks' radius
    th = ref.obj[0, :-1, 2]
    phi, n = p.model.sdf.distance_and_normal(ref.contact_body[0])
    reach = p.model.pusher.support(-rotate2d(n, torch.cos(th), torch.sin(th)))
    assert (phi[act] - reach[act]).abs().max() < 3e-3 and float(reach[act].min()) >= 0.02 - 1e-9
    # the way to the planned contact passes 1.1 cm off a corner of the object: blocked for the cube
    # (half its reach: 1.2 cm), clear for a disk of the cube's disks' radius (0.5 cm)
    from torchcontact.dynamics import Pusher

    away = torch.tensor([-0.04, -0.04], dtype=torch.float64) - 0.011 / math.sqrt(2.0)
    along = torch.tensor([1.0, -1.0], dtype=torch.float64) / math.sqrt(2.0)
    ref.obj.zero_()
    ref.contact_body[0] = away + 0.05 * along
    ref.active.fill_(1.0)
    ref.age.zero_()
    ref.since.zero_()
    y = torch.zeros(1, 5)
    y[0, 3:5] = (away - 0.05 * along).float()
    ref.update(y, torch.tensor([task.goal]), task.dt)
    assert bool(ref.blocked[0])
    cube = p.model.pusher
    try:
        p.model.pusher = Pusher.disk(cube.radius)
        ref.update(y, torch.tensor([task.goal]), task.dt)
        assert not bool(ref.blocked[0])
    finally:
        p.model.pusher = cube


def _capture_context(planner) -> dict:
    """A dict that holds the context of the planner's latest MPPI command."""
    captured = {}
    orig = planner.mppi.command

    def spy(state, ctx, **kw):
        captured.update(ctx)
        return orig(state, ctx, **kw)

    planner.mppi.command = spy
    return captured


def test_crisp_mppi_hands_over_to_j_sdf_when_the_plan_stalls():
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    base = ["crisp.horizon=8", "crisp.dt=0.25", "mppi.num_samples=16", "mppi.iterations=1"]
    planner = make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.stall_steps=3",
                                                                          "crisp.stall_progress=0.01",
                                                                          "crisp.stall_replans=0"]))
    planner.reset(2, [0, 1])
    goal = torch.tensor([task.goal] * 2)
    x = torch.tensor([task.start_state()] * 2)
    seen = []
    for k in range(6):
        if k >= 2:  # problem 1 keeps approaching its goal by 2 cm per step, problem 0 stands still
            x[1, 0] += 0.02
        planner._track_progress(x, goal)
        seen.append(planner.stalled.tolist())
    # the first call sets the best error; three calls without 1 cm of progress latch the handover
    assert seen[2] == [False, False] and seen[3] == [True, False] and seen[5] == [True, False]
    # a latched problem has J_CRISP switched off in the hybrid reward, the other keeps it
    captured = _capture_context(planner)
    planner.act(x, goal)
    assert captured["crisp_on"].tolist() == [0.0, 1.0]
    # off (null): the planner never latches
    plain = make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.stall_steps=null"]))
    plain.reset(1)
    for _ in range(5):
        plain._track_progress(x[:1], goal[:1])
    assert not plain.stalled.any()


def test_j_sdf_idle_near_the_goal_gets_the_plan_back():
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    base = ["crisp.horizon=8", "crisp.dt=0.25", "mppi.num_samples=16", "mppi.iterations=1", "crisp.stall_steps=3",
            "crisp.stall_progress=0.01", "crisp.revive_progress=0.002", "crisp.stall_replans=0",
            "crisp.replan_async=false"]
    planner = make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.revivals=2"]))
    planner.reset(3, [0, 1, 2])
    ref = planner.reference
    goal = torch.tensor([task.goal] * 3)
    x = torch.tensor([task.start_state()] * 3)
    x[:, :3] = goal
    x[0, 0] -= 0.025  # inside the 3 cm handover, outside the 2 cm tolerance, idle: J_SDF's alone
    x[1, 0] -= 0.01   # inside the tolerance
    x[2, 0] -= 0.029  # near and outside too, but closing in by 1.5 mm a step: slow, not idle
    x[:, 3:5] = x[:, :2] - torch.tensor([0.1, 0.0])
    captured = _capture_context(planner)
    planner.act(x, goal)  # first plans (this counts one step of progress)
    assert captured["crisp_on"].tolist() == [0.0, 0.0, 0.0]
    seen = []
    for k in range(15):
        x[2, 0] += 0.0015
        planner._track_progress(x, goal)
        seen.append((planner.revived.tolist(), planner.stalled.tolist(), int(ref.age[0]) >= 10 ** 8))
    # 3 calls idle: problem 0 gets a fresh plan and J_CRISP back; 3 more without progress and it is
    # latched to J_SDF; near the goal and idle again, a second revival (``revivals: 2``), then no more
    assert seen[1][0] == [False, False, False] and seen[2] == ([True, False, False], [False, False, False], True)
    assert seen[5][:2] == ([False, False, False], [True, False, False])
    assert seen[8][:2] == ([True, False, False], [True, False, False])
    assert seen[11][0] == [False, False, False] and seen[14][0] == [False, False, False]
    assert planner.revivals.tolist() == [2, 0, 0]  # problem 1 inside the tolerance, problem 2 moving
    planner._reset_progress(3)
    for _ in range(4):  # the best error, then 3 idle
        planner._track_progress(x, goal)
    assert planner.revived.tolist() == [True, False, False]
    planner.act(x, goal)  # the fresh plan, and J_CRISP on near the goal for the revived problem
    assert captured["crisp_on"].tolist() == [1.0, 0.0, 0.0] and int(ref.age[0]) < 10 ** 8
    # without revivals a stall near the goal latches the handover, as it always did
    plain = make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.revivals=0"]))
    plain.reset(3, [0, 1, 2])
    for _ in range(4):
        plain._track_progress(x, goal)
    assert plain.stalled.tolist() == [True, True, True] and not plain.revived.any()
    with pytest.raises(ValueError, match="revivals"):
        make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.revivals=-1"]))
    with pytest.raises(ValueError, match="revive_progress"):
        make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.revive_progress=-0.1"]))


def test_the_window_waits_for_the_pusher_to_reach_the_contact():
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, CRISPReference
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    state = torch.tensor([task.start_state()] * 2, dtype=D64)
    goal = torch.tensor([task.goal] * 2, dtype=D64)
    windows = {}
    for waits in (False, True, 2.0):  # 2.0: window_wait_factor, twice the straight trip
        cfg = CRISPPlanConfig(window_waits=bool(waits), window_wait_factor=float(waits) if waits is not True else 1.0)
        ref = CRISPReference(task, cfg, task.model())
        ref.reset(2)
        ref.update(state, goal, task.dt)          # plan
        _, q, _ = ref._at(torch.zeros(2, 1, dtype=D64))
        far = state.clone()
        far[0, 3:5] = q[0, 0] + torch.tensor([0.0, -0.3 - 0.02], dtype=D64)  # 30 cm beyond the engage distance
        far[1, 3:5] = q[1, 0]                                                  # at the contact
        ref.update(far, goal, task.dt)
        windows[waits] = ref.window(60, task.dt, torch.float64, "cpu")["crisp_obj"]
        if waits:
            assert ref.wait[0].item() == pytest.approx(0.3 / task.robot.max_speed, rel=1e-3) and ref.wait[1] == 0
    held = int(0.3 / task.robot.max_speed / task.dt)  # control steps the pusher needs at top speed
    w, plain = windows[True], windows[False]
    # the waiting problem's reference holds the plan's start until the pusher can be there, then runs
    assert torch.allclose(w[0, :held], w[0, :1].expand(held, -1)) and not torch.allclose(w[0, held + 1], w[0, 0])
    assert torch.allclose(w[0, held:], plain[0, :60 - held], atol=1e-6)
    assert torch.equal(w[1], plain[1])            # the engaged one is not held
    w2 = windows[2.0]
    assert torch.allclose(w2[0, :2 * held], w2[0, :1].expand(2 * held, -1)) and torch.equal(w2[1], plain[1])
    assert not torch.allclose(w2[0, 2 * held + 1], w2[0, 0])
    assert torch.allclose(w2[0, 2 * held:], plain[0, :60 - 2 * held], atol=1e-6)


def test_engagement_can_be_tested_on_the_object_where_it_is():
    from torchcontact.geometry import body_to_world2d
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, CRISPReference
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    state = torch.tensor([task.start_state()], dtype=D64)
    goal = torch.tensor([task.goal], dtype=D64)
    engaged = {}
    for frame in ("plan", "object"):
        ref = CRISPReference(task, CRISPPlanConfig(engage_frame=frame), task.model())
        ref.reset(1)
        ref.update(state, goal, task.dt)
        assert ref.active[0, 0] > 0
        # the object stands 5 cm and 0.3 rad off the plan's start (a plan taken up late, an object that
        # lags), the pusher at the plan's contact point of the body on the object where it is
        moved = state.clone()
        moved[0, :3] += torch.tensor([0.05, -0.03, 0.3], dtype=D64)
        moved[0, 3:5] = body_to_world2d(ref.contact_body[0, 0], moved[0, :3])
        ref.update(moved, goal, task.dt)
        engaged[frame] = bool(ref._engaged[0])
        age = int(ref.age[0])
        ref.tick()
        assert int(ref.age[0]) == age + engaged[frame]   # the plan's clock runs only when engaged
    assert engaged == {"plan": False, "object": True}
    with pytest.raises(ValueError, match="engage_frame"):
        CRISPReference(task, CRISPPlanConfig(engage_frame="world"), task.model())


def test_contact_term_can_measure_the_planned_point_on_each_rollouts_object():
    from torchcontact.geometry import body_to_world2d
    from torchcontact.planners.costs import PushingObjective
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, HybridObjective
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    sdf_obj = PushingObjective(task.model())
    B, K, T = 1, 3, 4
    q_body = torch.tensor([-0.06, 0.01]).expand(B, T, 2)       # the plan pushes the left face
    plan_obj = torch.tensor([0.0, 0.0, 0.0]).expand(B, T, 3)
    # rollouts: the object turned by 0, 0.5, 1.0 rad off the plan; the pusher at the planned point of
    # the body on rollouts 0 and 1, on the plan's object (world) on rollout 2
    th = torch.tensor([0.0, 0.5, 1.0])
    obj = torch.zeros(B, K, T + 1, 3)
    obj[..., 2] = th[None, :, None]
    pusher = body_to_world2d(q_body[:, None].expand(B, K, T, 2), obj[:, :, 1:])
    pusher[0, 2] = q_body[0]
    states = torch.cat((obj, torch.cat((pusher[:, :, :1], pusher), 2)), -1)
    controls = torch.zeros(B, K, T, 2)
    ctx = {"goal": torch.tensor([[[0.3, 0.0, 0.0]]]), "crisp_obj": plan_obj[:, None],
           "crisp_contact": body_to_world2d(q_body, plan_obj)[:, None], "crisp_active": torch.ones(B, 1, T),
           "crisp_contact_body_ahead": q_body[:, None]}
    cfg = CRISPPlanConfig(alpha=0.5)
    on_object = HybridObjective(sdf_obj, cfg)(states, controls, ctx)["crisp_contact"][0]
    ctx.pop("crisp_contact_body_ahead")
    in_world = HybridObjective(sdf_obj, cfg)(states, controls, ctx)["crisp_contact"][0]
    assert on_object[:2].abs().max() < 1e-4 and on_object[2] > 0.01
    assert in_world[0] < 1e-4 and in_world[1] > 0.01 and in_world[2] < 1e-4
    # the reference carries the body-frame window only when asked for
    from torchcontact.planners.crisp_mppi import CRISPReference

    state = torch.tensor([task.start_state()], dtype=D64)
    for frame in ("plan", "object"):
        ref = CRISPReference(task, CRISPPlanConfig(contact_frame=frame), task.model())
        ref.reset(1)
        ref.update(state, torch.tensor([task.goal], dtype=D64), task.dt)
        win = ref.window(5, task.dt, torch.float64, "cpu")
        assert ("crisp_contact_body_ahead" in win) == (frame == "object")
    # engaged at the plan's start: the body-frame window is the plan's contact of the first knot
    assert torch.allclose(win["crisp_contact_body_ahead"][0, 0], ref.contact_body[0, 0])


def test_a_stalled_problem_is_planned_afresh_before_the_handover():
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    base = ["crisp.horizon=8", "crisp.dt=0.25", "mppi.num_samples=16", "mppi.iterations=1", "crisp.stall_steps=3",
            "crisp.replan_async=true", "crisp.replan_delay=3", "crisp.replan_min=0", "crisp.replan_every=1"]
    planner = make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.stall_replans=1"]))
    planner.reset(2, [0, 1])
    ref = planner.reference
    goal = torch.tensor([task.goal] * 2)
    x = torch.tensor([task.start_state()] * 2)
    planner.act(x, goal)                # the first plans, then a re-plan of both in the background
    planner.act(x, goal)
    assert len(ref._jobs) == 1 and ref._jobs[0].idx == [0, 1]
    ref.mu_eq[:] = 1e4                  # as if the plans had needed penalty rounds
    planner._reset_progress(2)
    seen = []
    for k in range(7):
        if k >= 1:                      # problem 1 keeps approaching its goal, problem 0 stands still
            x[1, 0] += 0.02
        planner._track_progress(x, goal)
        seen.append((planner.stalled.tolist(), planner.fresh_plans.tolist()))
    # three calls without progress: a fresh plan (not the handover), the counter started again; three
    # more: the handover, for good
    assert seen[2] == ([False, False], [0, 0]) and seen[3] == ([False, False], [1, 0])
    assert seen[5] == ([False, False], [1, 0]) and seen[6] == ([True, False], [1, 0])
    # the fresh plan is a first plan: planned at once from the base penalties; the pending re-plan,
    # asked for before, is then not adopted for it (but is for problem 1)
    assert int(ref.age[0]) >= 10 ** 8 and ref._jobs[0].dropped == {0}
    assert (ref.mu_eq[0] == ref.solver.cfg.penalty).all() and (ref.mu_eq[1] == 1e4).all()
    plans = ref.plans
    ref.update(x, goal, task.dt)
    assert ref.plans == plans + 1 and int(ref.age[0]) == 0
    first0 = ref.obj[0].clone()
    while ref._jobs:
        ref.tick()
        ref.update(x, goal, task.dt)
    assert ref.plans == plans + 2 and torch.equal(ref.obj[0], first0)
    with pytest.raises(ValueError, match="stall_replans"):
        make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.stall_replans=-1"]))


# --- structural sparsity, deferred derivatives, constant Hessians ---------------------------------------------
_SPARSE_NLPS = [_box_nlp, lambda: SDFPushNLP(Circle(0.1), LimitSurface(1.0, 0.5, 0.1), 0.05),
                lambda: PolygonFaceNLP([[0, 0], [0.2, 0], [0.2, 0.1], [0, 0.1]], LimitSurface(1.0, 0.5, 0.11), 0.05)]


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
    nlp, N = _box_nlp(), 3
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
    nlp, N = _box_nlp(), 4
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
    nlp = _box_nlp(0.05)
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
    nlp, N = _box_nlp(0.05), 10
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

    nlp, N = _box_nlp(0.05), 6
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
    nlp, N = _box_nlp(0.05), 6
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
    nlp, N = _box_nlp(dt=0.05), 20
    goal = torch.tensor([[1.8, 0.6, 0.8]], dtype=D64)  # far enough to leave the all-zero local minimum
    solver = CRISP(nlp, N)
    res = solver.solve(torch.zeros(1, 3), {"goal": goal})
    assert res.status == ["converged"] and res.max_violation[0] < 1e-6
    assert len(solver._layout()["rows"]) == 10 * N
    u = res.controls[0]
    mag = u[:, 2:] * torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=D64)
    assert (mag >= -1e-8).all() and (u[:, 0].abs() <= 0.5 + 1e-8).all() and (u[:, 1].abs() <= 0.25 + 1e-8).all()
    assert (res.states[0, -1, :2] - goal[0, :2]).norm() < 0.05


class SinIntegrator(Integrator):
    """x' = x + dt sin(u): a nonlinear defect whose linearisation leaves a violation of O(step^3)."""

    def defect(self, s, p):
        x, u, xn = self.split(s)
        return xn - x - self.dt * torch.sin(u)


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
    nlp, N = _box_nlp(dt=0.05), 30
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


def test_crisp_mppi_plans_round_obstacles_for_a_learned_sdf():
    # a learned SDF has no closed-form boundary samples; the detours' bounding radius, CRISP's
    # obstacle constraints and J_SDF's clearance term all need them (regressions: NotImplementedError
    # from crisp-mppi on any neural object, and from both planners on one with obstacles). Here a
    # neural box's straight line to its goal runs into the cube task's disk: the plan keeps clear
    from torchcontact.geometry import body_to_world2d
    from torchcontact.planners.crisp_mppi import _bounding_radius
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    neural = load_task("configs/tasks/push_box_neural.yaml")
    task = replace(neural, obstacles=load_task("configs/tasks/push_cube_with_cube.yaml").obstacles)
    sdf = task.object.sdf()
    r = _bounding_radius(sdf)
    assert 0.05 * math.sqrt(2) - 5e-3 <= r <= 0.05 * math.sqrt(2) + 2e-3  # the 10 cm box's corners
    start, goal = torch.tensor([task.start_state()]), torch.tensor([task.goal])
    small = ["mppi.num_samples=16", "mppi.iterations=1", "crisp.horizon=6", "crisp.dt=0.35"]
    for name in ("mppi", "crisp-mppi"):
        planner = make_planner(task, load_planner_config(name, small))
        planner.reset(1)
        u = planner.act(start, goal)
        assert u.shape == (1, 2) and torch.isfinite(u).all()
    ref = planner.reference
    assert ref.last_status == ["converged"]
    # (6 knots of 0.35 s: it ends within a few cm of the goal, 32 cm from the start)
    assert (ref.obj[0, -1, :2] - torch.tensor(task.goal[:2], dtype=D64)).norm() < 0.08
    box = body_to_world2d(Box2D([0.1, 0.1]).boundary_points(200)[None], ref.obj[0][:, None])  # the true outline
    for ob in task.obstacles:
        assert float(ob.sdf().posed(box, torch.tensor(ob.pose, dtype=D64)).min()) > 0.01


def test_crisp_vs_ipopt_repeats_report_the_median_and_refuse_differing_solves():
    """benchmarks/crisp_vs_ipopt.py --repeat: a problem's repeated solves give one row with the median
    time; repeats that disagree on anything but the time are an error, not a row."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "crisp_vs_ipopt.py"
    spec = importlib.util.spec_from_file_location("crisp_vs_ipopt", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    run = dict(solver="crisp-piqp", status="converged", iterations=40, cost=9.2, success=True)
    row = script._median_run([dict(run, time_s=t) for t in (0.9, 0.5, 0.6)])
    assert row["time_s"] == 0.6 and row["times_s"] == [0.9, 0.5, 0.6] and row["iterations"] == 40
    with pytest.raises(RuntimeError, match="differ"):
        script._median_run([dict(run, time_s=0.5), dict(run, time_s=0.5, iterations=41)])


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
