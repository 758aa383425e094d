"""TSDF volumes in torch: integration, trilinear sampling, gradients, ray casting, meshing.

Same names and meanings as `reference/tsdf.py` (see its docstrings for the equations): voxel (i, j, k)
at `origin + (i, j, k) * voxel_size`, arrays indexed [i, j, k], TSDF in [-1, 1], truncation
`trunc_voxels * voxel_size`, unobserved voxels weight 0 and TSDF 1. Volumes are single `(X, Y, Z)`
tensors (a 256^3 volume is the unit of work; batch by looping); any float dtype, CPU or CUDA.
"""
from __future__ import annotations

import math

import numpy as np
import skimage.measure
import torch
import trimesh

from ._checks import as_int, as_points, as_positive, as_tensor, check_finite
from .camera import check_depth, check_intrinsics, check_pose

_RAY_CHUNK = 8  # sample pairs evaluated together per ray in each step of the march


def empty_volume(shape, dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """An unobserved volume: TSDF 1, weight 0."""
    shape = tuple(as_int(s, "shape", low=2) for s in shape)
    if len(shape) != 3:
        raise ValueError(f"shape must have three entries (X, Y, Z), got {shape}")
    return (torch.ones(shape, dtype=dtype, device=device), torch.zeros(shape, dtype=dtype, device=device))


def finite_range(x: torch.Tensor, name: str) -> tuple[float, float]:
    """(min, max) of a tensor in one pass (NaN and inf reach the extremes, so both are finite exactly
    when every element is); a non-finite one re-scans to name the first bad element and raises."""
    lo, hi = (float(e) for e in torch.aminmax(x.detach()))
    if not (math.isfinite(lo) and math.isfinite(hi)):
        check_finite(x, name)
    return lo, hi


def check_volume_shape(volume, name: str, channels: bool = False) -> torch.Tensor:
    vol = as_tensor(volume, name)
    if vol.dim() != (4 if channels else 3) or min(vol.shape[:3]) < 2:
        want = "(X, Y, Z, C)" if channels else "(X, Y, Z)"
        raise ValueError(f"{name} must have shape {want} with sides >= 2, got {tuple(vol.shape)}")
    return vol


def check_volume(volume, name: str, channels: bool = False) -> torch.Tensor:
    """A finite floating `(X, Y, Z)` (or `(X, Y, Z, C)`) tensor with every side at least 2."""
    vol = check_volume_shape(volume, name, channels)
    finite_range(vol, name)
    return vol


def check_tsdf(tsdf, weight) -> tuple[torch.Tensor, torch.Tensor]:
    tsdf = check_volume_shape(tsdf, "tsdf")
    t_lo, t_hi = finite_range(tsdf, "tsdf")
    weight = check_volume_shape(weight, "weight")
    w_lo, _ = finite_range(weight, "weight")
    if weight.shape != tsdf.shape:
        raise ValueError(f"weight has shape {tuple(weight.shape)} but tsdf has {tuple(tsdf.shape)}; they must match")
    if weight.dtype != tsdf.dtype or weight.device != tsdf.device:
        raise ValueError(f"weight ({weight.dtype}, {weight.device}) must match tsdf ({tsdf.dtype}, {tsdf.device})")
    if t_lo < -1 or t_hi > 1:
        raise ValueError(f"tsdf must be normalised to [-1, 1], got values up to {max(-t_lo, t_hi):.6g} in magnitude")
    if w_lo < 0:
        raise ValueError(f"weight must be >= 0, got {w_lo:.6g}")
    return tsdf, weight


def check_grid(origin, voxel_size, like: torch.Tensor) -> tuple[torch.Tensor, float]:
    o = as_tensor(np.asarray(origin, dtype=np.float64) if not isinstance(origin, torch.Tensor) else origin, "origin")
    if tuple(o.shape) != (3,):
        raise ValueError(f"origin must have shape (3,), got {tuple(o.shape)}")
    check_finite(o, "origin")
    return o.to(like.device, like.dtype), as_positive(voxel_size, "voxel_size")


def check_max_weight(max_weight) -> float:
    """A weight cap >= 1 (one frame has weight 1); inf means no cap."""
    if isinstance(max_weight, bool) or not isinstance(max_weight, (int, float, np.integer, np.floating)) \
            or not max_weight >= 1:
        raise ValueError(f"max_weight must be a number >= 1 (inf for no cap), got {max_weight!r}")
    return float(max_weight)


# --- integration -----------------------------------------------------------------------------------
#
# The update is elementwise in the voxels, so the volume can be visited in any order and pieces of it
# skipped where the outcome is known in advance. Three facts make that cheap and exact:
#
# 1. Camera coordinates are affine in the voxel index: with p = R^T (origin + vs (i, j, k) - t) and
#    M = K + 1.5 (e_0 + e_1) e_2^T, the numerators (n_u, n_v) = (M p)_{0,1} and the depth z = p_2 are
#    c_0 + i c_i + j c_j + k c_k. Per voxel they cost one broadcast add of an (X, Y) and a (Z,) table,
#    and the rounded pixel is floor(n_u / z) = floor(u + 0.5) + 1: a column of the depth map padded by
#    one pixel of "no depth" on each side, so off-image voxels need no test of their own.
# 2. "No depth" is stored as -inf in the padded map, so eta = D - z is -inf there and the single test
#    eta >= -mu (done as sign(eta + mu) >= 0, exact in IEEE arithmetic) decides every update.
# 3. Over a box of voxels z is affine, so its extremes are at corners, and (when z > 0 on the box) the
#    pixels it projects to lie in the rectangle spanned by the 8 corner projections. With the minimum
#    and maximum depth over that rectangle (a sparse table over 4x4-pixel tiles of the depth map) a
#    box is provably skipped (every voxel off-image, without depth or more than mu behind the surface),
#    free (every voxel on a measured pixel and at least mu in front of it: d = 1 exactly), or has to be
#    computed voxel by voxel. The tests use float64 bounds widened by 64 machine epsilons of the
#    volume's dtype times the magnitudes involved (depths, table sums, pixel coordinates), far more than
#    the rounding of the per-voxel arithmetic, so a culled box gets exactly what the per-voxel path
#    would have computed (tests/test_recon_properties.py checks this bit for bit).
# The validation of the inputs is one aminmax pass per volume (isfinite().all() costs 10x more).

_CHUNK = 1 << 16          # voxels per elementwise pass: the ~8 temporaries (256 KiB each) stay in the L2 cache
_CULL_BLOCK = (16, 16, 8)  # voxels per culling block (i, j, k)
_CULL_TILE = (1, 1)       # blocks per box column (i, j): boxes are 16 x 16 voxels wide, runs along k
_DEPTH_TILE = 4           # pixels per side of the depth-map tiles of the min / max tables
SKIP, FREE, FULL, BEHIND = 0, 1, 2, 3  # box kinds; BEHIND: some voxels may have z <= 0


class _Projection:
    """Voxel -> (padded pixel numerators, depth) tables of one camera, and the padded depth map."""

    def __init__(self, depth, K, T, origin, voxel_size, shape, dtype, device):
        R, t = T[:3, :3], T[:3, 3]
        M = K.clone()
        M[0, 2] += 1.5
        M[1, 2] += 1.5
        # rows: constant, per i, per j, per k; columns: n_u, n_v, z (float64)
        self.C = torch.stack([M @ (R.T @ (origin - t))] + [voxel_size * (M @ R[a]) for a in range(3)])
        ar = [torch.arange(n, dtype=torch.float64) for n in shape]
        ij = self.C[0] + ar[0][:, None, None] * self.C[1] + ar[1][None, :, None] * self.C[2]   # (X, Y, 3)
        self.ij = ij.permute(2, 0, 1).to(device, dtype).contiguous()                           # (3, X, Y)
        self.k = (ar[2][None, :] * self.C[3][:, None]).to(device, dtype).contiguous()         # (3, Z)
        height, width = depth.shape
        self.height, self.width = height, width
        padded = torch.full((height + 2, width + 2), -math.inf, dtype=dtype, device=device)
        padded[1:-1, 1:-1] = torch.where(depth > 0, depth, -math.inf)
        self.padded = padded
        self.flat = padded.reshape(-1)
        exact = 2.0 / torch.finfo(dtype).eps                  # integers below this are exact in dtype
        self.float_index = padded.numel() < exact


def _full_update(F, Wt, proj: _Projection, box, mu: float, max_weight: float, behind: bool) -> None:
    """The per-voxel update of one box of views `F`, `Wt` (written in place)."""
    (i0, i1), (j0, j1), (k0, k1) = box
    ij, kk = proj.ij[:, i0:i1, j0:j1, None], proj.k[:, None, None, k0:k1]
    z = ij[2] + kk[2]                                                         # (a, b, c) camera depth
    u = torch.add(ij[0], kk[0]).div_(z)                                       # u + 1.5
    v = torch.add(ij[1], kk[1]).div_(z)                                       # v + 1.5
    if behind:                                                                # z <= 0: read the padding
        back = z <= 0
        u.masked_fill_(back, 0.0)
        v.masked_fill_(back, 0.0)
    u.clamp_(0, proj.width + 1).floor_()                                      # padded column: 0 and W + 1 are off-image
    v.clamp_(0, proj.height + 1).floor_()
    if proj.float_index:
        pixel = torch.add(u, v, alpha=proj.width + 2).to(torch.int32)
    else:
        pixel = u.to(torch.int64).add_(v.to(torch.int64), alpha=proj.width + 2)
    eta = proj.flat.index_select(0, pixel.reshape(-1)).view_as(z).sub_(z)     # D - z; -inf without depth
    w = torch.add(eta, mu).sign_().add_(1.0).clamp_(0.0, 1.0)                  # 1 where eta >= -mu, else 0
    d = eta.div_(mu).clamp_(-2.0, 1.0)                                        # min(1, eta / mu), finite
    W1 = Wt + 1.0
    num = torch.addcmul(d, Wt, F).div_(W1)                                    # (W F + d) / (W + 1)
    torch.lerp(F, num, w, out=F)                                              # exact for w in {0, 1}
    if max_weight < math.inf:
        W1.clamp_(max=max_weight)
    torch.lerp(Wt, W1, w, out=Wt)


def _free_update(F, Wt, max_weight: float) -> None:
    """The update with d = 1 for every voxel (a box in free space in front of measured depth)."""
    W1 = Wt + 1.0
    one = torch.ones((), dtype=F.dtype, device=F.device)
    torch.div(torch.addcmul(one, Wt, F), W1, out=F)                           # same arithmetic as _full_update
    torch.clamp(W1, max=max_weight, out=Wt)


def _axis_blocks(n: int, size: int):
    """First and last voxel index of each block of `size` along an axis of `n` voxels (float64)."""
    lo = torch.arange(0, n, size, dtype=torch.float64)
    return lo, torch.clamp(lo + size - 1, max=n - 1)


def _tile_table(proj: _Projection):
    """Per-tile maximum and minimum of the padded depth map (-inf = no depth), float64 on the CPU."""
    t = _DEPTH_TILE
    p = proj.padded
    h, w = p.shape
    grid = torch.full((-(-h // t) * t, -(-w // t) * t), -math.inf, dtype=p.dtype, device=p.device)
    grid[:h, :w] = p
    hi = torch.nn.functional.max_pool2d(grid[None, None], t)[0, 0]
    lo = -torch.nn.functional.max_pool2d(-grid[None, None], t)[0, 0]
    return hi.cpu().double(), lo.cpu().double()


def _range_extremes(hi, lo, r0, r1, c0, c1):
    """Max of `hi` and min of `lo` over the inclusive tile rectangles [r0, r1] x [c0, c1] (sparse tables:
    the extremes over every 2^a x 2^b window, each level from the one below by the extreme of two
    shifted copies, and each rectangle covered by four windows)."""
    out_hi = torch.empty(r0.shape, dtype=torch.float64)
    out_lo = torch.empty(r0.shape, dtype=torch.float64)
    la = torch.floor(torch.log2((r1 - r0 + 1).double())).long()
    lb = torch.floor(torch.log2((c1 - c0 + 1).double())).long()
    level = la * 64 + lb
    rows = {0: (hi, lo)}                                                      # a -> extremes over 2^a x 1 windows
    for key in torch.unique(level).tolist():
        a, b = divmod(key, 64)
        sel = torch.nonzero(level == key).squeeze(1)
        while max(rows) < a:                                                  # 2^(a+1) rows: two 2^a windows
            m = max(rows)
            h, low = rows[m]
            rows[m + 1] = (torch.maximum(h[:-(1 << m)], h[1 << m:]), torch.minimum(low[:-(1 << m)], low[1 << m:]))
        level_hi, level_lo = rows[a]
        for j in range(b):                                                    # then 2^b columns likewise
            level_hi = torch.maximum(level_hi[:, :-(1 << j)], level_hi[:, 1 << j:])
            level_lo = torch.minimum(level_lo[:, :-(1 << j)], level_lo[:, 1 << j:])
        size = (1 << a, 1 << b)
        ra, rb = r0[sel], r1[sel] - size[0] + 1                               # two overlapping windows per axis
        ca, cb = c0[sel], c1[sel] - size[1] + 1
        out_hi[sel] = torch.stack([level_hi[ra, ca], level_hi[ra, cb], level_hi[rb, ca], level_hi[rb, cb]]).amax(0)
        out_lo[sel] = torch.stack([level_lo[ra, ca], level_lo[ra, cb], level_lo[rb, ca], level_lo[rb, cb]]).amin(0)
    return out_hi, out_lo


def _classify(proj: _Projection, shape, mu: float, eps: float) -> torch.Tensor:
    """SKIP / FREE / FULL / BEHIND for each culling block, `(nx, ny, nz)` int64 on the CPU (see above)."""
    C = proj.C
    blocks = [_axis_blocks(n, b) for n, b in zip(shape, _CULL_BLOCK)]
    # corner values of each quantity: per axis (2 corners, blocks) for n_u, n_v, z
    terms = [torch.stack([blocks[a][0], blocks[a][1]])[..., None] * C[a + 1] for a in range(3)]  # (2, n_a, 3)
    view = [(2, -1, 1, 1, 3), (2, 1, -1, 1, 3), (2, 1, 1, -1, 3)]
    corner = (C[0] + terms[0].reshape(view[0])[:, None, None] + terms[1].reshape(view[1])[None, :, None]
              + terms[2].reshape(view[2])[None, None, :])                     # (2, 2, 2, nx, ny, nz, 3)
    corner = corner.reshape(8, *corner.shape[3:])                             # (8, nx, ny, nz, 3)
    z_lo, z_hi = corner[..., 2].amin(0), corner[..., 2].amax(0)
    scale = C[0].abs() + sum((n - 1) * C[a + 1].abs() for a, n in enumerate(shape))   # bounds |table sums|: (3,)
    z_scale = float(scale[2])
    d_max = float(proj.padded.max().clamp(min=0.0))
    margin = 64 * eps * (z_scale + d_max + mu)                                # >> rounding of the per-voxel path
    kind = torch.full(z_lo.shape, FULL, dtype=torch.int64)
    kind[z_lo <= margin] = BEHIND
    kind[z_hi < -margin] = SKIP
    front = torch.nonzero(kind == FULL, as_tuple=True)
    if front[0].numel():
        c = corner[:, front[0], front[1], front[2]]                           # (8, N, 3)
        u, v = c[..., 0] / c[..., 2], c[..., 1] / c[..., 2]                   # padded, unrounded pixel (+1.5)
        # >> the float rounding of the per-voxel u, v (table entries, sums and the division)
        spread = 0.25 + 64 * eps * (torch.maximum(u.abs().amax(0), v.abs().amax(0)) + scale[:2].amax() / c[..., 2].amin(0))
        H, W = proj.height, proj.width
        c0 = torch.floor(u.amin(0) - spread).clamp(0, W + 1).long() // _DEPTH_TILE
        c1 = torch.floor(u.amax(0) + spread).clamp(0, W + 1).long() // _DEPTH_TILE
        r0 = torch.floor(v.amin(0) - spread).clamp(0, H + 1).long() // _DEPTH_TILE
        r1 = torch.floor(v.amax(0) + spread).clamp(0, H + 1).long() // _DEPTH_TILE
        d_hi, d_lo = _range_extremes(*_tile_table(proj), r0, r1, c0, c1)
        zl, zh = z_lo[front], z_hi[front]
        sub = torch.full(zl.shape, FULL, dtype=torch.int64)
        sub[(d_lo > -math.inf) & (d_lo - zh >= mu + margin)] = FREE          # on measured pixels, >= mu in front
        sub[(d_hi == -math.inf) | (zl - d_hi > mu + margin)] = SKIP          # no depth, or > mu behind all of it
        kind[front] = sub
    return kind


def _boxes(kind: torch.Tensor, shape):
    """`(kind, ((i0, i1), (j0, j1), (k0, k1)))` for the work to do: the blocks grouped into columns of
    _CULL_TILE blocks, each column cut along k into runs of layers of one kind. A layer is SKIP or
    FREE only when all its blocks are, BEHIND when any block is, FULL otherwise."""
    ti, tj = _CULL_TILE
    nx, ny, nz = kind.shape
    px, py = -(-nx // ti) * ti, -(-ny // tj) * tj
    padded = torch.full((px, py, nz), -1, dtype=torch.int64)                  # -1: outside the volume
    padded[:nx, :ny] = kind
    layers = padded.reshape(px // ti, ti, py // tj, tj, nz).permute(0, 2, 4, 1, 3).reshape(px // ti, py // tj, nz, -1)
    inside = (layers >= 0).sum(-1)
    layer = torch.full(inside.shape, FULL, dtype=torch.int64)
    layer[(layers == FREE).sum(-1) == inside] = FREE
    layer[(layers == SKIP).sum(-1) == inside] = SKIP
    layer[(layers == BEHIND).any(-1)] = BEHIND
    bi, bj, bk = _CULL_BLOCK
    X, Y, Z = shape
    out = []
    for a, b in torch.nonzero((layer != SKIP).any(-1)).tolist():
        row = layer[a, b].tolist()
        i = (a * ti * bi, min(X, (a + 1) * ti * bi))
        j = (b * tj * bj, min(Y, (b + 1) * tj * bj))
        start = 0
        for c in range(1, nz + 1):
            if c == nz or row[c] != row[start]:
                if row[start] != SKIP:
                    out.append((row[start], (i, j, (start * bk, min(Z, c * bk)))))
                start = c
    return out


def _chunks(box):
    """Split a box into pieces of at most about _CHUNK voxels (along i, then j)."""
    (i0, i1), (j0, j1), (k0, k1) = box
    plane = (j1 - j0) * (k1 - k0)
    if plane <= _CHUNK:
        step = max(1, _CHUNK // plane)
        return [((a, min(i1, a + step)), (j0, j1), (k0, k1)) for a in range(i0, i1, step)]
    step = max(1, _CHUNK // (k1 - k0))
    return [((a, a + 1), (b, min(j1, b + step)), (k0, k1)) for a in range(i0, i1) for b in range(j0, j1, step)]


def integrate_tsdf(tsdf, weight, depth, K, cam_to_world, origin, voxel_size, trunc_voxels=4, max_weight=math.inf,
                   inplace=False, cull=True):
    """KinectFusion projective update with a capped running average; returns new `(tsdf, weight)`
    (`inplace=True`: updates and returns the given tensors, as Open3D's `integrate` does).

    Same result as reference.integrate_tsdf (nearest pixel, skip off-image / no depth / z <= 0 /
    eta < -mu, d = min(1, eta / mu), weight capped). The work is done box by box (see the comment
    above): boxes provably untouched are skipped, boxes provably in free space get d = 1 without
    projecting, the rest are projected voxel by voxel in cache-sized chunks; `cull=False` projects
    every voxel (the check of the culling: same result, bit for bit)."""
    tsdf, weight = check_tsdf(tsdf, weight)
    depth, K, T, origin, voxel_size, mu, max_weight = integration_inputs(tsdf, depth, K, cam_to_world, origin,
                                                                          voxel_size, trunc_voxels, max_weight)
    for flag, name in ((inplace, "inplace"), (cull, "cull")):
        if not isinstance(flag, bool):
            raise ValueError(f"{name} must be True or False, got {flag!r}")
    if inplace and tsdf.data_ptr() == weight.data_ptr():
        raise ValueError("inplace=True needs tsdf and weight to be different tensors")
    if not inplace:
        tsdf, weight = tsdf.clone(), weight.clone()
    integrate_unchecked(tsdf, weight, depth, K, T, origin, voxel_size, mu, max_weight, cull)
    return tsdf, weight


def integration_inputs(like, depth, K, cam_to_world, origin, voxel_size, trunc_voxels, max_weight):
    """`integrate_tsdf`'s checked inputs for `integrate_unchecked`: depth in the volume's dtype, K, T and origin
    in float64 on the CPU, mu = trunc_voxels * voxel_size."""
    depth, K, T = check_depth(depth), check_intrinsics(K), check_pose(cam_to_world)
    origin, voxel_size = check_grid(origin, voxel_size, torch.zeros((), dtype=torch.float64))
    return integration_args(like, depth, K, T, origin, voxel_size, as_positive(trunc_voxels, "trunc_voxels"),
                            check_max_weight(max_weight))


def integration_args(like, depth, K, T, origin, voxel_size: float, trunc_voxels: float, max_weight: float):
    """`integration_inputs` on inputs checked already (`fast.pipeline.Reconstruction`: its depth, camera,
    pose and grid), converted the same way."""
    return (depth.to(like.device, like.dtype), K.detach().to("cpu", torch.float64),
            T.detach().to("cpu", torch.float64), origin.detach().to("cpu", torch.float64), float(voxel_size),
            trunc_voxels * voxel_size, float(max_weight))


def integrate_unchecked(tsdf, weight, depth, K, T, origin, voxel_size: float, mu: float, max_weight: float, cull: bool = True):
    """`integrate_tsdf` in place on checked inputs (K, T, origin float64 on the CPU; mu in metres);
    returns the boxes worked on, `[(kind, ((i0, i1), (j0, j1), (k0, k1)))]`: every voxel the update
    changed lies in one of them (FREE boxes: d = 1; FULL and BEHIND: projected voxel by voxel)."""
    shape = tuple(tsdf.shape)
    proj = _Projection(depth, K, T, origin, voxel_size, shape, tsdf.dtype, tsdf.device)
    mu = float(torch.tensor(mu, dtype=tsdf.dtype))                            # mu as the volume's dtype rounds it
    if cull:
        boxes = _boxes(_classify(proj, shape, mu, torch.finfo(tsdf.dtype).eps), shape)
    else:
        boxes = [(BEHIND, tuple((0, n) for n in shape))]
    with torch.no_grad():
        for kind, box in boxes:
            for (i0, i1), (j0, j1), (k0, k1) in _chunks(box):
                F, Wt = tsdf[i0:i1, j0:j1, k0:k1], weight[i0:i1, j0:j1, k0:k1]
                if kind == FREE:
                    _free_update(F, Wt, max_weight)
                else:
                    _full_update(F, Wt, proj, ((i0, i1), (j0, j1), (k0, k1)), mu, max_weight, kind == BEHIND)
    return boxes


# --- blocks: the pipeline's bookkeeping of where a volume holds anything -----------------------------

class Blocks:
    """The BLOCK^3 blocks of an `(X, Y, Z)` volume and the voxels of sets of them (flat indices).

    A set of blocks is an `(nx, ny, nz)` bool mask on the CPU. `voxels(mask)` lists each chosen block's
    BLOCK^3 voxels, block by block (`(B, BLOCK^3)`, flat indices; in a block cut by the volume's far
    faces the missing voxels repeat the block's last one along that axis, so every entry is a voxel of
    the block and elementwise work on them is well defined)."""

    def __init__(self, shape, device=None):
        self.shape = tuple(int(n) for n in shape)
        self.grid = _block_grid(self.shape)
        self.device = device
        r = torch.arange(BLOCK)
        self.local = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)  # (B^3, 3)

    def empty(self) -> torch.Tensor:
        return torch.zeros(self.grid, dtype=torch.bool)

    def of_boxes(self, boxes, kinds=None) -> torch.Tensor:
        """The blocks meeting any of `boxes` `[(kind, ((i0, i1), (j0, j1), (k0, k1)))]` (of `kinds` if given)."""
        mask = self.empty()
        for kind, ((i0, i1), (j0, j1), (k0, k1)) in boxes:
            if kinds is None or kind in kinds:
                mask[i0 // BLOCK:-(-i1 // BLOCK), j0 // BLOCK:-(-j1 // BLOCK), k0 // BLOCK:-(-k1 // BLOCK)] = True
        return mask

    def voxels(self, mask: torch.Tensor) -> torch.Tensor:
        """Flat indices `(B, BLOCK^3)` of the voxels of the chosen blocks (see the class docstring)."""
        X, Y, Z = self.shape
        b = torch.nonzero(mask)                                               # (B, 3)
        v = b[:, None] * BLOCK + self.local[None]                             # (B, B^3, 3)
        v = torch.minimum(v, torch.tensor([X - 1, Y - 1, Z - 1]))
        return ((v[..., 0] * Y + v[..., 1]) * Z + v[..., 2]).to(self.device)

    def reset(self, tsdf: torch.Tensor, weight: torch.Tensor, boxes) -> None:
        """Each box back to unobserved (TSDF 1, weight 0)."""
        for _, ((i0, i1), (j0, j1), (k0, k1)) in boxes:
            tsdf[i0:i1, j0:j1, k0:k1] = 1.0
            weight[i0:i1, j0:j1, k0:k1] = 0.0


def active_blocks(tsdf: torch.Tensor, weight: torch.Tensor, max_weight: float) -> torch.Tensor:
    """`(nx, ny, nz)` bool: the blocks holding a voxel that is not "unobserved at TSDF 1" (weight 0,
    TSDF 1) nor "free space" (TSDF 1, 0 < weight <= max_weight); slab by slab.

    Outside these blocks nothing the pipeline looks for can lie: no observed voxel with TSDF <= 0 (ray
    casting), no voxel of a truncation band, and every voxel is left unchanged by fusion with a live
    volume that did not observe it (`fast.refine._fuse_region`)."""
    X, Y, Z = tsdf.shape
    out = torch.zeros(_block_grid(tsdf.shape), dtype=torch.bool)
    for i, i0 in enumerate(range(0, X, BLOCK)):
        F, W = tsdf[i0:i0 + BLOCK], weight[i0:i0 + BLOCK]
        layer = active_voxels(F, W, max_weight).any(dim=0)                 # (Y, Z)
        out[i] = torch.nn.functional.max_pool2d(layer[None, None].to(torch.float32), BLOCK,
                                                ceil_mode=True)[0, 0].cpu() > 0
    return out


def active_voxels(F: torch.Tensor, W: torch.Tensor, max_weight: float) -> torch.Tensor:
    """Not (TSDF 1 and (weight 0 or 0 < weight <= max_weight)): see `active_blocks`."""
    return (F != 1) | (W > max_weight) | (W < 0)


# --- interpolation and gradients -------------------------------------------------------------------

def _cell(coords: torch.Tensor, shape):
    """The cell of each point: flat index of its first corner `(N,)`, lower corner `(N, 3)` int64 and the
    fractions `(N, 3)` (coordinates clamped to [0, n - 1], the last cell's corner at n - 2)."""
    X, Y, Z = shape
    size = torch.tensor([X, Y, Z], dtype=coords.dtype, device=coords.device)
    clamped = torch.minimum(torch.clamp(coords, min=0.0), size - 1)           # (N, 3)
    lower = torch.minimum(torch.floor(clamped), size - 2)
    f = clamped - lower                                                       # (N, 3) in [0, 1]
    lower = lower.long()
    return (lower[:, 0] * Y + lower[:, 1]) * Z + lower[:, 2], lower, f


_BITS = [(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)]          # corner order of every gather


def _corner_steps(shape):
    """Flat offsets of the 8 corners of a cell from its first corner, in `_BITS` order."""
    _, Y, Z = shape
    return [(a * Y + b) * Z + c for a, b, c in _BITS]


def _corner_weights(f: torch.Tensor) -> torch.Tensor:
    """Per-axis weights `(N, 8, 3)` of the 8 corners (1 - f or f)."""
    bits = torch.tensor(_BITS, dtype=f.dtype, device=f.device)               # (8, 3)
    return bits[None] * f[:, None] + (1 - bits[None]) * (1 - f[:, None])


def _interpolate(corners: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Trilinear value `(N, C)` from the corner values `(N, 8, C)` and fractions `(N, 3)`.

    The corner weights are (w_x w_y) w_z with w = 1 - f or f, the products of `_corner_weights`
    reduced in order (the same values, tests/test_recon_properties.py), formed per axis pair."""
    ft = f.T.contiguous()                                                     # (3, N): points along the last axis
    W = torch.stack([1 - ft, ft], dim=1)                                      # (3, 2, N)
    w = ((W[0][:, None, None] * W[1][None, :, None]) * W[2][None, None, :]).reshape(8, -1)
    return torch.einsum("nk,nkc->nc", w.T, corners)


def trilinear_unchecked(volume: torch.Tensor, coords: torch.Tensor, derivative: bool = False) -> torch.Tensor:
    """Trilinear value `(N, C)` (or its coordinate derivative `(N, C, 3)`) of a `(X, Y, Z, C)` volume."""
    X, Y, Z, C = volume.shape
    base, _, f = _cell(coords, (X, Y, Z))
    flat = volume.reshape(-1, C)
    corners = torch.stack([flat[base + step] for step in _corner_steps((X, Y, Z))], 1)  # (N, 8, C)
    if not derivative:
        return _interpolate(corners, f)
    size = torch.tensor([X, Y, Z], dtype=coords.dtype, device=coords.device)
    bits = torch.tensor(_BITS, dtype=coords.dtype, device=coords.device)     # (8, 3)
    w = _corner_weights(f)                                                    # (N, 8, 3) per-axis weights
    inside = ((coords >= 0) & (coords <= size - 1)).to(coords.dtype)          # (N, 3): 0 where clamped
    sign = 2 * bits - 1                                                       # (8, 3)
    out = []
    for axis in range(3):
        others = [ax for ax in range(3) if ax != axis]
        wa = sign[None, :, axis] * w[:, :, others[0]] * w[:, :, others[1]]    # (N, 8)
        out.append(torch.einsum("nk,nkc->nc", wa, corners) * inside[:, axis:axis + 1])
    return torch.stack(out, dim=-1)                                           # (N, C, 3)


def _gradient_at(phi: torch.Tensor, voxels: torch.Tensor) -> torch.Tensor:
    """`sdf_gradient_unchecked(phi)` at the voxels `(..., 3)` int64 alone, `(..., 3)`: the same central
    differences (one-sided at the border), so the same values to the bit."""
    X, Y, Z = phi.shape
    flat = phi.reshape(-1)
    n = torch.tensor([X, Y, Z], device=voxels.device)
    steps = torch.tensor([Y * Z, Z, 1], device=voxels.device)
    index = (voxels * steps).sum(dim=-1)
    out = []
    for a in range(3):
        c = voxels[..., a]
        hi = index + (c < n[a] - 1) * steps[a]                                 # c + 1, or c at the last voxel
        lo = index - (c > 0) * steps[a]                                       # c - 1, or c at the first
        diff = flat[hi] - flat[lo]
        out.append(torch.where((c > 0) & (c < n[a] - 1), 0.5 * diff, diff))
    return torch.stack(out, dim=-1)


def trilinear_with_gradient(phi: torch.Tensor, coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`trilinear_unchecked(phi, p)[:, 0]` and `trilinear_unchecked(sdf_gradient_unchecked(phi), p).T`
    at the points p = `coords.T`
    of an `(X, Y, Z)` volume, `coords` `(3, N)`: `(N,)` and `(3, N)`, without the `(X, Y, Z, 3)`
    gradient volume. Points along the last axis, so every elementwise step runs over N contiguous values.

    The gradient volume holds at voxel c, along axis a, (phi[hi] - phi[lo]) / (hi - lo) with
    lo = max(c - 1, 0), hi = min(c + 1, n - 1): the central difference, one-sided at the border. At
    the two corner layers L and L + 1 of a point's cell along a (L <= n - 2) these are
    (phi[L + 1] - phi[max(L - 1, 0)]) / den_0 and (phi[min(L + 2, n - 1)] - phi[L]) / den_1: each
    needs the 4 samples of phi on a line along a through the cell, at L - 1 .. L + 2 (clamped), for
    each of the cell's 2 x 2 positions across a. So one gather of 3 axes x 4 samples x 4 lines per
    point gives every corner value interpolation needs (the cell's own 8 values are on the lines).
    The corner values are the gradient volume's to the bit; the weighted sums run in another order,
    so the results agree to rounding (tests/test_recon_parity.py compares refine_field with the
    reference)."""
    f, L = cell_fractions(phi.shape, coords)
    return interpolate_cell_lines(f, *gather_cell_lines(phi, L))


def cell_fractions(shape, coords: torch.Tensor):
    """Fractions `(3, N)` and lower corners `L` `(3, N)` int64 of points `coords` `(3, N)` (as `trilinear_unchecked`)."""
    X, Y, Z = shape
    size = torch.tensor([[X], [Y], [Z]], dtype=coords.dtype, device=coords.device)
    clamped = torch.minimum(torch.clamp(coords, min=0.0), size - 1)           # (3, N), as trilinear_unchecked
    lower = torch.minimum(torch.floor(clamped), size - 2)
    return clamped - lower, lower.long()                                      # f in [0, 1]


def gather_cell_lines(phi: torch.Tensor, L: torch.Tensor):
    """What `trilinear_with_gradient` needs of each point's cell (lower corners `L` `(3, N)`): the
    gradient along each axis at the cell's two layers on its 4 lines, `g0`, `g1` `(3, 4, N)`, and
    phi's values on the 4 lines along x at the two layers, `(4, N)` each. Depends on the cell alone."""
    X, Y, Z = phi.shape
    dev, dt = L.device, phi.dtype
    index_dtype = torch.int32 if phi.numel() < 2 ** 31 else torch.int64
    stride = (Y * Z, Z, 1)
    base = (L[0] * stride[0] + L[1] * stride[1] + L[2]).to(index_dtype)      # (N,) the cell's first corner
    offsets = []
    for a in range(3):
        o1, o2 = [ax for ax in range(3) if ax != a]
        across = [b * stride[o1] + c * stride[o2] for b in (0, 1) for c in (0, 1)]
        offsets.append([[p * stride[a] + q for q in across] for p in (-1, 0, 1, 2)])
    offsets = torch.tensor(offsets, dtype=index_dtype, device=dev).reshape(48, 1)
    lines = (offsets + base).view(3, 4, 4, -1)                               # (axis, sample, line across, N)
    size = torch.tensor([[X], [Y], [Z]], device=dev)
    at_low = L == 0                                                           # sample L - 1 clamps to L
    at_high = L == size - 2                                                   # sample L + 2 clamps to L + 1
    steps = torch.tensor([[s] for s in stride], dtype=index_dtype, device=dev)
    lines[:, 0] += (steps * at_low)[:, None]
    lines[:, 3] -= (steps * at_high)[:, None]
    s = phi.reshape(-1).index_select(0, lines.reshape(-1)).view(3, 4, 4, -1)
    g0 = (s[:, 2] - s[:, 0]) / (2 - at_low.to(dt))[:, None]                  # (3, 4, N) gradient at layer L
    g1 = (s[:, 3] - s[:, 1]) / (2 - at_high.to(dt))[:, None]                 # at layer L + 1
    return g0, g1, s[0, 1], s[0, 2]


def interpolate_cell_lines(f, g0, g1, s1, s2):
    """phi's value `(N,)` and interpolated gradient `(3, N)` at points with fractions `f` `(3, N)` from `gather_cell_lines`."""
    w0, w1 = 1 - f, f                                                         # (3, N) weights of layers L, L + 1
    pair = torch.stack([w0, w1], dim=1)                                       # (3, 2, N)
    across = torch.stack([(pair[o1][:, None] * pair[o2][None, :]).reshape(4, -1)
                          for o1, o2 in ((1, 2), (0, 2), (0, 1))])           # (3, 4, N) weights across each axis
    grad = (across * (w0[:, None] * g0 + w1[:, None] * g1)).sum(dim=1)       # (3, N)
    value = (across[0] * (w0[0] * s1 + w1[0] * s2)).sum(dim=0)               # (N,)
    return value, grad


def _coords(coords_vox, like: torch.Tensor) -> torch.Tensor:
    return as_points(coords_vox, "coords_vox").to(like.device, like.dtype)


def _as_channels(volume) -> tuple[torch.Tensor, bool]:
    vol = as_tensor(volume, "volume")
    if vol.dim() not in (3, 4) or min(vol.shape[:3]) < 2:
        raise ValueError(f"volume must have shape (X, Y, Z) or (X, Y, Z, C) with sides >= 2, got {tuple(vol.shape)}")
    check_finite(vol, "volume")
    return (vol[..., None], True) if vol.dim() == 3 else (vol, False)


def trilinear_sample(volume, coords_vox) -> torch.Tensor:
    """Trilinear interpolation at voxel coordinates `(N, 3)`, clamped to [0, n - 1]: `(N,)` or `(N, C)`."""
    vol, scalar = _as_channels(volume)
    out = trilinear_unchecked(vol, _coords(coords_vox, vol))
    return out[:, 0] if scalar else out


def trilinear_derivative(volume, coords_vox) -> torch.Tensor:
    """Exact derivative of `trilinear_sample` with respect to the coordinates: `(N, 3)` or `(N, C, 3)`."""
    vol, scalar = _as_channels(volume)
    out = trilinear_unchecked(vol, _coords(coords_vox, vol), derivative=True)
    return out[:, 0] if scalar else out


def sdf_gradient_unchecked(phi: torch.Tensor) -> torch.Tensor:
    grad = torch.empty(phi.shape + (3,), dtype=phi.dtype, device=phi.device)  # (X, Y, Z, 3)
    for axis in range(3):
        p = phi.movedim(axis, 0)
        g = grad[..., axis].movedim(axis, 0)                                  # a view into grad
        g[1:-1] = 0.5 * (p[2:] - p[:-2])
        g[0] = p[1] - p[0]
        g[-1] = p[-1] - p[-2]
    return grad


def sdf_gradient(volume) -> torch.Tensor:
    """Central differences per voxel (one-sided at the border), `(X, Y, Z, 3)`, TSDF units per voxel."""
    return sdf_gradient_unchecked(check_volume(volume, "volume"))


# --- ray casting ------------------------------------------------------------------------------------

def pixel_rays(K: torch.Tensor, T: torch.Tensor, height: int, width: int):
    """Camera centre (3,) and unit world directions (H * W, 3) through the pixel centres, row-major."""
    v, u = torch.meshgrid(torch.arange(height, device=K.device, dtype=K.dtype),
                          torch.arange(width, device=K.device, dtype=K.dtype), indexing="ij")
    y = (v.reshape(-1) - K[1, 2]) / K[1, 1]
    x = (u.reshape(-1) - K[0, 2] - K[0, 1] * y) / K[0, 0]
    rays = torch.stack([x, y, torch.ones_like(x)], dim=1) @ T[:3, :3].T      # (H W, 3)
    return T[:3, 3], rays / rays.norm(dim=1, keepdim=True)


def raycast(tsdf, weight, K, cam_to_world, height, width, origin, voxel_size):
    """First + to - zero crossing per pixel ray (half-voxel steps, linear refinement); `(points, normals)`,
    each `(height, width, 3)` in world coordinates, NaN for misses (see reference.raycast).

    Work in proportion to the surface: each ray is marched only over the stretch where it passes
    blocks of the volume holding an observed voxel with TSDF <= 0 (`_crossing_range`; the result is
    the full march's, bit for bit), and the normals' gradient is taken at the hits' cells alone."""
    tsdf, weight = check_tsdf(tsdf, weight)
    K = check_intrinsics(K, like=tsdf)
    T = check_pose(cam_to_world, like=tsdf)
    height = as_int(height, "height", low=1)
    width = as_int(width, "width", low=1)
    origin, voxel_size = check_grid(origin, voxel_size, tsdf)
    return raycast_unchecked(tsdf, weight, K, T, height, width, origin, voxel_size, surface_blocks(tsdf, weight))


#: voxels per side of the blocks the ray casting (and the pipeline's bookkeeping) tracks
BLOCK = 8


def _block_grid(shape) -> tuple[int, int, int]:
    return tuple(-(-n // BLOCK) for n in shape)


def surface_blocks(tsdf: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """`(nx, ny, nz)` bool: the BLOCK^3 blocks holding an observed voxel (weight > 0) with TSDF <= 0,
    found one slab of BLOCK layers at a time (no volume-sized temporaries)."""
    X, Y, Z = tsdf.shape
    out = torch.zeros(_block_grid(tsdf.shape), dtype=torch.bool)
    for i, i0 in enumerate(range(0, X, BLOCK)):
        layer = ((tsdf[i0:i0 + BLOCK] <= 0) & (weight[i0:i0 + BLOCK] > 0)).any(dim=0)   # (Y, Z)
        out[i] = torch.nn.functional.max_pool2d(layer[None, None].to(torch.float32), BLOCK,
                                                ceil_mode=True)[0, 0].cpu() > 0
    return out


def raycast_unchecked(tsdf, weight, K, T, height, width, origin, voxel_size, blocks):
    """`raycast` on checked inputs; `blocks` `(nx, ny, nz)` bool (BLOCK^3 blocks) must hold every block
    with an observed voxel of TSDF <= 0 (more only costs a search)."""
    o, d = pixel_rays(K, T, height, width)
    size = torch.tensor(tsdf.shape, dtype=tsdf.dtype, device=tsdf.device)
    t_near, t_far, inside_slab = _slab(o, d, origin, origin + (size - 1) * voxel_size)
    t_near = t_near.clamp(min=0.0)
    step = 0.5 * voxel_size
    n_pairs = torch.floor((t_far - t_near) / step)                            # samples 0..n_pairs lie in the box
    n_pairs = torch.where(inside_slab, n_pairs, torch.zeros_like(n_pairs))
    # Sample pairs whose second sample cannot be <= 0 are skipped (exactly: they are never crossings).
    k_first, n_pairs = _crossing_range(_surface_cells(tsdf, weight, blocks), K, T, height, width, t_near, n_pairs,
                                       step, origin, voxel_size, o, d)
    values = tsdf.reshape(-1)
    observed = weight.reshape(-1)
    steps = torch.tensor(_corner_steps(tsdf.shape), device=tsdf.device)
    t_hit = torch.full((d.shape[0],), math.nan, dtype=tsdf.dtype, device=tsdf.device)
    active = torch.nonzero(n_pairs > k_first).squeeze(1)                      # rays still marching
    k_next = k_first[active]                                                  # each one's next pair
    n_samples = _RAY_CHUNK + 1
    offsets = torch.arange(n_samples, device=tsdf.device, dtype=tsdf.dtype)
    while active.numel():
        k = k_next[:, None] + offsets                                         # (A, S) sample numbers
        t = t_near[active, None] + k * step                                   # (A, S)
        p = (o + t[..., None] * d[active, None] - origin) / voxel_size        # (A, S, 3) voxel coords
        base, _, frac = _cell(p.reshape(-1, 3), tsdf.shape)
        at = (base[:, None] + steps).view(-1)                                 # (A S 8,) the cells' corners
        f = _interpolate(values.index_select(0, at).view(-1, 8, 1), frac)[:, 0].reshape(t.shape)  # as trilinear_unchecked
        ok = (observed.index_select(0, at).view(-1, 8).amin(dim=1) > 0).reshape(t.shape)  # all 8 observed
        pair = k[:, :-1]                                                      # pair number of (s, s + 1)
        crossing = ok[:, :-1] & ok[:, 1:] & (f[:, :-1] > 0) & (f[:, 1:] <= 0) & (pair < n_pairs[active, None])
        any_hit = crossing.any(dim=1)
        first = torch.argmax(crossing.to(torch.uint8), dim=1)                 # first True (0 if none)
        rows = torch.nonzero(any_hit).squeeze(1)
        s = first[rows]
        fa, fb = f[rows, s], f[rows, s + 1]
        t_hit[active[rows]] = t[rows, s] + step * fa / (fa - fb)
        k_next = k_next + _RAY_CHUNK
        keep = ~any_hit & (n_pairs[active] > k_next)
        active, k_next = active[keep], k_next[keep]
    points = torch.full((d.shape[0], 3), math.nan, dtype=tsdf.dtype, device=tsdf.device)
    normals = torch.full_like(points, math.nan)
    hit = torch.isfinite(t_hit)
    if bool(hit.any()):
        ph = o + t_hit[hit, None] * d[hit]
        base, lower, frac = _cell((ph - origin) / voxel_size, tsdf.shape)
        bits = torch.tensor(_BITS, device=lower.device)
        g = _interpolate(_gradient_at(tsdf, lower[:, None] + bits), frac)     # as trilinear of sdf_gradient
        norm = g.norm(dim=1, keepdim=True)
        points[hit] = ph
        normals[hit] = torch.where(norm > 1e-12, g / norm.clamp(min=1e-12), -d[hit])
    return points.reshape(height, width, 3), normals.reshape(height, width, 3)


def _slab(o, d, lo, hi):
    """Entry and exit parameters `(t_in, t_out)` `(R,)` of the rays `o + t d` through the box [lo, hi]
    (slab test; axes with d = 0 are unbounded), and whether each ray can meet the box at all."""
    nonzero = d != 0
    safe = torch.where(nonzero, d, torch.ones_like(d))
    t1, t2 = (lo - o) / safe, (hi - o) / safe                                # (R, 3)
    inf = torch.full_like(t1, math.inf)
    t_in = torch.where(nonzero, torch.minimum(t1, t2), -inf).amax(dim=1)
    t_out = torch.where(nonzero, torch.maximum(t1, t2), inf).amin(dim=1)
    return t_in, t_out, (nonzero | ((o >= lo) & (o <= hi))).all(dim=1)


#: voxels per side of the cells the ray casting splats (finer than BLOCK: the march starts nearer the surface)
_RAY_CELL = 2


def _surface_cells(tsdf, weight, blocks) -> torch.Tensor:
    """`(C, 3)` int64: the _RAY_CELL^3 cells holding an observed voxel with TSDF <= 0, found in `blocks`."""
    if not bool(blocks.any()):
        return torch.zeros((0, 3), dtype=torch.int64)
    _, Y, Z = tsdf.shape
    voxels = Blocks(tsdf.shape, tsdf.device).voxels(blocks).reshape(-1)
    surface = voxels[(tsdf.view(-1)[voxels] <= 0) & (weight.view(-1)[voxels] > 0)].cpu()
    ny, nz = -(-Y // _RAY_CELL), -(-Z // _RAY_CELL)
    cell = ((surface // (Y * Z)) // _RAY_CELL * ny + (surface // Z) % Y // _RAY_CELL) * nz + surface % Z // _RAY_CELL
    cell = torch.unique(cell)
    return torch.stack([cell // (ny * nz), (cell // nz) % ny, cell % nz], dim=1)


_GROW = 1.0 + 1.0 / 16  # voxels each side of a cell: the one-voxel reach of a cell's corners, and rounding


def _crossing_range(cells, K, T, height, width, t_near, n_pairs, step: float, origin, voxel_size: float, o, d):
    """Per ray, the sample pairs `k_first <= k < n_end` that can hold the first zero crossing.

    A pair (k, k + 1) is a crossing only if F(t_{k+1}) <= 0 with all 8 corners observed, so one of
    those corners is an observed voxel with TSDF <= 0 and the sample lies within one voxel of it:
    inside one of the `cells` (`(C, 3)` indices of _RAY_CELL^3 cells) that hold such voxels, grown by
    one voxel (and 1/16 voxel more for the rounding of the samples' positions, ~1e-5 voxel). Each grown
    cell is splatted into the image: a ray through a pixel centre meets the
    box only inside the box's projection, which lies in the rectangle of its 8 corners' projections
    (widened by a pixel; the whole image when a corner is not in front of the camera), and only at
    distances where the pixel's ray (`o + t d`, the march's own rays) passes through the box (the slab
    test in float64; for a box seen from everywhere, between its nearest and farthest points, widened
    by a voxel). Per pixel the union of its cells' intervals is bounded by their smallest start and
    largest end; pairs whose second sample lies outside (one more sample each way) are never crossings, so
    skipping them leaves the first crossing, and the sample positions `t_near + k step`, as they are:
    the result is the half-voxel march's, bit for bit, with samples only near the surface. Returns
    `(k_first, n_end)` as float tensors `(R,)`; rays meeting no block get `k_first = n_end`.
    """
    dt, dev = t_near.dtype, t_near.device
    idx = cells.to(torch.float64)                                             # (B, 3) cell indices
    camera, rays = o, d
    lo_all = torch.full((height * width,), math.inf, dtype=torch.float64)
    hi_all = torch.full((height * width,), -math.inf, dtype=torch.float64)
    if idx.shape[0]:
        Kd, Td, o = K.detach().cpu().double(), T.detach().cpu().double(), origin.detach().cpu().double()
        vs = float(voxel_size)
        lo = o + (idx * _RAY_CELL - _GROW) * vs                               # grown boxes, world (B, 3)
        hi = o + ((idx + 1) * _RAY_CELL - 1 + _GROW) * vs
        bits = torch.tensor(_BITS, dtype=torch.float64)
        corners = lo[:, None] + bits[None] * (hi - lo)[:, None]               # (B, 8, 3)
        R, t = Td[:3, :3], Td[:3, 3]
        cam = (corners - t) @ R                                               # (B, 8, 3) camera coordinates
        near = torch.linalg.norm(torch.clamp(t, lo, hi) - t, dim=1) - vs      # the box's nearest point
        far = torch.linalg.norm(corners - t, dim=2).amax(dim=1) + vs
        z = cam[..., 2]
        front = (z > 1e-9 * (1.0 + z.abs().amax())).all(dim=1)
        behind = (z <= 0).all(dim=1)                                          # rays (t >= 0) never reach it
        zs = torch.where(z > 0, z, torch.ones_like(z))
        u = (Kd[0, 0] * cam[..., 0] + Kd[0, 1] * cam[..., 1]) / zs + Kd[0, 2]
        v = Kd[1, 1] * cam[..., 1] / zs + Kd[1, 2]
        c0 = torch.floor(u.amin(1)) - 1
        c1 = torch.ceil(u.amax(1)) + 1
        r0 = torch.floor(v.amin(1)) - 1
        r1 = torch.ceil(v.amax(1)) + 1
        seen = front & (c1 >= 0) & (c0 <= width - 1) & (r1 >= 0) & (r0 <= height - 1)
        c0, c1 = c0.clamp(0, width - 1).long(), c1.clamp(0, width - 1).long()
        r0, r1 = r0.clamp(0, height - 1).long(), r1.clamp(0, height - 1).long()
        w, h = c1 - c0 + 1, r1 - r0 + 1
        large = seen & (w * h > height * width // 4)
        everywhere = (~front & ~behind) | large                               # straddling the camera plane, or big
        if bool(everywhere.any()):
            lo_all.fill_(float(near[everywhere].min()))
            hi_all.fill_(float(far[everywhere].max()))
        small = torch.nonzero(seen & ~large).squeeze(1)
        if small.numel():
            area = (w * h)[small]
            which = torch.repeat_interleave(small, area)
            local = torch.arange(int(area.sum())) - torch.repeat_interleave(torch.cumsum(area, 0) - area, area)
            pix = (r0[which] + local // w[which]) * width + c0[which] + local % w[which]
            t_in, t_out, ok = _slab(camera.detach().cpu().double(), rays.detach().cpu().double()[pix],
                                    lo[which], hi[which])
            meets = ok & (t_in <= t_out) & (t_out >= 0)
            lo_all.scatter_reduce_(0, pix[meets], t_in[meets], "amin")
            hi_all.scatter_reduce_(0, pix[meets], t_out[meets], "amax")
    lo_all, hi_all = lo_all.to(dev), hi_all.to(dev)
    miss = ~torch.isfinite(lo_all)
    t_lo = torch.where(miss, torch.zeros_like(lo_all), lo_all).to(dt)
    t_hi = torch.where(miss, torch.zeros_like(hi_all), hi_all).to(dt)
    # second sample k + 1 within [t_lo, t_hi]  <=>  k in [(t_lo - t_near) / step - 1, (t_hi - t_near) / step - 1]
    k_first = (torch.floor((t_lo - t_near) / step) - 2).clamp(min=0.0)
    k_end = torch.floor((t_hi - t_near) / step) + 2
    k_first = torch.where(miss, n_pairs, torch.minimum(k_first, n_pairs))
    return k_first, torch.minimum(n_pairs, torch.where(miss, n_pairs, k_end))


# --- meshes -----------------------------------------------------------------------------------------

def extract_mesh(tsdf, weight, origin, voxel_size) -> tuple[torch.Tensor, torch.Tensor]:
    """Marching cubes (scikit-image, Lewiner) at level 0 over fully observed cubes; `verts (V, 3)` in
    world units (dtype of `tsdf`), `faces (F, 3)` int64, normals towards positive TSDF. Runs on the CPU."""
    tsdf, weight = check_tsdf(tsdf, weight)
    origin, voxel_size = check_grid(origin, voxel_size, tsdf)
    obs = weight > 0
    cube = torch.zeros_like(obs)  # at each cube's upper corner, where scikit-image reads its mask
    X, Y, Z = obs.shape
    cube[1:, 1:, 1:] = torch.stack([obs[a:X - 1 + a, b:Y - 1 + b, c:Z - 1 + c]
                                    for a in (0, 1) for b in (0, 1) for c in (0, 1)]).all(dim=0)
    empty = (torch.zeros((0, 3), dtype=tsdf.dtype, device=tsdf.device),
             torch.zeros((0, 3), dtype=torch.int64, device=tsdf.device))
    values = tsdf[obs]  # no crossing among the observed voxels: none in an observed cube
    if values.numel() == 0 or values.min() > 0 or values.max() < 0:
        return empty
    try:
        verts, faces, _, _ = skimage.measure.marching_cubes(tsdf.detach().cpu().numpy(), level=0.0,
                                                            mask=cube.cpu().numpy(), method="lewiner",
                                                            gradient_direction="descent")  # outward normals (positive volume)
    except RuntimeError:  # no crossing inside the observed cubes
        return empty
    verts = torch.from_numpy(verts.astype(np.float64)).to(tsdf.device, tsdf.dtype)
    return origin + verts * voxel_size, torch.from_numpy(faces.astype(np.int64)).to(tsdf.device)


def mesh_error(verts, faces, gt_verts, gt_faces) -> dict:
    """Vertex-to-surface distances (exact point-triangle, via trimesh on the CPU): mean, median, rmse,
    and the symmetric mean of both directions. Same as reference.mesh_error."""
    arrays = []
    for x, name in ((verts, "verts"), (gt_verts, "gt_verts")):
        t = as_tensor(x, name)
        if t.dim() != 2 or t.shape[1] != 3 or t.shape[0] == 0:
            raise ValueError(f"{name} must have shape (V, 3) with V > 0, got {tuple(t.shape)}")
        check_finite(t, name)
        arrays.append(t.detach().cpu().double().numpy())
    tris = []
    for f, name, n in ((faces, "faces", len(arrays[0])), (gt_faces, "gt_faces", len(arrays[1]))):
        f = torch.as_tensor(f)
        if f.is_floating_point() or f.dim() != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise ValueError(f"{name} must be a non-empty (F, 3) integer tensor, got {f.dtype}, {tuple(f.shape)}")
        if f.min() < 0 or f.max() >= n:
            raise ValueError(f"{name} indexes vertices outside [0, {n})")
        tris.append(f.cpu().numpy())
    mesh = trimesh.Trimesh(arrays[0], tris[0], process=False)
    gt_mesh = trimesh.Trimesh(arrays[1], tris[1], process=False)
    _, d_rec, _ = trimesh.proximity.closest_point(gt_mesh, arrays[0])
    _, d_gt, _ = trimesh.proximity.closest_point(mesh, arrays[1])
    return {"mean": float(np.mean(d_rec)), "median": float(np.median(d_rec)),
            "rmse": float(np.sqrt(np.mean(d_rec ** 2))),
            "symmetric_mean": float(0.5 * (np.mean(d_rec) + np.mean(d_gt)))}
