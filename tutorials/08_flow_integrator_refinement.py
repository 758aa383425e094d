# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     name: python3
# ---

# %% [markdown]
# # 8. The scene-flow integrator and the voxel refinement (Eq. 5-8)
#
# A scene flow lives on points; a TSDF model lives on voxels. FlowNet3D++ (Sec. 3.2) carries one
# into the other in three steps, its *scene flow integrator*:
#
# 1. warp the live cloud by the flow (Eq. 5):
#    $\mathcal X_g^{n\prime} = \{\mathbf x^n_l + v(\mathbf x^n_l)\}$;
# 2. project the warped points into a synthetic depth map $\tilde D^n$ and integrate it into an
#    empty live volume $\phi_n$ (not the warped points straight into the model: the flow only
#    knows the surface, the TSDF needs the whole truncation band);
# 3. refine a voxel field $\mathbf v$ so that $\phi_n$ resampled along it matches the model, by
#    gradient descent on
#
# $$ E(\Psi_V) = \frac12 \sum_{\mathbf x} \big(\phi_n(\mathbf x + \mathbf v) - \phi_{global}(\mathbf x)\big)^2
#    \quad (6), \qquad \mathbf v^{(k+1)} = \mathbf v^{(k)} - \alpha E'(\mathbf v^{(k)}) \quad (7), $$
#
# $$ E'(\mathbf v) = \big(\phi_n(\mathbf x + \mathbf v) - \phi_{global}(\mathbf x)\big)\, \nabla\phi_n(\mathbf x + \mathbf v)
#    \quad (8), $$
#
# with $\alpha = 0.1$ and a fixed 30 iterations (the paper's benchmark setting; the paper's range
# is 3 to 70). The paper does not say in what unit $\phi$ is measured when $\alpha = 0.1$ applies;
# descending on TSDFs in voxel distances (below) is this project's choice
# (`docs/SPECIFICATION.md`, section 10), made to match the baselines' units. The code:
# `reference.project_to_depth`, `integrate_tsdf`, `refine_energy` (Eq. 6), `refine_energy_grad`
# (Eq. 8), `refine_field` (Eq. 7), `warp_volume`.
#
# The data is a generated deforming sequence (`fast.data.sequences`: an arm bending in front of the
# Snoopy camera) whose ground-truth flow and surface are exact, so we can see what each step does to
# the error.

# %%
import numpy as np
import matplotlib.pyplot as plt
import trimesh

from _tutorial import check_quoted, pick, save, table
from fast.data.sequences import SequenceSpec, intrinsics, render_frame, rest_shape
from reference import (
    band_mask, depth_to_points, empty_volume, extract_mesh, integrate_tsdf, mesh_error, project_to_depth,
    refine_energy, refine_energy_grad, refine_field, warp_volume,
)

# %% [markdown]
# ## Canonical model and live frame
#
# Frame 0 is the rest shape: integrated alone it is the canonical model $\phi_{global}$. The live
# frame is a later one, bent. Its flow points from each live pixel's point to where that surface
# point sits in the canonical frame.

# %%
spec = SequenceSpec.from_seed("arm", "bend", frames=8, seed=0)
rest = rest_shape("arm")
rng = np.random.default_rng(0)
K = intrinsics()
canonical, live = render_frame(spec, rest, 0, rng), render_frame(spec, rest, 4, rng)
height, width = canonical["depth"].shape
gt_mesh = trimesh.Trimesh(spec.vertices(rest.vertices, 0), rest.faces, process=False)

voxel, trunc_voxels = pick(0.004, 0.008), 4
depth0 = np.where(canonical["mask"], canonical["depth"], 0.0)
depth_live = np.where(live["mask"], live["depth"], 0.0)
cloud_live = depth_to_points(depth_live, K, np.eye(4))
flow_gt = live["flow"][live["mask"]].astype(np.float64)        # (M, 3), in depth_to_points' order
both = np.concatenate([depth_to_points(depth0, K, np.eye(4)), cloud_live])
origin = both.min(axis=0) - 3 * trunc_voxels * voxel
shape = tuple(int(n) for n in np.ceil((both.max(axis=0) + 3 * trunc_voxels * voxel - origin) / voxel) + 1)
phi_global, w_global = integrate_tsdf(*empty_volume(shape), depth0, K, np.eye(4), origin, voxel, trunc_voxels)
print(f"volume {shape} of {1000 * voxel:.0f} mm voxels; live cloud {len(cloud_live)} points, "
      f"flow up to {1000 * np.linalg.norm(flow_gt, axis=1).max():.0f} mm")

# %% [markdown]
# ## Steps 1-2: warp, project, integrate
#
# Three flows go through the integrator: none (the naive fusion of the live frame as it is), the
# exact flow, and the exact flow plus a smooth error field of up to 3 mm, the kind of imperfection a
# network's prediction has (its errors are spatially coherent: neighbouring points share features).
# (Independent per-point noise would do something else first: it shuffles which point lands on which
# pixel, and the z-buffer of step 2 then leaves holes in the synthetic depth map.)

# %%
error_field = 0.003 * np.sin(30.0 * cloud_live[:, :1]) * np.array([[0.0, 0.6, 0.8]])   # smooth, <= 3 mm
flows = {"no flow": np.zeros_like(flow_gt), "flow with error": flow_gt + error_field, "exact flow": flow_gt}


def integrate_warped(flow: np.ndarray):
    """Eq. 5, the synthetic depth map of the warped cloud, and phi_n integrated from it."""
    warped = cloud_live + flow                                         # X_g^n' = x_l + v(x_l)
    synthetic = project_to_depth(warped, K, np.eye(4), height, width)  # D~^n (z-buffer)
    return synthetic, integrate_tsdf(*empty_volume(shape), synthetic, K, np.eye(4), origin, voxel, trunc_voxels)


live_volumes = {name: integrate_warped(f) for name, f in flows.items()}
for name, (synthetic, _) in live_volumes.items():
    print(f"{name:10s}: synthetic depth map with {int((synthetic > 0).sum())} pixels")

# %% [markdown]
# ## Step 3: refinement, the energy per iteration
#
# Refinement runs over the voxels inside both truncation bands (where both volumes carry distance
# information), from $\mathbf v = 0$: the scene flow's work is already in $\phi_n$. We call
# `refine_field` one iteration at a time to record Eq. 6 after each; one call with 30 iterations
# gives the same field. The project's choice of unit: the descent runs on the TSDFs in voxel
# distances, $\psi = s\,\phi$ with $s$ = `trunc_voxels` = 4, the units of the KillingFusion and
# SobolevFusion baselines, so the paper's $\alpha = 0.1$ is a rate of $\alpha s^2 = 1.6$ on the
# normalised $\phi$ (`trunc_voxels=1` descends on $\phi$ as given, 16 times more slowly).

# %%
iterations, step = pick(30, 30), 0.1
energy, fields, bands = {}, {}, {}
for name, (_, (phi_n, w_n)) in live_volumes.items():
    band = band_mask(phi_n, phi_global, w_n, w_global)
    v = np.zeros(shape + (3,))
    curve = [refine_energy(phi_n, phi_global, v, band)]
    for _ in range(iterations):
        v = refine_field(phi_n, phi_global, v, iterations=1, step=step, weight_live=w_n, weight_global=w_global)
        curve.append(refine_energy(phi_n, phi_global, v, band))
    energy[name], fields[name], bands[name] = curve, v, band
phi_n, w_n = live_volumes["flow with error"][1]
v_once = refine_field(phi_n, phi_global, np.zeros(shape + (3,)), iterations=iterations, step=step,
                      weight_live=w_n, weight_global=w_global)
chain_gap = float(np.abs(v_once - fields["flow with error"]).max())
print(table([(name, int(bands[name].sum()), c[0], c[-1], float(np.abs(fields[name]).max()))
             for name, c in energy.items()],
            ("flow", "band voxels", "E before", f"E after {iterations}", "max |v| (voxels)")))
print(f"max |v(one call) - v(chained)| = {chain_gap:.1e}")

# %% [markdown]
# Eq. 8 is the gradient the descent follows. It is not exactly the derivative of Eq. 6 as computed:
# the paper samples the central-difference gradient $\nabla\phi_n$ at $\mathbf x + \mathbf v$, while
# the energy interpolates $\phi_n$ trilinearly, whose derivative is piecewise constant between voxel
# centres. Along $-E'$ the energy's finite-difference slope and the slope Eq. 8 predicts,
# $-\|E'\|^2$, have the same sign and size, not the same value: a descent direction, not the gradient.

# %%
band = bands["flow with error"]
g = refine_energy_grad(phi_n, phi_global, np.zeros(shape + (3,)), band)
h = 1e-3
e_plus = refine_energy(phi_n, phi_global, -h * g, band)
e_zero = energy["flow with error"][0]
slope_fd, slope_eq8 = (e_plus - e_zero) / h, -float(np.sum(g ** 2))
print(f"dE along -E': finite difference {slope_fd:.4f}, Eq. 8 {slope_eq8:.4f}")

# %% [markdown]
# ## What the error of the model does
#
# The live volume brought into the canonical frame, $\phi_n(\mathbf x + \mathbf v(\mathbf x))$
# (`warp_volume`), should be the canonical surface. We measure its mesh against the ground-truth
# surface (`mesh_error`: distances from the reconstructed vertices to the true surface), with and
# without refinement.
#
# Reading the numbers (full size, 4 mm voxels: the committed figure; the last cell checks them, and
# the small run's, 8 mm voxels, separately). The flow starts the refinement from an energy one to
# two orders of magnitude lower than no flow: Eq. 6 over the band is 762 with no flow, 98 with the
# erroneous flow, 13.5 with the exact one. At the paper's step on voxel distances the descent is
# strong: from no flow it moves voxels by up to three voxels and lowers the surface error four
# times over, 4.4 to 1.0 mm; after the erroneous flow, 1.2 to 0.30 mm. It is not monotone
# everywhere: with the exact flow, Eq. 6 *rises* over the 30 steps (13.5 to 25.9) while the surface
# error stays where it was (0.29 to 0.27 mm). The voxels that overshoot lie at the band's edge, where
# the central-difference gradient of $\phi_n$ reads an unobserved neighbour (TSDF 1) and reaches a
# voxel's worth of TSDF per voxel, so that $\alpha s^2 |\nabla\phi_n|^2$ approaches the descent's
# stability limit of 2. The old units (`trunc_voxels=1`, 16 times slower) lower Eq. 6 in all three
# cases but leave most of a several-voxel deformation in place.
#
# **The no-flow panel recovers the bend**, which seems to contradict the paper's argument that the
# refinement alone, like KillingFusion, gets trapped in local minima when the motion is large.
# Here the motion is not large: one frame, a bend of at most 24 mm, six voxels at full size and
# three under `TUTORIAL_SMALL`, within reach of a descent whose band is four voxels deep on either
# side. The argument is about larger motions and about errors that accumulate over a sequence; on
# the 12-frame sequences of `benchmarks/results/reconstruction_accuracy.md` the refinement without flow ends
# behind both flow models (2.38 mm mean against 1.84 and 1.59 mm).

# %%
errors = {}
for name, (_, (phi_n_, w_n_)) in live_volumes.items():
    for label, v in (("before", np.zeros(shape + (3,))), ("after", fields[name])):
        verts, faces = extract_mesh(warp_volume(phi_n_, v), warp_volume(w_n_, v), origin, voxel)
        errors[name, label] = mesh_error(verts, faces, gt_mesh.vertices, gt_mesh.faces)["mean"]
print(table([(name, 1000 * errors[name, "before"], 1000 * errors[name, "after"]) for name in flows],
            ("flow", "mean error (mm), no refinement", f"after {iterations} iterations")))

# %%
fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
for name, c in zip(flows, ("C3", "C1", "C2")):
    axes[0].plot(energy[name], "o-", ms=3, c=c, label=name)
axes[0].set_yscale("log")
axes[0].set_xlabel("iteration k")
axes[0].set_ylabel("E (Eq. 6) over the band")
axes[0].set_title("refinement energy per iteration")
axes[0].legend(fontsize=8)
k = int(np.argmax(bands["flow with error"].sum(axis=(0, 1))))        # the z slice with the most band voxels
for ax, name in zip(axes[1:], ("no flow", "flow with error")):
    phi_n_, w_n_ = live_volumes[name][1]
    ax.contour(np.where(w_global[:, :, k] > 0, phi_global[:, :, k], np.nan).T, levels=[0], colors="k")
    ax.contour(np.where(w_n_[:, :, k] > 0, phi_n_[:, :, k], np.nan).T, levels=[0], colors="C3")
    warped = warp_volume(phi_n_, fields[name])
    ax.contour(np.where(warp_volume(w_n_, fields[name])[:, :, k] > 0, warped[:, :, k], np.nan).T, levels=[0],
               colors="C0", linestyles="--")
    ax.set_title(f"{name}: zero level sets, slice z = {k}")
    ax.plot([], [], c="k", label="canonical")
    ax.plot([], [], c="C3", label="live, integrated")
    ax.plot([], [], c="C0", ls="--", label="live, refined")
    ax.legend(fontsize=7)
    ax.set_aspect("equal")
    ax.invert_yaxis()
save(fig, "08_refinement")

# %%
# the numbers the text quotes, (value, +-): full size (the committed figure), and TUTORIAL_SMALL
measured = {"E0_no_flow": energy["no flow"][0], "E0_error": energy["flow with error"][0],
            "E0_exact": energy["exact flow"][0], "E30_exact": energy["exact flow"][-1],
            "mm_no_flow_before": 1000 * errors["no flow", "before"], "mm_no_flow_after": 1000 * errors["no flow", "after"],
            "mm_error_before": 1000 * errors["flow with error", "before"],
            "mm_error_after": 1000 * errors["flow with error", "after"],
            "mm_exact_before": 1000 * errors["exact flow", "before"], "mm_exact_after": 1000 * errors["exact flow", "after"]}
check_quoted(measured, pick({"E0_no_flow": (762, 5), "E0_error": (98, 1), "E0_exact": (13.5, 0.2), "E30_exact": (25.9, 0.3),
                             "mm_no_flow_before": (4.4, 0.05), "mm_no_flow_after": (1.0, 0.05),
                             "mm_error_before": (1.2, 0.05), "mm_error_after": (0.30, 0.01),
                             "mm_exact_before": (0.29, 0.01), "mm_exact_after": (0.27, 0.01)},
                            {"E0_no_flow": (66.1, 0.5), "E0_error": (6.25, 0.05), "E0_exact": (1.34, 0.02),
                             "E30_exact": (5.50, 0.05),
                             "mm_no_flow_before": (4.42, 0.05), "mm_no_flow_after": (0.42, 0.02),
                             "mm_error_before": (1.21, 0.02), "mm_error_after": (0.39, 0.02),
                             "mm_exact_before": (0.33, 0.01), "mm_exact_after": (0.30, 0.01)}))

# %%
results = {"energy": energy, "errors": {f"{a}|{b}": e for (a, b), e in errors.items()}, "chain_gap": chain_gap,
           "slope_fd": slope_fd, "slope_eq8": slope_eq8, "band_voxels": {n: int(b.sum()) for n, b in bands.items()}}
print({k: v for k, v in results.items() if k != "energy"})

# %% [markdown]
# ## Summary
#
# - The scene-flow integrator carries a flow on points into a volume: warp (Eq. 5), z-buffer into a
#   synthetic depth map, integrate it into an empty live volume $\phi_n$.
# - The refinement (Eq. 6-8) descends on $\frac12(\phi_n(\mathbf x + \mathbf v) - \phi_{global})^2$
#   with the gradient of Eq. 8, a descent direction rather than the exact derivative.
# - A good flow starts it far lower and leaves it little to do; from no flow, small motions are still
#   within its reach.
#
# ## Exercises
#
# 1. Set `iterations` to 3, then to 70 (the ends of the paper's range). You should see, under
#    `TUTORIAL_SMALL`, 3 iterations leave the no-flow surface 2.2 mm off (from 4.4) and the
#    erroneous flow's 0.71 mm (from 1.2), and 70 iterations reach 0.42 and 0.37 mm, hardly better
#    than 30: with a good flow a few iterations do most of the work.
# 2. Pass `trunc_voxels=1` to `refine_field` (the descent on the normalised TSDF, 16 times slower).
#    You should see, under `TUTORIAL_SMALL`, Eq. 6 from no flow end at 28.6 instead of 9.8 and the
#    no-flow surface 2.9 mm off instead of 0.42 mm: most of the bend left in place.
# 3. Double the error field (`0.006 * np.sin(...)`). You should see the erroneous flow's energy
#    before refinement triple (20.4 against 6.2 under `TUTORIAL_SMALL`, towards no flow's 66) and
#    its surface error after 30 iterations hardly change (0.42 against 0.39 mm): a smooth error
#    of a few millimetres is within the refinement's reach.
