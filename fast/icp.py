"""Point-to-plane ICP in torch (twin of reference/icp.py, paper Eq. 1).

The nearest-neighbour search is exact and radius-limited, on uniform grids built once per call (cell
sides max_distance, max_distance / 2, ..., down to about two points per occupied cell). A query
searches the 27 cells around it, finest grid first; a neighbour found within one cell side is
certainly the nearest (any closer point lies in those 27 cells), and the queries a level cannot
certify go on to the next, coarser one, the last of which settles every match within max_distance.
No KD-tree, no compiled code; CPU and CUDA.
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
    """The CPU correspondence search: SciPy's cKDTree over `dst`, built once, queried with torch's thread count.
    Exact like `HashGrid`; on a 2-core CPU it is several times faster than any torch formulation tried
    (benchmarks/results/recon.md). Ties between equidistant points are broken by the tree."""

    def __init__(self, dst: torch.Tensor):
        from scipy.spatial import cKDTree  # SciPy is a dependency of the project; no torch kernel here
        self.tree = cKDTree(dst.detach().cpu().double().numpy())
        self.workers = torch.get_num_threads()                                # the same cores torch may use

    def __call__(self, queries: torch.Tensor, max_distance: float):
        dist, index = self.tree.query(queries.detach().cpu().double().numpy(), k=1,
                                      distance_upper_bound=max_distance, workers=self.workers)
        index = torch.from_numpy(index).to(queries.device)
        found = torch.from_numpy(np.isfinite(dist)).to(queries.device)
        return (torch.from_numpy(dist).to(queries.device, queries.dtype),
                torch.where(found, index, torch.full_like(index, -1)))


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
        match = KDTreeSearch(dst)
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
