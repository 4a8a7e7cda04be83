"""A learned SDF: a small MLP on a multiresolution grid encoding (or on Fourier features), trained
by ``training/`` to fit a ground truth.

Checkpoints carry their metadata (shape, bounds and scale, source-mesh hash, architecture,
training settings, accuracy) and loading validates it.
"""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import torch
from torch import nn

from .._checks import check_points
from .base import SDF

FORMAT = "torchcontact.NeuralSDF/1"
_ARCH_KEYS = ("dim", "hidden", "layers", "frequencies", "sigma", "seed")
ENCODINGS = ("grid", "fourier")
# SiLU is much cheaper than softplus on a CPU (forward and backward) and fits as well here
ACTIVATIONS = {"softplus": lambda: nn.Softplus(beta=100), "silu": nn.SiLU}
# Value-and-gradient queries run in blocks of this many points: the activations of a block stay in
# cache, which on a CPU is faster at 1e6 points than one pass through main memory.
QUERY_BLOCK = 1 << 16
PLANE_AXES = ((0, 1), (0, 2), (1, 2))


def grid_resolutions(levels: int, base: int, finest: int) -> list[int]:
    """Cells per axis of each level, geometric from ``base`` to ``finest``."""
    if levels == 1:
        return [int(base)]
    g = (finest / base) ** (1.0 / (levels - 1))
    return [int(round(base * g ** i)) for i in range(levels)]


class NeuralSDF(nn.Module, SDF):
    """phi(x) = scale * MLP([x_n, encoding(x_n)]) with x_n = (x - centre) / (scale * axis_scale) in [-1, 1]^dim.

    ``encoding="grid"`` (the default): ``levels`` dense grids of learned ``features``-vectors, from
    ``base_resolution`` to ``finest_resolution`` cells per axis, each read by bilinear / trilinear
    interpolation (Instant-NGP's multiresolution encoding without the hash: the grids are small in
    2D and moderate in 3D). The coarse levels carry the far field, the fine ones sharp corners, so the
    MLP after them can be small and fast. ``encoding="fourier"``: ``[sin, cos](2 pi B x_n)`` with a
    fixed Gaussian ``B`` (``frequencies`` rows, std ``sigma``) drawn from ``seed``.
    The network sees the box ``centre +- scale * axis_scale`` (``axis_scale (dim,)`` in (0, 1], ones by
    default: a flat object's box is flat too, so its short axis gets the grids' cells at a finer
    pitch); outside it the value grows with the distance to it.
    ``points: (..., dim) m -> (...) m``; gradients and normals by autograd.
    """

    def __init__(self, dim: int = 2, hidden: int = 64, layers: int = 3, frequencies: int = 32, sigma: float = 2.0,
                 centre=None, scale: float = 0.1, seed: int = 0, meta: dict | None = None, encoding: str = "fourier",
                 levels: int = 8, features: int = 2, base_resolution: int = 8, finest_resolution: int = 128,
                 activation: str = "softplus", axis_scale=None, planes=()):
        nn.Module.__init__(self)
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim!r}")
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
        planes = [int(r) for r in planes]
        if planes and (dim != 3 or encoding != "grid" or min(planes) < 1):
            raise ValueError(f"planes (tri-plane levels) need dim 3, the grid encoding and resolutions >= 1, "
                             f"got dim {dim}, encoding {encoding!r}, planes {planes}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {tuple(ACTIVATIONS)}, got {activation!r}")
        self.dim = dim
        self.encoding = encoding
        self.arch = dict(dim=dim, hidden=int(hidden), layers=int(layers), frequencies=int(frequencies),
                         sigma=float(sigma), seed=int(seed), encoding=encoding, activation=activation)
        g = torch.Generator().manual_seed(int(seed))
        self.register_buffer("centre", torch.zeros(dim) if centre is None else torch.as_tensor(centre, dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(float(scale)))
        a = torch.ones(dim) if axis_scale is None else torch.as_tensor(axis_scale, dtype=torch.float32).flatten()
        if a.numel() != dim or not ((a > 0) & (a <= 1)).all():
            raise ValueError(f"axis_scale must have {dim} entries in (0, 1], got {a.tolist()}")
        self.register_buffer("axis_scale", a)
        if encoding == "fourier":
            self.register_buffer("B", torch.randn(frequencies, dim, generator=g) * sigma)
            width = dim + 2 * frequencies
        else:
            if min(levels, features, base_resolution) < 1 or finest_resolution < base_resolution:
                raise ValueError(f"grid encoding needs levels, features, base_resolution >= 1 and finest_resolution "
                                 f">= base_resolution, got {levels}, {features}, {base_resolution}, {finest_resolution}")
            self.arch.update(levels=int(levels), features=int(features), base_resolution=int(base_resolution),
                             finest_resolution=int(finest_resolution))
            # small uniform init, as Instant-NGP: the MLP starts from a nearly constant encoding
            self.grids = nn.ParameterList(
                nn.Parameter((torch.rand(1, features, *(r + 1,) * dim, generator=g) * 2 - 1) * 1e-4)
                for r in grid_resolutions(levels, base_resolution, finest_resolution))
            width = dim + levels * features
            if planes:
                self.arch.update(planes=planes)
                # three axis-aligned planes per resolution (xy, xz, yz): fine pitches at 2D memory cost
                self.planes = nn.ParameterList(
                    nn.Parameter((torch.rand(1, features, r + 1, r + 1, generator=g) * 2 - 1) * 1e-4)
                    for r in planes for _ in PLANE_AXES)
                width += 3 * len(planes) * features
        mods: list[nn.Module] = []
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), ACTIVATIONS[activation]()]
            width = hidden
        mods.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*mods)
        self.meta = dict(meta or {})

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = (points.to(self.centre.dtype) - self.centre) / (self.scale * self.axis_scale)
        # Beyond the trained box [-1, 1]^d the network would extrapolate its Fourier features; use
        # phi(clamp(x)) + |x - clamp(x)| instead: positive, growing, never an underestimate.
        xc = x.clamp(-1.0, 1.0)
        e = (x - xc) * self.axis_scale
        # |e| smoothed by 1e-15 at 0, as the column query does: norm()'s second derivative is NaN at 0
        out = self.net(torch.cat((xc, self._encode(xc)), dim=-1)).squeeze(-1) + torch.sqrt((e * e).sum(-1) + 1e-30)
        return (out * self.scale).to(points.dtype)

    def _encode(self, xc: torch.Tensor) -> torch.Tensor:
        """``xc: (..., dim)`` in [-1, 1] -> ``(..., width - dim)``."""
        if self.encoding == "fourier":
            z = 2 * math.pi * xc @ self.B.T
            return torch.cat((torch.sin(z), torch.cos(z)), dim=-1)
        lead = xc.shape[:-1]
        n = xc[..., 0].numel()
        # grid_sample reads (x, y[, z]) as (last, second-last[, third-last]) grid axis; the grids are
        # learned, so any fixed axis order is fine
        g = xc.reshape((1, 1, n, self.dim) if self.dim == 2 else (1, 1, 1, n, self.dim))
        feats = [torch.nn.functional.grid_sample(G, g, mode="bilinear", padding_mode="border", align_corners=True)
                 .reshape(G.shape[1], n) for G in self.grids]
        if hasattr(self, "planes"):
            pair = [xc.reshape(1, 1, n, 3)[..., list(ax)] for ax in PLANE_AXES]
            feats += [torch.nn.functional.grid_sample(P, pair[i % 3], mode="bilinear", padding_mode="border",
                                                      align_corners=True).reshape(P.shape[1], n)
                      for i, P in enumerate(self.planes)]
        return torch.cat(feats, dim=0).T.reshape(*lead, -1)

    def _distance(self, points):
        return self.forward(points)

    # --- closed-form input gradient, for compiled code ------------------------------------------
    def value_and_gradient_columns(self, cols):
        """The same function and its input gradient in closed form, on coordinate columns.

        ``cols``: ``dim`` tensors ``(...)`` m -> ``(distance (...) m, dphi/dx_0 (...), ..., dphi/dx_dim-1)``.
        Fields first, so compiled code reads and writes contiguous vectors: under ``torch.compile`` it
        fuses into a few kernels around the MLP's matmuls, where autograd's ``grid_sample`` backward
        cannot be fused. Eager it is slower than autograd (one small gather per corner, feature and
        level), so eager queries keep autograd; :class:`CompiledSDF` uses this. (Inlined into a
        compiled MPPI rollout, once per time step, it made inductor's compile run past 10 minutes,
        so ``distance_and_gradient`` does not switch to it under ``torch.compile``.)
        The tests check it against autograd.
        """
        dt = self.centre.dtype
        xs = [(c.to(dt) - self.centre[a]) / (self.scale * self.axis_scale[a]) for a, c in enumerate(cols)]
        xcs = [x.clamp(-1.0, 1.0) for x in xs]
        rows, jac = list(xcs), [[] for _ in xcs]  # jac[a][k]: d encoding_k / d xc_a (None: zero)
        if self.encoding == "fourier":
            zs = [2 * math.pi * sum(b[a] * xc for a, xc in enumerate(xcs)) for b in self.B]
            sin, cos = [torch.sin(z) for z in zs], [torch.cos(z) for z in zs]
            rows += sin + cos  # the order of _encode: every sine, then every cosine
            for a in range(self.dim):
                jac[a] += [2 * math.pi * b[a] * c for b, c in zip(self.B, cos)]
                jac[a] += [-2 * math.pi * b[a] * s for b, s in zip(self.B, sin)]
        else:
            # (grid, the axes it reads): the dim-D levels, then each tri-plane on its pair of axes
            levels = [(G, tuple(range(self.dim))) for G in self.grids]
            if hasattr(self, "planes"):
                levels += [(P, PLANE_AXES[i % 3]) for i, P in enumerate(self.planes)]
            for G, axes in levels:
                r = G.shape[-1] - 1
                flat = G.reshape(G.shape[1], -1).to(dt)
                # grid_sample's order: x indexes the last grid axis, y the one before[, z the third-last]
                strides = [1, r + 1, (r + 1) ** 2][:len(axes)]
                f, idx = [], 0
                for a, st in zip(axes, strides):
                    u = (xcs[a] + 1) * (0.5 * r)
                    i = u.floor().clamp_max(r - 1)
                    f.append(u - i)
                    idx = idx + i.long() * st
                for feat in flat:
                    for a in range(self.dim):
                        if a not in axes:
                            jac[a].append(None)  # a plane does not read this axis
                    if len(axes) == 2:
                        v00, v10, v01, v11 = (feat[idx + o] for o in (0, 1, r + 1, r + 2))
                        fx, fy = f
                        c1, c2, c3 = v10 - v00, v01 - v00, v11 - v10 - v01 + v00
                        rows.append(v00 + fx * (c1 + c3 * fy) + c2 * fy)
                        jac[axes[0]].append((c1 + c3 * fy) * (0.5 * r))
                        jac[axes[1]].append((c2 + c3 * fx) * (0.5 * r))
                    else:
                        sy, sz = strides[1], strides[2]
                        v = {(a, b, c): feat[idx + a + b * sy + c * sz] for a in (0, 1) for b in (0, 1) for c in (0, 1)}
                        fx, fy, fz = f
                        c0 = v[0, 0, 0]
                        c1, c2, c3 = v[1, 0, 0] - c0, v[0, 1, 0] - c0, v[0, 0, 1] - c0
                        c4 = v[1, 1, 0] - v[1, 0, 0] - v[0, 1, 0] + c0
                        c5 = v[1, 0, 1] - v[1, 0, 0] - v[0, 0, 1] + c0
                        c6 = v[0, 1, 1] - v[0, 1, 0] - v[0, 0, 1] + c0
                        c7 = (v[1, 1, 1] - v[1, 1, 0] - v[1, 0, 1] - v[0, 1, 1] + v[1, 0, 0] + v[0, 1, 0]
                              + v[0, 0, 1] - c0)
                        px = c1 + c4 * fy + c5 * fz + c7 * fy * fz
                        rows.append(c0 + c2 * fy + c3 * fz + c6 * fy * fz + fx * px)
                        jac[0].append(px * (0.5 * r))
                        jac[1].append((c2 + c4 * fx + c6 * fz + c7 * fx * fz) * (0.5 * r))
                        jac[2].append((c3 + c5 * fx + c6 * fy + c7 * fx * fy) * (0.5 * r))
        h = torch.stack(rows, dim=-1)
        lins = [m for m in self.net if isinstance(m, nn.Linear)]
        zs = []
        for lin in lins[:-1]:
            z = torch.nn.functional.linear(h, lin.weight, lin.bias)
            zs.append(z)
            h = self.net[1](z)
        out = torch.nn.functional.linear(h, lins[-1].weight, lins[-1].bias).squeeze(-1)
        g = lins[-1].weight[0].expand(*out.shape, -1)  # (..., width): also with no hidden layer
        beta = getattr(self.net[1], "beta", None) if len(self.net) > 1 else None  # layers=0: no activation
        for lin, z in zip(reversed(lins[:-1]), reversed(zs)):
            if beta is None:  # SiLU: d/dz z sigmoid(z) = s (1 + z (1 - s))
                s = torch.sigmoid(z)
                g = (g * (s * (1 + z * (1 - s)))) @ lin.weight
            else:  # Softplus(beta) with torch's threshold of 20: slope 1 above it
                g = (g * torch.where(z * beta > 20, 1.0, torch.sigmoid(z * beta))) @ lin.weight
        g = g.movedim(-1, 0)  # (width, ...): fields first
        enc_g = g[self.dim:]
        res = [(x - xc) * a for x, xc, a in zip(xs, xcs, self.axis_scale)]
        rn = torch.sqrt(sum(e * e for e in res) + 1e-30)
        grads = []
        for a, (x, e) in enumerate(zip(xs, res)):
            gxc = g[a] + sum(enc_g[k] * j for k, j in enumerate(jac[a]) if j is not None)
            # clamp passes the slope where |x| <= 1 (as autograd's clamp does); outside, |r| adds its own
            grads.append(((x.abs() <= 1) * gxc + e * self.axis_scale[a] / rn) / self.axis_scale[a])
        odt = cols[0].dtype
        return ((out + rn) * self.scale).to(odt), *(gr.to(odt) for gr in grads)

    def distance_and_gradient(self, points):
        """``points: (..., dim) m -> (distance (...) m, gradient (..., dim))``, by autograd.

        Without a graph to keep, large queries run in blocks of ``QUERY_BLOCK`` points (cache reuse).
        """
        check_points("points", points, self.dim)
        n = points[..., 0].numel()
        if (torch.is_grad_enabled() and (points.requires_grad or self.parameters_require_grad())) or n <= QUERY_BLOCK:
            return self.autograd_distance_and_gradient(points)
        flat = points.reshape(n, self.dim)
        d, g = zip(*(self.autograd_distance_and_gradient(flat[i:i + QUERY_BLOCK]) for i in range(0, n, QUERY_BLOCK)))
        return torch.cat(d).reshape(points.shape[:-1]), torch.cat(g).reshape(points.shape)

    def bounds(self):
        lo, hi = self.meta.get("bounds", ([-1.0] * self.dim, [1.0] * self.dim))
        return tuple(lo), tuple(hi)

    # --- checkpoints ----------------------------------------------------------------------------
    def save(self, path) -> None:
        """Write atomically: a temporary file beside ``path``, then rename. Grid features as float16."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        # grid features are stored as float16 (a 3D grid would not fit in 1 MB otherwise; the
        # rounding changes distances by well under a micrometre on the shipped shapes)
        sd = {k: (v.detach().cpu().half() if k.startswith(("grids.", "planes.")) else v.detach().cpu())
              for k, v in self.state_dict().items()}
        blob = {"format": FORMAT, "arch": self.arch, "meta": self.meta, "state_dict": sd}
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        os.close(fd)
        torch.save(blob, tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes it private
        os.replace(tmp, path)

    @classmethod
    def load(cls, path, map_location="cpu") -> "NeuralSDF":
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"checkpoint {path} does not exist")
        try:
            blob = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as e:
            raise ValueError(f"checkpoint {path} could not be read: {e}") from None
        if not isinstance(blob, dict) or blob.get("format") != FORMAT:
            raise ValueError(f"checkpoint {path} is not a {FORMAT} file (format {blob.get('format') if isinstance(blob, dict) else None!r})")
        arch = blob.get("arch", {})
        missing = [k for k in _ARCH_KEYS if k not in arch]
        if missing:
            raise ValueError(f"checkpoint {path}: architecture lacks {missing}")
        sd = blob["state_dict"]
        if isinstance(sd, dict) and "centre" in sd and "axis_scale" not in sd:  # written before axis_scale
            sd = {**sd, "axis_scale": torch.ones_like(sd["centre"])}
        try:
            model = cls(**arch, centre=sd["centre"], scale=float(sd["scale"]), meta=blob.get("meta", {}))
        except (TypeError, ValueError) as e:
            raise ValueError(f"checkpoint {path}: unsupported architecture {arch} (from another version?): {e}") from None
        try:
            model.load_state_dict(sd)
        except RuntimeError as e:
            raise ValueError(f"checkpoint {path}: weights do not match the architecture {arch}: {e}") from None
        scale = float(model.scale)
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"checkpoint {path}: scale must be finite and > 0, got {scale!r}")
        for name, t in list(model.named_parameters()) + list(model.named_buffers()):
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                raise ValueError(f"checkpoint {path}: {name} holds NaN or inf (a diverged training?)")
        return model.eval().requires_grad_(False)  # for planning; call requires_grad_() to fine-tune
