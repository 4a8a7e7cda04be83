"""Process-wide settings of a command: torch's thread count."""
from __future__ import annotations

import os

import torch


def auto_threads() -> int:
    """The thread count ``--threads auto`` picks: ``TORCHCONTACT_THREADS`` or ``OMP_NUM_THREADS`` if set,
    else the cores this process may use that the last minute's load leaves free, at least 1 and at most 8
    (docs/design/threads.md)."""
    for var in ("TORCHCONTACT_THREADS", "OMP_NUM_THREADS"):
        v = os.environ.get(var, "").strip()
        if v.isdigit() and int(v) >= 1:
            return int(v)
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    try:
        busy = int(round(os.getloadavg()[0]))
    except (AttributeError, OSError):
        busy = 0
    return max(1, min(8, cores - busy))


def set_threads(threads) -> int:
    """Set torch's intra-op threads: a count >= 1, or ``"auto"`` (:func:`auto_threads`). Returns the count."""
    n = auto_threads() if threads in (None, "auto") else int(threads)
    if n < 1:
        raise ValueError(f"threads must be >= 1 or 'auto', got {threads!r}")
    torch.set_num_threads(n)
    return n
