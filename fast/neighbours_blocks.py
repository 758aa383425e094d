"""The CPU neighbour search of `fast.neighbours`: Z-order blocks, certified box bounds, exact survivors.

`fast.neighbours`' chunked search (`ball_query_chunked`, `knn_chunked`) computes every distance of
a chunk of queries; this one computes only those a bound cannot rule out, and returns the same
indices and distances bit for bit (`tests/test_fast_ops_smoke.py` compares the two). Used on CPU
by ball query, kNN, and so three-NN, normals and the point-to-plane loss.

Points are in Z-order blocks of 8-16 with exact bounding boxes (`_Blocks`), queries in Z-order
chunks; a block is skipped for a chunk, then for a query, when the floating-point gap between their
boxes exceeds the bound (`r^2` for the ball query; for kNN an upper bound on the k-th distance: for
k <= 32 the k-th smallest exact distance to the `2k` points around the query in Z-order,
`_seed_bound`; for larger k the `ceil(k / 8)`-th smallest far-corner bound over the full blocks of
8, `_box_bounds`). Rounding is monotone, so a computed gap never exceeds a computed distance nor a
computed far bound falls below one: nothing needed is skipped, and the survivors are decided on
exact distances, computed as `((q_x - p_x)^2 + (q_y - p_y)^2) + (q_z - p_z)^2` like everywhere in
`fast.neighbours` (`_block_search`). Selection is one `topk` per query row (ball query: the smallest
indices inside; kNN in float32: one int64 key per candidate, `d2`'s bits above the index,
`_Blocks.keys`). Work is grouped into about `_GROUP_ELEMENTS` distances, so memory is bounded
whatever the number of queries is (plus one bool per chunk and block).
"""
from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Iterator

import torch

_GROUP_ELEMENTS = 1 << 19  # distances per group of work: 2 MiB in float32, fits in L2 with its scratch
_BALL_BLOCK, _BALL_CHUNK = 16, 32  # ball query: points per Z-order block, centres per chunk
_KNN_BLOCK, _KNN_CHUNK = 16, 32  # kNN: the same, k >= 16 (measured on FT3D-like clouds, benchmarks/ops.py)
_SEED_WINDOW = 2  # kNN bound: exact distances to this many times k Morton neighbours per query
_KNN_SMALL_BLOCK = 8  # kNN with k < 16 (and k > _KNN_FAR_K): smaller blocks, tighter candidate sets
_KNN_FAR_K = 32  # kNN with larger k: blocks and chunks of 8, bounded by full blocks' far corners (_knn_config)
_HIGH = 1 if sys.byteorder == "little" else 0  # the high 32-bit word of an int64, as int32 views see it


def left_align(mask: torch.Tensor, values: torch.Tensor | None = None, fill: int = 0,
               width: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The entries of `values (R, W)` where `mask (R, W)` is True, left-aligned per row in column order.

    Returns `(R, width)` (`fill` past a row's count; a row with more Trues keeps its first `width`)
    and the number of Trues per row `(R,)`. `values=None` takes the column indices; `width=None`
    the largest count of any row, at least 1. `nonzero` lists the Trues row by row in increasing
    column order, so an entry's slot is its rank within its row.
    """
    r = mask.shape[0]
    rows, cols = mask.nonzero(as_tuple=True)  # (T,), (T,): row-major order
    per_row = torch.bincount(rows, minlength=r)  # (R,)
    if width is None:
        width = max(1, int(per_row.max())) if rows.numel() else 1
    slot = torch.arange(rows.numel(), device=mask.device) - (torch.cumsum(per_row, 0) - per_row)[rows]  # (T,)
    keep = slot < width
    rows, cols, slot = rows[keep], cols[keep], slot[keep]
    dtype = torch.int64 if values is None else values.dtype
    out = torch.full((r, width), fill, dtype=dtype, device=mask.device)  # (R, width)
    out[rows, slot] = cols if values is None else values[rows, cols]
    return out, per_row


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
    in NumPy's order, the computed bounds hold for the computed squared distance of any pair exactly,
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
    step = max(1, _GROUP_ELEMENTS // w)
    for r0 in range(0, b * m, step):
        r1 = min(b * m, r0 + step)
        at = (first[r0:r1, None] + win).view(-1)  # (R*w,)
        p = torch.index_select(blocks.splanes, 1, at).view(3, r1 - r0, w)  # (3, R, w)
        d2 = _planar_sq_dist(flat[r0:r1], p)  # (R, w)
        out[r0:r1] = torch.kthvalue(d2, k, dim=-1).values if k < w else d2.amax(dim=-1)
    return out.view(b, m)

def _block_search(blocks: _Blocks, queries: torch.Tensor, q: int, k: int | None = None, r2: torch.Tensor | None = None,
                  seed: bool = True, far: bool = False) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Candidate search: yields `(rows (R,), qr (R, 3), lists (R, W))` covering every query.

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

    Queries are in Z-order chunks of `q` (`_sorted_queries`). A block is skipped for a whole chunk
    when the gap between the chunk's box and the block's box exceeds the chunk's largest bound
    (`_chunk_blocks`), then per query when the gap to the query exceeds its own (`_query_blocks`;
    `_box_bounds`: the gap bounds every computed distance from below, so no needed point is
    skipped). Chunks are taken by increasing candidate count and queries by increasing width, in
    groups of about `_GROUP_ELEMENTS` distances (`_runs`), so padding stays small and memory bounded.
    """
    b, m, _ = queries.shape
    qs, qcode, qid = _sorted_queries(blocks, queries, q)  # (B, J*Q, 3), (B, J*Q), (B*J, Q)
    nj = qs.shape[1] // q
    kk = -(-k // blocks.size) if far and k is not None else 0  # full blocks that hold k points (0: no far bound)
    if k is not None:
        tau = _seed_bound(blocks, qs, qcode, k) if seed else qs.new_full((b, nj * q), float("inf"))  # (B, J*Q)
        keep = torch.le  # a block is needed if its gap is <= tau
    else:
        tau = r2.expand(b, nj * q)
        keep = torch.lt  # ... or < r2
    cmask = _chunk_blocks(blocks, qs.view(b, nj, q, 3), tau.view(b, nj, q).amax(dim=-1), keep, kk)  # (B*J, NB)
    count = cmask.sum(dim=1)  # (B*J,)
    order = torch.argsort(count)
    counts = count[order].tolist()
    qs, tau = qs.view(b * nj, q, 3), tau.view(b * nj, q)
    block_id = (torch.arange(blocks.nb, device=qs.device)
                + (torch.arange(b, device=qs.device) * blocks.nb).repeat_interleave(nj).unsqueeze(1))  # (B*J, NB)
    for s, e in _runs(counts, functools.partial(_few_distances, counts, q)):
        ch = order[s:e]  # (G,): these chunks
        mine, width = _query_blocks(blocks, cmask[ch], block_id[ch], qs[ch], tau[ch], keep, kk)  # (G*Q, W)
        by_width = torch.argsort(width)  # (G*Q,)
        widths = width[by_width].tolist()
        ids, qq = qid[ch].view(-1), qs[ch].view(-1, 3)
        for r0, r1 in _runs(widths, functools.partial(_similar_widths, widths, blocks.size)):
            rows = by_width[r0:r1]
            yield ids[rows], qq[rows], mine[rows, :widths[r1 - 1]]


def _sorted_queries(blocks: _Blocks, queries: torch.Tensor, q: int):
    """The queries `(B, M, 3)` in Morton order, padded to chunks of `q` by repeating the last: `(B, J*Q, 3)`,
    their codes `(B, J*Q)` and their flat ids `b * M + m` `(B*J, Q)`. When the queries are the points
    themselves, the points' Morton order is reused."""
    b, m, _ = queries.shape
    if queries is blocks.points:
        qcode, qperm = blocks.code, blocks.perm  # (B, M): already sorted
    else:
        qcode, qperm = torch.sort(_morton_codes(queries, *blocks.box), dim=1)  # (B, M)
    nj = -(-m // q)
    qpad = nj * q - m
    qperm = torch.cat([qperm, qperm[:, -1:].expand(b, qpad)], dim=1)  # (B, J*Q): pad repeats the last
    qcode = torch.cat([qcode, qcode[:, -1:].expand(b, qpad)], dim=1)
    qs = torch.gather(queries, 1, qperm.unsqueeze(-1).expand(b, nj * q, 3))  # (B, J*Q, 3)
    qid = (qperm + (torch.arange(b, device=queries.device) * m).unsqueeze(1)).view(b * nj, q)  # (B*J, Q)
    return qs, qcode, qid


def _chunk_blocks(blocks: _Blocks, chunks: torch.Tensor, tchunk: torch.Tensor, keep: Callable, kk: int) -> torch.Tensor:
    """Which blocks each chunk of queries `chunks (B, J, Q, 3)` may need: `(B*J, NB)` bool, True where
    the gap from the chunk's box to the block's passes `keep` against the chunk's largest bound
    `tchunk (B, J)`, which `kk > 0` first tightens (in place) to the `kk`-th smallest far bound."""
    b, nj = chunks.shape[:2]
    clo, chi = chunks.amin(dim=2).permute(2, 0, 1), chunks.amax(dim=2).permute(2, 0, 1)  # (3, B, J)
    blo, bhi = blocks.lo.permute(2, 0, 1).unsqueeze(2), blocks.hi.permute(2, 0, 1).unsqueeze(2)  # (3, B, 1, NB)
    cmask = torch.empty(b, nj, blocks.nb, dtype=torch.bool, device=chunks.device)  # (B, J, NB)
    step = max(1, _GROUP_ELEMENTS // (3 * b * blocks.nb))
    for j0 in range(0, nj, step):
        j1 = min(nj, j0 + step)
        gap, top = _box_bounds(clo[:, :, j0:j1, None], chi[:, :, j0:j1, None], blo, bhi, kk > 0)  # (B, j, NB)
        if kk:
            top.add_(blocks.partial[:-1].view(b, 1, blocks.nb))
            torch.minimum(tchunk[:, j0:j1], _kth_smallest(top, kk), out=tchunk[:, j0:j1])
        cmask[:, j0:j1] = keep(gap, tchunk[:, j0:j1, None])
    return cmask.view(b * nj, blocks.nb)


def _query_blocks(blocks: _Blocks, cmask: torch.Tensor, block_id: torch.Tensor, qq: torch.Tensor, tau: torch.Tensor,
                  keep: Callable, kk: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Each query's blocks among its chunk's: for the queries `qq (G, Q, 3)` of `G` chunks with the
    blocks `cmask (G, NB)` (ids `block_id (G, NB)`), those whose gap to the query passes `keep`
    against its bound `tau (G, Q)` (tightened by the far bound when `kk > 0`), left-aligned
    `(G*Q, W)` (`blocks.dummy` past a row's count), and their count per query `(G*Q,)`."""
    g, q, _ = qq.shape
    cand, _ = left_align(cmask, block_id, blocks.dummy)  # (G, W): the chunks' blocks
    qp = qq.permute(2, 0, 1).unsqueeze(-1)  # (3, G, Q, 1)
    gap, top = _box_bounds(qp, qp, blocks.flo[:, cand].unsqueeze(2), blocks.fhi[:, cand].unsqueeze(2), kk > 0)  # (G, Q, W)
    if kk:
        tau = torch.minimum(tau, _kth_smallest(top.add_(blocks.partial[cand].unsqueeze(1)), kk))
    return left_align(keep(gap, tau.unsqueeze(-1)).view(g * q, -1), cand.repeat_interleave(q, 0), blocks.dummy)


def _runs(sizes: list[int], fits: Callable[[int, int], bool]) -> Iterator[tuple[int, int]]:
    """Consecutive ranges `[s, e)` of the ascending `sizes`, zeros left out, each extended by its next
    entry `e` while `fits(s, e)`."""
    s, total = 0, len(sizes)
    while s < total:
        if sizes[s] == 0:  # nothing to search (a ball query's chunk or query without candidates)
            s += 1
            continue
        e = s + 1
        while e < total and fits(s, e):
            e += 1
        yield s, e
        s = e


def _few_distances(counts: list[int], q: int, s: int, e: int) -> bool:
    """Chunks `s..e` of `q` queries and `counts` candidate blocks each make at most a quarter of
    `_GROUP_ELEMENTS` block-query pairs (their per-query pass then fits a group)."""
    return (e + 1 - s) * q * counts[e] <= _GROUP_ELEMENTS // 4


def _similar_widths(widths: list[int], size: int, r0: int, r1: int) -> bool:
    """Queries `r0..r1` have `widths` (candidate blocks of `size` points) within 25 % of the
    narrowest and make at most `_GROUP_ELEMENTS` distances: one padded batch."""
    return widths[r1] <= 1.25 * widths[r0] + 1 and (r1 + 1 - r0) * widths[r1] * size <= _GROUP_ELEMENTS


def ball_query_blocks(points: torch.Tensor, centers: torch.Tensor, r2: torch.Tensor, nsample: int) -> torch.Tensor:
    """`fast.ball_query` on checked `(B, N, 3)` / `(B, M, 3)` tensors, with `r2` the squared radius
    in their dtype: `(B, M, nsample)` int64, equal to `fast.neighbours.ball_query_chunked`'s.

    Per centre, the candidates' indices where `d2 < r2` (others: `N`) and the `nsample` smallest
    of them (`topk`) are the first `nsample` inside the ball in increasing index order; empty
    balls take the nearest point (`knn_blocks` with k = 1: ties to the lower index).
    """
    b, n, _ = points.shape
    m = centers.shape[1]
    out = torch.empty(b, m, nsample, dtype=torch.int64, device=points.device)  # (B, M, S)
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
        _, idx = knn_blocks(points[bi:bi + 1], centers[bi:bi + 1, rows - bi * m], 1)  # (1, E, 1)
        flat[rows] = idx[0].expand(-1, nsample)
    return out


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

def knn_blocks(points: torch.Tensor, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`fast.knn`'s selection on checked `(B, N, 3)` / `(B, M, 3)` tensors: `(dist, idx)`, each
    `(B, M, k)`, equal to `fast.neighbours.knn_chunked`'s.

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
