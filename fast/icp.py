"""Point-to-plane ICP in torch (twin of reference/icp.py, paper Eq. 1).

Two exact, radius-limited nearest-neighbour searches, both built once per call on `dst`:
- `KDTreeSearch` (the CPU default): SciPy's cKDTree, queried again only for the points whose match the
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

from ._checks import as_int, as_positive, as_tensor, check_finite
from .camera import check_pose

MIN_MATCHES = 6
_DENSE_CELLS = 1 << 24  # grids with at most this many cells get a dense int32 lookup table (64 MiB)

_OFFSETS = torch.tensor([[a, b, c] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])  # (27, 3)


class HashGrid:
    """Points bucketed into cubic cells of side `cell`, with each cell's 27-cell neighbourhood precomputed.

    Built once: the points sorted by cell key, then for every cell within one cell of a point (the only
    cells whose neighbourhood holds anything) the indices of all points in its 27 neighbours, sorted and
    padded to a `(cells, L)` table with a sentinel at infinity. A query is then one cell lookup and one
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
        self.table = table.sort(dim=1).values                                 # ascending index; sentinel n last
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
        """Nearest point among the 27 cells around each query: `(dist (Q,), index (Q,))`, inf / -1 if none.
        The answer is the true nearest neighbour wherever `dist <= cell`; ties go to the lower index."""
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
        best, arg = d2.min(dim=1)                                             # first minimum: the lower index
        index = self.table[slot, arg]
        inf = torch.full_like(best, float("inf"))
        best = torch.where(found, best, inf)
        index = torch.where(found & torch.isfinite(best), index, torch.full_like(index, -1))
        return best.sqrt(), index


def nearest_within(grids: list[HashGrid], queries: torch.Tensor, max_distance: float):
    """Exact nearest neighbour of each query among points within `max_distance`: `(dist, index)`, -1 if none.
    `grids` go from fine to coarse, each level answering the queries the finer ones could not certify;
    the last one's cell must be >= max_distance."""
    dist, index = grids[0].nearest(queries)
    for finer, grid in zip(grids, grids[1:]):
        open_ = torch.nonzero(~(dist <= finer.cell)).squeeze(1)               # not certified yet
        if open_.numel() == 0:
            break
        d, i = grid.nearest(queries[open_])
        dist[open_], index[open_] = d, i
    index = torch.where(dist <= max_distance, index, torch.full_like(index, -1))
    return dist, index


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
    """xi = (omega, t) = -(sum J^T J)^+ sum J^T r with r = n.(p - q), J = [p x n, n]; the 6x6 solve in float64."""
    r = ((p - q) * n).sum(dim=1)                                              # (M,)
    J = torch.cat([torch.cross(p, n, dim=1), n], dim=1)                       # (M, 6)
    A = (J.T @ J).double()
    b = (J.T @ r).double()
    return -(torch.linalg.pinv(A) @ b)


def _points(x, name: str) -> torch.Tensor:
    t = as_tensor(x, name)
    if t.dim() != 2 or t.shape[1] != 3 or t.shape[0] == 0:
        raise ValueError(f"{name} must have shape (N, 3) with N > 0, got {tuple(t.shape)}")
    check_finite(t, name)
    return t


class KDTreeSearch:
    """The CPU correspondence search: SciPy's cKDTree over `dst`, built once, with certified reuse.

    ICP moves the source a little per iteration, so most nearest neighbours do not change, and that can
    be proved without searching. An exact query at position p0 (k = 2, up to `bound` = 2 max_distance)
    gives the nearest distance r1 (index j) and the second one r2 (or `bound` when there is none
    nearer). At the next position p, |p - p0| = delta, the triangle inequality gives
    |p - y_j| <= r1 + delta and |p - y_k| >= r2 - delta for every other k: if r1 + 2 delta < r2, j is
    still the unique nearest point, no query needed; if nothing lay within `bound` of p0 and
    delta < bound - max_distance, nothing lies within max_distance of p. Only the other points are
    queried again (and become the new p0). The result is exactly that of querying every point every
    iteration; on 7-Scenes (20k points, 30 iterations) about 2% of the queries are left after
    iteration 5. A tie at a query (r1 = r2) goes to the lower of the two indices returned (so the
    lower index of any two-way tie; the tree picks the two among three or more)."""

    def __init__(self, dst: torch.Tensor, max_distance: float):
        from scipy.spatial import cKDTree  # SciPy is a dependency of the project; no torch kernel here
        self.points = dst.detach().cpu().double().numpy()
        self.tree = cKDTree(self.points)
        self.workers = torch.get_num_threads()                                # the same cores torch may use
        self.bound = 2.0 * max_distance
        self.ref = None                                                       # p0 of each query, (N, 3)

    def _query(self, p: np.ndarray, rows: np.ndarray) -> None:
        d, j = self.tree.query(p[rows], k=2, distance_upper_bound=self.bound, workers=self.workers)
        tie = np.isfinite(d[:, 0]) & (d[:, 0] == d[:, 1])
        self.index[rows] = np.where(tie, np.minimum(j[:, 0], j[:, 1]), j[:, 0])  # n where none within bound
        self.first[rows] = d[:, 0]
        self.second[rows] = np.minimum(d[:, 1], self.bound)                   # a lower bound when not found
        self.ref[rows] = p[rows]

    def __call__(self, queries: torch.Tensor, max_distance: float):
        p = queries.detach().cpu().double().numpy()
        n = len(self.points)
        if self.ref is None or self.ref.shape != p.shape:
            self.ref = np.empty_like(p)
            self.first, self.second = np.empty(len(p)), np.empty(len(p))
            self.index = np.empty(len(p), dtype=np.int64)
            self._query(p, np.arange(len(p)))
        else:
            moved = np.sqrt(((p - self.ref) ** 2).sum(axis=1))
            kept = np.where(np.isfinite(self.first), self.first + 2 * moved < self.second * (1 - 1e-12),
                            moved < (self.bound - max_distance) * (1 - 1e-12))
            rows = np.nonzero(~kept)[0]
            if rows.size:
                self._query(p, rows)
        found = self.index < n
        dist = np.full(len(p), np.inf)
        dist[found] = np.sqrt(((p[found] - self.points[self.index[found]]) ** 2).sum(axis=1))
        index = np.where(dist <= max_distance, self.index, -1)
        return (torch.from_numpy(dist).to(queries.device, queries.dtype), torch.from_numpy(index).to(queries.device))


def point_to_plane_icp(src, dst, dst_normals, init=None, iterations=20, max_distance=0.05,
                       tolerance=1e-10, return_info=False, search="auto"):
    """Rigid `src -> dst` transform (4x4, dtype of `src`) minimising Eq. 1 with nearest-neighbour matches
    rejected beyond `max_distance`; stops after `iterations` or when |xi| < `tolerance`. Fewer than 6
    matches raises ValueError. See reference.point_to_plane_icp for the full contract.

    `search`: "grid" (the torch hashed grids, any device), "kdtree" (SciPy, CPU) or "auto" (kdtree for
    CPU tensors, grid on an accelerator). Both are exact; they can differ only on exact ties."""
    src = _points(src, "src")
    dst = _points(dst, "dst").to(src.device, src.dtype)
    dst_normals = _points(dst_normals, "dst_normals").to(src.device, src.dtype)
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
        match = KDTreeSearch(dst, max_distance)
    else:
        grids = _grids(dst, max_distance)

        def match(queries, radius):
            return nearest_within(grids, queries, radius)
    info = {}
    for it in range(1, iterations + 1):
        Tc = T.to(src.dtype)
        p = src @ Tc[:3, :3].T + Tc[:3, 3]                                    # (N, 3)
        _, j = match(p, max_distance)
        keep = j >= 0
        m = int(keep.sum())
        if m < MIN_MATCHES:
            raise ValueError(
                f"point_to_plane_icp: only {m} of {src.shape[0]} src points have a dst point within "
                f"max_distance={max_distance} at iteration {it} (need {MIN_MATCHES}); increase max_distance "
                "or give a better init")
        jk = j[keep]
        xi = point_to_plane_step(p[keep], dst[jk], dst_normals[jk])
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
