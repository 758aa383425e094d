r"""The paper's variational baselines in 3D: KillingFusion (Slavcheva et al. 2017) and SobolevFusion (2018).

Both evolve a vector field `u` (`(X, Y, Z, 3)`, voxel units) so that the live TSDF warped by it,
:math:`\phi_l(\mathbf x + \mathbf u)`, matches the canonical one. Every energy term below has its exact gradient
beside it (the derivative of the *discrete* energy, checked against central finite differences in
the tests), so gradient descent provably descends.

Units. KillingFusion's level-set term asks for :math:`|\nabla\phi| = 1`: a signed *distance*. The solvers
therefore run on :math:`\psi = \text{trunc\_voxels} \cdot \phi` (distances in voxels, unit gradient in the
band) with voxel-unit warps, so that step 0.1 means what it does in the papers; `refine_field`
(Eq. 6-8) descends in the same units (docs/SPECIFICATION.md, section 10). (On the normalised TSDF the
same terms need the target :math:`1 / \text{trunc\_voxels}`; `level_set_energy` takes it.)

Stopping. An update is about step x (misalignment in voxels), so a rule of "largest update < 0.1
voxel" (docs/SPECIFICATION.md, KillingFusion and SobolevFusion) would stop
after one iteration on any sub-voxel misalignment; the default `min_update` is
0.01 voxel (0.03 mm at the paper's 3 mm voxels, the order of KillingFusion's 0.1 mm), and
`iterations` caps the run (`return_info` tells which ended it).

Discretisation. The warped volumes are trilinear interpolants; the Jacobian of `u` uses forward
differences with a zero difference past the last voxel (Neumann border), whose adjoint is written out
in `_forward_diff_adjoint`.

Band (LevelSetFusion-Python's `band_union_only`, the default). The energies are sums over every
voxel, but where both volumes are truncated (:math:`|\phi| = 1`: far from any surface, or unobserved)
they carry no information about the motion. So the solvers update only the voxels of the union of
the two truncation bands,

.. math:: B = \{\mathbf x : |\phi_l(\mathbf x)| < 1 \ \vee\ |\phi_c(\mathbf x)| < 1\},

fixed when the solve starts (`solver_band`), and **hold the field at its initial value** `v0` (zeros by
default) **everywhere else**. Each step is the gradient of the whole-volume energy with respect to
the voxels of B (block coordinate descent on the same energy): for KillingFusion its value at
:math:`\mathbf x \in B` reads :math:`\mathbf u` on :math:`\mathbf x`'s stencil, B and a one-voxel shell around it,
where :math:`\mathbf u` is held; for SobolevFusion the gradient is set to 0 outside B before the
smoothing, and the smoothed gradient is applied on B only (:math:`\mathbf u \leftarrow \mathbf u - \alpha\,
[S * (\nabla E)_B]_B`, which is still a descent direction). The stopping rule's largest update runs
over B (the only voxels that move). With `band_union_only=False` every voxel is updated, the
solvers of the papers as first written here. Where they must agree, the two agree: on B when the
update is pointwise (no Killing term, `omega_k = 0`), everywhere when B is the whole volume, and after
k iterations on the voxels of B whose k-voxel neighbourhood (3k for SobolevFusion's 7^3 kernel) lies
in B (tests/test_band.py).
"""
from __future__ import annotations

import numpy as np
import scipy.ndimage

from ._checks import as_int, as_positive
from .refine import check_field, check_pair, refine_energy, voxel_grid
from .tsdf import sdf_gradient, trilinear_derivative, trilinear_sample


# --- data term --------------------------------------------------------------------------------------

def data_energy(phi_live, phi_global, u) -> float:
    r""":math:`E_{data} = \tfrac12 \sum_{\mathbf x} (\phi_l(\mathbf x + \mathbf u) - \phi_c(\mathbf x))^2` over every voxel."""
    return refine_energy(phi_live, phi_global, u)


def data_energy_grad(phi_live, phi_global, u) -> np.ndarray:
    r""":math:`\partial E_{data} / \partial \mathbf u
    = (\phi_l(\mathbf x + \mathbf u) - \phi_c(\mathbf x))\, \nabla\tilde\phi_l(\mathbf x + \mathbf u)`,

    with :math:`\nabla\tilde\phi_l` the exact gradient of the trilinear interpolant (`trilinear_derivative`).
    """
    phi_live, phi_global = check_pair(phi_live, phi_global)
    u = check_field(u, phi_live.shape, "u")
    x = (voxel_grid(phi_live.shape) + u).reshape(-1, 3)
    residual = trilinear_sample(phi_live, x) - phi_global.reshape(-1)
    return (residual[:, None] * trilinear_derivative(phi_live, x)).reshape(u.shape)


# --- Killing term -----------------------------------------------------------------------------------

def _forward_diff(f, axis: int) -> np.ndarray:
    """(D f)[i] = f[i + 1] - f[i] along `axis`, and 0 at the last index (Neumann border)."""
    f = np.moveaxis(f, axis, 0)
    d = np.zeros_like(f)
    d[:-1] = f[1:] - f[:-1]
    return np.moveaxis(d, 0, axis)


def _forward_diff_adjoint(g, axis: int) -> np.ndarray:
    """(D^T g)[i] = g[i - 1] [i >= 1] - g[i] [i <= n - 2]: the adjoint of `_forward_diff`, a backward difference."""
    g = np.moveaxis(g, axis, 0)
    out = np.zeros_like(g)
    out[1:] += g[:-1]
    out[:-1] -= g[:-1]
    return np.moveaxis(out, 0, axis)


def jacobian(u) -> np.ndarray:
    """`J[..., a, b] = D_b u_a`, `(X, Y, Z, 3, 3)`: forward differences of each component along each axis."""
    return np.stack([np.stack([_forward_diff(u[..., a], b) for b in range(3)], axis=-1) for a in range(3)], axis=-2)


def killing_energy(u, omega_k=0.5, gamma=0.1) -> float:
    r"""KillingFusion's approximately-Killing regulariser:

    .. math:: E_{Killing} = \omega_k \sum_{\mathbf x} \Big(\sum_{a,b} J_{ab}^2 + \gamma \sum_{a,b} J_{ab} J_{ba}\Big)
              = \omega_k \sum_{\mathbf x} \big(\|J_u\|_F^2 + \gamma\, \mathrm{tr}(J_u J_u)\big)

    (:math:`\gamma = 1` gives :math:`\tfrac12 \|J_u + J_u^\top\|_F^2`, an exact Killing field's energy 0).
    """
    J = jacobian(check_field(u, np.shape(u)[:3], "u"))
    return float(omega_k * (np.sum(J ** 2) + gamma * np.sum(J * np.swapaxes(J, -1, -2))))


def killing_energy_grad(u, omega_k=0.5, gamma=0.1) -> np.ndarray:
    r"""Exact gradient of `killing_energy`:

    .. math:: \frac{\partial E}{\partial u_a} = 2\omega_k \sum_b \big(D_b^\top D_b u_a + \gamma\, D_b^\top D_a u_b\big)
              \;\approx\; -2\omega_k \big(\Delta \mathbf u + \gamma \nabla (\nabla\cdot\mathbf u)\big)_a

    (:math:`D^\top` is minus a backward difference, so :math:`\sum_b D_b^\top D_b` is minus the 7-point Laplacian.)
    """
    u = check_field(u, np.shape(u)[:3], "u")
    J = jacobian(u)
    grad = np.zeros_like(u)
    for a in range(3):
        for b in range(3):
            grad[..., a] += _forward_diff_adjoint(J[..., a, b] + gamma * J[..., b, a], b)  # D_b^T (D_b u_a + g D_a u_b)
    return 2.0 * omega_k * grad


def smoothness_energy(u, omega=0.2) -> float:
    r"""SobolevFusion's motion regulariser, Tikhonov smoothing of the field:

    .. math:: E_{smooth} = \tfrac{\omega}{2} \sum_{\mathbf x} \|J_{\mathbf u}\|_F^2
              = E_{Killing}(\mathbf u;\ \omega_k = \omega / 2,\ \gamma = 0)

    (the same forward differences and border as `killing_energy`).
    """
    return killing_energy(u, 0.5 * omega, 0.0)


def smoothness_energy_grad(u, omega=0.2) -> np.ndarray:
    r"""Exact gradient of `smoothness_energy`: :math:`\omega \sum_b D_b^\top D_b \mathbf u \approx -\omega \Delta \mathbf u`."""
    return killing_energy_grad(u, 0.5 * omega, 0.0)


# --- level-set term ---------------------------------------------------------------------------------

def level_set_energy(phi_live, u, omega_s=0.2, target=1.0) -> float:
    r""":math:`E_{level} = \tfrac{\omega_s}{2} \sum_{\mathbf x} \big(|\nabla\phi_l(\mathbf x + \mathbf u)| - t\big)^2`,
    t = `target`.

    :math:`\nabla\phi_l` is the central-difference gradient (`sdf_gradient`) interpolated trilinearly.
    """
    G, x = _level_set_inputs(phi_live, u)
    norm = np.linalg.norm(trilinear_sample(G, x), axis=1)
    return float(0.5 * omega_s * np.sum((norm - target) ** 2))


def level_set_energy_grad(phi_live, u, omega_s=0.2, target=1.0) -> np.ndarray:
    r"""Exact gradient of `level_set_energy`:

    .. math:: \frac{\partial E}{\partial \mathbf u} = \omega_s \big(|\mathbf g| - t\big)\, H^\top \frac{\mathbf g}{|\mathbf g|},
              \quad \mathbf g = \nabla\phi_l(\mathbf x + \mathbf u),\ H = \partial \mathbf g / \partial \mathbf x

    with H the exact derivative of the interpolated gradient field (a Hessian); 0 where g = 0.
    """
    G, x = _level_set_inputs(phi_live, u)
    g = trilinear_sample(G, x)                      # (N, 3)
    H = trilinear_derivative(G, x)                  # (N, 3 components, 3 axes)
    norm = np.linalg.norm(g, axis=1)
    scale = np.where(norm > 1e-12, omega_s * (norm - target) / np.maximum(norm, 1e-12), 0.0)
    return (scale[:, None] * np.einsum("nca,nc->na", H, g)).reshape(np.shape(u))


def _level_set_inputs(phi_live, u):
    G = sdf_gradient(phi_live)
    u = check_field(u, G.shape[:3], "u")
    return G, (voxel_grid(G.shape[:3]) + u).reshape(-1, 3)


# --- solvers ----------------------------------------------------------------------------------------

def solver_band(phi_live, phi_global) -> np.ndarray:
    r"""The voxels the solvers update: the union of the two truncation bands (module docstring, "Band").

    .. math:: B = \{\mathbf x : |\phi_l(\mathbf x)| < 1 \ \vee\ |\phi_c(\mathbf x)| < 1\}
    """
    phi_live, phi_global = check_pair(phi_live, phi_global)
    return (np.abs(phi_live) < 1) | (np.abs(phi_global) < 1)


def _start(phi_live, phi_global, v0, trunc_voxels, iterations, step, min_update, band_union_only):
    phi_live, phi_global = check_pair(phi_live, phi_global)
    u = np.zeros(phi_live.shape + (3,)) if v0 is None else check_field(v0, phi_live.shape, "v0").copy()
    s = as_positive(trunc_voxels, "trunc_voxels")
    if not isinstance(band_union_only, bool):
        raise ValueError(f"band_union_only must be True or False, got {band_union_only!r}")
    band = solver_band(phi_live, phi_global) if band_union_only else np.ones(phi_live.shape, dtype=bool)
    return (s * phi_live, s * phi_global, u, band, as_int(iterations, "iterations", low=0),
            as_positive(step, "step"), as_positive(min_update, "min_update", allow_zero=True))


def _descend(u, gradient, band, iterations, step, min_update, return_info):
    r"""u <- u - step * gradient(u) on the voxels of `band` (u held elsewhere) until the largest
    update over `band` is under `min_update` voxels.

    .. math:: \mathbf u(\mathbf x) \leftarrow \mathbf u(\mathbf x) - \alpha\, \mathbf g(\mathbf x)\ [\mathbf x \in B],
              \qquad \text{stop when } \max_{\mathbf x \in B} \alpha |\mathbf g(\mathbf x)| < \text{min\_update}

    (an empty band: nothing moves, largest update 0).
    """
    it, largest = 0, float("inf")
    for it in range(1, iterations + 1):
        update = step * gradient(u) * band[..., None]
        u = u - update
        largest = float(np.linalg.norm(update[band], axis=-1).max(initial=0.0))
        if largest < min_update:
            break
    return (u, {"iterations": it, "max_update": largest}) if return_info else u


def killing_fusion(phi_live, phi_global, v0=None, iterations=100, step=0.1, omega_k=0.5, gamma=0.1,
                   omega_s=0.2, trunc_voxels=4, min_update=0.01, return_info=False, band_union_only=True):
    r"""KillingFusion: gradient descent on :math:`E_{data} + E_{Killing} + E_{level}` (the papers' parameters:
    docs/SPECIFICATION.md, KillingFusion and SobolevFusion).

    .. math:: \mathbf u(\mathbf x) \leftarrow \mathbf u(\mathbf x) - \alpha \big(\nabla E_{data} + \nabla E_{Killing}
              + \nabla E_{level}\big)(\mathbf x), \quad \mathbf x \in B

    on the TSDFs scaled to voxel distances (module docstring), starting from `v0` (zeros by default),
    over the band B of `solver_band` with `u` held at `v0` elsewhere (every voxel with
    `band_union_only=False`); stops when the largest update over B is under `min_update` voxels or
    after `iterations`. Returns `u` (with `return_info`, also `{"iterations", "max_update"}`).
    """
    psi_l, psi_g, u, band, iterations, step, min_update = _start(phi_live, phi_global, v0, trunc_voxels,
                                                                 iterations, step, min_update, band_union_only)

    def gradient(u):
        return (data_energy_grad(psi_l, psi_g, u) + killing_energy_grad(u, omega_k, gamma)
                + level_set_energy_grad(psi_l, u, omega_s, 1.0))

    return _descend(u, gradient, band, iterations, step, min_update, return_info)


def sobolev_kernel(lam=0.1, size=7) -> np.ndarray:
    r"""SobolevFusion's kernel: the solution of :math:`(I - \lambda\Delta)\, s = \delta` on a `size`^3 grid.

    7-point Laplacian, zero outside the grid (Dirichlet), normalised to sum 1 so that a constant
    gradient passes unchanged (the untruncated solution sums to 1 exactly).
    """
    lam = as_positive(lam, "lam")
    size = as_int(size, "size", low=1)
    if size % 2 == 0:
        raise ValueError(f"size must be odd (the kernel is centred), got {size}")
    n = size ** 3
    index = np.arange(n).reshape(size, size, size)
    A = np.eye(n) * (1.0 + 6.0 * lam)  # I - lam * (sum of neighbours - 6 * centre)
    for axis in range(3):
        for shift in (-1, 1):
            a = np.moveaxis(index, axis, 0)
            here, there = (a[1:], a[:-1]) if shift == -1 else (a[:-1], a[1:])
            A[here.ravel(), there.ravel()] -= lam
    delta = np.zeros(n)
    delta[n // 2] = 1.0
    s = np.linalg.solve(A, delta).reshape(size, size, size)
    return s / s.sum()


def sobolev_fusion(phi_live, phi_global, v0=None, iterations=100, step=0.1, omega_smooth=0.2, lam=0.1,
                   kernel_size=7, trunc_voxels=4, min_update=0.01, return_info=False, band_union_only=True,
                   omega_s=0.0):
    r"""SobolevFusion: the Sobolev gradient flow of :math:`E_{data} + E_{smooth}` (weight 0.2, lambda 0.1).

    .. math:: \mathbf u(\mathbf x) \leftarrow \mathbf u(\mathbf x) - \alpha\, \Big(S * \big[\nabla E_{data}
              + \nabla E_{smooth} + \nabla E_{level}\big]_B\Big)(\mathbf x), \quad \mathbf x \in B,
              \qquad S = (I - \lambda\Delta)^{-1} \text{ as a } 7^3 \text{ kernel (`sobolev_kernel`)}

    :math:`E_{smooth}` is `smoothness_energy` with weight `omega_smooth`, as LevelSetFusion-Python's
    SobolevFusion minimises it (data + Tikhonov 0.2, no level-set term); `omega_s` weights
    KillingFusion's level-set term, 0 by default (`omega_smooth=0, omega_s=0.2` is this project's
    SobolevFusion before 2026-12-18). :math:`[\mathbf g]_B` is the gradient set to 0 outside the band B
    of `solver_band` (`u` held at `v0` there; B is every voxel with `band_union_only=False`). The
    convolution extends the border (nearest). Units, start and stopping as `killing_fusion`
    (docs/SPECIFICATION.md, section 10, for LevelSetFusion-Python's stopping rule).
    """
    psi_l, psi_g, u, band, iterations, step, min_update = _start(phi_live, phi_global, v0, trunc_voxels,
                                                                 iterations, step, min_update, band_union_only)
    S = sobolev_kernel(lam, kernel_size)

    def gradient(u):
        g = (data_energy_grad(psi_l, psi_g, u) + smoothness_energy_grad(u, omega_smooth)
             + level_set_energy_grad(psi_l, u, omega_s, 1.0)) * band[..., None]
        return np.stack([scipy.ndimage.convolve(g[..., a], S, mode="nearest") for a in range(3)], axis=-1)

    return _descend(u, gradient, band, iterations, step, min_update, return_info)
