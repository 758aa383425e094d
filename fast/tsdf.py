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

_RAY_CHUNK = 16  # ray-marching samples evaluated together per ray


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
    """`check_volume` without the finiteness pass: a floating `(X, Y, Z)` (or `(X, Y, Z, C)`) tensor
    with every side at least 2, for callers that check the values themselves."""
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
    """Max of `hi` and min of `lo` over the inclusive tile rectangles [r0, r1] x [c0, c1] (sparse tables)."""
    out_hi = torch.empty(r0.shape, dtype=torch.float64)
    out_lo = torch.empty(r0.shape, dtype=torch.float64)
    la = torch.floor(torch.log2((r1 - r0 + 1).double())).long()
    lb = torch.floor(torch.log2((c1 - c0 + 1).double())).long()
    pool = torch.nn.functional.max_pool2d
    level = la * 64 + lb
    for key in torch.unique(level).tolist():
        a, b = divmod(key, 64)
        sel = torch.nonzero(level == key).squeeze(1)
        size = (1 << a, 1 << b)
        level_hi = pool(hi[None, None], size, stride=1)[0, 0]                 # max over each 2^a x 2^b window
        level_lo = -pool(-lo[None, None], size, stride=1)[0, 0]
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
    depth = check_depth(depth).to(tsdf.device, tsdf.dtype)
    K = check_intrinsics(K).detach().to("cpu", torch.float64)
    T = check_pose(cam_to_world).detach().to("cpu", torch.float64)
    origin, voxel_size = check_grid(origin, voxel_size, torch.zeros((), dtype=torch.float64))
    mu = as_positive(trunc_voxels, "trunc_voxels") * voxel_size
    max_weight = check_max_weight(max_weight)
    for flag, name in ((inplace, "inplace"), (cull, "cull")):
        if not isinstance(flag, bool):
            raise ValueError(f"{name} must be True or False, got {flag!r}")
    if inplace and tsdf.data_ptr() == weight.data_ptr():
        raise ValueError("inplace=True needs tsdf and weight to be different tensors")
    if not inplace:
        tsdf, weight = tsdf.clone(), weight.clone()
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
    return tsdf, weight


# --- interpolation and gradients -------------------------------------------------------------------

def trilinear_unchecked(volume: torch.Tensor, coords: torch.Tensor, derivative: bool = False) -> torch.Tensor:
    """Trilinear value `(N, C)` (or its coordinate derivative `(N, C, 3)`) of a `(X, Y, Z, C)` volume at
    voxel coordinates `(N, 3)` clamped into it: `trilinear_sample` / `trilinear_derivative` on
    checked tensors of one dtype and device."""
    X, Y, Z, C = volume.shape
    size = torch.tensor([X, Y, Z], dtype=coords.dtype, device=coords.device)
    clamped = torch.minimum(torch.clamp(coords, min=0.0), size - 1)           # (N, 3)
    lower = torch.minimum(torch.floor(clamped), size - 2)
    f = clamped - lower                                                       # (N, 3) in [0, 1]
    lower = lower.long()
    flat = volume.reshape(-1, C)
    base = (lower[:, 0] * Y + lower[:, 1]) * Z + lower[:, 2]                  # (N,)
    corners = torch.stack([flat[base + (a * Y + b) * Z + c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], 1)  # (N, 8, C)
    bits = torch.tensor([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)],
                        dtype=coords.dtype, device=coords.device)             # (8, 3)
    w = bits[None] * f[:, None] + (1 - bits[None]) * (1 - f[:, None])         # (N, 8, 3) per-axis weights
    if not derivative:
        return torch.einsum("nk,nkc->nc", w.prod(dim=2), corners)
    inside = ((coords >= 0) & (coords <= size - 1)).to(coords.dtype)          # (N, 3): 0 where clamped
    sign = 2 * bits - 1                                                       # (8, 3)
    out = []
    for axis in range(3):
        others = [ax for ax in range(3) if ax != axis]
        wa = sign[None, :, axis] * w[:, :, others[0]] * w[:, :, others[1]]    # (N, 8)
        out.append(torch.einsum("nk,nkc->nc", wa, corners) * inside[:, axis:axis + 1])
    return torch.stack(out, dim=-1)                                           # (N, C, 3)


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
    X, Y, Z = phi.shape
    dev, dt = coords.device, coords.dtype
    size = torch.tensor([[X], [Y], [Z]], dtype=dt, device=dev)
    clamped = torch.minimum(torch.clamp(coords, min=0.0), size - 1)           # (3, N), as trilinear_unchecked
    lower = torch.minimum(torch.floor(clamped), size - 2)
    f = clamped - lower                                                       # (3, N) in [0, 1]
    L = lower.long()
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
    at_low = L == 0                                                           # sample L - 1 clamps to L
    at_high = L == size.long() - 2                                            # sample L + 2 clamps to L + 1
    steps = torch.tensor([[s] for s in stride], dtype=index_dtype, device=dev)
    lines[:, 0] += (steps * at_low)[:, None]
    lines[:, 3] -= (steps * at_high)[:, None]
    s = phi.reshape(-1).index_select(0, lines.reshape(-1)).view(3, 4, 4, -1)
    g0 = (s[:, 2] - s[:, 0]) / (2 - at_low.to(dt))[:, None]                  # (3, 4, N) gradient at layer L
    g1 = (s[:, 3] - s[:, 1]) / (2 - at_high.to(dt))[:, None]                 # at layer L + 1
    w0, w1 = 1 - f, f                                                         # (3, N) weights of layers L, L + 1
    pair = torch.stack([w0, w1], dim=1)                                       # (3, 2, N)
    across = torch.stack([(pair[o1][:, None] * pair[o2][None, :]).reshape(4, -1)
                          for o1, o2 in ((1, 2), (0, 2), (0, 1))])           # (3, 4, N) weights across each axis
    grad = (across * (w0[:, None] * g0 + w1[:, None] * g1)).sum(dim=1)       # (3, N)
    value = (across[0] * (w0[0] * s[0, 1] + w1[0] * s[0, 2])).sum(dim=0)     # (N,)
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
    """`sdf_gradient` of a checked `(X, Y, Z)` volume (`check_volume`), without the checks."""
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
    each `(height, width, 3)` in world coordinates, NaN for misses (see reference.raycast)."""
    tsdf, weight = check_tsdf(tsdf, weight)
    K = check_intrinsics(K, like=tsdf)
    T = check_pose(cam_to_world, like=tsdf)
    height = as_int(height, "height", low=1)
    width = as_int(width, "width", low=1)
    origin, voxel_size = check_grid(origin, voxel_size, tsdf)
    o, d = pixel_rays(K, T, height, width)
    size = torch.tensor(tsdf.shape, dtype=tsdf.dtype, device=tsdf.device)
    t_near, t_far, inside_slab = _slab(o, d, origin, origin + (size - 1) * voxel_size)
    t_near = t_near.clamp(min=0.0)
    step = 0.5 * voxel_size
    n_pairs = torch.floor((t_far - t_near) / step)                            # samples 0..n_pairs lie in the box
    n_pairs = torch.where(inside_slab, n_pairs, torch.zeros_like(n_pairs))
    # Sample pairs whose second sample cannot be <= 0 are skipped (exactly: they are never crossings).
    k_first, n_pairs = _crossing_range(tsdf, weight, o, d, t_near, n_pairs, step, origin, voxel_size)
    values = tsdf[..., None]
    observed = (weight > 0).to(tsdf.dtype)[..., None]
    t_hit = torch.full((d.shape[0],), math.nan, dtype=tsdf.dtype, device=tsdf.device)
    active = torch.nonzero(n_pairs > k_first).squeeze(1)                      # rays still marching
    start = 0
    n_samples = _RAY_CHUNK + 1
    offsets = torch.arange(n_samples, device=tsdf.device, dtype=tsdf.dtype)
    while active.numel():
        k = k_first[active, None] + (start + offsets)                         # (A, S) sample numbers
        t = t_near[active, None] + k * step                                   # (A, S)
        p = (o + t[..., None] * d[active, None] - origin) / voxel_size        # (A, S, 3) voxel coords
        flat = p.reshape(-1, 3)
        f = trilinear_unchecked(values, flat)[:, 0].reshape(t.shape)                   # (A, S)
        ok = _all_corners(observed, flat).reshape(t.shape)
        pair = k[:, :-1]                                                      # pair number of (s, s + 1)
        crossing = ok[:, :-1] & ok[:, 1:] & (f[:, :-1] > 0) & (f[:, 1:] <= 0) & (pair < n_pairs[active, None])
        any_hit = crossing.any(dim=1)
        first = torch.argmax(crossing.to(torch.uint8), dim=1)                 # first True (0 if none)
        rows = torch.nonzero(any_hit).squeeze(1)
        s = first[rows]
        fa, fb = f[rows, s], f[rows, s + 1]
        t_hit[active[rows]] = t[rows, s] + step * fa / (fa - fb)
        start += _RAY_CHUNK
        keep = ~any_hit & (n_pairs[active] > k_first[active] + start)
        active = active[keep]
    points = torch.full((d.shape[0], 3), math.nan, dtype=tsdf.dtype, device=tsdf.device)
    normals = torch.full_like(points, math.nan)
    hit = torch.isfinite(t_hit)
    if bool(hit.any()):
        ph = o + t_hit[hit, None] * d[hit]
        g = trilinear_unchecked(sdf_gradient_unchecked(tsdf), (ph - origin) / voxel_size)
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


def _crossing_range(tsdf, weight, o, d, t_near, n_pairs, step: float, origin, voxel_size: float):
    """Per ray, the sample pairs `k_first <= k < n_end` that can hold the first zero crossing.

    A pair (k, k + 1) is a crossing only if F(t_{k+1}) <= 0 with all 8 corners observed, so one of
    those corners is an observed voxel with TSDF <= 0, and the sample lies within one voxel of it:
    inside the box of such voxels grown by one voxel. Pairs whose second sample is outside that box
    (grown by another half voxel for rounding, and one more sample each way) are never crossings,
    so skipping them leaves the first crossing, and the sample positions `t_near + k step`, as they
    are: the result is the half-voxel march's, bit for bit, at a fraction of the samples when the
    surface fills a small part of the volume. Returns `(k_first, n_end)` as float tensors `(R,)`.
    """
    surface = (tsdf <= 0) & (weight > 0)
    if not bool(surface.any()):
        return torch.zeros_like(n_pairs), torch.zeros_like(n_pairs)
    idx = [torch.nonzero(surface.any(dim=tuple(b for b in range(3) if b != a))).squeeze(1) for a in range(3)]
    lo = origin + (torch.stack([i.min() for i in idx]).to(tsdf.dtype) - 1.5) * voxel_size
    hi = origin + (torch.stack([i.max() for i in idx]).to(tsdf.dtype) + 1.5) * voxel_size
    t_in, t_out, inside = _slab(o, d, lo, hi)
    # second sample k + 1 within [t_in, t_out]  <=>  k in [(t_in - t_near) / step - 1, (t_out - t_near) / step - 1]
    k_first = (torch.floor((t_in - t_near) / step) - 2).clamp(min=0.0)
    k_end = torch.floor((t_out - t_near) / step) + 2
    miss = ~inside | (t_out < t_in)
    k_first = torch.where(miss, n_pairs, k_first)
    return k_first, torch.minimum(n_pairs, torch.where(miss, n_pairs, k_end))


def _all_corners(observed: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """True where all 8 voxels around each coordinate are observed (a trilinear sample of the 0/1
    indicator equals 1 exactly when every corner with a nonzero weight is 1, so test the corners)."""
    X, Y, Z, _ = observed.shape
    size = torch.tensor([X, Y, Z], dtype=coords.dtype, device=coords.device)
    lower = torch.minimum(torch.floor(torch.minimum(coords.clamp(min=0.0), size - 1)), size - 2).long()
    flat = observed.reshape(-1)
    base = (lower[:, 0] * Y + lower[:, 1]) * Z + lower[:, 2]
    ok = torch.ones(coords.shape[0], dtype=torch.bool, device=coords.device)
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                ok &= flat[base + (a * Y + b) * Z + c] > 0
    return ok


# --- meshes -----------------------------------------------------------------------------------------

def extract_mesh(tsdf, weight, origin, voxel_size) -> tuple[torch.Tensor, torch.Tensor]:
    """Marching cubes (scikit-image, Lewiner) at level 0 over fully observed cubes; `verts (V, 3)` in
    world units (dtype of `tsdf`), `faces (F, 3)` int64, normals towards positive TSDF. Runs on the CPU."""
    tsdf, weight = check_tsdf(tsdf, weight)
    origin, voxel_size = check_grid(origin, voxel_size, tsdf)
    obs = weight > 0
    cube = torch.zeros_like(obs)
    X, Y, Z = obs.shape
    cube[:-1, :-1, :-1] = torch.stack([obs[a:X - 1 + a, b:Y - 1 + b, c:Z - 1 + c]
                                       for a in (0, 1) for b in (0, 1) for c in (0, 1)]).all(dim=0)
    empty = (torch.zeros((0, 3), dtype=tsdf.dtype, device=tsdf.device),
             torch.zeros((0, 3), dtype=torch.int64, device=tsdf.device))
    values = tsdf[cube]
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
