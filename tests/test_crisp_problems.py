"""CRISP's pushing problems: the face and SDF-normal models' rows and dynamics, guesses, obstacle rows."""
import math

import numpy as np
import pytest
import torch

from torchcontact.dynamics.limit_surface import LimitSurface
from torchcontact.planners.crisp import CRISP, PolygonFaceNLP, PushBoxNLP, SDFPushNLP
from torchcontact.planners.crisp.nlp import SparsePattern, evaluate
from torchcontact.sdf import Circle

from crisp_cases import D64, box_nlp, obstacle_clearance


def test_push_box_dynamics_is_the_face_model_of_the_dynamics_module():
    from torchcontact.dynamics.object_models import face_model_step, sdf_normal_model_step

    nlp = box_nlp()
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
    nlp = box_nlp()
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


def test_path_guess_follows_the_path_with_pushes_along_it():
    nlp = box_nlp(dt=0.1)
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
    assert obstacle_clearance(res.states[0], obj, obs, pose[0, 0]) > 0.01 - 3e-3
    _, free = plan(False)
    assert obstacle_clearance(free.states[0], obj, obs, pose[0, 0]) < 0.0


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
