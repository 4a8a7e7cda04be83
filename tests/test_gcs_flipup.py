"""The seed's flip-up of a box about a corner: the relaxation, its refusals, the minimal SO(2) problem, and
the plan executed in MuJoCo."""
import math

import numpy as np
import pytest

pytest.importorskip("gcsopt")


def test_flipup_relaxation_of_the_box_is_nearly_exact():
    """The box flipped about its corner to 60 % of its balance angle: the relaxed first moments satisfy
    SO(2), force balance and Newton's third law to 1e-4, start and end at the given angles, the finger
    pushes with a positive normal force and the ground force stays in its friction cone."""
    from torchcontact.planners.gcs.flipup import (FlipUpProblem, balance_angle, default_flip, regular_polygon,
                                                  solve_flipup)

    v = regular_polygon(4, 0.2)
    pivot, face = default_flip(v)
    assert balance_angle(v, pivot) == pytest.approx(-math.pi / 4)
    goal = 0.6 * balance_angle(v, pivot)
    r = solve_flipup(FlipUpProblem(v, pivot, face, knots=4, theta_goal=goal, finger_friction=1.0, ground_friction=1.0))
    assert r.status == "optimal"
    for k in ("so2", "force_balance", "third_law"):
        assert r.violations[k] < 1e-4, (k, r.violations)
    assert r.theta[0] == pytest.approx(0, abs=1e-5) and r.theta[-1] == pytest.approx(goal, abs=1e-4)
    assert np.all(np.diff(r.theta) < 0)  # monotone flip
    assert np.all(r.finger_force[:, 0] > 0)
    assert np.all(np.abs(r.ground_force[:, 0]) <= r.ground_force[:, 1] + 1e-6)



def test_flipup_infeasible_and_bad_input():
    from torchcontact.planners.gcs.flipup import FlipUpProblem, default_flip, regular_polygon, solve_flipup

    v = regular_polygon(3, 0.2)
    pivot, face = default_flip(v)
    # a finger on the triangle's left face cannot hold it at rest with friction 0.5 (ground and finger)
    with pytest.raises(RuntimeError, match="infeasible"):
        solve_flipup(FlipUpProblem(v, pivot, face, knots=3, theta_goal=-0.3))
    with pytest.raises(ValueError, match="must not contain the pivot"):
        FlipUpProblem(v, pivot, (pivot - 1) % 3)



def test_so2_minimal_problem_sdp_tight_socp_loose():
    from torchcontact.planners.gcs.tightness import so2_minimal

    r = so2_minimal(3, 2.0)
    assert r["sdp_cost"] == pytest.approx(r["optimum"], rel=1e-5)
    assert r["sdp_rank_ratio"] < 1e-5
    assert r["socp_cost"] < r["optimum"] - 0.1
    assert min(np.linalg.norm(p) for p in r["socp_points"]) < 0.9



@pytest.mark.parametrize("size,sim_friction", [((0.2, 0.1), 1.0), ((0.24, 0.12), 0.8)])
def test_flipup_plan_executes_upright_in_mujoco(size, sim_friction):
    """The relaxation's flip-up plan, executed in MuJoCo by a servoed finger, stands the box on its end
    (turned by -pi/2 and at rest), for two sizes and simulated frictions."""
    from torchcontact.sim.flipup import execute_flipup, plan_flipup

    pr, res = plan_flipup(size=size)
    assert res.status == "optimal"
    run = execute_flipup(pr, res, friction=sim_friction)
    assert run["success"], run["final_angle"]
    assert run["final_angle"] == pytest.approx(-math.pi / 2, abs=0.05)
    # the box followed the quasi-static plan while the finger executed it (within 0.1 rad at its end)
    t = np.asarray(run["time"])
    a = np.asarray(run["angle"])
    at_end = a[np.searchsorted(t, 1.0 + 4.0)]
    assert at_end == pytest.approx(res.theta[-1], abs=0.1)
