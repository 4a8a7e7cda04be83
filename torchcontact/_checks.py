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


def check_device(device) -> torch.device:
    """``device`` as a :class:`torch.device` this torch build can use, else ``ValueError`` saying what to install."""
    try:
        d = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device {device!r} is not a device torch knows; expected cpu, cuda, cuda:N or mps") from None
    if d.type == "cuda":
        if not torch.backends.cuda.is_built():
            raise ValueError(f"device {device!r}: this torch {torch.__version__} is a CPU build; install a CUDA "
                             "build of torch (pytorch.org) to plan on a GPU, or use --device cpu")
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r}: torch was built with CUDA but finds no GPU (driver or "
                             "CUDA_VISIBLE_DEVICES?); use --device cpu")
        if d.index is not None and d.index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r}: there are {torch.cuda.device_count()} GPUs (cuda:0 to "
                             f"cuda:{torch.cuda.device_count() - 1})")
    elif d.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {device!r}: MPS is not available on this machine; use --device cpu")
    elif d.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"device {device!r}: torchcontact plans on cpu, cuda or mps")
    return d
