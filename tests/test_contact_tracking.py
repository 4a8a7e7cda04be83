"""Executing CRISP contact plans: the consistent rotation rate, corner insets, routing around the
object and the CRISP + IK baseline following a plan in the torch model."""
import math

import pytest
import torch

from torchcontact.dynamics import LimitSurface, PlanarPushing, Pusher
from torchcontact.dynamics.object_models import _euler
from torchcontact.planners.contact_tracking import ContactTracker, route_velocity
from torchcontact.planners.crisp import PolygonFaceNLP, PushBoxNLP
from torchcontact.sdf import Box2D

D64 = torch.float64


@pytest.mark.parametrize("offset", [-0.03, 0.0, 0.02])
def test_limit_surface_rotation_matches_the_motion_cone_of_a_sticking_push(offset):
    # A normal force at c moves the object by (v, w); moving the contact point by v + w x c in the
    # pusher model (sticking: friction high) must reproduce the same twist. The paper's rate does not.
    ls = LimitSurface(1.0, 0.5, math.hypot(0.05, 0.05), c=0.6)
    model = PlanarPushing(Box2D((0.1, 0.1)), ls, Pusher.disk(0.01), pusher_friction=2.0)
    c = torch.tensor([-0.05, offset], dtype=D64)
    for rotation, agrees in (("limit_surface", True), ("paper", False)):
        nxt = _euler(torch.zeros(3, dtype=D64), torch.tensor([1.0, 0.0], dtype=D64), -c[1] * 1.0, ls, 1e-3, rotation)
        v, w = nxt[:2], nxt[2]
        vc = v + w * torch.stack((-c[1], c[0]))
        t, dth = model.motion_cone(c, torch.tensor([1.0, 0.0], dtype=D64), vc)
        match = torch.allclose(t, v, atol=1e-9) and torch.allclose(dth, w, atol=1e-9)
        # through the centre there is no torque, so the two rates agree there
        assert match == (agrees or offset == 0.0)


def test_contact_margin_keeps_face_forces_off_the_corners():
    ls = LimitSurface(1.0, 0.5, 0.07)
    box = PushBoxNLP((0.1, 0.1), ls, 0.1, contact_margin=0.01)
    s = torch.zeros(2, 3 + 6 + 3, dtype=D64)
    s[:, 3:5] = torch.tensor([[-0.05, -0.045], [-0.05, -0.03]])  # left face, 5 mm and 20 mm from the corner
    s[:, 6] = 1.0  # lambda_2: the left face pushes
    worst = box.inequalities(s, {}).amin(-1)
    assert worst[0] < -1e-4 and worst[1] >= -1e-9
    assert box.n_ineq == 26 and PushBoxNLP((0.1, 0.1), ls, 0.1).n_ineq == 18
    sq = PolygonFaceNLP([[0, 0], [0.1, 0], [0.1, 0.1], [0, 0.1]], ls, 0.1, contact_margin=0.01)
    s = torch.zeros(2, 3 + 6 + 3, dtype=D64)
    s[:, 3:5] = torch.tensor([[0.005, 0.0], [0.05, 0.0]])  # bottom face: near its start, mid-face
    s[:, 5] = 1.0
    worst = sq.inequalities(s, {}).amin(-1)
    assert worst[0] < -1e-4 and worst[1] >= -1e-9
    with pytest.raises(ValueError, match="contact_margin"):
        PushBoxNLP((0.1, 0.1), ls, 0.1, contact_margin=0.06)
    with pytest.raises(ValueError, match="rotation"):
        PushBoxNLP((0.1, 0.1), ls, 0.1, rotation="other")


def _model():
    return PlanarPushing(Box2D((0.1, 0.1)), LimitSurface(1.0, 0.5, 0.07), Pusher.disk(0.01))


def test_routing_goes_around_the_object_without_touching_it():
    model = _model()
    pose = torch.tensor([[0.1, -0.2, 0.4]] * 3, dtype=D64)
    body = torch.tensor([[0.09, 0.0], [0.0, 0.09], [0.0, -0.09]], dtype=D64)  # right, above, below
    pusher = torch.stack([torch.tensor([math.cos(0.4), math.sin(0.4)], dtype=D64) * -0.09 + pose[0, :2]] * 3)
    target = body  # from the left face to the far side, a side face, a side face
    state = torch.cat((pose, pusher), -1)
    for _ in range(120):
        v = route_velocity(model, state[:, :3], state[:, 3:5], target, 0.01, 0.3, 0.05)
        assert float(v.norm(dim=-1).max()) <= 0.3 + 1e-9
        nxt = model.step(state, v)
        assert torch.allclose(nxt[:, :3], state[:, :3]), "routing pushed the object"
        state = nxt
    from torchcontact.geometry import world_to_body2d

    assert (world_to_body2d(state[:, 3:5], state[:, :3]) - target).norm(dim=-1).max() < 5e-3


def test_crisp_ik_executes_a_plan_in_the_torch_model():
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    planner = make_planner(task, load_planner_config("crisp-ik"))
    assert isinstance(planner.tracker, ContactTracker)
    x = torch.tensor([task.start_state(), task.start_state()], dtype=torch.float32)
    x[1, 4] += 0.02
    goal = torch.tensor([[0.15, 0.0, 0.0], [0.1, 0.05, 0.3]], dtype=torch.float32)
    planner.reset(2)
    for _ in range(120):
        x = planner.model.step(x, planner.act(x, goal))
    err = (x[:, :2] - goal[:, :2]).norm(dim=-1)
    assert err.max() < 0.03, err
