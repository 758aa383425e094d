"""Point-to-plane ICP in torch (twin of reference/icp.py, paper Eq. 1).

The nearest-neighbour search is exact and radius-limited, on hashed uniform grids built once per call:
a fine grid answers most queries (a neighbour found within one fine cell is certainly the nearest,
since any closer point lies in the 27 surrounding cells), and a grid of cell `max_distance` settles
the rest. No KD-tree, no compiled code; CPU and CUDA.
"""
from __future__ import annotations

import torch

from ._checks import as_int, as_positive, as_tensor, check_finite
from .camera import check_pose

MIN_MATCHES = 6

_OFFSETS = torch.tensor([[a, b, c] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])  # (27, 3)


class HashGrid:
    """Points bucketed into cubic cells of side `cell`, sorted by cell key, for 27-cell neighbour queries."""

    def __init__(self, points: torch.Tensor, cell: float):
        self.points, self.cell = points, cell
        self.low = points.min(dim=0).values - 2 * cell                        # every query cell index >= 0 near the data
        cells = torch.floor((points - self.low) / cell).long()                # (N, 3)
        self.dims = cells.max(dim=0).values + 3                               # (3,)
        key = self._key(cells)
        self.order = torch.argsort(key)                                       # points sorted by cell
        self.keys, self.counts = torch.unique_consecutive(key[self.order], return_counts=True)
        self.starts = torch.cumsum(self.counts, 0) - self.counts
        self.offsets = _OFFSETS.to(points.device)

    def _key(self, cells: torch.Tensor) -> torch.Tensor:
        return (cells[..., 0] * self.dims[1] + cells[..., 1]) * self.dims[2] + cells[..., 2]

    def nearest(self, queries: torch.Tensor):
        """Nearest point among the 27 cells around each query: `(dist (Q,), index (Q,))`, inf / -1 if none.
        The answer is the true nearest neighbour wherever `dist <= cell`."""
        Q = queries.shape[0]
        cells = torch.floor((queries - self.low) / self.cell).long()[:, None] + self.offsets   # (Q, 27, 3)
        valid = ((cells >= 0) & (cells < self.dims)).all(dim=2)
        key = torch.where(valid, self._key(cells), torch.full_like(valid, -1, dtype=torch.long))  # (Q, 27)
        pos = torch.searchsorted(self.keys, key).clamp(max=self.keys.numel() - 1)
        found = self.keys[pos] == key
        count = torch.where(found, self.counts[pos], torch.zeros_like(pos)).reshape(-1)        # (Q * 27,)
        start = self.starts[pos].reshape(-1)
        total = int(count.sum())
        dist = torch.full((Q,), float("inf"), dtype=queries.dtype, device=queries.device)
        index = torch.full((Q,), -1, dtype=torch.long, device=queries.device)
        if total == 0:
            return dist, index
        pair = torch.repeat_interleave(torch.arange(Q * 27, device=queries.device), count)    # (T,) cell visit of each candidate
        first = torch.cumsum(count, 0) - count
        candidate = self.order[start[pair] + torch.arange(total, device=queries.device) - first[pair]]  # (T,)
        query = pair // 27
        d2 = ((queries[query] - self.points[candidate]) ** 2).sum(dim=1)     # (T,)
        best = torch.full((Q,), float("inf"), dtype=queries.dtype, device=queries.device)
        best.scatter_reduce_(0, query, d2, reduce="amin")
        tie = d2 == best[query]                                               # ties go to the lower index
        big = torch.iinfo(torch.long).max
        index.fill_(big).scatter_reduce_(0, query[tie], candidate[tie], reduce="amin")
        index[index == big] = -1
        return best.sqrt(), index


def nearest_within(grids: list[HashGrid], queries: torch.Tensor, max_distance: float):
    """Exact nearest neighbour of each query among points within `max_distance`: `(dist, index)`, -1 if none.
    `grids` go from fine to coarse; the last one's cell must be >= max_distance."""
    dist, index = grids[0].nearest(queries)
    for grid in grids[1:]:
        open_ = torch.nonzero(~(dist <= grids[0].cell)).squeeze(1)            # not certified by the fine grid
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


def point_to_plane_icp(src, dst, dst_normals, init=None, iterations=20, max_distance=0.05,
                       tolerance=1e-10, return_info=False):
    """Rigid `src -> dst` transform (4x4, dtype of `src`) minimising Eq. 1 with nearest-neighbour matches
    rejected beyond `max_distance`; stops after `iterations` or when |xi| < `tolerance`. Fewer than 6
    matches raises ValueError. See reference.point_to_plane_icp for the full contract."""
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
    grids = _grids(dst, max_distance)
    info = {}
    for it in range(1, iterations + 1):
        Tc = T.to(src.dtype)
        p = src @ Tc[:3, :3].T + Tc[:3, 3]                                    # (N, 3)
        _, j = nearest_within(grids, p, max_distance)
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
        _, j = nearest_within(grids, p, max_distance)
        keep = j >= 0
        r = ((p[keep] - dst[j[keep]]) * dst_normals[j[keep]]).sum(dim=1)
        info.update(fitness=float(keep.to(src.dtype).mean()),
                    rmse=float(r.pow(2).mean().sqrt()) if bool(keep.any()) else float("nan"))
        return T, info
    return T


def _grids(dst: torch.Tensor, max_distance: float) -> list[HashGrid]:
    """A fine grid of about twice the mean point spacing (estimated from the bounding box's area per point,
    as for a surface), and the exact fallback of cell `max_distance`."""
    extent = (dst.max(dim=0).values - dst.min(dim=0).values).sort().values   # (3,) ascending
    area = float(extent[1] * extent[2]) + 1e-30
    spacing = (area / dst.shape[0]) ** 0.5
    fine = min(max_distance, max(2.0 * spacing, max_distance / 64))
    coarse = HashGrid(dst, max_distance)
    return [HashGrid(dst, fine), coarse] if fine < max_distance else [coarse]
