"""Peak memory of a torch computation, measured by running it once on a small probe."""
from __future__ import annotations

import dataclasses
import os
import weakref

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves


class PeakBytes(TorchDispatchMode):
    """Counts the bytes of the tensors that ops create while they live; ``peak`` is the most at once."""

    def __init__(self):
        super().__init__()
        self.live, self.now, self.peak = {}, 0, 0

    def _free(self, key: int) -> None:
        self.now -= self.live.pop(key, 0)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        inputs = {t.untyped_storage().data_ptr() for t in tree_leaves((args, kwargs)) if isinstance(t, torch.Tensor)}
        for t in tree_leaves(out):
            if isinstance(t, torch.Tensor):
                storage = t.untyped_storage()
                key = storage.data_ptr()
                if key and key not in self.live and key not in inputs:  # a view holds no new memory
                    self.live[key] = storage.nbytes()
                    self.now += storage.nbytes()
                    weakref.finalize(t, self._free, key)
        self.peak = max(self.peak, self.now)
        return out


def peak_bytes(fn, *args, **kwargs) -> int:
    """Bytes of the intermediates ``fn(*args, **kwargs)`` holds at its peak, without gradients (its result
    counts; its inputs do not)."""
    with torch.no_grad(), PeakBytes() as mode:
        out = fn(*args, **kwargs)
        peak = mode.peak
    del out
    return peak


def device_memory(device: torch.device) -> int:
    """Bytes of memory on ``device``: a GPU's total, or this machine's RAM (0 where the OS does not say)."""
    if device.type == "cuda":
        return torch.cuda.get_device_properties(device).total_memory
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


def first_problem(v):
    """The first problem of a batched value: a tensor ``(B, ...) -> (1, ...)``, a dataclass or dict of
    them field by field; anything else as it is."""
    if isinstance(v, torch.Tensor):
        return v[:1] if v.ndim else v
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return dataclasses.replace(v, **{f.name: first_problem(getattr(v, f.name)) for f in dataclasses.fields(v)
                                         if getattr(v, f.name) is not None})
    if isinstance(v, dict):
        return {k: first_problem(x) for k, x in v.items()}
    return v
