"""GCS planning through contact modes: the graph of modes, its convex relaxation, rounding by CRISP.

The graph (Graesdal et al., RSS 2024; ANCHORS section 2): a source and a target singleton, one
face-contact mode and one non-collision mode per face. Edges: source -> the non-collision modes that
hold the finger's start, non-collision i -> contact i, non-collision i <-> non-collision j where their
half-planes meet, and every mode -> target. Each edge equates the boundary (pose and finger) of its
two modes (contact i -> non-collision i is dropped: a path enters contact i only from non-collision i,
so it could never take that edge). The shortest path's convex relaxation (gcsopt, cvxpy with
Clarabel) gives a lower bound on the cost and edge flows; candidate paths are drawn from the flows
(the greedy path plus randomised depth-first searches), and each is rounded by CRISP on its fixed
mode sequence from the relaxed solution. The best feasible rounding is the plan. The rounding is a
branch and bound (``GCSConfig.prune_margin``): each path's convex restriction bounds every plan along
it, so the paths are rounded cheapest restriction first and those whose bound lies above the best
plan found are skipped.
"""
from __future__ import annotations

import contextlib
import copy
import functools
import math
import os
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..crisp.solver import CRISP, CRISPConfig
from .conic_cache import least_squares_vertex
from .modes import ContactMode, FreeMode, ModeConstants, PolygonGeometry
from .relaxation import shortest_path_relaxations
from .rounding import ModeSequenceNLP, guess_from_relaxation


@dataclass
class GCSConfig:
    """The mode graph, its relaxations, the rounding and the solver (times s, lengths m, forces N); the
    reasoning behind each setting: ``docs/design/gcs_planner.md``."""

    contact_knots: int = 10            # knots per contact mode (>= 2)
    contact_time: float = 2.0          # s per contact mode
    free_knots: int = 2                # knots per non-collision mode (>= 2)
    free_time: float = 1.0             # s per non-collision mode
    finger_weight: float = 1.0         # k_f of the free finger's kinetic energy, per m^2
    workspace_margin: float = 1.0      # m around start and goal bounding the object's position
    force_max: float | None = None     # N bound on the normal force; None: 10 f_max
    candidates: int = 5                # paths drawn from the relaxation's flows and rounded
    rounding_retries: int = 4          # seeded perturbations tried where neither relaxed start rounds
    rotation_min_norm: float = 0.5     # |(c, s)| below which a knot's relaxed rotation is interpolated
    rounding_starts: int = 0           # extra seeded starts in every candidate's CRISP batch
    polish_starts: int = 12            # seeded restarts of a large-gap best plan (basin hopping); 0: off
    polish_gap: float = 0.1            # gap over the bound above which the best plan is polished
    restriction: bool = False          # round from each path's convex restriction instead of the graph's values
    restriction_starts: bool = True    # round from the graph's values and the restriction's, keep the cheaper
    prune_margin: float | None = 0.02  # branch and bound: skip paths whose restriction exceeds the best by this; None: off
    mode_copies: int = 1               # layers of the mode graph (2: push, go round, push again)
    fallback_copies: int = 2           # layers of the retry graph when no candidate rounds; 0: no retry
    cycle_cuts: bool = True            # the two-cycle cuts in the relaxation
    tight_bound: bool = True           # a second relaxation with subtour cuts and the start pose held, for the bound
    tight_candidates: bool = True      # also round the tight relaxation's candidate paths
    chain_relaxation: bool = True      # a third relaxation, of the chain graph, for the bound and candidates
    lifted_rotations: bool = True      # the chain graph's turns lifted into their semidefinite blocks
    subtour_bound: bool = True         # solve the subtour-cut graph besides the chain graph
    subtour_cuts: bool = False         # subtour cuts in the candidates' relaxation itself
    pin_start_pose: bool = False       # the first layer's free modes hold the start pose in that relaxation
    relaxation_threads: int | None = None  # relaxations solved at once in threads; None: the usable CPUs
    backend: str = "clarabel"          # "clarabel" (assembled directly) or "cvxpy" (to cross-check)
    linear_solver: str = "qdldl"       # Clarabel's KKT factorisation ("qdldl" or "faer")
    solver_tol: float = 1e-7           # Clarabel's gap and feasibility tolerances
    ranked_paths: int = 3              # one-push paths with the cheapest restrictions also rounded; 0: off
    chain_slack: int | None = None     # modes a ranked chain may exceed its face's shortest by; None: any
    ranked_solves: int = 40            # restriction SDPs the ranking's branch and bound may solve
    seed: int = 0                      # the perturbations' random stream
    crisp: dict = field(default_factory=lambda: {"max_iterations": 300, "qp_solver": "clarabel"})  # the rounding's CRISPConfig

    def __post_init__(self):
        if int(self.mode_copies) < 1:
            raise ValueError(f"mode_copies must be >= 1, got {self.mode_copies!r}")
        if int(self.fallback_copies) < 0:
            raise ValueError(f"fallback_copies must be >= 0 (0: no fallback graph), got {self.fallback_copies!r}")
        if self.contact_knots < 2 or self.free_knots < 2:
            raise ValueError(f"contact_knots and free_knots must be >= 2, got {self.contact_knots}, {self.free_knots}")
        for k in ("contact_time", "free_time", "finger_weight", "solver_tol"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be > 0, got {getattr(self, k)!r}")
        if self.backend not in ("clarabel", "cvxpy"):
            raise ValueError(f"backend must be 'clarabel' or 'cvxpy', got {self.backend!r}")
        if self.candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {self.candidates}")
        if self.prune_margin is not None and not self.prune_margin >= 0:
            raise ValueError(f"prune_margin must be >= 0 or None (every candidate rounded), got {self.prune_margin!r}")
        if self.polish_gap < 0:
            raise ValueError(f"polish_gap must be >= 0, got {self.polish_gap!r}")
        for k in ("rounding_retries", "rounding_starts", "polish_starts", "ranked_paths", "chain_slack",
                  "ranked_solves"):
            if getattr(self, k) is not None and int(getattr(self, k)) < 0:
                raise ValueError(f"{k} must be >= 0, got {getattr(self, k)!r}")
        if self.relaxation_threads is not None and int(self.relaxation_threads) < 1:
            raise ValueError(f"relaxation_threads must be >= 1 (or None: the CPUs available), got "
                             f"{self.relaxation_threads!r}")
        if not 0 <= self.rotation_min_norm < 1:
            raise ValueError(f"rotation_min_norm must be in [0, 1), got {self.rotation_min_norm!r}")


@dataclass
class _Relaxed:
    """One plan's relaxation: the problem ``(start, finger_start, goal, finger_goal)``, the one-layer
    graph's modes and handles, the rounding's knots ``k`` and solver keywords ``kw``, the relaxation's
    status and bound (the tight ones' too), the flows' paths and every candidate ``(path, modes,
    handles, origin)``."""

    prob: tuple
    modes: dict
    handle: dict
    k: int
    kw: dict
    status: str
    relaxed: float
    candidate_bound: float
    paths: list
    sources: list
    t_relax: float


@dataclass
class _Rounding:
    """The rounding of one plan's candidates: the relaxation and the convex restrictions solved so far
    (path -> (relaxation info, modes, handles)); ``prune``: candidates pruned against the best plan."""

    rel: _Relaxed
    restrictions: dict
    prune: bool = False


@dataclass
class GCSPlan:
    """A rounded plan. ``states (N + 1, 6)``: (p_x, p_y, c, s, f_x, f_y) per knot (f: finger centre in
    the object frame, m); ``controls (N, 2)``: (c_n, c_f) N; ``times (N + 1,)`` s; ``modes``: the mode
    names on the path; costs, the gap, timings (s) and what happened to each candidate."""

    status: str
    modes: list[str]
    states: np.ndarray | None
    controls: np.ndarray | None
    times: np.ndarray | None
    relaxed_cost: float
    rounded_cost: float
    gap: float
    relaxation_time: float
    rounding_time: float
    candidates: list[dict]
    solver_status: str
    step_modes: list[str] = field(default_factory=list)  # the mode of each of the N steps
    layers: int = 1  # mode_copies of the graph this plan (and its bound) came from
    candidate_bound: float = float("nan")  # the candidates' relaxation's value (relaxed_cost: the tight one's)
    # the cheapest convex restriction over every path of the one-layer graph (GCSPlanner.cheapest_restrictions
    # with every chain enumerated): also a lower bound on every plan of that graph, often far above
    # relaxed_cost where the relaxation's flows mix paths; nan where not computed (ranked_paths = 0,
    # a chain_slack, mode_copies > 1)
    path_bound: float = float("nan")

    @property
    def success(self) -> bool:
        return self.status == "ok"

    @property
    def bound(self) -> float:
        """The best lower bound on the graph's optimum: ``relaxed_cost`` or ``path_bound`` if higher."""
        return self.relaxed_cost if not self.path_bound > self.relaxed_cost else self.path_bound

    @property
    def certified_gap(self) -> float:
        """``(rounded_cost - bound) / bound``: how far the plan may be from the graph's optimum at most
        (``gap`` is against ``relaxed_cost``, the paper's definition)."""
        return (self.rounded_cost - self.bound) / max(self.bound, 1e-12)

    def object_poses(self) -> np.ndarray:
        """``(N + 1, 3)`` (x, y, theta) of the object at the knots."""
        s = self.states
        return np.stack((s[:, 0], s[:, 1], np.arctan2(s[:, 3], s[:, 2])), 1)

    def finger_world(self) -> np.ndarray:
        """``(N + 1, 2)`` finger centre in the world, m."""
        s = self.states
        c, sn = s[:, 2], s[:, 3]
        return s[:, :2] + np.stack((c * s[:, 4] - sn * s[:, 5], sn * s[:, 4] + c * s[:, 5]), 1)

    def sample(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Object pose ``(..., 3)`` and finger world position ``(..., 2)`` at times ``t (...)`` s,
        linear between knots (held after the end)."""
        t = np.clip(np.asarray(t, dtype=np.float64), self.times[0], self.times[-1])
        poses, fw = self.object_poses(), self.finger_world()
        th = np.unwrap(poses[:, 2])
        out = np.stack([np.interp(t, self.times, col) for col in (poses[:, 0], poses[:, 1], th)], -1)
        fo = np.stack([np.interp(t, self.times, fw[:, i]) for i in range(2)], -1)
        return out, fo


class GCSPlanner:
    """Plan pushes of a convex polygon with a disk finger through its contact modes.

    ``vertices (V, 2)`` m CCW about the centre of mass; the limit surface's ``f_max`` and ``tau_max``;
    finger radius (m) and finger-object friction.
    """

    def __init__(self, vertices, mass: float, f_max: float, tau_max: float, finger_radius: float,
                 finger_friction: float, config: GCSConfig | None = None):
        self.geom = PolygonGeometry(vertices)
        for name, val in (("mass", mass), ("f_max", f_max), ("tau_max", tau_max), ("finger_friction", finger_friction)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be a positive number, got {val!r}")
        if not finger_radius >= 0:
            raise ValueError(f"finger_radius must be >= 0 m, got {finger_radius!r}")
        self.cfg = config or GCSConfig()
        # the modes' conic forms, shared by the graphs of the problem being planned (conic_cache.py)
        self._conic_cache: dict | None = None
        self._meets: dict = {}  # whether two faces' non-collision regions meet, per finger radius and box (LPs)
        self.mass, self.f_max, self.tau_max = float(mass), float(f_max), float(tau_max)
        self.finger_radius, self.finger_friction = float(finger_radius), float(finger_friction)

    @classmethod
    def from_task(cls, task, config: GCSConfig | None = None) -> "GCSPlanner":
        v = task.object.polygon()
        if v is None:
            from ...config import ConfigError

            raise ConfigError(f"the gcs planner needs a polygonal object, task {task.name!r} has shape "
                              f"{task.object.shape!r}")
        ls = task.limit_surface()
        return cls(v, task.object.mass, ls.f_max, ls.tau_max, task.robot.radius, task.pusher_friction, config)

    # --- the graph ------------------------------------------------------------------------------
    def constants(self, start, goal, finger_body=None) -> ModeConstants:
        """``finger_body``: the finger's start in the object frame; the free-motion box must hold it."""
        cfg = self.cfg
        bound = 2.0 * self.geom.radius + 2 * self.finger_radius
        if finger_body is not None:
            bound = max(bound, 1.2 * float(np.abs(finger_body).max()))
        lo = np.minimum(start[:2], goal[:2]) - cfg.workspace_margin
        hi = np.maximum(start[:2], goal[:2]) + cfg.workspace_margin
        return ModeConstants(
            mass=self.mass, f_max=self.f_max, tau_max=self.tau_max, finger_radius=self.finger_radius,
            finger_friction=self.finger_friction, inertia=self.geom.inertia(self.mass),
            workspace=(lo[0], hi[0], lo[1], hi[1]),
            force_max=cfg.force_max if cfg.force_max is not None else 10 * self.f_max,
            finger_bound=bound, finger_weight=cfg.finger_weight)

    def _regions_meet(self, i: int, j: int, k: ModeConstants) -> bool:
        key = (i, j, k.finger_radius, k.finger_bound)
        if key not in self._meets:
            self._meets[key] = self._regions_meet_lp(i, j, k)
        return self._meets[key]

    def _regions_meet_lp(self, i: int, j: int, k: ModeConstants) -> bool:
        from scipy.optimize import linprog

        g = self.geom
        Ai, bi = g.region(i, k.finger_radius)
        Aj, bj = g.region(j, k.finger_radius)
        # a common point with some room (1 mm): regions that only touch along a line are not an edge
        A = -np.vstack((Ai, Aj))
        b = -np.concatenate((bi, bj)) - 1e-3
        r = linprog(np.zeros(2), A_ub=A, b_ub=b, bounds=[(-k.finger_bound, k.finger_bound)] * 2, method="highs")
        return r.status == 0

    def one_push_paths(self, start, finger_start, goal, slack: int | None = 1) -> list[list[str]]:
        """The one-layer graph's paths with one push: a simple chain of non-collision modes from a region
        holding the finger's start to ``free_i``, then ``contact_i``, for every face ``i``; per face only
        the chains at most ``slack`` modes longer than its shortest (``None``: every chain)."""
        start, goal = _pose("start", start), _pose("goal", goal)
        finger_start = _point("finger_start", finger_start)
        c0, s0 = math.cos(start[2]), math.sin(start[2])
        f0 = np.array([[c0, s0], [-s0, c0]]) @ (finger_start - start[:2])
        k = self.constants(start, goal, f0)
        chains: dict[int, list[list[int]]] = {}
        for chain in self._chains(self.geom.regions_of(f0, k.finger_radius), k):
            chains.setdefault(chain[-1], []).append(chain)
        out = []
        for i in sorted(chains):
            shortest = min(len(c) for c in chains[i])
            out += [[f"free_{j}" for j in c] + [f"contact_{i}"] for c in sorted(chains[i], key=len)
                    if slack is None or len(c) <= shortest + slack]
        return out

    def cheapest_restrictions(self, start, finger_start, goal, finger_goal, count: int, restrict,
                              skip=(), kw=None) -> tuple[list[tuple[float, list[str]]], float]:
        """The ``count`` one-push paths (of :meth:`one_push_paths` with ``GCSConfig.chain_slack``, less
        those in ``skip``) with the cheapest convex restrictions, as ``[(cost, path), ...]`` cheapest
        first, one per set of regions and face; and a lower bound on every such path's restriction
        (so on every plan along them). ``restrict(path tuple) -> (info, modes, handles)`` solves (and
        caches) a restriction.

        Branch and bound instead of one SDP per path: a path's restriction costs at least the finger's
        cheapest free motion through its chain to the face (:meth:`chain_bound`, a small QP) plus the
        cheapest push on that face from any of its contact points (one SDP per face). Paths are solved
        in the order of that bound until it reaches the ``count``-th cheapest restriction found, or
        ``GCSConfig.ranked_solves`` restrictions were solved; the paths left unsolved bound the rest."""
        from .relaxation import shortest_path_relaxation

        cfg = self.cfg
        start, goal = _pose("start", start), _pose("goal", goal)
        finger_start = _point("finger_start", finger_start)
        c0, s0 = math.cos(start[2]), math.sin(start[2])
        f0 = np.array([[c0, s0], [-s0, c0]]) @ (finger_start - start[:2])
        k = self.constants(start, goal, f0)
        paths = [p for p in self.one_push_paths(start, finger_start, goal, cfg.chain_slack) if tuple(p) not in skip]
        face_of = lambda p: int(p[-1].rsplit("_", 1)[1])  # noqa: E731
        push = {}
        for i in sorted({face_of(p) for p in paths}):
            G, s_, t_, _, _, _ = self.build(start, finger_start, goal, finger_goal, path=[f"contact_{i}"],
                                            free_finger_start=True)
            try:
                info = shortest_path_relaxation(G, s_, t_, cycle_cuts=False, backend=cfg.backend, **(kw or {}))
                ok = _solved_value(info) is not None
            except Exception:  # noqa: BLE001 - no bound: the face's paths are solved in the chain's order
                info, ok = {"value": 0.0}, True
            # (a face that cannot push the object to the goal bounds its paths at infinity)
            push[i] = float(info["value"]) if ok else math.inf
        order = []
        for p in paths:
            i = face_of(p)
            lb = push[i] + (self.chain_bound([int(n.rsplit("_", 1)[1]) for n in p[:-1]], i, f0, k)
                            if math.isfinite(push[i]) else 0.0)
            order.append((lb, len(order), p))
        order.sort()
        best: list[tuple[float, list[str]]] = []
        solves, seen, bound, dups = 0, set(), math.inf, []

        def value(p, lb):
            """The path's restriction, or its bound where the solve fails (inf where infeasible)."""
            info2 = restrict(tuple(p))[0]
            if _solved_value(info2) is not None:
                return _solved_value(info2), True
            return (math.inf if info2["status"] in ("infeasible", "PrimalInfeasible", "AlmostPrimalInfeasible")
                    else lb), False

        for lb, _, p in order:
            # the restriction solves stop within their tolerance of the optimum: stop a hair early
            if not math.isfinite(lb) or solves >= cfg.ranked_solves or (
                    len(best) >= count and lb >= best[count - 1][0] * (1 - 1e-6)):
                bound = min(bound, lb)  # every path from here on costs at least this
                break
            # the same regions in another order: where they overlap, the finger passes through them
            # alike and the restrictions cost the same (Tee pair 75: six orders of four regions)
            key = (p[-1], frozenset(p[:-1]))
            if key in seen:
                dups.append((lb, p))
                continue
            v, ok = value(p, lb)
            solves += 1
            bound = min(bound, v)
            if ok:
                seen.add(key)
                best.append((v, p))
                best.sort(key=lambda vp: vp[0])
        # a skipped order whose bound is below the cheapest found may cost less: solve it for the bound
        for lb, p in dups:
            if lb < bound:
                bound = min(bound, value(p, lb)[0])
        return best[:count], bound

    def chain_bound(self, chain: list[int], face: int, f0: np.ndarray, k: ModeConstants) -> float:
        """The cheapest free motion of the finger (k_f sum |f_{j+1} - f_j|^2 over ``free_knots`` knots per
        mode, the non-collision modes' cost) from ``f0 (2,)`` (object frame, m) through the regions of
        ``chain`` (face indices; the last is ``face``) to a contact point on ``face``: a small QP, solved
        by Clarabel. With the object at rest before the push, a one-push path's restriction costs at
        least this plus the cheapest push on the face from any contact point. ``inf`` if infeasible."""
        import clarabel
        import scipy.sparse as sp

        g, K = self.geom, int(self.cfg.free_knots)
        n = len(chain) * (K - 1)               # knots after f0, each (x, y); then lam
        nv = 2 * n + 1
        # sum over the n steps of |F_t - F_{t-1}|^2, F_0 = f0 fixed: (1/2) x'Px + q'x + const. (Dense numpy
        # then one sparse conversion: a few dozen entries, and the Tee's pairs have ~600 chains each)
        D = np.eye(n) - np.eye(n, k=-1)
        P = np.zeros((nv, nv))
        P[:2 * n, :2 * n] = 2 * k.finger_weight * np.kron(D.T @ D, np.eye(2))
        q = np.zeros(nv)
        q[:2] = -2 * k.finger_weight * f0
        const = k.finger_weight * float(f0 @ f0)
        lo, hi = (float(x[face]) for x in g.lam_bounds(k.finger_radius))
        base, e = g.finger_on_face(face, 0.0, k.finger_radius), g.e[face]
        # the last knot on the face: F_n - lam e = base (2 equality rows)
        Aeq = np.zeros((2, nv))
        Aeq[0, 2 * n - 2], Aeq[1, 2 * n - 1] = 1.0, 1.0
        Aeq[0, 2 * n], Aeq[1, 2 * n] = -e[0], -e[1]
        ineq, bin_ = [], []
        for r, j in enumerate(chain):
            A, b = g.region(j, k.finger_radius)
            for t in range(r * (K - 1), (r + 1) * (K - 1) + 1):  # the mode's knots (0: f0, fixed)
                if t == 0:
                    continue
                M = np.zeros((len(A), nv))
                M[:, 2 * t - 2:2 * t] = -A                    # -A f + s = -b, s >= 0
                ineq.append(M)
                bin_.append(-b)
        box = np.hstack((np.eye(2 * n), np.zeros((2 * n, 1))))
        lam = np.zeros((2, nv))
        lam[0, nv - 1], lam[1, nv - 1] = 1.0, -1.0
        A_all = sp.csc_matrix(np.vstack([Aeq, *ineq, box, -box, lam]))
        b_all = np.concatenate([base, *bin_, np.full(4 * n, k.finger_bound), [hi, -lo]])
        cones = [clarabel.ZeroConeT(2), clarabel.NonnegativeConeT(len(b_all) - 2)]
        st = clarabel.DefaultSettings()
        st.verbose = False
        sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(P)), q, A_all, b_all, cones, st).solve()
        if str(sol.status) not in ("Solved", "AlmostSolved"):
            return math.inf
        return float(sol.obj_val) + const

    def build(self, start, finger_start, goal, finger_goal=None, path=None, pin: bool | None = None,
              free_finger_start: bool = False, chains: bool = False):
        """The gcsopt graph for one problem; returns ``(graph, source, target, modes by name, handles)``.
        ``path``: mode names; the graph then holds only those modes, chained source -> path -> target
        (the convex restriction to that mode sequence). ``pin``: whether the first layer's non-collision
        modes hold the start pose (default ``GCSConfig.pin_start_pose``). ``free_finger_start``: the
        source fixes the object's pose only, the finger anywhere in the free-motion box (with ``path =
        [contact_i]``: the cheapest push on face i from any contact point, a bound for every one-push path).
        ``chains``: the one-layer graph with each simple chain of non-collision modes from the finger's
        start one vertex (``chain_4-3``: the finger through regions 4 then 3, the object at the start
        pose), into ``enter_i`` (the finger's point as it enters ``contact_i``, so the contact mode keeps
        a single edge in), then ``contact_i``: the same plans as the one-layer graph, in a graph with no
        cycles whose relaxation can mix chains only where they enter a face (see
        ``GCSConfig.chain_relaxation``)."""
        pin = self.cfg.pin_start_pose if pin is None else bool(pin)
        import cvxpy as cp

        from .conic_cache import SharedConicGraph

        cfg, g = self.cfg, self.geom
        R0 = np.array([[math.cos(start[2]), -math.sin(start[2])], [math.sin(start[2]), math.cos(start[2])]])
        f0 = R0.T @ (np.asarray(finger_start, dtype=np.float64) - start[:2])
        if np.abs(f0).max() > 1.0:
            raise ValueError(f"finger_start {list(finger_start)} is {np.abs(f0).max():.2f} m from the object: "
                             f"more than 1 m, expected the finger near the object it pushes")
        k = self.constants(start, goal, f0)
        g.check_regions(k.finger_radius, k.finger_bound)
        regions = g.regions_of(f0, k.finger_radius)
        if not regions:
            raise ValueError(f"finger_start {list(finger_start)} is within the finger radius of the object's faces "
                             f"(or too near a corner): no non-collision mode holds it")
        G = SharedConicGraph(self._conic_cache)
        src = G.add_vertex("source")
        zs = src.add_variable(6)
        if free_finger_start:
            src.add_constraints([zs[:4] == np.array([start[0], start[1], math.cos(start[2]), math.sin(start[2])]),
                                 cp.abs(zs[4:]) <= k.finger_bound])
        else:
            src.add_constraint(zs == np.concatenate((start[:2], [math.cos(start[2]), math.sin(start[2])], f0)))
        tgt = G.add_vertex("target")
        zt = tgt.add_variable(6)
        cons = [zt[:4] == np.array([goal[0], goal[1], math.cos(goal[2]), math.sin(goal[2])]),
                cp.abs(zt[4:]) <= k.finger_bound]
        if finger_goal is not None:
            Rg = np.array([[math.cos(goal[2]), -math.sin(goal[2])], [math.sin(goal[2]), math.cos(goal[2])]])
            cons.append(zt[4:] == Rg.T @ (np.asarray(finger_goal, dtype=np.float64) - goal[:2]))
        tgt.add_constraints(cons)
        # (their constraints are added anyway: they are cheap, and only the conic form is shared)
        src.share(("source", bool(free_finger_start), tuple(start), tuple(f0), repr(k)))
        tgt.share(("target", tuple(goal), None if finger_goal is None else tuple(finger_goal), repr(k)))
        modes, vert, handle = {}, {}, {}
        pose0 = np.array([start[0], start[1], math.cos(start[2]), math.sin(start[2])])
        layers = int(cfg.mode_copies)
        tag = (lambda c: "") if layers == 1 else (lambda c: f"#{c}")  # noqa: E731
        keep = None if path is None else set(path)
        if chains:
            if layers != 1 or path is not None:
                raise ValueError("chains: the one-layer graph (mode_copies = 1) without a path only")
            return self._build_chains(G, src, tgt, zs, zt, regions, pose0, k, start, goal)
        for c in range(layers):
            for i in range(g.faces):
                for m in (ContactMode(g, i, k, cfg.contact_knots, cfg.contact_time, name=f"contact_{i}{tag(c)}"),
                          FreeMode(g, i, k, cfg.free_knots, cfg.free_time, name=f"free_{i}{tag(c)}",
                                   pose=pose0 if c == 0 and pin else None)):
                    if keep is not None and m.name not in keep:
                        continue
                    v = G.add_vertex(m.name)
                    handle[m.name] = m.add_to(v, constraints=not v.share(m.conic_key()))
                    modes[m.name], vert[m.name] = m, v

        def bnd(name, which):
            return modes[name].boundary(handle[name], which)

        def edge(a, b):
            e = G.add_edge(vert[a] if a in vert else src, vert[b] if b in vert else tgt)
            ua = zs if a == "source" else bnd(a, "out")
            ub = zt if b == "target" else bnd(b, "in")
            e.add_constraint(ua == ub)
            e.share("boundary")

        if path is not None:
            unknown = [n for n in path if n not in modes]
            if unknown or len(set(path)) != len(path):
                raise ValueError(f"path must name distinct modes of this graph, got {list(path)}")
            chain = ["source", *path, "target"]
            for a, b in zip(chain[:-1], chain[1:]):
                edge(a, b)
            return G, src, tgt, modes, handle, k
        for j in regions:
            edge("source", f"free_{j}{tag(0)}")
        for c in range(layers):
            for i in range(g.faces):
                fi, ci = f"free_{i}{tag(c)}", f"contact_{i}{tag(c)}"
                edge(fi, ci)
                # after a push the finger leaves the face into the next layer, where it may go round and
                # push again. The published graph's contact_i -> free_i of the same layer is left out: the
                # only way into contact_i is from free_i, so no path (each mode at most once) can use it,
                # the two-cycle cut already holds its flow at zero, and its copy of the contact mode's
                # semidefinite blocks (and the cut's) cost the solver as much as the mode itself
                if c + 1 < layers:
                    edge(ci, f"free_{i}{tag(c + 1)}")
                edge(ci, "target")
                edge(fi, "target")
                for j in range(g.faces):
                    if j != i and self._regions_meet(i, j, k):
                        edge(fi, f"free_{j}{tag(c)}")
        return G, src, tgt, modes, handle, k

    def _build_chains(self, G, src, tgt, zs, zt, regions, pose0, k, start, goal):
        import cvxpy as cp

        cfg, g = self.cfg, self.geom
        modes, vert, handle = {}, {}, {}
        chains = self._chains(regions, k)
        faces = sorted({c[-1] for c in chains})
        pose0 = np.asarray(pose0, dtype=np.float64)
        for i in faces:
            m = ContactMode(g, i, k, cfg.contact_knots, cfg.contact_time, name=f"contact_{i}",
                            lifted=cfg.lifted_rotations)
            v = G.add_vertex(m.name)
            handle[m.name], modes[m.name], vert[m.name] = m.add_to(v, constraints=not v.share(m.conic_key())), m, v
            v = G.add_vertex(f"enter_{i}")
            v.share(("enter", i, repr(k)))
            z = v.add_variable(2)
            A, b = g.region(i, k.finger_radius)
            v.add_constraint(np.vstack((A, np.eye(2), -np.eye(2))) @ z
                             >= np.concatenate((b, np.full(4, -k.finger_bound))))
            handle[f"enter_{i}"], vert[f"enter_{i}"] = z, v
        K = int(cfg.free_knots)
        for c in chains:
            # the chain's knots stacked (modes share their end knots), the object resting at the start pose:
            # the free modes' sets and costs in one linear inequality and one sum of squares (cvxpy's
            # conic reformulation, per atom, would otherwise dominate the relaxation's time)
            n = len(c) * (K - 1) + 1
            rows, rhs = [], []
            for r, j in enumerate(c):
                A, b = g.region(j, k.finger_radius)
                for t in range(r * (K - 1), (r + 1) * (K - 1) + 1):
                    M = np.zeros((len(A), 2 * n))
                    M[:, 2 * t:2 * t + 2] = A
                    rows.append(M)
                    rhs.append(b)
            rows += [np.eye(2 * n), -np.eye(2 * n)]
            rhs += [np.full(2 * n, -k.finger_bound)] * 2
            D = np.zeros((2 * (n - 1), 2 * n))  # successive knots' differences, per axis
            r = np.arange(2 * (n - 1))
            D[r, r], D[r, r + 2] = -1.0, 1.0
            v = G.add_vertex(_chain_name(c))
            x = v.add_variable(2 * n)
            # (the conic form of x with M x >= rhs and the cost k_f |D x|^2, assembled without cvxpy)
            v.direct = functools.partial(least_squares_vertex, v, x, np.vstack(rows), np.concatenate(rhs), D,
                                         k.finger_weight)
            vert[v.name], handle[v.name] = v, x
        rest = np.abs(np.asarray(start) - np.asarray(goal)).max() <= 1e-9

        def edge(a, b, ua, ub, form=None):
            e = G.add_edge(vert.get(a, src), vert.get(b, tgt))
            e.add_constraint(ua == ub)
            if form is not None:
                e.share(form)

        for c in chains:
            name = _chain_name(c)
            x = handle[name]
            edge("source", name, zs, cp.hstack((pose0, x[:2])))
            edge(name, f"enter_{c[-1]}", x[-2:], handle[f"enter_{c[-1]}"])
            if rest:
                edge(name, "target", cp.hstack((pose0, x[-2:])), zt)
        for i in faces:
            m = modes[f"contact_{i}"]
            edge(f"enter_{i}", f"contact_{i}", cp.hstack((pose0, handle[f"enter_{i}"])),
                 m.boundary(handle[m.name], "in"), "enter")
            # (the constraint of build's contact -> target edges)
            edge(f"contact_{i}", "target", m.boundary(handle[m.name], "out"), zt, "boundary")
        return G, src, tgt, modes, handle, k

    def _chains(self, regions, k) -> list[list[int]]:
        """Every simple chain of non-collision regions (face indices) starting in ``regions``, depth first
        (the free modes' graph is small: one mode per face)."""
        faces = range(self.geom.faces)
        adj = {i: [j for j in faces if j != i and self._regions_meet(i, j, k)] for i in faces}
        chains, stack = [], [[j] for j in regions]
        while stack:
            c = stack.pop()
            chains.append(c)
            stack += [c + [j] for j in adj[c[-1]] if j not in c]
        return chains

    # --- planning -------------------------------------------------------------------------------
    def _threads(self, jobs: int) -> int:
        """How many of a plan's ``jobs`` relaxations are solved at once (``GCSConfig.relaxation_threads``)."""
        n = self.cfg.relaxation_threads
        if n is None:
            try:
                n = len(os.sched_getaffinity(0))
            except AttributeError:  # (not on every platform)
                n = os.cpu_count() or 1
        return max(1, min(int(n), jobs))

    def plan(self, start, finger_start, goal, finger_goal=None, progress: bool = False) -> GCSPlan:
        """``start``, ``goal``: object poses (x, y, theta) m, rad; ``finger_start`` (and optionally
        ``finger_goal``): finger centre (x, y) m in the world. If no candidate rounds, or the graph's
        relaxation is infeasible (no path of its pushes reaches the goal), the graph of
        ``GCSConfig.fallback_copies`` layers is tried once (``GCSPlan.layers`` says which gave the plan;
        its times include the first graph's, its candidates both graphs')."""
        say = _progress_printer(progress)
        cfg = self.cfg
        say(f"gcs: {int(cfg.mode_copies)}-layer mode graph, relaxation and up to {cfg.candidates} candidate roundings ...")
        plan = self._plan(start, finger_start, goal, finger_goal)
        say(f"gcs: {plan.status} (relaxation {plan.relaxation_time:.1f} s, rounding {plan.rounding_time:.1f} s, "
            f"{len(plan.candidates)} candidates; bound {plan.relaxed_cost:.4g}, plan {plan.rounded_cost:.4g})")
        infeasible = plan.solver_status in ("PrimalInfeasible", "AlmostPrimalInfeasible", "infeasible")
        if (plan.status != "rounding_failed" and not infeasible) or int(cfg.fallback_copies) <= int(cfg.mode_copies):
            return plan
        say(f"gcs: no candidate rounded; planning once more on the {int(cfg.fallback_copies)}-layer graph ...")
        deeper = copy.copy(self)  # the same object and finger; only the graph's layers change
        deeper.cfg = replace(cfg, mode_copies=int(cfg.fallback_copies), fallback_copies=0)
        second = deeper._plan(start, finger_start, goal, finger_goal)
        second.relaxation_time += plan.relaxation_time
        second.rounding_time += plan.rounding_time
        second.candidates = plan.candidates + second.candidates
        say(f"gcs: {second.status} on the {second.layers}-layer graph")
        return second

    @contextlib.contextmanager
    def _one_problem(self):
        # every graph of this problem shares its modes' conic forms; the next problem's constants differ
        self._conic_cache = {}
        try:
            yield
        finally:
            self._conic_cache = None

    def _plan(self, start, finger_start, goal, finger_goal=None) -> GCSPlan:
        with self._one_problem():
            return self._plan_shared(*_problem(start, finger_start, goal, finger_goal))

    def bound(self, start, finger_start, goal, finger_goal=None) -> dict:
        """The graph's lower bound alone, without rounding: ``{"bound": the highest value of the plan's
        relaxations (the candidates' graph and the tight ones), "values": [...], "statuses": [...],
        "time": s}``; ``bound`` is NaN where a relaxation failed or was not solved to optimality."""
        problem = _problem(start, finger_start, goal, finger_goal)
        t0 = time.perf_counter()
        with self._one_problem():
            infos = self._relaxations(*problem)[3]
        ok = [v for v in map(_solved_value, infos) if v is not None]
        return {"bound": max(ok) if len(ok) == len(infos) else math.nan,
                "values": [None if isinstance(i, Exception) else i["value"] for i in infos],
                "statuses": [f"error: {i}" if isinstance(i, Exception) else i["status"] for i in infos],
                "time": time.perf_counter() - t0}

    def _relaxations(self, start, finger_start, goal, finger_goal):
        """Build the candidates' graph and the tight ones (GCSConfig.tight_bound, chain_relaxation) and
        solve their relaxations at once: ``(the candidates' graph's build, [chain graph?], the tight
        graphs' builds, the solve infos (or exceptions), Clarabel's settings)``."""
        cfg = self.cfg
        built = self.build(start, finger_start, goal, finger_goal)
        kw = dict(tol_gap_abs=cfg.solver_tol, tol_gap_rel=cfg.solver_tol, tol_feas=cfg.solver_tol, max_iter=500,
                  direct_solve_method=cfg.linear_solver)
        if cfg.backend == "cvxpy":
            kw["solver"] = "CLARABEL"
        graphs = []  # the tight relaxations: (chain graph?) in the order solved
        if cfg.tight_bound and cfg.subtour_bound and not (cfg.subtour_cuts and cfg.pin_start_pose):
            graphs.append(False)
        if cfg.tight_bound and cfg.chain_relaxation and int(cfg.mode_copies) == 1:
            graphs.append(True)
        tight_graphs = [self.build(start, finger_start, goal, finger_goal, pin=True, chains=by_chain) for by_chain in graphs]
        G, src, tgt = built[:3]
        jobs = [(G, src, tgt, dict(cycle_cuts=cfg.cycle_cuts, subtour_cuts=cfg.subtour_cuts))]
        jobs += [(Gt, st, tt, dict(cycle_cuts=cfg.cycle_cuts and not by_chain, subtour_cuts=not by_chain))
                 for by_chain, (Gt, st, tt, *_) in zip(graphs, tight_graphs)]
        infos = shortest_path_relaxations(jobs, threads=self._threads(len(jobs)), backend=cfg.backend, **kw)
        return built, graphs, tight_graphs, infos, kw

    def _plan_shared(self, start, finger_start, goal, finger_goal=None) -> GCSPlan:
        prob = (start, finger_start, goal, finger_goal)
        rel = self._relaxed_candidates(prob)
        if isinstance(rel, GCSPlan):
            return rel
        t1 = time.perf_counter()
        rnd = _Rounding(rel, restrictions={})
        certify, path_bound, drawn = self._ranked_candidates(rnd)
        results, best = self._round_candidates(rnd)
        self._polish(rnd, best)
        path_bound = self._certified_bound(rnd, drawn, path_bound) if certify else math.nan
        return self._plan_of(rel, results, best, path_bound, time.perf_counter() - t1)

    # --- the steps of a plan -----------------------------------------------------------------------
    def _relaxed_candidates(self, prob):
        """The graph's relaxation (and the tight ones'), and the candidate paths drawn from their flows:
        a :class:`_Relaxed`, or a failed :class:`GCSPlan`."""
        cfg = self.cfg
        t0 = time.perf_counter()
        (G, src, tgt, modes, handle, k), graphs, tight_graphs, infos, kw = self._relaxations(*prob)
        t_relax = time.perf_counter() - t0
        info = infos[0]
        if isinstance(info, Exception):
            return _failed(f"relaxation failed: {info}", t_relax)
        status = info["status"]
        if _solved_value(info) is None:
            return _failed(f"relaxation status {status}", t_relax, status)
        relaxed = candidate_bound = info["value"]
        tight_paths = []  # (path, modes, handles, origin) of the tight relaxations' candidates
        for by_chain, (Gt, st, tt, modes_t, handle_t, _), tight in zip(graphs, tight_graphs, infos[1:]):
            if isinstance(tight, Exception):
                return _failed(f"tight relaxation failed: {tight}", t_relax)
            if _solved_value(tight) is None:
                # the first relaxation was feasible only by mixing: no path of this graph reaches the goal
                return _failed(f"relaxation status {tight['status']}", t_relax, tight["status"])
            relaxed = max(relaxed, tight["value"])
            if cfg.tight_candidates:
                flows_t = {e.name: float(e.binary_variable.value) for e in Gt.edges}
                drawn_t = candidate_paths(flows_t, "source", "target", cfg.candidates, np.random.default_rng(cfg.seed))
                if by_chain:  # (the chain graph's paths in the one-layer graph's modes, rounded from restrictions)
                    tight_paths += [(_unchain(p), modes, handle, "chains") for p in drawn_t]
                else:
                    tight_paths += [(p, modes_t, handle_t, "tight") for p in drawn_t]
        flows = {e.name: float(e.binary_variable.value) for e in G.edges}
        paths = candidate_paths(flows, "source", "target", cfg.candidates, np.random.default_rng(cfg.seed))
        sources = [(p, modes, handle, "flows") for p in paths]
        for p, m, h, origin in tight_paths:
            if all(p != q for q, *_ in sources):
                sources.append((p, m, h, origin))
        return _Relaxed(prob, modes, handle, k, kw, status, relaxed, candidate_bound, paths, sources, t_relax)

    def _restrict(self, rnd: "_Rounding", path: tuple):
        """The convex restriction of ``path`` (mode names), solved once: (relaxation info, modes, handles)."""
        if path not in rnd.restrictions:
            self._restrict_all([path], rnd.restrictions, *rnd.rel.prob, rnd.rel.kw)
        return rnd.restrictions[path]

    def _ranked_candidates(self, rnd: "_Rounding"):
        """With ``ranked_paths``, the cheapest restrictions join the candidates. Returns ``(certify,
        path_bound, drawn)``: whether every one-push path is enumerated (so the cheapest restriction
        bounds every plan of the graph), the ranking's bound and the drawn candidates' mode tuples."""
        cfg, rel = self.cfg, rnd.rel
        if not (cfg.ranked_paths > 0 and cfg.mode_copies == 1):
            return False, math.nan, set()
        start, finger_start, goal, finger_goal = rel.prob
        drawn = {tuple(p[1:-1]) for p, _, _, _ in rel.sources}
        ranked, path_bound = self.cheapest_restrictions(start, finger_start, goal, finger_goal, cfg.ranked_paths,
                                                        lambda path: self._restrict(rnd, path), skip=drawn,
                                                        kw=rel.kw)
        rel.sources += [(["source", *p, "target"], rel.modes, rel.handle, "ranked") for _, p in ranked]
        # every path of the one-layer graph is a one-push path (or, where start = goal, none):
        # with all of them enumerated, the cheapest restriction bounds every plan of this graph
        certify = cfg.chain_slack is None and np.abs(np.asarray(start) - np.asarray(goal)).max() > 1e-9
        return certify, path_bound, drawn

    def _round_candidates(self, rnd: "_Rounding"):
        """Round every candidate (from its restriction where the config or its origin says so), cheapest
        restriction first and pruned against the best plan so far with ``prune_margin``. Returns
        ``(results in the candidates' order, the best successful one or None)``."""
        cfg, rel = self.cfg, rnd.rel
        sources = rel.sources
        uses_restriction = [cfg.restriction or cfg.restriction_starts or origin in ("ranked", "chains")
                            for _, _, _, origin in sources]
        rnd.prune = prune = cfg.prune_margin is not None and (cfg.restriction or cfg.restriction_starts)
        order = list(range(len(sources)))
        if prune:
            todo = [tuple(sources[j][0][1:-1]) for j in order if uses_restriction[j]]
            self._restrict_all(dict.fromkeys(p for p in todo if p not in rnd.restrictions), rnd.restrictions,
                               *rel.prob, rel.kw)

            def lower(j):
                v = _solved_value(rnd.restrictions[tuple(sources[j][0][1:-1])][0]) if uses_restriction[j] else None
                return math.inf if v is None else v
            order.sort(key=lower)  # cheapest restriction first: the best plan early, so more is pruned
        results, best = [None] * len(sources), None
        for j in order:
            path, mdict, hdict, origin = sources[j]
            ms, hd, restricted, extra, infeasible = [mdict[n] for n in path[1:-1]], hdict, None, None, False
            if uses_restriction[j]:
                info2, modes2, handle2 = self._restrict(rnd, tuple(path[1:-1]))
                infeasible = info2["status"] in ("infeasible", "PrimalInfeasible")
                if _solved_value(info2) is not None:
                    ms2, restricted = [modes2[n] for n in path[1:-1]], _solved_value(info2)
                    # (a ranked path may carry no flow: the graph's values say nothing about it)
                    if cfg.restriction or origin in ("ranked", "chains"):
                        ms, hd = ms2, handle2
                    else:
                        extra = (ms2, _relaxed_values(ms2, handle2))
            if prune and (infeasible or (best is not None and restricted is not None
                                         and restricted > (1 + cfg.prune_margin) * best["cost"])):
                why = "restriction infeasible" if infeasible else \
                    f"restriction {restricted:.6g} above the best plan's {best['cost']:.6g}"
                r = dict(success=False, status=f"pruned: {why}", cost=float("nan"), iterations=0,
                         max_violation=float("nan"), time=0.0, retried=False, start=-1, from_restriction=False)
            else:
                r = self.round(ms, _relaxed_values(ms, hd), *rel.prob, rel.k, extra)
            r["path"] = path[1:-1]
            r["from_tight"] = origin in ("tight", "chains")
            # "flows", "tight" (the tight relaxation's flows), "chains" (the chain graph's) or "ranked"
            r["origin"] = origin
            r["restricted_cost"] = restricted
            r["layers"] = int(cfg.mode_copies)
            results[j] = r
            if r["success"] and (best is None or r["cost"] < best["cost"]):
                best = r
        return results, best

    def _polish(self, rnd: "_Rounding", best) -> None:
        """With ``polish_starts``, the best plan rounded again from perturbed starts where its cost is more
        than ``polish_gap`` above the candidates' bound; kept if cheaper (``best["polished"]``)."""
        cfg, rel = self.cfg, rnd.rel
        # (against the candidates' own bound, as polishing was measured)
        polish = (best is not None and cfg.polish_starts > 0
                  and best["cost"] > (1 + cfg.polish_gap) * rel.candidate_bound)
        if polish and rnd.prune and best["restricted_cost"] is not None \
                and best["cost"] <= (1 + cfg.prune_margin) * best["restricted_cost"]:
            # no plan along this path is cheaper than its restriction: polishing could gain the margin at most
            best["polished"], polish = False, False
        if not polish:
            return
        # (the perturbations keep the first knot; the seeds differ from the retries')
        hops = self._perturbed((best["states"], best["controls"]), cfg.polish_starts, spread=2.0, seed_offset=2)
        ms_best = [rel.modes[n] for n in best["path"]]
        r = self.round(ms_best, None, *rel.prob, rel.k, starts=hops)
        best["polished"] = bool(r["success"] and r["cost"] < best["cost"])
        if best["polished"]:
            best.update({k_: r[k_] for k_ in ("cost", "states", "controls", "iterations", "max_violation")})
        best["time"] += r["time"]

    def _certified_bound(self, rnd: "_Rounding", drawn: set, path_bound: float) -> float:
        """The ranking's bound lowered to the drawn candidates' restrictions (every one-push path is then
        covered); NaN where a drawn path has no bound."""
        for path, _, _, _ in rnd.rel.sources:
            if path[1:-1] and tuple(path[1:-1]) in drawn:
                info2 = self._restrict(rnd, tuple(path[1:-1]))[0]
                if _solved_value(info2) is not None:
                    path_bound = min(path_bound, _solved_value(info2))
                elif info2["status"] not in ("infeasible", "PrimalInfeasible", "AlmostPrimalInfeasible"):
                    return math.nan  # a drawn path with no bound: nothing certified
        return path_bound

    def _plan_of(self, rel: "_Relaxed", results, best, path_bound: float, t_round: float) -> GCSPlan:
        cfg = self.cfg
        summary = [{k_: v for k_, v in r.items() if k_ not in ("states", "controls")} for r in results]
        if best is None:
            return GCSPlan("rounding_failed", rel.paths[0][1:-1] if rel.paths else [], None, None, None, rel.relaxed,
                           float("nan"), float("nan"), rel.t_relax, t_round, summary, rel.status,
                           layers=int(cfg.mode_copies), candidate_bound=rel.candidate_bound, path_bound=path_bound)
        gap = (best["cost"] - rel.relaxed) / max(rel.relaxed, 1e-12)
        steps = [(n, rel.modes[n].h) for n in best["path"] for _ in range(rel.modes[n].knots - 1)]
        times = np.concatenate(([0.0], np.cumsum([h for _, h in steps])))
        return GCSPlan("ok", best["path"], best["states"], best["controls"], times, rel.relaxed, best["cost"], gap,
                       rel.t_relax, t_round, summary, rel.status, [n for n, _ in steps], layers=int(cfg.mode_copies),
                       candidate_bound=rel.candidate_bound, path_bound=path_bound)

    def _restrict_all(self, paths, restrictions: dict, start, finger_start, goal, finger_goal, kw):
        """The convex restrictions of ``paths`` (tuples of mode names), solved ``relaxation_threads`` at a
        time, into ``restrictions``: path -> (relaxation info, modes, handles), as ``restrict`` caches them."""
        paths = list(paths)
        built = [self.build(start, finger_start, goal, finger_goal, path=list(p)) for p in paths]
        infos = shortest_path_relaxations([(b[0], b[1], b[2], {"cycle_cuts": False}) for b in built],
                                          threads=self._threads(len(built)), backend=self.cfg.backend, **kw)
        for p, b, info in zip(paths, built, infos):
            # (a failed restriction: its candidate is rounded from the graph's values)
            restrictions[p] = ({"status": "error", "value": None} if isinstance(info, Exception) else info, b[3], b[4])

    def round(self, ms, vals, start, finger_start, goal, finger_goal, k, extra=None, starts=None) -> dict:
        """CRISP on the fixed mode sequence ``ms`` from the relaxed values ``vals`` (see
        ``GCSConfig.rounding_retries`` for the starts) and, if given, ``extra = (ms2, vals2)``: the same
        path's modes and values from another relaxation (its restriction), in the same batch; the
        cheapest converged start wins. ``starts``: ``[(states, controls), ...]`` to start from instead
        (``vals`` and ``extra`` unused; no retries)."""
        cfg = self.cfg
        nlp = ModeSequenceNLP(self.geom, k, ms, finger_goal=finger_goal is not None)
        R0 = np.array([[math.cos(start[2]), -math.sin(start[2])], [math.sin(start[2]), math.cos(start[2])]])
        x0 = np.concatenate((start[:2], [math.cos(start[2]), math.sin(start[2])],
                             R0.T @ (finger_start - start[:2])))
        if starts is None and any(v is None for v in vals):
            return dict(success=False, status="no relaxed values on the path", cost=float("nan"), iterations=0)
        goal_vec = [goal[0], goal[1], math.cos(goal[2]), math.sin(goal[2])]
        if finger_goal is not None:
            Rg = np.array([[math.cos(goal[2]), -math.sin(goal[2])], [math.sin(goal[2]), math.cos(goal[2])]])
            goal_vec += list(Rg.T @ (finger_goal - goal[:2]))
        solver = CRISP(nlp, nlp.N, CRISPConfig(**cfg.crisp))

        def solve(guesses):
            S = len(guesses)
            z0 = nlp.pack(torch.from_numpy(np.stack([g[0] for g in guesses])),
                          torch.from_numpy(np.stack([g[1] for g in guesses])))
            res = solver.solve(torch.from_numpy(x0)[None].repeat(S, 1),
                               {"goal": torch.tensor([goal_vec] * S, dtype=torch.float64)}, z0=z0)
            costs = [nlp.cost(res.states[b].numpy()) if res.status[b] == "converged" else math.inf for b in range(S)]
            return res, costs

        if starts is not None:
            guesses, n_extra = list(starts), 0
        else:
            guesses, n_extra = self._guesses(ms, vals, x0), 0
            if extra is not None and not any(v is None for v in extra[1]):
                first = self._guesses(*extra, x0)
                guesses, n_extra = first + guesses, len(first)  # the last stays the graph's (perturbed below)
            if cfg.rounding_starts > 0:
                guesses += self._perturbed(guesses[-1], cfg.rounding_starts, spread=3.0, seed_offset=1)
        res, costs = solve(guesses)
        t, retried = max(res.time), False
        if starts is None and not any(math.isfinite(c) for c in costs) and cfg.rounding_retries > 0:
            res, costs = solve(self._perturbed(guesses[-1], cfg.rounding_retries))
            t, retried = t + max(res.time), True
        b = int(np.argmin(costs))
        ok = res.status[b] == "converged"
        return dict(success=ok, status=res.status[b], cost=costs[b] if ok else float("nan"),
                    iterations=res.iterations[b], max_violation=res.max_violation[b], time=t,
                    retried=retried, start=b, from_restriction=bool(not retried and b < n_extra),
                    states=res.states[b].numpy(), controls=res.controls[b].numpy())

    def _guesses(self, ms, vals, x0) -> list[tuple[np.ndarray, np.ndarray]]:
        """``[(states (N + 1, 6), controls (N, 2)), ...]``: the relaxed values, and the same with mixed
        rotations interpolated where there are any."""
        out = []
        for min_norm in (0.0, self.cfg.rotation_min_norm):
            st, co = guess_from_relaxation(ms, vals, min_norm=min_norm)
            st[0] = x0
            if not out or not np.allclose(st, out[-1][0]):
                out.append((st, co))
        return out

    def _perturbed(self, guess, count: int, spread: float = 1.0,
                   seed_offset: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
        """``count`` seeded perturbations of ``guess`` (positions by a fifth of the object's radius,
        angles by 0.3 rad, forces by a quarter of f_max, each times a factor spread evenly from 1 to
        ``spread``), the first knot kept."""
        rng = np.random.default_rng(self.cfg.seed + seed_offset)
        out = []
        for j in range(count):
            m = 1.0 + (spread - 1.0) * j / max(count - 1, 1)
            st, co = guess[0].copy(), guess[1].copy()
            st[1:, [0, 1, 4, 5]] += rng.normal(0.0, m * 0.2 * self.geom.radius, (len(st) - 1, 4))
            th = np.arctan2(st[1:, 3], st[1:, 2]) + rng.normal(0.0, m * 0.3, len(st) - 1)
            st[1:, 2], st[1:, 3] = np.cos(th), np.sin(th)
            out.append((st, co + rng.normal(0.0, m * 0.25 * self.f_max, co.shape)))
        return out


def candidate_paths(flows: dict, source: str, target: str, count: int, rng) -> list[list[str]]:
    """Source-target paths through edges with positive relaxed flow: the greedy (largest-flow) path
    first, then randomised depth-first searches that pick edges in proportion to their flow."""
    out = {}
    adj: dict[str, list[tuple[str, float]]] = {}
    for (a, b), y in flows.items():
        if y is not None and y > 1e-4:
            adj.setdefault(a, []).append((b, y))

    def walk(greedy: bool):
        path, dead = [source], set()
        while path:
            if path[-1] == target:
                return path
            nxt = [(b, y) for b, y in adj.get(path[-1], []) if b not in path and b not in dead]
            if not nxt:
                dead.add(path.pop())
                continue
            if greedy:
                path.append(max(nxt, key=lambda t: t[1])[0])
            else:
                w = np.array([y for _, y in nxt])
                path.append(nxt[int(rng.choice(len(nxt), p=w / w.sum()))][0])
        return None

    p = walk(True)
    if p:
        out[tuple(p)] = p
    for _ in range(20 * count):
        if len(out) >= count:
            break
        p = walk(False)
        if p:
            out.setdefault(tuple(p), p)
    return list(out.values())


def _chain_name(chain: list[int]) -> str:
    """The chain graph's vertex for the regions ``chain``: ``[4, 3]`` -> ``chain_4-3`` (see _unchain)."""
    return "chain_" + "-".join(map(str, chain))


def _unchain(path: list[str]) -> list[str]:
    """A path of the chain graph in the one-layer graph's mode names: ``chain_4-3`` -> ``free_4, free_3``;
    ``enter_i`` dropped."""
    out = []
    for n in path:
        if n.startswith("chain_"):
            out += [f"free_{j}" for j in n[len("chain_"):].split("-")]
        elif not n.startswith("enter_"):
            out.append(n)
    return out


def _relaxed_values(ms, handle) -> list:
    """Each mode's values in a solved relaxation (None where the mode carried no flow)."""
    vals = []
    for m in ms:
        if m.kind == "contact":
            mom = handle[m.name]
            vals.append(m.values(mom) if mom.X[0].value is not None else None)
        else:
            pose, f = handle[m.name]
            vals.append(None if pose.value is None else {"pose": pose.value, "f": f.value})
    return vals


def _solved_value(info) -> float | None:
    """A relaxation's value where it was solved (optimal or optimal_inaccurate), else None (an
    exception from the solve included)."""
    if isinstance(info, Exception) or info["status"] not in ("optimal", "optimal_inaccurate") or info["value"] is None:
        return None
    return float(info["value"])


def _problem(start, finger_start, goal, finger_goal):
    """The checked ``(start, finger_start, goal, finger_goal)`` of one plan (``finger_goal`` may be None)."""
    return (_pose("start", start), _point("finger_start", finger_start), _pose("goal", goal),
            None if finger_goal is None else _point("finger_goal", finger_goal))


def _failed(msg, t, status="error") -> GCSPlan:
    return GCSPlan(msg, [], None, None, None, float("nan"), float("nan"), float("nan"), t, 0.0, [], status)


def _pose(name, v) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite (x, y, theta) pose, got {v!r}")
    return a


def _point(name, v) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite (x, y) point, got {v!r}")
    return a


def _progress_printer(progress: bool):
    """A function that prints a stage line to stderr when ``progress``, else does nothing."""
    import sys

    if not progress:
        return lambda msg: None
    return lambda msg: print(msg, file=sys.stderr, flush=True)
