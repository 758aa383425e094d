"""Point-to-plane ICP in torch (twin of reference/icp.py, paper Eq. 1).

Two exact, radius-limited nearest-neighbour searches, both built once per call on `dst`:
- `kdtree_search` (the CPU default): SciPy's cKDTree, queried again only for the points whose match the
  triangle inequality cannot prove unchanged since their last query (see its docstring).
- `HashGrid` / `nearest_within` (any device, pure torch): uniform grids of cell sides max_distance,
  max_distance / 2, ..., down to about two points per occupied cell. A query searches the 27 cells
  around it, finest grid first; a neighbour found within one cell side is certainly the nearest (any
  closer point lies in those 27 cells), and the queries a level cannot certify go on to the next,
  coarser one, the last of which settles every match within max_distance.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree  # SciPy is a dependency of the project; no torch kernel here

from ._checks import as_int, as_points, as_positive, as_tensor
from .camera import check_pose

MIN_MATCHES = 6
_DENSE_CELLS = 1 << 24  # grids with at most this many cells get a dense int32 lookup table (64 MiB)

_OFFSETS = torch.tensor([[a, b, c] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])  # (27, 3)


class HashGrid:
    """Points bucketed into cubic cells of side `cell`, with each cell's 27-cell neighbourhood precomputed.

    Built once: the points sorted by cell key, then for every cell within one cell of a point (the only
    cells whose neighbourhood holds anything) the indices of all points in its 27 neighbours, padded to
    a `(cells, L)` table with a sentinel at infinity. A query is then one cell lookup and one
    `(Q, L)` gather: no per-query ragged expansion.
    """

    def __init__(self, points: torch.Tensor, cell: float):
        device = points.device
        self.cell = cell
        self.low = points.min(dim=0).values - 2 * cell                        # point cells have indices >= 2
        cells = torch.floor((points - self.low) / cell).long()                # (N, 3)
        self.dims = cells.max(dim=0).values + 3                               # neighbours of neighbours stay inside
        order = torch.argsort(self._key(cells))
        keys, counts = torch.unique_consecutive(self._key(cells)[order], return_counts=True)
        starts = torch.cumsum(counts, 0) - counts
        self.counts = counts
        offsets = _OFFSETS.to(device)
        occupied = cells[order][starts]                                       # (C, 3) one per non-empty cell
        near = torch.unique(self._key((occupied[:, None] + offsets).reshape(-1, 3)))  # (D,) sorted cell keys
        d12 = self.dims[1] * self.dims[2]
        near_cells = torch.stack([near // d12, (near // self.dims[2]) % self.dims[1], near % self.dims[2]], 1)
        nb = self._key(near_cells[:, None] + offsets)                         # (D, 27) neighbour keys
        pos = torch.searchsorted(keys, nb).clamp(max=keys.numel() - 1)
        count = torch.where(keys[pos] == nb, counts[pos], torch.zeros_like(pos))          # (D, 27)
        per_cell = count.sum(dim=1)                                           # (D,)
        total = int(per_cell.sum())
        pair = torch.repeat_interleave(torch.arange(count.numel(), device=device), count.reshape(-1))  # (T,)
        first = torch.cumsum(count.reshape(-1), 0) - count.reshape(-1)
        rank = torch.arange(total, device=device)
        candidate = order[starts[pos.reshape(-1)[pair]] + rank - first[pair]]                 # (T,) point indices
        row = pair // 27
        col = rank - (torch.cumsum(per_cell, 0) - per_cell)[row]
        n = points.shape[0]
        self.width = int(per_cell.max())
        table = torch.full((near.numel(), self.width), n, dtype=torch.long, device=device)
        table[row, col] = candidate
        self.table = table                                                    # sentinel n as padding
        self.n = n
        padded = torch.cat([points, torch.full((1, 3), float("inf"), dtype=points.dtype, device=device)])
        self.coords = padded[self.table]                                      # (D, L, 3): one row copy per query
        self.near = near
        self.slots = None                                                     # dense key -> row lookup when small
        if int(self.dims.prod()) <= _DENSE_CELLS:
            self.slots = torch.full((int(self.dims.prod()) + 1,), -1, dtype=torch.int32, device=device)
            self.slots[near] = torch.arange(near.numel(), dtype=torch.int32, device=device)

    def occupancy(self) -> float:
        """Mean number of points in a non-empty cell."""
        return float(self.counts.double().mean())

    def _key(self, cells: torch.Tensor) -> torch.Tensor:
        return (cells[..., 0] * self.dims[1] + cells[..., 1]) * self.dims[2] + cells[..., 2]

    def nearest(self, queries: torch.Tensor):
        """Nearest point among the 27 cells around each query and the distance of the next one there:
        `(dist (Q,), index (Q,), second (Q,))`, inf / -1 / inf if none. The answer is the true nearest
        neighbour wherever `dist <= cell` (ties go to the lower index), and every point outside the 27
        cells is at least `cell` away."""
        cells = torch.floor((queries - self.low) / self.cell).long()          # (Q, 3)
        valid = ((cells >= 0) & (cells < self.dims)).all(dim=1)
        key = torch.where(valid, self._key(cells), torch.full_like(cells[:, 0], -1))
        if self.slots is not None:
            slot = self.slots[key].long()                                     # key -1 reads the spare last entry
        else:
            pos = torch.searchsorted(self.near, key).clamp(max=self.near.numel() - 1)
            slot = torch.where(self.near[pos] == key, pos, torch.full_like(pos, -1))
        found = slot >= 0
        slot = slot.clamp(min=0)
        d2 = ((self.coords[slot] - queries[:, None]) ** 2).sum(dim=2)        # (Q, L), inf for padding
        best = d2.min(dim=1).values
        rows = self.table[slot]                                               # (Q, L) point indices
        index, arg = torch.where(d2 == best[:, None], rows, self.n).min(dim=1)   # ties: the lower index
        second = d2.scatter_(1, arg[:, None], float("inf")).min(dim=1).values  # the next nearest candidate
        inf = torch.full_like(best, float("inf"))
        best = torch.where(found, best, inf)
        second = torch.where(found, second, inf)
        index = torch.where(found & torch.isfinite(best), index, torch.full_like(index, -1))
        return best.sqrt(), index, second.sqrt()


def nearest_within(grids: list[HashGrid], queries: torch.Tensor, max_distance: float):
    """Exact nearest neighbour of each query among points within `max_distance`: `(dist, index)`, -1 if none.
    `grids` go from fine to coarse, each level answering the queries the finer ones could not certify;
    the last one's cell must be >= max_distance."""
    dist, index, _ = _nearest_certain(grids, queries)
    index = torch.where(dist <= max_distance, index, torch.full_like(index, -1))
    return dist, index


def _nearest_certain(grids: list[HashGrid], queries: torch.Tensor):
    """`(first, index, second)` per query: the nearest point and its distance where a level certifies it
    (first <= that level's cell), else inf / -1; `second` a lower bound on the distance of every other
    point (of every point where first is inf): the next candidate found, or the level's cell."""
    first = torch.full((queries.shape[0],), float("inf"), dtype=queries.dtype, device=queries.device)
    second = first.clone()
    index = torch.full((queries.shape[0],), -1, dtype=torch.long, device=queries.device)
    open_ = torch.arange(queries.shape[0], device=queries.device)
    for grid in grids:
        d, i, s = grid.nearest(queries[open_])
        sure = d <= grid.cell
        rows = open_[sure]
        first[rows], index[rows], second[rows] = d[sure], i[sure], torch.clamp(s[sure], max=grid.cell)
        second[open_[~sure]] = torch.clamp(d[~sure], max=grid.cell)           # nothing within reach yet
        open_ = open_[~sure]
        if open_.numel() == 0:
            break
    return first, index, second


def rodrigues(omega: torch.Tensor) -> torch.Tensor:
    """exp([omega]_x) by Rodrigues' formula (second-order series below 1e-8 rad)."""
    theta = omega.norm()
    zero = torch.zeros((), dtype=omega.dtype, device=omega.device)
    W = torch.stack([torch.stack([zero, -omega[2], omega[1]]), torch.stack([omega[2], zero, -omega[0]]),
                     torch.stack([-omega[1], omega[0], zero])])
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    if float(theta) < 1e-8:
        return eye + W + 0.5 * W @ W
    return eye + torch.sin(theta) / theta * W + (1 - torch.cos(theta)) / theta ** 2 * W @ W


def point_to_plane_step(p: torch.Tensor, q: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """xi = (omega, t) = -(sum J^T J)^+ sum J^T r with r = n.(p - q), J = [p x n, n]; sums in float64.

    The rows are formed in the inputs' dtype and summed in float64 whatever it is: summed in float32,
    `J^T J` carries relative errors of ~1e-7, which the pseudo-inverse turns into steps along the
    directions the geometry barely constrains (sliding along a plane or a bar), and ICP wanders there
    instead of converging."""
    r = ((p - q) * n).sum(dim=1).double()                                     # (M,)
    J = torch.cat([torch.cross(p, n, dim=1), n], dim=1).double()              # (M, 6)
    return -(torch.linalg.pinv(J.T @ J) @ (J.T @ r))


class _ReusingSearch:
    """Exact nearest neighbours of a fixed `dst` for a sequence of slowly moving queries (ICP), querying
    again only the points whose answer the triangle inequality cannot prove unchanged.

    An exact query at position p0 gives the nearest distance r1 (index j) and a lower bound r2 on the
    distance of every other point (the second nearest, or how far the search looked). At the next
    position p, |p - p0| = delta, the triangle inequality gives |p - y_j| <= r1 + delta and
    |p - y_k| >= r2 - delta for every other k: while r1 + 2 delta < r2, j is still the unique nearest
    point, no query needed. Where nothing was found (r2 bounds the distance of every point) and
    r2 - delta > max_distance, nothing lies within max_distance. The other points are queried again
    and become the new p0; both tests keep a slack of 64 machine epsilons of the distances' dtype
    times the coordinates' magnitude, more than the rounding of the distances. So every answer is
    that of querying every point every iteration; on 7-Scenes (20k points, 30 iterations) about 2%
    of the queries are left after iteration 5."""

    def __init__(self, dst: torch.Tensor, query, eps_dtype: torch.dtype):
        # query(queries) -> (first, index, second): float64 distances, int64 indices (-1: none)
        self.dst64 = dst.detach().double()
        self.scale = float(self.dst64.abs().max())
        self._query, self.eps_dtype = query, eps_dtype
        self.ref = None                                                       # p0 of each query, (N, 3) float64

    def __call__(self, queries: torch.Tensor, max_distance: float):
        p = queries.detach().double()
        if self.ref is None or self.ref.shape != p.shape:
            self.ref = p.clone()
            self.first, self.index, self.second = self._query(queries)
        else:
            moved = (p - self.ref).norm(dim=1)
            slack = 64 * torch.finfo(self.eps_dtype).eps * (self.scale + float(p.abs().max()) + max_distance)
            kept = torch.where(self.index >= 0, self.first + 2 * moved + slack < self.second,
                               self.second - moved - slack > max_distance)
            rows = torch.nonzero(~kept).squeeze(1)
            if rows.numel():
                first, index, second = self._query(queries[rows])
                self.first[rows], self.index[rows], self.second[rows], self.ref[rows] = first, index, second, p[rows]
        dist = (p - self.dst64.index_select(0, self.index.clamp(min=0))).norm(dim=1)
        dist = torch.where(self.index >= 0, dist, float("inf"))
        index = torch.where(dist <= max_distance, self.index, torch.full_like(self.index, -1))
        return dist.to(queries.dtype), index


def kdtree_search(dst: torch.Tensor, max_distance: float) -> _ReusingSearch:
    """The CPU correspondence search: SciPy's cKDTree over `dst` (built once), k = 2 queries up to
    2 max_distance, with the certified reuse of `_ReusingSearch`. A tie at a query (r1 = r2) goes to
    the lower of the two indices returned (so the lower index of any two-way tie; the tree picks the
    two among three or more)."""
    tree = cKDTree(dst.detach().cpu().double().numpy())
    workers = torch.get_num_threads()                                         # the same cores torch may use
    bound = 2.0 * max_distance

    def query(queries: torch.Tensor):
        d, j = tree.query(queries.detach().cpu().double().numpy(), k=2, distance_upper_bound=bound, workers=workers)
        tie = np.isfinite(d[:, 0]) & (d[:, 0] == d[:, 1])
        j = np.where(tie, np.minimum(j[:, 0], j[:, 1]), j[:, 0])
        j = np.where(np.isfinite(d[:, 0]), j, -1)
        second = np.minimum(d[:, 1], bound)                                   # nothing else nearer than the bound
        dev = queries.device
        return torch.from_numpy(d[:, 0]).to(dev), torch.from_numpy(j).to(dev), torch.from_numpy(second).to(dev)

    return _ReusingSearch(dst, query, torch.float64)


def grid_search(dst: torch.Tensor, max_distance: float) -> _ReusingSearch:
    """The torch correspondence search (any device): `HashGrid` levels over `dst`, with the certified
    reuse of `_ReusingSearch`; distances in the dtype of the points."""
    grids = _grids(dst, max_distance)

    def query(queries: torch.Tensor):
        first, index, second = _nearest_certain(grids, queries)
        return first.double(), index, second.double()

    return _ReusingSearch(dst, query, dst.dtype)


def point_to_plane_icp(src, dst, dst_normals, init=None, iterations=20, max_distance=0.05,
                       tolerance=1e-10, return_info=False, search="auto"):
    """Rigid `src -> dst` transform (4x4, dtype of `src`) minimising Eq. 1 with nearest-neighbour matches
    rejected beyond `max_distance`; stops after `iterations` or when |xi| < `tolerance`. Fewer than 6
    matches raises ValueError. See reference.point_to_plane_icp for the full contract.

    `search`: "grid" (the torch hashed grids, any device), "kdtree" (SciPy, CPU) or "auto" (kdtree for
    CPU tensors, grid on an accelerator). Both are exact; they can differ only on exact ties."""
    src = as_points(src, "src")
    dst = as_points(dst, "dst").to(src.device, src.dtype)
    dst_normals = as_points(dst_normals, "dst_normals").to(src.device, src.dtype)
    if dst_normals.shape[0] != dst.shape[0]:
        raise ValueError(f"dst_normals has {dst_normals.shape[0]} rows but dst has {dst.shape[0]}; they must match")
    init = torch.eye(4, dtype=torch.float64) if init is None else init
    T = check_pose(as_tensor(init, "init"), "init").to(src.device, torch.float64).clone()  # pose kept in float64
    iterations = as_int(iterations, "iterations", low=1)
    max_distance = as_positive(max_distance, "max_distance")
    tolerance = as_positive(tolerance, "tolerance", allow_zero=True)
    if search not in ("auto", "grid", "kdtree"):
        raise ValueError(f"search must be 'auto', 'grid' or 'kdtree', got {search!r}")
    if search == "kdtree" or (search == "auto" and src.device.type == "cpu"):
        match = kdtree_search(dst, max_distance)
    else:
        match = grid_search(dst, max_distance)
    info = {}
    for it in range(1, iterations + 1):
        Tc = T.to(src.dtype)
        p = src @ Tc[:3, :3].T + Tc[:3, 3]                                    # (N, 3)
        _, j = match(p, max_distance)
        keep = torch.nonzero(j >= 0).squeeze(1)                               # matched rows (index_select beats masks)
        m = keep.numel()
        if m < MIN_MATCHES:
            raise ValueError(
                f"point_to_plane_icp: only {m} of {src.shape[0]} src points have a dst point within "
                f"max_distance={max_distance} at iteration {it} (need {MIN_MATCHES}); increase max_distance "
                "or give a better init")
        jk = j.index_select(0, keep)
        xi = point_to_plane_step(p.index_select(0, keep), dst.index_select(0, jk), dst_normals.index_select(0, jk))
        step = torch.eye(4, dtype=torch.float64, device=src.device)
        step[:3, :3] = rodrigues(xi[:3])
        step[:3, 3] = xi[3:]
        T = step @ T
        info = {"iterations": it, "matches": m}
        if float(xi.norm()) < tolerance:
            break
    T = T.to(src.dtype)
    if return_info:
        p = src @ T[:3, :3].T + T[:3, 3]
        _, j = match(p, max_distance)
        keep = j >= 0
        r = ((p[keep] - dst[j[keep]]) * dst_normals[j[keep]]).sum(dim=1)
        info.update(fitness=float(keep.to(src.dtype).mean()),
                    rmse=float(r.pow(2).mean().sqrt()) if bool(keep.any()) else float("nan"))
        return T, info
    return T


def _grids(dst: torch.Tensor, max_distance: float) -> list[HashGrid]:
    """Grids of cell max_distance, max_distance / 2, ... down to about 2 points per occupied cell,
    returned fine to coarse (each level certifies distances up to its cell)."""
    grids = [HashGrid(dst, max_distance)]
    while grids[-1].occupancy() > 2.0 and len(grids) < 8:
        grids.append(HashGrid(dst, grids[-1].cell / 2))
    return grids[::-1]
