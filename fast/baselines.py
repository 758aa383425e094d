"""KillingFusion and SobolevFusion in 3D, in torch (twin of reference/baselines.py; equations there).

Fields `u` are `(X, Y, Z, 3)` in voxel units; the solvers run on the TSDFs scaled to voxel distances
(`trunc_voxels * phi`) so the level-set target is 1. Each energy has its exact gradient.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ._checks import as_int, as_positive, as_tensor, check_finite
from .refine import check_field, check_pair, refine_energy, voxel_grid
from .tsdf import _sdf_gradient, _trilinear, check_volume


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
    residual = _trilinear(live, x)[:, 0] - phi_global.reshape(-1)             # (N,)
    return (residual[:, None] * _trilinear(live, x, derivative=True)[:, 0]).reshape(u.shape)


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
    g = _trilinear(_sdf_gradient(phi_live), x)
    return 0.5 * omega_s * ((g.norm(dim=1) - target) ** 2).sum()


def level_set_energy_grad(phi_live, u, omega_s=0.2, target=1.0) -> torch.Tensor:
    """omega_s (|g| - target) H^T g / |g| with g the interpolated gradient and H its exact derivative."""
    phi_live = check_volume(phi_live, "phi_live")
    return _level_set_grad(phi_live, _sdf_gradient(phi_live), check_field(u, phi_live, "u"), omega_s, target)


def _level_set_grad(phi_live, G, u, omega_s, target):
    x = (voxel_grid(phi_live.shape, phi_live) + u).reshape(-1, 3)            # (N, 3)
    g = _trilinear(G, x)                                                      # (N, 3)
    H = _trilinear(G, x, derivative=True)                                     # (N, 3 components, 3 axes)
    norm = g.norm(dim=1)
    scale = torch.where(norm > 1e-12, omega_s * (norm - target) / norm.clamp(min=1e-12), torch.zeros_like(norm))
    return (scale[:, None] * torch.einsum("nca,nc->na", H, g)).reshape(u.shape)


def _start(phi_live, phi_global, v0, trunc_voxels, iterations, step, min_update):
    phi_live, phi_global = check_pair(phi_live, phi_global)
    u = torch.zeros(phi_live.shape + (3,), dtype=phi_live.dtype, device=phi_live.device) if v0 is None \
        else check_field(v0, phi_live, "v0").clone()
    s = as_positive(trunc_voxels, "trunc_voxels")
    return (s * phi_live, s * phi_global, u, as_int(iterations, "iterations", low=0),
            as_positive(step, "step"), as_positive(min_update, "min_update", allow_zero=True))


def _descend(u, gradient, iterations, step, min_update, return_info):
    it, largest = 0, float("inf")
    for it in range(1, iterations + 1):
        update = step * gradient(u)
        u = u - update
        largest = float(update.norm(dim=-1).max())
        if largest < min_update:
            break
    return (u, {"iterations": it, "max_update": largest}) if return_info else u


def killing_fusion(phi_live, phi_global, v0=None, iterations=100, step=0.1, omega_k=0.5, gamma=0.1,
                   omega_s=0.2, trunc_voxels=4, min_update=0.01, return_info=False):
    """Gradient descent on data + Killing + level-set energies; stops at max update < min_update voxels."""
    psi_l, psi_g, u, iterations, step, min_update = _start(phi_live, phi_global, v0, trunc_voxels,
                                                           iterations, step, min_update)
    G = _sdf_gradient(psi_l)

    def gradient(u):
        return (_data_grad(psi_l, psi_g, u) + _killing_grad(u, omega_k, gamma)
                + _level_set_grad(psi_l, G, u, omega_s, 1.0))

    return _descend(u, gradient, iterations, step, min_update, return_info)


def sobolev_kernel(lam=0.1, size=7, dtype=torch.float64, device=None) -> torch.Tensor:
    """Solution of (I - lam Laplacian) s = delta on a size^3 grid (Dirichlet), normalised to sum 1."""
    lam = as_positive(lam, "lam")
    size = as_int(size, "size", low=1)
    if size % 2 == 0:
        raise ValueError(f"size must be odd (the kernel is centred), got {size}")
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
    return (s / s.sum()).to(device=device, dtype=dtype)


def sobolev_fusion(phi_live, phi_global, v0=None, iterations=100, step=0.1, omega_s=0.2, lam=0.1,
                   kernel_size=7, trunc_voxels=4, min_update=0.01, return_info=False):
    """Sobolev gradient flow: u <- u - step * S * (grad E_data + grad E_level), S the 7^3 kernel."""
    psi_l, psi_g, u, iterations, step, min_update = _start(phi_live, phi_global, v0, trunc_voxels,
                                                           iterations, step, min_update)
    G = _sdf_gradient(psi_l)
    S = sobolev_kernel(lam, kernel_size, psi_l.dtype, psi_l.device)
    weight = S.expand(3, 1, *S.shape).contiguous()                           # (3, 1, k, k, k): one per component
    r = kernel_size // 2

    def gradient(u):
        g = _data_grad(psi_l, psi_g, u) + _level_set_grad(psi_l, G, u, omega_s, 1.0)   # (X, Y, Z, 3)
        g = F.pad(g.permute(3, 0, 1, 2)[None], (r,) * 6, mode="replicate")   # (1, 3, X + 2r, Y + 2r, Z + 2r)
        return F.conv3d(g, weight, groups=3)[0].permute(1, 2, 3, 0)           # (X, Y, Z, 3)

    return _descend(u, gradient, iterations, step, min_update, return_info)
