"""Neighbour search for point clouds in PyTorch: FPS, ball query, kNN, three-NN interpolation.

The torch twins of `reference/neighbours.py` (same names, signatures and semantics: SPEC.md,
"Neighbours"). Batched `(B, N, 3)` or unbatched `(N, 3)`, CPU or CUDA, float32 or float64; indices
are int64 on the input's device.

Exactness. Every decision (inside the radius, rank, tie) is taken on squared distances computed as
`((q_x - p_x)^2 + (q_y - p_y)^2) + (q_z - p_z)^2`, one rounded operation at a time (no fused
multiply-add), the order NumPy sums the three squares in; in float64 they are the reference's own.
The fast matrix-product form `|p|^2 - 2 q.p` only prefilters: it is widened by a bound on its
rounding error (`_Prefilter`), so it never drops a point the exact rule would keep.

CPU search (ball query, kNN, and so three-NN, normals and the point-to-plane loss): points in
Z-order blocks of 8-16 with exact bounding boxes, queries in Z-order chunks; a block is skipped for
a chunk, then for a query, when the floating-point gap between their boxes exceeds the bound (`r^2`
for the ball query; for kNN an upper bound on the k-th distance: for k <= 32 the k-th smallest
exact distance to the `2k` points around the query in Z-order, `_seed_bound`; for larger k the
`ceil(k / 8)`-th smallest far-corner bound over the full blocks of 8, `_box_bounds`).
Rounding is monotone, so a computed gap never exceeds a computed distance nor a computed far
bound falls below one: nothing needed is skipped, and the survivors are decided on exact distances
(`_block_search`). Selection is one `topk` per query row (ball query: the smallest indices inside;
kNN in float32: one int64 key per candidate, `d2`'s bits above the index, `_Blocks.keys`). Work is
grouped into about `_CHUNK_ELEMENTS` distances, so memory is bounded whatever `M` is (plus one bool
per chunk and block).

Accelerators: one matrix product per chunk of queries (`# (B, m, N)`, about `_CHUNK_ELEMENTS`
distances), prefiltered as above and compacted by `nonzero`. No `torch.topk`/`torch.argmax` over
long rows (scalar loops on CPU): see `_first_argmax` for FPS.
"""
from __future__ import annotations

import sys

import torch

from ._checks import as_batched, as_int, as_positive, same_batch

_CHUNK_ELEMENTS = 1 << 19  # distances per chunk: 2 MiB in float32, fits in L2 with its scratch buffer
_FEAT_ELEMENTS = 1 << 18  # three-NN interpolation: gathered features per chunk (1 MiB in float32)
_FPS_GROUP = 256  # FPS argmax in two levels: groups of this many points
_BALL_BLOCK, _BALL_CHUNK = 16, 32  # CPU ball query: points per Z-order block, centres per chunk
_KNN_BLOCK, _KNN_CHUNK = 16, 32  # CPU kNN: the same, k >= 16 (measured on FT3D-like clouds, benchmarks/ops.py)
_SEED_WINDOW = 2  # kNN bound: exact distances to this many times k Morton neighbours per query
_KNN_SMALL_BLOCK = 8  # CPU kNN with k < 16 (and k > _KNN_FAR_K): smaller blocks, tighter candidate sets
_KNN_FAR_K = 32  # CPU kNN with larger k: blocks and chunks of 8, bounded by full blocks' far corners (_knn_config)
_HIGH = 1 if sys.byteorder == "little" else 0  # the high 32-bit word of an int64, as int32 views see it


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


def _first_true(mask: torch.Tensor, count: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Column indices of the first `count` True entries of each row of `mask (R, N)`, increasing.

    Returns `idx (R, count)` int64 (`N` where a row has fewer) and the number of Trues per row
    `(R,)`; `count=None` takes the largest number of Trues of any row. `nonzero` lists the Trues
    row by row in increasing column order, so an entry's slot is its rank within its row.
    """
    r, n = mask.shape
    rows, cols = mask.nonzero(as_tuple=True)  # (T,), (T,): row-major order
    per_row = torch.bincount(rows, minlength=r)  # (R,)
    if count is None:
        count = int(per_row.max()) if r else 0
    slot = torch.arange(rows.numel(), device=mask.device) - (torch.cumsum(per_row, 0) - per_row)[rows]  # (T,)
    keep = slot < count
    idx = torch.full((r, count), n, dtype=torch.int64, device=mask.device)  # (R, count)
    idx[rows[keep], slot[keep]] = cols[keep]
    return idx, per_row


def _candidates(points: torch.Tensor, queries: torch.Tensor, mask: torch.Tensor, b: int, m: int):
    """The True entries of `mask (B*m, N)` compacted per row, with their exact squared distances.

    `queries (B, m, 3)`. Returns `idx (R, C)` (clamped into range), `d2 (R, C)` (inf past a
    row's count) and the count per row `(R,)`.
    """
    n = points.shape[1]
    ci, count = _first_true(mask)  # (R, C)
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
    r2 = torch.tensor(radius * radius, dtype=points.dtype, device=points.device)  # compared as the points' dtype
    out = torch.empty(b, centers.shape[1], nsample, dtype=torch.int64, device=points.device)  # (B, M, S)
    if points.device.type == "cpu":
        _ball_query_slabs(points, centers, radius, r2, out)
    else:
        _ball_query_dense(points, centers, radius, r2, out)
    return out[0] if unbatched and c_unbatched else out


def _take_first(cand: torch.Tensor, inside: torch.Tensor, nsample: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Ball-query slots from candidates `cand (R, C)` (original indices, increasing) and `inside (R, C)`.

    The first `nsample` inside, padded with the first one found; returns `(R, nsample)` and the
    count inside per row (rows with none are the caller's: the nearest point).
    """
    pos, count = _first_true(inside, nsample)  # (R, S)
    if cand.shape[1] == 0:
        return pos, count
    idx = torch.gather(cand, 1, pos.clamp_(max=cand.shape[1] - 1))  # (R, S)
    slot = torch.arange(nsample, device=cand.device)
    return torch.where(slot < count.unsqueeze(1), idx, idx[:, :1]), count


def _nearest(points: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
    """Index of the nearest of `points (E, N, 3)` to each of `queries (E, 3)`: `(E, 1)`, exact, first minimum."""
    return _sq_dist(queries.unsqueeze(1), points).argmin(dim=-1, keepdim=True)  # argmin returns the first


_SPREAD = ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
           (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249))  # 21-bit Morton spreading, 64-bit masks


def _morton_codes(x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Z-order codes `(B, M)` int64 of `x (B, M, 3)`: 21 bits per axis over the box `[lo, hi] (B, 1, 3)`.

    Computed in float64 and clamped, so points outside the box (queries) get the nearest code.
    Codes only order the work; no decision depends on them.
    """
    span = (hi - lo).double().clamp_min(torch.finfo(torch.float64).tiny)
    v = ((x.double() - lo.double()) * ((2 ** 21 - 1) / span)).clamp_(0, 2 ** 21 - 1).long()  # (B, M, 3)
    for shift, mask in _SPREAD:
        v = (v | (v << shift)) & mask  # spread each coordinate's bits three apart
    return (v[..., 0] << 2) | (v[..., 1] << 1) | v[..., 2]


def _box_bounds(alo: torch.Tensor, ahi: torch.Tensor, blo: torch.Tensor, bhi: torch.Tensor,
                far: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Bounds on every computed squared distance between the boxes `[alo, ahi]` and `[blo, bhi]`.

    Boxes are given axis by axis (`(3, ...)`, broadcast); a point is its own box. Returns the
    lower bound `gap (...)` and, with `far`, the upper bound `far (...)` (else None). Per axis,
    with `d1 = blo - ahi`, `d2 = alo - bhi`: the gap `max(d1, d2, 0)` is at most `|a - b|` for
    any members `a`, `b`, and the far `-min(d1, d2) = max(ahi - blo, bhi - alo)` at least. Rounding is
    monotone (`fl(x) <= fl(y)` when `x <= y`) and symmetric (`fl(-x) = -fl(x)`), so for members
    `fl(a - b)` lies between the computed `-fl(bhi - alo)` and `fl(ahi - blo)`: squared and summed
    in NumPy's order, the computed bounds hold for the computed `_sq_dist` of any pair exactly,
    with no margin.
    """
    gap = top = None
    for a in range(3):
        d1, d2 = blo[a] - ahi[a], alo[a] - bhi[a]
        if far:
            f = torch.minimum(d1, d2).square_()
            top = f if top is None else top.add_(f)
        g = torch.maximum(d1, d2, out=d1).clamp_min_(0).square_()
        gap = g if gap is None else gap.add_(g)
    return gap, top


def _kth_smallest(x: torch.Tensor, kk: int) -> torch.Tensor:
    """The `kk`-th smallest value along the last axis of `x (..., W)` (inf where `W < kk`)."""
    if x.shape[-1] < kk:
        return torch.full(x.shape[:-1], float("inf"), dtype=x.dtype, device=x.device)
    return x.amin(dim=-1) if kk == 1 else torch.kthvalue(x, kk, dim=-1).values


def _compact(mask: torch.Tensor, values: torch.Tensor, fill: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`values (R, W)` where `mask (R, W)` is True, left-aligned per row: `(R, max count)` (`fill` past a
    row's count, width at least 1) and the count per row `(R,)`."""
    r = mask.shape[0]
    rows, cols = mask.nonzero(as_tuple=True)  # row-major: each row's entries in column order
    per_row = torch.bincount(rows, minlength=r)  # (R,)
    width = max(1, int(per_row.max())) if rows.numel() else 1
    slot = torch.arange(rows.numel(), device=mask.device) - (torch.cumsum(per_row, 0) - per_row)[rows]
    out = torch.full((r, width), fill, dtype=values.dtype, device=mask.device)  # (R, width)
    out[rows, slot] = values[rows, cols]
    return out, per_row


class _Blocks:
    """The points of a batch of clouds in Z-order blocks of `size`, each with its bounding box.

    Blocks are consecutive points in Morton order (an adaptive partition: `size` points each,
    whatever the density). `planes (3, B*NB + 1, size)` holds their coordinates axis by axis and
    `idx (B*NB + 1, size)` their original indices; padding slots of a cloud's last block, and the
    trailing dummy block `dummy` that pads block lists, are `inf` points with index `N`
    (infinite squared distance, so never selected). `lo`, `hi (B, NB, 3)` are the exact boxes of
    the real points; `flo`, `fhi (3, B*NB + 1)` the same flattened axis by axis with an `inf` box
    for the dummy; `partial (B*NB + 1,)` is `inf` for the blocks with fewer than `size` real
    points (a cloud's last, and the dummy), 0 for the others (added to far bounds, which count
    on `size` points per block).
    """

    def __init__(self, points: torch.Tensor, size: int):
        b, n, _ = points.shape
        dev, dt = points.device, points.dtype
        self.box = points.amin(dim=1, keepdim=True), points.amax(dim=1, keepdim=True)  # (B, 1, 3) each
        self.code, self.perm = torch.sort(_morton_codes(points, *self.box), dim=1)  # (B, N) each: Morton order
        self.points, perm = points, self.perm  # kept so that queries == points reuse the order
        nb = -(-n // size)
        pad = nb * size - n
        full = torch.cat([perm, perm[:, -1:].expand(b, pad)], dim=1)  # (B, NB*size): pad repeats the last
        xs = torch.gather(points, 1, full.unsqueeze(-1).expand(b, nb * size, 3)).view(b, nb, size, 3)
        self.sorted = xs.view(b, nb * size, 3)[:, :n]  # (B, N, 3): Morton order
        self.splanes = self.sorted.permute(2, 0, 1).reshape(3, b * n)  # (3, B*N): the same, axis by axis
        self.lo, self.hi = xs.amin(dim=2), xs.amax(dim=2)  # (B, NB, 3): padding repeats a real point
        planes = xs.permute(3, 0, 1, 2).contiguous()  # (3, B, NB, size)
        idx = full.view(b, nb, size).clone()  # (B, NB, size)
        if pad:
            planes[:, :, -1, size - pad:] = float("inf")
            idx[:, -1, size - pad:] = n
        inf = torch.full((3, 1, size), float("inf"), dtype=dt, device=dev)
        self.planes = torch.cat([planes.view(3, b * nb, size), inf], dim=1)  # (3, B*NB + 1, size)
        self.idx = torch.cat([idx.view(b * nb, size), torch.full((1, size), n, dtype=torch.int64, device=dev)])
        self.flo = torch.cat([self.lo.reshape(-1, 3).T, inf[:, 0, :1]], dim=1)  # (3, B*NB + 1): axis by axis
        self.fhi = torch.cat([self.hi.reshape(-1, 3).T, inf[:, 0, :1]], dim=1)
        self.partial = torch.zeros(b * nb + 1, dtype=dt, device=dev)  # (B*NB + 1,): inf for blocks not full
        self.partial[-1] = float("inf")
        if pad:
            self.partial[nb - 1:b * nb:nb] = float("inf")  # each cloud's last block
        self.b, self.n, self.nb, self.size, self.dummy = b, n, nb, size, b * nb

    def sq_dist(self, q: torch.Tensor, blocks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact squared distances `(R, W*size)` of `q (R, 3)` to the points of `blocks (R, W)`, and their indices."""
        r, w = blocks.shape
        p = torch.index_select(self.planes, 1, blocks.reshape(-1)).view(3, r, w * self.size)  # (3, R, C)
        d2 = _planar_sq_dist(q, p)
        return d2, torch.index_select(self.idx, 0, blocks.reshape(-1)).view(r, w * self.size)

    def keys(self, q: torch.Tensor, blocks: torch.Tensor) -> torch.Tensor:
        """`sq_dist` (float32) packed as int64 keys `(R, W*size)`: the bits of `d2` above the index.

        The indices are gathered as int64 (high word 0) and `d2` is written straight into the
        high 32-bit words, so ordering the keys orders by (d2, index): the bits of a float
        `d2 >= 0` (or `inf`) are monotone as a non-negative int32, and indices are below 2^31.
        """
        r, w = blocks.shape
        p = torch.index_select(self.planes, 1, blocks.reshape(-1)).view(3, r, w * self.size)  # (3, R, C)
        key = torch.index_select(self.idx, 0, blocks.reshape(-1)).view(r, w * self.size)  # (R, C) int64
        _planar_sq_dist(q, p, _high_words(key).view(torch.float32))
        return key


def _high_words(key: torch.Tensor) -> torch.Tensor:
    """The high 32-bit words of the int64 tensor `key (R, C)`, as an int32 view `(R, C)` (writes go through)."""
    return key.view(torch.int32).view(*key.shape, 2)[..., _HIGH]


def _planar_sq_dist(q: torch.Tensor, p: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Exact squared distances `(R, C)` of `q (R, 3)` to `p (3, R, C)` (coordinates axis by axis), NumPy's order.

    Written into `out (R, C)` when given (any strides), else into a new tensor.
    """
    d2 = (q[:, 0:1] - p[0]).square_()  # (R, C): ((dx^2 + dy^2) + dz^2)
    d2.add_((q[:, 1:2] - p[1]).square_())
    dz2 = (q[:, 2:3] - p[2]).square_()
    return d2.add_(dz2) if out is None else torch.add(d2, dz2, out=out)


def _seed_bound(blocks: _Blocks, qs: torch.Tensor, qcode: torch.Tensor, k: int) -> torch.Tensor:
    """Upper bounds `(B, M)` on each query's k-th smallest computed squared distance.

    `qs (B, M, 3)` are queries, `qcode (B, M)` their Morton codes. Each query gets exact
    distances to the `w = min(N, _SEED_WINDOW * k)` points around its own place in the points'
    Morton order (a window of `w` distinct real points), computed exactly as `_Blocks.sq_dist`
    computes them (same values, same rounding); the k-th smallest of those, `t`, has `k` points
    within it, so the k-th smallest computed distance over all points is `<= t`. Morton order
    keeps most of a point's near neighbours close in rank, so `t` is usually within a small
    factor of the true k-th squared distance (FT3D-like clouds, k = 3-64: median 1.2-1.7 x,
    mean 2.9-4.2 x; a query next to a Morton split plane gets a looser bound, never a wrong one).
    """
    b, m, _ = qs.shape
    n = blocks.n
    w = min(n, _SEED_WINDOW * k)
    pos = torch.searchsorted(blocks.code, qcode.contiguous())  # (B, M): rank among the points
    first = (pos - w // 2).clamp_(0, n - w) + (torch.arange(b, device=qs.device) * n).unsqueeze(1)
    first, flat = first.view(-1), qs.reshape(b * m, 3)
    out = torch.empty(b * m, dtype=qs.dtype, device=qs.device)  # (B*M,)
    win = torch.arange(w, device=qs.device)
    step = max(1, _CHUNK_ELEMENTS // w)
    for r0 in range(0, b * m, step):
        r1 = min(b * m, r0 + step)
        at = (first[r0:r1, None] + win).view(-1)  # (R*w,)
        p = torch.index_select(blocks.splanes, 1, at).view(3, r1 - r0, w)  # (3, R, w)
        d2 = _planar_sq_dist(flat[r0:r1], p)  # (R, w)
        out[r0:r1] = torch.kthvalue(d2, k, dim=-1).values if k < w else d2.amax(dim=-1)
    return out.view(b, m)


def _block_search(blocks: _Blocks, queries: torch.Tensor, q: int, k: int | None = None, r2: torch.Tensor | None = None,
                  seed: bool = True, far: bool = False):
    """CPU candidate search: yields `(rows (R,), qr (R, 3), lists (R, W))` covering every query.

    `rows` are flat query ids `b * M + m` (a query may come twice, with equal results), `qr` those
    queries and `lists` the blocks of `blocks` whose points are their candidates (`blocks.dummy`
    past a row's count; `blocks.sq_dist` / `blocks.keys` give the exact distances). The
    candidates of a query hold every point that can matter:

    - ball query (`r2`): every point with computed `d2 < r2`;
    - kNN (`k`): every point with computed `d2 <= tau_q`, `tau_q` an upper bound on the query's
      k-th smallest computed distance, hence the k nearest with all their ties. `tau_q` is the
      smaller of the bounds asked for: `seed`, the Morton-window bound (`_seed_bound`); `far`,
      the `kk`-th smallest far bound (`_box_bounds`) over full blocks (`kk = ceil(k / size)`:
      `kk` blocks of `size` real points each, all within it, hold at least k points). For a
      chunk the far bound is taken from the chunk's box to every block, for a query from the
      query to the chunk's blocks (which hold the chunk's `kk` blocks: a gap is at most the far).

    Points are in Z-order blocks (`_Blocks`), queries in Z-order chunks of `q` (when the queries
    are the points themselves, the points' Morton order is reused). A block is skipped for a
    whole chunk when the gap between the chunk's box and the block's box exceeds the chunk's
    largest bound, then per query when the gap to the query exceeds its own (`_box_bounds`: the
    gap bounds every computed distance from below, so no needed point is skipped). Chunks are taken
    by increasing candidate count and queries by increasing width, in groups of about
    `_CHUNK_ELEMENTS` distances, so padding stays small and memory bounded.
    """
    b, m, _ = queries.shape
    dev, size = queries.device, blocks.size
    if queries is blocks.points:
        qcode, qperm = blocks.code, blocks.perm  # (B, M): already sorted
    else:
        qcode, qperm = torch.sort(_morton_codes(queries, *blocks.box), dim=1)  # (B, M)
    nj = -(-m // q)
    qpad = nj * q - m
    qperm = torch.cat([qperm, qperm[:, -1:].expand(b, qpad)], dim=1)  # (B, J*Q): pad repeats the last
    qcode = torch.cat([qcode, qcode[:, -1:].expand(b, qpad)], dim=1)
    qs = torch.gather(queries, 1, qperm.unsqueeze(-1).expand(b, nj * q, 3))  # (B, J*Q, 3)
    chunks = qs.view(b, nj, q, 3)
    far = far and k is not None
    kk = -(-k // size) if far else 0  # full blocks that hold k points
    if k is not None:
        tau = _seed_bound(blocks, qs, qcode, k) if seed else qs.new_full((b, nj * q), float("inf"))  # (B, J*Q)
        keep = torch.le  # a block is needed if its gap is <= tau
    else:
        tau = r2.expand(b, nj * q)
        keep = torch.lt  # ... or < r2
    clo, chi = chunks.amin(dim=2).permute(2, 0, 1), chunks.amax(dim=2).permute(2, 0, 1)  # (3, B, J)
    blo, bhi = blocks.lo.permute(2, 0, 1).unsqueeze(2), blocks.hi.permute(2, 0, 1).unsqueeze(2)  # (3, B, 1, NB)
    tchunk = tau.view(b, nj, q).amax(dim=-1)  # (B, J)
    cmask = torch.empty(b, nj, blocks.nb, dtype=torch.bool, device=dev)  # (B, J, NB)
    step = max(1, _CHUNK_ELEMENTS // (3 * b * blocks.nb))
    for j0 in range(0, nj, step):
        j1 = min(nj, j0 + step)
        gap, top = _box_bounds(clo[:, :, j0:j1, None], chi[:, :, j0:j1, None], blo, bhi, far)  # (B, j, NB)
        if far:
            top.add_(blocks.partial[:-1].view(b, 1, blocks.nb))
            torch.minimum(tchunk[:, j0:j1], _kth_smallest(top, kk), out=tchunk[:, j0:j1])
        cmask[:, j0:j1] = keep(gap, tchunk[:, j0:j1, None])
    cmask = cmask.view(b * nj, blocks.nb)
    count = cmask.sum(dim=1)  # (B*J,)
    order = torch.argsort(count)
    counts = count[order].tolist()
    qid = (qperm + (torch.arange(b, device=dev) * m).unsqueeze(1)).view(b * nj, q)  # (B*J, Q): flat ids
    qs, tau = qs.view(b * nj, q, 3), tau.view(b * nj, q)
    block_id = torch.arange(blocks.nb, device=dev) + (torch.arange(b, device=dev) * blocks.nb).repeat_interleave(nj).unsqueeze(1)
    s, total = 0, b * nj
    while s < total:
        if counts[s] == 0:  # no candidate for any query of the chunk (ball query only)
            s += 1
            continue
        e = s + 1
        while e < total and (e + 1 - s) * q * counts[e] <= _CHUNK_ELEMENTS // 4:
            e += 1
        ch = order[s:e]  # (G,): these chunks
        g = ch.numel()
        cand, _ = _compact(cmask[ch], block_id[ch], blocks.dummy)  # (G, W): the chunks' blocks
        qq = qs[ch]  # (G, Q, 3)
        qp = qq.permute(2, 0, 1).unsqueeze(-1)  # (3, G, Q, 1)
        gap, top = _box_bounds(qp, qp, blocks.flo[:, cand].unsqueeze(2), blocks.fhi[:, cand].unsqueeze(2), far)  # (G, Q, W)
        t = tau[ch]  # (G, Q)
        if far:
            t = torch.minimum(t, _kth_smallest(top.add_(blocks.partial[cand].unsqueeze(1)), kk))
        mine, width = _compact(keep(gap, t.unsqueeze(-1)).view(g * q, -1), cand.repeat_interleave(q, 0), blocks.dummy)
        by_width = torch.argsort(width)  # (G*Q,)
        widths = width[by_width].tolist()
        ids, qq = qid[ch].view(-1), qq.view(g * q, 3)
        r0 = 0
        while r0 < g * q:
            if widths[r0] == 0:
                r0 += 1
                continue
            r1 = r0 + 1  # rows of similar width (within 25 %), about _CHUNK_ELEMENTS distances
            while r1 < g * q and widths[r1] <= 1.25 * widths[r0] + 1 and (r1 + 1 - r0) * widths[r1] * size <= _CHUNK_ELEMENTS:
                r1 += 1
            rows = by_width[r0:r1]
            yield ids[rows], qq[rows], mine[rows, :widths[r1 - 1]]
            r0 = r1
        s = e


def _ball_query_slabs(points, centers, radius: float, r2: torch.Tensor, out: torch.Tensor) -> None:
    """CPU ball query on Z-order blocks (`_block_search`): the exact rule on each ball's candidates.

    Per centre, the candidates' indices where `d2 < r2` (others: `N`) and the `nsample` smallest
    of them (`topk`) are the first `nsample` inside the ball in increasing index order; empty
    balls take the nearest point (`_knn_blocks` with k = 1: ties to the lower index).
    """
    b, n, _ = points.shape
    m = centers.shape[1]
    nsample = out.shape[-1]
    flat = out.view(b * m, nsample)
    slot = torch.arange(nsample, device=points.device)
    found = torch.zeros(b * m, dtype=torch.bool, device=points.device)  # (B*M,): a point inside the ball
    blocks = _Blocks(points, _BALL_BLOCK)
    for rows, qr, lists in _block_search(blocks, centers, _BALL_CHUNK, r2=r2):
        d2, idx = blocks.sq_dist(qr, lists)  # (R, C)
        key = torch.where(d2 < r2, idx, n)  # (R, C): inside -> index, outside -> N
        take = min(nsample, key.shape[1])
        first = torch.topk(key, take, dim=1, largest=False).values  # (R, take): ascending
        count = (first < n).sum(dim=1, keepdim=True)  # (R, 1)
        if take < nsample:
            first = torch.cat([first, first[:, :1].expand(-1, nsample - take)], dim=1)
        flat[rows] = torch.where(slot < count, first, first[:, :1])  # pad with the first found
        found[rows[count.squeeze(1) > 0]] = True
    missing = torch.nonzero(~found).squeeze(1)  # empty balls (searched or not)
    for bi in torch.unique(missing // m).tolist():
        rows = missing[missing // m == bi]
        _, idx = _knn_blocks(points[bi:bi + 1], centers[bi:bi + 1, rows - bi * m], 1)  # (1, E, 1)
        flat[rows] = idx[0].expand(-1, nsample)


def _ball_query_dense(points, centers, radius: float, r2: torch.Tensor, out: torch.Tensor) -> None:
    """Ball query for accelerators: every distance by one matrix product per chunk, then exact.

    `_Prefilter`'s widened test keeps a superset of each ball (few points), whose exact
    distances decide.
    """
    b, n, _ = points.shape
    m = centers.shape[1]
    nsample = out.shape[-1]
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


def knn(points, queries, k):
    """k nearest neighbours: `(B, N, 3)` points, `(B, M, 3)` queries -> `(dist, idx)`, each `(B, M, k)`.

    `dist` is Euclidean, ascending along the last axis; equal distances keep the lower index first.
    `1 <= k <= N`.

    On CPU the Z-order block search (`_knn_blocks`). Elsewhere, selection without `topk` over
    whole rows: per query, strided groups of `g` points give `G = N // g >= 4k` group minima of the
    matrix-product distances (`_Prefilter`, one vectorised `amin`); the k-th smallest of those, `t`,
    bounds the k-th nearest squared distance from above (k groups each hold a point within `t`).
    The candidates within `t` plus twice the rounding bound (about `1.2 k` of them) get exact
    distances, in index order, and a stable sort ranks them by distance with ties to the lower
    index: the exact answer.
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
        sq = _sq_dist(queries.unsqueeze(2), nb)  # (B, M, k)
        pos = sq > 0
        dist = torch.where(pos, torch.where(pos, sq, torch.ones_like(sq)).sqrt(), torch.zeros_like(sq))
    return dist, idx


def _top_keys(key: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k smallest keys of each row of `key (R, C)` (`_Blocks.keys`), ascending, as `(dist, idx)` `(R, k)`.

    A key orders by (computed float32 `d2`, index), so `topk` of the k smallest keys is the
    k nearest with ties to the lower index; `dist = sqrt(d2)` from the high words.
    """
    top = torch.topk(key, k, dim=1, largest=False).values  # (R, k): ascending
    return _high_words(top).view(torch.float32).sqrt(), top & 0xFFFFFFFF


def _rank(d2: torch.Tensor, idx: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k smallest `(d2, idx)` pairs of each row of `(R, C)` by (d2, index), ascending: `(dist, idx)`.

    The candidates are put in index order and a stable sort by `d2` keeps the lower index first
    on ties (any dtype; float32 takes the cheaper `_top_keys`).
    """
    by_index = torch.sort(idx, dim=1).indices  # (R, C)
    idx, d2 = torch.gather(idx, 1, by_index), torch.gather(d2, 1, by_index)
    d2, order = torch.sort(d2, dim=1, stable=True)  # ascending; ties keep index order
    return d2[:, :k].sqrt(), torch.gather(idx, 1, order[:, :k])


def _knn_config(k: int) -> tuple[int, int, bool, bool]:
    """Block size, chunk size and bounds (`_seed_bound`, box far bound) of the CPU kNN for `k`.

    Up to `_KNN_FAR_K` the Morton-window bound; above, the far bound over `ceil(k / 8)` full
    blocks of 8 is tighter than the window's for the same cost, and spares the window
    (measured on FT3D-like clouds, benchmarks/ops.py).
    """
    if k > _KNN_FAR_K:
        return _KNN_SMALL_BLOCK, _KNN_SMALL_BLOCK, False, True
    return (_KNN_BLOCK if k >= 16 else _KNN_SMALL_BLOCK), _KNN_CHUNK, True, False


def _knn_blocks(points: torch.Tensor, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """CPU kNN selection on Z-order blocks (`_block_search`): `(dist, idx)`, each `(B, M, k)`.

    Each query's candidates hold its k nearest with all their ties. Ranking is by (computed `d2`,
    index): in float32 one int64 key per candidate (`_Blocks.keys`: `d2`'s bits above the index)
    and `topk` of the k smallest keys (`_top_keys`); otherwise the candidates are put in index
    order and a stable sort by `d2` keeps the lower index first on ties (`_rank`).
    """
    b, n, _ = points.shape
    m = queries.shape[1]
    dist = torch.empty(b * m, k, dtype=points.dtype, device=points.device)  # (B*M, k)
    index = torch.empty(b * m, k, dtype=torch.int64, device=points.device)
    size, q, seed, far = _knn_config(k)
    blocks = _Blocks(points, size)
    for rows, qr, lists in _block_search(blocks, queries, q, k=k, seed=seed, far=far):
        if points.dtype == torch.float32:
            d, i = _top_keys(blocks.keys(qr, lists), k)
        else:
            d, i = _rank(*blocks.sq_dist(qr, lists), k)
        dist.index_copy_(0, rows, d)  # a row that comes twice gets equal results either time
        index.index_copy_(0, rows, i)
    return dist.view(b, m, k), index.view(b, m, k)


def _knn_select(points: torch.Tensor, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The selection of `knn` (see there): Z-order blocks on CPU, chunks of queries elsewhere."""
    if points.device.type == "cpu":
        return _knn_blocks(points, queries, k)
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
    d, idx = _knn(known, unknown, 3)  # (B, M, 3) each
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
