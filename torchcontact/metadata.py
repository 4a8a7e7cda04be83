"""What a results file records about its run: commit, machine, versions, threads, config, command."""
from __future__ import annotations

import dataclasses
import datetime
import functools
import os
import platform
import subprocess
import sys
from importlib import metadata as _md
from pathlib import Path

PACKAGES = ("torchcontact", "torch", "numpy", "scipy", "mujoco", "piqp", "clarabel", "proxsuite", "osqp", "cvxpy",
            "pytorch-kinematics", "ray")


@functools.lru_cache(maxsize=1)
def commit() -> str:
    """The source tree's git commit (``+dirty`` with uncommitted changes), or ``unknown`` outside a checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def versions() -> dict:
    """Installed versions of the packages a result depends on (None: not installed)."""
    out = {}
    for p in PACKAGES:
        try:
            out[p] = _md.version(p)
        except _md.PackageNotFoundError:
            out[p] = None
    return out


def run_metadata(cfg=None, tasks=None) -> dict:
    """The run's record: ``commit``, ``date`` (UTC), ``machine`` (CPU, cores, OS, torch's CPU capability and
    threads), ``versions``, ``command`` and, if given, the planner config and the task files."""
    import torch

    meta = dict(commit=commit(), date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                machine=dict(cpu=_cpu(), cores=os.cpu_count(), os=platform.platform(), python=platform.python_version(),
                             torch_cpu_capability=torch.backends.cpu.get_cpu_capability(),
                             torch_threads=torch.get_num_threads(),
                             cuda=torch.cuda.get_device_name(0) if torch.cuda.is_available() else None),
                versions=versions(), command=" ".join(sys.argv))
    if cfg is not None:
        meta["planner"] = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else cfg
    if tasks is not None:
        meta["tasks"] = {t.name: t.source for t in (tasks if isinstance(tasks, (list, tuple)) else [tasks])}
    return meta
