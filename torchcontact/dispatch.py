"""Run one function over many jobs, here one after another or as Ray tasks on a cluster, and hand back
each job's outcome as it finishes. A job that raises is an outcome with its traceback, not the end of
the others; a Ray worker that is lost is retried by Ray."""
from __future__ import annotations

import dataclasses
import os
import socket
import traceback
from typing import Any, Callable, Iterator, Sequence

from .config import ConfigError


@dataclasses.dataclass(frozen=True)
class RayOptions:
    """Where and how jobs run on Ray."""

    address: str | None = None  # a running cluster ("auto", "ray://host:10001", ...); None: RAY_ADDRESS, else start one here
    cpus: float = 1.0  # CPUs reserved per job (also its torch threads, rounded down, at least 1)
    gpus: float = 0.0  # GPUs reserved per job (a fraction shares one)
    retries: int = 3  # re-runs of a job whose worker died (a job that raises is not retried)

    def __post_init__(self):
        if not self.cpus > 0:
            raise ConfigError(f"--ray-cpus: expected CPUs per job > 0, got {self.cpus}")
        if not self.gpus >= 0:
            raise ConfigError(f"--ray-gpus: expected GPUs per job >= 0, got {self.gpus}")
        if self.retries < 0:
            raise ConfigError(f"ray retries: expected >= 0, got {self.retries}")

    @property
    def threads(self) -> int:
        return max(1, int(self.cpus))


@dataclasses.dataclass(frozen=True)
class Outcome:
    """A finished job: its ``result``, or the ``error`` (a traceback) it ended with."""

    job: Any
    result: Any = None
    error: str | None = None


def run_local(fn: Callable, jobs: Sequence) -> Iterator[Outcome]:
    """``fn(job)`` for each job in order, in this process."""
    for job in jobs:
        try:
            yield Outcome(job, fn(job))
        except Exception:  # noqa: BLE001 - reported with its traceback; an interrupt still stops the run
            yield Outcome(job, error=traceback.format_exc())


def _with_threads(fn: Callable, threads: int, job):
    """``fn(job)`` in a Ray worker, with ``threads`` torch threads."""
    import torch

    torch.set_num_threads(threads)
    return fn(job)


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    """A ConfigError unless ``HOST:PORT`` (or ``ray://HOST:PORT``) accepts a TCP connection within ``timeout`` s."""
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ConfigError(f"--ray: expected a cluster address HOST:PORT (as ray start --head prints), ray://HOST:PORT "
                          f"or auto, got {address!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as e:
        raise ConfigError(f"--ray: cannot connect to the Ray cluster at {address} ({e.strerror or e}); check the "
                          f"address (ray status on the head node) or leave it out to start one here") from None


def ray_init(address: str | None = None, **kwargs) -> None:
    """Connect to ``address`` (or ``RAY_ADDRESS``), or start a cluster on this machine; nothing if this
    process is connected already. A ConfigError if Ray is not installed."""
    try:
        import ray
    except ImportError:
        raise ConfigError('--ray: Ray is not installed; pip install "torchcontact[ray]"') from None
    if ray.is_initialized():
        return
    kwargs.setdefault("include_dashboard", False)
    kwargs.setdefault("logging_level", "warning")
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address and address != "auto":
        _check_reachable(address)  # ray.init retries an unreachable address for minutes
    try:
        ray.init(address=address, **kwargs)
    except (ConnectionError, TimeoutError, ValueError, RuntimeError) as e:
        where = f"the Ray cluster at {address}" if address else "a Ray cluster on this machine"
        raise ConfigError(f"--ray: cannot connect to {where} ({type(e).__name__}: {str(e).strip()[:300]}); "
                          f"check the address (ray status on the head node) or leave it out to start one "
                          f"here") from None


def _version() -> str:
    """The torchcontact version this process imports (run on a worker by :func:`check_workers`)."""
    from . import __version__

    return __version__


def check_workers() -> None:
    """A ConfigError unless a Ray worker imports the same torchcontact as this driver: a cluster
    without the project (or with another version) would fail every job, or give other results."""
    import ray

    from . import __version__

    try:
        theirs = ray.get(ray.remote(_version).options(num_cpus=0, max_retries=1).remote(), timeout=300)
    except ray.exceptions.RayError as e:
        raise ConfigError(f"--ray: a Ray worker cannot import torchcontact; install it on every node of the "
                          f"cluster (pip install torchcontact=={__version__}): {str(e).strip()[-400:]}") from None
    if theirs != __version__:
        raise ConfigError(f"--ray: the cluster's workers import torchcontact {theirs}, this driver {__version__}; "
                          f"install the same version on every node")


def connect(options: RayOptions) -> None:
    """Join (or start) the cluster of ``options`` and check its workers (:func:`check_workers`): ConfigErrors
    before any work, where a message can still help."""
    ray_init(options.address)
    check_workers()


def run_ray(fn: Callable, jobs: Sequence, options: RayOptions) -> Iterator[Outcome]:
    """``fn(job)`` for every job as Ray tasks (``fn`` must be importable on the workers), each reserving
    ``options.cpus`` and ``options.gpus``; outcomes in the order the jobs finish."""
    connect(options)
    import ray

    task = ray.remote(_with_threads).options(num_cpus=options.cpus, num_gpus=options.gpus,
                                             max_retries=options.retries, retry_exceptions=False)
    pending = {task.remote(fn, options.threads, job): job for job in jobs}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            job = pending.pop(ref)
            try:
                yield Outcome(job, ray.get(ref))
            except ray.exceptions.RayTaskError as e:  # the job raised: its traceback, from the worker
                yield Outcome(job, error=str(e))
            except ray.exceptions.RayError as e:  # lost past its retries, or cancelled
                yield Outcome(job, error=f"{type(e).__name__}: {e}")
