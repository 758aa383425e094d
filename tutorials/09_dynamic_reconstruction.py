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
# # 9. The whole dynamic reconstruction, on a generated deforming sequence
#
# The paper's benchmark (Sec. 3.2 and 4.2) measures a scene flow by what it does to a dynamic
# reconstruction: per live frame $n$,
#
# 1. rigid point-to-plane ICP (Eq. 1) of the live cloud against the cloud ray-cast from the model;
# 2. scene flow live $\to$ canonical;
# 3. warp the live cloud (Eq. 5) and z-buffer it into a synthetic depth map at the compensated pose;
# 4. integrate that depth map into an empty live volume $\phi_n$;
# 5. refine a voxel field with Eq. 6-8 (30 iterations, $\alpha = 0.1$);
# 6. fuse $\phi_n(\mathbf x + \mathbf v)$ into the canonical volume (weighted average, weights summed).
#
# `reference/pipeline.py::Reconstruction.process_frame` runs these six steps (tutorials 6-8 take them
# apart). The error of the final model against the true canonical surface is the benchmark's number.
# Here the sequence is generated (`fast.data.sequences`: an arm bending and drifting in front of the Snoopy
# camera), so the true surface and the true flow are known exactly. We compare three ways of
# bringing each live frame into the model:
#
# * **rigid only**: ICP, no flow, no refinement: the deformation is fused as it is (blurred in);
# * **KillingFusion** (the paper's baseline): no point flow; the variational solver of
#   `reference.killing_fusion` aligns the volumes (data + Killing + level-set terms);
# * **ground-truth flow**: the sequence's exact live $\to$ canonical flow (an oracle, the bound a
#   network's flow approaches; no network runs here: tutorial 10 and `python -m fast.reconstruct
#   --flow model` use the shipped ones), then the 30 refinement iterations.

# %%
import numpy as np
import matplotlib.pyplot as plt
import trimesh

from _tutorial import SMALL, check_quoted, pick, save, table
from fast.data.sequences import SequenceSpec, intrinsics, render_frame, rest_shape
from fast.figures import error_colorbar, error_image, grey_image, object_camera
from reference import depth_to_points, extract_mesh, mesh_error
from reference.pipeline import PipelineConfig, Reconstruction, downsample, oracle_flow

# %% [markdown]
# ## The sequence
#
# Frame 0 is the rest shape and defines the canonical frame (world = frame 0's camera). Each later
# frame is bent and moved; its stored flow takes each live pixel's point to its canonical position.
# The pipeline runs on every `factor`-th pixel (the intrinsics scaled to match).

# %%
n_frames, factor = pick(6, 3), pick(2, 4)
spec = SequenceSpec.from_seed("arm", "bend", frames=n_frames, seed=0)
rest = rest_shape("arm")
rng = np.random.default_rng(0)
frames = [render_frame(spec, rest, t, rng) for t in range(n_frames)]
gt_mesh = trimesh.Trimesh(spec.vertices(rest.vertices, 0), rest.faces, process=False)
K_full = intrinsics()
depths, targets = [], []
for f in frames:
    depth, K = downsample(np.where(f["mask"], f["depth"], 0.0), K_full, factor)
    flow = f["flow"][::factor, ::factor][depth > 0].astype(np.float64)       # depth_to_points' order
    depths.append(depth)
    targets.append(depth_to_points(depth, K, np.eye(4)) + flow)              # canonical positions (world)
height, width = depths[0].shape
print(f"{n_frames} frames of {width} x {height}; largest flow "
      f"{1000 * max(np.linalg.norm(f['flow'][f['mask']], axis=1).max() for f in frames):.0f} mm")

# %% [markdown]
# ## Three reconstructions
#
# The volume is smaller than the paper's $256^3$ of 3 mm (it only has to hold a 30 cm arm); the
# truncation is the paper's 4 voxels.

# %%
config = PipelineConfig(volume=pick(96, 48), voxel_size=pick(0.004, 0.008), refine_iterations=30,
                        baseline_iterations=pick(60, 30))
variants = {"rigid only": dict(config=PipelineConfig(**{**config.__dict__, "refine_iterations": 0}),
                               flow=lambda t: (lambda live, canonical, pose: np.zeros_like(live))),
            "KillingFusion": dict(config=config, flow=lambda t: None),
            "ground-truth flow": dict(config=config, flow=lambda t: oracle_flow(targets[t]))}
logs, models = {}, {}
for name, variant in variants.items():
    rec = Reconstruction(K, height, width, variant["config"])
    rec.first_frame(depths[0])
    logs[name] = [rec.process_frame(depths[t], flow_fn=variant["flow"](t)) for t in range(1, n_frames)]
    models[name] = rec
    print(f"{name}: ICP rmse per frame (mm) {[round(1000 * r['icp_rmse'], 2) for r in logs[name]]}")

# %% [markdown]
# ## The benchmark's number: the model against the true surface
#
# `mesh_error` measures the distance from every vertex $\mathbf v_i$ of the reconstructed model
# (marching cubes at level 0) to the ground-truth canonical surface $S_{gt}$:
#
# $$ d_i = \min_{\mathbf y \in S_{gt}} \|\mathbf v_i - \mathbf y\|, \qquad
#    \text{mean} = \frac1V \sum_i d_i, \qquad \text{rmse} = \Big(\frac1V \sum_i d_i^2\Big)^{1/2} $$

# %%
errors, meshes = {}, {}
for name, rec in models.items():
    verts, faces = extract_mesh(rec.tsdf, rec.weight, rec.origin, config.voxel_size)
    meshes[name] = (verts, faces)
    errors[name] = mesh_error(verts, faces, gt_mesh.vertices, gt_mesh.faces)
print(table([(name, 1000 * e["mean"], 1000 * e["median"], 1000 * e["rmse"], len(meshes[name][0]))
             for name, e in errors.items()], ("model", "mean (mm)", "median (mm)", "rmse (mm)", "vertices")))
energy = {name: [(r["energy_before"], r["energy_after"]) for r in log] for name, log in logs.items()}

# %% [markdown]
# The ground-truth flow gives the model closest to the true surface: the flow brings each live
# frame into the canonical shape before it is fused, and the refinement only has to remove what is
# left. Rigid fusion averages the bent frames into the model.
#
# KillingFusion ends *behind* rigid fusion here (the committed figure, the small run of two live
# frames: 1.7 against 1.4 mm). Started from a zero field, with no correspondences, its solver has
# to find a centimetre-scale deformation by gradient descent on the volumes alone; within its
# iteration cap it moves parts of the level set part of the way, and where it moves them wrongly
# the fused model is worse than the blur of rigid averaging (the local minima the paper points
# at). We did not take its failure apart further; on the 12-frame sequences of
# `benchmarks/results/reconstruction_accuracy.md` it is the worst row too.
#
# The mean above is one-sided: from the reconstruction's vertices to the true surface. A surface the
# reconstruction lacks costs nothing. The true arm is a closed capsule; every mesh below is only the
# half the camera sees (its back, up to 5 cm further away, is never observed), and its rounded
# caps, seen at grazing angles, come out cut off; the one-sided mean sees neither. The symmetric
# mean (`symmetric_mean`: the average of both directions, the true surface's points to the
# reconstruction included) does, and is several times larger for every row:

# %%
print(table([(name, 1000 * e["mean"], 1000 * e["symmetric_mean"]) for name, e in errors.items()],
            ("model", "reconstruction -> truth (mm)", "symmetric (mm)")))
# the numbers the text quotes, (value, +-): the small run (the committed figure); the full run's order
if SMALL:
    check_quoted({"rigid_mm": 1000 * errors["rigid only"]["mean"], "kf_mm": 1000 * errors["KillingFusion"]["mean"],
                  "gt_flow_mm": 1000 * errors["ground-truth flow"]["mean"]},
                 {"rigid_mm": (1.4, 0.05), "kf_mm": (1.7, 0.05), "gt_flow_mm": (0.9, 0.05)})
assert all(e["symmetric_mean"] > 2 * e["mean"] for e in errors.values())

# %%
# The pictures are `fast.reconstruct`'s (its `error.png`): each mesh rendered from the first camera
# with a z-buffer, shaded by normal . light and coloured by each vertex's distance to the true surface.
everything = np.concatenate([gt_mesh.vertices] + [verts for verts, _ in meshes.values()])
K_view, h, w = object_camera(K, everything, 480)                      # the first camera, cropped to the arm
fig, axes = plt.subplots(2, 2, figsize=(11, 2 * 5.2 * h / w + 1.0))
axes[0, 0].imshow(grey_image(gt_mesh.vertices, gt_mesh.faces, K_view, h, w), cmap="gray", vmin=0, vmax=1)
axes[0, 0].set_title("ground truth (canonical frame)")
for ax, (name, (verts, faces)) in zip(axes.flat[1:], meshes.items()):
    _, dist, _ = trimesh.proximity.closest_point(gt_mesh, verts)        # per-vertex error (what mesh_error averages)
    ax.imshow(error_image(verts, faces, 1000 * dist, K_view, h, w))
    ax.set_title(f"{name}: mean error {1000 * errors[name]['mean']:.1f} mm")
for ax in axes.flat:
    ax.axis("off")
error_colorbar(fig, list(axes.flat))
fig.suptitle(f"canonical model after {n_frames - 1} live frames, coloured by error", y=1.0)
save(fig, "09_error_meshes")

# %%
results = {"errors": errors, "energy": energy, "icp_rmse": {n: [r["icp_rmse"] for r in log] for n, log in logs.items()},
           "n_frames": n_frames, "vertices": {n: len(m[0]) for n, m in meshes.items()}}
print({n: round(1000 * e["mean"], 3) for n, e in errors.items()})

# %% [markdown]
# ## Summary
#
# - `Reconstruction.process_frame` is the paper's per-frame pipeline: ICP, flow, warp, synthetic
#   depth, live volume, Eq. 6-8, fusion.
# - A good flow is what makes the model right: the ground-truth flow's model lies within a voxel of
#   the truth, rigid fusion blurs the deformation in, and KillingFusion from a zero field can do
#   worse than both.
# - The benchmark's one-sided error does not see missing surface; read the symmetric mean, or the
#   pictures, beside it.
#
# ## Exercises
#
# 1. Print `errors[name]["symmetric_mean"]` beside `errors[name]["mean"]` for the three rows. You
#    should see every symmetric mean several times the one-sided one (the cell after the table checks
#    more than twice): the unseen back of the arm counts only in the symmetric figure.
# 2. Run the same pipeline from the command line on a 6-frame sequence with no flow at all:
#    `python -m fast.data.sequences arm --frames 6`, then `python -m fast.reconstruct arm --flow zero
#    --volume 80 --voxel 0.006 --downsample 2 --out rec`. You should see in `rec/error.png` the bent
#    middle of the arm 2-3 mm off and its ends, which moved least, within 1 mm (the picture in the
#    project's README).
# 3. Run that command again with `--flow oracle` (the sequence's ground-truth flow). You should see
#    the printed mean error fall to a fraction of the `--flow zero` run's, as in
#    `benchmarks/results/reconstruction_accuracy.md` (arm-bend, 12 frames at 128^3: 0.64 against 1.63 mm):
#    the flow, not the refinement, is what brings a large deformation back.
