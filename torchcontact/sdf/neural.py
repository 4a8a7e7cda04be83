"""A learned SDF: Fourier features and a small MLP, trained by ``training/`` to fit a ground truth.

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

from .base import SDF

FORMAT = "torchcontact.NeuralSDF/1"
_ARCH_KEYS = ("dim", "hidden", "layers", "frequencies", "sigma", "seed")


class NeuralSDF(nn.Module, SDF):
    """phi(x) = scale * MLP([x_n, sin(2 pi B x_n), cos(2 pi B x_n)]) with x_n = (x - centre) / scale.

    ``B`` is a fixed Gaussian matrix (``frequencies`` rows, std ``sigma``) drawn from ``seed``; the
    network sees the box ``centre +- scale``, and outside it the value grows with the distance to it.
    ``points: (..., dim) m -> (...) m``; gradients and normals by autograd.
    """

    def __init__(self, dim: int = 2, hidden: int = 64, layers: int = 3, frequencies: int = 32, sigma: float = 2.0,
                 centre=None, scale: float = 0.1, seed: int = 0, meta: dict | None = None):
        nn.Module.__init__(self)
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim!r}")
        self.dim = dim
        self.arch = dict(dim=dim, hidden=int(hidden), layers=int(layers), frequencies=int(frequencies),
                         sigma=float(sigma), seed=int(seed))
        g = torch.Generator().manual_seed(int(seed))
        self.register_buffer("B", torch.randn(frequencies, dim, generator=g) * sigma)
        self.register_buffer("centre", torch.zeros(dim) if centre is None else torch.as_tensor(centre, dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(float(scale)))
        width = dim + 2 * frequencies
        mods: list[nn.Module] = []
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), nn.Softplus(beta=100)]
            width = hidden
        mods.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*mods)
        self.meta = dict(meta or {})

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = (points.to(self.B.dtype) - self.centre) / self.scale
        # Beyond the trained box [-1, 1]^d the network would extrapolate its Fourier features; use
        # phi(clamp(x)) + |x - clamp(x)| instead: positive, growing, never an underestimate.
        xc = x.clamp(-1.0, 1.0)
        z = 2 * math.pi * xc @ self.B.T
        h = torch.cat((xc, torch.sin(z), torch.cos(z)), dim=-1)
        out = self.net(h).squeeze(-1) + (x - xc).norm(dim=-1)
        return (out * self.scale).to(points.dtype)

    def _distance(self, points):
        return self.forward(points)

    def bounds(self):
        lo, hi = self.meta.get("bounds", ([-1.0] * self.dim, [1.0] * self.dim))
        return tuple(lo), tuple(hi)

    # --- checkpoints ----------------------------------------------------------------------------
    def save(self, path) -> None:
        """Write atomically: a temporary file beside ``path``, then rename."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        blob = {"format": FORMAT, "arch": self.arch, "meta": self.meta,
                "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()}}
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
        model = cls(**arch, centre=sd["centre"], scale=float(sd["scale"]), meta=blob.get("meta", {}))
        try:
            model.load_state_dict(sd)
        except RuntimeError as e:
            raise ValueError(f"checkpoint {path}: weights do not match the architecture {arch}: {e}") from None
        return model.eval().requires_grad_(False)  # for planning; call requires_grad_() to fine-tune
