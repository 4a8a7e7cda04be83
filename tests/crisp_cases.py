"""Problems shared by the CRISP tests: a 1-D integrator with a known optimum, CRISP's push box, and
the clearance of a planned object from an obstacle."""
import math

import torch

from torchcontact.dynamics.limit_surface import LimitSurface
from torchcontact.planners.crisp import PushBoxNLP, TrajectoryNLP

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


def box_nlp(dt=0.02):
    ls = LimitSurface(mass=1.0, friction=0.5, radius=math.hypot(0.5, 0.25), c=0.4, gravity=9.8)
    return PushBoxNLP((1.0, 0.5), ls, dt)


def obstacle_clearance(states, obj_sdf, obs_sdf, obs_pose, n=128):
    """Smallest distance (m) from the object's boundary at every knot to an obstacle, densely sampled."""
    pts = obj_sdf.boundary_points(n).double()
    c, s = torch.cos(states[..., 2]), torch.sin(states[..., 2])
    wx = states[..., None, 0] + c[..., None] * pts[:, 0] - s[..., None] * pts[:, 1]
    wy = states[..., None, 1] + s[..., None] * pts[:, 0] + c[..., None] * pts[:, 1]
    loc = torch.stack((wx - obs_pose[0], wy - obs_pose[1]), -1)
    return float(obs_sdf(loc).min())
