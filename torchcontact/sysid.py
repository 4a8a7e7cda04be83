"""The pushing model fitted to logged pushes: the log format, random pushes to log, and the fit.

A push log is one ``.npz`` file (:class:`PushLog`):

- ``time (N, T+1)`` s, from 0 at each push's start, evenly spaced by the task's ``dt``;
- ``pusher (N, T+1, 2)`` m, the pusher's (or the arm's tip's) centre in the world frame;
- ``object (N, T+1, 3)`` m, m, rad, the object's pose (centre of mass) in the world frame;
- ``meta``: a JSON string with ``format`` (``torchcontact-push-log/1``), ``task`` and ``object``
  (the task's object fingerprint, :func:`object_fingerprint`).

A robot's own logs in this layout (one array per field, written with ``numpy.savez``) fit the same way.
:func:`fit` estimates the model's physical parameters (the limit surface's ``rho`` m and the
pusher-object friction) by gradient descent through the batched rollout on short windows (multiple
shooting: each window starts at a logged state, so errors do not compound), and writes a parameter
file that a task file names as ``model: PARAMS``.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from .config import ConfigError
from .model_params import object_fingerprint

LOG_FORMAT = "torchcontact-push-log/1"
WINDOW_S = 1.0  # s: the default multiple-shooting window


@dataclass
class PushLog:
    """Logged pushes: ``time (N, T+1)`` s, ``pusher (N, T+1, 2)`` m, ``object (N, T+1, 3)`` world poses."""

    time: np.ndarray
    pusher: np.ndarray
    object: np.ndarray
    task: str = ""
    fingerprint: str = ""

    @property
    def dt(self) -> float:
        return float(self.time[0, 1] - self.time[0, 0])

    def controls(self) -> np.ndarray:
        """``(N, T, 2)`` m/s: the pusher's logged velocity over each step."""
        return np.diff(self.pusher, axis=1) / np.diff(self.time, axis=1)[..., None]

    def states(self) -> np.ndarray:
        """``(N, T+1, 5)``: object pose then pusher position, the model's state."""
        return np.concatenate((self.object, self.pusher), axis=-1)

    def split(self, fraction: float, seed: int = 0) -> tuple["PushLog", "PushLog"]:
        """``(fit, held out)``: a seeded random ``fraction`` of the pushes held out."""
        n = len(self.time)
        if n < 2:
            raise ConfigError(f"a log of {n} push(es) cannot be split into fitted and held-out pushes (give a --heldout log)")
        idx = np.random.default_rng(seed).permutation(n)
        k = min(n - 1, max(1, int(round(fraction * n))))
        take = lambda i: PushLog(self.time[i], self.pusher[i], self.object[i], self.task, self.fingerprint)  # noqa: E731
        return take(np.sort(idx[k:])), take(np.sort(idx[:k]))

    def save(self, path) -> None:
        """Write the ``.npz`` atomically (a temporary file beside ``path``, then rename)."""
        import os
        import tempfile

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = json.dumps(dict(format=LOG_FORMAT, task=self.task, object=self.fingerprint,
                               units=dict(time="s", pusher="m", object="m, m, rad")))
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
        os.close(fd)
        try:
            np.savez(tmp, time=self.time, pusher=self.pusher, object=self.object, meta=np.array(meta))
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def load_log(path, task=None) -> PushLog:
    """Read and check a push log: every field present, shapes that agree, finite values, times from 0
    rising by the same step (the task's ``dt`` if ``task`` is given) and, if the log names an object, the
    task's. Raises :class:`ConfigError` naming the file and the field."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such push log")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: not a push log (.npz): {e}") from None
    for k in ("time", "pusher", "object"):
        if k not in data.files:
            raise ConfigError(f"{path}: field '{k}' missing (expected time (N, T+1), pusher (N, T+1, 2), object (N, T+1, 3))")
    t, p, o = (np.asarray(data[k], dtype=np.float64) for k in ("time", "pusher", "object"))
    if t.ndim != 2 or t.shape[1] < 2:
        raise ConfigError(f"{path}: time must have shape (N, T+1) with T >= 1, got {t.shape}")
    N, T1 = t.shape
    for k, a, d in (("pusher", p, 2), ("object", o, 3)):
        if a.shape != (N, T1, d):
            raise ConfigError(f"{path}: {k} must have shape ({N}, {T1}, {d}) to match time {t.shape}, got {a.shape}")
    for k, a in (("time", t), ("pusher", p), ("object", o)):
        bad = ~np.isfinite(a)
        if bad.any():
            raise ConfigError(f"{path}: {k} holds NaN or infinity (first at index {np.argwhere(bad)[0].tolist()})")
    step = np.diff(t, axis=1)
    if (step <= 0).any():
        raise ConfigError(f"{path}: time must rise along each push (push {int(np.argwhere(step <= 0)[0][0])} does not)")
    dt = float(step[0, 0])
    if np.abs(step - dt).max() > 1e-6 * max(dt, 1e-9):
        raise ConfigError(f"{path}: time must be evenly spaced (steps from {step.min():.6g} to {step.max():.6g} s)")
    if task is not None and abs(dt - task.dt) > 1e-9 + 1e-6 * task.dt:
        raise ConfigError(f"{path}: time steps of {dt:.6g} s, but the task's dt is {task.dt} s (log at the control rate)")
    if np.abs(p).max() > 10 or np.abs(o[..., :2]).max() > 10:
        raise ConfigError(f"{path}: positions beyond 10 m: expected metres (pusher and object in m)")
    meta = json.loads(str(data["meta"])) if "meta" in data.files else {}
    name, fp = meta.get("task", ""), meta.get("object", "")
    if task is not None and fp and fp != object_fingerprint(task):
        raise ConfigError(f"{path}: logged with object {name!r} (fingerprint {fp}); task {task.name!r} has another "
                          f"object ({object_fingerprint(task)})")
    return PushLog(t - t[:, :1], p, o, name, fp)


# --- logging pushes in MuJoCo --------------------------------------------------------------------
def random_pushes(task, n: int, rng: np.random.Generator):
    """Seeded push starts ``(n, 5)`` (pusher 5 mm from the object on a random side) and constant pusher
    velocities ``(n, 2)`` of 0.05-0.2 m/s towards a random point of the object (the protocol of
    ``benchmarks/model_fidelity.py``)."""
    model = task.planar_model()
    sdf = task.object.sdf()
    o = np.asarray(task.start.object, dtype=np.float64)
    starts, vels = [], []
    lo, hi = sdf.bounds()
    R = max(abs(v) for v in lo + hi) + task.robot.radius * 2 + 0.05
    while len(starts) < n:
        a = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(a), math.sin(a)])
        p = d * R
        for _ in range(40):  # march in from outside along the ray until 5 mm from the surface
            s = np.concatenate((o, o[:2] + p))
            gap = float(model.contact(torch.tensor(s))[0])
            p = p - d * (gap - 0.005)
        if abs(gap - 0.005) > 1e-4:
            continue
        aim = rng.uniform(-0.5, 0.5, 2) * np.array([hi[0] - lo[0], hi[1] - lo[1]]) * 0.5
        v = aim - p
        v = v / np.linalg.norm(v) * rng.uniform(0.05, 0.2)
        starts.append(np.concatenate((o, o[:2] + p)))
        vels.append(v)
    return np.stack(starts), np.stack(vels)


def record(task, pushes: int, seed: int = 0, duration: float = 1.0, progress: bool = False,
           sim_perturb=None) -> PushLog:
    """``pushes`` random pushes of ``duration`` s (:func:`random_pushes`) executed in the task's MuJoCo
    scene, logged at every control step. A disk or cube pusher only (the arm's tip is not logged yet).
    ``sim_perturb``: ``"friction=0.3,..."`` (:mod:`~torchcontact.sim.perturb`): each push's scene draws its
    own frictions and mass from ``seed`` (as each trial of ``validate --sim-perturb`` does)."""
    import mujoco
    from tqdm import tqdm

    from .sim import SimState, build_scene
    from .sim.perturb import parse_perturb, perturbed_tasks

    if task.robot.kind == "xarm6":
        raise ConfigError(f"record: task {task.name!r} has robot.kind xarm6; recording drives a pusher (pusher or "
                          f"cube_pusher)")
    if pushes < 1:
        raise ConfigError(f"record: pushes must be >= 1, got {pushes}")
    starts, vels = random_pushes(task, pushes, np.random.default_rng(seed))
    spec = parse_perturb(sim_perturb)
    m = build_scene(task).model()
    worlds = [build_scene(t).model() for t in perturbed_tasks(task, pushes, spec, seed)[0]] if spec else [m] * pushes
    io = SimState(m, task)
    sub = max(1, int(round(task.dt / m.opt.timestep)))
    steps = max(1, int(round(duration / task.dt)))
    traj = np.zeros((pushes, steps + 1, 5))
    for i in tqdm(range(pushes), desc=f"record {task.name}", disable=not progress, leave=False):
        w = worlds[i]
        d = mujoco.MjData(w)
        io.set_planar(d, starts[i])
        mujoco.mj_forward(w, d)
        traj[i, 0] = io.planar(d)
        d.ctrl[:] = vels[i]
        for k in range(steps):
            for _ in range(sub):
                mujoco.mj_step(w, d)
            traj[i, k + 1] = io.planar(d)
    t = np.broadcast_to(np.arange(steps + 1) * task.dt, (pushes, steps + 1)).copy()
    return PushLog(t, traj[..., 3:5].copy(), traj[..., :3].copy(), task.name, object_fingerprint(task))


# --- the fit -------------------------------------------------------------------------------------
@dataclass
class FitResult:
    """Fitted ``rho`` m and ``pusher_friction``, the task file's values, the held-out mean (and median)
    final position errors (mm) before and after, the fit's loss history and time (s), and its status."""

    rho: float
    pusher_friction: float
    rho_task: float
    pusher_friction_task: float
    heldout_position_error_mm_before: float
    heldout_position_error_mm_after: float
    heldout_position_error_mm_median_before: float
    heldout_position_error_mm_median_after: float
    fit_position_error_mm_before: float
    fit_position_error_mm_after: float
    heldout_orientation_error_deg_before: float
    heldout_orientation_error_deg_after: float
    losses: list
    fit_seconds: float
    status: str  # "converged", "iteration_limit" or "diverged"
    pushes_fit: int
    pushes_heldout: int
    residual: str = "not fitted"  # "kept", "rejected" (out-of-bag error not lower) or "not fitted"
    heldout_position_error_mm_physical: float = float("nan")  # mm: fitted rho and friction alone
    heldout_position_error_mm_residual: float = float("nan")  # mm: with the residual, kept or not
    residual_oob_mm_physical: float = float("nan")  # mm: out-of-bag final error, fitted physics alone
    residual_oob_mm: float = float("nan")  # mm: out-of-bag final error with the residual
    residual_steps: int = 0
    residual_seconds: float = 0.0
    residual_net: object = field(default=None, repr=False, compare=False)  # the TwistResidual if kept

    def record(self) -> dict:
        """The result's fields as JSON-ready values (the network left out)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "residual_net"}


def final_errors(model, log: PushLog, orientation: bool = False) -> np.ndarray:
    """``(N,)`` m: each logged push's final object position error (with ``orientation``, the wrapped
    orientation error, rad) of an open-loop rollout of ``model`` from the push's logged start with its
    logged pusher velocities."""
    with torch.no_grad():
        x0 = torch.tensor(log.states()[:, 0])
        u = torch.tensor(log.controls())
        pred = model.rollout(x0, u)[:, -1].numpy()
    if orientation:
        return np.abs((pred[:, 2] - log.object[:, -1, 2] + np.pi) % (2 * np.pi) - np.pi)
    return np.linalg.norm(pred[:, :2] - log.object[:, -1, :2], axis=1)


def _windows(log: PushLog, window: int):
    """Multiple-shooting windows: start states ``(M, 5)``, controls ``(M, W, 2)``, logged poses ``(M, W, 3)``."""
    S, U = log.states(), log.controls()
    T = U.shape[1]
    W = max(1, min(window, T))
    starts = range(0, T - W + 1, W)
    x0 = np.concatenate([S[:, k] for k in starts])
    u = np.concatenate([U[:, k:k + W] for k in starts])
    y = np.concatenate([log.object[:, k + 1:k + W + 1] for k in starts])
    return torch.tensor(x0), torch.tensor(u), torch.tensor(y)


def fit(task, log: PushLog, heldout: PushLog | None = None, steps: int = 150, window: int | None = None,
        lr: float = 0.05, progress: bool = False, residual: bool = False) -> FitResult:
    """Fit ``rho`` and the pusher friction of ``task``'s model to ``log`` (Adam on their logarithms, the
    squared pose errors over windows of ``window`` control steps (default: :data:`WINDOW_S` of steps), angles
    weighted by the object's size where the task's goal has an orientation, else positions alone), and
    measure the final
    position error on ``heldout`` (default: a seeded fifth of ``log``). Stops early when the loss no
    longer falls; a loss that becomes NaN or grows 100-fold is ``diverged``. With ``residual``, a
    :class:`~torchcontact.dynamics.residual.TwistResidual` is then fitted on the same windows
    (:func:`fit_residual`) and kept only if it lowers the out-of-bag error."""
    from tqdm import tqdm

    if heldout is None:
        log, heldout = log.split(0.2)
    if len(log.time) == 0:
        raise ConfigError("fit: no pushes left to fit (give more pushes or a --heldout log)")
    base = task.planar_model()
    rho0, mu0 = float(base.rho), float(base.mu_p)
    x0, u, y = _windows(log, window if window is not None else max(1, round(WINDOW_S / log.dt)))
    # m: the angle's weight, the object's size; 0 where the goal has no orientation (a disk, say)
    size = float(max(abs(v) for v in sum(task.object.sdf().bounds(), ())))  # m: the object's size
    scale = size if task.tolerance.orientation < math.pi else 0.0
    a = torch.tensor([math.log(rho0), math.log(max(mu0, 1e-3))], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([a], lr=lr)
    losses, status = [], "iteration_limit"
    t0 = time.perf_counter()
    best = (float("inf"), a.detach().clone())
    bar = tqdm(range(steps), desc=f"fit {task.name}", disable=not progress, leave=False)
    for _ in bar:
        opt.zero_grad()
        model = base.with_params(rho=a[0].exp(), pusher_friction=a[1].exp())
        pred = model.rollout(x0, u)[:, 1:, :3]
        e = pred - y
        ang = torch.atan2(torch.sin(e[..., 2]), torch.cos(e[..., 2]))
        loss = (e[..., 0] ** 2 + e[..., 1] ** 2 + (scale * ang) ** 2).mean()
        if not torch.isfinite(loss) or (losses and loss.item() > 100 * losses[0]):
            status = "diverged"
            break
        losses.append(loss.item())
        if losses[-1] < best[0]:
            best = (losses[-1], a.detach().clone())
        loss.backward()
        opt.step()
        bar.set_postfix_str(f"loss {losses[-1]:.3g}, rho {a[0].exp().item() * 1e3:.1f} mm, mu {a[1].exp().item():.3f}",
                            refresh=False)
        if len(losses) > 30 and losses[-30] - losses[-1] < 1e-4 * losses[-30]:
            status = "converged"
            break
    bar.close()
    rho, mu = (float(v) for v in best[1].exp())
    fitted = base.with_params(rho=rho, pusher_friction=mu)
    physical = 1e3 * final_errors(fitted, heldout)
    extra = {}
    if residual and status != "diverged":
        net, extra = fit_residual(task, fitted, x0, u, y, scale, size, progress=progress)
        with_net = fitted.with_params(residual=net)
        extra["heldout_position_error_mm_residual"] = float(1e3 * final_errors(with_net, heldout).mean())
        if extra["residual"] == "kept":
            fitted, extra["residual_net"] = with_net, net
    seconds = time.perf_counter() - t0
    before, after = 1e3 * final_errors(base, heldout), 1e3 * final_errors(fitted, heldout)
    return FitResult(rho=rho, pusher_friction=mu, rho_task=rho0, pusher_friction_task=mu0,
                     heldout_position_error_mm_before=float(before.mean()),
                     heldout_position_error_mm_after=float(after.mean()),
                     heldout_position_error_mm_median_before=float(np.median(before)),
                     heldout_position_error_mm_median_after=float(np.median(after)),
                     fit_position_error_mm_before=1e3 * float(final_errors(base, log).mean()),
                     fit_position_error_mm_after=1e3 * float(final_errors(fitted, log).mean()),
                     heldout_orientation_error_deg_before=float(np.degrees(final_errors(base, heldout, True).mean())),
                     heldout_orientation_error_deg_after=float(np.degrees(final_errors(fitted, heldout, True).mean())),
                     losses=losses, fit_seconds=seconds, status=status, pushes_fit=len(log.time),
                     pushes_heldout=len(heldout.time), heldout_position_error_mm_physical=float(physical.mean()),
                     **extra)


def fit_residual(task, model, x0: torch.Tensor, u: torch.Tensor, y: torch.Tensor, scale: float, length: float,
                 members: int = 5,
                 hidden: int = 8, steps: int = 200, patience: int = 60, lr: float = 3e-3, weight_decay: float = 0.1,
                 seed: int = 0, progress: bool = False):
    """A :class:`~torchcontact.dynamics.residual.TwistResidual` for ``model`` fitted to windows that start at
    ``x0 (M, 5)`` with controls ``u (M, W, 2)`` and logged poses ``y (M, W, 3)``: each member on its own
    seeded bootstrap resample (AdamW, the pose loss of :func:`fit` in mm^2), the ensemble's out-of-bag final
    position error checked every 10 steps. Returns ``(net, info)``: the net at its best out-of-bag error and
    the :class:`FitResult` fields ``residual`` ("kept" if that error is below the physics' on the same
    windows by more than a standard error of the paired difference, else "rejected"), ``residual_oob_mm``,
    ``residual_oob_mm_physical``, ``residual_steps`` and ``residual_seconds``."""
    from tqdm import tqdm

    from .dynamics.residual import TwistResidual

    t0 = time.perf_counter()
    net = TwistResidual(length, model.max_speed, model.dt, members, hidden, seed,
                        meta=dict(task=task.name, object=object_fingerprint(task)))
    M = len(x0)
    g = torch.Generator().manual_seed(seed)
    bag = torch.stack([torch.bincount(torch.randint(0, M, (M,), generator=g), minlength=M) for _ in range(members)])
    bag = bag.to(torch.float64)
    oob = (bag == 0).to(torch.float64)
    seen = oob.sum(0) > 0  # windows some member did not train on
    oob = torch.where(seen, oob / oob.sum(0).clamp_min(1), torch.full_like(oob, 1.0 / members))
    train = model.with_params(residual=net.mixed(torch.eye(members, dtype=torch.float64)[:, :, None]))
    check = model.with_params(residual=net.mixed(oob))

    def oob_mm(m) -> torch.Tensor:  # (windows some member did not train on,) mm
        with torch.no_grad():
            end = m.rollout(x0, u)[:, -1, :2]
        return 1e3 * (end - y[:, -1, :2]).norm(dim=-1)[seen]

    physical = oob_mm(model)
    best = (physical, {k: v.detach().clone() for k, v in net.state_dict().items()}, 0)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
    xe, ue = x0.expand(members, -1, -1), u.expand(members, -1, -1, -1)
    bar = tqdm(range(steps), desc=f"residual {task.name}", disable=not progress, leave=False)
    for i in bar:
        opt.zero_grad()
        e = train.rollout(xe, ue)[..., 1:, :3] - y
        ang = torch.atan2(torch.sin(e[..., 2]), torch.cos(e[..., 2]))
        per = (e[..., 0] ** 2 + e[..., 1] ** 2 + (scale * ang) ** 2).mean(-1)  # (members, M) m^2
        loss = 1e6 * (per * bag).sum() / bag.sum(-1).mean()
        if not torch.isfinite(loss):
            break
        loss.backward()
        opt.step()
        if (i + 1) % 10 == 0:
            err = oob_mm(check)
            if err.mean() < best[0].mean():
                best = (err, {k: v.detach().clone() for k, v in net.state_dict().items()}, i + 1)
            bar.set_postfix_str(f"out-of-bag {err.mean():.2f} mm (physics {physical.mean():.2f})", refresh=False)
            if i + 1 - best[2] >= patience:
                break
    bar.close()
    net.load_state_dict(best[1])
    net.eval().requires_grad_(False)
    gain = physical - best[0]  # mm per out-of-bag window: kept if its mean is a standard error above 0
    kept = len(gain) > 1 and float(gain.mean()) > float(gain.std()) / math.sqrt(len(gain))
    return net, dict(residual="kept" if kept else "rejected", residual_oob_mm=float(best[0].mean()),
                     residual_oob_mm_physical=float(physical.mean()), residual_steps=i + 1,
                     residual_seconds=time.perf_counter() - t0)
