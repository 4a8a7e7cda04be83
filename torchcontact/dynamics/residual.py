"""A learned correction of the pushing model's object motion: a small ensemble of MLPs fitted to logged
pushes (``torchcontact fit-model``) where the quasi-static physics cannot explain them.

Per control step the model's own object displacement ``d`` (body frame: x m, y m, theta * L m, with L the
object's size) becomes ``d + M d``, where ``M (3, 3)`` is the members' (shrunk) mean output for the features
``(pusher x / L, pusher y / L, command x / v_max, command y / v_max, d / (v_max dt))`` (pusher position and
command in the object's frame at the step's start). Where the physics leaves the object still (free
motion, the pusher moving away) ``d = 0`` and the correction is exactly zero. Each member's entries
are bounded by :data:`BOUND`, and the members' mean is shrunk where they disagree. Members differ by
their initial weights and bootstrap resample; their out-of-bag errors decide whether the fit keeps
the residual (:func:`torchcontact.sysid.fit`). Design notes: ``docs/design/model_fit.md``.
"""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import torch
from torch import nn

FORMAT = "torchcontact.TwistResidual/1"
BOUND = 0.5  # each member's entries of M lie within +-BOUND: a correction of the physics, not a replacement
FEATURES = 7  # pusher x, y / L; command x, y / v_max; model displacement x, y, theta L / (v_max dt)


def _softsign(x: torch.Tensor) -> torch.Tensor:
    """``x / (1 + |x|)``: smooth like tanh, a third of its cost on a CPU."""
    return x / (1 + x.abs())


class TwistResidual(nn.Module):
    """``members`` MLPs ``7 -> hidden -> hidden -> 9`` (softsign), their last layer zero at creation (``M = 0``:
    the physics unchanged). ``length`` m: the object's size L; ``max_speed`` m/s and ``dt`` s: the scales
    of the features (the task's), checked against a model that loads it. ``meta``: the task name and
    object fingerprint it was fitted to."""

    def __init__(self, length: float, max_speed: float, dt: float, members: int = 5, hidden: int = 8,
                 seed: int = 0, meta: dict | None = None):
        super().__init__()
        for k, v in (("length", length), ("max_speed", max_speed), ("dt", dt)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TwistResidual: {k} must be a finite number > 0, got {v!r}")
        if members < 1 or hidden < 1:
            raise ValueError(f"TwistResidual: members and hidden must be >= 1, got {members}, {hidden}")
        self.length, self.max_speed, self.dt = float(length), float(max_speed), float(dt)
        self.members, self.hidden = int(members), int(hidden)
        self.meta = dict(meta or {})
        g = torch.Generator().manual_seed(seed)
        init = lambda i, o: torch.randn(members, i, o, generator=g, dtype=torch.float64) / math.sqrt(i)  # noqa: E731
        zeros = lambda *shape: torch.zeros(members, *shape, dtype=torch.float64)  # noqa: E731
        self.w1, self.b1 = nn.Parameter(init(FEATURES, hidden)), nn.Parameter(zeros(1, hidden))
        self.w2, self.b2 = nn.Parameter(init(hidden, hidden)), nn.Parameter(zeros(1, hidden))
        self.w3, self.b3 = nn.Parameter(zeros(hidden, 9)), nn.Parameter(zeros(1, 9))
        self.mix = None  # (members, ...) member weights summing to 1 over members, or None: their mean
        self._cache = None  # (key, weights side by side) for the members' mean

    def check_scales(self, dt: float, max_speed: float) -> None:
        """ValueError unless this residual was fitted at control period ``dt`` s and ``max_speed`` m/s."""
        for k, mine in (("dt", dt), ("max_speed", max_speed)):
            if abs(getattr(self, k) - mine) > 1e-9 * mine:
                raise ValueError(f"residual fitted at {k} {getattr(self, k)}, but this model's {k} is {mine}")

    def mixed(self, weights: torch.Tensor) -> "TwistResidual":
        """This residual (the same parameters) with member ``weights (members, ...)`` that broadcast against
        a rollout's batch dims and sum to 1 over members: one-hot rows train each member on its own
        rollouts, out-of-bag masks measure it."""
        import copy

        if weights.shape[0] != self.members:
            raise ValueError(f"weights must have {self.members} rows (one per member), got {tuple(weights.shape)}")
        out = copy.copy(self)  # shares the parameters
        out.mix = weights
        return out

    def matrix(self, f: torch.Tensor) -> torch.Tensor:
        """``f (..., 7) -> M (..., 3, 3)``: the members' mean (or :meth:`mixed`'s weighted mean) shrunk by
        their agreement, ``mean - mean var / (mean^2 + var)`` per entry (``mean`` itself for one member), so
        that where they disagree (far from the pushes they were fitted to) the physics is left as it is;
        in ``f``'s dtype."""
        E = self.members
        x = f.reshape(-1, FEATURES)
        if self.mix is None:  # the members side by side: three matrix products
            w1, b1, w2, b2, w3, b3 = self._stacked(f.dtype, f.device)
            h = _softsign(torch.addmm(b1, x, w1))
            h = _softsign(torch.addmm(b2, h, w2))
            o = torch.addmm(b3, h, w3)[:, :E * 9].reshape(-1, E, 9).movedim(1, 0)  # (E, N, 9)
            o = BOUND * _softsign(o)
            w = None
        else:
            w1, b1, w2, b2, w3, b3 = (p.to(f.dtype) for p in (self.w1, self.b1, self.w2, self.b2, self.w3, self.b3))
            h = _softsign(torch.baddbmm(b1, x.expand(E, -1, -1), w1))
            h = _softsign(torch.baddbmm(b2, h, w2))
            o = BOUND * _softsign(torch.baddbmm(b3, h, w3))  # (E, N, 9)
            w = self.mix.to(f.dtype)
            w = w.reshape(w.shape + (1,) * (f.ndim - w.ndim)).expand((E,) + f.shape[:-1]).reshape(E, -1, 1)
        mean = o.mean(0) if w is None else (w * o).sum(0)
        var = ((o - mean) ** 2).mean(0) if w is None else (w * (o - mean) ** 2).sum(0)
        shrunk = mean - mean * var / (mean * mean + var + 1e-12)  # = mean where the members agree (or are one)
        return shrunk.reshape(f.shape[:-1] + (3, 3))

    def _stacked(self, dtype, device):
        """The members' weights side by side in ``dtype`` (block-diagonal second and last layers, the last
        padded to a multiple of 16 outputs, which a CPU's matrix product takes several times faster than
        45), cached until a parameter changes."""
        ps = (self.w1, self.b1, self.w2, self.b2, self.w3, self.b3)
        key = (dtype, device, tuple(p._version for p in ps), tuple(p.data_ptr() for p in ps))
        if self._cache is None or self._cache[0] != key or torch.is_grad_enabled() and self.w1.requires_grad:
            E, H = self.members, self.hidden
            w1, b1, w2, b2, w3, b3 = (p.to(dtype=dtype, device=device) for p in ps)
            pad = (-E * 9) % 16
            self._cache = (key, (w1.permute(1, 0, 2).reshape(FEATURES, E * H), b1.reshape(E * H),
                                 torch.block_diag(*w2), b2.reshape(E * H),
                                 torch.nn.functional.pad(torch.block_diag(*w3), (0, pad)),
                                 torch.nn.functional.pad(b3.reshape(E * 9), (0, pad))))
        return self._cache[1]

    def correct(self, ox0, oy0, th0, px0, py0, ux, uy, ox, oy, th):
        """Corrected object pose after one control step: the step's start pose ``(ox0, oy0, th0)``, pusher
        ``(px0, py0)`` m and command ``(ux, uy)`` m/s, and the physics' end pose ``(ox, oy, th)``; all ``(...)``."""
        L, v = self.length, self.max_speed
        c, s = torch.cos(th0), torch.sin(th0)
        rx, ry = px0 - ox0, py0 - oy0
        dxw, dyw = ox - ox0, oy - oy0
        d = torch.stack((c * dxw + s * dyw, c * dyw - s * dxw, (th - th0) * L), -1)
        f = torch.cat((torch.stack(((c * rx + s * ry) / L, (c * ry - s * rx) / L, (c * ux + s * uy) / v,
                                    (c * uy - s * ux) / v), -1), d / (v * self.dt)), -1)
        d = d + (self.matrix(f) @ d[..., None]).squeeze(-1)
        return ox0 + c * d[..., 0] - s * d[..., 1], oy0 + s * d[..., 0] + c * d[..., 1], th0 + d[..., 2] / L

    # --- checkpoints ----------------------------------------------------------------------------
    def save(self, path) -> None:
        """Write atomically (a temporary file beside ``path``, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        blob = dict(format=FORMAT, arch=dict(length=self.length, max_speed=self.max_speed, dt=self.dt,
                                             members=self.members, hidden=self.hidden),
                    meta=self.meta, state_dict={k: v.detach().cpu() for k, v in self.state_dict().items()})
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        os.close(fd)
        try:
            torch.save(blob, tmp)
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path) -> "TwistResidual":
        """Read and check a checkpoint: its format, architecture and finite weights; ValueError names the file."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"residual {path} does not exist")
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:
            raise ValueError(f"residual {path} could not be read: {e}") from None
        if not isinstance(blob, dict) or blob.get("format") != FORMAT:
            raise ValueError(f"residual {path} is not a {FORMAT} file")
        try:
            model = cls(**blob["arch"], meta=blob.get("meta", {}))
            model.load_state_dict(blob["state_dict"])
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise ValueError(f"residual {path}: architecture or weights unreadable: {e}") from None
        for name, t in model.named_parameters():
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"residual {path}: {name} holds NaN or inf")
        return model.eval().requires_grad_(False)
