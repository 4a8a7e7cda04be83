"""gcs-mppi: the GCS reference the closed loop follows, and its handover without a plan."""
import warnings

import numpy as np
import pytest

pytest.importorskip("gcsopt")

from torchcontact.planners.gcs import PolygonGeometry


def test_gcs_reference_for_the_closed_loop():
    """gcs-mppi's reference from one GCS plan of push_box: it starts at the object's pose, ends at the
    goal, pushes only in contact steps with the planned finger on a face, and the plan's clock waits
    for the pusher to reach the first contact."""
    import torch

    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    planner = make_planner(task, load_planner_config("gcs-mppi", ["gcs.candidates=1"]))
    ref = planner.reference
    ref.reset(1)
    state = torch.tensor([task.start_state()], dtype=torch.float64)
    goal = torch.tensor([task.goal], dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref.update(state, goal, 0.05)
    assert ref.source.plans == 1 and ref.source.failures == 0, ref.source.last_status
    np.testing.assert_allclose(ref.follower.obj[0, 0].numpy(), task.start_state()[:3], atol=1e-6)
    np.testing.assert_allclose(ref.follower.obj[0, -1].numpy(), task.goal, atol=1e-4)
    act = ref.follower.active[0].numpy()
    assert act.sum() > 0 and act[0] == 0  # the finger first travels, then pushes
    g = PolygonGeometry(task.object.polygon())
    f = ref.follower.contact_body[0].numpy()[act > 0]
    gap = (f @ g.n.T - g.d).max(1)
    np.testing.assert_allclose(gap, task.robot.radius, atol=2e-3)
    with pytest.raises(Exception, match="pusher"):
        make_planner(load_task("configs/tasks/xarm6_push_cube.yaml"), load_planner_config("gcs-mppi"))



def test_gcs_mppi_hands_a_problem_without_a_plan_to_j_sdf():
    """A GCS plan that fails (rounding failed, or the finger too far) leaves its problem to J_SDF
    alone: tracking the resting reference would hold the object where the planner gave up."""
    import torch

    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.planners.gcs.planner import _failed
    from torchcontact.tasks import load_task

    task = load_task("configs/tasks/push_box.yaml")
    planner = make_planner(task, load_planner_config("gcs-mppi", ["mppi.num_samples=16", "mppi.iterations=1"]))
    calls = []

    def plan(start, finger, goal):
        calls.append(1)
        if len(calls) == 1:
            raise ValueError("the finger is too far from the object")
        return _failed("rounding_failed", 0.0)

    planner.reference.source.planner.plan = plan
    seen = {}
    command = planner.mppi.command
    planner.mppi.command = lambda state, ctx, **kw: (seen.update(ctx), command(state, ctx, **kw))[1]
    planner.reset(2)
    state = torch.tensor([task.start_state()] * 2)
    goal = torch.tensor([task.goal] * 2)
    u = planner.act(state, goal)
    assert len(calls) == 2 and planner.reference.source.failures == 2 and torch.isfinite(u).all()
    assert not planner.reference.follower.planned.any()
    assert (seen["guidance"].on == 0).all()



def test_gcs_mppi_refuses_asynchronous_replans():
    from torchcontact.planners.factory import load_planner_config, make_planner
    from torchcontact.tasks import load_task

    with pytest.raises(ValueError, match="replan_async"):
        make_planner(load_task("configs/tasks/push_box.yaml"), load_planner_config("gcs-mppi", ["crisp.replan_async=true"]))
