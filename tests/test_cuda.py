"""CUDA parity: the same seeds give the same plan on the GPU (counter-based noise). Skipped without CUDA."""
import pytest
import torch

from torchcontact import demo

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@cuda
def test_mppi_on_cuda_matches_cpu():
    _, cpu = demo.build(num_samples=256, device="cpu")
    _, gpu = demo.build(num_samples=256, device="cuda")
    gpu.model.sdf = cpu.model.sdf
    x = torch.tensor([[0.0, 0.0, 0.0, -0.12, 0.0], [0.0, 0.0, 0.3, -0.1, 0.05]])
    goal = torch.tensor([[0.25, 0.0, 0.0], [0.2, 0.1, 0.3]])
    a = cpu.command(x, {"goal": goal})
    b = gpu.command(x.cuda(), {"goal": goal.cuda()})
    assert b.action.device.type == "cuda"
    assert torch.allclose(a.plan, b.plan.cpu(), atol=1e-3)


@cuda
def test_mppi_update_on_cuda_does_not_synchronise_with_the_host():
    # the requirement: the sample-rollout-score-update step runs without a host sync
    _, gpu = demo.build(num_samples=256, device="cuda")
    x = torch.tensor([[0.0, 0.0, 0.0, -0.12, 0.0]], device="cuda")
    goal = torch.tensor([[0.25, 0.0, 0.0]], device="cuda")
    state, ctx = gpu._prepare(x, {"goal": goal})
    gpu.reset(1)
    from torchcontact.planners.noise import hash_constants

    args = (gpu._sigma_sched[0], gpu.seeds, torch.tensor(0, device="cuda"), hash_constants(gpu.device))
    gpu._update_fn(state, gpu.mean, ctx, *args)  # first call: cached constants move to the device
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        mean, w, cost = gpu._update_fn(state, gpu.mean, ctx, *args)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert mean.device.type == "cuda" and torch.isfinite(cost).any()
