"""Input validation shared by every module: errors name the argument, the value and what was expected."""
from __future__ import annotations

import math

import torch


def check_positive(name: str, value, allow_zero: bool = False) -> float:
    """Return ``value`` as float, raising ``ValueError`` unless it is finite and > 0 (or >= 0)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    ok = v >= 0 if allow_zero else v > 0
    if not (math.isfinite(v) and ok):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value!r}")
    return v


def check_vector(name: str, value, length: int, positive: bool = False) -> tuple[float, ...]:
    """Return ``value`` as a tuple of ``length`` floats (finite, and > 0 if ``positive``)."""
    if torch.is_tensor(value):
        value = value.detach().cpu().flatten().tolist()
    try:
        vals = tuple(float(v) for v in value)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of {length} numbers, got {value!r}") from None
    if len(vals) != length:
        raise ValueError(f"{name} must have {length} entries, got {len(vals)}: {value!r}")
    for v in vals:
        if not math.isfinite(v) or (positive and v <= 0):
            what = "finite and > 0" if positive else "finite"
            raise ValueError(f"every entry of {name} must be {what}, got {value!r}")
    return vals


def check_points(name: str, points: torch.Tensor, dim: int) -> torch.Tensor:
    """Check a ``(..., dim)`` floating-point tensor of points."""
    if not torch.is_tensor(points):
        raise TypeError(f"{name} must be a torch.Tensor of shape (..., {dim}), got {type(points).__name__}")
    if points.ndim == 0 or points.shape[-1] != dim:
        raise ValueError(f"{name} must have shape (..., {dim}), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {points.dtype}")
    return points


def check_finite(name: str, x: torch.Tensor) -> torch.Tensor:
    """Raise ``ValueError`` if ``x`` holds NaN or infinite entries (one host sync; call outside hot loops)."""
    if not bool(torch.isfinite(x).all()):
        bad = (~torch.isfinite(x)).nonzero()
        raise ValueError(
            f"{name} must be finite; found {bad.shape[0]} NaN/inf entries, first at index {tuple(bad[0].tolist())}"
        )
    return x


def check_last_dim(name: str, x: torch.Tensor, size: int, what: str = "") -> torch.Tensor:
    if not torch.is_tensor(x):
        raise TypeError(f"{name} must be a torch.Tensor of shape (..., {size}){what}, got {type(x).__name__}")
    if x.ndim == 0 or x.shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}){what}, got {tuple(x.shape)}")
    return x
