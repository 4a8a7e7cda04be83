"""Backward against forward time, and agreement with central differences, for rollouts and MPPI.

    python benchmarks/gradients.py --json benchmarks/results/gradients/gradients.json

Rollouts: the push box (B x K x T = 8 x 64 x 30), float64, gradient of the final poses' sum to the
controls and the parameters (rho, pusher friction). MPPI: ``command(differentiable=True)`` for B = 4,
K = 64, T = 20, gradient of the plan's sum to the goal, x0 and rho, the noise held fixed. CRISP: one
plan of crisp-mppi's problem (30 knots) on the push box, the Tee and the circle (SDF-normal model),
``solve(differentiable=True)``: forward is the plain solve; backward is what differentiability adds,
the Newton polish and KKT factorisation at the solve plus the adjoint at ``backward()`` (each also
recorded), for a random functional of the whole plan to the goal, x0 and rho; the finite differences
re-solve the KKT conditions at the perturbed values. Each record: ``what``, ``forward_ms``,
``backward_ms`` (medians of ``--repeat``), ``fd_rel_error`` (largest relative difference of a few
gradient entries to central differences, step 1e-6).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

D64 = torch.float64


def _timed(fn, repeat: int):
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        ts.append(1e3 * (time.perf_counter() - t))
    return statistics.median(ts), out


def _fd_rel_error(f, x, grad, entries=4, eps=1e-6):
    """Largest |autograd - central difference| / max(|central difference|, 1e-8) over a few entries."""
    flat = x.detach().flatten()
    idx = torch.linspace(0, flat.numel() - 1, min(entries, flat.numel())).long().tolist()
    worst = 0.0
    for i in idx:
        d = torch.zeros_like(flat)
        d[i] = eps
        num = (float(f((flat + d).reshape(x.shape))) - float(f((flat - d).reshape(x.shape)))) / (2 * eps)
        worst = max(worst, abs(float(grad.flatten()[i]) - num) / max(abs(num), 1e-8))
    return worst


def main(argv=None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from torchcontact import MPPI, MPPIConfig, PushingObjective
    from torchcontact.files import write_json
    from torchcontact.metadata import run_metadata
    from torchcontact.tasks import load_task

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", default="benchmarks/results/gradients/gradients.json")
    a = ap.parse_args(argv)
    task = load_task(Path(__file__).resolve().parents[1] / "configs" / "tasks" / "push_box.yaml")
    base = task.planar_model()
    records = []
    # --- rollouts ---------------------------------------------------------------------------------
    g = torch.Generator().manual_seed(0)
    B, K, T = 8, 64, 30
    x0 = torch.tensor(task.start_state(), dtype=D64).expand(B, K, 5).clone()
    x0[..., 3] = -0.062
    u = (torch.rand(B, K, T, 2, generator=g, dtype=D64) * torch.tensor([0.3, 0.2], dtype=D64)
         - torch.tensor([0.0, 0.1], dtype=D64))
    for name in ("controls", "rho", "pusher_friction"):
        def loss(v, name=name):
            if name == "controls":
                return base.rollout(x0, v)[..., -1, :3].sum()
            m = base.with_params(**{name: v})
            return m.rollout(x0, u)[..., -1, :3].sum()

        v0 = u.clone() if name == "controls" else torch.tensor(base.params[name], dtype=D64)
        v = v0.clone().requires_grad_(True)
        fwd, out = _timed(lambda: loss(v), a.repeat)
        bwd, _ = _timed(lambda: torch.autograd.grad(loss(v), v), a.repeat)
        bwd -= fwd  # the timed call includes its own forward
        (grad,) = torch.autograd.grad(loss(v), v)
        with torch.no_grad():
            err = _fd_rel_error(loss, v0, grad)
        records.append(dict(what=f"rollout push_box {B}x{K}x{T}, d final poses / d {name}", forward_ms=fwd,
                            backward_ms=max(bwd, 0.0), fd_rel_error=err))
        print(records[-1], flush=True)
    # --- MPPI -------------------------------------------------------------------------------------
    cfg = MPPIConfig(num_samples=64, horizon=20, noise_sigma=0.1, u_min=-0.3, u_max=0.3, spline="linear", num_knots=5,
                     iterations=2, temperature=0.5, dtype="float64")
    mppi = MPPI(base, PushingObjective(base), cfg)
    Bm = 4
    xs = torch.tensor(task.start_state(), dtype=D64).expand(Bm, 5).clone()
    xs[:, 3] = -0.07
    goal = torch.tensor(task.goal, dtype=D64).expand(Bm, 3).clone()
    for name in ("goal", "x0", "rho"):
        def plan_sum(v, name=name):
            mppi.model = base.with_params(rho=v) if name == "rho" else base
            mppi.reset(Bm, seeds=list(range(Bm)))
            res = mppi.command(v if name == "x0" else xs, {"goal": v if name == "goal" else goal}, differentiable=True)
            return res.plan.sum()

        v0 = {"goal": goal, "x0": xs, "rho": torch.tensor(base.rho, dtype=D64)}[name].clone()
        v = v0.clone().requires_grad_(True)
        fwd, _ = _timed(lambda: plan_sum(v), a.repeat)
        tot, _ = _timed(lambda: torch.autograd.grad(plan_sum(v), v), a.repeat)
        (grad,) = torch.autograd.grad(plan_sum(v), v)
        err = _fd_rel_error(plan_sum, v0, grad)
        records.append(dict(what=f"mppi push_box B={Bm} K=64 T=20, d plan / d {name}", forward_ms=fwd,
                            backward_ms=max(tot - fwd, 0.0), fd_rel_error=err))
        print(records[-1], flush=True)
    mppi.model = base
    records += _crisp_records(a.repeat)
    print("\n| what | forward ms | backward ms | largest relative difference to central differences |\n|---|---|---|---|")
    for r in records:
        print(f"| {r['what']} | {r['forward_ms']:.1f} | {r['backward_ms']:.1f} | {r['fd_rel_error']:.1e} |")
    write_json(a.json, dict(meta=run_metadata(), records=records))
    print(f"-> {a.json}")
    return 0


def _crisp_records(repeat: int) -> list[dict]:
    from torchcontact.planners.crisp import CRISP, CRISPConfig
    from torchcontact.planners.crisp.sensitivity import polish
    from torchcontact.planners.crisp_mppi import CRISPPlanConfig, object_nlp
    from torchcontact.tasks import load_task

    root = Path(__file__).resolve().parents[1] / "configs" / "tasks"
    out = []
    for name, goal in (("push_box", (0.2, 0.05, 0.5)), ("push_tee", (0.1, 0.1, -0.3)), ("push_circle", (0.2, 0.05, 0.0))):
        pc = CRISPPlanConfig()
        nlp = object_nlp(load_task(root / f"{name}.yaml"), pc)
        solver = CRISP(nlp, pc.horizon, CRISPConfig())
        theta = {"goal": torch.tensor([goal], dtype=D64), "x0": torch.zeros(1, 3, dtype=D64),
                 "rho": torch.tensor([nlp.ls.rho], dtype=D64)}
        z0 = nlp.initial_guess(theta["goal"], pc.horizon)
        params = {"goal": theta["goal"], "rho": theta["rho"]}
        solver.solve(theta["x0"], params, z0=z0)  # probes the sparsity once
        fwd, res = _timed(lambda: solver.solve(theta["x0"], params, z0=z0), repeat)
        if res.status != ["converged"]:
            print(f"crisp {name}: {res.status}, skipped", flush=True)
            continue
        tol = solver.cfg.tolerance
        pol, _ = _timed(lambda: polish(nlp, pc.horizon, res.z, theta["x0"], params, 10 * tol, tol), repeat)
        g = torch.Generator().manual_seed(0)
        ws = torch.randn(pc.horizon + 1, 3, generator=g, dtype=D64)
        wc = torch.randn(pc.horizon, nlp.nu, generator=g, dtype=D64)
        leaves = {k: v.clone().requires_grad_(True) for k, v in theta.items()}
        diff = solver.solve(leaves["x0"], {"goal": leaves["goal"], "rho": leaves["rho"]}, z0=z0, differentiable=True)

        def loss(states, controls):
            return (states[0] * ws).sum() + (controls[0] * wc).sum()

        adj, grads = _timed(lambda: torch.autograd.grad(loss(diff.states, diff.controls), list(leaves.values()),
                                                        retain_graph=True), repeat)
        z_star = diff.z.detach()

        def resolved(v, key):
            t = {**theta, key: v}
            z, _ = polish(nlp, pc.horizon, z_star, t["x0"], {"goal": t["goal"], "rho": t["rho"]}, 10 * tol, tol)
            return loss(*nlp.unpack(z, t["x0"]))

        err = max(_fd_rel_error(lambda v, k=k: resolved(v, k), theta[k], gr) for k, gr in zip(leaves, grads))
        out.append(dict(what=f"crisp {name} N={pc.horizon}, d plan / d goal, x0, rho", forward_ms=fwd,
                        backward_ms=pol + adj, polish_ms=pol, adjoint_ms=adj, fd_rel_error=err,
                        kkt_residual=diff.kkt_residual[0], iterations=res.iterations[0]))
        print(out[-1], flush=True)
    return out


if __name__ == "__main__":
    sys.exit(main())
