"""One trial of a ``torchcontact bench`` evaluation (``--goals around`` by default), run alone (B = 1)
in MuJoCo, optionally traced.

    python benchmarks/closed_loop_trial.py configs/tasks/push_cube_with_cube.yaml crisp-mppi 3,17
        [--seeds 0,1] [--set crisp.with_obstacles.window_wait_factor=0 ...] [--trace trace.json]

Trial i gets the start of trial i of the 20-trial run (``perturbed_starts(task, 20, 0)[i]``; with
``--batch-seeds``, of the run with ``--seed`` each of ``--seeds``) and its goal
(``goals_around(task, 20)[i]``; ``--goals task``: the task's goal), so a miss of the batched evaluation
is re-run in a minute or two instead of the whole batch. The MPPI seeds are not the batch's (a trial
alone is seeded ``1000 * seed``) unless ``--batch-seeds`` gives trial i the batch's ``1000 * seed + i``.
With that and ``crisp.replan_queue: true`` (the pusher's crisp-mppi.yaml) a re-run is the batch's trial
step for step; with one re-plan at a time the batch's problems wait for one another's re-plans, and a
re-run is the same problem, not the same rollout.
``--trace`` writes, per control step, the state, the plan's contact now, whether the plan's clock runs
(engaged), the wait for the contact, the stall handover, the plans made and their status (crisp-mppi
and gcs-mppi).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from torchcontact.files import write_json
from torchcontact.planners.factory import load_planner_config, make_planner
from torchcontact.sim.goals import GOAL_MODES, make_goals
from torchcontact.sim.runner import perturbed_starts, run_closed_loop
from torchcontact.tasks import load_task


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("task")
    ap.add_argument("planner")
    ap.add_argument("trials", help="comma-separated trial numbers of the 20-trial run")
    ap.add_argument("--of", type=int, default=20, help="trials of the evaluation the trial numbers refer to")
    ap.add_argument("--goals", choices=GOAL_MODES, default="around",
                    help="the evaluation's goals: 'around' (bench --goals around) or 'task' (the task's own goal)")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--batch-seeds", action="store_true",
                    help="seed trial i's MPPI as the batch does (1000 * seed + i), not as a run of one")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="planner override")
    ap.add_argument("--trace", default=None,
                    help="JSON file for the per-step trace; with several trials or seeds, one file per run, "
                         "named PATH-STEM.TRIAL.SEED.json")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    task = load_task(a.task)
    goals = np.asarray(make_goals(task, a.of, a.goals))
    several = len(a.trials.split(",")) * len(a.seeds.split(",")) > 1
    print("| trial | seed | success | time to goal (s) | final error (cm, rad) | wall (s) |\n|---|---|---|---|---|---|")
    for i in (int(x) for x in a.trials.split(",")):
        for seed in (int(x) for x in a.seeds.split(",")):
            planner = make_planner(task, load_planner_config(a.planner, a.set))
            log = _traced(planner) if a.trace else None
            if a.batch_seeds:
                _seed_as_in_batch(planner, 1000 * seed + i)
            # a run of --seed S draws its starts from S: with --batch-seeds trial i is that run's trial i;
            # without, every seed re-runs the same problem (seed 0's start)
            start = perturbed_starts(task, a.of, seed if a.batch_seeds else 0)[i:i + 1]
            t = time.perf_counter()
            # the task's own scene with trial i's start: a scene built round that start would round the
            # poses differently, and the trial would drift from the batch's at the float32 round-off
            rec, _, _ = run_closed_loop(task, planner, a.planner, trials=1, seed=seed, goals=goals[i:i + 1],
                                        starts=start, progress=False)
            r = rec[0]
            ttg = "-" if r["time_to_goal"] is None else f"{r['time_to_goal']:.2f}"
            print(f"| {i} | {seed} | {r['success']} | {ttg} | {100 * r['final_position_error']:.1f}, "
                  f"{r['final_orientation_error']:.3f} | {time.perf_counter() - t:.0f} |", flush=True)
            if log is not None:
                write_json(_trace_path(a.trace, i, seed, several),
                           dict(trial=i, seed=seed, goal=goals[i].tolist(), log=log))


def _trace_path(path: str, trial: int, seed: int, several: bool) -> str:
    if not several:
        return path
    p = Path(path)
    return str(p.with_name(f"{p.stem}.{trial}.{seed}{p.suffix or '.json'}"))


def _seed_as_in_batch(planner, mppi_seed: int):
    reset = planner.reset

    def seeded(batch_size, seeds=None):
        return reset(batch_size, seeds=[mppi_seed] * batch_size)

    planner.reset = seeded


def _traced(planner) -> list:
    log, act = [], planner.act
    ref = getattr(planner, "reference", None)

    def traced(state, goal):
        u = act(state, goal)
        row = dict(state=state[0, :5].tolist(), action=u[0].tolist())
        if ref is not None:
            _, q, active = ref.follower.at((ref.follower.age.double() * planner.model.dt)[:, None])
            row.update(contact=q[0, 0].tolist(), active=float(active[0, 0]), engaged=bool(ref.follower.engaged[0]),
                       wait=float(ref.follower.wait[0]), plans=ref.source.plans, status=list(ref.source.last_status),
                       plan_end=ref.follower.obj[0, -1].tolist(), stalled=bool(getattr(planner, "stalled", torch.zeros(1))[0]))
        log.append(row)
        return u

    planner.act = traced
    return log


if __name__ == "__main__":
    main()
