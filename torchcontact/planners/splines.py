"""Control parameterisations as linear maps from knots to per-step controls: u = W @ knots."""
from __future__ import annotations

import numpy as np
import torch

KINDS = ("none", "zero", "linear", "cubic")


def interpolation_matrix(kind: str, knot_times: np.ndarray, query_times: np.ndarray) -> np.ndarray:
    """Weights ``W (Q, H)`` with u(query) = W @ knots for a spline through ``H`` knots.

    ``zero``: hold the last knot; ``linear``; ``cubic``: Catmull-Rom (C1, interpolating, local).
    Queries outside the knot span hold the end values.
    """
    if kind not in ("zero", "linear", "cubic"):
        raise ValueError(f"spline kind must be one of {KINDS}, got {kind!r}")
    tk = np.asarray(knot_times, dtype=np.float64)
    tq = np.clip(np.asarray(query_times, dtype=np.float64), tk[0], tk[-1])
    H = len(tk)
    W = np.zeros((len(tq), H))
    if H == 1:
        W[:] = 1.0
        return W
    idx = np.clip(np.searchsorted(tk, tq, side="right") - 1, 0, H - 2)
    s = (tq - tk[idx]) / (tk[idx + 1] - tk[idx])
    rows = np.arange(len(tq))
    if kind == "zero":
        W[rows, np.where(s >= 1 - 1e-12, idx + 1, idx)] = 1.0
    elif kind == "linear":
        W[rows, idx] += 1 - s
        W[rows, idx + 1] += s
    else:
        # Hermite basis with Catmull-Rom tangents m_i = (p_{i+1} - p_{i-1}) / (t_{i+1} - t_{i-1}),
        # one-sided at the ends; every term is linear in the knots.
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        dt = tk[idx + 1] - tk[idx]
        W[rows, idx] += h00
        W[rows, idx + 1] += h01
        for which, h in ((idx, h10), (idx + 1, h11)):
            lo = np.clip(which - 1, 0, H - 1)
            hi = np.clip(which + 1, 0, H - 1)
            span = tk[hi] - tk[lo]
            coef = h * dt / span
            np.add.at(W, (rows, hi), coef)
            np.add.at(W, (rows, lo), -coef)
    return W


class ControlSpline:
    """Maps ``(..., H, nu)`` knots to ``(..., T, nu)`` controls, and shifts knots by whole control steps.

    ``kind='none'`` means one knot per control step (H = T).
    """

    def __init__(self, kind: str, horizon: int, num_knots: int | None, dt: float = 1.0):
        if kind not in KINDS:
            raise ValueError(f"spline kind must be one of {KINDS}, got {kind!r}")
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon!r}")
        self.kind, self.T = kind, int(horizon)
        if kind == "none":
            self.H = self.T
            self.W = np.eye(self.T)
            shift = np.zeros((self.T, self.T))
            shift[np.arange(self.T), np.minimum(np.arange(self.T) + 1, self.T - 1)] = 1.0
        else:
            if num_knots is None or not 1 <= int(num_knots) <= self.T:
                raise ValueError(f"num_knots must be in [1, horizon={self.T}] for a {kind} spline, got {num_knots!r}")
            self.H = int(num_knots)
            tq = np.arange(self.T) * dt
            tk = np.linspace(0.0, tq[-1], self.H) if self.H > 1 else np.zeros(1)
            self.W = interpolation_matrix(kind, tk, tq)
            # warm start: re-evaluate the old spline one step later at the knot times (Hydrax)
            shift = interpolation_matrix(kind, tk, tk + dt)
        self.S = shift
        self._cache: dict = {}

    def _mats(self, ref: torch.Tensor):
        key = (ref.device, ref.dtype)
        if key not in self._cache:
            self._cache[key] = (torch.as_tensor(self.W, dtype=ref.dtype, device=ref.device),
                                torch.as_tensor(self.S, dtype=ref.dtype, device=ref.device))
        return self._cache[key]

    def controls(self, knots: torch.Tensor) -> torch.Tensor:
        """``knots: (..., H, nu) -> (..., T, nu)``."""
        if self.kind == "none":
            return knots
        return torch.matmul(self._mats(knots)[0], knots)

    def shift(self, knots: torch.Tensor) -> torch.Tensor:
        """Knots of the same plan started one control step later (the end is held). ``(..., H, nu)``."""
        return torch.matmul(self._mats(knots)[1], knots)
