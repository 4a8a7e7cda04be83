"""One MPPI iteration of the planar push rollout with the full cost: torchcontact (eager and
torch.compile'd) against pytorch_mppi (MPPI for B = 1, MPPI_Batched for B > 1) on the same
dynamics and the same cost.

    python benchmarks/mppi_throughput.py [--json out.json] [--repeats 7] [--no-compile] [--device cpu]

Identical work: pytorch_mppi calls ``PlanarPushing.step`` (the very sub-step our rollout runs) and
scores the trajectory with the same ``PushingObjective``: as its terminal cost for MPPI, and for
MPPI_Batched (which has only a running cost) at the last step from the states it was handed.
"""
from __future__ import annotations

import argparse
import itertools
import sys
import time

import torch
from tqdm import tqdm

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from common import machine, median_ms, push_problem, write_json  # noqa: E402

from torchcontact.planners import MPPI, MPPIConfig  # noqa: E402

GOAL = (0.3, 0.1, 0.5)
X0 = (0.0, 0.0, 0.0, -0.08, 0.01)


def ours(B, K, T, compiled, device, sample_chunk=None):
    model, objective = push_problem(device)
    cfg = MPPIConfig(num_samples=K, horizon=T, dt=model.dt, noise_sigma=0.1, u_min=-0.3, u_max=0.3,
                     compile=compiled, device=device, sample_chunk=sample_chunk)
    mppi = MPPI(model, objective, cfg)
    x = torch.tensor(X0, device=device).expand(B, 5).contiguous()
    goal = torch.tensor(GOAL, device=device).expand(B, 3)
    state, ctx = mppi._prepare(x, {"goal": goal})
    mppi.reset(B)
    it = lambda: mppi.iterate(state, ctx)  # noqa: E731
    cmd = lambda: mppi.command(x, {"goal": goal})  # noqa: E731
    return it, cmd


def peer(B, K, T, device):
    import pytorch_mppi

    model, objective = push_problem(device)
    x0 = torch.tensor(X0, device=device)
    goal = torch.tensor(GOAL, device=device)
    sigma = torch.eye(2, device=device) * 0.1**2
    umin, umax = torch.full((2,), -0.3, device=device), torch.full((2,), 0.3, device=device)

    def full_cost(states, actions, n):
        # states (n, K, T, 5) after each step; prepend x0 to get our (.., T+1, 5) trajectory
        s = torch.cat((x0.expand(n, K, 1, 5), states), dim=-2)
        ctx = {"goal": goal.expand(n, 1, 3), "u_prev": torch.zeros(n, 1, 2, device=device)}
        return sum(objective(s, actions, ctx).values())

    if B == 1:
        ctrl = pytorch_mppi.MPPI(model.step, lambda s, u: torch.zeros(s.shape[0], device=device), 5, sigma,
                                 num_samples=K, horizon=T, device=device, lambda_=1.0, u_min=umin, u_max=umax,
                                 terminal_state_cost=lambda s, a: full_cost(s, a, 1))
        state = x0
    else:
        buf_s = torch.empty(B * K, T, 5, device=device)
        buf_u = torch.empty(B * K, T, 2, device=device)

        def running(s, u, t):
            buf_s[:, t], buf_u[:, t] = s, u
            if t < T - 1:
                return torch.zeros(B * K, device=device)
            return full_cost(buf_s.view(B, K, T, 5), buf_u.view(B, K, T, 2), B).reshape(-1)

        ctrl = pytorch_mppi.MPPI_Batched(model.step, running, 5, sigma, num_envs=B, num_samples=K, horizon=T,
                                         device=device, lambda_=1.0, u_min=umin, u_max=umax,
                                         step_dependent_dynamics=True)
        ctrl._dynamics_fn = lambda s, u, t: model.step(s, u)
        state = x0.expand(B, 5)
    return lambda: ctrl.command(state)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", help="write records to this file")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--device", default="cpu")
    p.add_argument("--B", type=int, nargs="*", default=[1, 16])
    p.add_argument("--K", type=int, nargs="*", default=[256, 1024, 4096])
    p.add_argument("--T", type=int, nargs="*", default=[20, 30])
    p.add_argument("--compile-sizes", nargs="*", default=["1,1024,30", "16,1024,30", "1,4096,20"],
                   help="B,K,T triplets also timed compiled (inductor takes minutes per shape on 2 cores)")
    p.add_argument("--sample-chunk", type=int, default=None,
                   help="also time the compiled step with MPPIConfig(sample_chunk=N) where K > N")
    args = p.parse_args(argv)
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else None
    records = []

    warmup_s = {}

    def rec(backend, B, K, T, compiled, ms):
        r = dict(backend=backend, B=B, K=K, T=T, compiled=compiled, ms_per_iter=round(ms, 3),
                 sample_steps_per_s=round(B * K * T / ms * 1e3))
        if compiled:
            r["compile_s"] = round(warmup_s[(backend, B, K, T)], 1)
        records.append(r)

    sizes = list(itertools.product(args.B, args.K, args.T))
    with torch.no_grad():
        for B, K, T in tqdm(sizes, desc="sizes"):
            it, cmd = ours(B, K, T, False, args.device)
            fns = {("torchcontact", False): it, ("torchcontact-command", False): cmd,
                   ("pytorch_mppi", False): peer(B, K, T, args.device)}
            if not args.no_compile and f"{B},{K},{T}" in args.compile_sizes:
                fn = ours(B, K, T, True, args.device)[0]
                t0 = time.perf_counter()
                fn()
                warmup_s[("torchcontact", B, K, T)] = time.perf_counter() - t0
                fns[("torchcontact", True)] = fn
                if args.sample_chunk and K > args.sample_chunk:
                    fn = ours(B, K, T, True, args.device, args.sample_chunk)[0]
                    t0 = time.perf_counter()
                    fn()
                    name = f"torchcontact-chunk{args.sample_chunk}"
                    warmup_s[(name, B, K, T)] = time.perf_counter() - t0
                    fns[(name, True)] = fn
            for (name, compiled), ms in median_ms(fns, args.repeats, warmup=3, sync=sync).items():
                rec(name, B, K, T, compiled, ms)
    print(f"\nmachine: {machine()}, device {args.device}, median of {args.repeats}")
    print(f"{'B':>3} {'K':>5} {'T':>3} | {'ours eager':>11} {'ours compiled':>13} {'command':>9} {'pytorch_mppi':>12} | "
          f"{'speed-up eager':>14} {'compiled':>9}")
    for B, K, T in sizes:
        get = lambda b, c=False: next((r["ms_per_iter"] for r in records  # noqa: E731
                                       if (r["backend"], r["B"], r["K"], r["T"], r["compiled"]) == (b, B, K, T, c)), None)
        e, c, cm, pm = get("torchcontact"), get("torchcontact", True), get("torchcontact-command"), get("pytorch_mppi")
        fmt = lambda v: f"{v:.2f}" if v is not None else "-"  # noqa: E731
        print(f"{B:>3} {K:>5} {T:>3} | {fmt(e):>11} {fmt(c):>13} {fmt(cm):>9} {fmt(pm):>12} | "
              f"{pm / e:>13.2f}x {(pm / c if c else float('nan')):>8.2f}x")
        ch = args.sample_chunk and get(f"torchcontact-chunk{args.sample_chunk}", True)
        if ch:
            print(f"{'':>13} compiled in chunks of {args.sample_chunk}: {ch:.2f} ms, {pm / ch:.2f}x")
    if args.json:
        write_json(args.json, records)
    return records


if __name__ == "__main__":
    main()
