"""Batched Model Predictive Path Integral control (Williams et al.), B problems x K samples x T steps.

A model has ``nx``, ``nu`` and ``rollout(state (..., nx), controls (..., T, nu)) -> states (..., T+1, nx)``;
an objective maps ``(states, controls, context)`` to a dict of named, weighted per-sample costs ``(B, K)``.
"""
from __future__ import annotations

import dataclasses
import inspect
import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import torch

from .._checks import check_device, check_finite, check_last_dim, check_positive
from .memory import device_memory, first_problem, peak_bytes
from .noise import gaussian, hash_constants
from .splines import KINDS, ControlSpline

Objective = Callable[[torch.Tensor, torch.Tensor, Mapping[str, torch.Tensor]], Mapping[str, torch.Tensor]]


@dataclass
class MPPIConfig:
    """MPPI settings. Units follow the model's controls; ``dt`` in s."""

    num_samples: int = 512          # samples per problem
    horizon: int = 30               # steps of dt
    dt: float = 0.05
    temperature: float = 0.1
    normalize_costs: bool = True  # divide costs by their mean excess over the best sample before weighting
    noise_sigma: Sequence[float] | float = 0.15  # per control, its units (m/s for the pusher)
    u_min: Sequence[float] | float | None = None
    u_max: Sequence[float] | float | None = None
    iterations: int = 3             # MPPI updates per command
    spline: str = "linear"  # none | zero | linear | cubic: the controls between knots
    num_knots: int | None = 6       # spline knots over the horizon (None: one per step)
    anneal: bool = True  # DIAL-MPC style noise schedule over iterations and horizon
    anneal_beta1: float = 0.6
    anneal_beta2: float = 0.6
    include_nominal: bool = True  # sample 0 is the current mean, noise-free
    seed: int = 0
    dtype: str = "float32"
    device: str = "cpu"
    compile: bool = False  # torch.compile the sample-rollout-score-update step (slow first call)
    # Roll out and score the samples of every problem this many at a time (None: all K at once):
    # once B x K x T states, noise and knots outgrow the CPU's cache, chunks that fit are faster.
    sample_chunk: int | None = None

    def __post_init__(self):
        if self.sample_chunk is not None and (not isinstance(self.sample_chunk, int) or isinstance(self.sample_chunk, bool)
                                              or self.sample_chunk < 1):
            raise ValueError(f"sample_chunk must be None or an integer >= 1, got {self.sample_chunk!r}")
        for name in ("num_samples", "horizon", "iterations"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed < 2**62:
            raise ValueError(f"seed must be an integer in [0, 2**62) (problem b draws from seed + b), got {self.seed!r}")
        check_positive("temperature", self.temperature)
        if self.temperature < 1e-8:  # below it the weights are the best sample's alone (and 0 in float32)
            raise ValueError(f"temperature must be >= 1e-8, got {self.temperature!r}")
        for name in ("noise_sigma", "u_min", "u_max"):
            v = getattr(self, name)
            flat = v if isinstance(v, (list, tuple)) else [v]
            if v is None and name != "noise_sigma":
                continue
            if not flat or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                                   for x in flat):
                raise ValueError(f"{name} must be a finite number or a list of them (one per control), got {v!r}")
            if name == "noise_sigma" and min(flat) <= 0:
                raise ValueError(f"noise_sigma must be > 0, got {v!r}")
        check_positive("dt", self.dt)
        check_positive("anneal_beta1", self.anneal_beta1)
        check_positive("anneal_beta2", self.anneal_beta2)
        if self.spline not in KINDS:
            raise ValueError(f"spline must be one of {KINDS}, got {self.spline!r}")
        ControlSpline(self.spline, self.horizon, self.num_knots, self.dt)  # knots for the spline, its own messages
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")


@dataclass
class MPPIResult:
    """One ``command`` call. ``action (B, nu)``; ``plan (B, T, nu)``; ``states (B, T+1, nx)`` of the plan;
    ``terms``: name -> ``(B,)`` weighted cost of the plan's rollout, ``cost (B,)`` their sum; ``ess``,
    ``cost_min``, ``cost_mean``: ``(B,)`` over the last iteration's samples."""

    action: torch.Tensor
    plan: torch.Tensor
    states: torch.Tensor
    terms: dict[str, torch.Tensor]
    ess: torch.Tensor
    cost_min: torch.Tensor
    cost_mean: torch.Tensor
    cost: torch.Tensor | None = None


def _per_dim(name: str, value, nu: int, dtype, device, positive: bool = False) -> torch.Tensor | None:
    if value is None:
        return None
    t = torch.as_tensor(value, dtype=torch.float64).flatten()
    if t.numel() == 1:
        t = t.expand(nu)
    if t.numel() != nu:
        raise ValueError(f"{name} must be a scalar or have {nu} entries (one per control), got {t.numel()}")
    if not torch.isfinite(t).all() or (positive and (t <= 0).any()):
        what = "finite and > 0" if positive else "finite"
        raise ValueError(f"every entry of {name} must be {what}, got {t.tolist()}")
    return t.to(dtype=dtype, device=device)


class MPPI:
    """Sampling MPC over B independent problems in one batch.

    ``command(state (B, nx), context)`` runs ``iterations`` MPPI updates and returns an :class:`MPPIResult`;
    the mean plan is kept and shifted one step for the next call (warm start). ``context`` holds
    per-problem tensors with leading dim B (e.g. ``goal``), or dataclasses of them, handed to the
    objective as ``(B, 1, ...)``;
    ``context["noise_map"] (B, nu, nu)``, if given, maps every noise sample (eps <- M eps): correlated
    noise, or noise projected onto the directions a task allows (the arm's, say).
    """

    def __init__(self, model, objective: Objective, config: MPPIConfig | None = None, **overrides):
        cfg = config if config is not None else MPPIConfig()
        if overrides:
            cfg = MPPIConfig(**{**cfg.__dict__, **overrides})
        self.cfg = cfg
        self.model, self.objective = model, objective
        self.nu = int(model.nu)
        self.dtype = getattr(torch, cfg.dtype)
        self.device = check_device(cfg.device)
        self.spline = ControlSpline(cfg.spline, cfg.horizon, cfg.num_knots, cfg.dt)
        kw = dict(dtype=self.dtype, device=self.device)
        self.sigma = _per_dim("noise_sigma", cfg.noise_sigma, self.nu, positive=True, **kw)
        self.u_min = _per_dim("u_min", cfg.u_min, self.nu, **kw)
        self.u_max = _per_dim("u_max", cfg.u_max, self.nu, **kw)
        if self.u_min is not None and self.u_max is not None and (self.u_min > self.u_max).any():
            raise ValueError(f"u_min must be <= u_max, got u_min={self.u_min.tolist()} u_max={self.u_max.tolist()}")
        H, n = self.spline.H, cfg.iterations
        # DIAL schedule: less noise in later iterations, more at the far end of the horizon.
        it = torch.arange(n, dtype=torch.float64)[:, None]
        h = torch.arange(H, dtype=torch.float64)[None, :]
        if cfg.anneal:
            scale = torch.exp(-it / (cfg.anneal_beta1 * n) - (H - 1 - h) / (cfg.anneal_beta2 * H))
        else:
            scale = torch.ones(n, H, dtype=torch.float64)
        self._sigma_sched = (scale[..., None] * self.sigma.double().cpu()).to(**kw)  # (iters, H, nu)
        self._rollout_kw = {"validate": False} if "validate" in inspect.signature(model.rollout).parameters else {}
        if cfg.compile:
            # every MPPI of another size compiles _update anew, and dynamo counts all of them against
            # the one code object (8 by default, then it silently runs eager)
            import torch._dynamo as dynamo

            dynamo.config.recompile_limit = max(dynamo.config.recompile_limit, 64)
        chunked = cfg.sample_chunk is not None and cfg.sample_chunk < cfg.num_samples
        wrap = (lambda f: torch.compile(f, dynamic=False)) if cfg.compile else (lambda f: f)  # noqa: E731
        if chunked:
            # compiled piecewise: one graph for a chunk's rollout and cost, called K / chunk times
            # (compiling the whole loop would unroll it, and inductor already unrolls the T steps)
            self._sample_fn, self._score_fn, self._reweight_fn = wrap(self._sample), wrap(self._score), wrap(self._reweight)
            self._update_fn = self._update_chunked
        else:
            self._update_fn = wrap(self._update)
        self._evaluate_fn = wrap(self._evaluate)
        self.mean: torch.Tensor | None = None
        self.seeds: torch.Tensor | None = None
        self.u_prev: torch.Tensor | None = None
        self._counter = 0
        self._sample_bytes: float | None = None  # bytes one sample's rollout and cost take (measured)
        self._checked_batch = 0  # the batch size whose memory was last checked

    # ------------------------------------------------------------------------------------------
    def reset(self, batch_size: int, seeds: Sequence[int] | torch.Tensor | None = None, mean: torch.Tensor | None = None):
        """Start B fresh problems. ``seeds (B,)`` int: one noise stream per problem (default ``seed + b``)."""
        B = int(batch_size)
        if B < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size!r}")
        if seeds is None:
            seeds = torch.arange(B, dtype=torch.int64) + int(self.cfg.seed)
        seeds = torch.as_tensor(seeds, dtype=torch.int64).flatten()
        if seeds.numel() != B:
            raise ValueError(f"seeds must have {B} entries (one per problem), got {seeds.numel()}")
        self.seeds = seeds.to(self.device)
        if mean is None:
            mean = torch.zeros(B, self.spline.H, self.nu, dtype=self.dtype, device=self.device)
            mean = self._clamp(mean)
        else:
            check_last_dim("mean", mean, self.nu)
            if tuple(mean.shape) != (B, self.spline.H, self.nu):
                raise ValueError(f"mean must have shape {(B, self.spline.H, self.nu)}, got {tuple(mean.shape)}")
            mean = mean.to(dtype=self.dtype, device=self.device)
        self.mean = mean
        self.u_prev = torch.zeros(B, self.nu, dtype=self.dtype, device=self.device)
        self._counter = 0
        self._started = False

    def memory_estimate(self, state: torch.Tensor, context: Mapping | None = None) -> int:
        """Bytes one update takes for the problems of ``state (B, nx)`` with ``context``: every sample's
        noise and knots ``(B, K, H, nu)``, and the rollouts and costs of ``sample_chunk`` samples at a time,
        measured on a probe of the first problem's samples and scaled to B x chunk, without gradients
        (``differentiable=True`` keeps the graph and needs more). (Like
        :meth:`command`, it starts B fresh problems when B is not the batch size of the last call.)"""
        state, ctx = self._prepare(state, context, check_memory=False)
        return self._memory_estimate(state, ctx)

    def _memory_estimate(self, state, ctx) -> int:
        cfg, item = self.cfg, torch.finfo(self.dtype).bits // 8
        B, k = state.shape[0], min(cfg.num_samples, cfg.sample_chunk or cfg.num_samples)
        if self._sample_bytes is None:  # the rollout and cost of one sample, measured once
            probe = min(k, 64)
            knots = self._clamp(torch.zeros(1, probe, self.spline.H, self.nu, dtype=self.dtype, device=self.device))
            self._sample_bytes = peak_bytes(self._score, state[:1], knots, first_problem(ctx)) / probe
        noise = B * cfg.num_samples * self.spline.H * self.nu * 4 * item  # draws, noise, knots, weights
        return int(noise + B * k * self._sample_bytes)

    def check_memory(self, state: torch.Tensor, context: Mapping | None = None) -> None:
        """A ValueError, with the estimate (:meth:`memory_estimate`), when one update for the problems of
        ``state (B, nx)`` cannot fit in the device's memory; :meth:`command` checks it for each new B."""
        self._check_memory(*self._prepare(state, context, check_memory=False))

    def _check_memory(self, state, ctx) -> None:
        need, have = self._memory_estimate(state, ctx), device_memory(self.device)
        if have and need > have:
            c, where = self.cfg, str(self.device) if self.device.type == "cuda" else "this machine"
            raise ValueError(f"MPPI: one update of {state.shape[0]} problems x num_samples={c.num_samples} x "
                             f"horizon={c.horizon} needs about {need / 2**30:.1f} GiB, more than the "
                             f"{have / 2**30:.1f} GiB of {where}; lower num_samples, horizon or the batch, or set "
                             f"sample_chunk")

    def _clamp(self, u):
        if self.u_min is not None or self.u_max is not None:
            u = torch.clamp(u, self.u_min, self.u_max)
        return u

    def _prepare(self, state, context, check_memory: bool = True):
        check_last_dim("state", state, int(self.model.nx), " (model state)")
        if state.ndim != 2 or state.shape[0] == 0:
            raise ValueError(f"state must have shape (B, nx) with B >= 1, got {tuple(state.shape)}")
        check_finite("state", state)
        B = state.shape[0]
        if self.mean is None or self.mean.shape[0] != B:
            self.reset(B)
        ctx, seen = {"u_prev": self.u_prev[:, None]}, {}
        for k, v in (context or {}).items():
            ctx[k] = self._per_sample(f"context[{k!r}]", v, B, seen)
        # a NaN would reach the warm start and every later plan: one host sync for all the tensors
        if seen and not bool(torch.stack([torch.isfinite(t).all() for t in seen.values()]).all()):
            for name, t in seen.items():
                check_finite(name, t)
        state = state.to(dtype=self.dtype, device=self.device)
        if check_memory and self._checked_batch != B:
            self._check_memory(state, ctx)
            self._checked_batch = B
        return state, ctx

    def _per_sample(self, name: str, v, B: int, seen: dict):
        """A context value with a sample axis after its batch axis: a tensor ``(B, ...) -> (B, 1, ...)``,
        or a dataclass of them (fields that are None stay None); ``seen`` collects the tensors by name."""
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return dataclasses.replace(v, **{f.name: self._per_sample(f"{name}.{f.name}", getattr(v, f.name), B, seen)
                                             for f in dataclasses.fields(v) if getattr(v, f.name) is not None})
        v = torch.as_tensor(v, dtype=self.dtype, device=self.device)
        if v.ndim == 0 or v.shape[0] != B:
            raise ValueError(f"{name} must have leading dim B={B}, got shape {tuple(v.shape)}")
        seen[name] = v
        return v[:, None]

    def _evaluate(self, state, knots, ctx):
        controls = self._clamp(self.spline.controls(knots))
        states = self.model.rollout(state[:, None], controls, **self._rollout_kw)
        terms = self.objective(states, controls, ctx)
        total = sum(terms.values())
        return controls, states, terms, total

    def iterate(self, state: torch.Tensor, ctx: Mapping[str, torch.Tensor], iteration: int = 0) -> torch.Tensor:
        """One MPPI update of the mean knots. ``state (B, nx)``; returns the sample costs ``(B, K)``."""
        # the draw number as a tensor, so the compiled step does not recompile for every draw
        counter = torch.tensor(self._counter, dtype=torch.int64, device=self.device)
        self._counter += 1
        self.mean, w, cost = self._update_fn(state, self.mean, ctx, self._sigma_sched[iteration], self.seeds, counter,
                                             hash_constants(self.device))
        self._last = (w, cost)
        return cost

    def _update(self, state, mean, ctx, sigma, seeds, counter, consts):
        """Draw noise, perturb, roll out, score, reweight: ``sigma (H, nu)``, ``seeds (B,)``, draw ``counter``
        ``-> (new mean (B, H, nu), weights (B, K), costs (B, K))``. Compiled, the noise fuses into one
        kernel (about 8x faster than eager at B=16, K=1024, T=30)."""
        knots = self._sample(mean, ctx, sigma, seeds, counter, consts)
        return self._reweight(knots, self._score(state, knots, ctx))

    def _update_chunked(self, state, mean, ctx, sigma, seeds, counter, consts):
        """:meth:`_update` with the samples rolled out ``sample_chunk`` at a time (the same draws and costs)."""
        knots = self._sample_fn(mean, ctx, sigma, seeds, counter, consts)
        c = self.cfg.sample_chunk
        cost = torch.cat([self._score_fn(state, knots[:, i:i + c], ctx) for i in range(0, knots.shape[1], c)], dim=1)
        return self._reweight_fn(knots, cost)

    def _sample(self, mean, ctx, sigma, seeds, counter, consts):
        """The perturbed, clamped knots ``(B, K, H, nu)`` of one iteration."""
        z = gaussian(seeds, counter, (self.cfg.num_samples, self.spline.H, self.nu), self.dtype, consts)
        eps = z * sigma
        if "noise_map" in ctx:  # (B, 1, nu, nu): correlated, or projected onto a subspace
            eps = torch.einsum("bkhu,bzvu->bkhv", eps, ctx["noise_map"])
        if self.cfg.include_nominal:
            eps = torch.cat((torch.zeros_like(eps[:, :1]), eps[:, 1:]), dim=1)
        return self._clamp(mean[:, None] + eps)  # bounds applied, so the update sees the clamped noise

    def _score(self, state, knots, ctx):
        """Total cost ``(B, k)`` of knots ``(B, k, H, nu)``; NaN counts as infinitely expensive."""
        cost = self._evaluate(state, knots, ctx)[3]
        return torch.nan_to_num(cost, nan=float("inf"), posinf=float("inf"))

    def _reweight(self, knots, cost):
        """``knots (B, K, H, nu)``, ``cost (B, K) -> (new mean, weights, cost)``."""
        shifted = cost - cost.amin(-1, keepdim=True)
        if self.cfg.normalize_costs:
            # The mean excess over the best, of the finite costs: robust to a few huge outliers
            # (the range is not), and it makes the temperature scale-free.
            finite = torch.isfinite(shifted)
            excess = torch.where(finite, shifted, 0.0).sum(-1, keepdim=True) / finite.sum(-1, keepdim=True)
            shifted = shifted / excess.clamp_min(1e-12)
        w = torch.softmax(-shifted / self.cfg.temperature, dim=-1)
        return torch.einsum("bk,bkhu->bhu", w, knots), w, cost

    def command(self, state: torch.Tensor, context: Mapping[str, torch.Tensor] | None = None,
                shift: bool = True, diagnostics: bool = True, differentiable: bool = False) -> MPPIResult:
        """Plan from ``state (B, nx)`` and return the first control ``(B, nu)`` with the plan and diagnostics.

        ``diagnostics=False`` skips the rollout of the final plan (``states``, ``terms`` and ``cost``
        are then None): on a CPU that rollout of B x 1 costs about as much as one of B x K, since
        per-op overhead, not arithmetic, bounds it.

        ``differentiable=True``: the result (action, plan, states, terms, cost) is a differentiable
        function of ``state``, the context's tensors (the goal, say), tensors the objective holds and
        the model's parameters (``PlanarPushing.with_params``), with the noise held fixed: the gradient
        of the reparameterised weighted average of the samples, through the weights and the rollouts.
        The warm start (the previous call's plan) is a constant of this call. Without it no graph is kept.
        """
        if not differentiable:
            with torch.no_grad():
                return self._command(state, context, shift, diagnostics)
        with torch.enable_grad():
            if self.mean is not None:
                self.mean = self.mean.detach()
            res = self._command(state, context, shift, diagnostics)
        self.mean, self.u_prev = self.mean.detach(), self.u_prev.detach()  # the next call starts from constants
        return res

    def _command(self, state, context, shift: bool, diagnostics: bool) -> MPPIResult:
        state, ctx = self._prepare(state, context)
        if shift and self._started:
            self.mean = self.spline.shift(self.mean)
        self._started = True
        for i in range(self.cfg.iterations):
            self.iterate(state, ctx, i)
        w, cost = self._last
        if diagnostics:
            controls, states, terms, total = self._evaluate_fn(state, self.mean[:, None], ctx)
            controls, states, terms, total = controls[:, 0], states[:, 0], {k: v[:, 0] for k, v in terms.items()}, total[:, 0]
        else:
            controls, states, terms, total = self._clamp(self.spline.controls(self.mean)), None, None, None
        action = controls[:, 0]
        self.u_prev = action
        return MPPIResult(action=action, plan=controls, states=states, terms=terms, ess=1.0 / (w * w).sum(-1),
                          cost_min=cost.amin(-1), cost_mean=cost.mean(-1), cost=total)


class StepModel:
    """Wraps a one-step function ``f(state (..., nx), control (..., nu)) -> (..., nx)`` as a rollout model."""

    def __init__(self, step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], nx: int, nu: int):
        self.step, self.nx, self.nu = step, int(nx), int(nu)

    def rollout(self, state: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """``state (..., nx), controls (..., T, nu) -> (..., T+1, nx)``."""
        batch = torch.broadcast_shapes(state.shape[:-1], controls.shape[:-2])
        x = state.expand(batch + (self.nx,))
        out = [x]
        for t in range(controls.shape[-2]):
            x = self.step(x, controls[..., t, :])
            out.append(x)
        return torch.stack(out, dim=-2)
