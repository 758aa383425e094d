"""Neighbour search for point clouds in PyTorch: FPS, ball query, kNN, three-NN interpolation.

The torch twins of `reference/neighbours.py` (same names, signatures and semantics: docs/SPECIFICATION.md,
"Neighbours"). Batched `(B, N, 3)` or unbatched `(N, 3)`, CPU or CUDA, float32 or float64; indices
are int64 on the input's device.

Exactness. Every decision (inside the radius, rank, tie) is taken on squared distances computed as
`((q_x - p_x)^2 + (q_y - p_y)^2) + (q_z - p_z)^2`, one rounded operation at a time (no fused
multiply-add), the order NumPy sums the three squares in; in float64 they are the reference's own.
The fast matrix-product form `|p|^2 - 2 q.p` only prefilters: it is widened by a bound on its
rounding error (`_Prefilter`), so it never drops a point the exact rule would keep. The searches
run with `torch.autocast` off (`_exact`): a mixed-precision caller never changes the dtype they
compute in, which that bound is for.

Two searches return the same indices and distances. The chunked search (`ball_query_chunked`,
`knn_chunked`), the default and the one to read first: one matrix product per chunk of queries
(`# (B, m, N)`, about `_CHUNK_ELEMENTS` distances, so memory is bounded whatever `M` is),
prefiltered as above and compacted by `nonzero`, no `torch.topk`/`torch.argmax` over long rows
(scalar loops on CPU: see `_first_argmax` for FPS). On CPU, where computing every distance costs
more than skipping most of them, `ball_query` and `knn` take the Z-order block search of
`fast.neighbours_blocks` instead (`ball_query_blocks`, `knn_blocks`), which must equal it.
"""
from __future__ import annotations

import functools

import torch

from ._checks import as_batched, as_int, as_positive, same_batch
from .neighbours_blocks import ball_query_blocks, knn_blocks, left_align

_CHUNK_ELEMENTS = 1 << 19  # distances per chunk: 2 MiB in float32, fits in L2 with its scratch buffer
_FEAT_ELEMENTS = 1 << 18  # three-NN interpolation: gathered features per chunk (1 MiB in float32)
_FPS_GROUP = 256  # FPS argmax in two levels: groups of this many points


def _exact(fn):
    """Run ``fn`` with `torch.autocast` off (CPU and CUDA): its matrix-product prefilter is certified
    for the inputs' own dtype. (Today its products write into ``out=`` buffers, which autocast leaves
    alone; this keeps any product added later out of float16 too.)"""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not (torch.is_autocast_enabled("cpu") or torch.is_autocast_enabled("cuda")):
            return fn(*args, **kwargs)
        with torch.autocast("cpu", enabled=False), torch.autocast("cuda", enabled=False):
            return fn(*args, **kwargs)
    return wrapper


def _like(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    return x.to(device=ref.device, dtype=ref.dtype)


def _sq_dist(queries: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Exact squared distances `(..., C)` of `queries (..., 1, 3)` to `points (..., C, 3)`, NumPy's order."""
    diff = queries - points  # (..., C, 3)
    diff = diff * diff
    return (diff[..., 0] + diff[..., 1]) + diff[..., 2]


class _Prefilter:
    """Certified matrix-product bounds on squared distances, for one batch of clouds.

    With coordinates centred on each cloud's bounding-box centre, one batched matrix product
    gives `partial_ij = |p_j|^2 - 2 q_i . p_j = d2_ij - |q_i|^2` for a whole chunk of queries
    (a single pass, instead of the eight of the exact formula). Rounding moves it by at most
    `err = 16 eps (S^2 + extent^2)` from the exact `d2_ij - |q_i|^2` computed as `_sq_dist`
    does (`S` = largest centred point norm + largest centred query norm; the rounding of a
    4-term dot product, of the norms and of the centring are each below `4 eps S^2`). A
    prefilter widened by `err` therefore never drops a point the exact rule keeps; the
    survivors are then decided on exact distances, so the result is the exact one.
    """

    def __init__(self, points: torch.Tensor, queries: torch.Tensor, extent: float = 0.0):
        lo, hi = points.amin(dim=1, keepdim=True), points.amax(dim=1, keepdim=True)  # (B, 1, 3)
        centre = (lo + hi) / 2
        pc, self.qc = points - centre, queries - centre  # (B, N, 3), (B, M, 3)
        pn = (pc[..., 0] * pc[..., 0] + pc[..., 1] * pc[..., 1]) + pc[..., 2] * pc[..., 2]  # (B, N)
        self.aug = torch.cat([pc.transpose(1, 2), pn.unsqueeze(1)], dim=1)  # (B, 4, N)
        s = pn.amax(dim=1).sqrt() + torch.linalg.vector_norm(self.qc, dim=-1).amax(dim=1)  # (B,)
        eps = torch.finfo(points.dtype).eps
        self.err = (16 * eps * (s * s + extent * extent)).view(-1, 1, 1)  # (B, 1, 1)

    def partial(self, s: int, e: int, out: torch.Tensor) -> torch.Tensor:
        """`|p_j|^2 - 2 q_i . p_j` for queries `s:e`: `(B, e - s, N)`, written into `out`."""
        qc = self.qc[:, s:e]  # (B, m, 3)
        qa = torch.cat([-2 * qc, torch.ones_like(qc[..., :1])], dim=-1)  # (B, m, 4)
        return torch.bmm(qa, self.aug, out=out)

    def query_norm2(self, s: int, e: int) -> torch.Tensor:
        qc = self.qc[:, s:e]  # (B, m, 3)
        return ((qc[..., 0] * qc[..., 0] + qc[..., 1] * qc[..., 1]) + qc[..., 2] * qc[..., 2]).unsqueeze(-1)


def _chunks(b: int, m: int, n: int):
    """Query ranges `(start, stop)` so that each chunk holds about `_CHUNK_ELEMENTS` distances."""
    step = max(1, _CHUNK_ELEMENTS // max(1, b * n))
    return [(s, min(m, s + step)) for s in range(0, m, step)]


def _chunk_buffer(points: torch.Tensor, b: int, m: int, n: int) -> torch.Tensor:
    rows = min(max(1, _CHUNK_ELEMENTS // max(1, b * n)), m)
    return torch.empty(b, rows, n, dtype=points.dtype, device=points.device)  # (B, m, N)


def _candidates(points: torch.Tensor, queries: torch.Tensor, mask: torch.Tensor, b: int, m: int):
    """The True entries of `mask (B*m, N)` compacted per row, with their exact squared distances.

    `queries (B, m, 3)`. Returns `idx (R, C)` (clamped into range), `d2 (R, C)` (inf past a
    row's count) and the count per row `(R,)`.
    """
    n = points.shape[1]
    ci, count = left_align(mask, fill=n)  # (R, C), C >= 1
    ci.clamp_(max=n - 1)
    flat = ci + (torch.arange(b, device=ci.device) * n).repeat_interleave(m).unsqueeze(1)  # (R, C)
    d2 = _sq_dist(queries.reshape(b * m, 1, 3), points.reshape(b * n, 3)[flat])  # (R, C)
    d2.masked_fill_(torch.arange(ci.shape[1], device=ci.device) >= count.unsqueeze(1), float("inf"))
    return ci, d2, count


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


@_exact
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


@_exact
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
    if points.device.type == "cpu":
        out = ball_query_blocks(points, centers, _squared(radius, points), nsample)
    else:
        out = ball_query_chunked(points, centers, radius, nsample)
    return out[0] if unbatched and c_unbatched else out


def _squared(radius: float, points: torch.Tensor) -> torch.Tensor:
    """`radius**2` as a 0-d tensor of the points' dtype and device: the ball test is taken in that dtype."""
    return torch.tensor(radius * radius, dtype=points.dtype, device=points.device)


def _take_first(cand: torch.Tensor, inside: torch.Tensor, nsample: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Ball-query slots from candidates `cand (R, C)` (original indices, increasing) and `inside (R, C)`.

    The first `nsample` inside, padded with the first one found; returns `(R, nsample)` and the
    count inside per row (rows with none are the caller's: the nearest point).
    """
    pos, count = left_align(inside, fill=inside.shape[1], width=nsample)  # (R, S)
    idx = torch.gather(cand, 1, pos.clamp_(max=cand.shape[1] - 1))  # (R, S)
    slot = torch.arange(nsample, device=cand.device)
    return torch.where(slot < count.unsqueeze(1), idx, idx[:, :1]), count


def _nearest(points: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
    """Index of the nearest of `points (E, N, 3)` to each of `queries (E, 3)`: `(E, 1)`, exact, first minimum."""
    return _sq_dist(queries.unsqueeze(1), points).argmin(dim=-1, keepdim=True)  # argmin returns the first


def ball_query_chunked(points: torch.Tensor, centers: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    """`ball_query` on checked `(B, N, 3)` / `(B, M, 3)` tensors of one dtype and device: every
    distance by one matrix product per chunk of centres, then the exact rule. `(B, M, nsample)` int64.

    `_Prefilter`'s widened test keeps a superset of each ball (few points), whose exact
    distances decide (`_take_first`); an empty ball takes the nearest point (`_nearest`).
    """
    b, n, _ = points.shape
    m = centers.shape[1]
    r2 = _squared(radius, points)
    out = torch.empty(b, m, nsample, dtype=torch.int64, device=points.device)  # (B, M, S)
    pre = _Prefilter(points, centers, extent=radius)
    buf = _chunk_buffer(points, b, m, n)
    for s, e in _chunks(b, m, n):
        part = pre.partial(s, e, buf[:, :e - s])  # (B, m, N): d2 - |c|^2, approximately
        thr = r2 - pre.query_norm2(s, e) + pre.err  # (B, m, 1): widened by the rounding bound
        maybe = (part < thr).reshape(-1, n)  # (R, N), R = B*m: a superset of the ball
        ci, d2, _ = _candidates(points, centers[:, s:e], maybe, b, e - s)  # (R, C), increasing index
        idx, count = _take_first(ci, d2 < r2, nsample)  # (R, S): exact rule, first in index order
        empty = count == 0
        if bool(empty.any()):
            rows = torch.nonzero(empty).squeeze(1)
            idx[rows] = _nearest(points[rows // (e - s)], centers[:, s:e].reshape(-1, 3)[rows])
        out[:, s:e] = idx.view(b, e - s, nsample)
    return out


def knn(points, queries, k):
    """k nearest neighbours: `(B, N, 3)` points, `(B, M, 3)` queries -> `(dist, idx)`, each `(B, M, k)`.

    `dist` is Euclidean, ascending along the last axis; equal distances keep the lower index first.
    `1 <= k <= N`.

    The selection is `knn_chunked`'s, on CPU the Z-order block search `knn_blocks` (the same result).
    """
    points, unbatched = as_batched(points, "points")
    queries, q_unbatched = as_batched(queries, "queries")
    same_batch(points, queries, "points", "queries")
    b, n, _ = points.shape
    k = as_int(k, "k", low=1, high=n)
    queries = _like(queries, points)
    dist, idx = knn_unchecked(points, queries, k)
    if unbatched and q_unbatched:
        return dist[0], idx[0]
    return dist, idx


@_exact
def knn_unchecked(points: torch.Tensor, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`knn` without its checks, for callers that have made them: `(B, N, 3)` / `(B, M, 3)` tensors
    of one dtype and device, `1 <= k <= N`; returns the batched `(dist, idx)`.

    The selection carries no gradient; when a coordinate requires one, the distances of the
    selected neighbours are recomputed differentiably (gradient 0 at distance 0, not NaN).
    """
    with torch.no_grad():
        if points.device.type == "cpu":
            dist, idx = knn_blocks(points, queries, k)
        else:
            dist, idx = knn_chunked(points, queries, k)
    if torch.is_grad_enabled() and (points.requires_grad or queries.requires_grad):
        b, m, _ = idx.shape
        nb = torch.gather(points, 1, idx.reshape(b, m * k, 1).expand(b, m * k, 3)).view(b, m, k, 3)  # (B, M, k, 3)
        sq = _sq_dist(queries.unsqueeze(2), nb)  # (B, M, k)
        pos = sq > 0
        dist = torch.where(pos, torch.where(pos, sq, torch.ones_like(sq)).sqrt(), torch.zeros_like(sq))
    return dist, idx


@torch.no_grad()
def knn_chunked(points: torch.Tensor, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`knn`'s selection on checked `(B, N, 3)` / `(B, M, 3)` tensors: `(dist, idx)`, each `(B, M, k)`.

    Without `topk` over whole rows: per query, strided groups of `g` points give `G = N // g >= 4k`
    group minima of the matrix-product distances (`_Prefilter`, one vectorised `amin`); the k-th
    smallest of those, `t`, bounds the k-th nearest squared distance from above (k groups each hold
    a point within `t`). The candidates within `t` plus twice the rounding bound (about `1.2 k` of
    them) get exact distances, in index order, and a stable sort ranks them by distance with ties
    to the lower index: the exact answer.
    """
    b, n, _ = points.shape
    m = queries.shape[1]
    pre = _Prefilter(points, queries)
    g = max(1, n // (4 * k))  # group size; G = n // g >= 4k groups
    n_groups = n // g
    dist = torch.empty(b, m, k, dtype=points.dtype, device=points.device)  # (B, M, k)
    index = torch.empty(b, m, k, dtype=torch.int64, device=points.device)  # (B, M, k)
    buf = _chunk_buffer(points, b, m, n)
    for s, e in _chunks(b, m, n):
        part = pre.partial(s, e, buf[:, :e - s])  # (B, m, N): d2 - |q|^2, approximately
        if g > 1:
            gmin = part[..., :g * n_groups].reshape(b, e - s, g, n_groups).amin(dim=2)  # (B, m, G): strided groups
            t = torch.kthvalue(gmin, k, dim=-1, keepdim=True).values  # (B, m, 1)
            cand = (part <= t + 2 * pre.err).reshape(-1, n)  # (R, N): every point the exact rule could rank <= k
        else:
            cand = torch.ones(b * (e - s), n, dtype=torch.bool, device=points.device)
        ci, d2, _ = _candidates(points, queries[:, s:e], cand, b, e - s)  # (R, C), increasing index
        d2, order = torch.sort(d2, dim=-1, stable=True)  # ascending; ties keep index order
        dist[:, s:e] = d2[:, :k].sqrt().view(b, e - s, k)
        index[:, s:e] = torch.gather(ci, 1, order[:, :k]).view(b, e - s, k)
    return dist, index


@_exact
def interpolate_three_nn(known, known_feats, unknown, power=2.0):
    """Inverse-distance interpolation of `known_feats (B, N, C)` onto `unknown (B, M, 3)` -> `(B, M, C)`.

    Three nearest known points `j` of each unknown point, `w_j = 1 / max(d_j, 1e-10) ** power`
    (Euclidean `d_j`; power 2 is TF FlowNet3D's inverse squared distance), normalised to sum 1.
    Needs `N >= 3` known points. The sum `sum_j w_j f_j` is one `bmm` of `(1, 3) x (3, C)` per
    row; without a gradient it runs over chunks of rows whose gathered features (about
    `_FEAT_ELEMENTS`) stay in cache (the same per-row products as one `bmm` over all rows).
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
    d, idx = knn_unchecked(known, unknown, 3)  # (B, M, 3) each
    w = d.clamp_min(1e-10).pow(-power)  # (B, M, 3)
    w = w / w.sum(dim=-1, keepdim=True)
    b, m, _ = idx.shape
    n, c = feats.shape[1], feats.shape[2]
    flat = (idx + (torch.arange(b, device=idx.device) * n).view(b, 1, 1)).reshape(-1)  # (B*M*3,)
    w = w.to(feats.dtype).view(b * m, 1, 3)
    table = feats.reshape(b * n, c)
    if torch.is_grad_enabled() and (w.requires_grad or feats.requires_grad):
        nb = table.index_select(0, flat).view(b * m, 3, c)  # (B*M, 3, C): whole rows
        out = torch.bmm(w, nb).view(b, m, c)  # (B, M, C): sum_j w_j f_j
    else:  # the same products, in row chunks whose gathered features stay in cache
        out = torch.empty(b * m, 1, c, dtype=feats.dtype, device=feats.device)  # (B*M, 1, C)
        step = max(1, _FEAT_ELEMENTS // (3 * c))
        for s in range(0, b * m, step):
            e = min(b * m, s + step)
            torch.bmm(w[s:e], table.index_select(0, flat[3 * s:3 * e]).view(e - s, 3, c), out=out[s:e])
        out = out.view(b, m, c)
    return out[0] if unbatched and u_unbatched else out
