"""KillingFusion and SobolevFusion in 3D, in torch (twin of reference/baselines.py; equations there).

Fields `u` are `(X, Y, Z, 3)` in voxel units; the solvers run on the TSDFs scaled to voxel distances
(`trunc_voxels * phi`) so the level-set target is 1. Each energy has its exact gradient.

Band (reference/baselines.py, "Band"; the default `band_union_only=True`): the solvers update the
voxels of B = {|phi_live| < 1 or |phi_global| < 1} and hold `u` at `v0` elsewhere. Here they also
*work* only there, so an iteration costs O(|B|), not O(volume) (`_BandSolver`): the data and
level-set gradients are evaluated at the band voxels alone, from the live TSDF's voxels around each
sample (no gradient volume is built); the Killing gradient is a fixed linear map of `u` on B and the
one-voxel shell its stencil reads (held at `v0`), gathered row by row; SobolevFusion's smoothing of
the band-restricted gradient, read on B, is a fixed sparse matrix on B. `band_union_only=False` runs
the whole-volume solver (every voxel, dense stencils and FFTs).
"""
from __future__ import annotations

import functools
import warnings

import torch
import torch.nn.functional as F

from ._checks import as_int, as_positive, as_tensor, check_finite
from .refine import check_field, check_pair, refine_energy, voxel_grid
from .tsdf import sdf_gradient_unchecked, trilinear_unchecked, check_volume


def data_energy(phi_live, phi_global, u) -> torch.Tensor:
    """0.5 * sum over all voxels of (phi_live(x + u) - phi_global(x))^2."""
    return refine_energy(phi_live, phi_global, u)


def data_energy_grad(phi_live, phi_global, u) -> torch.Tensor:
    """(phi_live(x + u) - phi_global(x)) * exact gradient of the trilinear interpolant at x + u."""
    phi_live, phi_global = check_pair(phi_live, phi_global)
    return _data_grad(phi_live, phi_global, check_field(u, phi_live, "u"))


def _data_grad(phi_live, phi_global, u):
    x = (voxel_grid(phi_live.shape, phi_live) + u).reshape(-1, 3)            # (N, 3)
    live = phi_live[..., None]
    residual = trilinear_unchecked(live, x)[:, 0] - phi_global.reshape(-1)             # (N,)
    return (residual[:, None] * trilinear_unchecked(live, x, derivative=True)[:, 0]).reshape(u.shape)


def _forward_diff(f: torch.Tensor, axis: int) -> torch.Tensor:
    """f[i + 1] - f[i] along `axis`, 0 at the last index."""
    d = torch.zeros_like(f)
    n = f.shape[axis]
    d.narrow(axis, 0, n - 1).copy_(f.narrow(axis, 1, n - 1) - f.narrow(axis, 0, n - 1))
    return d


def _forward_diff_adjoint(g: torch.Tensor, axis: int) -> torch.Tensor:
    """(D^T g)[i] = g[i - 1] [i >= 1] - g[i] [i <= n - 2]."""
    out = torch.zeros_like(g)
    n = g.shape[axis]
    out.narrow(axis, 1, n - 1).add_(g.narrow(axis, 0, n - 1))
    out.narrow(axis, 0, n - 1).sub_(g.narrow(axis, 0, n - 1))
    return out


def jacobian(u) -> torch.Tensor:
    """J[..., a, b] = D_b u_a (forward differences), `(X, Y, Z, 3, 3)`."""
    return torch.stack([torch.stack([_forward_diff(u[..., a], b) for b in range(3)], dim=-1) for a in range(3)], dim=-2)


def _check_u(u) -> torch.Tensor:
    u = as_tensor(u, "u")
    if u.dim() != 4 or u.shape[-1] != 3 or min(u.shape[:3]) < 2:
        raise ValueError(f"u must have shape (X, Y, Z, 3) with sides >= 2, got {tuple(u.shape)}")
    check_finite(u, "u")
    return u


def killing_energy(u, omega_k=0.5, gamma=0.1) -> torch.Tensor:
    """omega_k * sum (||J||_F^2 + gamma tr(J J))."""
    J = jacobian(_check_u(u))
    return omega_k * ((J ** 2).sum() + gamma * (J * J.transpose(-1, -2)).sum())


def killing_energy_grad(u, omega_k=0.5, gamma=0.1) -> torch.Tensor:
    """2 omega_k sum_b D_b^T (D_b u_a + gamma D_a u_b) ~ -2 omega_k (Laplacian u + gamma grad div u)."""
    return _killing_grad(_check_u(u), omega_k, gamma)


def _killing_grad(u, omega_k, gamma):
    J = jacobian(u)                                                           # (X, Y, Z, 3, 3)
    grad = torch.zeros_like(u)
    for a in range(3):
        for b in range(3):
            grad[..., a] += _forward_diff_adjoint(J[..., a, b] + gamma * J[..., b, a], b)
    return 2.0 * omega_k * grad


def smoothness_energy(u, omega=0.2) -> torch.Tensor:
    """SobolevFusion's Tikhonov term omega/2 * sum ||J||_F^2 = killing_energy(u, omega / 2, gamma=0)."""
    return killing_energy(u, 0.5 * omega, 0.0)


def smoothness_energy_grad(u, omega=0.2) -> torch.Tensor:
    """omega sum_b D_b^T D_b u ~ -omega Laplacian u."""
    return killing_energy_grad(u, 0.5 * omega, 0.0)


def level_set_energy(phi_live, u, omega_s=0.2, target=1.0) -> torch.Tensor:
    """omega_s / 2 * sum (|grad phi_live(x + u)| - target)^2, central-difference gradient interpolated."""
    phi_live = check_volume(phi_live, "phi_live")
    u = check_field(u, phi_live, "u")
    x = (voxel_grid(phi_live.shape, phi_live) + u).reshape(-1, 3)
    g = trilinear_unchecked(sdf_gradient_unchecked(phi_live), x)
    return 0.5 * omega_s * ((g.norm(dim=1) - target) ** 2).sum()


def level_set_energy_grad(phi_live, u, omega_s=0.2, target=1.0) -> torch.Tensor:
    """omega_s (|g| - target) H^T g / |g| with g the interpolated gradient and H its exact derivative."""
    phi_live = check_volume(phi_live, "phi_live")
    return _level_set_grad(phi_live, sdf_gradient_unchecked(phi_live), check_field(u, phi_live, "u"), omega_s, target)


def _level_set_grad(phi_live, G, u, omega_s, target):
    x = (voxel_grid(phi_live.shape, phi_live) + u).reshape(-1, 3)            # (N, 3)
    g = trilinear_unchecked(G, x)                                                      # (N, 3)
    H = trilinear_unchecked(G, x, derivative=True)                                     # (N, 3 components, 3 axes)
    norm = g.norm(dim=1)
    scale = torch.where(norm > 1e-12, omega_s * (norm - target) / norm.clamp(min=1e-12), torch.zeros_like(norm))
    return (scale[:, None] * torch.einsum("nca,nc->na", H, g)).reshape(u.shape)


def _start(phi_live, phi_global, v0, trunc_voxels, iterations, step, min_update):
    phi_live, phi_global = check_pair(phi_live, phi_global)
    u = torch.zeros((3,) + phi_live.shape, dtype=phi_live.dtype, device=phi_live.device) if v0 is None \
        else check_field(v0, phi_live, "v0").permute(3, 0, 1, 2).contiguous()  # (3, X, Y, Z): a copy
    s = as_positive(trunc_voxels, "trunc_voxels")
    return (s * phi_live, s * phi_global, u, as_int(iterations, "iterations", low=0),
            as_positive(step, "step"), as_positive(min_update, "min_update", allow_zero=True))


def _check_flag(flag, name: str) -> bool:
    if not isinstance(flag, bool):
        raise ValueError(f"{name} must be True or False, got {flag!r}")
    return flag


def solver_band(phi_live, phi_global) -> torch.Tensor:
    """The voxels the solvers update: |phi_live| < 1 or |phi_global| < 1, `(X, Y, Z)` bool."""
    phi_live, phi_global = check_pair(phi_live, phi_global)
    return _union_band(phi_live, phi_global)


_SLAB = 1 << 18  # voxels per pass of the band test


def _union_band(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """min(|a|, |b|) < 1, slab by slab (no volume-sized temporaries)."""
    X, Y, Z = a.shape
    mask = torch.empty((X, Y, Z), dtype=torch.bool, device=a.device)
    slab = max(1, _SLAB // (Y * Z))
    for i in range(0, X, slab):
        in_union_band(a[i:i + slab], b[i:i + slab], out=mask[i:i + slab])
    return mask


def in_union_band(phi_live: torch.Tensor, phi_global: torch.Tensor, out=None) -> torch.Tensor:
    """`solver_band`'s test, min(|phi_live|, |phi_global|) < 1, elementwise on tensors of any one shape,
    unchecked: for values a caller gathered from checked volumes (`fast.pipeline.Reconstruction`)."""
    return torch.lt(torch.minimum(phi_live.abs(), phi_global.abs()), 1.0, out=out)


#: voxels per chunk of the fused data + level-set gradient (its temporaries, ~40 values per voxel, stay
#: in the L2 cache; larger chunks only add memory traffic, smaller ones Python overhead)
_CHUNK = 1 << 14


class _Sampler:
    r"""The data and level-set gradients of the solvers in one pass, on component-major fields `(3, X, Y, Z)`.

    Both terms sample at the same points :math:`\mathbf x + \mathbf u`: :math:`\psi_l` and its exact
    derivative (data term), :math:`G = \nabla\psi_l` (central differences, `sdf_gradient_unchecked`) and its exact
    derivative H (level-set term). So the four channels :math:`V = [\psi_l, G_0, G_1, G_2]` are stacked,
    `(4, X, Y, Z)`, once per solve, and per iteration one gather (int32 indices below 2^31) of the 8
    corners of each point's cell in every channel fetches all of them; the value and the three axis
    derivatives of each channel's interpolant come from lerps along z, then y, then x (the cell, the clamping and the
    `inside` mask of `fast.tsdf.trilinear_unchecked`, so the same functions; the sums run in another order, so
    they agree to rounding). With :math:`r = \psi_l(\mathbf x + \mathbf u) - \psi_g(\mathbf x)`,
    :math:`\mathbf g` the interpolated G and :math:`s = \omega_s (|\mathbf g| - 1) / |\mathbf g|`
    (0 where :math:`|\mathbf g| \le 10^{-12}`), the two gradients summed, along axis b, are

    .. math:: [\text{inside}_b]\, \big(r\, \partial_b \tilde\psi_l + s \textstyle\sum_c g_c\, \partial_b \tilde G_c\big)
              = [\text{inside}_b] \textstyle\sum_{ch} w_{ch}\, \partial_b \tilde V_{ch}, \quad w = (r, s\,\mathbf g),

    i.e. `data_energy_grad + level_set_energy_grad`. Points run in chunks of whole z-rows, about
    `_CHUNK` voxels, so that the temporaries stay in cache.
    """

    def __init__(self, psi_l, psi_g, omega_s):
        X, Y, Z = psi_l.shape
        dev, dt = psi_l.device, psi_l.dtype
        N = X * Y * Z
        self.shape = (X, Y, Z)
        self.omega_s = float(omega_s)
        self.volume = torch.cat([psi_l[None], sdf_gradient_unchecked(psi_l).permute(3, 0, 1, 2)]).reshape(-1)  # (4N,)
        self.target = psi_g.reshape(X * Y, Z)                                  # (rows, Z)
        self.index = torch.int32 if 4 * N < 2 ** 31 else torch.int64
        rows = torch.arange(X * Y, device=dev)
        self.row_i = torch.div(rows, Y, rounding_mode="floor").to(dt)[:, None]  # (rows, 1): voxel i of a z-row
        self.row_j = (rows % Y).to(dt)[:, None]                               # and its j
        self.k = torch.arange(Z, device=dev, dtype=dt)                          # (Z,)
        self.high = torch.tensor([X - 1, Y - 1, Z - 1], device=dev, dtype=dt).view(3, 1, 1)
        self.high_cell = self.high - 1                                         # last cell's first corner
        self.strides = (Y * Z, Z)
        corner = torch.tensor([a * Y * Z + b * Z + c for a in (0, 1) for b in (0, 1) for c in (0, 1)], device=dev)
        self.offsets = (N * torch.arange(4, device=dev)[:, None] + corner).to(self.index).view(4, 8, 1)
        self.rows_per_chunk = max(1, _CHUNK // Z)

    def __call__(self, u: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """Writes the data + level-set gradient at the field u `(3, X, Y, Z)` into `out` (same shape)."""
        X, Y, Z = self.shape
        u_rows, out_rows = u.view(3, X * Y, Z), out.view(3, X * Y, Z)
        for r0 in range(0, X * Y, self.rows_per_chunk):
            r1 = min(r0 + self.rows_per_chunk, X * Y)
            self._chunk(u_rows[:, r0:r1], self.target[r0:r1], self.row_i[r0:r1], self.row_j[r0:r1],
                        out_rows[:, r0:r1])
        return out

    def _chunk(self, u, target, ci, cj, out):
        R, Z = target.shape
        M = R * Z
        x = torch.empty((3, R, Z), dtype=u.dtype, device=u.device)
        torch.add(u[0], ci, out=x[0])                                         # x = voxel + u, as voxel_grid + u
        torch.add(u[1], cj, out=x[1])
        torch.add(u[2], self.k, out=x[2])
        clamped = torch.minimum(x.clamp(min=0.0), self.high)                  # (3, R, Z)
        lower = torch.minimum(torch.floor(clamped), self.high_cell)
        outside = (x != clamped).view(3, M)                                   # clamped: derivative 0 there
        f = clamped.sub_(lower).view(3, M)                                     # weights of the upper layers
        L = lower.to(self.index).view(3, M)
        base = L[0] * self.strides[0]
        base.add_(L[1], alpha=self.strides[1]).add_(L[2])                    # (M,) the cells' first corners
        C = self.volume.index_select(0, (base + self.offsets).view(-1)).view(4, 2, 2, 2, M)  # [ch, a, b, c]
        out.copy_(_combine(C, f, outside, target.reshape(M), self.omega_s).view(3, R, Z))
        return out


def _combine(C: torch.Tensor, f: torch.Tensor, outside: torch.Tensor, target: torch.Tensor, omega_s: float):
    """The data + level-set gradient `(3, M)` of M points from the 8 cell corners `C` `(4, 2, 2, 2, M)` of the
    channels [psi_l, G_0, G_1, G_2], the upper-corner weights `f` `(3, M)`, the clamped axes `outside`
    `(3, M)` and psi_g at the voxels `target` `(M,)` (`_Sampler`'s formula)."""
    M = f.shape[1]
    fx, fy, fz = f[0], f[1], f[2]
    dz = C[:, :, :, 1] - C[:, :, :, 0]                                    # (4, 2, 2, M) along z
    cz = torch.addcmul(C[:, :, :, 0], fz, dz)                             # lerped along z
    dy = cz[:, :, 1] - cz[:, :, 0]                                        # (4, 2, M)
    cyz = torch.addcmul(cz[:, :, 0], fy, dy)
    dzy = torch.addcmul(dz[:, :, 0], fy, dz[:, :, 1] - dz[:, :, 0])       # d/dz, lerped along y
    D = torch.empty((3, 4, M), dtype=f.dtype, device=f.device)            # d/dx, d/dy, d/dz of each channel
    torch.sub(cyz[:, 1], cyz[:, 0], out=D[0])
    value = torch.addcmul(cyz[:, 0], fx, D[0])                            # (4, M): psi_l, g
    torch.addcmul(dy[:, 0], fx, dy[:, 1] - dy[:, 0], out=D[1])
    torch.addcmul(dzy[:, 0], fx, dzy[:, 1] - dzy[:, 0], out=D[2])
    g = value[1:]
    norm = (g * g).sum(dim=0).sqrt_()                                     # (M,)
    scale = torch.where(norm > 1e-12, (norm - 1.0).mul_(omega_s).div_(norm.clamp(min=1e-12)), 0.0)
    w = torch.empty((4, M), dtype=f.dtype, device=f.device)
    torch.sub(value[0], target, out=w[0])                                 # residual r
    torch.mul(g, scale, out=w[1:])
    D *= w
    return D.sum(dim=1).masked_fill_(outside, 0.0)                        # (3, M)


def _add_killing_grad(u, out, omega_k, gamma, buf):
    """out += the Killing gradient at u, fields `(3, X, Y, Z)`; `buf` is `(2, X, Y, Z)` scratch.

    2 omega_k sum_b D_b^T T_ab, T_ab = D_b u_a + gamma D_a u_b, in place on slices: D_b^T T only reads
    T below the last layer along b, where D_b u_a is the forward difference (D_a u_b is 0 on its own
    last layer along a, the Neumann border). The diagonal terms need one difference each; each pair
    a < b shares J_ab = D_b u_a and J_ba = D_a u_b, held in `buf` (2 volumes instead of the 9 of J)."""
    c = 2.0 * omega_k
    for a in range(3):
        n = u.shape[1 + a]
        T = torch.sub(u[a].narrow(a, 1, n - 1), u[a].narrow(a, 0, n - 1)).mul_(c * (1.0 + gamma))
        out[a].narrow(a, 1, n - 1).add_(T)                                    # D_a^T T = T[i - 1] - T[i]
        out[a].narrow(a, 0, n - 1).sub_(T)
    for a, b in ((0, 1), (0, 2), (1, 2)):
        na, nb = u.shape[1 + a], u.shape[1 + b]
        J_ab, J_ba = buf[0], buf[1]
        torch.sub(u[a].narrow(b, 1, nb - 1), u[a].narrow(b, 0, nb - 1), out=J_ab.narrow(b, 0, nb - 1))
        J_ab.select(b, nb - 1).zero_()
        torch.sub(u[b].narrow(a, 1, na - 1), u[b].narrow(a, 0, na - 1), out=J_ba.narrow(a, 0, na - 1))
        J_ba.select(a, na - 1).zero_()
        for (i, j, n, J_ij, J_ji) in ((a, b, nb, J_ab, J_ba), (b, a, na, J_ba, J_ab)):
            T = torch.add(J_ij.narrow(j, 0, n - 1), J_ji.narrow(j, 0, n - 1), alpha=gamma).mul_(c)
            out[i].narrow(j, 1, n - 1).add_(T)                                # D_j^T T_ij
            out[i].narrow(j, 0, n - 1).sub_(T)
    return out


def _descend(u, gradient, iterations, step, min_update, return_info):
    """u <- u - step * gradient(u, out) (component-major `(3, X, Y, Z)`, in place) until the largest
    per-voxel update is under `min_update` voxels; returns u as `(X, Y, Z, 3)`."""
    it, largest = 0, float("inf")
    update = torch.empty_like(u)
    for it in range(1, iterations + 1):
        gradient(u, update)
        update *= step
        u -= update
        largest = float(update.square().sum(dim=0).max().sqrt())
        if largest < min_update:
            break
    u = u.permute(1, 2, 3, 0).contiguous()
    return (u, {"iterations": it, "max_update": largest}) if return_info else u


# --- the band solvers ---------------------------------------------------------------------------------

class _BandSolver:
    r"""The band B of one solve and the gradients on B alone, on component-major band fields `(3, M)`.

    B's voxels are kept by flat index (sorted, M of them) with their coordinates. The field lives on a
    compact array `(3, C)`: B's voxels first, then the shell S of voxels outside B that the Killing
    stencils of B read (held at `v0`; C = M + |S|).

    * Data + level-set gradient (`data_level_set`): for each band voxel the same 8 corners of the 4
      channels [psi_l, G_0, G_1, G_2] as `_Sampler` gathers from its stacked volume, here built from
      the 32 voxels of psi_l around the sample's cell (its 2 x 2 x 2 corners and the 4 x 4 faces one
      layer outside along each axis): G_a at a corner is (psi[c + e_a] - psi[c - e_a]) / 2, one-sided
      at the border, the central differences of `sdf_gradient_unchecked` to the bit; then `_combine`, the
      same formula. psi_l = s phi_live is formed on the gathered values (the same products). The
      corners are kept per band voxel and gathered again only when its sample moves to another cell
      (a step moves it a fraction of a voxel).
    * Killing gradient (`killing`): 2 omega_k sum_b D_b^T (D_b u_a + gamma D_a u_b) at a band voxel is a
      fixed combination of at most 15 values of u (its own, its 6 face neighbours and the 6 of the
      form x + e_a - e_b), the forward differences and their border rules written out per term
      (`_killing_rows`); stored as a padded row table (index, coefficient) into the compact field.
    * SobolevFusion's smoothing read on B (`smooth`): [S * g]_B for g zero outside B is a fixed
      M x M sparse matrix, S's weight for each offset k summed into the column of the voxel
      clamp(x + k) (the border extension, nearest) when that voxel is in B.
    """

    def __init__(self, shape, flat, sample, canonical, scale: float, omega_s: float):
        """`flat` `(M,)` the band's voxels (sorted flat indices), `sample(index)` the live TSDF at flat
        indices `(K,)`, `canonical` `(M,)` the canonical TSDF at the band's voxels (both unscaled)."""
        X, Y, Z = shape
        self.shape = (X, Y, Z)
        self.device, self.dtype = canonical.device, canonical.dtype
        self.flat = flat
        self.M = M = self.flat.numel()
        f = self.flat
        self.coords = torch.stack([f // (Y * Z), (f // Z) % Y, f % Z])          # (3, M) int64
        self.xf = self.coords.to(self.dtype)
        self.sample = sample
        self.scale = scale
        self.omega_s = float(omega_s)
        self.target = scale * canonical                                       # psi_g on B, (M,)
        self.index = torch.int32 if X * Y * Z < 2 ** 31 else torch.int64
        self.strides = (Y * Z, Z, 1)
        self.high = torch.tensor([[X - 1], [Y - 1], [Z - 1]], dtype=self.dtype, device=self.device)
        self.high_cell = self.high - 1
        self.last_cell = torch.tensor([[X - 2], [Y - 2], [Z - 2]], device=self.device).to(self.index)
        st = self.strides
        corner = [a * st[0] + b * st[1] + c for a in (0, 1) for b in (0, 1) for c in (0, 1)]
        faces = []
        for layer in (-1, 2):                                                 # the layers outside the cell
            for a in range(3):
                o1, o2 = [ax for ax in range(3) if ax != a]
                faces += [layer * st[a] + q1 * st[o1] + q2 * st[o2] for q1 in (0, 1) for q2 in (0, 1)]
        self.offsets = torch.tensor(corner + faces, device=self.device).to(self.index).view(32, 1)
        self.face_steps = torch.tensor(st, device=self.device).to(self.index).view(3, 1, 1)
        # the corners of each band voxel's current cell, gathered again only when its sample changes cell
        self._cells = torch.full((M,), -1, dtype=self.index, device=self.device)
        self._C = torch.empty((4, 2, 2, 2, M), dtype=self.dtype, device=self.device)

    # -- data + level set ----------------------------------------------------------------------------
    def data_level_set(self, ub: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """The data + level-set gradient at the band field `ub` `(3, M)` into `out` `(3, M)`."""
        for c0 in range(0, self.M, _CHUNK):
            c1 = min(c0 + _CHUNK, self.M)
            out[:, c0:c1] = self._chunk(ub[:, c0:c1], c0, c1)
        return out

    def _chunk(self, u, c0, c1):
        x = u + self.xf[:, c0:c1]                                             # (3, m) sample positions
        clamped = torch.minimum(x.clamp(min=0.0), self.high)
        lower = torch.minimum(torch.floor(clamped), self.high_cell)
        outside = x != clamped
        f = clamped.sub_(lower)                                               # (3, m)
        L = lower.to(self.index)
        base = L[0] * self.strides[0]
        base.add_(L[1], alpha=self.strides[1]).add_(L[2])                    # (m,) the cells' first corners
        cache = self._cells[c0:c1]
        moved = torch.nonzero(base != cache).squeeze(1)                       # cells not gathered yet
        if moved.numel():
            self._C[..., c0 + moved] = self._corners(base[moved], L[:, moved])
            cache[moved] = base[moved]
        return _combine(self._C[..., c0:c1], f, outside, self.target[c0:c1], self.omega_s)

    def _corners(self, base, L):
        """The 8 corners `(4, 2, 2, 2, m)` of [psi_l, G_0, G_1, G_2] of the cells with first corner `base`
        `(m,)` and lower indices `L` `(3, m)`."""
        m = base.numel()
        at_low, at_high = L == 0, L == self.last_cell                         # (3, m)
        idx = base + self.offsets                                             # (32, m)
        idx[8:20] += (self.face_steps * at_low[:, None]).expand(3, 4, m).reshape(12, m)   # layer -1 -> 0 at the low
        idx[20:32] -= (self.face_steps * at_high[:, None]).expand(3, 4, m).reshape(12, m)  # border, 2 -> 1 at the high
        v = self.sample(idx.view(-1)).view(32, m).mul_(self.scale)            # psi_l
        core = v[:8].view(2, 2, 2, m)
        low, high = v[8:20].view(3, 2, 2, m), v[20:32].view(3, 2, 2, m)
        den_low = 2.0 - at_low.to(self.dtype)                                 # 1 where one-sided
        den_high = 2.0 - at_high.to(self.dtype)
        channels = [core]
        for a in range(3):
            c = core.movedim(a, 0)                                            # (2, 2, 2, m): [layer along a, others]
            g0 = (c[1] - low[a]) / den_low[a]                                 # G_a at layer L
            g1 = (high[a] - c[0]) / den_high[a]                               # at layer L + 1
            channels.append(torch.stack([g0, g1]).movedim(0, a))
        return torch.stack(channels)                                          # (4, 2, 2, 2, m)

    # -- Killing -------------------------------------------------------------------------------------
    def killing_rows(self, omega_k: float, gamma: float):
        """The shell S (flat indices), the Killing gradient's rows `(cols, coefs)` `(3M, R)` into the compact
        field `(3, C)` flattened component-major, and C."""
        M = self.M
        coef, offsets = _killing_rows(self.coords, self.shape, omega_k, gamma)   # {(a, comp, offset): (M,)}
        X, Y, Z = self.shape
        n = torch.tensor([[X], [Y], [Z]], device=self.device)
        here = self.flat
        used = {}
        for (a, comp, o), c in coef.items():
            used[o] = used.get(o, torch.zeros(M, dtype=torch.bool, device=self.device)) | (c != 0)
        voxel, in_band, pos = {}, {}, {}
        for o, need in used.items():
            q = self.coords + torch.tensor(o, device=self.device).view(3, 1)
            inside = ((q >= 0) & (q < n)).all(dim=0) & need
            qf = torch.where(inside, (q[0] * Y + q[1]) * Z + q[2], here)
            p = torch.searchsorted(self.flat, qf).clamp(max=max(M - 1, 0))
            voxel[o], pos[o] = qf, p
            in_band[o] = self.flat[p] == qf if M else torch.zeros_like(inside)
        outside = [voxel[o][~in_band[o]] for o in used]
        shell = torch.unique(torch.cat(outside)) if outside else here[:0]
        C = M + shell.numel()
        compact = {o: torch.where(in_band[o], pos[o], M + torch.searchsorted(shell, voxel[o])) for o in used}
        slots = {}
        for (a, comp, o) in coef:
            slots.setdefault(a, []).append((comp, o))
        width = max((len(v) for v in slots.values()), default=0)
        cols = torch.zeros((3, width, M), dtype=torch.int64, device=self.device)
        vals = torch.zeros((3, width, M), dtype=self.dtype, device=self.device)
        for a, keys in slots.items():
            for j, (comp, o) in enumerate(keys):
                cols[a, j] = comp * C + compact[o]
                vals[a, j] = coef[(a, comp, o)].to(self.dtype)
        return (shell, cols.permute(0, 2, 1).reshape(3 * M, width).contiguous(),
                vals.permute(0, 2, 1).reshape(3 * M, width).contiguous(), C)

    # -- Sobolev -------------------------------------------------------------------------------------
    def smoothing_matrix(self, S: torch.Tensor) -> torch.Tensor:
        """[S * g]_B for g zero outside B as an `(M, M)` CSR matrix (float of the volumes).

        Row x holds S's weight for each offset k at the column of the band voxel clamp(x + k). Near the
        border several offsets clamp to one voxel; their weights are summed beforehand by folding S
        along each axis onto the offsets that stay inside (`_folded`), so every row's columns are
        distinct and already sorted (band positions follow flat indices, and x + k's flat index grows
        with k's), and the matrix is assembled without sorting."""
        M, size = self.M, S.shape[0]
        X, Y, Z = self.shape
        coords, flat = self.coords.cpu(), self.flat.cpu()
        r = size // 2
        lut = torch.full((X * Y * Z,), -1, dtype=torch.int32)                # voxel -> band position
        lut[flat] = torch.arange(M, dtype=torch.int32)
        n = torch.tensor(self.shape).view(3, 1)
        lo = torch.clamp(-coords, min=-r)                                     # (3, M) offsets that stay inside
        hi = torch.clamp(n - 1 - coords, max=r)
        key = (lo + r) * (2 * r + 1) + (hi + r)                               # per axis: which offsets survive
        key = (key[0] * (2 * r + 1) ** 2 + key[1]) * (2 * r + 1) ** 2 + key[2]
        counts = torch.zeros(M, dtype=torch.int64)
        parts = []
        for k in torch.unique(key).tolist():
            rows = torch.nonzero(key == k).squeeze(1)                         # voxels of one border class
            low, h = lo[:, rows[0]].tolist(), hi[:, rows[0]].tolist()
            weights, dflat = _folded(S.to(torch.float64), r, low, h, (Y * Z, Z, 1))
            chunk = max(1, (1 << 20) // dflat.numel())
            for m0 in range(0, rows.numel(), chunk):
                rr = rows[m0:m0 + chunk]
                pos = lut[flat[rr, None] + dflat].long()                      # (m, K') band position or -1
                keep = pos >= 0
                counts[rr] = keep.sum(dim=1)
                parts.append((rr, pos, keep, weights))
        crow = torch.zeros(M + 1, dtype=torch.int64)
        crow[1:] = torch.cumsum(counts, 0)
        col = torch.empty(int(crow[-1]), dtype=torch.int64)
        val = torch.empty(int(crow[-1]), dtype=torch.float64)
        for rr, pos, keep, weights in parts:
            slot = crow[rr, None] + torch.cumsum(keep, dim=1) - 1             # each kept entry's place in its row
            col[slot[keep]] = pos[keep]
            val[slot[keep]] = weights.expand_as(pos)[keep]
        with warnings.catch_warnings():                                       # torch: "sparse CSR is in beta"
            warnings.simplefilter("ignore")
            return torch.sparse_csr_tensor(crow, col, val.to(self.dtype), (M, M)).to(self.device)


def _folded(S: torch.Tensor, r: int, lo, hi, strides):
    """S's weights folded onto the offsets [lo_a, hi_a] per axis (those beyond summed into the end ones:
    the border extension), flattened in increasing offset order, and those offsets' flat steps."""
    W = S
    for a in range(3):
        i0, i1 = lo[a] + r, hi[a] + r                                         # kept index range along a
        W = W.movedim(a, 0)
        kept = W[i0:i1 + 1].clone()
        kept[0] += W[:i0].sum(dim=0)
        kept[-1] += W[i1 + 1:].sum(dim=0)
        W = kept.movedim(0, a)
    axes = [torch.arange(lo[a], hi[a] + 1) * strides[a] for a in range(3)]
    dflat = (axes[0][:, None, None] + axes[1][None, :, None] + axes[2][None, None, :]).reshape(1, -1)
    return W.reshape(1, -1), dflat


def _killing_rows(coords: torch.Tensor, shape, omega_k: float, gamma: float):
    """The Killing gradient at M voxels (`coords` `(3, M)`) as coefficients of u:

    grad_a(i) = 2 omega_k sum_b [T_ab(i - e_b) [i_b >= 1] - T_ab(i) [i_b <= n_b - 2]],
    T_ab(p) = (u_a(p + e_b) - u_a(p)) [p_b <= n_b - 2] + gamma (u_b(p + e_a) - u_b(p)) [p_a <= n_a - 2]

    (`_forward_diff_adjoint` of `_forward_diff`, term by term). Returns `{(a, component, offset): (M,)
    float64}`, the coefficient of u_component(i + offset) in grad_a(i) (0 where a border rule drops
    the term), and the offsets used."""
    n = list(shape)
    c = 2.0 * omega_k
    coef = {}

    def add(a, comp, offset, sel, value):
        key = (a, comp, tuple(offset))
        coef[key] = coef.get(key, 0.0) + sel.to(torch.float64) * value

    for a in range(3):
        for b in range(3):
            for sign, shift in ((1.0, -1), (-1.0, 0)):                       # T_ab(i - e_b) and -T_ab(i)
                o = [0, 0, 0]
                o[b] += shift                                                 # p = i + o
                pb = coords[b] + shift
                valid = coords[b] >= 1 if shift == -1 else coords[b] <= n[b] - 2
                ob, oa = list(o), list(o)
                ob[b] += 1
                oa[a] += 1
                forward_b = valid & (pb <= n[b] - 2)
                add(a, a, ob, forward_b, sign * c)                            # u_a(p + e_b)
                add(a, a, o, forward_b, -sign * c)                            # - u_a(p)
                forward_a = valid & (coords[a] + o[a] <= n[a] - 2)
                add(a, b, oa, forward_a, sign * gamma * c)                    # gamma u_b(p + e_a)
                add(a, b, o, forward_a, -sign * gamma * c)                    # - gamma u_b(p)
    return coef, sorted({k[2] for k in coef})


def _start_band(phi_live, phi_global, v0, trunc_voxels, iterations, step, min_update):
    """The solvers' argument checks for the band path (no volume-sized copies)."""
    phi_live, phi_global = check_pair(phi_live, phi_global)
    v0 = None if v0 is None else check_field(v0, phi_live, "v0")
    return (phi_live, phi_global, v0, as_positive(trunc_voxels, "trunc_voxels"), as_int(iterations, "iterations", low=0),
            as_positive(step, "step"), as_positive(min_update, "min_update", allow_zero=True))


def _band_field(solver: _BandSolver, v0, shell=None) -> torch.Tensor:
    """The compact field `(3, C)`: `v0` (zeros if None) at B's voxels, then at the shell's."""
    flat = solver.flat if shell is None else torch.cat([solver.flat, shell])
    if v0 is None:
        return torch.zeros((3, flat.numel()), dtype=solver.dtype, device=solver.device)
    return v0.reshape(-1, 3).index_select(0, flat).T.contiguous()


def _descend_band(u, gradient, M, iterations, step, min_update):
    """`_descend` on the band: u[:, :M] (B's voxels of the compact field) moves, the rest is held;
    the largest update runs over B (0 when B is empty)."""
    it, largest = 0, float("inf")
    ub = u[:, :M]
    update = torch.empty((3, M), dtype=u.dtype, device=u.device)
    for it in range(1, iterations + 1):
        if M:
            gradient(u, update)
        update *= step
        ub -= update
        largest = float(update.square().sum(dim=0).max().sqrt()) if M else 0.0
        if largest < min_update:
            break
    return ub, {"iterations": it, "max_update": largest}


def _problem(phi_live, phi_global, mask):
    """The band's voxels `(M,)`, a sampler of phi_live and phi_global on the band: `_BandSolver`'s inputs."""
    flat = torch.nonzero(mask.reshape(-1)).squeeze(1)
    live = phi_live.reshape(-1)
    return flat, (lambda index: live.index_select(0, index)), phi_global.reshape(-1).index_select(0, flat)


def _killing_band(shape, flat, sample, canonical, v0, iterations, step, omega_k, gamma, omega_s, scale, min_update):
    """KillingFusion on the band `flat` (`_BandSolver`'s inputs): `(u on B (M, 3), info)`."""
    solver = _BandSolver(shape, flat, sample, canonical, scale, omega_s)
    shell, cols, coefs, C = solver.killing_rows(omega_k, gamma)
    u = _band_field(solver, v0, shell)                                        # (3, C)
    M = solver.M
    flat_u = u.view(-1)

    def gradient(u, out):
        solver.data_level_set(u[:, :M], out)
        out += (flat_u.index_select(0, cols.view(-1)).view(cols.shape) * coefs).sum(dim=1).view(3, M)  # Killing
        return out

    ub, info = _descend_band(u, gradient, M, iterations, step, min_update)
    return ub.T, info


def _sobolev_band(shape, flat, sample, canonical, v0, iterations, step, omega_smooth, omega_s, lam, kernel_size, scale,
                  min_update):
    """SobolevFusion on the band `flat` (`_BandSolver`'s inputs): `(u on B (M, 3), info)`. The smoothness
    term is the Killing rows with omega_k = omega_smooth / 2, gamma = 0 (`smoothness_energy`)."""
    solver = _BandSolver(shape, flat, sample, canonical, scale, omega_s)
    P = solver.smoothing_matrix(sobolev_kernel(lam, kernel_size))
    shell, cols, coefs, C = solver.killing_rows(0.5 * omega_smooth, 0.0)
    u = _band_field(solver, v0, shell)                                        # (3, C)
    M = solver.M
    flat_u = u.view(-1)
    g = torch.empty((3, M), dtype=u.dtype, device=u.device)

    def gradient(u, out):
        solver.data_level_set(u[:, :M], g)
        g.add_((flat_u.index_select(0, cols.view(-1)).view(cols.shape) * coefs).sum(dim=1).view(3, M))  # E_smooth
        out.copy_((P @ g.T.contiguous()).T)                                   # [S * g]_B
        return out

    ub, info = _descend_band(u, gradient, M, iterations, step, min_update)
    return ub.T, info


def killing_fusion_band(shape, flat, sample, canonical, iterations=100, step=0.1, omega_k=0.5, gamma=0.1,
                         omega_s=0.2, trunc_voxels=4, min_update=0.01):
    """`killing_fusion` (band rule, v0 = 0) on a band given by its voxels and samplers (`_BandSolver`):
    `(u on B (M, 3), info)`, the same numbers as the public function on the volumes they read."""
    return _killing_band(shape, flat, sample, canonical, None, as_int(iterations, "iterations", low=0),
                         as_positive(step, "step"), omega_k, gamma, omega_s, as_positive(trunc_voxels, "trunc_voxels"),
                         as_positive(min_update, "min_update", allow_zero=True))


def sobolev_fusion_band(shape, flat, sample, canonical, iterations=100, step=0.1, omega_smooth=0.2, lam=0.1,
                        kernel_size=7, trunc_voxels=4, min_update=0.01, omega_s=0.0):
    """`sobolev_fusion` (band rule, v0 = 0) on a band given by its voxels and samplers."""
    return _sobolev_band(shape, flat, sample, canonical, None, as_int(iterations, "iterations", low=0),
                         as_positive(step, "step"), omega_smooth, omega_s, as_positive(lam, "lam"),
                         as_int(kernel_size, "kernel_size", low=1), as_positive(trunc_voxels, "trunc_voxels"),
                         as_positive(min_update, "min_update", allow_zero=True))


def _dense(flat, values, v0, like) -> torch.Tensor:
    """A field `(X, Y, Z, 3)`: `v0` (zeros if None) with `values` `(M, 3)` at the voxels `flat`."""
    out = (torch.zeros(like.shape + (3,), dtype=like.dtype, device=like.device) if v0 is None
           else v0.to(like.dtype).clone(memory_format=torch.contiguous_format))
    out.view(-1, 3).index_copy_(0, flat, values)
    return out


def killing_fusion(phi_live, phi_global, v0=None, iterations=100, step=0.1, omega_k=0.5, gamma=0.1,
                   omega_s=0.2, trunc_voxels=4, min_update=0.01, return_info=False, band_union_only=True):
    """Gradient descent on data + Killing + level-set energies; stops at max update < min_update voxels.

    `band_union_only` (default): on the band B = {|phi_live| < 1 or |phi_global| < 1} alone, `u` held
    at `v0` elsewhere, the largest update taken over B (`_BandSolver`, O(|B|) per iteration).
    Otherwise every voxel: the data and level-set gradients from one fused gather (`_Sampler`), the
    Killing gradient by in-place slicing stencils (`_add_killing_grad`), on component-major fields."""
    if _check_flag(band_union_only, "band_union_only"):
        phi_live, phi_global, v0, scale, iterations, step, min_update = _start_band(
            phi_live, phi_global, v0, trunc_voxels, iterations, step, min_update)
        flat, sample, canonical = _problem(phi_live, phi_global, _union_band(phi_live, phi_global))
        ub, info = _killing_band(phi_live.shape, flat, sample, canonical, v0, iterations, step, omega_k, gamma,
                                 omega_s, scale, min_update)
        u = _dense(flat, ub, v0, phi_live)
        return (u, info) if return_info else u
    psi_l, psi_g, u, iterations, step, min_update = _start(phi_live, phi_global, v0, trunc_voxels,
                                                           iterations, step, min_update)
    sample = _Sampler(psi_l, psi_g, omega_s)
    buf = torch.empty((2,) + tuple(u.shape[1:]), dtype=u.dtype, device=u.device)  # (2, X, Y, Z)

    def gradient(u, out):
        return _add_killing_grad(u, sample(u, out), omega_k, gamma, buf)

    return _descend(u, gradient, iterations, step, min_update, return_info)


def sobolev_kernel(lam=0.1, size=7, dtype=torch.float64, device=None) -> torch.Tensor:
    """Solution of (I - lam Laplacian) s = delta on a size^3 grid (Dirichlet), normalised to sum 1."""
    lam = as_positive(lam, "lam")
    size = as_int(size, "size", low=1)
    if size % 2 == 0:
        raise ValueError(f"size must be odd (the kernel is centred), got {size}")
    return _sobolev_kernel(lam, size).to(device=device, dtype=dtype, copy=True)


@functools.lru_cache(maxsize=8)
def _sobolev_kernel(lam: float, size: int) -> torch.Tensor:
    """`sobolev_kernel` in float64 on the CPU, solved once per (lam, size) (callers get copies)."""
    n = size ** 3
    index = torch.arange(n).reshape(size, size, size)
    A = torch.eye(n, dtype=torch.float64) * (1.0 + 6.0 * lam)
    for axis in range(3):
        a = index.movedim(axis, 0)
        A[a[1:].reshape(-1), a[:-1].reshape(-1)] -= lam
        A[a[:-1].reshape(-1), a[1:].reshape(-1)] -= lam
    delta = torch.zeros(n, dtype=torch.float64)
    delta[n // 2] = 1.0
    s = torch.linalg.solve(A, delta).reshape(size, size, size)
    return s / s.sum()


def _fft_size(n: int) -> int:
    """The smallest 5-smooth integer >= n (2^a 3^b 5^c: a fast FFT length)."""
    while True:
        m = n
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1:
            return n
        n += 1


class _Smoother:
    r"""`S * g` for fields `(3, X, Y, Z)`: the border extended (nearest) by the kernel's radius r, then the
    correlation with S (the kernel is symmetric: the same as the convolution) as a product of FFTs.

    The padded field P is zero-extended to a fast FFT length per axis; the circular correlation
    :math:`c[\mathbf i] = \sum_{\mathbf k} S[\mathbf k]\, P[\mathbf i + \mathbf k]` never wraps for the
    X x Y x Z outputs kept (:math:`\mathbf i + \mathbf k` stays inside P), so it equals the direct one
    (`F.conv3d` on the padded field) to rounding: O(log n) work per voxel instead of 7^3 products
    (S is not separable: its unfoldings have rank > 1).
    """

    def __init__(self, S, shape):
        self.shape = tuple(shape)
        self.r = S.shape[0] // 2
        self.size = [_fft_size(n + 2 * self.r) for n in shape]
        self.kernel = torch.fft.rfftn(S, s=self.size).conj()                  # correlation = conj(S^) P^

    def __call__(self, g: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        X, Y, Z = self.shape
        padded = F.pad(g[None], (self.r,) * 6, mode="replicate")[0]           # (3, X + 2r, Y + 2r, Z + 2r)
        spectrum = torch.fft.rfftn(padded, s=self.size, dim=(1, 2, 3)).mul_(self.kernel)
        return out.copy_(torch.fft.irfftn(spectrum, s=self.size, dim=(1, 2, 3))[:, :X, :Y, :Z])


def sobolev_fusion(phi_live, phi_global, v0=None, iterations=100, step=0.1, omega_smooth=0.2, lam=0.1,
                   kernel_size=7, trunc_voxels=4, min_update=0.01, return_info=False, band_union_only=True,
                   omega_s=0.0):
    """Sobolev gradient flow: u <- u - step * S * (grad E_data + grad E_smooth + grad E_level), S the 7^3
    kernel, E_smooth Tikhonov smoothing of weight `omega_smooth`, E_level of weight `omega_s`
    (`reference.sobolev_fusion`).

    `band_union_only` (default): the gradient set to 0 outside the band B, smoothed, and applied on B
    alone (`u` held at `v0` elsewhere), with the smoothing read on B a sparse matrix (`_BandSolver`).
    Otherwise every voxel: the gradients from the fused gather (`_Sampler`), smoothed by the kernel
    with the border extended (nearest), as FFTs (`_Smoother`)."""
    if _check_flag(band_union_only, "band_union_only"):
        phi_live, phi_global, v0, scale, iterations, step, min_update = _start_band(
            phi_live, phi_global, v0, trunc_voxels, iterations, step, min_update)
        lam = as_positive(lam, "lam")
        kernel_size = as_int(kernel_size, "kernel_size", low=1)
        flat, sample, canonical = _problem(phi_live, phi_global, _union_band(phi_live, phi_global))
        ub, info = _sobolev_band(phi_live.shape, flat, sample, canonical, v0, iterations, step, omega_smooth,
                                 omega_s, lam, kernel_size, scale, min_update)
        u = _dense(flat, ub, v0, phi_live)
        return (u, info) if return_info else u
    psi_l, psi_g, u, iterations, step, min_update = _start(phi_live, phi_global, v0, trunc_voxels,
                                                           iterations, step, min_update)
    sample = _Sampler(psi_l, psi_g, omega_s)
    smooth = _Smoother(sobolev_kernel(lam, kernel_size, psi_l.dtype, psi_l.device), psi_l.shape)
    g = torch.empty_like(u)
    buf = torch.empty((2,) + tuple(u.shape[1:]), dtype=u.dtype, device=u.device)  # (2, X, Y, Z)

    def gradient(u, out):
        return smooth(_add_killing_grad(u, sample(u, g), 0.5 * omega_smooth, 0.0, buf), out)  # + E_smooth

    return _descend(u, gradient, iterations, step, min_update, return_info)
