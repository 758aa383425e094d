"""Neighbour search for point clouds in PyTorch: FPS, ball query, kNN, three-NN interpolation.

The torch twins of `reference/neighbours.py` (same names, signatures and semantics: SPEC.md,
"Neighbours"). Batched `(B, N, 3)` or unbatched `(N, 3)`, CPU or CUDA, float32 or float64; indices
are int64 on the input's device.

Exactness. Every squared distance is computed as `((q_x - p_x)^2 + (q_y - p_y)^2) + (q_z - p_z)^2`,
one rounded operation at a time (no `|q|^2 + |p|^2 - 2 q.p` expansion, no fused multiply-add), which
is the order NumPy sums the three squares in. In float64 the comparisons (radius, ranks, ties) are
therefore the reference's own, not approximations of them.

Memory. Distances are never held for the whole problem: queries are processed in chunks of about
`_CHUNK_ELEMENTS` distances (`# (B, m, N)` per chunk), so memory is bounded whatever `M` is.

Speed on CPU comes from avoiding `torch.topk`/`torch.argmax` over long rows (both are scalar loops
on CPU, ten times slower than the vectorised `amin`/`amax`); see `_first_argmax` and `knn`.
"""
from __future__ import annotations

import torch

from ._checks import as_batched, as_int, as_positive, same_batch

_CHUNK_ELEMENTS = 1 << 19  # distances per chunk: 2 MiB in float32, fits in L2 with its scratch buffer
_FPS_GROUP = 256  # FPS argmax in two levels: groups of this many points


def _like(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    return x.to(device=ref.device, dtype=ref.dtype)


def _planes(points: torch.Tensor) -> torch.Tensor:
    """`(B, N, 3)` -> `(B, 3, N)` contiguous coordinate planes."""
    return points.transpose(1, 2).contiguous()  # (B, 3, N)


def _sq_dist(queries: torch.Tensor, planes: torch.Tensor, out: torch.Tensor, tmp: torch.Tensor) -> torch.Tensor:
    """Exact squared distances `(B, m, N)` of `queries (B, m, 3)` to the points `planes (B, 3, N)`.

    Written into `out`, with `tmp` as scratch (both `(B, m, N)`); summed as NumPy does.
    """
    torch.sub(queries[..., 0:1], planes[:, 0:1, :], out=out)  # (B, m, N): dx
    out.mul_(out)
    for c in (1, 2):
        torch.sub(queries[..., c:c + 1], planes[:, c:c + 1, :], out=tmp)  # (B, m, N): dy, dz
        tmp.mul_(tmp)
        out.add_(tmp)
    return out


def _chunks(b: int, m: int, n: int):
    """Query ranges `(start, stop)` so that each chunk holds about `_CHUNK_ELEMENTS` distances."""
    step = max(1, _CHUNK_ELEMENTS // max(1, b * n))
    return [(s, min(m, s + step)) for s in range(0, m, step)]


def _buffers(points: torch.Tensor, b: int, m: int, n: int):
    step = max(1, _CHUNK_ELEMENTS // max(1, b * n))
    rows = min(step, m)
    return (torch.empty(b, rows, n, dtype=points.dtype, device=points.device),
            torch.empty(b, rows, n, dtype=points.dtype, device=points.device))


def _first_true(mask: torch.Tensor, count: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the first `count` True entries of each row of `mask (R, N)`, in increasing order.

    Returns `idx (R, count)` int64 (`N` where a row has fewer) and the number of Trues per row `(R,)`;
    `count=None` takes the largest number of Trues of any row. The running count `cs` is
    non-decreasing along a row, so the j-th True is the first position with `cs >= j`: a binary
    search per slot instead of a scan or a sort.
    """
    cs = torch.cumsum(mask, dim=-1, dtype=torch.int32)  # (R, N)
    if count is None:
        count = int(cs[:, -1].max())
    want = torch.arange(1, count + 1, dtype=torch.int32, device=mask.device)  # (count,)
    idx = torch.searchsorted(cs, want.expand(mask.shape[0], count).contiguous())  # (R, count)
    return idx, cs[:, -1]


def _first_argmax(values: torch.Tensor, group: int) -> torch.Tensor:
    """`values.argmax(-1)` of `values (B, G * group)` (the first maximum), via vectorised `amax`.

    The first group whose maximum equals the row maximum holds the first maximal entry, so
    an `amax` over groups, an argmax over `G` group maxima and one over `group` entries suffice.
    """
    b = values.shape[0]
    grouped = values.view(b, -1, group)  # (B, G, group)
    gmax = grouped.amax(dim=-1)  # (B, G)
    g = gmax.argmax(dim=-1, keepdim=True)  # (B, 1): first group holding the maximum
    inner = torch.gather(grouped, 1, g.unsqueeze(-1).expand(b, 1, group)).squeeze(1)  # (B, group)
    return g.squeeze(1) * group + inner.argmax(dim=-1)  # (B,)


@torch.no_grad()
def farthest_point_sample(points, npoint):
    """Farthest point sampling: `(B, N, 3)` -> `(B, npoint)` int64 (or `(N, 3)` -> `(npoint,)`).

    Starts at index 0 (FlowNet3D's CUDA kernel); each next index maximises the squared distance to
    the chosen set, ties to the lower index (`torch.argmax` documents that it returns the first
    maximal index; `_first_argmax` keeps that). Chosen points get distance -1, so the indices are
    distinct even when the cloud has duplicate points. `1 <= npoint <= N`.
    """
    points, unbatched = as_batched(points, "points")
    b, n, _ = points.shape
    npoint = as_int(npoint, "npoint", low=1, high=n)
    group = _FPS_GROUP if n >= 4 * _FPS_GROUP else n
    n_pad = -(-n // group) * group
    dev, dt = points.device, points.dtype
    planes = torch.zeros(b, 3, n_pad, dtype=dt, device=dev)  # (B, 3, Np)
    planes[:, :, :n] = points.transpose(1, 2)
    flat = points.reshape(b * n, 3)  # (B*N, 3)
    offset = torch.arange(b, device=dev) * n  # (B,)
    dist = torch.full((b, n_pad), float("inf"), dtype=dt, device=dev)  # (B, Np): to the chosen set
    dist[:, n:] = -float("inf")  # padding is never chosen
    sq = torch.empty(b, 3, n_pad, dtype=dt, device=dev)  # (B, 3, Np): squared coordinate differences
    d = torch.empty(b, n_pad, dtype=dt, device=dev)  # (B, Np)
    idx = torch.zeros(b, dtype=torch.int64, device=dev)  # (B,)
    chosen = [idx]
    for _ in range(npoint - 1):
        c = flat.index_select(0, idx + offset).unsqueeze(-1)  # (B, 3, 1): the newest centre
        torch.sub(planes, c, out=sq)
        sq.mul_(sq)
        torch.add(sq[:, 0], sq[:, 1], out=d)  # (dx^2 + dy^2) + dz^2, NumPy's order
        d.add_(sq[:, 2])
        torch.minimum(dist, d, out=dist)
        dist.scatter_(1, idx.unsqueeze(1), -1.0)  # exclude the chosen point itself
        idx = _first_argmax(dist, group)
        chosen.append(idx)
    out = torch.stack(chosen, dim=1)  # (B, S)
    return out[0] if unbatched else out


@torch.no_grad()
def ball_query(points, centers, radius, nsample):
    """Ball query: `(B, N, 3)` points, `(B, M, 3)` centres -> `(B, M, nsample)` int64.

    A point is in the ball iff its squared distance is `< radius**2` (strict, as FlowNet3D's CUDA
    kernel). The first `nsample` such indices in increasing index order are taken; with fewer,
    the remaining slots repeat the first one found; with none, every slot is the index of the
    nearest point (the lowest index on ties).
    """
    points, unbatched = as_batched(points, "points")
    centers, c_unbatched = as_batched(centers, "centers")
    same_batch(points, centers, "points", "centers")
    radius = as_positive(radius, "radius")
    nsample = as_int(nsample, "nsample", low=1)
    centers = _like(centers, points)
    b, n, _ = points.shape
    m = centers.shape[1]
    planes = _planes(points)  # (B, 3, N)
    r2 = radius * radius
    out = torch.empty(b, m, nsample, dtype=torch.int64, device=points.device)  # (B, M, S)
    buf, tmp = _buffers(points, b, m, n)
    slot = torch.arange(nsample, device=points.device)  # (S,)
    for s, e in _chunks(b, m, n):
        d2 = _sq_dist(centers[:, s:e], planes, buf[:, :e - s], tmp[:, :e - s])  # (B, m, N)
        flat = d2.reshape(-1, n)  # (R, N), R = B*m
        idx, count = _first_true(flat < r2, nsample)  # (R, S), (R,)
        first = idx[:, :1]  # (R, 1)
        idx = torch.where(slot < count.unsqueeze(1), idx, first)  # pad with the first found
        empty = count == 0
        if bool(empty.any()):
            idx[empty] = flat[empty].argmin(dim=-1, keepdim=True)  # first minimum: the nearest
        out[:, s:e] = idx.view(b, e - s, nsample)
    return out[0] if unbatched and c_unbatched else out


def knn(points, queries, k):
    """k nearest neighbours: `(B, N, 3)` points, `(B, M, 3)` queries -> `(dist, idx)`, each `(B, M, k)`.

    `dist` is Euclidean, ascending along the last axis; equal distances keep the lower index first.
    `1 <= k <= N`.

    Selection without `topk`: per query, strided groups of `g` points give `G = N // g >= 4k` group
    minima (one vectorised `amin`); the k-th smallest of those, `t`, bounds the k-th nearest
    squared distance from above (k groups each hold a point within `t`). The candidates
    `d2 <= t` (about `1.2 k` of them) are gathered in index order and sorted stably, which
    ranks by distance with ties to the lower index, exactly.
    """
    points, unbatched = as_batched(points, "points")
    queries, q_unbatched = as_batched(queries, "queries")
    same_batch(points, queries, "points", "queries")
    b, n, _ = points.shape
    k = as_int(k, "k", low=1, high=n)
    queries = _like(queries, points)
    dist, idx = _knn(points, queries, k)
    if unbatched and q_unbatched:
        return dist[0], idx[0]
    return dist, idx


def _knn(points: torch.Tensor, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`knn` on validated `(B, N, 3)` / `(B, M, 3)` tensors of one dtype and device.

    The selection carries no gradient; when a coordinate requires one, the distances of the
    selected neighbours are recomputed differentiably (gradient 0 at distance 0, not NaN).
    """
    with torch.no_grad():
        dist, idx = _knn_select(points, queries, k)
    if torch.is_grad_enabled() and (points.requires_grad or queries.requires_grad):
        b, m, _ = idx.shape
        nb = torch.gather(points, 1, idx.reshape(b, m * k, 1).expand(b, m * k, 3)).view(b, m, k, 3)  # (B, M, k, 3)
        diff = queries.unsqueeze(2) - nb  # (B, M, k, 3)
        sq = (diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]) + diff[..., 2] * diff[..., 2]  # (B, M, k)
        pos = sq > 0
        dist = torch.where(pos, torch.where(pos, sq, torch.ones_like(sq)).sqrt(), torch.zeros_like(sq))
    return dist, idx


def _knn_select(points: torch.Tensor, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    b, n, _ = points.shape
    m = queries.shape[1]
    planes = _planes(points)  # (B, 3, N)
    g = max(1, n // (4 * k))  # group size; G = n // g >= 4k groups
    n_groups = n // g
    dist = torch.empty(b, m, k, dtype=points.dtype, device=points.device)  # (B, M, k)
    index = torch.empty(b, m, k, dtype=torch.int64, device=points.device)  # (B, M, k)
    buf, tmp = _buffers(points, b, m, n)
    for s, e in _chunks(b, m, n):
        d2 = _sq_dist(queries[:, s:e], planes, buf[:, :e - s], tmp[:, :e - s]).reshape(-1, n)  # (R, N)
        if g > 1:
            gmin = d2[:, :g * n_groups].view(-1, g, n_groups).amin(dim=1)  # (R, G): strided groups
            t = torch.kthvalue(gmin, k, dim=-1, keepdim=True).values  # (R, 1): >= k-th nearest
            cand = d2 <= t  # (R, N): at least k per row, every tie of the k-th included
        else:
            cand = torch.ones_like(d2, dtype=torch.bool)
        ci, count = _first_true(cand)  # (R, C): candidate indices, increasing
        n_cand = ci.shape[1]
        ci = ci.clamp_(max=n - 1)
        cd = torch.gather(d2, 1, ci)  # (R, C)
        cd.masked_fill_(torch.arange(n_cand, device=d2.device) >= count.unsqueeze(1), float("inf"))
        cd, order = torch.sort(cd, dim=-1, stable=True)  # ascending; ties keep index order
        dist[:, s:e] = cd[:, :k].sqrt().view(b, e - s, k)
        index[:, s:e] = torch.gather(ci, 1, order[:, :k]).view(b, e - s, k)
    return dist, index


def interpolate_three_nn(known, known_feats, unknown, power=2.0):
    """Inverse-distance interpolation of `known_feats (B, N, C)` onto `unknown (B, M, 3)` -> `(B, M, C)`.

    Three nearest known points `j` of each unknown point, `w_j = 1 / max(d_j, 1e-10) ** power`
    (Euclidean `d_j`; power 2 is TF FlowNet3D's inverse squared distance), normalised to sum 1.
    Needs `N >= 3` known points.
    """
    known, unbatched = as_batched(known, "known")
    known_feats, _ = as_batched(known_feats, "known_feats", dim=None)
    unknown, u_unbatched = as_batched(unknown, "unknown")
    if known.shape[1] < 3:
        raise ValueError(f"known must have at least 3 points for three-NN interpolation, got {known.shape[1]}")
    if known_feats.shape[:2] != known.shape[:2]:
        raise ValueError(f"known_feats has shape {tuple(known_feats.shape)} but known has {tuple(known.shape)}; "
                         "they must agree in batch size and point count")
    same_batch(known, unknown, "known", "unknown")
    power = as_positive(power, "power")
    unknown = _like(unknown, known)
    feats = known_feats.to(device=known.device)
    d, idx = _knn(known, unknown, 3)  # (B, M, 3) each
    w = d.clamp_min(1e-10).pow(-power)  # (B, M, 3)
    w = w / w.sum(dim=-1, keepdim=True)
    b, m, _ = idx.shape
    c = feats.shape[-1]
    nb = torch.gather(feats, 1, idx.reshape(b, m * 3, 1).expand(b, m * 3, c)).view(b, m, 3, c)  # (B, M, 3, C)
    out = (w.to(feats.dtype).unsqueeze(-1) * nb).sum(dim=2)  # (B, M, C)
    return out[0] if unbatched and u_unbatched else out
