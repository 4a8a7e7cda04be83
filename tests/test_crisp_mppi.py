"""crisp-mppi: the CRISP reference MPPI follows (alignment, re-plans, detours, obstacles) and the
hybrid objective's handover, stall, revival and waits."""
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from torchcontact.planners.crisp import CRISP
from torchcontact.sdf import Box2D
from torchcontact.planners.supervisor import Mode

from crisp_cases import D64, obstacle_clearance


def _guidance(B=2, T=5, contact_body=None, **flags):
    """A :class:`Guidance` as MPPI hands it to the objective (``(B, 1, ...)``): a resting window of T
    steps, the plan on, engaged and unblocked unless ``flags`` (``(B,)`` lists) say otherwise."""
    from torchcontact.planners.hybrid_objective import Guidance, ReferenceWindow

    f = {"on": [1.0] * B, "engaged": [1.0] * B, "blocked": [0.0] * B, "waiting": [0.0] * B, **flags}
    window = ReferenceWindow(torch.zeros(B, 1, T, 3), torch.zeros(B, 1, T, 2), torch.ones(B, 1, T), contact_body)
    return Guidance(window, **{k: torch.tensor(v)[:, None] for k, v in f.items() if k != "contact_now"},
                    contact_now=flags.get("contact_now", torch.zeros(B, 1, 2)))


def _hybrid_case(**cfg):
    """A hybrid objective on the push box and random rollouts of 2 problems: the first under its
    plan (on 1), the second handed over (on 0). -> (hybrid terms, J_SDF terms)."""
    from torchcontact.planners.costs import PushingObjective
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig
    from torchcontact.planners.hybrid_objective import HybridObjective
    from torchcontact.tasks import load_task

    sdf_obj = PushingObjective(load_task("configs/tasks/push_box.yaml").model())
    hyb = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5, **cfg))
    states = torch.randn(2, 4, 6, 5) * 0.05
    controls = torch.randn(2, 4, 5, 2) * 0.1
    ctx = {"goal": torch.tensor([[[0.3, 0.1, 0.5]], [[0.2, 0.0, 0.0]]]), "guidance": _guidance(on=[1.0, 0.0])}
    return hyb(states, controls, ctx), sdf_obj(states, controls, ctx)


def _capture_context(planner) -> dict:
    """A dict that holds the context of the planner's latest MPPI command."""
    captured = {}
    orig = planner.mppi.command

    def spy(state, ctx, **kw):
        captured.update(ctx)
        return orig(state, ctx, **kw)

    planner.mppi.command = spy
    return captured


def test_crisp_mppi_reference_alignment_and_planners():
    from torchcontact.planners.hybrid_objective import crisp_tracking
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
                                             "crisp.replan_iterations=null", "crisp.window_wait_factor=0"])
    planner = make_planner(task, cfg)
    planner.reset(2, [0, 1])
    state = torch.tensor([task.start_state()] * 2)
    state[1, 1] += 0.01
    goal = torch.tensor([task.goal] * 2)
    u = planner.act(state, goal)
    ref = planner.reference
    assert u.shape == (2, 2) and torch.isfinite(u).all() and ref.source.last_status == ["converged", "converged"]
    assert ref.follower.planned.all()  # CRISP always gives a reference (the planner keeps J_CRISP on)
    # the plan starts at the current pose, ends near the goal, and is time-aligned: the window starts one step on
    assert torch.allclose(ref.follower.obj[:, 0], state[:, :3].double(), atol=1e-9)
    # (from 0.32 m away; CRISP finds local optima, 1-5 cm short or past the goal here)
    assert (ref.follower.obj[:, -1, :2] - goal[:, :2].double()).norm(dim=-1).max() < 0.06
    # the pusher starts centimetres from the planned contact: the plan's clock waits for it
    assert (ref.follower.age == 0).all() and (ref.follower.since == 1).all()
    win = ref.follower.window(4, torch.float64, "cpu")
    assert torch.allclose(win.obj[:, 0], ref.follower.at(torch.full((2, 1), task.dt, dtype=torch.float64))[0][:, 0])
    assert not ref.follower.ever_engaged.any()
    # the pushers start behind the box, on the plan's side: nothing blocks the way to the contact
    assert not ref.follower.blocked.any()
    far = state.clone()
    far[:, 3] = -far[:, 3]  # the pushers moved to the far side: the box stands in the way
    ref.update(far, goal, task.dt)
    assert ref.follower.blocked.all()
    ref.update(state, goal, task.dt)
    near = state.clone()
    near[:, 3:5] = ref.follower.contact[:, 0].float()
    planner.act(near, goal)
    assert (ref.follower.age == 1).all()
    assert ref.follower.ever_engaged.all()  # at the planned contact while the plan pushes: the latch is set
    # planned pushes sit on the object's surface, one pusher radius out
    act = ref.follower.active > 0
    assert act.any()
    th = ref.follower.obj[:, :-1, 2]
    from torchcontact.geometry import rotate2d

    q_body = rotate2d(ref.follower.contact - ref.follower.obj[:, :-1, :2], torch.cos(th), -torch.sin(th))
    phi = planner.model.sdf(q_body)
    assert (phi[act] - planner.model.pusher.radius).abs().max() < 2e-3
    # no re-plan while on the plan; a drifted object triggers one, warm-started
    n = ref.source.plans
    planner.act(state, goal)
    assert ref.source.plans == n
    state[:, 0] += 0.05
    planner.act(state, goal)
    assert ref.source.plans == n + 2 and ref.source.last_status == ["converged", "converged"]
    ik = make_planner(task, load_planner_config("crisp-ik", ["crisp.horizon=8", "crisp.dt=0.2"]))
    ik.reset(1)
    v = ik.act(state[:1], goal[:1])
    assert v.shape == (1, 2) and float(v.norm()) <= task.robot.max_speed + 1e-6


def test_sdf_model_plans_the_pull_circle_from_behind():
    # the goal is on the pusher's side: the plan must push from the far side of the disk
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig
    from torchcontact.planners.reference import CRISPReference
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/pull_circle.yaml")
    ref = CRISPReference(task, CRISPPlanConfig(), task.model())
    ref.reset(1)
    state = torch.tensor([task.start_state()], dtype=D64)
    goal = torch.tensor([task.goal], dtype=D64)
    ref.update(state, goal, task.dt)
    assert ref.source.last_status == ["converged"]
    assert (ref.follower.obj[0, -1, :2] - goal[0, :2]).norm() < 0.01
    pushing = ref.follower.active[0] > 0
    assert pushing.any() and (ref.follower.contact[0, pushing, 0] > ref.follower.obj[0, :-1][pushing, 0]).all()


def test_detours_go_round_the_first_obstacle_on_the_line_and_the_best_plan_is_kept():
    from torchcontact.planners.crisp.solver import CRISPResult
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig
    from torchcontact.planners.plan_sources import best_solves
    from torchcontact.planners.reference import CRISPReference
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_cube_with_cube.yaml")  # a circle r 4 cm at (0.18, 0.1), a box at (0.2, -0.12)
    ref = CRISPReference(task, CRISPPlanConfig(detour_clearance=0.02), task.model())
    r_obj, r_obs = ref.source.object_radius, ref.source.obstacle_radii
    assert r_obj == pytest.approx(0.04 * math.sqrt(2), abs=1e-3) and float(r_obs[0]) == pytest.approx(0.04, abs=1e-3)
    obstacles = ref.source.obstacle_poses[None].expand(4, -1, -1)
    goal = torch.tensor([[0.36, 0.2, 0.0],    # through the circle
                         [0.36, 0.2, 0.0],    # the same, but not started from the straight guess
                         [0.35, 0.0, 0.0],    # between the two: clear
                         [0.08, 0.05, 0.0]],  # stops short of the circle
                        dtype=D64)
    straight = torch.tensor([True, False, True, True])
    owner, z = ref.source.detours(goal, obstacles, straight)
    assert owner.tolist() == [0, 0]
    states = z.reshape(2, ref.cfg.horizon, -1)[..., ref.source.nlp.nu:]
    assert torch.allclose(states[:, -1], goal[0].expand(2, -1))
    # the waypoint: the circle's centre moved sideways by both radii and the clearance, either way
    e = goal[0, :2] / goal[0, :2].norm()
    n = torch.stack((-e[1], e[0]))
    side = ((states[..., :2] - ref.source.obstacle_poses[0, :2]) @ n)
    far = side.abs().amax(-1)
    assert far.tolist() == pytest.approx([float(r_obj + r_obs[0] + 0.02)] * 2, abs=0.02)
    assert side[0].amax() > 0.1 and side[1].amin() < -0.1  # one left, one right
    # the best of each problem's plans: the feasible one of least cost, the straight one on a tie
    res = CRISPResult(z=torch.arange(5.0)[:, None], states=torch.zeros(5, 2, 3), controls=torch.zeros(5, 1, 6),
                      status=["penalty_maxed", "converged", "converged", "converged", "converged"],
                      iterations=[1, 2, 3, 4, 5], merit_history=[[]] * 5, max_violation=[1e-6, 1e-7, 0.5, 1e-7, 1e-7],
                      cost=[4.0, 1.0, 0.1, 0.5, 1.0], time=[0.0] * 5, penalties=(np.arange(5)[:, None], np.zeros((5, 1))))
    best = best_solves(res, torch.tensor([0, 1, 0, 0, 1]), 2)
    assert best.z[:, 0].tolist() == [3.0, 1.0] and best.iterations == [4, 2] and best.penalties[0][:, 0].tolist() == [3, 1]
    with pytest.raises(ValueError, match="detour_clearance"):
        CRISPReference(task, CRISPPlanConfig(detour_clearance=-0.01), task.model())


def test_crisp_mppi_plans_keep_j_sdf_s_obstacle_clearance():
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_cube_with_cube.yaml")
    p = make_planner(task, load_planner_config("crisp-mppi", ["costs.d_safe=0.03"]))
    assert p.plan_cfg.obstacle_margin == 0.03 and p.reference.source.nlp.obstacle_margin == 0.03
    p = make_planner(task, load_planner_config("crisp-mppi", ["costs.d_safe=0.03", "crisp.obstacle_margin=0.01"]))
    assert p.reference.source.nlp.obstacle_margin == 0.01


def test_with_obstacles_settings_apply_to_scenes_with_obstacles_only():
    from torchcontact.config import ConfigError
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    cube, box = load_task("configs/tasks/push_cube_with_cube.yaml"), load_task("configs/tasks/push_box.yaml")
    with_obs, plain = make_planner(cube, load_planner_config("crisp-mppi")), make_planner(box, load_planner_config("crisp-mppi"))
    assert (with_obs.plan_cfg.stall_replans, with_obs.plan_cfg.window_wait_factor, with_obs.plan_cfg.goal_while_waiting) == (1, 3, False)
    assert (plain.plan_cfg.stall_replans, plain.plan_cfg.window_wait_factor, plain.plan_cfg.goal_while_waiting) == (0, 3, False)
    # a with_obstacles setting wins over the same setting outside it, in scenes with obstacles only
    over = ["crisp.window_wait_factor=0", "crisp.with_obstacles.window_wait_factor=2"]
    assert make_planner(cube, load_planner_config("crisp-mppi", over)).plan_cfg.window_wait_factor == 2
    assert make_planner(box, load_planner_config("crisp-mppi", over)).plan_cfg.window_wait_factor == 0
    with pytest.raises(ConfigError, match="with_obstacles"):
        make_planner(cube, load_planner_config("crisp-mppi", ["crisp.with_obstacles=3"]))


def test_a_goal_behind_an_obstacle_is_planned_round_it():
    # from the straight push CRISP stops in front of the obstacle (penalty maxed, 25 cm short); the
    # detours' plans reach the goal, clear of both obstacles
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig
    from torchcontact.planners.reference import CRISPReference
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_cube_with_cube.yaml")
    goal = torch.tensor([[0.2832, 0.2057, 0.0]], dtype=D64)  # the task's goal turned 36 degrees: behind the circle
    state = torch.tensor([task.start_state()], dtype=D64)
    ends = {}
    for clearance in (0.02, None):
        ref = CRISPReference(task, CRISPPlanConfig(detour_clearance=clearance), task.model())
        ref.reset(1)
        ref.update(state, goal, task.dt)
        ends[clearance] = float((ref.follower.obj[0, -1, :2] - goal[0, :2]).norm())
        if clearance is not None:
            assert ref.source.last_status == ["converged"]
            for ob in task.obstacles:
                pose = torch.tensor(ob.pose, dtype=D64)
                assert obstacle_clearance(ref.follower.obj[0], task.object.sdf(), ob.sdf(), pose) > 0.01 - 3e-3
    assert ends[0.02] < 0.005 and ends[None] > 0.1


def test_hybrid_objective_hands_over_to_the_sdf_terms_near_the_goal():
    h, s = _hybrid_case(approach_under_plan="always")
    for k in s:
        assert torch.allclose(h[k][0], 0.5 * s[k][0]) and torch.allclose(h[k][1], s[k][1])
    assert (h["crisp_track"][0] > 0).all() and (h["crisp_track"][1] == 0).all()


def test_goal_term_can_wait_for_the_pusher_to_reach_the_plan():
    # problem 0 under its plan with the pusher on its way: no goal term; problem 1 under its plan and
    # engaged: the goal term at (1 - alpha)
    from torchcontact.planners.costs import PushingObjective
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig
    from torchcontact.planners.hybrid_objective import HybridObjective
    from torchcontact.tasks import load_task

    sdf_obj = PushingObjective(load_task("configs/tasks/push_box.yaml").model())
    states = torch.randn(2, 4, 6, 5) * 0.05
    controls = torch.randn(2, 4, 5, 2) * 0.1
    ctx = {"goal": torch.tensor([[[0.3, 0.1, 0.5]], [[0.2, 0.0, 0.0]]]), "guidance": _guidance(waiting=[1.0, 0.0])}
    plain = sdf_obj(states, controls, ctx)
    waits = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5, goal_while_waiting=False))(states, controls, ctx)
    assert (waits["goal"][0] == 0).all() and torch.allclose(waits["goal"][1], 0.5 * plain["goal"][1])
    assert torch.allclose(waits["reach"], 0.5 * plain["reach"])  # the other terms as before
    on = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5))(states, controls, ctx)
    assert torch.allclose(on["goal"], 0.5 * plain["goal"])
    ctx["guidance"] = _guidance(on=[0.0, 1.0], waiting=[1.0, 0.0])  # handed over: J_SDF's goal term, whatever the pusher does
    off = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5, goal_while_waiting=False))(states, controls, ctx)
    assert torch.allclose(off["goal"][0], plain["goal"][0])


def test_a_near_goal_is_planned_from_a_push_not_from_zero():
    # from zero forces and an interior contact CRISP stops at once (a stationary point); the
    # reference starts such plans from a push behind the object
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig
    from torchcontact.planners.reference import CRISPReference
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
    assert (ref.follower.active.sum(-1) > 0).all()
    assert ((ref.follower.obj[:, -1, :2] - goal[:, :2]).norm(dim=-1) < 0.015).all()
    z = torch.zeros(2, 30 * (ref.source.nlp.nu + 3), dtype=D64)
    res = ref.source.solver.solve(torch.zeros(2, 3, dtype=D64), {"goal": torch.tensor([[0.035, 0, 0], [0, 0.035, 0]],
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


def test_approach_term_under_a_plan_is_routed_to_the_plans_contact_while_the_object_blocks_the_way():
    """'when_blocked': a blocked problem's approach term leads to the plan's contact, an unblocked one's
    is off (both under their plan); 'always' keeps J_SDF's own term."""
    from torchcontact.planners.costs import PushingObjective
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig
    from torchcontact.planners.hybrid_objective import HybridObjective
    from torchcontact.tasks import load_task

    sdf_obj = PushingObjective(load_task("configs/tasks/push_box.yaml").model())
    hyb = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5, approach_under_plan="always"))
    states = torch.randn(2, 4, 6, 5) * 0.05
    controls = torch.randn(2, 4, 5, 2) * 0.1
    ctx = {"goal": torch.tensor([[[0.3, 0.1, 0.5]], [[0.2, 0.0, 0.0]]]), "guidance": _guidance(engaged=[0.0, 1.0])}
    h, s = hyb(states, controls, ctx), sdf_obj(states, controls, ctx)
    assert torch.allclose(h["approach"], 0.5 * s["approach"]) and (s["approach"] > 0).all()
    hyb = HybridObjective(sdf_obj, CRISPPlanConfig(alpha=0.5, approach_under_plan="when_blocked"))
    point = torch.tensor([[[-0.06, 0.0]], [[0.0, 0.06]]])
    h = hyb(states, controls, {**ctx, "guidance": _guidance(engaged=[0.0, 1.0], blocked=[1.0, 0.0], contact_now=point)})
    # blocked: routed to the plan's contact (not J_SDF's pushing point); not blocked: off
    routed = sdf_obj.approach_to(states, ctx["goal"], point)
    assert torch.allclose(h["approach"][0], 0.5 * routed[0]) and not torch.allclose(routed[0], s["approach"][0])
    assert (h["approach"][1] == 0).all()
    for gone in ("never", "until_engaged", True):  # the settings that lost their comparison (BENCHMARKS.md)
        with pytest.raises(ValueError, match="approach_under_plan"):
            CRISPPlanConfig(approach_under_plan=gone)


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
            plans.append(ref.source.plans)
            objs.append(ref.follower.obj.clone())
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
    assert ref.replans.jobs == []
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
            objs.append(ref.follower.obj[0].clone())
            jobs.append(len(ref.replans.jobs))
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
    act = ref.follower.active[0] > 0
    assert act.any()
    # the planned centre of the (unturning) cube pusher sits its support off the face, not its disks' radius
    th = ref.follower.obj[0, :-1, 2]
    phi, n = p.model.sdf.distance_and_normal(ref.follower.contact_body[0])
    reach = p.model.pusher.support(-rotate2d(n, torch.cos(th), torch.sin(th)))
    assert (phi[act] - reach[act]).abs().max() < 3e-3 and float(reach[act].min()) >= 0.02 - 1e-9
    # the way to the planned contact passes 1.1 cm off a corner of the object: blocked for the cube
    # (half its reach: 1.2 cm), clear for a disk of the cube's disks' radius (0.5 cm)
    from torchcontact.dynamics import Pusher

    away = torch.tensor([-0.04, -0.04], dtype=torch.float64) - 0.011 / math.sqrt(2.0)
    along = torch.tensor([1.0, -1.0], dtype=torch.float64) / math.sqrt(2.0)
    ref.follower.obj.zero_()
    ref.follower.contact_body[0] = away + 0.05 * along
    ref.follower.active.fill_(1.0)
    ref.follower.age.zero_()
    ref.follower.since.zero_()
    y = torch.zeros(1, 5)
    y[0, 3:5] = (away - 0.05 * along).float()
    ref.update(y, torch.tensor([task.goal]), task.dt)
    assert bool(ref.follower.blocked[0])
    cube = p.model.pusher
    try:
        p.model.pusher = Pusher.disk(cube.radius)
        ref.update(y, torch.tensor([task.goal]), task.dt)
        assert not bool(ref.follower.blocked[0])
    finally:
        p.model.pusher = cube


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
        planner.supervisor.step(x, goal)
        seen.append(planner.supervisor.mode.tolist())
    # the first call sets the best error; three calls without 1 cm of progress latch the handover
    F, L = int(Mode.FOLLOW), int(Mode.LATCHED)
    assert seen[2] == [F, F] and seen[3] == [L, F] and seen[5] == [L, F]
    # a latched problem has J_CRISP switched off in the hybrid reward, the other keeps it
    captured = _capture_context(planner)
    planner.act(x, goal)
    assert captured["guidance"].on.tolist() == [0.0, 1.0]
    # off (null): the planner never latches
    plain = make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.stall_steps=null"]))
    plain.reset(1)
    for _ in range(5):
        assert plain.supervisor.step(x[:1], goal[:1]) == []
    assert plain.supervisor.mode.tolist() == [F]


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
    assert captured["guidance"].on.tolist() == [0.0, 0.0, 0.0]
    seen = []
    for k in range(15):
        x[2, 0] += 0.0015
        restart = planner.supervisor.step(x, goal)
        if restart:
            ref.restart(restart)
        seen.append((planner.supervisor.mode.tolist(), not bool(ref.follower.has_plan[0])))
    # 3 calls idle: problem 0 gets a fresh plan and J_CRISP back; 3 more without progress and it is
    # latched to J_SDF; near the goal and idle again, a second revival (``revivals: 2``), then no more
    F, L, R = int(Mode.FOLLOW), int(Mode.LATCHED), int(Mode.REVIVED)
    assert seen[1][0] == [F, F, F] and seen[2] == ([R, F, F], True)
    assert seen[5][0] == [L, F, F] and seen[8][0] == [R, F, F]
    assert seen[11][0] == [L, F, F] and seen[14][0] == [L, F, F]
    assert planner.supervisor.revivals.tolist() == [2, 0, 0]  # problem 1 inside the tolerance, problem 2 moving
    planner.supervisor.reset(3)
    for _ in range(4):  # the best error, then 3 idle
        restart = planner.supervisor.step(x, goal)
    assert restart == [0] and planner.supervisor.mode.tolist() == [R, F, F]
    ref.restart(restart)
    planner.act(x, goal)  # the fresh plan, and J_CRISP on near the goal for the revived problem
    assert captured["guidance"].on.tolist() == [1.0, 0.0, 0.0] and bool(ref.follower.has_plan[0])
    # without revivals a stall near the goal latches the handover, as it always did
    plain = make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.revivals=0"]))
    plain.reset(3, [0, 1, 2])
    for _ in range(4):
        plain.supervisor.step(x, goal)
    assert plain.supervisor.mode.tolist() == [L, L, L]
    with pytest.raises(ValueError, match="revivals"):
        make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.revivals=-1"]))
    with pytest.raises(ValueError, match="revive_progress"):
        make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.revive_progress=-0.1"]))


def test_the_window_waits_for_the_pusher_to_reach_the_contact():
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig
    from torchcontact.planners.reference import CRISPReference
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    state = torch.tensor([task.start_state()] * 2, dtype=D64)
    goal = torch.tensor([task.goal] * 2, dtype=D64)
    windows = {}
    for waits in (0.0, 1.0, 2.0):  # window_wait_factor: no hold, one straight trip, two
        cfg = CRISPPlanConfig(window_wait_factor=waits)
        ref = CRISPReference(task, cfg, task.model())
        ref.reset(2)
        ref.update(state, goal, task.dt)          # plan
        _, q, _ = ref.follower.at(torch.zeros(2, 1, dtype=D64))
        far = state.clone()
        far[0, 3:5] = q[0, 0] + torch.tensor([0.0, -0.3 - 0.02], dtype=D64)  # 30 cm beyond the engage distance
        far[1, 3:5] = q[1, 0]                                                  # at the contact
        ref.update(far, goal, task.dt)
        windows[waits] = ref.follower.window(60, torch.float64, "cpu").obj
        if waits:
            assert ref.follower.wait[0].item() == pytest.approx(0.3 / task.robot.max_speed, rel=1e-3) and ref.follower.wait[1] == 0
    held = int(0.3 / task.robot.max_speed / task.dt)  # control steps the pusher needs at top speed
    w, plain = windows[1.0], windows[0.0]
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
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig
    from torchcontact.planners.reference import CRISPReference
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    state = torch.tensor([task.start_state()], dtype=D64)
    goal = torch.tensor([task.goal], dtype=D64)
    engaged = {}
    for frame in ("plan", "object"):
        ref = CRISPReference(task, CRISPPlanConfig(contact_frame=frame), task.model())
        ref.reset(1)
        ref.update(state, goal, task.dt)
        assert ref.follower.active[0, 0] > 0
        # the object stands 5 cm and 0.3 rad off the plan's start (a plan taken up late, an object that
        # lags), the pusher at the plan's contact point of the body on the object where it is
        moved = state.clone()
        moved[0, :3] += torch.tensor([0.05, -0.03, 0.3], dtype=D64)
        moved[0, 3:5] = body_to_world2d(ref.follower.contact_body[0, 0], moved[0, :3])
        ref.update(moved, goal, task.dt)
        engaged[frame] = bool(ref.follower.engaged[0])
        age = int(ref.follower.age[0])
        ref.tick()
        assert int(ref.follower.age[0]) == age + engaged[frame]   # the plan's clock runs only when engaged
    assert engaged == {"plan": False, "object": True}
    with pytest.raises(ValueError, match="contact_frame"):
        CRISPReference(task, CRISPPlanConfig(contact_frame="world"), task.model())


def test_contact_term_can_measure_the_planned_point_on_each_rollouts_object():
    from torchcontact.geometry import body_to_world2d
    from torchcontact.planners.costs import PushingObjective
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig
    from torchcontact.planners.hybrid_objective import HybridObjective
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
    g = _guidance(B, T, contact_body=q_body[:, None])
    g.window.obj, g.window.contact = plan_obj[:, None], body_to_world2d(q_body, plan_obj)[:, None]
    ctx = {"goal": torch.tensor([[[0.3, 0.0, 0.0]]]), "guidance": g}
    cfg = CRISPPlanConfig(alpha=0.5)
    on_object = HybridObjective(sdf_obj, cfg)(states, controls, ctx)["crisp_contact"][0]
    g.window.contact_body = None
    in_world = HybridObjective(sdf_obj, cfg)(states, controls, ctx)["crisp_contact"][0]
    assert on_object[:2].abs().max() < 1e-4 and on_object[2] > 0.01
    assert in_world[0] < 1e-4 and in_world[1] > 0.01 and in_world[2] < 1e-4
    # the reference carries the body-frame window only when asked for
    from torchcontact.planners.reference import CRISPReference

    state = torch.tensor([task.start_state()], dtype=D64)
    for frame in ("plan", "object"):
        ref = CRISPReference(task, CRISPPlanConfig(contact_frame=frame), task.model())
        ref.reset(1)
        ref.update(state, torch.tensor([task.goal], dtype=D64), task.dt)
        win = ref.follower.window(5, torch.float64, "cpu")
        assert (win.contact_body is not None) == (frame == "object")
    # engaged at the plan's start: the body-frame window is the plan's contact of the first knot
    assert torch.allclose(win.contact_body[0, 0], ref.follower.contact_body[0, 0])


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
    assert len(ref.replans.jobs) == 1 and ref.replans.pending() == [0, 1]
    ref.source.mu_eq[:] = 1e4                  # as if the plans had needed penalty rounds
    planner.supervisor.reset(2)
    seen = []
    for k in range(7):
        if k >= 1:                      # problem 1 keeps approaching its goal, problem 0 stands still
            x[1, 0] += 0.02
        restart = planner.supervisor.step(x, goal)
        if restart:
            ref.restart(restart)
        seen.append((planner.supervisor.mode.tolist(), planner.supervisor.fresh_plans.tolist()))
    # three calls without progress: a fresh plan (not the handover), the counter started again; three
    # more: the handover, for good
    F, L = int(Mode.FOLLOW), int(Mode.LATCHED)
    assert seen[2] == ([F, F], [0, 0]) and seen[3] == ([F, F], [1, 0])
    assert seen[5] == ([F, F], [1, 0]) and seen[6] == ([L, F], [1, 0])
    # the fresh plan is a first plan: planned at once from the base penalties; the pending re-plan,
    # asked for before, is then not adopted for it (but is for problem 1)
    assert not bool(ref.follower.has_plan[0]) and ref.replans.jobs[0].dropped == {0}
    assert (ref.source.mu_eq[0] == ref.source.solver.cfg.penalty).all() and (ref.source.mu_eq[1] == 1e4).all()
    plans = ref.source.plans
    ref.update(x, goal, task.dt)
    assert ref.source.plans == plans + 1 and int(ref.follower.age[0]) == 0
    first0 = ref.follower.obj[0].clone()
    while ref.replans.jobs:
        ref.tick()
        ref.update(x, goal, task.dt)
    assert ref.source.plans == plans + 2 and torch.equal(ref.follower.obj[0], first0)
    with pytest.raises(ValueError, match="stall_replans"):
        make_planner(task, load_planner_config("crisp-mppi", base + ["crisp.stall_replans=-1"]))


def test_crisp_mppi_plans_round_obstacles_for_a_learned_sdf():
    # a learned SDF has no closed-form boundary samples; the detours' bounding radius, CRISP's
    # obstacle constraints and J_SDF's clearance term all need them (regressions: NotImplementedError
    # from crisp-mppi on any neural object, and from both planners on one with obstacles). Here a
    # neural box's straight line to its goal runs into the cube task's disk: the plan keeps clear
    from torchcontact.geometry import body_to_world2d
    from torchcontact.planners.plan_sources import bounding_radius
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    neural = load_task("configs/tasks/push_box_neural.yaml")
    task = replace(neural, obstacles=load_task("configs/tasks/push_cube_with_cube.yaml").obstacles)
    sdf = task.object.sdf()
    r = bounding_radius(sdf)
    assert 0.05 * math.sqrt(2) - 5e-3 <= r <= 0.05 * math.sqrt(2) + 2e-3  # the 10 cm box's corners
    start, goal = torch.tensor([task.start_state()]), torch.tensor([task.goal])
    small = ["mppi.num_samples=16", "mppi.iterations=1"]
    for name, plan in (("mppi", []), ("crisp-mppi", ["crisp.horizon=6", "crisp.dt=0.35"])):
        planner = make_planner(task, load_planner_config(name, small + plan))
        planner.reset(1)
        u = planner.act(start, goal)
        assert u.shape == (1, 2) and torch.isfinite(u).all()
    ref = planner.reference
    assert ref.source.last_status == ["converged"]
    # (6 knots of 0.35 s: it ends within a few cm of the goal, 32 cm from the start)
    assert (ref.follower.obj[0, -1, :2] - torch.tensor(task.goal[:2], dtype=D64)).norm() < 0.08
    box = body_to_world2d(Box2D([0.1, 0.1]).boundary_points(200)[None], ref.follower.obj[0][:, None])  # the true outline
    for ob in task.obstacles:
        assert float(ob.sdf().posed(box, torch.tensor(ob.pose, dtype=D64)).min()) > 0.01
