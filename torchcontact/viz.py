"""Pictures a person can read: trajectories as PNGs (matplotlib), MuJoCo frames as GIFs."""
from __future__ import annotations

import os

import numpy as np

from .files import atomic_path


def _footprint(outline: np.ndarray, pose) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    w = outline @ np.array([[c, s], [-s, c]]) + np.asarray(pose[:2])
    return np.vstack((w, w[:1]))


def plot_trajectory(task, states: np.ndarray, path: str, title: str | None = None, every: int | None = None,
                    dt: float | None = None, reference: dict | None = None, note: str | None = None,
                    times=None) -> str:
    """Object footprints over time (coloured by time, with a colour bar in s when ``dt`` is given), the
    pusher path, obstacles and the goal. ``states (T, 5)``, or ``(T, 9)`` / ``(T, 12)`` for the arm (object
    pose, joints: the tip's path is drawn, and the arm's base). ``reference``: a CRISP or GCS plan
    record (``object (M, 3)``, ``contact`` or ``finger`` ``(M', 2)`` world, m) drawn dashed beneath;
    ``note``: a line under the title (what the picture covers); ``times (T,)`` s: each state's time where
    the steps are uneven (a GCS plan's knots), instead of ``dt``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outline = task.object.outline(64)
    fig, ax = plt.subplots(figsize=(6.4, 5))
    n = len(states)
    every = every or max(1, n // 12)
    cmap = plt.get_cmap("viridis")
    t = np.asarray(times, dtype=np.float64) if times is not None else (np.arange(n) * dt if dt else np.arange(n))
    t_end = float(t[-1]) if n > 1 and t[-1] > 0 else 1.0
    if reference is not None and reference.get("object"):
        _draw_reference(ax, outline, reference)
    for i in list(range(0, n, every)) + [n - 1]:
        f = _footprint(outline, states[i, :3])
        ax.plot(f[:, 0], f[:, 1], color=cmap(t[i] / t_end), lw=1.0)
    g = _footprint(outline, task.goal)
    ax.fill(g[:, 0], g[:, 1], color="tab:green", alpha=0.25, label="goal")
    for ob in task.obstacles:
        f = _footprint(ob.outline(64), ob.pose)
        ax.fill(f[:, 0], f[:, 1], color="0.5", alpha=0.6)
    if states.shape[-1] >= 9:
        import torch

        tip = task.robot.kinematics(torch.float64).tip(torch.as_tensor(states[:, 3:9], dtype=torch.float64)).numpy()
        ax.plot(tip[:, 0], tip[:, 1], color="tab:red", lw=1.0, label="tip")
        ax.plot(*task.robot.base[:2], marker="s", color="0.3", ls="none", label="arm base")
    else:
        ax.plot(states[:, 3], states[:, 4], color="tab:red", lw=1.0, label="pusher")
    ax.plot(states[:, 0], states[:, 1], color="tab:blue", lw=1.0, ls="--", label="object centre")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=7)
    from mpl_toolkits.axes_grid1 import make_axes_locatable

    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, t_end))
    cax = make_axes_locatable(ax).append_axes("right", size="4%", pad=0.08)  # as tall as the map
    fig.colorbar(sm, cax=cax, label="time (s)" if (dt or times is not None) else "step")
    ax.set_title((title or task.name) + (f"\n{note}" if note else ""), fontsize=9 if note else None)
    return _save(fig, path)


def _draw_reference(ax, outline, ref: dict) -> None:
    """A CRISP or GCS plan beneath a rollout: its object footprints dashed, its contacts as dots."""
    obj = np.asarray(ref["object"])
    m = len(obj)
    for i in list(range(0, m, max(1, m // 8))) + [m - 1]:
        f = _footprint(outline, obj[i])
        ax.plot(f[:, 0], f[:, 1], color="0.55", lw=0.8, ls=":")
    label = f"{ref.get('solver', 'plan')} plan ({ref.get('status', '?')}, {ref.get('horizon_s', float('nan')):.1f} s)"
    ax.plot(obj[:, 0], obj[:, 1], color="0.4", lw=1.0, ls=":", label=label)
    if ref.get("contact") is not None and ref.get("active") is not None:
        c, a = np.asarray(ref["contact"]), np.asarray(ref["active"]) > 0
        if a.any():
            ax.plot(c[a, 0], c[a, 1], ".", color="tab:orange", ms=4, label="planned contacts")
    elif ref.get("finger") is not None:
        f = np.asarray(ref["finger"])
        ax.plot(f[:, 0], f[:, 1], color="tab:orange", lw=0.8, ls=":", label="planned finger")


def write_gif(frames, path: str, fps: int = 10, dt: float | None = None, goal=None, states=None,
              tolerance=None, scale: int = 2) -> str:
    """Frames ``(H, W, 3)`` uint8 as a looping GIF, each enlarged ``scale`` times. With ``dt`` (s per
    frame) each frame shows its time, and with ``goal (3,)`` and ``states (F, >=3)`` (the object's pose at
    each frame) its position (mm) and orientation (deg) error, green once within ``tolerance (m, rad)``."""
    from PIL import Image, ImageDraw, ImageFont

    try:
        font = ImageFont.load_default(size=8 * scale + 2)
    except TypeError:  # Pillow < 10.1: its one bitmap size
        font = ImageFont.load_default()
    imgs = []
    for k, f in enumerate(frames):
        im = Image.fromarray(np.asarray(f))
        if scale != 1:
            im = im.resize((im.width * scale, im.height * scale), Image.NEAREST)
        if dt is not None:
            text = f"t = {k * dt:5.2f} s"
            colour = (255, 255, 255)
            if goal is not None and states is not None and k < len(states):
                e = np.asarray(states[k][:3], dtype=np.float64) - np.asarray(goal, dtype=np.float64)
                pos = float(np.hypot(e[0], e[1]))
                ang = float(abs((e[2] + np.pi) % (2 * np.pi) - np.pi))
                text += f"   error {1e3 * pos:5.1f} mm, {np.degrees(ang):5.1f} deg"
                if tolerance is not None and pos < tolerance[0] and ang < tolerance[1]:
                    colour = (120, 255, 120)
            draw = ImageDraw.Draw(im)
            draw.rectangle((0, 0, im.width, 10 * scale + 6), fill=(0, 0, 0))
            draw.text((6, 2), text, fill=colour, font=font)
        imgs.append(im)
    tmp = atomic_path(path)
    imgs[0].save(tmp, format="GIF", save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)
    return path


def plot_trial_pictures(task, planner: str, records: list[dict], history: np.ndarray, out, first_plans=None,
                        most: int = 20) -> list[str]:
    """``trial<i>.png`` for the first ``most`` trials: the trial in MuJoCo (``history (steps+1, trials, d)``)
    cut at its end, with the planner's first plan of that trial beneath where it has one (``first_plans``:
    per trial a CRISP or GCS record, or None)."""
    from pathlib import Path

    paths = []
    for i, r in enumerate(records[:most]):
        n = int(r.get("steps", len(history) - 1)) + 1
        ref = first_plans[i] if first_plans is not None and i < len(first_plans) else None
        ok = "success" if r["success"] else "missed"
        ttg = f" at {r['time_to_goal']:.2f} s" if r.get("time_to_goal") is not None else ""
        note = (f"trial {i}: {ok}{ttg}; final error {1e3 * r['final_position_error']:.1f} mm, "
                f"{np.degrees(r['final_orientation_error']):.1f} deg")
        t = _with_goal(task, r["goal"])
        paths.append(plot_trajectory(t, history[:n, i], str(Path(out) / f"trial{i}.png"),
                                     f"{task.name} / {planner} in MuJoCo", dt=task.dt, reference=ref, note=note))
    return paths


def _with_goal(task, goal):
    """``task`` with another goal (a trial's own, ``--goals around``), for drawing."""
    import dataclasses

    return dataclasses.replace(task, goal=tuple(goal)) if tuple(goal) != tuple(task.goal) else task


def _save(fig, path: str) -> str:
    """Write a figure to a temporary file beside ``path`` and rename it: never a half-written PNG."""
    import matplotlib.pyplot as plt

    tmp = atomic_path(path)
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)
    return path


MARKERS = "osD^vPX*"
LINES = ("-", "--", "-.", ":")


def plot_sweep(rows, param: str, path: str, metric: str = "success_rate", ylabel: str = "success (%)",
               scale: float = 100.0, ylim=(-5, 105)) -> str:
    """``metric`` (times ``scale``) against a swept parameter, one series per task x planner, each with
    its own marker and line style (and a small offset, so equal values stay apart); success rates carry
    their 95 % Wilson interval as error bars and n in the legend. A positive numeric parameter spanning a
    factor of 8 or more (sample counts, say) gets a log axis. ``rows``:
    :func:`torchcontact.evaluate.summarize` rows grouped by task, planner and ``param``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    keys = sorted({(r["task"], r["planner"]) for r in rows})
    xs = [r[param] for r in rows if isinstance(r[param], (int, float)) and not isinstance(r[param], bool)]
    log = bool(xs) and len(xs) == len(rows) and min(xs) > 0 and _geometric(sorted(set(xs)))
    numeric = bool(xs) and len(xs) == len(rows)
    labels = sorted({str(r[param]) for r in rows}) if not numeric else None
    for j, key in enumerate(keys):
        pts = sorted(((r[param] if numeric else labels.index(str(r[param]))), r) for r in rows
                     if (r["task"], r["planner"]) == key)
        off = (j - (len(keys) - 1) / 2) * 0.03  # each series a little apart: a factor on a log axis, else a shift
        span = ((max(xs) - min(xs)) or 1.0) if numeric else 1.0
        x = [p * 2 ** off if log else p + off * span for p, _ in pts]
        y = [scale * r[metric] for _, r in pts]
        n = sorted({r["trials"] for _, r in pts})
        label = f"{key[0]} / {key[1]} (n = {n[0] if len(n) == 1 else n})"
        if metric == "success_rate" and all("success_ci_low" in r for _, r in pts):
            err = [[scale * (r[metric] - r["success_ci_low"]) for _, r in pts],
                   [scale * (r["success_ci_high"] - r[metric]) for _, r in pts]]
            ax.errorbar(x, y, yerr=err, marker=MARKERS[j % len(MARKERS)], ls=LINES[j % len(LINES)], capsize=3,
                        label=label)
        else:
            ax.plot(x, y, marker=MARKERS[j % len(MARKERS)], ls=LINES[j % len(LINES)], label=label)
    if log:
        ax.set_xscale("log", base=2)
        ticks = sorted(set(xs))
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.minorticks_off()
    elif labels is not None:
        ax.set_xticks(range(len(labels)), labels)
    ax.set_xlabel(param + (" (log scale)" if log else ""))
    ax.set_ylabel(ylabel + (" with 95 % Wilson interval" if metric == "success_rate" else ""))
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)


def _geometric(xs) -> bool:
    """Sorted positive values that grow by a factor of 1.5 or more at every step (within 25 %), or span 8x."""
    if len(xs) < 2:
        return False
    r = [b / a for a, b in zip(xs, xs[1:])]
    return xs[-1] / xs[0] >= 8 or (min(r) >= 1.5 and max(r) <= 1.25 * min(r))


def _plain_log_ticks(axis) -> None:
    """Tick labels of a log axis as plain numbers (70, 80, 100), not powers of ten."""
    from matplotlib.ticker import FuncFormatter

    fmt = FuncFormatter(lambda v, _: f"{v:g}")
    axis.set_major_formatter(fmt)
    axis.set_minor_formatter(fmt)


def plot_latency(rows, path: str, keys=("task", "planner")) -> str:
    """Planner latency per control step: a bar (mean) and a tick (p95) per task x planner x swept value, on
    a log axis spanning the data. ``rows``: :func:`torchcontact.evaluate.summarize` rows grouped by ``keys``
    (task, planner, then any swept parameters), with latency_ms_mean and latency_ms_p95 (ms)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    extra = list(keys[2:])
    tasks = sorted({r["task"] for r in rows})
    series = sorted({(r["planner"],) + tuple(str(r.get(k)) for k in extra) for r in rows})
    w = 0.8 / max(1, len(series))
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(tasks) * max(1, len(series) / 3)), 4.2))
    cmap = plt.get_cmap("tab10" if len(series) <= 10 else "tab20")
    vals = []
    for j, sk in enumerate(series):
        def pick(t, f):
            return next((r[f] for r in rows if r["task"] == t and (r["planner"],) + tuple(str(r.get(k)) for k in extra)
                         == sk and r.get(f) is not None), np.nan)
        mean = [pick(t, "latency_ms_mean") for t in tasks]
        p95 = [pick(t, "latency_ms_p95") for t in tasks]
        vals += [v for v in mean + p95 if np.isfinite(v)]
        x = np.arange(len(tasks)) + (j - (len(series) - 1) / 2) * w
        name = sk[0] + "".join(f", {k}={v}" for k, v in zip(extra, sk[1:]))
        ax.bar(x, mean, w, color=cmap(j % cmap.N), label=f"{name} (mean)")
        ax.scatter(x, p95, marker="_", s=200, color="k", zorder=3, label="p95" if j == 0 else None)
    ax.set_xticks(np.arange(len(tasks)), tasks, rotation=20, fontsize=8)
    ax.set_ylabel("planner latency per control step (ms)")
    ax.set_yscale("log")
    if vals:
        ax.set_ylim(min(vals) / 1.5, max(vals) * 1.5)
    _plain_log_ticks(ax.yaxis)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_fit(task, log, result, path: str, most: int = 12) -> str:
    """Logged object paths against open-loop rollouts of the task file's model and of the fitted one,
    for up to ``most`` pushes of ``log`` (held out, say), with the mean final errors in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    base = task.planar_model()
    fitted = base.with_params(rho=result.rho, pusher_friction=result.pusher_friction, residual=result.residual_net)
    x0 = torch.tensor(log.states()[:most, 0])
    u = torch.tensor(log.controls()[:most])
    with torch.no_grad():
        a, b = base.rollout(x0, u).numpy(), fitted.rollout(x0, u).numpy()
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    outline = task.object.outline(64)
    for i in range(len(x0)):
        f = _footprint(outline, log.object[i, 0])
        ax.plot(f[:, 0], f[:, 1], color="0.8", lw=0.6)
        ax.plot(log.object[i, :, 0], log.object[i, :, 1], color="k", lw=1.2, label="logged" if i == 0 else None)
        ax.plot(a[i, :, 0], a[i, :, 1], color="tab:red", lw=1.0, ls="--", label="task file's model" if i == 0 else None)
        ax.plot(b[i, :, 0], b[i, :, 1], color="tab:blue", lw=1.0, ls=":", label="fitted model" if i == 0 else None)
        ax.plot(*log.object[i, -1, :2], "k.", ms=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=8, loc="best")
    ax.set_title(f"{task.name}: object centre over {len(x0)} pushes\nmean final error (held out) "
                 f"{result.heldout_position_error_mm_before:.1f} mm -> {result.heldout_position_error_mm_after:.1f} mm",
                 fontsize=9)
    return _save(fig, path)
