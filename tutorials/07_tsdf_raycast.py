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
# # 7. TSDF integration and ray casting on a real frame
#
# The reconstruction pipeline of FlowNet3D++ (Sec. 3.2) keeps its model as a truncated signed
# distance function (TSDF) on a voxel grid, KinectFusion-style. Two operations carry the pipeline:
# **integration** of a depth map into a volume (step 4, building the live volume $\phi_n$ from the
# synthetic depth map) and **ray casting** the model into a camera (to get the canonical cloud
# $\mathcal X_g^n$ the live frame is aligned to and the scene flow points at).
#
# Integration, for every voxel centre $\mathbf x$ seen at pixel $(u, v)$ with camera depth $p_z$
# (`reference/tsdf.py::integrate_tsdf`):
#
# $$ \eta = D(u, v) - p_z, \qquad d = \min\Big(1, \frac{\eta}{\mu}\Big) \ \text{ if } \eta \ge -\mu, \qquad
#    F \leftarrow \frac{W F + d}{W + 1}, \qquad W \leftarrow \min(W + 1, W_{\max}) $$
#
# with the truncation $\mu$ = 4 voxels (the paper's $\pm 4$ voxel sizes). Ray casting
# (`raycast`) marches each pixel's ray in half-voxel steps and stops at the first sign change from
# $+$ to $-$, refined linearly; the normal there is the normalised TSDF gradient.
#
# We use a real Kinect frame of KillingFusion's *Snoopy* sequence (`../shared/data/snoopy`), the data
# the paper's reconstruction table is measured on.

# %%
import numpy as np
import matplotlib.pyplot as plt
from scipy.spatial import cKDTree

from _tutorial import check_quoted, pick, save, shared_data, table
from fast.data.io import read_depth, read_intrinsics, read_mask
from reference import depth_to_points, estimate_normals
from reference.icp import rodrigues
from reference.tsdf import empty_volume, integrate_tsdf, raycast, trilinear_sample

data = shared_data("snoopy")

# %% [markdown]
# ## The frame and the volume
#
# Depth in millimetres, 640 x 480, $f_x = f_y = 517$; the object mask keeps Snoopy (and a few stray
# background pixels, cut at 1 m). The paper uses 3 mm voxels; the volume is placed around the
# object's points with a margin of twice the truncation.

# %%
K = read_intrinsics(data / "snoopy_calib.txt")
depth = read_depth(data / "snoopy_depth_000050.png", max_depth=1.0)
depth[~read_mask(data / "snoopy_omask_000050.png")] = 0.0
height, width = depth.shape
cloud = depth_to_points(depth, K, np.eye(4))                  # camera = world for this frame
voxel = pick(0.003, 0.006)
trunc_voxels = 4
mu = trunc_voxels * voxel
origin = cloud.min(axis=0) - 2 * mu
shape = tuple(int(n) for n in np.ceil((cloud.max(axis=0) + 2 * mu - origin) / voxel) + 1)
print(f"{len(cloud)} object points; volume {shape} of {1000 * voxel:.0f} mm voxels, truncation {1000 * mu:.0f} mm")

# %% [markdown]
# ## Integration

# %%
tsdf, weight = empty_volume(shape)
tsdf, weight = integrate_tsdf(tsdf, weight, depth, K, np.eye(4), origin, voxel, trunc_voxels=trunc_voxels)
observed = weight > 0
print(f"observed voxels: {observed.sum()} of {observed.size}; weights {np.unique(weight).tolist()}; "
      f"TSDF in [{tsdf.min():.2f}, {tsdf.max():.2f}]; in the band (|F| < 1): {(np.abs(tsdf) < 1).sum()}")

# %% [markdown]
# Along the ray through the image centre of the object the TSDF reads the story of one measurement:
# $F = 1$ (free space) until $\mu$ before the surface, a ramp through 0 at the measured depth, down
# to $-1$ at $\mu$ behind it, and nothing (weight 0) further behind, where the camera cannot know.
#
# Sampled *between* voxel centres (trilinear interpolation, what ray casting and the refinement do)
# the last part reads differently, and the profile below shows it. An unobserved voxel stores
# $F = 1$ with $W = 0$; within a voxel of the truncation's far end the eight corners of a sample mix
# observed voxels near $-1$ with unobserved ones holding $1$. So the sampled $F$ bottoms out near
# $-0.65$ (full size; $-0.42$ at the small run's 6 mm voxels), not $-1$, and climbs back to $+1$
# behind the surface: a second, *phantom* zero crossing,
# from negative to positive, where no surface is. Two things keep it harmless: ray casting stops at
# the first crossing from $+$ to $-$ and ignores crossings the other way, and the interpolated weight
# there is below 1 (the dashed line), which marks samples that touch unobserved voxels. The profile
# is solid where all eight corners were observed ($W = 1$) and faded where they were not. (The dips of
# $W$ in front of the surface are voxels projecting onto pixels without a measurement.)

# %%
rows_o, cols_o = np.nonzero(depth)
u0, v0 = int(np.median(cols_o)), int(np.median(rows_o))
d0 = depth[v0, u0]
ray = np.linalg.solve(K, [u0, v0, 1.0])                       # z = 1 along the optical axis
zs = np.linspace(d0 - 3 * mu, d0 + 2 * mu, 121)
coords = (zs[:, None] * ray - origin) / voxel
profile_f = trilinear_sample(tsdf, coords)
profile_w = trilinear_sample(weight, coords)
i = int(np.argmax(profile_f <= 0)) - 1                        # last sample in front of the surface
z_cross = float(zs[i] + (zs[i + 1] - zs[i]) * profile_f[i] / (profile_f[i] - profile_f[i + 1]))
print(f"pixel ({u0}, {v0}): measured depth {1000 * d0:.1f} mm, TSDF sign change at {1000 * z_cross:.1f} mm")

# %% [markdown]
# ## Ray casting, from the camera that measured the frame
#
# Ray casting at the measuring pose should give the measured surface back: every ray that hits the
# object should stop within a fraction of a voxel of a measured point, with normals that agree with
# the PCA normals of the measured cloud. We cast at a lower resolution (the intrinsics scaled with
# the image, pixel centres kept at integers) to keep the marching short.

# %%
scale = pick(2, 4)
K_low = K.copy()
K_low[:2] /= scale
K_low[:2, 2] = (K[:2, 2] + 0.5) / scale - 0.5
h_low, w_low = height // scale, width // scale
points, normals = raycast(tsdf, weight, K_low, np.eye(4), h_low, w_low, origin, voxel)
hit = np.isfinite(points[..., 0])
dist, nearest = cKDTree(cloud).query(points[hit])
cloud_normals = estimate_normals(cloud, k=16)
cos_normals = np.abs(np.einsum("ij,ij->i", normals[hit], cloud_normals[nearest]))
object_pixels = (depth[::scale, ::scale][:h_low, :w_low] > 0).sum()
print(table([("rays that hit", int(hit.sum())), ("object pixels at this resolution", int(object_pixels)),
             ("median distance to the measured cloud (mm)", float(1000 * np.median(dist))),
             ("95th percentile (mm)", float(1000 * np.percentile(dist, 95))),
             ("median angle to the PCA normals (deg)", float(np.degrees(np.arccos(np.median(cos_normals)))))],
            ("", "")))

# %% [markdown]
# ## Ray casting from another camera
#
# The model is a volume, so any camera can look at it: here the camera turns 25° around the object's
# centre. The surface behind what the one frame saw is missing (it was never observed: the ray
# leaves the observed voxels without a sign change), which is what integrating more frames fixes.

# %%
centre = cloud.mean(axis=0)
turn = np.eye(4)
turn[:3, :3] = rodrigues(np.radians(25.0) * np.array([0.0, 1.0, 0.0]))
turn[:3, 3] = centre - turn[:3, :3] @ centre                   # rotate about the object's centre
points_side, normals_side = raycast(tsdf, weight, K_low, turn, h_low, w_low, origin, voxel)
hit_side = np.isfinite(points_side[..., 0])
print(f"rays that hit from the turned camera: {hit_side.sum()}")


def shade(normals: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Lambertian shading under a light at the camera (the usual ray-cast preview)."""
    view = -(normals @ T[:3, :3])[..., 2]                      # normal . (towards the camera)
    return np.where(np.isfinite(view), np.clip(view, 0, 1), np.nan)


# %%
fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
box = (slice(150 // scale, 440 // scale), slice(80 // scale, 330 // scale))
axes[0].imshow(np.where(depth > 0, depth, np.nan)[150:440, 80:330], cmap="viridis")
axes[0].set_title("measured depth (object mask)")
k_slice = int(round((d0 - origin[2]) / voxel))
im = axes[1].imshow(np.where(observed[:, :, k_slice], tsdf[:, :, k_slice], np.nan).T, cmap="coolwarm",
                    vmin=-1, vmax=1, origin="upper")
axes[1].set_title(f"TSDF, slice z = {1000 * (origin[2] + k_slice * voxel):.0f} mm")
fig.colorbar(im, ax=axes[1], fraction=0.04)
axes[2].imshow(shade(normals, np.eye(4))[box], cmap="gray", vmin=0, vmax=1)
axes[2].set_title("ray cast, measuring camera")
axes[3].imshow(shade(normals_side, turn)[box], cmap="gray", vmin=0, vmax=1)
axes[3].set_title("ray cast, camera turned 25 deg")
for ax in axes:
    ax.axis("off")
save(fig, "07_tsdf_raycast")

fig, ax = plt.subplots(figsize=(7, 3.4))
all_observed = profile_w >= 1.0 - 1e-9
ax.plot(1000 * zs, profile_f, c="C0", alpha=0.3, label="TSDF F, sample touches unobserved voxels")
ax.plot(1000 * zs, np.where(all_observed, profile_f, np.nan), c="C0", label="TSDF F, all 8 corners observed")
ax.plot(1000 * zs, profile_w, "--", c="C1", label="weight W (interpolated)")
ax.axvline(1000 * d0, c="k", lw=0.8, label="measured depth")
ax.axvspan(1000 * (d0 - mu), 1000 * (d0 + mu), color="0.9", label=r"$\pm\mu$")
ax.set_xlabel("depth along the ray (mm)")
ax.legend(fontsize=7, loc="lower left")
ax.set_title(f"one ray through pixel ({u0}, {v0})")
save(fig, "07_tsdf_profile")

# %%
observed_min = float(np.nanmin(np.where(all_observed, profile_f, np.nan)))
behind = zs > z_cross
phantom = bool(np.any(behind[1:] & (profile_f[1:] > 0) & (profile_f[:-1] <= 0)))   # - to + behind the surface
measured = {"sampled_min": float(profile_f.min()), "phantom_crossing": float(phantom)}
# the numbers the text quotes, (value, +-): the full size (the committed figure) and TUTORIAL_SMALL
check_quoted(measured, pick({"sampled_min": (-0.65, 0.05), "phantom_crossing": (1.0, 0.0)},
                            {"sampled_min": (-0.42, 0.05), "phantom_crossing": (1.0, 0.0)}))

# %%
results = {"observed_min": observed_min, "phantom": phantom, "shape": shape, "voxel": voxel, "mu": mu,
           "weights": np.unique(weight).tolist(),
           "tsdf_range": (float(tsdf.min()), float(tsdf.max())), "d0": float(d0), "z_cross": z_cross,
           "profile_front": float(profile_f[0]), "profile_back_weight": float(profile_w[-1]),
           "hits": int(hit.sum()), "object_pixels": int(object_pixels),
           "median_dist": float(np.median(dist)), "p95_dist": float(np.percentile(dist, 95)),
           "median_normal_deg": float(np.degrees(np.arccos(np.median(cos_normals)))), "hits_side": int(hit_side.sum())}
print(results)

# %% [markdown]
# ## Summary
#
# - `integrate_tsdf` turns one depth map into a truncated signed distance on a grid: 1 in front,
#   a ramp through 0 at the measurement, -1 at $\mu$ behind, unobserved (weight 0) beyond.
# - `raycast` finds the first $+\to-$ crossing along each ray and returns the surface and its
#   normal, within a fraction of a voxel of the measured cloud at the measuring camera.
# - Interpolated values near the truncation's far end mix in unobserved voxels: the weight says
#   which samples to trust.
#
# ## Exercises
#
# 1. Set `trunc_voxels = 2`. You should see the ramp of the profile half as long, the ray-cast
#    surface where it was (median distance about 1 mm either way) and a few fewer rays hit (950
#    against 1051 under `TUTORIAL_SMALL`): a narrower band is easier to step over at the edges.
# 2. Integrate the second frame, `snoopy_depth_000051.png` (with its mask), into the same volume.
#    You should see weights of 2 where both frames observed a voxel, and there the TSDF the mean of
#    the two frames' values.
# 3. Turn the camera by 60 degrees instead of 25. You should see about half as many hits (469
#    against 918 under `TUTORIAL_SMALL`): more of what that camera looks at was never observed.
