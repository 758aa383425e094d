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
# # 3. The losses: L2, point-to-plane (Eq. 2) and cosine distance
#
# FlowNet3D is trained with an L2 loss on the flow vectors. FlowNet3D++ (Sec. 3.1) adds two
# geometric terms, and trains on
#
# $$ \mathcal L = \mathcal L_2 + \lambda_p \mathcal L_{pp} + \lambda_{\cos} \mathcal L_{\cos},
#    \qquad \lambda_p = 1.3,\ \lambda_{\cos} = 0.9 . $$
#
# This tutorial takes each term from `reference/losses.py`, evaluates it on vectors you can check by
# hand, and redraws the paper's Fig. 3 (the energy contours of $\mathcal L_2$ and of
# $\mathcal L_2 + \lambda_{\cos} \mathcal L_{\cos}$ around a ground-truth vector) from the code.

# %%
import numpy as np
import matplotlib.pyplot as plt

from _tutorial import pick, save, table
from reference import (
    combined_loss, cosine_loss, cosine_loss_grad, estimate_normals, l2_loss, l2_loss_grad, point_to_plane_loss,
)

# %% [markdown]
# ## L2 and the cosine distance on two vectors
#
# $$ \mathcal L_2 = \frac1{|V|}\sum_i \|v_i - v_i^{gt}\|_2, \qquad
#    \mathcal L_{\cos} = \frac1{|V'|}\sum_i \Big(1 - \frac{v_i \cdot v_i^{gt}}{\|v_i\|\,\|v_i^{gt}\|}\Big) $$
#
# The paper's $\mathcal L_2$ is the norm, not its square (FlowNet3D's own loss, $\frac12\|\cdot\|^2$,
# is `squared_l2_loss`). The paper writes the cosine *similarity*; minimising that would turn every
# vector around, so the distance $1 - \cos$ is meant (docs/SPECIFICATION.md, "Losses").
#
# Ground truth $v^{gt} = (1, 0, 0)$. The prediction $v_0 = (1.5, 0, 0)$ is too long; $v_1 = (1, 0.5, 0)$
# points the wrong way. Both are 0.5 from the ground truth, so $\mathcal L_2$ cannot tell them apart.
# $v_0$ has the right direction ($\mathcal L_{\cos} = 0$); $v_1$ is $\arctan(0.5) = 26.57°$ off,
# $\mathcal L_{\cos} = 1 - 1/\sqrt{1.25} = 0.1056$.

# %%
gt = np.array([[1.0, 0.0, 0.0]])
v0, v1 = np.array([[1.5, 0.0, 0.0]]), np.array([[1.0, 0.5, 0.0]])
lam_cos = 0.9
two = {name: (l2_loss(v, gt), cosine_loss(v, gt), l2_loss(v, gt) + lam_cos * cosine_loss(v, gt))
       for name, v in (("v0", v0), ("v1", v1))}
print(table([(k, *v) for k, v in two.items()], ("prediction", "L2", "L_cos", "L2 + 0.9 L_cos")))

# %% [markdown]
# The two terms pull in different directions. $\nabla\mathcal L_2$ is the unit vector from
# $v^{gt}$ to $v$, whatever the error's size; $\nabla\mathcal L_{\cos}$ is perpendicular to $v$
# (the cosine does not change when $v$ is scaled), so it only turns $v$, never stretches it. The
# hand-written gradients of `reference/losses.py` show it:

# %%
g_l2, g_cos = l2_loss_grad(v1, gt)[0], cosine_loss_grad(v1, gt)[0]
cos_grad_dot_v = float(g_cos @ v1[0])
print("grad L2    at v1:", g_l2.round(4), " |grad| =", round(float(np.linalg.norm(g_l2)), 4))
print("grad L_cos at v1:", g_cos.round(4), " grad . v1 =", round(cos_grad_dot_v, 12))

# %% [markdown]
# ## The paper's Fig. 3, from the code
#
# The energy of one predicted vector $v = (v_x, v_y, 0)$ is the loss of a one-point cloud. The red
# contour is $\mathcal L_2 = 0.5$, a circle around $v^{gt}$; the blue one is
# $\mathcal L_2 + 0.9\,\mathcal L_{\cos} = 0.5$. Along the ground-truth direction the two coincide
# ($\mathcal L_{\cos}=0$ there); sideways the blue contour pulls in: $v_1$ now lies *outside* it,
# penalised more than $v_0$.

# %%
n_grid = pick(161, 61)
xs, ys = np.linspace(-0.2, 2.2, n_grid), np.linspace(-1.2, 1.2, n_grid)
e_l2 = np.empty((n_grid, n_grid))
e_cos = np.empty((n_grid, n_grid))
for a, y in enumerate(ys):
    for b, x in enumerate(xs):
        v = np.array([[x, y, 0.0]])
        e_l2[a, b], e_cos[a, b] = l2_loss(v, gt), cosine_loss(v, gt)
e_comb = e_l2 + lam_cos * e_cos

fig, ax = plt.subplots(figsize=(5.5, 5))
ax.contour(xs, ys, e_l2, levels=[0.25, 0.5, 0.75], colors="C3", linestyles=[":", "-", ":"])
ax.contour(xs, ys, e_comb, levels=[0.25, 0.5, 0.75], colors="C0", linestyles=[":", "-", ":"])
for name, v, c in (("$v_0$", v0, "C2"), ("$v_1$", v1, "C1"), ("$v^{gt}$", gt, "k")):
    ax.annotate("", xy=v[0, :2], xytext=(0, 0), arrowprops=dict(arrowstyle="->", color=c, lw=2))
    ax.text(v[0, 0] + 0.03, v[0, 1] + 0.05, name, color=c, fontsize=12)
ax.plot([], [], c="C3", label=r"$\mathcal{L}_2$ = 0.25, 0.5, 0.75")
ax.plot([], [], c="C0", label=r"$\mathcal{L}_2 + 0.9\,\mathcal{L}_{\cos}$ = 0.25, 0.5, 0.75")
ax.set_aspect("equal")
ax.set_xlabel("$v_x$")
ax.set_ylabel("$v_y$")
ax.legend(loc="lower left", fontsize=8)
ax.set_title("Energy contours around $v^{gt}$ (paper Fig. 3)")
save(fig, "03_fig3_contours")

# %% [markdown]
# How much does the blue contour pull in? Along the circle $\|v - v^{gt}\| = 0.5$ the combined energy
# is $0.5 + 0.9\,\mathcal L_{\cos}$, largest where the angle to $v^{gt}$ is largest, at
# $\arcsin(0.5) = 30°$, where $\mathcal L_{\cos} = 1 - \cos 30° = 0.134$.

# %%
theta = np.linspace(0, 2 * np.pi, pick(720, 180), endpoint=False)
on_circle = gt + 0.5 * np.stack([np.cos(theta), np.sin(theta), 0 * theta], axis=1)
excess = np.array([cosine_loss(v[None], gt) for v in on_circle])
max_excess, max_angle = float(excess.max()), float(np.degrees(np.arctan2(*on_circle[excess.argmax(), [1, 0]])))
print(f"largest L_cos on the L2 = 0.5 circle: {max_excess:.4f} at an angle of {abs(max_angle):.1f} deg")

# %% [markdown]
# ## Point-to-plane (Eq. 2)
#
# $$ \mathcal L_{pp} = \frac{1}{|V|}\sum_{i} \big(n(x_j)^\top (w_i - x_j)\big)^2, \qquad w_i = x_i + v_i,
#    \quad j = \text{nearest neighbour of } w_i \text{ in frame 2} $$
#
# The paper's Eq. 2 is written differently:
#
# $$ \mathcal L_{pp} = \sum_{\mathbf x_s \in \mathcal X_s}
#    \big\|\mathbf n(\mathbf x_t)^\top (\mathbf x_s - \mathbf x_t)\big\|^2 , $$
#
# a *sum* over "source points" $\mathbf x_s$, $\mathbf x_t$ the closest target point. Two readings are
# the project's, not the paper's: the source points are the *warped* frame-1 points
# $w_i = x_i + v_i$ (only then does the loss depend on the prediction $v$), and the sum is a *mean*
# over them, like $\mathcal L_2$ and $\mathcal L_{\cos}$, so that $\lambda_p = 1.3$ weighs the
# same against them whatever the number of points (a sum over FlowNet3D's 2048 points would make
# it 2048 times larger). `docs/SPECIFICATION.md` ("Losses") records both decisions.
#
# The warped frame-1 point $w_i$ is asked to lie on the tangent plane of frame 2 at its nearest
# point; sliding *along* the surface costs nothing. On a plane $z = 0$ (normals $(0,0,1)$), the
# point $x = (0.3, 0.2, 0.5)$ with the flow $(0, 0, -0.4)$ lands 0.1 above the plane: $\mathcal L_{pp}
# = 0.01$. The flow $(0.2, 0.1, -0.5)$ lands on the plane, somewhere else: $\mathcal L_{pp} = 0$.

# %%
g = np.linspace(-1, 1, 9)
plane = np.stack([*np.meshgrid(g, g, indexing="ij"), np.zeros((9, 9))], axis=-1).reshape(-1, 3)
plane_normals = estimate_normals(plane, k=8, viewpoint=(0.0, 0.0, 1.0))
x_src = np.array([[0.3, 0.2, 0.5]])
pp_above = point_to_plane_loss(x_src, np.array([[0.0, 0.0, -0.4]]), plane, plane_normals)
pp_on = point_to_plane_loss(x_src, np.array([[0.2, 0.1, -0.5]]), plane, plane_normals)
print(f"L_pp 0.1 above the plane: {pp_above:.6f};  on the plane, elsewhere: {pp_on:.2e}")

# %% [markdown]
# ## What each term sees on a moving surface
#
# A sphere moves rigidly; frame 2 is sampled *independently* of frame 1 (as in FlyingThings3D: there
# is no point-to-point correspondence), and its normals come from `estimate_normals` (PCA over 16
# neighbours). We perturb the ground-truth flow by the same amount $\sigma$ either *along* the surface
# (tangential) or *across* it (normal). $\mathcal L_2$ is the same for both; $\mathcal L_{pp}$ sees only
# the normal error (about $\sigma^2$), the cosine term sees both.

# %%
rng = np.random.default_rng(0)
n_sphere, sigma = pick(2048, 512), 0.05


def on_sphere(n: int) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


motion = np.array([0.3, -0.1, 0.2])
pc1 = on_sphere(n_sphere)
pc2 = on_sphere(n_sphere) + motion
normals2 = estimate_normals(pc2, k=16, viewpoint=motion)          # inward: the sign does not matter
flow_gt = np.tile(motion, (n_sphere, 1))
radial = pc1                                                       # the sphere's normal at pc1
tangent = np.cross(radial, rng.normal(size=(n_sphere, 3)))
tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
cases = {"ground truth": flow_gt, "tangential error": flow_gt + sigma * tangent,
         "normal error": flow_gt + sigma * radial}
terms = {name: (l2_loss(v, flow_gt), point_to_plane_loss(pc1, v, pc2, normals2), cosine_loss(v, flow_gt),
                combined_loss(pc1, v, flow_gt, pc2, normals2))
         for name, v in cases.items()}
print(table([(k, *v) for k, v in terms.items()], ("prediction", "L2", "L_pp", "L_cos", "L (combined)")))
print(f"sigma^2 = {sigma**2:.4g}")

# %% [markdown]
# With the ground truth itself $\mathcal L_{pp}$ is not exactly 0: frame 2 is a different sample of
# the surface, and its PCA normals are estimates. That floor is what the network can at best reach.

# %%
fig, ax = plt.subplots(figsize=(6, 3.2))
names = list(terms)
width = 0.25
for t, (label, c) in enumerate((("L2", "C3"), ("L_pp x 100", "C2"), ("L_cos x 10", "C0"))):
    scale = (1, 100, 10)[t]
    ax.bar(np.arange(3) + (t - 1) * width, [terms[n][t] * scale for n in names], width, label=label, color=c)
ax.set_xticks(range(3), names)
ax.set_ylabel("loss")
ax.legend()
ax.set_title(f"Same L2, different geometry (sphere, sigma = {sigma})")
save(fig, "03_terms_on_sphere")

# %%
results = {"two": two, "cos_grad_dot_v": cos_grad_dot_v, "max_excess": max_excess, "max_angle": abs(max_angle),
           "pp_above": pp_above, "pp_on": pp_on, "terms": terms, "sigma": sigma}
print(results)

# %% [markdown]
# ## Summary
#
# - $\mathcal L_2$ measures how far a predicted vector is from the truth, $\mathcal L_{\cos}$ only
#   its direction (its gradient is perpendicular to $v$), $\mathcal L_{pp}$ only how far the warped
#   point is from the target surface (blind to sliding along it).
# - Fig. 3's contours come out of the code: the cosine term pulls the $\mathcal L_2$ circle in
#   sideways, most at 30 degrees from the ground truth.
# - The paper's Eq. 2 is a sum over source points; the project's loss is its mean over the warped
#   points.
#
# ## Exercises
#
# 1. Set `lam_cos = 3`. You should see the blue contour pinch in much further sideways (the
#    combined energy at $v_1$ rises from 0.595 to 0.817) while it still touches the red circle
#    along the ground-truth direction, where $\mathcal L_{\cos} = 0$.
# 2. Set `sigma = 0.2` on the sphere. You should see $\mathcal L_{pp}$ of the normal error grow
#    about 18 times (0.0021 to 0.038 under `TUTORIAL_SMALL`: quadratic, $\sigma^2$ grows 16 times)
#    and $\mathcal L_2$ 4 times.
# 3. Flip the sign of `normals2`. You should see every value of $\mathcal L_{pp}$ unchanged: it
#    squares the signed distance, so the normals' orientation does not matter.
