"""The code paths of `fast.neighbours` that small parity cases do not reach, checked against `reference`.

- FPS's two-level argmax (clouds of >= 1024 points, padded to a multiple of the group size);
- queries split over several chunks, the last one ragged (the chunk sizes are patched down);
- both searches of ball query and kNN (the chunked default, certified matrix-product prefilter;
  the CPU's Z-order block search, `fast.neighbours_blocks`), which must agree exactly with each
  other and with the reference;
- kNN candidate selection with heavy ties (an integer grid, `k` up to `N`);
- kNN distances differentiable when a coordinate requires a gradient, 0 (not NaN) at distance 0;
- the same results on CUDA, when there is one.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import fast
import fast.neighbours as fn
import fast.neighbours_blocks as fb
import reference


def cloud(seed: int, n: int, scale=(10.0, 10.0, 35.0)) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, 1.0, (n, 3)) * np.asarray(scale)


def test_fps_grouped_argmax_matches_reference():
    pts = np.stack([cloud(0, 1500), cloud(1, 1500)])  # 1500: padded to 1536 = 6 groups of 256
    got = fast.farthest_point_sample(torch.from_numpy(pts), 200).numpy()
    for b in range(2):
        np.testing.assert_array_equal(got[b], reference.farthest_point_sample(pts[b], 200))


def test_fps_duplicates_large_cloud_distinct_and_reference():
    pts = np.repeat(cloud(2, 40), 30, axis=0)  # 1200 points, 40 distinct positions
    got = fast.farthest_point_sample(pts, 1200).numpy()
    assert len(np.unique(got)) == 1200
    np.testing.assert_array_equal(got, reference.farthest_point_sample(pts, 1200))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_chunked_ball_query_and_knn_match_reference(monkeypatch, dtype):
    monkeypatch.setattr(fn, "_CHUNK_ELEMENTS", 3 * 2 * 300)  # 3 query rows per chunk; 50 = 16 * 3 + 2
    monkeypatch.setattr(fb, "_GROUP_ELEMENTS", 3 * 2 * 300)  # the block search in small groups too
    pts = np.stack([cloud(3, 300), cloud(4, 300)])
    qs = np.stack([cloud(5, 50), cloud(6, 50)])
    if dtype == torch.float32:  # compare where float32 rounding cannot move a point across
        pts, qs = pts.astype(np.float32).astype(np.float64), qs.astype(np.float32).astype(np.float64)
    p, q = torch.from_numpy(pts).to(dtype), torch.from_numpy(qs).to(dtype)
    for bq, (dist, idx) in ((fn.ball_query_chunked(p, q, 3.0, 8), fn.knn_chunked(p, q, 7)),
                            (fast.ball_query(p, q, 3.0, 8), fast.knn(p, q, 7))):  # the block search on CPU
        for b in range(2):
            np.testing.assert_array_equal(bq[b].numpy(), reference.ball_query(pts[b], qs[b], 3.0, 8))
            rd, ri = reference.knn(pts[b], qs[b], 7)
            np.testing.assert_array_equal(idx[b].numpy(), ri)
            np.testing.assert_allclose(dist[b].numpy(), rd, rtol=1e-6 if dtype == torch.float32 else 1e-14)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_block_search_equals_chunked_search(dtype):
    rng = np.random.default_rng(11)
    pts = torch.from_numpy(np.stack([cloud(12, 2000), cloud(13, 2000)])).to(dtype)
    centers = pts[:, rng.choice(2000, 300, replace=False)] + torch.from_numpy(rng.normal(0, 0.3, (2, 300, 3))).to(dtype)
    radius = 1.0
    blocks = fb.ball_query_blocks(pts, centers, torch.tensor(radius * radius, dtype=dtype), 16)
    chunked = fn.ball_query_chunked(pts, centers, radius, 16)
    assert torch.equal(blocks, chunked)
    assert len(torch.unique(blocks[:, :, 1:] != blocks[:, :, :1])) == 2  # some balls full, some padded
    if dtype == torch.float64:
        for b in range(2):
            np.testing.assert_array_equal(blocks[b].numpy(), reference.ball_query(pts[b].numpy(), centers[b].numpy(), radius, 16))
    for k in (1, 3, 16, 40):  # each block size and bound of `_knn_config`
        for queries in (centers, pts):  # other points, and the points themselves (their Morton order reused)
            (d_blocks, i_blocks), (d_chunked, i_chunked) = fb.knn_blocks(pts, queries, k), fn.knn_chunked(pts, queries, k)
            assert torch.equal(i_blocks, i_chunked) and torch.equal(d_blocks, d_chunked), k


@pytest.mark.parametrize("k", [1, 3, 10, 27, 64])
def test_knn_heavy_ties_lower_index_first(k):
    grid = np.random.default_rng(7).integers(0, 3, (64, 3)).astype(np.float64)  # many exact ties
    dist, idx = fast.knn(grid, grid[:20], k)
    rd, ri = reference.knn(grid, grid[:20], k)
    np.testing.assert_array_equal(idx.numpy(), ri)
    np.testing.assert_allclose(dist.numpy(), rd, rtol=1e-15)


def test_knn_distance_gradient():
    pts = torch.from_numpy(cloud(8, 40)).requires_grad_()
    dist, idx = fast.knn(pts, pts, 4)  # each point is its own nearest neighbour: distance 0
    dist.sum().backward()
    assert torch.isfinite(pts.grad).all()
    # d|q - p|/dq = (q - p)/|q - p| for the query and the opposite for the neighbour, summed
    x = pts.detach()
    diff = x.unsqueeze(1) - x[idx]  # (N, k, 3)
    norm = diff.norm(dim=-1, keepdim=True)
    unit = torch.where(norm > 0, diff / norm.clamp_min(1e-300), torch.zeros_like(diff))
    want = unit.sum(dim=1).index_add(0, idx.reshape(-1), -unit.reshape(-1, 3))
    torch.testing.assert_close(pts.grad, want)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    pts = torch.from_numpy(np.stack([cloud(9, 1200), cloud(10, 1200)]))
    q = pts[:, :100]
    for dtype in (torch.float64, torch.float32):
        cpu, gpu = pts.to(dtype), pts.to(dtype).cuda()
        assert torch.equal(fast.farthest_point_sample(cpu, 64), fast.farthest_point_sample(gpu, 64).cpu())
        assert torch.equal(fast.ball_query(cpu, q.to(dtype), 2.0, 16), fast.ball_query(gpu, q.to(dtype).cuda(), 2.0, 16).cpu())
        assert torch.equal(fast.knn(cpu, q.to(dtype), 16)[1], fast.knn(gpu, q.to(dtype).cuda(), 16)[1].cpu())
        n_cpu, n_gpu = fast.estimate_normals(cpu, 16), fast.estimate_normals(gpu, 16).cpu()
        assert (torch.abs((n_cpu * n_gpu).sum(-1)) > 0.999).float().mean() > 0.99
