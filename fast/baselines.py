"""KillingFusion and SobolevFusion in 3D, in torch (twin of reference/baselines.py; equations there).

Fields `u` are `(X, Y, Z, 3)` in voxel units; the solvers run on the TSDFs scaled to voxel distances
(`trunc_voxels * phi`) so the level-set target is 1. Each energy has its exact gradient.
"""
from __future__ import annotations

import functools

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
        fx, fy, fz = f[0], f[1], f[2]
        dz = C[:, :, :, 1] - C[:, :, :, 0]                                    # (4, 2, 2, M) along z
        cz = torch.addcmul(C[:, :, :, 0], fz, dz)                             # lerped along z
        dy = cz[:, :, 1] - cz[:, :, 0]                                        # (4, 2, M)
        cyz = torch.addcmul(cz[:, :, 0], fy, dy)
        dzy = torch.addcmul(dz[:, :, 0], fy, dz[:, :, 1] - dz[:, :, 0])       # d/dz, lerped along y
        D = torch.empty((3, 4, M), dtype=u.dtype, device=u.device)            # d/dx, d/dy, d/dz of each channel
        torch.sub(cyz[:, 1], cyz[:, 0], out=D[0])
        value = torch.addcmul(cyz[:, 0], fx, D[0])                            # (4, M): psi_l, g
        torch.addcmul(dy[:, 0], fx, dy[:, 1] - dy[:, 0], out=D[1])
        torch.addcmul(dzy[:, 0], fx, dzy[:, 1] - dzy[:, 0], out=D[2])
        g = value[1:]
        norm = (g * g).sum(dim=0).sqrt_()                                     # (M,)
        scale = torch.where(norm > 1e-12, (norm - 1.0).mul_(self.omega_s).div_(norm.clamp(min=1e-12)), 0.0)
        w = torch.empty((4, M), dtype=u.dtype, device=u.device)
        torch.sub(value[0], target.reshape(M), out=w[0])                     # residual r
        torch.mul(g, scale, out=w[1:])
        D *= w
        grad = D.sum(dim=1).masked_fill_(outside, 0.0)                        # (3, M)
        out.copy_(grad.view(3, R, Z))
        return out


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


def killing_fusion(phi_live, phi_global, v0=None, iterations=100, step=0.1, omega_k=0.5, gamma=0.1,
                   omega_s=0.2, trunc_voxels=4, min_update=0.01, return_info=False):
    """Gradient descent on data + Killing + level-set energies; stops at max update < min_update voxels.

    Per iteration: the data and level-set gradients from one fused gather (`_Sampler`), the Killing
    gradient by in-place slicing stencils (`_add_killing_grad`), all on component-major fields."""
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


def sobolev_fusion(phi_live, phi_global, v0=None, iterations=100, step=0.1, omega_s=0.2, lam=0.1,
                   kernel_size=7, trunc_voxels=4, min_update=0.01, return_info=False):
    """Sobolev gradient flow: u <- u - step * S * (grad E_data + grad E_level), S the 7^3 kernel.

    Per iteration: the gradients from the fused gather (`_Sampler`), smoothed by the kernel with the
    border extended (nearest), as FFTs (`_Smoother`)."""
    psi_l, psi_g, u, iterations, step, min_update = _start(phi_live, phi_global, v0, trunc_voxels,
                                                           iterations, step, min_update)
    sample = _Sampler(psi_l, psi_g, omega_s)
    smooth = _Smoother(sobolev_kernel(lam, kernel_size, psi_l.dtype, psi_l.device), psi_l.shape)
    g = torch.empty_like(u)

    def gradient(u, out):
        return smooth(sample(u, g), out)

    return _descend(u, gradient, iterations, step, min_update, return_info)
