"""The hybrids' supervisor through its public transitions, on synthetic goal errors (no planner):
FOLLOW -> a stall re-plan -> LATCHED; LATCHED or FOLLOW idle near the goal -> REVIVED; REVIVED -> LATCHED."""
from dataclasses import replace

import torch

from torchcontact.planners.crisp_mppi import CRISPPlanConfig
from torchcontact.planners.supervisor import Mode, Supervisor

F, L, R = int(Mode.FOLLOW), int(Mode.LATCHED), int(Mode.REVIVED)
GOAL = torch.zeros(1, 3, dtype=torch.float64)


def _at(x: float) -> torch.Tensor:
    """A state 'x' m from the goal along x."""
    return torch.tensor([[x, 0.0, 0.0]], dtype=torch.float64)


def test_a_stall_gets_its_fresh_plans_then_latches():
    sup = Supervisor(replace(CRISPPlanConfig(), stall_steps=3, stall_progress=0.01, stall_replans=1), (0.02, 0.1))
    sup.reset(1)
    restarts = [sup.step(_at(0.2), GOAL) for _ in range(8)]
    # the first step sets the best error; three without progress: a fresh plan; three more: latched
    assert restarts[3] == [0] and sup.fresh_plans.tolist() == [1]
    assert all(r == [] for i, r in enumerate(restarts) if i != 3) and sup.mode.tolist() == [L]
    assert not bool(sup.plan_on(_at(0.2), GOAL)[0])  # J_SDF alone, far from the goal too


def test_progress_keeps_following_and_near_the_goal_j_sdf_finishes():
    sup = Supervisor(replace(CRISPPlanConfig(), stall_steps=3), (0.02, 0.1))
    sup.reset(1)
    for k in range(10):
        assert sup.step(_at(0.3 - 0.02 * k), GOAL) == []
    assert sup.mode.tolist() == [F]
    assert bool(sup.plan_on(_at(0.1), GOAL)[0]) and not bool(sup.plan_on(_at(0.01), GOAL)[0])


def test_idle_near_the_goal_outside_the_tolerance_revives_then_a_stall_latches():
    cfg = replace(CRISPPlanConfig(), stall_steps=3, revivals=1, revive_progress=0.002, stall_replans=0)
    sup = Supervisor(cfg, (0.02, 0.1))
    sup.reset(2)
    x = torch.cat((_at(0.025), _at(0.01)))  # both within the 3 cm handover; the second inside the tolerance
    goal = GOAL.expand(2, 3)
    seen = [(sup.step(x, goal), sup.mode.tolist(), sup.plan_on(x, goal).tolist()) for _ in range(8)]
    assert seen[2] == ([], [F, F], [False, False])  # near the goal: J_SDF alone
    assert seen[3] == ([0], [R, F], [True, False])  # three idle steps: a fresh plan, its reward back near the goal
    assert seen[6][1:] == ([L, F], [False, False]) and sup.revivals.tolist() == [1, 0]  # it stalled: latched
    assert all(r == [] for r, _, _ in seen[4:])  # revivals spent


def test_without_stall_steps_nothing_changes():
    sup = Supervisor(CRISPPlanConfig(stall_steps=None), (0.02, 0.1))
    sup.reset(1)
    assert all(sup.step(_at(0.2), GOAL) == [] for _ in range(50)) and sup.mode.tolist() == [F]
    assert bool(sup.plan_on(_at(0.2), GOAL)[0])
