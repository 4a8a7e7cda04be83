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
