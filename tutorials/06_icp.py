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
# # 6. Point-to-plane ICP (Eq. 1) on a real 7-Scenes pair
#
# The first step of the FlowNet3D++ reconstruction pipeline (Sec. 3.2, step 1) aligns the live cloud
# rigidly to the model with point-to-plane ICP, so that the scene flow only has to explain what is
# left: the deformation. Eq. 1 of the paper:
#
# $$ \mathbf T = \arg\min_{\hat{\mathbf T}} \sum_i \big\| \mathbf n(\mathbf x_c)^\top
#    (\hat{\mathbf T} \mathbf x_i - \mathbf x_c) \big\|^2, \qquad
#    \mathbf x_c = \text{the closest point to } \hat{\mathbf T} \mathbf x_i $$
#
# `reference/icp.py::point_to_plane_icp` re-matches nearest neighbours every iteration, rejects
# pairs farther than `max_distance`, and solves the linearised problem: with the residual
# $r_i = \mathbf n_i^\top(\mathbf p_i - \mathbf q_i)$ and the Jacobian row
# $J_i = [(\mathbf p_i \times \mathbf n_i)^\top,\ \mathbf n_i^\top]$ of a small motion
# $\boldsymbol\xi = (\boldsymbol\omega, \mathbf t)$,
#
# $$ \Big(\sum_i J_i^\top J_i\Big)\, \boldsymbol\xi = -\sum_i J_i^\top r_i, \qquad
#    \mathbf T \leftarrow \exp(\boldsymbol\xi)\, \mathbf T . $$
#
# We run it on two real Kinect frames of Microsoft 7-Scenes (`../shared/data/7scenes`), whose
# ground-truth camera poses tell us the answer.

# %%
import numpy as np
import matplotlib.pyplot as plt
from scipy.spatial import cKDTree

from _tutorial import check_quoted, pick, save, shared_data, table
from fast.data.io import read_depth, read_intrinsics, read_pose
from reference import depth_to_points, estimate_normals, point_to_plane_icp
from reference.icp import rodrigues

data = shared_data("7scenes")

# %% [markdown]
# ## Two frames, as clouds in their own cameras
#
# Depth is 16-bit millimetres (65535 = no depth, read as 0); poses are camera-to-world. We keep
# every `stride`-th pixel in each direction (the intrinsics stay those of the full image) and
# back-project each frame in its *own* camera (`cam_to_world = I`). The transform ICP must find is
# then the relative pose $\mathbf T_{gt} = \mathbf T_{dst}^{-1} \mathbf T_{src}$ (source camera to
# destination camera).

# %%
stride = pick(4, 8)
K = read_intrinsics(data / "camera-intrinsics.txt")


def frame_cloud(index: int) -> tuple[np.ndarray, np.ndarray]:
    depth = read_depth(data / f"frame-{index:06d}.depth.png")
    sparse = np.zeros_like(depth)
    sparse[::stride, ::stride] = depth[::stride, ::stride]
    return depth_to_points(sparse, K, np.eye(4)), read_pose(data / f"frame-{index:06d}.pose.txt")


src, pose_src = frame_cloud(0)
dst, pose_dst = frame_cloud(2)
T_gt = np.linalg.inv(pose_dst) @ pose_src
dst_normals = estimate_normals(dst, k=16)                     # facing the camera at the origin


def pose_error(T: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in mm) of T against the ground truth."""
    D = np.linalg.inv(T_gt) @ T
    angle = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return float(angle), float(1000 * np.linalg.norm(D[:3, 3]))


print(f"src {len(src)} points, dst {len(dst)} points; depth {src[:, 2].min():.2f}-{src[:, 2].max():.2f} m")
deg, mm = pose_error(np.eye(4))
print(f"ground-truth motion between the frames: {deg:.3f} deg, {mm:.1f} mm")

# %% [markdown]
# ## From a wrong start
#
# Consecutive frames barely move (a few millimetres), so we start ICP from a guess that is off by a
# rotation of 4° and a translation of 8 cm, and let it find its way back. The matching radius has to
# cover the initial error (10 cm here; 5 cm is the default for metric data). We call one iteration
# at a time, feeding each result back as `init`, to watch Eq. 1's energy fall.

# %%
axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
perturbation = np.eye(4)
perturbation[:3, :3] = rodrigues(np.radians(4.0) * axis)
perturbation[:3, 3] = [0.06, -0.02, 0.05]                     # 8.1 cm
T = perturbation @ T_gt
max_distance, n_iterations = 0.10, pick(20, 15)
trace = [(0, *pose_error(T), float("nan"), float("nan"))]
for it in range(1, n_iterations + 1):
    T, info = point_to_plane_icp(src, dst, dst_normals, init=T, iterations=1, max_distance=max_distance,
                                 return_info=True)
    trace.append((it, *pose_error(T), info["rmse"] * 1000, info["fitness"]))
print(table([t for t in trace if t[0] in (0, 1, 2, 3, 5, 10, n_iterations)],
            ("iteration", "rotation error (deg)", "translation error (mm)", "rmse (mm)", "fitness")))
rot_err, trans_err = trace[-1][1], trace[-1][2]
rmse_mm = trace[-1][3]

# %% [markdown]
# The final point-to-plane RMSE is the Kinect's noise at these depths plus the few points without a
# true counterpart (the frames do not see exactly the same surfaces): the median residual is far
# below the RMSE.
#
# Read the pose errors against the figure below. At full size (every 4th pixel) the translation
# error falls from 81 mm to 0.3 mm at iteration 7 and then *rises* again, to settle at 1.3 mm
# (0.04 deg) from iteration 9 on. The dip is not the answer being found and lost: ICP minimises
# Eq. 1, not the distance to 7-Scenes' pose, and on its way from the far start to the minimum of
# Eq. 1 its path crosses close to the recorded pose. The minimum it settles in lies 1.3 mm from
# that pose, which is about what the ground truth itself can vouch for: 7-Scenes' poses come from
# KinectFusion tracking, not from a motion-capture system, and the rmse has stopped changing, so
# more iterations do not move it. (Under `TUTORIAL_SMALL`, every 8th pixel, a different sample of
# the same frames, the path has no such dip and settles 0.49 mm and 0.024 deg from the recorded
# pose; the last cell checks the numbers of both sizes.)
#
# One call with `iterations=n` gives the same transform as n chained calls (the loop carries
# nothing but T):

# %%
T_once = point_to_plane_icp(src, dst, dst_normals, init=perturbation @ T_gt, iterations=n_iterations,
                            max_distance=max_distance, tolerance=0.0)
chain_gap = float(np.abs(T_once - T).max())
print(f"max |T(one call) - T(chained)| = {chain_gap:.2e}")

# %% [markdown]
# ## The same problem in Open3D
#
# Open3D's `registration_icp` with `TransformationEstimationPointToPlane` minimises the same energy
# (its own normals and matching); from the same start it should land on the same pose.

# %%
try:
    import open3d as o3d
except ImportError:                                            # a test/bench extra, not a dependency
    o3d = None
if o3d is not None:
    pcd_src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    pcd_dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
    pcd_dst.normals = o3d.utility.Vector3dVector(dst_normals)
    reg = o3d.pipelines.registration.registration_icp(
        pcd_src, pcd_dst, max_distance, perturbation @ T_gt,
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(1e-9, 1e-9, n_iterations))
    D = np.linalg.inv(np.asarray(reg.transformation)) @ T
    open3d_gap = (float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))),
                  float(1000 * np.linalg.norm(D[:3, 3])))
    print(f"ours vs Open3D: {open3d_gap[0]:.4f} deg, {open3d_gap[1]:.3f} mm")
else:
    open3d_gap = None
    print("open3d is not installed: skipping the comparison")

# %%
p = src @ T[:3, :3].T + T[:3, 3]
_, j = cKDTree(dst).query(p)
residual = np.abs(np.einsum("ij,ij->i", dst_normals[j], p - dst[j]))
depth0 = read_depth(data / "frame-000000.depth.png")
rows, cols = np.nonzero(depth0[::stride, ::stride] > 0)        # the order of depth_to_points
image = np.full(depth0[::stride, ::stride].shape, np.nan)
image[rows, cols] = 1000 * residual

fig, axes = plt.subplots(1, 2, figsize=(13, 4.2), gridspec_kw={"wspace": 0.3})
it = [t[0] for t in trace]
axes[0].semilogy(it, [t[1] for t in trace], "o-", label="rotation error (deg)")
axes[0].semilogy(it, [t[2] for t in trace], "s-", label="translation error (mm)")
axes[0].semilogy(it[1:], [t[3] for t in trace[1:]], "^-", label="point-to-plane rmse (mm)")
axes[0].set_xlabel("iteration")
axes[0].legend(fontsize=8)
axes[0].set_title("Eq. 1 on 7-Scenes frames 0 -> 2,\nfrom 4 deg / 8 cm off", fontsize=11)
im = axes[1].imshow(image, cmap="magma", vmin=0, vmax=10)
axes[1].set_title("|point-to-plane residual| after ICP (mm),\nper source pixel", fontsize=11)
axes[1].axis("off")
fig.colorbar(im, ax=axes[1], fraction=0.035)
save(fig, "06_icp")

# %%
closest = min(t[2] for t in trace)                              # the closest the path came to the recorded pose
measured = {"closest_mm": closest, "final_mm": trans_err, "final_deg": rot_err}
# the numbers the text quotes, (value, +-): full size (the committed figure), and TUTORIAL_SMALL
check_quoted(measured, pick({"closest_mm": (0.3, 0.1), "final_mm": (1.3, 0.1), "final_deg": (0.036, 0.005)},
                            {"closest_mm": (0.49, 0.05), "final_mm": (0.49, 0.05), "final_deg": (0.024, 0.005)}))

# %%
results = {"n_src": len(src), "rot_err": rot_err, "trans_err": trans_err, "rmse_mm": rmse_mm,
           "start": trace[0][1:3], "chain_gap": chain_gap, "open3d_gap": open3d_gap,
           "fitness": trace[-1][4], "median_residual_mm": float(np.median(1000 * residual))}
print(results)

# %% [markdown]
# ## Summary
#
# - `point_to_plane_icp` solves Eq. 1 by Gauss-Newton on a small motion, re-matching every
#   iteration; from 4 deg and 8 cm off it is back within about a millimetre of the recorded pose in
#   under ten iterations on real Kinect frames.
# - ICP converges to the minimum of its energy, not to the ground truth: the pose error can dip
#   below its final value on the way; judge convergence by the energy (the rmse), which flattens.
# - Open3D's `registration_icp` from the same start lands on the same pose.
#
# ## Exercises
#
# 1. Set `max_distance = 0.03`. You should see ICP still come back (under `TUTORIAL_SMALL`: 0.75 mm
#    off, against 0.49 mm): the nearest-neighbour matches of the rotated cloud are mostly within
#    3 cm of their points even though the start is 8 cm off, and the rejected pairs are the worst.
# 2. Replace `dst_normals` by normals estimated with `k=4`. You should see a larger rmse and a final
#    pose further off (under `TUTORIAL_SMALL`: 7.26 against 7.12 mm rmse, 1.8 against 0.49 mm):
#    noisier normals make a noisier Eq. 1.
# 3. Start from 15 degrees instead of 4. You should see it fail to come back (it ends about 19 deg
#    and 40 cm off): point-to-plane ICP is a local method, which is why the pipeline runs it frame to
#    frame, where motions are small.
