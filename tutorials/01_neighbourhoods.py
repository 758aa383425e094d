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
# # 1. PointNet++ neighbourhoods: farthest point sampling, ball query, grouping
#
# FlowNet3D (and so FlowNet3D++) sees a point cloud only through *neighbourhoods*. Each set
# abstraction layer picks centres with **farthest point sampling** (FPS), gathers the points of a
# **ball** around each centre, and runs a small shared MLP on the neighbours' coordinates relative
# to the centre. The flow embedding and the set-upconv layers use **k nearest neighbours** instead,
# and feature propagation interpolates from the **three nearest** points. This tutorial runs each
# of these on a few points you can check by hand, then on a cloud, using `reference/neighbours.py`.
#
# The exact edge rules are FlowNet3D's CUDA kernels' (docs/SPECIFICATION.md, *Neighbours*): FPS starts at index 0,
# the ball is strict (`d < r`), the ball takes the *first* points in index order (not the nearest)
# and pads with the first one found, ties go to the lower index.

# %%
import numpy as np
import matplotlib.pyplot as plt

from _tutorial import SMALL, pick, save, table
from reference import ball_query, farthest_point_sample, interpolate_three_nn, knn

print("small sizes" if SMALL else "full sizes")

# %% [markdown]
# ## Farthest point sampling
#
# $$ s_0 = 0, \qquad s_m = \arg\max_{i \notin S_m} \min_{s \in S_m} \|x_i - x_s\|^2 $$
#
# Five points on a line at $x = 0, 1, 2, 3, 10$. FPS starts at index 0 ($x=0$); the farthest point
# from it is index 4 ($x=10$); then the point farthest from *both* is index 3 ($x=3$, at distance 3
# from $x=0$); then index 1 and index 2 are both at distance 1 from the chosen set: the tie goes to
# the lower index, 1.

# %%
line = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [10, 0, 0]])
fps_line = farthest_point_sample(line, 5)
print("FPS order on the line:", fps_line.tolist())

# %% [markdown]
# ## Ball query: the first points inside, padded with the first
#
# $$ B(c) = \{\, j : \|x_j - c\|^2 < r^2 \,\} \text{ in increasing index order} $$
#
# A ball of radius 1.5 around $x = 2$ holds indices 1, 2, 3. Asking for 5 samples pads with the first
# found (1). A ball that catches nothing (around $x = 6.5$, radius 1) returns the nearest point:
# $x=3$ and $x=10$ are both 3.5 away, and the lower index (3) wins. A ball of radius exactly 1 around
# $x=2$ does *not* hold $x=1$ and $x=3$: the comparison is strict.

# %%
ball_line = ball_query(line, np.array([[2.0, 0, 0], [6.5, 0, 0], [2.0, 0, 0]]), radius=1.5, nsample=5)
ball_strict = ball_query(line, np.array([[2.0, 0, 0]]), radius=1.0, nsample=3)
print("ball r=1.5 around x=2:  ", ball_line[0].tolist())
print("ball r=1.5 around x=6.5:", ball_line[1].tolist(), "(empty: the nearest point)")
print("ball r=1.0 around x=2:  ", ball_strict[0].tolist(), "(strict <: only x=2 itself)")

# %% [markdown]
# ## kNN and three-NN interpolation
#
# The flow embedding and set-upconv layers take the $k$ nearest neighbours by ascending distance,
# and feature propagation interpolates features from the three nearest known points with weights
# $w_j = 1/d_j^2$ (TF FlowNet3D's inverse *squared* distance):
#
# $$ f(u) = \frac{\sum_{j \in \mathcal N_3(u)} w_j f_j}{\sum_j w_j}, \qquad w_j = \frac{1}{\max(d_j, 10^{-10})^2} $$
#
# At $u = 1.5$ the three nearest are $x = 1, 2$ (both 0.5 away, weight 4 each) and $x = 0$ or
# $x = 3$ (1.5 away, weight $1/2.25$; the tie goes to index 0). With the feature $f_j = x_j$ the
# interpolated value is $(4 \cdot 1 + 4 \cdot 2 + 0.444 \cdot 0) / 8.444 = 1.421$.

# %%
knn_dist, knn_idx = knn(line, np.array([[1.5, 0, 0]]), 3)
f_interp = interpolate_three_nn(line, line[:, :1], np.array([[1.5, 0, 0]]))
print("3-NN of x=1.5:", knn_idx[0].tolist(), "at", knn_dist[0].round(3).tolist())
print("interpolated f(1.5) =", round(float(f_interp[0, 0]), 4))

# %% [markdown]
# ## On a cloud: why FPS and not random sampling
#
# A cloud with very uneven density (most points on one side of a torus, a few on a plane) is the
# usual case for a depth sensor, where near surfaces get many more points than far ones. FPS covers
# the whole shape evenly whatever the density; a random subset follows the density and leaves holes.
# We measure that with the *covering radius*: the largest distance from any point to its nearest
# sampled centre (smaller is better).

# %%
rng = np.random.default_rng(0)
n_points, n_centres = pick(4096, 1024), pick(256, 64)


def torus_and_plane(n: int, rng: np.random.Generator) -> np.ndarray:
    """A torus (radii 1 and 0.35) sampled with density rising towards +x, above a sparse plane."""
    n_torus = int(0.9 * n)
    u = rng.uniform(0, 2 * np.pi, 4 * n_torus)
    keep = rng.uniform(0, 1, u.size) < (1 + np.cos(u)) / 2 + 0.05      # denser where cos u ~ 1
    u = u[keep][:n_torus]
    w = rng.uniform(0, 2 * np.pi, u.size)
    torus = np.stack([(1 + 0.35 * np.cos(w)) * np.cos(u), (1 + 0.35 * np.cos(w)) * np.sin(u),
                      0.35 * np.sin(w)], axis=1)
    plane = np.column_stack([rng.uniform(-1.6, 1.6, (n - u.size, 2)), np.full(n - u.size, -0.6)])
    return np.concatenate([torus, plane])


cloud = torus_and_plane(n_points, rng)
centres_fps = farthest_point_sample(cloud, n_centres)
centres_rand = rng.choice(len(cloud), n_centres, replace=False)


def covering_radius(points: np.ndarray, centres: np.ndarray) -> float:
    """max_i min_s ||x_i - x_s||: how far the worst-served point is from its nearest centre."""
    return float(knn(points[centres], points, 1)[0].max())


cover_fps = covering_radius(cloud, centres_fps)
cover_rand = covering_radius(cloud, centres_rand)
print(table([("farthest point", cover_fps), ("random", cover_rand)], ("sampling", "covering radius")))

# %% [markdown]
# ## Grouping: what a set-abstraction layer sees
#
# For each centre $x_i$ the layer groups its ball and feeds the MLP the *relative* coordinates
# $x_j - x_i$ (and the neighbours' features): the same local shape gives the same input wherever it
# is. The layer then max-pools over the ball. Here one ball of FlowNet3D's first layer (radius 0.5 in
# metres in the paper; our torus is about 2.7 units across, so 0.3) with 16 samples; with many more
# points inside, only the first 16 in index order are taken.

# %%
radius, nsample = 0.3, 16
groups = ball_query(cloud, cloud[centres_fps], radius, nsample)        # (M, nsample)
grouped = cloud[groups] - cloud[centres_fps][:, None, :]               # x_j - x_i, (M, nsample, 3)
inside_counts = np.array([(np.linalg.norm(cloud - cloud[c], axis=1) < radius).sum() for c in centres_fps])
distinct = np.array([len(np.unique(g)) for g in groups])
print(f"{len(centres_fps)} balls; points inside a ball: median {int(np.median(inside_counts))}, "
      f"max {inside_counts.max()}; distinct indices kept (of {nsample}): min {distinct.min()}")
print("largest |x_j - x_i| in any group:", round(float(np.linalg.norm(grouped, axis=-1).max()), 4))

# %%
fig = plt.figure(figsize=(11, 4.2))
show = int(np.argmax(inside_counts))                           # draw the most crowded ball
for col, (title, centres) in enumerate([("farthest point sampling", centres_fps),
                                        ("random sampling", centres_rand)]):
    ax = fig.add_subplot(1, 3, col + 1)
    ax.scatter(cloud[:, 0], cloud[:, 1], s=1, c="0.75")
    ax.scatter(cloud[centres, 0], cloud[centres, 1], s=9, c="C3")
    ax.set_title(f"{title}\ncovering radius {covering_radius(cloud, centres):.3f}")
    ax.set_aspect("equal")
    ax.axis("off")
ax = fig.add_subplot(1, 3, 3)
centre = cloud[centres_fps[show]]
dist = np.linalg.norm(cloud - centre, axis=1)
ax.scatter(*cloud[(dist < 2 * radius) & (dist >= radius)].T[:2], s=3, c="0.8", label="cloud")
ax.scatter(*cloud[dist < radius].T[:2], s=6, c="C1", label=f"inside the ball ({inside_counts[show]})")
ax.scatter(cloud[groups[show], 0], cloud[groups[show], 1], s=16, c="C0", label=f"first {nsample} in the ball")
ax.scatter(*centre[:2], s=60, c="C3", marker="x", label="centre")
ax.add_patch(plt.Circle(centre[:2], radius, fill=False, ls="--", color="C3"))
ax.set_title("one ball (top view)")
ax.set_aspect("equal")
ax.legend(loc="lower left", fontsize=7)
save(fig, "01_neighbourhoods")

# %% [markdown]
# The first `nsample` points in index order are not the nearest ones: in a dense region the ball
# keeps whichever points came first in the array, which is why FlowNet3D shuffles its inputs and
# why this implementation is deterministic only given the order.

# %%
results = {"fps_line": fps_line.tolist(), "ball_line": ball_line.tolist(), "ball_strict": ball_strict[0].tolist(),
           "knn_idx": knn_idx[0].tolist(), "f_interp": float(f_interp[0, 0]),
           "cover_fps": cover_fps, "cover_rand": cover_rand, "distinct_min": int(distinct.min())}
print(results)

# %% [markdown]
# ## Summary
#
# - FPS picks each next centre farthest from those chosen (ties to the lower index); the ball query
#   keeps the first points inside a strict radius, in index order, padded with the first; kNN and
#   three-NN interpolation rank by distance, inverse squared distances weighting the three.
# - FPS covers an unevenly dense cloud evenly; random sampling follows the density.
# - A set-abstraction layer sees only relative coordinates inside each ball.
#
# ## Exercises
#
# 1. Add a sixth point at $x = 6$ to `line`. You should see FPS order `[0, 4, 5, 3, 1, 2]`: after
#    $x = 0$ and $x = 10$, $x = 6$ is 4 from both; then $x = 3$ (3 from $x = 0$ and $x = 6$).
# 2. Ask the ball of radius 1.5 around $x = 2$ for `nsample=2`. You should see `[1, 2]`: the first two
#    inside in index order, not the two nearest ($x = 2$ itself, then $x = 1$ or $x = 3$).
# 3. Take four times as many centres (`n_centres`). You should see both covering radii shrink and
#    FPS's lead grow (under `TUTORIAL_SMALL`: 0.42 against 1.03, then 0.17 against 0.57).
