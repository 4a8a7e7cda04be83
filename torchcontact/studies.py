"""The seed's two GCS studies as reports: the tightness of the semidefinite relaxation, and a box
flipped up about a corner, planned by the relaxation and executed in MuJoCo. Each writes JSON, a
table or a summary, and figures into a folder (``torchcontact gcs-tightness``, ``gcs-flipup``)."""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from .files import atomic_path, write_json, write_text
from .planners.gcs import tightness
from .viz import write_gif


def gcs_tightness(out) -> dict:
    """The seed's tightness study (:mod:`torchcontact.planners.gcs.tightness`): ``tightness.json``,
    ``tightness.md`` and ``tightness.png`` in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = tightness.study()
    write_json(out / "tightness.json", res)
    write_text(out / "tightness.md", tightness.markdown(res))
    _tightness_figure(res, out / "tightness.png")
    print(tightness.markdown(res))
    print(f"-> {out / 'tightness.json'}, {out / 'tightness.md'}, {out / 'tightness.png'}")
    return res


def _tightness_figure(res: dict, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(14, 8.5))
    for ax, name in zip(axes[0], tightness.SHAPES):
        rows = [r for r in res["flipups"] if r["shape"] == name]
        r = rows[-1]
        v = np.asarray(r["vertices"])
        for th, com in zip(r["theta"], r["com_world"]):
            R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
            P = np.asarray(com) + v @ R.T
            ax.fill(P[:, 0], P[:, 1], alpha=0.15, color="C0", ec="C0")
        fw = np.asarray(r["finger_world"])
        ax.plot(fw[:, 0], fw[:, 1], "o-", color="C3", label="finger contact")
        ax.axhline(0, color="k", lw=1)
        ax.set_aspect("equal")
        ax.set_title(f"{name}: flip-up to {r['theta_goal']:.2f} rad (rank ratio {r['rank_ratio']:.1e})")
        ax.legend(loc="upper left", fontsize=8)
    ax = axes[1, 0]
    width = 0.8 / len(tightness.SHAPES)
    for i, name in enumerate(tightness.SHAPES):
        rows = [r for r in res["flipups"] if r["shape"] == name]
        worst = [max(r[k] for r in rows) for k in tightness.VIOLATIONS]
        ax.bar(np.arange(len(tightness.VIOLATIONS)) + i * width, np.maximum(worst, 1e-12), width, label=name)
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(tightness.VIOLATIONS)) + width, tightness.VIOLATIONS, rotation=15)
    ax.set_title("worst violation at the first moments")
    ax.legend(fontsize=8)
    ax = axes[1, 1]
    for name in tightness.SHAPES:
        rows = [r for r in res["flipups"] if r["shape"] == name]
        ax.plot([r["goal_fraction"] for r in rows], [r["rank_ratio"] for r in rows], "o-", label=name)
    ax.set_yscale("log")
    ax.set_xlabel("goal angle / balance angle")
    ax.set_title("rank ratio lambda_2 / lambda_1")
    ax.legend(fontsize=8)
    ax = axes[1, 2]
    s = res["so2"]
    t = np.linspace(0, 2 * math.pi, 200)
    ax.plot(np.cos(t), np.sin(t), color="0.7")
    for key, style, label in (("sdp_points", "o-", "SDP relaxation"), ("socp_points", "s--", "SOCP |x| <= 1")):
        P = np.asarray(s[key])
        ax.plot(P[:, 0], P[:, 1], style, label=f"{label}: cost {s[key.split('_')[0] + '_cost']:.3f}")
    ax.set_aspect("equal")
    ax.set_title(f"minimal SO(2) problem (optimum {s['optimum']:.3f})")
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    tmp = atomic_path(str(path))
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def gcs_flipup(out, gif: bool = True) -> dict:
    """A box flipped up about a corner (:mod:`torchcontact.sim.flipup`): the plan executed in MuJoCo,
    ``flipup.json``, ``flipup.png`` and with ``gif`` ``flipup.gif`` in ``out``."""
    from .sim.flipup import execute_flipup, plan_flipup

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pr, res = plan_flipup()
    run = execute_flipup(pr, res, frames=60 if gif else 0)
    frames = run.pop("frames")
    rec = dict(plan=dict(status=res.status, rank_ratio=res.rank_ratio, violations=res.violations,
                         theta=res.theta.tolist(), finger_world=res.finger_world.tolist(),
                         finger_force=res.finger_force.tolist()), run=run)
    write_json(out / "flipup.json", rec)
    _flipup_figure(pr, res, run, out / "flipup.png")
    if frames:
        write_gif(frames, str(out / "flipup.gif"), fps=12)
    print(f"plan: {res.status}, rank ratio {res.rank_ratio:.1e}, violations "
          + ", ".join(f"{k} {v:.1e}" for k, v in res.violations.items()))
    print(f"MuJoCo: final angle {run['final_angle']:.3f} rad (upright {run['target_angle']:.3f}), "
          f"{'upright' if run['success'] else 'NOT upright'}")
    print(f"-> {out / 'flipup.json'}, {out / 'flipup.png'}" + (f", {out / 'flipup.gif'}" if frames else ""))
    return rec


def _flipup_figure(pr, res, run, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4.2))
    v = pr.geom.vertices
    for th, com in zip(res.theta, res.com_world):
        R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        P = com + v @ R.T
        a0.fill(P[:, 0], P[:, 1], alpha=0.15, color="C0", ec="C0")
    a0.plot(res.finger_world[:, 0], res.finger_world[:, 1], "o-", color="C3", label="planned finger contact")
    a0.axhline(0, color="k", lw=1)
    a0.set_aspect("equal")
    a0.legend(fontsize=8)
    a0.set_title(f"plan (relaxation, rank ratio {res.rank_ratio:.1e})")
    a1.plot(run["time"], run["angle"], label="MuJoCo box angle")
    a1.axhline(run["target_angle"], color="C2", ls="--", label="upright")
    a1.axhline(res.theta[-1], color="C3", ls=":", label="plan's last knot")
    a1.set_xlabel("t (s)")
    a1.set_ylabel("angle (rad)")
    a1.legend(fontsize=8)
    a1.set_title(f"executed: final {run['final_angle']:.3f} rad, {'upright' if run['success'] else 'not upright'}")
    fig.tight_layout()
    tmp = atomic_path(str(path))
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
