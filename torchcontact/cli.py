"""Console script ``torchcontact``: demo, plan, validate, bench, view."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import ConfigError
from .metadata import run_metadata


EXAMPLES = {
    "demo": "torchcontact demo --out out/demo",
    "plan": "torchcontact plan configs/tasks/push_tee.yaml --planner crisp-mppi --out out/plan\n"
            "  torchcontact plan configs/tasks/push_box.yaml --planner gcs     # GCS alone: modes, bound, gap",
    "validate": "torchcontact validate configs/tasks/push_box.yaml --trials 20 --goals around --render --out out/box",
    "bench": "torchcontact bench configs/tasks/push_box.yaml configs/tasks/push_tee.yaml --planner mppi crisp-mppi \\\n"
             "      --trials 20 --set mppi.num_samples=128,512,2048 --out out/bench\n"
             "  torchcontact bench configs/tasks/*.yaml --planner mppi crisp-mppi --chunk 5 --ray --out out/bench  # on Ray",
    "train-sdf": "torchcontact train-sdf data/meshes/star.obj --out out/star_2d.pt\n"
                 "  torchcontact train-sdf data/meshes/*.obj --out out/sdfs --ray     # one Ray task per mesh",
    "sdf-report": "torchcontact sdf-report out/star_2d.pt data/meshes/star.obj --out out/star_report",
    "gcs-tightness": "torchcontact gcs-tightness --out out/gcs_tightness",
    "record": "torchcontact record configs/tasks/push_box.yaml --pushes 50 --seed 0 --out out/box_pushes.npz",
    "fit-model": "torchcontact fit-model configs/tasks/push_box.yaml out/box_pushes.npz --out out/box_model.json \\\n"
                 "      --heldout out/box_heldout.npz --report out/box_fit",
    "gcs-flipup": "torchcontact gcs-flipup --out out/gcs_flipup",
    "view": "torchcontact view configs/tasks/push_tee.yaml",
}


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults in the help, examples kept as written."""


class _Once(argparse.Action):
    """An option that may be given once: a second value is refused, not silently taken."""

    def __call__(self, parser, namespace, values, option_string=None):
        if getattr(namespace, "_given_" + self.dest, False):
            parser.error(f"{option_string} given twice ({getattr(namespace, self.dest)!r} and {values!r}); "
                         f"this command takes one")
        setattr(namespace, "_given_" + self.dest, True)
        setattr(namespace, self.dest, values)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {v}")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number in [0, 2**32), got {text!r}") from None
    if not 0 <= v < 2**32:  # per-trial seeds are seed * 1000 + trial, in 64 bits
        raise argparse.ArgumentTypeError(f"expected a whole number in [0, 2**32), got {v}")
    return v


def _threads(text: str):
    return "auto" if text == "auto" else _positive_int(text)


def _runtime_args(p):
    p.add_argument("--device", default="cpu", action=_Once,
                   help="where the planner's tensors live: cpu, cuda, cuda:N (needs a CUDA build of torch) or mps")
    p.add_argument("--threads", type=_threads, default="auto", metavar="N|auto",
                   help="torch threads for this process; auto: see the README's 'Threads' section")


def _planner_args(p, multi=False):
    if multi:
        p.add_argument("--planner", nargs="+", action="extend", default=argparse.SUPPRESS, metavar="NAME",
                       help="planner names (torchcontact/configs/planners/NAME.yaml) or config paths; '--planner A B' and "
                            "'--planner A --planner B' both run A and B (default: mppi)")
        p.add_argument("--set", action="append", default=[], metavar="KEY=V[,V2,...]",
                       help="override a planner field, e.g. --set mppi.num_samples=1024; a comma list sweeps it "
                            "(every combination of the swept fields is run)")
    else:
        p.add_argument("--planner", default="mppi", action=_Once, metavar="NAME",
                       help="a name in torchcontact/configs/planners (an xArm6 task takes xarm6-NAME.yaml where it exists) or a "
                            "config path")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a planner field, e.g. --set mppi.num_samples=1024 --set crisp.alpha=0.3")
    _runtime_args(p)


def _goal_args(p):
    p.add_argument("--goals", default="task", choices=("task", "around"),
                   help="task: the task's goal in every trial; around: trial i's goal is the task's goal turned "
                        "by 360 i / trials deg about the object's start (same distance and turn)")


def _perturb_args(p):
    p.add_argument("--sim-perturb", default="", metavar="FIELD=FRACTION,...",
                   help="the MuJoCo scene differs from the planner's model: each trial's (each push's) scene scales "
                        "friction (object-table), pusher_friction and mass by factors drawn uniformly in [1 - f, 1 + f], "
                        "seeded, recorded with the trial; e.g. friction=0.3,pusher_friction=0.3")


def _trial_args(p, trials: int = 20):
    p.add_argument("--trials", type=_positive_int, default=trials, help="closed-loop trials (seeded start noise)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the trials' start noise and the planners' samples")


def cmd_demo(args) -> int:
    from . import demo

    return demo.main_mujoco(out=args.out, trials=args.trials, seed=args.seed, device=args.device)


def cmd_plan(args) -> int:
    from .files import writable_dir, write_json
    from .open_loop import plan
    from .planners.factory import load_planner_config, resolved_config
    from .tasks import load_task
    from .viz import plot_trajectory
    import numpy as np

    task = load_task(args.task)
    cfg = load_planner_config(args.planner, args.set, robot=task.robot.kind)
    out = writable_dir(args.out)  # checked before the plan is made
    res = plan([task], cfg, iterations=args.iterations, device=args.device, progress=True)[0]
    write_json(out / "plan.json", dict(res, meta=run_metadata(resolved_config(task, cfg), task)))
    title = f"{task.name} / {cfg.name}: open-loop plan"
    if res["kind"] == "mppi":
        states = np.asarray(res["states"])
        horizon = (len(states) - 1) * res["dt"]
        ref = res.get("reference")
        note = f"MPPI rollout: its {horizon:.2f} s horizon" + (
            f"; {ref['solver'].upper()} plan dotted: {ref.get('horizon_s', float('nan')):.1f} s" if ref else "")
        png = plot_trajectory(task, states, str(out / "plan.png"), title, dt=res["dt"], reference=ref, note=note)
        line = f"cost {res['cost']:.4f}, {res['iterations']} iterations in {res['solve_time']:.2f} s"
        if ref:
            line += "; " + _reference_line(ref)
    else:
        states = _plan_states(res)
        dt = res.get("dt")
        png = None
        if states is not None:
            png = plot_trajectory(task, states, str(out / "plan.png"), title, dt=dt, times=res.get("times"),
                                  note=f"{res['solver'].upper()} plan: {res.get('horizon_s', float('nan')):.1f} s")
        line = _reference_line(res)
    print(f"plan of {task.name} ({cfg.name}): {line} -> {out / 'plan.json'}" + (f", {png}" if png else ""))
    return 0


def _reference_line(r: dict) -> str:
    """One line about a CRISP or GCS plan record."""
    if r["solver"] == "crisp":
        return (f"CRISP {r['status']} in {r['iterations']} iterations ({r['solve_time']:.2f} s), cost {r['cost']:.4g}, "
                f"max violation {r['max_violation']:.2g}")
    if not r.get("modes"):
        return f"GCS {r['status']}"
    return (f"GCS {r['status']}: modes {' -> '.join(r['modes'])}, relaxed cost {r['relaxed_cost']:.4g}, rounded "
            f"{r['rounded_cost']:.4g}, gap {100 * r['gap']:.1f} %")


def _plan_states(r: dict):
    """``(M, 5)`` object pose and pusher of a CRISP or GCS plan record, or None without a plan."""
    import numpy as np

    if not r.get("object"):
        return None
    obj = np.asarray(r["object"])
    pusher = np.asarray(r["contact"] if r["solver"] == "crisp" else r["finger"])
    pusher = np.vstack((pusher, pusher[-1:]))[: len(obj)] if len(pusher) < len(obj) else pusher
    return np.hstack((obj, pusher))


def cmd_validate(args) -> int:
    from .evaluate import records_table, validate, write_csv, write_json
    from .files import writable_dir
    from .planners.factory import load_planner_config, make_planner, resolved_config
    from .tasks import load_task
    from .viz import plot_trial_pictures, write_gif

    task = load_task(args.task)
    cfg = load_planner_config(args.planner, args.set, robot=task.robot.kind)
    planner = make_planner(task, cfg, args.device)
    out = writable_dir(args.out)  # checked before the trials run
    records, history, frames = validate(task, cfg, args.trials, args.seed, render=args.render, device=args.device,
                                        goals=args.goals, planner=planner, sim_perturb=args.sim_perturb)
    print(records_table(records))
    write_json(out / "results.json", dict(meta=run_metadata(resolved_config(task, cfg), task), records=records))
    write_csv(out / "results.csv", records)
    first = getattr(getattr(planner, "reference", None), "first_plans", None)
    pngs = plot_trial_pictures(task, cfg.name, records, history, out, first)
    gif = None
    if frames:
        gif = write_gif(frames, str(out / "trial0.gif"), dt=2 * task.dt, goal=records[0]["goal"],
                        states=history[::2, 0], tolerance=(task.tolerance.position, task.tolerance.orientation))
    print(f"-> {out / 'results.json'}, {out / 'results.csv'}, {pngs[0]}" + (f" (and {len(pngs) - 1} more trial pictures)" if len(pngs) > 1 else "")
          + (f", {gif}" if gif else ""))
    return 0


def _ray_options(args):
    """The ``--ray`` options as :class:`~torchcontact.dispatch.RayOptions`, or None without ``--ray``."""
    from .dispatch import RayOptions

    if args.ray is None:
        return None
    return RayOptions(address=None if args.ray == "local" else args.ray, cpus=args.ray_cpus, gpus=args.ray_gpus)


def _ray_args(p, unit: str):
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help=f"run the {unit} as Ray tasks (pip install \"torchcontact[ray]\"): on a running cluster at "
                        "ADDRESS ('auto', 'ray://HOST:10001'), or RAY_ADDRESS, or without either a cluster started on this "
                        "machine")
    p.add_argument("--ray-cpus", type=float, default=1.0, metavar="N",
                   help=f"CPUs per Ray task ({unit}); also its torch threads")
    p.add_argument("--ray-gpus", type=float, default=0.0, metavar="F",
                   help="GPUs per Ray task, a fraction shares one (with --device cuda)")


def cmd_bench(args) -> int:
    import signal
    import threading

    from .evaluate import BenchFailed, bench, summarize, summary_markdown
    from .tasks import load_task

    tasks = [load_task(t) for t in args.tasks]
    main_thread = threading.current_thread() is threading.main_thread()
    # SIGTERM ends the process through Python's exit path, so a Ray cluster started here is shut down
    term = signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM)) if main_thread else None
    try:
        records = bench(tasks, getattr(args, "planner", None) or ["mppi"], args.trials, args.seed, args.out, args.set,
                        device=args.device, goals=args.goals, sim_perturb=args.sim_perturb, resume=args.resume,
                        chunk=args.chunk, ray=_ray_options(args))
    except BenchFailed as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, term)
    keys = ("task", "planner") + tuple(s.split("=", 1)[0] for s in args.set)
    print(summary_markdown(summarize(records, keys), keys))
    out = Path(args.out)
    print(f"-> {out / 'results.json'}, {out / 'results.csv'}, {out / 'summary.md'}")
    return 0


def _sdf_outputs(meshes: list[str], out: str, dim: int) -> list[Path]:
    """Where each mesh's checkpoint goes: ``out`` itself for one mesh and an ``out`` ending in ``.pt``,
    else ``out/<mesh stem>_<dim>d.pt``; a ConfigError for a missing mesh or two meshes of one name."""
    for m in meshes:
        if not Path(m).is_file():
            raise ConfigError(f"train-sdf: mesh {m}: no such file")
    if str(out).endswith(".pt"):
        if len(meshes) > 1:
            raise ConfigError(f"--out {out}: {len(meshes)} meshes need a folder for their checkpoints, not one .pt file")
        return [Path(out)]
    paths = [Path(out) / f"{Path(m).stem}_{dim}d.pt" for m in meshes]
    seen = {}
    for m, p in zip(meshes, paths):
        if p in seen:
            raise ConfigError(f"train-sdf: {seen[p]} and {m} would both be written to {p}; rename one")
        seen[p] = m
    return paths


def cmd_train_sdf(args) -> int:
    from training.train_sdf import TrainJob, train_mesh

    from .dispatch import connect, run_local, run_ray
    from .files import writable_dir

    outs = _sdf_outputs(args.mesh, args.out, args.dim)
    ray = _ray_options(args)
    if ray is not None:
        connect(ray)  # an unreachable cluster refused before any folder is made
    for folder in {p.parent for p in outs}:
        writable_dir(folder, "--out's folder")  # checked before the training runs
    jobs = [TrainJob(str(m), args.dim, args.steps, args.seed, progress=ray is None) for m in args.mesh]
    where = dict(zip(jobs, outs))
    outcomes = run_ray(train_mesh, jobs, ray) if ray else run_local(train_mesh, jobs)
    failed = 0
    from tqdm import tqdm

    with tqdm(total=len(jobs), desc="train-sdf", unit="mesh", disable=ray is None or len(jobs) < 2) as bar:
        for o in outcomes:
            bar.update(1)
            if o.error is not None:
                failed += 1
                bar.write(f"error: training on {o.job.mesh} failed:\n{o.error}")
                continue
            model, out = o.result, where[o.job]
            model.save(out)
            acc = model.meta["accuracy"]
            bar.write(f"trained a {args.dim}D SDF of {o.job.mesh} in {model.meta['training']['seconds']} s: MAE near "
                      f"{acc['mae_near_mm']:.3f} mm, sign accuracy {100 * acc['sign_accuracy']:.3f} %, median normal "
                      f"error {acc['normal_error_median_deg']:.2f} deg -> {out}")
    if failed:
        print(f"error: {failed} of {len(jobs)} meshes failed; the others' checkpoints are written", file=sys.stderr)
        return 1
    return 0


def cmd_sdf_report(args) -> int:
    from training.train_sdf import ground_truth

    from .files import write_json
    from .sdf.neural import NeuralSDF
    from .sdf.report import accuracy, slice_figure

    model = NeuralSDF.load(args.ckpt)
    gt, surface, h = ground_truth(args.mesh, model.dim)
    if model.meta.get("mesh_hash") not in (None, h):
        print(f"warning: {args.ckpt} was trained on another mesh (hash {model.meta['mesh_hash'][:12]}... "
              f"vs {h[:12]}...)", file=sys.stderr)
    acc = accuracy(model, gt, surface)
    out = Path(args.out)
    write_json(out / "sdf_report.json", dict(checkpoint=str(args.ckpt), mesh=str(args.mesh), **acc, meta=run_metadata()))
    png = slice_figure(model, gt, str(out / "sdf_slices.png"))
    for k, v in acc.items():
        print(f"{k:>26}: {v:.6g}" if isinstance(v, float) else f"{k:>26}: {v}")
    print(f"-> {out / 'sdf_report.json'}, {png}")
    return 0


def cmd_record(args) -> int:
    import numpy as np

    from .sysid import record
    from .tasks import load_task

    from .files import writable_dir

    task = load_task(args.task)
    writable_dir(Path(args.out).parent, "--out's folder")  # checked before the pushes run
    log = record(task, args.pushes, seed=args.seed, duration=args.duration, progress=True, sim_perturb=args.sim_perturb)
    log.save(args.out)
    moved = 1e3 * float(np.linalg.norm(log.object[:, -1, :2] - log.object[:, 0, :2], axis=-1).mean())
    print(f"recorded {args.pushes} pushes of {args.duration:g} s of {task.name} in MuJoCo (objects moved {moved:.1f} mm "
          f"on average) -> {args.out}")
    return 0


def cmd_fit_model(args) -> int:
    from .files import writable_dir, write_json
    from .model_params import save_params
    from .sysid import fit, load_log
    from .tasks import load_task
    from .viz import plot_fit

    task = load_task(args.task)
    writable_dir(Path(args.out).parent, "--out's folder")  # checked before the fit runs
    writable_dir(Path(args.report) if args.report else Path(args.out).with_suffix(""), "--report")
    log = load_log(args.log, task)
    heldout = load_log(args.heldout, task) if args.heldout else None
    res = fit(task, log, heldout, steps=args.steps, window=args.window, progress=True, residual=args.residual)
    report = Path(args.report) if args.report else Path(args.out).with_suffix("")
    write_json(report / "fit.json", dict(res.record(), meta=run_metadata(tasks=task), log=str(args.log),
                                         heldout=str(args.heldout) if args.heldout else "a fifth of the log"))
    if res.status == "diverged":
        print(f"error: the fit diverged (loss {res.losses[-1] if res.losses else float('nan'):.3g}); no parameter file "
              f"written; report -> {report / 'fit.json'}", file=sys.stderr)
        return 1
    save_params(args.out, task, res)
    png = plot_fit(task, log if heldout is None else heldout, res, str(report / "fit.png"))
    print(f"fitted {task.name} to {res.pushes_fit} pushes in {res.fit_seconds:.1f} s ({res.status}): rho "
          f"{1e3 * res.rho_task:.1f} -> {1e3 * res.rho:.1f} mm, pusher friction {res.pusher_friction_task:.3f} -> "
          f"{res.pusher_friction:.3f}; held-out final position error {res.heldout_position_error_mm_before:.1f} -> "
          f"{res.heldout_position_error_mm_after:.1f} mm mean, {res.heldout_position_error_mm_median_before:.1f} -> "
          f"{res.heldout_position_error_mm_median_after:.1f} mm median ({res.pushes_heldout} pushes)")
    if res.residual != "not fitted":
        print(f"learned residual {res.residual}: out-of-bag error {res.residual_oob_mm_physical:.1f} -> "
              f"{res.residual_oob_mm:.1f} mm; held out {res.heldout_position_error_mm_physical:.1f} mm with rho and "
              f"friction alone, {res.heldout_position_error_mm_residual:.1f} mm with the residual")
    print(f"-> {args.out} (name it as 'model: {args.out}' in a task file), {report / 'fit.json'}, {png}")
    return 0


def cmd_gcs_tightness(args) -> int:
    from .studies import gcs_tightness

    gcs_tightness(args.out)
    return 0


def cmd_gcs_flipup(args) -> int:
    from .studies import gcs_flipup

    return 0 if gcs_flipup(args.out, gif=not args.no_gif)["run"]["success"] else 1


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


def _command(sub, name: str, help: str, fn):
    p = sub.add_parser(name, help=help, description=help[0].upper() + help[1:] + ".",
                       epilog=f"example:\n  {EXAMPLES[name]}", formatter_class=_Formatter)
    p.set_defaults(fn=fn)
    return p


def build_parser() -> argparse.ArgumentParser:
    """The ``torchcontact`` command line: one subcommand per job, each with its help and an example."""
    from . import __version__

    p = argparse.ArgumentParser(prog="torchcontact", description="Contact-rich planning in PyTorch, verified in MuJoCo",
                                formatter_class=_Formatter,
                                epilog="'torchcontact COMMAND --help' lists a command's options with an example")
    p.add_argument("--version", action="version", version=f"torchcontact {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    d = _command(sub, "demo", "push_box end to end: MPPI in closed loop in MuJoCo, metrics, PNG and GIF", cmd_demo)
    d.add_argument("--out", default="out/demo", help="folder for results.json, push_box.png and push_box.gif")
    _trial_args(d, trials=1)
    _runtime_args(d)
    pl = _command(sub, "plan", "one open-loop plan in the torch model (mppi, crisp, gcs, or a hybrid with the plan it "
                               "follows): plan.json and plan.png", cmd_plan)
    pl.add_argument("task", help="a task file (configs/tasks/*.yaml)")
    pl.add_argument("--out", default="out/plan", help="folder for plan.json and plan.png")
    pl.add_argument("--iterations", type=_positive_int, default=20,
                    help="MPPI command calls (each runs the config's mppi.iterations); CRISP and GCS stop by their "
                         "own rules")
    _planner_args(pl)
    v = _command(sub, "validate", "closed loop in MuJoCo: metrics table, results.json and .csv, a picture per trial",
                 cmd_validate)
    v.add_argument("task", help="a task file (configs/tasks/*.yaml)")
    _trial_args(v)
    v.add_argument("--out", default="out/validate", help="folder for results.json, trial pictures and the GIF")
    v.add_argument("--render", action="store_true", help="also write a GIF of trial 0 (MuJoCo, offscreen)")
    _goal_args(v)
    _perturb_args(v)
    _planner_args(v)
    b = _command(sub, "bench", "tasks x planners x swept values in MuJoCo: results.json/.csv, summary.md, plots",
                 cmd_bench)
    b.add_argument("tasks", nargs="+", help="task files")
    _trial_args(b)
    b.add_argument("--out", default="out/bench", help="folder for results, summary.md and the plots")
    b.add_argument("--resume", action="store_true", help="continue the bench in --out: keep its finished trials, "
                                                         "run the missing ones (same trials, seed and goals)")
    b.add_argument("--chunk", type=_positive_int, default=None, metavar="N",
                   help="trials per batch, the unit that runs on one worker and is stored when done (default: a "
                        "whole cell); a trial's record does not depend on it")
    _ray_args(b, "chunks")
    _goal_args(b)
    _perturb_args(b)
    _planner_args(b, multi=True)
    ts = _command(sub, "train-sdf", "fit a neural SDF to a mesh (2D footprint or 3D)", cmd_train_sdf)
    ts.add_argument("mesh", nargs="+", help="mesh files (.obj, .stl, .ply)")
    ts.add_argument("--out", required=True, help="the checkpoint to write (.pt), or for several meshes a folder "
                                                 "(MESH_STEM_<dim>d.pt each)")
    ts.add_argument("--dim", type=int, default=2, choices=(2, 3), help="2: the footprint at the table; 3: the solid")
    ts.add_argument("--steps", type=_positive_int, default=None, help="optimiser steps (default: 800 in 2D, 1300 in 3D)")
    ts.add_argument("--seed", type=_seed, default=0, help="seed of the samples and the initial weights")
    ts.add_argument("--threads", type=_threads, default="auto", metavar="N|auto", help="torch threads for this process")
    _ray_args(ts, "meshes")
    sr = _command(sub, "sdf-report", "accuracy of a neural SDF against its mesh: JSON and slice PNG", cmd_sdf_report)
    sr.add_argument("ckpt", help="a checkpoint from train-sdf")
    sr.add_argument("mesh", help="the mesh it was trained on")
    sr.add_argument("--out", default="out/sdf_report", help="folder for sdf_report.json and sdf_slices.png")
    rc = _command(sub, "record", "random pushes in the task's MuJoCo scene, logged for fit-model (.npz: time, "
                                 "pusher, object)", cmd_record)
    rc.add_argument("task", help="a task file with a pusher or cube pusher")
    rc.add_argument("--pushes", type=_positive_int, default=50, help="pushes to record")
    rc.add_argument("--seed", type=_seed, default=0, help="seed of the pushes' sides, aims and speeds")
    rc.add_argument("--duration", type=float, default=1.0, help="s per push")
    rc.add_argument("--out", required=True, help="the log to write (.npz)")
    _perturb_args(rc)
    rc.add_argument("--threads", type=_threads, default="auto", metavar="N|auto", help="torch threads for this process")
    fm = _command(sub, "fit-model", "fit the pushing model's rho and pusher friction to logged pushes: a parameter "
                                    "file a task names as 'model:', a report", cmd_fit_model)
    fm.add_argument("task", help="the task file whose model is fitted")
    fm.add_argument("log", help="a push log (.npz, from torchcontact record or a robot)")
    fm.add_argument("--out", required=True, help="the parameter file to write (.json)")
    fm.add_argument("--heldout", help="a second log to measure on (default: a seeded fifth of LOG, not fitted)")
    fm.add_argument("--report", help="folder for fit.json and fit.png (default: OUT without its suffix)")
    fm.add_argument("--steps", type=_positive_int, default=150, help="Adam steps at most")
    fm.add_argument("--window", type=_positive_int, default=None,
                    help="control steps per multiple-shooting window (default: 1 s of steps)")
    fm.add_argument("--residual", action="store_true",
                    help="also fit a learned residual on the object's twist, kept if it lowers the out-of-bag "
                         "error (written beside OUT as NAME.residual.pt)")
    fm.add_argument("--threads", type=_threads, default="auto", metavar="N|auto", help="torch threads for this process")
    gt = _command(sub, "gcs-tightness", "the seed's tightness study of the SDP relaxation: table, JSON, PNG",
                  cmd_gcs_tightness)
    gt.add_argument("--out", default="out/gcs_tightness", help="folder for the table, JSON and PNG")
    gf = _command(sub, "gcs-flipup", "a box flipped up about a corner: the relaxation's plan executed in MuJoCo",
                  cmd_gcs_flipup)
    gf.add_argument("--out", default="out/gcs_flipup", help="folder for the results, PNG and GIF")
    gf.add_argument("--no-gif", action="store_true", help="skip the GIF")
    w = _command(sub, "view", "the scene in MuJoCo's interactive viewer (needs a display)", cmd_view)
    w.add_argument("task", help="a task file")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import torch

    from ._checks import check_device
    from .runtime import set_threads

    threads = torch.get_num_threads()
    try:
        if hasattr(args, "device"):
            check_device(args.device)
        if hasattr(args, "threads"):
            set_threads(args.threads)
        return args.fn(args)
    except (ConfigError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        torch.set_num_threads(threads)  # main() called from Python leaves the caller's setting as it was


if __name__ == "__main__":
    sys.exit(main())
