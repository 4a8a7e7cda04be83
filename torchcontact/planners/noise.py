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


def _srl(x: torch.Tensor, s: int) -> torch.Tensor:
    """Logical right shift of int64 (torch's >> is arithmetic)."""
    return (x >> s) & ((1 << (64 - s)) - 1)


def splitmix64(x: torch.Tensor) -> torch.Tensor:
    """SplitMix64 finaliser on int64 tensors (wrap-around arithmetic). ``(...) -> (...)``."""
    x = x + _GAMMA
    x = (x ^ _srl(x, 30)) * _M1
    x = (x ^ _srl(x, 27)) * _M2
    return x ^ _srl(x, 31)


def gaussian(seeds: torch.Tensor, counter, shape: tuple[int, ...], dtype=torch.float32) -> torch.Tensor:
    """Standard normal noise ``(B, *shape)`` for int64 ``seeds (B,)`` at draw number ``counter``
    (an int or a 0-dim int64 tensor; a tensor keeps compiled callers from recompiling per draw)."""
    n = math.prod(shape)
    half = (n + 1) // 2
    counter = torch.as_tensor(counter, dtype=torch.int64, device=seeds.device)
    key = splitmix64(splitmix64(seeds.to(torch.int64)) ^ splitmix64(counter))
    idx = torch.arange(half, device=seeds.device, dtype=torch.int64)
    bits = splitmix64(key[:, None] + idx * _GAMMA)
    # two 24-bit uniforms per 64-bit word, then Box-Muller
    # 24-bit integers are exact in float32
    u1 = (_srl(bits, 40).to(dtype) + 0.5) * (1.0 / (1 << 24))
    a = ((bits >> 16) & 0xFFFFFF).to(dtype) * (2.0 * math.pi / (1 << 24))
    r = torch.sqrt(-2.0 * torch.log(u1))
    z = torch.cat((r * torch.cos(a), r * torch.sin(a)), dim=-1)[:, :n]
    return z.reshape((seeds.shape[0],) + tuple(shape))
