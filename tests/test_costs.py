"""The seed's cost terms: formulas, wrap-around, and the pushing objective's terms."""
import math

import pytest
import torch

from torchcontact.dynamics import LimitSurface, PlanarPushing, Pusher
from torchcontact.planners import Obstacle, PushingCostConfig, PushingObjective
from torchcontact.planners.costs import (clearance, contact_alignment, effort, goal_tracking, penetration,
                                         smoothness, speed_cap, support_distance)
from torchcontact.sdf import Box2D, Circle, Tee


def test_goal_tracking_wraps_angles():
    pose = torch.tensor([[0.0, 0.0, math.pi - 0.05]])
    goal = torch.tensor([0.3, 0.4, -math.pi + 0.05])
    assert goal_tracking(pose, goal, 1.0).item() == pytest.approx(math.sqrt(0.25 + 0.1**2), rel=1e-5)


def test_effort_and_smoothness():
    u = torch.tensor([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert torch.allclose(effort(u), torch.tensor([1.0, 2.0, 1.0]))
    assert torch.allclose(smoothness(u), torch.tensor([0.0, 1.0, 1.0]))
    assert torch.allclose(smoothness(u, torch.tensor([0.0, 0.0])), torch.tensor([1.0, 1.0, 1.0]))


def test_speed_cap_formula():
    v_near, v_far, d_near, tau = 0.05, 0.3, 0.03, 0.01
    d = torch.tensor([0.0, 0.03, 1.0, -0.01])
    speed = torch.full((4,), 0.2)
    cap = v_near + (v_far - v_near) * 0.5 * (1 + torch.tanh((d.clamp_min(0) - d_near) / tau))
    ref = (speed - cap).clamp_min(0) ** 2
    assert torch.allclose(speed_cap(speed, d, v_near, v_far, d_near, tau), ref)
    assert speed_cap(speed, d, v_near, v_far, d_near, tau)[2] == 0  # far away: no cap at 0.2 m/s
    assert speed_cap(speed, d, v_near, v_far, d_near, tau)[0] > 0.01  # touching: capped near v_near


def test_alignment_clearance_penetration():
    n = torch.tensor([[1.0, 0.0]])
    assert contact_alignment(torch.tensor([[0.1, 0.0]]), n, torch.tensor([0.0]), 0.03, 0.01).item() == pytest.approx(0.0)
    back = contact_alignment(torch.tensor([[-0.1, 0.0]]), n, torch.tensor([0.0]), 0.03, 0.01).item()
    assert back == pytest.approx(2.0 * 0.5 * (1 - math.tanh(-3.0)), rel=1e-5)
    far = contact_alignment(torch.tensor([[-0.1, 0.0]]), n, torch.tensor([1.0]), 0.03, 0.01).item()
    assert far < 1e-6
    assert torch.allclose(clearance(torch.tensor([0.0, 0.05]), 0.02), torch.tensor([0.02, 0.0]))
    assert torch.allclose(penetration(torch.tensor([-0.1, 0.1])), torch.tensor([0.01, 0.0]))


def test_support_distance():
    d = torch.tensor([[1.0, 0.0], [0.0, 1.0], [math.sqrt(0.5), math.sqrt(0.5)]])
    s = support_distance(Box2D([0.2, 0.1]), d, 0.5, iterations=20)
    assert torch.allclose(s, torch.tensor([0.1, 0.05, 0.05 * math.sqrt(2)]), atol=1e-6)
    assert torch.allclose(support_distance(Circle(0.07), d, 0.5), torch.full((3,), 0.07), atol=1e-7)


def _model(sdf=None):
    sdf = sdf or Box2D([0.1, 0.1])
    return PlanarPushing(sdf, LimitSurface(1.0, 0.5, 0.07), Pusher.disk(0.01))


def test_pushing_objective_terms_and_obstacles():
    m = _model()
    obj = PushingObjective(m, PushingCostConfig(), obstacles=[Obstacle(Circle(0.05), (0.2, 0.0, 0.0))])
    x0 = torch.tensor([0.0, 0.0, 0.0, -0.07, 0.0]).expand(2, 3, 5)
    U = torch.zeros(2, 3, 10, 2)
    U[:, :, :, 0] = 0.3
    S = m.rollout(x0, U)
    ctx = {"goal": torch.tensor([[[0.3, 0.0, 0.0]]]).expand(2, 1, 3), "u_prev": torch.zeros(2, 1, 2)}
    terms = obj(S, U, ctx)
    assert {"goal", "effort", "smoothness", "speed", "reach", "alignment", "penetration", "approach", "clearance",
            "obstacle_penetration"} <= set(terms)
    for v in terms.values():
        assert v.shape == (2, 3) and torch.isfinite(v).all()
    # the pusher pushes at 0.3 m/s while touching, above v_near: the speed cap must be active
    assert (terms["speed"] > 0).all()
    # standing still beside an obstacle costs clearance; far away it does not
    near = torch.tensor([0.0, 0.0, 0.0, 0.2, 0.055]).expand(1, 1, 5)
    far = torch.tensor([0.0, 0.0, 0.0, 0.2, 0.5]).expand(1, 1, 5)
    z = torch.zeros(1, 1, 4, 2)
    c1 = obj(m.rollout(near, z), z, {k: v[:1] for k, v in ctx.items()})["clearance"]
    c2 = obj(m.rollout(far, z), z, {k: v[:1] for k, v in ctx.items()})["clearance"]
    assert float(c1) > 0 and float(c2) == 0


def test_approach_prefers_the_side_opposite_the_goal():
    m = _model(Tee())
    obj = PushingObjective(m, PushingCostConfig(approach_path="straight"))  # the Euclidean distances below
    goal = torch.tensor([[[0.3, 0.0, 0.0]]])
    behind = torch.tensor([[[0.0, 0.0, 0.0, -0.08, 0.0]]])
    front = torch.tensor([[[0.0, 0.0, 0.0, 0.08, 0.0]]])
    z = torch.zeros(1, 1, 3, 2)
    ctx = {"goal": goal, "u_prev": torch.zeros(1, 1, 2)}
    a = obj(m.rollout(behind, z), z, ctx)["approach"]
    b = obj(m.rollout(front, z), z, ctx)["approach"]
    # the pushing point is the stem's side (half width 0.015) plus the pusher radius, behind the centroid
    w = obj.cfg.approach * torch.tanh(torch.tensor(0.3 / obj.cfg.approach_fade))
    assert float(a) == pytest.approx(float(w) * (0.08 - 0.025), rel=1e-4)
    assert float(b) == pytest.approx(float(w) * (0.08 + 0.025), rel=1e-4)


def test_around_distance_pays_for_every_radian_round_the_object():
    from torchcontact.planners.costs import around_distance

    t = torch.tensor([-0.05, 0.0], dtype=torch.float64)
    ang = torch.linspace(0, math.pi, 50, dtype=torch.float64)
    p = 0.05 * torch.stack((-torch.cos(ang), torch.sin(ang)))  # from t, round to its antipode
    d = around_distance(p[0], p[1], t[0], t[1])
    assert torch.allclose(d, 0.05 * ang, atol=1e-12)  # linear in the angle; the chord is flat at pi
    chord = (p - t[:, None]).norm(dim=0)
    assert float(chord[-1] - chord[-2]) < 0.1 * float(d[-1] - d[-2])
    # near t it is the Euclidean distance to first order
    q = t + torch.tensor([1e-4, 2e-4], dtype=torch.float64)
    assert float(around_distance(q[0], q[1], t[0], t[1])) == pytest.approx(float((q - t).norm()), rel=1e-3)
    # through the objective: the pusher on the goal side, a little round, costs less than at the antipode
    m = _model(Tee())
    goal = torch.tensor([[[0.3, 0.0, 0.0]]])
    z = torch.zeros(1, 1, 3, 2)
    ctx = {"goal": goal, "u_prev": torch.zeros(1, 1, 2)}
    gain = {}
    for path in ("straight", "around"):
        obj = PushingObjective(m, PushingCostConfig(approach_path=path))
        front = obj(m.rollout(torch.tensor([[[0.0, 0.0, 0.0, 0.08, 0.0]]]), z), z, ctx)["approach"]
        side = obj(m.rollout(torch.tensor([[[0.0, 0.0, 0.0, 0.08 * math.cos(0.3), 0.08 * math.sin(0.3)]]]), z), z,
                   ctx)["approach"]
        gain[path] = float(front - side)
    w = obj.cfg.approach * torch.tanh(torch.tensor(0.3 / obj.cfg.approach_fade))
    assert float(front) == pytest.approx(float(w) * math.hypot(0.08 - 0.025, 0.025 * math.pi), rel=1e-4)
    assert gain["around"] > 3 * gain["straight"] > 0
    with pytest.raises(ValueError, match="approach_path must be one of"):
        PushingCostConfig(approach_path="detour")
