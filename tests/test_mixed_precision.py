"""`torch.autocast`: the neighbour searches stay exact inside it, and a training step runs under it.

On CPU (bfloat16 and float16 autocast), which is what runs here; `benchmarks/device.py` measures the
same on a GPU, where its throughput stage reports how far the mixed-precision flow is from float32's.
"""
from __future__ import annotations

import pytest
import torch

import fast
from fast.flownet3d import FlowNet3D, FlowNet3DConfig

DTYPES = (torch.bfloat16, torch.float16)


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_neighbour_searches_ignore_autocast(dtype, device):
    """A float16 matrix product would void the prefilter's rounding bound (the chunked search, CUDA's);
    under autocast the searches return float32's indices and distances, bit for bit."""
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(2, 500, 3, generator=g) * 10).to(device)
    q = (torch.rand(2, 60, 3, generator=g) * 10).to(device)
    feats = torch.rand(2, 500, 8, generator=g).to(device)
    want = (fast.farthest_point_sample(pts, 40), fast.ball_query(pts, q, 1.5, 16), *fast.knn(pts, q, 12),
            fast.interpolate_three_nn(pts, feats, q))
    with torch.autocast(device, dtype=dtype):
        got = (fast.farthest_point_sample(pts, 40), fast.ball_query(pts, q, 1.5, 16), *fast.knn(pts, q, 12),
               fast.interpolate_three_nn(pts, feats, q))
    for a, b in zip(got, want):
        assert a.dtype == b.dtype and torch.equal(a, b)


@pytest.mark.parametrize("dtype", DTYPES)
def test_a_training_step_runs_under_autocast(dtype):
    """The small network's forward and backward under CPU autocast: every parameter gets a finite
    gradient of its own dtype (the custom autograd functions take mixed blocks)."""
    torch.manual_seed(0)
    model = FlowNet3D(FlowNet3DConfig.small()).train()
    g = torch.Generator().manual_seed(1)
    pc1 = torch.rand(2, 256, 3, generator=g) * 4
    pc2 = pc1 + 0.1
    colours = torch.rand(2, 256, 3, generator=g)
    with torch.autocast("cpu", dtype=dtype):
        flow = model(pc1, pc2, colours, colours)
    assert flow.shape == (2, 256, 3) and flow.dtype == dtype
    flow.float().square().mean().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.dtype == p.dtype, name
        assert bool(torch.isfinite(p.grad).all()), name
