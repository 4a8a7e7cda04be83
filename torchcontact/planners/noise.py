"""Counter-based Gaussian noise: one stream per problem seed, identical on every device.

Noise for problem b depends only on (seed_b, counter, element index), so a batch of B problems
draws exactly what B single-problem calls with the same seeds draw, with no Python loop over
problems and no generator state to carry between devices.
"""
from __future__ import annotations

import math

import torch

_GAMMA = -7046029254386353131  # 0x9E3779B97F4A7C15 as int64
_M1 = -4658895280553007687  # 0xBF58476D1CE4E5B9
_M2 = -7723592293110705685  # 0x94D049BB133111EB
_CONSTS: dict = {}


def hash_constants(device) -> dict[str, torch.Tensor]:
    """SplitMix64's constants and shift masks as 0-dim int64 tensors on ``device``.

    Tensors, not Python ints: inductor folds 64-bit Python constants symbolically and spent minutes
    compiling the hash that way; as tensor inputs it compiles in seconds into one fused kernel.
    """
    key = torch.device(device)
    if key not in _CONSTS:
        t = lambda v: torch.tensor(v, dtype=torch.int64, device=key)  # noqa: E731
        _CONSTS[key] = dict(gamma=t(_GAMMA), m1=t(_M1), m2=t(_M2), k30=t((1 << 34) - 1), k27=t((1 << 37) - 1),
                            k31=t((1 << 33) - 1), k40=t((1 << 24) - 1), k24=t(0xFFFFFF))
    return _CONSTS[key]


def _srl(x: torch.Tensor, s: int, mask: torch.Tensor) -> torch.Tensor:
    """Logical right shift of int64 (torch's >> is arithmetic); ``mask`` = 2**(64-s) - 1."""
    return (x >> s) & mask


def splitmix64(x: torch.Tensor, c: dict | None = None) -> torch.Tensor:
    """SplitMix64 finaliser on int64 tensors (wrap-around arithmetic). ``(...) -> (...)``;
    ``c``: :func:`hash_constants` for ``x``'s device (looked up if not given)."""
    c = hash_constants(x.device) if c is None else c
    x = x + c["gamma"]
    x = (x ^ _srl(x, 30, c["k30"])) * c["m1"]
    x = (x ^ _srl(x, 27, c["k27"])) * c["m2"]
    return x ^ _srl(x, 31, c["k31"])


def gaussian(seeds: torch.Tensor, counter, shape: tuple[int, ...], dtype=torch.float32,
             consts: dict | None = None) -> torch.Tensor:
    """Standard normal noise ``(B, *shape)`` for int64 ``seeds (B,)`` at draw number ``counter``
    (an int or a 0-dim int64 tensor; a tensor keeps compiled callers from recompiling per draw).

    ``consts``: :func:`hash_constants` for ``seeds``' device, passed in by compiled callers so the
    constants are graph inputs (looked up here otherwise).
    """
    c = hash_constants(seeds.device) if consts is None else consts
    n = math.prod(shape)
    half = (n + 1) // 2
    counter = torch.as_tensor(counter, dtype=torch.int64, device=seeds.device)
    key = splitmix64(splitmix64(seeds.to(torch.int64), c) ^ splitmix64(counter, c), c)
    idx = torch.arange(half, device=seeds.device, dtype=torch.int64)
    bits = splitmix64(key[:, None] + idx * c["gamma"], c)
    # two 24-bit uniforms per 64-bit word (exact in float32), then Box-Muller
    u1 = (_srl(bits, 40, c["k40"]).to(dtype) + 0.5) * (1.0 / (1 << 24))
    a = ((bits >> 16) & c["k24"]).to(dtype) * (2.0 * math.pi / (1 << 24))
    r = torch.sqrt(-2.0 * torch.log(u1))
    z = torch.cat((r * torch.cos(a), r * torch.sin(a)), dim=-1)[:, :n]
    return z.reshape((seeds.shape[0],) + tuple(shape))
