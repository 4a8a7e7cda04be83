"""The three things a user does after planning: an open-loop plan, closed-loop validation in
MuJoCo, and benchmarks over tasks x planners x parameter values. Results are written atomically."""
from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path


from .config import ConfigError
from .files import append_jsonl, read_jsonl, remove_partials, writable_dir, write_json, write_text
from .planners.factory import PlannerConfig, check_memory, load_planner_config, make_planner, resolved_config
from .tasks import Task


def validate(task: Task, cfg: PlannerConfig, trials: int = 20, seed: int = 0, render: bool = False,
             progress: bool = True, device: str = "cpu", goals: str = "task", planner=None, sim_perturb=None,
             trial_ids=None):
    """Closed loop in MuJoCo: ``(records, history, frames)``; see ``sim.runner.run_closed_loop``.
    ``goals``: "task" (the task's goal in every trial) or "around" (``sim.goals.goals_around``: the
    goal turned about the start, a different direction per trial). ``planner``: one made by
    ``make_planner(task, cfg, device)`` (to read its plans afterwards), else a new one. ``sim_perturb``:
    ``"friction=0.3,..."`` or its parsed dict (:mod:`~torchcontact.sim.perturb`). ``trial_ids``: a part of
    the ``trials`` trials to run (their records equal the whole run's)."""
    from .sim.goals import make_goals
    from .sim.runner import run_closed_loop

    if trials < 1:
        raise ConfigError(f"trials must be >= 1, got {trials}")
    per_trial = None if goals == "task" else make_goals(task, trials, goals)  # checked by run_closed_loop
    check_memory(task, cfg, trials if trial_ids is None else max(1, len(trial_ids)), device)  # ids checked later
    planner = make_planner(task, cfg, device) if planner is None else planner
    from .sim.perturb import parse_perturb

    spec = parse_perturb(sim_perturb)
    return run_closed_loop(task, planner, cfg.name, trials=trials, seed=seed, render=render, progress=progress,
                           device=device, goals=per_trial, sim_perturb=spec, trial_ids=trial_ids)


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


@dataclasses.dataclass(frozen=True)
class Chunk:
    """Some trials of one bench cell (task x planner x swept values): the unit that runs in one batch,
    here or on a Ray worker, and is stored as soon as it finishes."""

    cell: int  # the cell's index in the bench
    task: Task
    cfg: PlannerConfig
    values: tuple  # ((swept field, value), ...)
    trials: int  # trials in the whole cell
    trial_ids: tuple  # the cell's trials run in this chunk
    seed: int
    goals: str
    sim_perturb: dict
    device: str
    progress: bool = False


def run_chunk(chunk: Chunk) -> list[dict]:
    """The records of ``chunk``'s trials, each the record it has in the whole cell (:func:`validate`)."""
    recs, _, _ = validate(chunk.task, chunk.cfg, chunk.trials, chunk.seed, progress=chunk.progress,
                          device=chunk.device, goals=chunk.goals, sim_perturb=chunk.sim_perturb,
                          trial_ids=list(chunk.trial_ids))
    for r in recs:
        r.update(dict(chunk.values))
    return recs


class BenchFailed(RuntimeError):
    """Some chunks raised; the others' records are stored. ``failures``: ``[(what, traceback)]``."""

    def __init__(self, failures: list[tuple[str, str]], out):
        self.failures = failures
        names = "; ".join(w for w, _ in failures)
        super().__init__(f"{len(failures)} part(s) of the bench failed ({names}); the rest is in {out}. "
                         f"Fix the cause and rerun with --resume to run only what is missing")


def bench(tasks: list[Task], planners: list[str], trials: int, seed: int, out: str, sweeps=(), device="cpu",
          progress=True, goals: str = "task", sim_perturb=None, resume: bool = False, chunk: int | None = None,
          ray=None) -> list[dict]:
    """Every task x planner x combination of swept values, ``trials`` trials each, in chunks of ``chunk``
    trials (default: a cell in one batch). ``ray``: a :class:`~torchcontact.dispatch.RayOptions` to run the
    chunks as Ray tasks (the same code and seeds, so the same records), else they run here in order.

    Each finished chunk's records are appended at once to ``records.jsonl`` in ``out`` (one line per
    trial, fsynced), the store that ``results.json`` (``meta``: commit, machine, versions, configs;
    ``records``), ``results.csv``, ``summary.md``, ``latency.png`` and, per swept parameter,
    ``success_vs_<param>.png`` are made from, atomically. An ``out`` folder of an earlier bench is refused
    unless ``resume``, which runs only the trials missing from its store (same trials, seed, goals,
    perturbation and sweeps only). A chunk that raises does not stop the others: they finish, then
    :class:`BenchFailed` lists what failed. A planner name resolves per task's robot (as in
    :func:`~torchcontact.planners.factory.load_planner_config`). ``goals``, ``sim_perturb``: as in
    :func:`validate` (the same scenes for every planner)."""
    from .dispatch import connect, run_local, run_ray
    from .metadata import run_metadata
    from .planners.factory import check_closed_loop
    from .sim.perturb import parse_perturb
    from .sim.runner import chunks as split

    if chunk is not None and chunk < 1:
        raise ConfigError(f"--chunk: expected trials per chunk >= 1, got {chunk}")
    sweeps = parse_sweeps(sweeps)
    names = [k for k, _ in sweeps]
    combos = list(itertools.product(*[v for _, v in sweeps])) or [()]
    cells = [(task, pname, combo) for task in tasks for pname in planners for combo in combos]
    configs = {}
    for task, pname, combo in cells:  # every config checked before the first trial runs
        ov = [f"{k}={v}" for k, v in zip(names, combo)]
        cfg = load_planner_config(pname, ov, robot=task.robot.kind)
        check_closed_loop(cfg, "bench")
        check_memory(task, cfg, min(chunk or trials, trials), device)
        configs[(task.name, pname, combo)] = cfg
    meta = run_metadata(tasks=tasks)
    meta["planners"] = {f"{pname} ({t.name})": resolved_config(t, configs[(t.name, pname, combos[0])])
                        for t in tasks for pname in planners}  # before the swept values
    meta["sweeps"] = {k: v for k, v in sweeps}
    perturb = parse_perturb(sim_perturb)
    meta["sim_perturb"] = perturb
    meta["run"] = dict(trials=trials, seed=seed, goals=goals)
    if ray is not None:
        connect(ray)  # an unreachable cluster refused before the folder is taken
    outdir = writable_dir(out)
    store = outdir / STORE
    records = _resumed(outdir, meta, resume)
    order = {_cell_key(t.name, configs[(t.name, p, c)].name, list(c)): i for i, (t, p, c) in enumerate(cells)}

    def save():
        records.sort(key=lambda r: (order.get(_cell_key(r["task"], r["planner"], [r.get(k) for k in names]), -1),
                                    r["trial"]))
        write_json(outdir / "results.json", dict(meta=meta, records=records))
        write_csv(outdir / "results.csv", records)

    save()  # the folder is taken, with its settings, before the first trial runs
    finished = {(_cell_key(r["task"], r["planner"], [r.get(k) for k in names]), r["trial"]) for r in records}
    jobs = []
    for i, (task, pname, combo) in enumerate(cells):
        cfg = configs[(task.name, pname, combo)]
        key = _cell_key(task.name, cfg.name, list(combo))
        missing = [t for t in range(trials) if (key, t) not in finished]
        if not missing and progress:
            print(f"[{i + 1}/{len(cells)}] {task.name} / {cfg.name}: finished earlier, kept", flush=True)
        for part in split(len(missing), chunk or trials) if missing else []:
            jobs.append(Chunk(i, task, cfg, tuple(zip(names, combo)), trials, tuple(missing[j] for j in part),
                              seed, goals, perturb, device, progress=progress and ray is None))
    describe = lambda c: (f"{c.task.name} / {c.cfg.name}" + "".join(f", {k}={v}" for k, v in c.values)  # noqa: E731
                          + (f" (trials {_ranges(c.trial_ids)})" if len(c.trial_ids) < trials else ""))
    if ray is None:
        def local():
            for n, c in enumerate(jobs):
                if progress:
                    print(f"[{n + 1}/{len(jobs)}] {describe(c)}", flush=True)
                yield from run_local(run_chunk, [c])
        outcomes = local()
    else:
        outcomes = run_ray(run_chunk, jobs, ray)
    bar = _ray_bar(jobs, progress and ray is not None)
    failures = []
    for o in outcomes:
        bar.update(len(o.job.trial_ids))
        if o.error is not None:
            failures.append((describe(o.job), o.error))
            (bar.write if ray is not None else print)(f"failed: {describe(o.job)}\n{o.error}")
            continue
        try:
            append_jsonl(store, o.result)  # on disk before anything else happens
            records.extend(o.result)
            save()
        except OSError as e:
            raise ConfigError(f"--out {outdir}: cannot store the records of {describe(o.job)} ({e.strerror or e}); "
                              f"the {len(records)} trials stored before are kept in {store}: make room or fix "
                              f"the folder, then rerun with --resume") from None
    bar.close()
    keys = ("task", "planner") + tuple(names)
    rows = summarize(records, keys)
    write_text(outdir / "summary.md", f"# Benchmark\n\ncommit {meta['commit']}, {meta['machine']['cpu']} "
                                       f"({meta['machine']['cores']} cores), torch {meta['versions']['torch']}, "
                                       f"{meta['date']}\n\n{summary_markdown(rows, keys)}")
    from .viz import plot_latency

    if rows:
        plot_latency(rows, str(outdir / "latency.png"), keys=keys)
        for k in names:
            plot_sweeps(records, k, outdir)
    if failures:
        raise BenchFailed(failures, outdir)
    return records


STORE = "records.jsonl"  # the bench's results store: one JSON line per finished trial


def _ray_bar(jobs: list[Chunk], show: bool):
    """The driver's progress bar over the trials of all chunks (a no-op bar unless ``show``)."""
    from tqdm import tqdm

    return tqdm(total=sum(len(c.trial_ids) for c in jobs), desc="bench", unit="trial", disable=not show)


def _ranges(ids) -> str:
    """``(0, 1, 2, 5)`` -> ``"0-2, 5"``."""
    out, ids = [], sorted(ids)
    start = prev = ids[0]
    for i in ids[1:] + [None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        out.append(str(start) if start == prev else f"{start}-{prev}")
        start = prev = i
    return ", ".join(out)


def _cell_key(task: str, planner: str, values: list) -> str:
    return json.dumps([task, planner, values], sort_keys=True)


def _resumed(outdir: Path, meta: dict, resume: bool) -> list[dict]:
    """The finished records of an earlier bench in ``outdir`` to continue (``resume``), or [] for a fresh
    folder; refuses to mix runs: a used folder without ``resume``, or one of other trials or scenes."""
    path, store = outdir / "results.json", outdir / STORE
    if not path.is_file() and not store.is_file():
        return []
    if not resume:
        raise ConfigError(f"--out {outdir}: holds the results of an earlier bench ({path.name}); pass "
                          f"--resume to run only its missing trials, or choose another --out")
    remove_partials(outdir)  # what a killed run was writing when it stopped
    if not path.is_file():
        raise ConfigError(f"--resume {outdir}: {STORE} is there but not results.json, which holds the bench's "
                          f"settings; cannot check that they match, choose another --out")
    try:
        old = json.loads(path.read_text())
    except ValueError as e:
        raise ConfigError(f"{path}: cannot resume from it, not valid JSON ({e})") from None
    prev = old.get("meta", {}) if isinstance(old, dict) else {}
    for key in ("run", "sim_perturb", "sweeps"):
        if prev.get(key) != meta.get(key):
            raise ConfigError(f"--resume {outdir}: the earlier bench ran with {key} = {prev.get(key)!r}, this "
                              f"one asks for {meta.get(key)!r}; resume with the same settings or choose another --out")
    if not store.is_file():  # a bench from before the store: its results.json holds what it finished
        append_jsonl(store, old["records"] if isinstance(old, dict) else old)
    return read_jsonl(store, repair=True)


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
