"""Pictures a person can read: trajectories as PNGs (matplotlib), MuJoCo frames as GIFs."""
from __future__ import annotations

import os
import tempfile

import numpy as np


def _atomic_path(path: str) -> str:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, suffix=os.path.splitext(path)[1])
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp makes it private
    return tmp


def _footprint(outline: np.ndarray, pose) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    w = outline @ np.array([[c, s], [-s, c]]) + np.asarray(pose[:2])
    return np.vstack((w, w[:1]))


def plot_trajectory(task, states: np.ndarray, path: str, title: str | None = None, every: int | None = None) -> str:
    """Object footprints over time, the pusher path, obstacles and the goal. ``states (T, 5)``, or
    ``(T, 9)`` for the arm (object pose, joints: the tip's path is drawn, and the arm's base)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outline = task.object.outline(64)
    fig, ax = plt.subplots(figsize=(6, 5))
    n = len(states)
    every = every or max(1, n // 12)
    cmap = plt.get_cmap("viridis")
    for i in list(range(0, n, every)) + [n - 1]:
        f = _footprint(outline, states[i, :3])
        ax.plot(f[:, 0], f[:, 1], color=cmap(i / max(n - 1, 1)), lw=1.0)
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
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or task.name)
    return _save(fig, path)


def write_gif(frames, path: str, fps: int = 10) -> str:
    from PIL import Image

    imgs = [Image.fromarray(np.asarray(f)) for f in frames]
    tmp = _atomic_path(path)
    imgs[0].save(tmp, format="GIF", save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)
    return path


def _save(fig, path: str) -> str:
    """Write a figure to a temporary file beside ``path`` and rename it: never a half-written PNG."""
    import matplotlib.pyplot as plt

    tmp = _atomic_path(path)
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)
    return path


def plot_sweep(rows, param: str, path: str, metric: str = "success_rate", ylabel: str = "success (%)",
               scale: float = 100.0, ylim=(-5, 105)) -> str:
    """``metric`` (times ``scale``) against a swept parameter, one line per task x planner. ``rows``:
    :func:`torchcontact.evaluate.summarize` rows grouped by task, planner and ``param``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    keys = sorted({(r["task"], r["planner"]) for r in rows})
    for key in keys:
        pts = sorted((r[param], r[metric]) for r in rows if (r["task"], r["planner"]) == key)
        ax.plot([p[0] for p in pts], [scale * p[1] for p in pts], marker="o", label=f"{key[0]} / {key[1]}")
    xs = [r[param] for r in rows if isinstance(r[param], (int, float))]
    if xs and min(xs) > 0 and max(xs) / min(xs) >= 20:  # samples K from 4 to 512: even steps on a log axis
        ax.set_xscale("log", base=2)
    ax.set_xlabel(param)
    ax.set_ylabel(ylabel)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_latency(rows, path: str) -> str:
    """Planner latency per control step, grouped bars per task: mean and p95 for every planner.
    ``rows``: dicts with task, planner, latency_ms_mean, latency_ms_p95 (ms)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows})
    planners = sorted({r["planner"] for r in rows})
    w = 0.8 / max(1, len(planners))
    fig, ax = plt.subplots(figsize=(max(6, 1.4 * len(tasks)), 4))
    for j, p in enumerate(planners):
        mean = [next((r["latency_ms_mean"] for r in rows if r["task"] == t and r["planner"] == p), np.nan) for t in tasks]
        p95 = [next((r["latency_ms_p95"] for r in rows if r["task"] == t and r["planner"] == p), np.nan) for t in tasks]
        x = np.arange(len(tasks)) + (j - (len(planners) - 1) / 2) * w
        bars = ax.bar(x, mean, w, label=f"{p} (mean)")
        ax.scatter(x, p95, marker="_", s=200, color=bars.patches[0].get_facecolor() if bars.patches else None,
                   label=f"{p} (p95)")
    ax.set_xticks(np.arange(len(tasks)), tasks, rotation=20, fontsize=8)
    ax.set_ylabel("planner latency per control step (ms)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    return _save(fig, path)
