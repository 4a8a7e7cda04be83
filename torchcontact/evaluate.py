"""The three things a user does after planning: an open-loop plan, closed-loop validation in
MuJoCo, and benchmarks over tasks x planners x parameter values. Results are written atomically."""
from __future__ import annotations

import itertools
import json
import math
from pathlib import Path


from .config import ConfigError
from .files import remove_partials, writable_dir, write_json, write_text
from .planners.factory import PlannerConfig, load_planner_config, make_planner, resolved_config
from .tasks import Task


def validate(task: Task, cfg: PlannerConfig, trials: int = 20, seed: int = 0, render: bool = False,
             progress: bool = True, device: str = "cpu", goals: str = "task", planner=None, sim_perturb=None):
    """Closed loop in MuJoCo: ``(records, history, frames)``; see ``sim.runner.run_closed_loop``.
    ``goals``: "task" (the task's goal in every trial) or "around" (``sim.goals.goals_around``: the
    goal turned about the start, a different direction per trial). ``planner``: one made by
    ``make_planner(task, cfg, device)`` (to read its plans afterwards), else a new one. ``sim_perturb``:
    ``"friction=0.3,..."`` or its parsed dict (:mod:`~torchcontact.sim.perturb`)."""
    from .sim.goals import make_goals
    from .sim.runner import run_closed_loop

    if trials < 1:
        raise ConfigError(f"trials must be >= 1, got {trials}")
    per_trial = None if goals == "task" else make_goals(task, trials, goals)  # checked by run_closed_loop
    planner = make_planner(task, cfg, device) if planner is None else planner
    from .sim.perturb import parse_perturb

    spec = parse_perturb(sim_perturb)
    return run_closed_loop(task, planner, cfg.name, trials=trials, seed=seed, render=render, progress=progress,
                           device=device, goals=per_trial, sim_perturb=spec)


# records_table's columns: metric, header with unit, scale to that unit (None: not a number)
TABLE_COLUMNS = (("trial", "trial", None), ("success", "success", None), ("time_to_goal", "time to goal s", 1.0),
                 ("final_position_error", "pos. error mm", 1e3),
                 ("final_orientation_error", "orient. error deg", 180 / math.pi),
                 ("peak_penetration", "penetration mm", 1e3), ("latency_ms_p95", "latency p95 ms", 1.0))


def records_table(records: list[dict]) -> str:
    """Per-trial metrics as an aligned text table with units, and the success count."""
    cols = [c for c in TABLE_COLUMNS if c[0] != "final_orientation_error" or any(r.get("orientation_goal", True)
                                                                                 for r in records)]
    head = [h for _, h, _ in cols]
    rows = []
    for r in records:
        row = []
        for key, _, scale in cols:
            v = r.get(key)
            row.append("-" if v is None else str(v) if scale is None else f"{v * scale:.1f}")
        rows.append(row)
    w = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    lines = ["  ".join(h.rjust(w[i]) for i, h in enumerate(head))]
    lines += ["  ".join(v.rjust(w[i]) for i, v in enumerate(r)) for r in rows]
    ok = sum(r["success"] for r in records)
    lo, hi = wilson_interval(ok, len(records))
    lines.append(f"success {ok}/{len(records)} ({100 * ok / len(records):.0f} %, 95 % CI {100 * lo:.0f}-{100 * hi:.0f} %)")
    return "\n".join(lines)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % by default): ``(low, high)`` in [0, 1]."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


METRICS = ("time_to_goal", "final_position_error", "final_orientation_error", "peak_penetration", "latency_ms_p95",
           "object_path_length", "robot_path_length", "latency_ms_mean")


def _quartiles(values):
    """``(q1, median, q3)`` of a non-empty list (linear interpolation), or ``(None, None, None)``."""
    if not values:
        return None, None, None
    import numpy as np

    q = np.percentile(np.asarray(values, dtype=np.float64), [25, 50, 75])
    return float(q[0]), float(q[1]), float(q[2])


def summarize(records: list[dict], keys=("task", "planner")) -> list[dict]:
    """Per group: ``trials``, success rate with its 95 % Wilson interval (``success_ci_low``,
    ``success_ci_high``), and per metric its median with ``<metric>_q1`` / ``<metric>_q3`` (time to goal over
    successful trials; orientation error only where the goal has an orientation)."""
    groups: dict = {}
    for r in records:
        groups.setdefault(tuple(r.get(k) for k in keys), []).append(r)
    rows = []
    for key, rs in groups.items():
        ok = sum(r["success"] for r in rs)
        lo, hi = wilson_interval(ok, len(rs))
        row = dict(zip(keys, key), trials=len(rs), successes=ok, success_rate=ok / len(rs), success_ci_low=lo,
                   success_ci_high=hi)
        for f in METRICS:
            vals = [r[f] for r in rs if r.get(f) is not None
                    and (f != "final_orientation_error" or r.get("orientation_goal", True))]
            row[f + "_q1"], row[f], row[f + "_q3"] = _quartiles(vals)
        if any("obstacle_clearance" in r for r in rs):  # tasks with obstacles: the worst trial matters
            q = _quartiles([r["obstacle_clearance"] for r in rs])
            row.update(obstacle_clearance=q[1], obstacle_clearance_min=min(r["obstacle_clearance"] for r in rs),
                       pusher_obstacle_clearance_min=min(r["pusher_obstacle_clearance"] for r in rs))
        rows.append(row)
    return rows


# summary.md's columns: metric, header with unit, scale to that unit, digits
SUMMARY_COLUMNS = (("time_to_goal", "time to goal (s)", 1.0, 2), ("final_position_error", "position error (mm)", 1e3, 1),
                   ("final_orientation_error", "orientation error (deg)", 180 / math.pi, 1),
                   ("peak_penetration", "peak penetration (mm)", 1e3, 2), ("latency_ms_mean", "latency mean (ms)", 1.0, 0),
                   ("latency_ms_p95", "latency p95 (ms)", 1.0, 0))


def summary_markdown(rows: list[dict], keys) -> str:
    """The rows as a Markdown table: n, success with its 95 % Wilson interval, and median [IQR] per metric
    in the unit its header names."""
    cols = list(keys) + ["n", "success (95 % CI)"] + [h for _, h, _, _ in SUMMARY_COLUMNS]
    clear = any("obstacle_clearance" in r for r in rows)
    if clear:
        cols += ["obstacle clearance median (mm)", "worst obstacle clearance (mm)", "worst pusher clearance (mm)"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]

    def cell(r, f, scale, digits):
        if r.get(f) is None:
            return "-"
        med = f"{r[f] * scale:.{digits}f}"
        if r.get(f + "_q1") is None:
            return med
        return f"{med} [{r[f + '_q1'] * scale:.{digits}f}, {r[f + '_q3'] * scale:.{digits}f}]"

    for r in rows:
        vals = [str(r[k]) for k in keys] + [str(r["trials"]), f"{r['successes']}/{r['trials']} = {100 * r['success_rate']:.0f} % "
                                            f"({100 * r['success_ci_low']:.0f}-{100 * r['success_ci_high']:.0f})"]
        vals += [cell(r, f, sc, dg) for f, _, sc, dg in SUMMARY_COLUMNS]
        if clear:
            vals += [cell(r, "obstacle_clearance", 1e3, 1), cell(r, "obstacle_clearance_min", 1e3, 1),
                     cell(r, "pusher_obstacle_clearance_min", 1e3, 1)]
        lines.append("| " + " | ".join(vals) + " |")
    note = ("Median [interquartile range] over trials; time to goal over the successful trials; orientation error "
            "only for goals with an orientation (tolerance < pi); success interval: Wilson, 95 %.")
    if clear:
        note += " Clearances: the closest the object (or the pusher) came to an obstacle, < 0: overlap."
    return "\n".join(lines) + "\n\n" + note + "\n"


def write_csv(path, records: list[dict]) -> None:
    """The records as CSV, one row per trial (nested fields flattened with dots), written atomically."""
    import csv
    import io

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            if isinstance(v, dict):
                out.update(flat(v, f"{prefix}{k}."))
            elif isinstance(v, (list, tuple)):
                out[prefix + k] = " ".join(f"{x:.6g}" if isinstance(x, float) else str(x) for x in v)
            else:
                out[prefix + k] = v
        return out

    rows = [flat(r) for r in records]
    fields = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    w.writerows(rows)
    write_text(path, buf.getvalue())


def read_records(path) -> list[dict]:
    """The trial records of a ``results.json`` (``{"meta": ..., "records": [...]}``, or an older bare list)."""
    data = json.loads(Path(path).read_text())
    return data["records"] if isinstance(data, dict) else data


def parse_sweeps(items) -> list[tuple[str, list]]:
    """``["mppi.num_samples=128,512"]`` -> ``[("mppi.num_samples", [128, 512])]`` (YAML-parsed values)."""
    from .config import parse_yaml

    out = []
    for it in items or ():
        if "=" not in it:
            raise ConfigError(f"--set: expected KEY=V1,V2,..., got {it!r}")
        k, v = it.split("=", 1)
        out.append((k.strip(), [parse_yaml(x, f"--set {it!r}") for x in v.split(",")]))
    return out


def bench(tasks: list[Task], planners: list[str], trials: int, seed: int, out: str, sweeps=(), device="cpu",
          progress=True, goals: str = "task", sim_perturb=None, resume: bool = False) -> list[dict]:
    """Every task x planner x combination of swept values. Writes ``results.json`` (``meta``: commit,
    machine, versions, configs; ``records``: one per trial) and ``results.csv`` after every cell
    (atomically, so an interrupted bench keeps its finished cells). An ``out`` folder that holds an earlier
    bench's results is refused unless ``resume``, which keeps its finished cells and runs the rest (the
    same trials, seed, goals and perturbation only),
    ``summary.md``, ``latency.png`` (planner latency per control step, per swept value) and, per swept
    parameter, ``success_vs_<param>.png``. A planner name resolves per task's robot (as in
    :func:`~torchcontact.planners.factory.load_planner_config`). ``goals``, ``sim_perturb``: as in
    :func:`validate` (the same scenes for every planner)."""
    from .metadata import run_metadata
    from .planners.factory import check_closed_loop

    sweeps = parse_sweeps(sweeps)
    names = [k for k, _ in sweeps]
    combos = list(itertools.product(*[v for _, v in sweeps])) or [()]
    cells = [(task, pname, combo) for task in tasks for pname in planners for combo in combos]
    configs = {}
    for task, pname, combo in cells:  # every config checked before the first trial runs
        ov = [f"{k}={v}" for k, v in zip(names, combo)]
        cfg = load_planner_config(pname, ov, robot=task.robot.kind)
        check_closed_loop(cfg, "bench")
        configs[(task.name, pname, combo)] = cfg
    meta = run_metadata(tasks=tasks)
    meta["planners"] = {f"{pname} ({t.name})": resolved_config(t, configs[(t.name, pname, combos[0])])
                        for t in tasks for pname in planners}  # before the swept values
    meta["sweeps"] = {k: v for k, v in sweeps}
    from .sim.perturb import parse_perturb

    perturb = parse_perturb(sim_perturb)
    meta["sim_perturb"] = perturb
    meta["run"] = dict(trials=trials, seed=seed, goals=goals)
    outdir = writable_dir(out)
    records = _resumed(outdir / "results.json", meta, resume)
    finished = {_cell_key(r["task"], r["planner"], [r.get(k) for k in names]) for r in records}
    for i, (task, pname, combo) in enumerate(cells):
        cfg = configs[(task.name, pname, combo)]
        if _cell_key(task.name, cfg.name, list(combo)) in finished:
            if progress:
                print(f"[{i + 1}/{len(cells)}] {task.name} / {cfg.name}: finished earlier, kept", flush=True)
            continue
        if progress:
            what = ", ".join(f"{k}={v}" for k, v in zip(names, combo))
            print(f"[{i + 1}/{len(cells)}] {task.name} / {cfg.name}" + (f" ({what})" if what else ""), flush=True)
        recs, _, _ = validate(task, cfg, trials, seed, progress=progress, device=device, goals=goals,
                              sim_perturb=perturb)
        for r in recs:
            r.update({k: v for k, v in zip(names, combo)})
        records.extend(recs)
        write_json(outdir / "results.json", dict(meta=meta, records=records))  # partial results survive
        write_csv(outdir / "results.csv", records)
    keys = ("task", "planner") + tuple(names)
    rows = summarize(records, keys)
    write_text(outdir / "summary.md", f"# Benchmark\n\ncommit {meta['commit']}, {meta['machine']['cpu']} "
                                       f"({meta['machine']['cores']} cores), torch {meta['versions']['torch']}, "
                                       f"{meta['date']}\n\n{summary_markdown(rows, keys)}")
    from .viz import plot_latency

    plot_latency(rows, str(outdir / "latency.png"), keys=keys)
    for k in names:
        plot_sweeps(records, k, outdir)
    return records


def _cell_key(task: str, planner: str, values: list) -> str:
    return json.dumps([task, planner, values], sort_keys=True)


def _resumed(path: Path, meta: dict, resume: bool) -> list[dict]:
    """The finished records of an earlier bench at ``path`` to continue (``resume``), or [] for a fresh
    folder; refuses to mix runs: a used folder without ``resume``, or one of other trials or scenes."""
    if not path.is_file():
        return []
    if not resume:
        raise ConfigError(f"--out {path.parent}: holds the results of an earlier bench ({path.name}); pass "
                          f"--resume to run only its missing cells, or choose another --out")
    remove_partials(path.parent)  # what a killed run was writing when it stopped
    try:
        old = json.loads(path.read_text())
    except ValueError as e:
        raise ConfigError(f"{path}: cannot resume from it, not valid JSON ({e})") from None
    prev = old.get("meta", {}) if isinstance(old, dict) else {}
    for key in ("run", "sim_perturb", "sweeps"):
        if prev.get(key) != meta.get(key):
            raise ConfigError(f"--resume {path.parent}: the earlier bench ran with {key} = {prev.get(key)!r}, this "
                              f"one asks for {meta.get(key)!r}; resume with the same settings or choose another --out")
    return list(old["records"])


def plot_sweeps(records: list[dict], param: str, outdir) -> None:
    """``success_vs_<param>.png`` and, for tasks with obstacles, ``obstacle_clearance_vs_<param>.png`` (the
    worst trial's closest approach) from records that carry ``param``."""
    from .viz import plot_sweep

    rows = summarize(records, ("task", "planner", param))
    name = param.replace(".", "_")
    plot_sweep(rows, param, str(Path(outdir) / f"success_vs_{name}.png"))
    clear = [r for r in rows if "obstacle_clearance_min" in r]
    if clear:
        plot_sweep(clear, param, str(Path(outdir) / f"obstacle_clearance_vs_{name}.png"), metric="obstacle_clearance_min",
                   ylabel="worst trial's closest approach to an obstacle (mm)", scale=1e3, ylim=None)
