"""Console script ``torchcontact``: demo, plan, validate, bench, view."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import ConfigError


def _planner_args(p, multi=False):
    if multi:
        p.add_argument("--planner", nargs="+", default=["mppi"], help="planner names or config paths")
    else:
        p.add_argument("--planner", default="mppi", help="a name in configs/planners or a config path")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a planner field, e.g. --set planner.mppi.num_samples=1024")
    p.add_argument("--device", default="cpu")


def _goal_args(p):
    p.add_argument("--goals", default="task", choices=("task", "around"),
                   help="task: the task's goal in every trial; around: trial i's goal is the task's goal turned "
                        "by 360 i / trials deg about the object's start (same distance and turn)")


def _print_records(records):
    cols = ["trial", "success", "time_to_goal", "final_position_error", "final_orientation_error",
            "peak_penetration", "latency_ms_p95"]
    print(" ".join(f"{c:>14.14}" for c in cols))
    for r in records:
        print(" ".join(f"{(f'{r[c]:.4g}' if isinstance(r[c], float) else str(r[c])):>14}" for c in cols))
    ok = sum(r["success"] for r in records)
    print(f"success {ok}/{len(records)} ({100 * ok / len(records):.0f} %)")


def cmd_demo(args) -> int:
    from . import demo

    return demo.main_mujoco(out=args.out, trials=args.trials, seed=args.seed, device=args.device)


def cmd_plan(args) -> int:
    from .evaluate import plan, write_json
    from .planners.factory import load_planner_config
    from .tasks import load_task
    from .viz import plot_trajectory
    import numpy as np

    task = load_task(args.task)
    cfg = load_planner_config(args.planner, args.set)
    res = plan([task], cfg, iterations=args.iterations, device=args.device)[0]
    out = Path(args.out)
    write_json(out / "plan.json", res)
    png = plot_trajectory(task, np.asarray(res["states"]), str(out / "plan.png"), f"{task.name}: open-loop plan")
    print(f"plan of {task.name} ({cfg.name}): cost {res['cost']:.4f}, {res['iterations']} iterations in "
          f"{res['solve_time']:.2f} s -> {out / 'plan.json'}, {png}")
    return 0


def cmd_validate(args) -> int:
    from .evaluate import validate, write_json
    from .planners.factory import load_planner_config
    from .tasks import load_task
    from .viz import plot_trajectory, write_gif

    task = load_task(args.task)
    cfg = load_planner_config(args.planner, args.set)
    records, history, frames = validate(task, cfg, args.trials, args.seed, render=args.render, device=args.device,
                                        goals=args.goals)
    _print_records(records)
    out = Path(args.out)
    write_json(out / "results.json", records)
    plot_trajectory(task, history[:, 0], str(out / "trial0.png"), f"{task.name} / {cfg.name}: trial 0 in MuJoCo")
    if frames:
        write_gif(frames, str(out / "trial0.gif"))
    print(f"-> {out / 'results.json'}, {out / 'trial0.png'}" + (f", {out / 'trial0.gif'}" if frames else ""))
    return 0


def cmd_bench(args) -> int:
    from .evaluate import bench, summarize, summary_markdown
    from .tasks import load_task

    tasks = [load_task(t) for t in args.tasks]
    records = bench(tasks, args.planner, args.trials, args.seed, args.out, args.set, device=args.device,
                    goals=args.goals)
    keys = ("task", "planner") + tuple(s.split("=", 1)[0] for s in args.set)
    print(summary_markdown(summarize(records, keys), keys))
    print(f"-> {Path(args.out) / 'results.json'}, {Path(args.out) / 'summary.md'}")
    return 0


def cmd_train_sdf(args) -> int:
    from training.train_sdf import ground_truth, train

    from .sdf.report import accuracy

    gt, surface, h = ground_truth(args.mesh, args.dim, seed=args.seed)
    model = train(gt, surface, steps=args.steps, seed=args.seed)
    model.meta.update(shape=Path(args.mesh).stem, mesh_hash=h, source=str(args.mesh),
                      accuracy=accuracy(model, gt, surface))
    model.save(args.out)
    acc = model.meta["accuracy"]
    print(f"trained a {args.dim}D SDF of {args.mesh} in {model.meta['training']['seconds']} s: MAE near "
          f"{acc['mae_near_mm']:.3f} mm, sign accuracy {100 * acc['sign_accuracy']:.3f} %, median normal error "
          f"{acc['normal_error_median_deg']:.2f} deg -> {args.out}")
    return 0


def cmd_sdf_report(args) -> int:
    from training.train_sdf import ground_truth

    from .evaluate import write_json
    from .sdf.neural import NeuralSDF
    from .sdf.report import accuracy, slice_figure

    model = NeuralSDF.load(args.ckpt)
    gt, surface, h = ground_truth(args.mesh, model.dim)
    if model.meta.get("mesh_hash") not in (None, h):
        print(f"warning: {args.ckpt} was trained on another mesh (hash {model.meta['mesh_hash'][:12]}... "
              f"vs {h[:12]}...)", file=sys.stderr)
    acc = accuracy(model, gt, surface)
    out = Path(args.out)
    write_json(out / "sdf_report.json", dict(checkpoint=str(args.ckpt), mesh=str(args.mesh), **acc))
    png = slice_figure(model, gt, str(out / "sdf_slices.png"))
    for k, v in acc.items():
        print(f"{k:>26}: {v:.6g}" if isinstance(v, float) else f"{k:>26}: {v}")
    print(f"-> {out / 'sdf_report.json'}, {png}")
    return 0


def cmd_gcs_tightness(args) -> int:
    from .planners.gcs.tightness import main

    main(args.out)
    return 0


def cmd_gcs_flipup(args) -> int:
    from .sim.flipup import main

    return 0 if main(args.out, gif=not args.no_gif)["run"]["success"] else 1


def cmd_view(args) -> int:
    import os

    from .sim import build_scene
    from .tasks import load_task

    task = load_task(args.task)
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        print("torchcontact view needs a display (DISPLAY is not set); use 'validate --render' for a GIF instead",
              file=sys.stderr)
        return 2
    import mujoco
    import mujoco.viewer

    m = build_scene(task).model()
    mujoco.viewer.launch(m, mujoco.MjData(m))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="torchcontact", description="Contact-rich planning in PyTorch, verified in MuJoCo")
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("demo", help="push_box end to end: MPPI in closed loop in MuJoCo, metrics, PNG and GIF")
    d.add_argument("--out", default="out/demo")
    d.add_argument("--trials", type=int, default=1)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--device", default="cpu")
    d.set_defaults(fn=cmd_demo)
    pl = sub.add_parser("plan", help="one open-loop plan in the torch model: plan.json and plan.png")
    pl.add_argument("task")
    pl.add_argument("--out", default="out/plan")
    pl.add_argument("--iterations", type=int, default=20)
    _planner_args(pl)
    pl.set_defaults(fn=cmd_plan)
    v = sub.add_parser("validate", help="closed loop in MuJoCo: metrics table and results.json")
    v.add_argument("task")
    v.add_argument("--trials", type=int, default=20)
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--out", default="out/validate")
    v.add_argument("--render", action="store_true", help="also write a GIF of trial 0")
    _goal_args(v)
    _planner_args(v)
    v.set_defaults(fn=cmd_validate)
    b = sub.add_parser("bench", help="tasks x planners x swept values: results.json, summary.md, plots")
    b.add_argument("tasks", nargs="+")
    b.add_argument("--trials", type=int, default=20)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--out", default="out/bench")
    _goal_args(b)
    _planner_args(b, multi=True)
    b.set_defaults(fn=cmd_bench)
    ts = sub.add_parser("train-sdf", help="fit a neural SDF to a mesh (2D footprint or 3D)")
    ts.add_argument("mesh")
    ts.add_argument("--out", required=True)
    ts.add_argument("--dim", type=int, default=2, choices=(2, 3))
    ts.add_argument("--steps", type=int, default=None, help="default: 800 in 2D, 1300 in 3D")
    ts.add_argument("--seed", type=int, default=0)
    ts.set_defaults(fn=cmd_train_sdf)
    sr = sub.add_parser("sdf-report", help="accuracy of a neural SDF against its mesh: JSON and slice PNG")
    sr.add_argument("ckpt")
    sr.add_argument("mesh")
    sr.add_argument("--out", default="out/sdf_report")
    sr.set_defaults(fn=cmd_sdf_report)
    gt = sub.add_parser("gcs-tightness", help="the seed's tightness study of the SDP relaxation: table, JSON, PNG")
    gt.add_argument("--out", default="benchmarks/results/gcs_tightness")
    gt.set_defaults(fn=cmd_gcs_tightness)
    gf = sub.add_parser("gcs-flipup", help="a box flipped up about a corner: the relaxation's plan executed in MuJoCo")
    gf.add_argument("--out", default="benchmarks/results/gcs_flipup")
    gf.add_argument("--no-gif", action="store_true")
    gf.set_defaults(fn=cmd_gcs_flipup)
    w = sub.add_parser("view", help="the scene in MuJoCo's interactive viewer (needs a display)")
    w.add_argument("task")
    w.set_defaults(fn=cmd_view)
    args = p.parse_args(argv)
    try:
        return args.fn(args)
    except (ConfigError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
