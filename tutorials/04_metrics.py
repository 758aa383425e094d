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
# # 4. The metrics: EPE, ACC, ADE and outliers
#
# FlowNet3D reports the end-point error (EPE) and an accuracy at two thresholds (ACC 0.05 and 0.10);
# FlowNet3D++ (Sec. 4.1) adds the **average angle deviation error** (ADE), because two predictions
# can be equally far from the ground truth and still point in different directions. KITTI papers
# also count outliers. `reference/metrics.py::scene_flow_metrics` computes them all, per sample:
#
# $$ e_i = \|v_i - v_i^{gt}\|, \qquad \mathrm{EPE} = \frac1{|V|}\sum_i e_i, \qquad
#    \mathrm{ACC}(t) = \frac1{|V|}\,\big|\{i : e_i \le t \ \lor\ e_i/\|v_i^{gt}\| \le t\}\big| $$
#
# $$ \mathrm{ADE} = \arccos\Big(\frac1{|V'|}\sum_{i\in V'} \cos(v_i, v_i^{gt})\Big), \qquad
#    \mathrm{outliers} = \frac1{|V|}\,\big|\{i : e_i > 0.3 \ \lor\ e_i/\|v_i^{gt}\| > 0.1\}\big| $$
#
# ($V'$: the valid points whose ground truth moves.)

# %%
import numpy as np
import matplotlib.pyplot as plt

from _tutorial import pick, save, table
from reference import scene_flow_metrics

KEYS = ("epe", "acc05", "acc10", "ade_deg", "outliers")

# %% [markdown]
# ## Four points, by hand
#
# | point | $v^{gt}$ | $v$ | $e$ | $e/\|v^{gt}\|$ | ACC .05 | ACC .10 | outlier |
# | --- | --- | --- | --- | --- | --- | --- | --- |
# | 0 | (1, 0, 0) | (1.04, 0, 0) | 0.04 | 0.04 | yes | yes | no |
# | 1 | (0, 2, 0) | (0, 2.15, 0) | 0.15 | 0.075 | no | yes | no |
# | 2 | (0, 0, 0.5) | (0, 0, 0.9) | 0.40 | 0.8 | no | no | yes |
# | 3 | (0, 0, 0) | (0, 0, 0) | 0 | 0 (0/0 := 0) | yes | yes | no |
#
# EPE $= 0.59 / 4 = 0.1475$, ACC(0.05) $= 0.5$, ACC(0.10) $= 0.75$, outliers $= 0.25$. Every
# moving prediction points exactly along its ground truth, so ADE $= 0°$ (over the three moving
# points; the static one has no direction).

# %%
gt4 = np.array([[1.0, 0, 0], [0, 2, 0], [0, 0, 0.5], [0, 0, 0]])
pred4 = np.array([[1.04, 0, 0], [0, 2.15, 0], [0, 0, 0.9], [0, 0, 0]])
m4 = scene_flow_metrics(pred4, gt4)
print(table([(k, float(m4[k])) for k in KEYS] + [("n_moving", m4["n_moving"])], ("metric", "value")))

# %% [markdown]
# ## Equal EPE, different angles: what ADE adds
#
# A random flow field with magnitudes between 0.1 and 2. Prediction **A** overshoots every vector by
# 0.08 *along* its direction; prediction **B** misses it by 0.08 *sideways*. Every point has the same
# error in both, so EPE, ACC and outliers are identical; only ADE separates them. B's ADE is
# $\arccos$ of the mean of $\|v^{gt}\| / \sqrt{\|v^{gt}\|^2 + 0.08^2}$.

# %%
rng = np.random.default_rng(0)
n = pick(4096, 512)
direction = rng.normal(size=(n, 3))
direction /= np.linalg.norm(direction, axis=1, keepdims=True)
gt = direction * rng.uniform(0.1, 2.0, (n, 1))
side = np.cross(direction, rng.normal(size=(n, 3)))
side /= np.linalg.norm(side, axis=1, keepdims=True)
err = 0.08                                                     # off the ACC thresholds: no rounding ties
pred_a = gt + err * direction                                  # right direction, too long
pred_b = gt + err * side                                       # right length (almost), wrong direction
m_a, m_b = scene_flow_metrics(pred_a, gt), scene_flow_metrics(pred_b, gt)
print(table([(k, float(m_a[k]), float(m_b[k])) for k in KEYS], ("metric", "A: along", "B: sideways")))
gt_norm = np.linalg.norm(gt, axis=1)
ade_b_closed_form = float(np.degrees(np.arccos(np.mean(gt_norm / np.hypot(gt_norm, err)))))
print(f"B's ADE in closed form: {ade_b_closed_form:.4f} deg")

# %% [markdown]
# ## The angle of the mean cosine is not the mean angle
#
# The paper defines ADE as $\arccos$ of the *mean cosine*, not the mean of the angles. $\arccos$ is
# concave on $[0, 1]$, so by Jensen's inequality ADE is never smaller than the mean angle when every
# angle is under 90°: it weighs the large deviations more. `scene_flow_metrics` follows the paper; the
# mean angle is
# computed here only for comparison.

# %%
cos_b = np.einsum("ij,ij->i", pred_b, gt) / (np.linalg.norm(pred_b, axis=1) * gt_norm)
mean_angle_b = float(np.degrees(np.arccos(np.clip(cos_b, -1, 1))).mean())
print(f"B: ADE (angle of the mean cosine) {m_b['ade_deg']:.3f} deg, mean of the angles {mean_angle_b:.3f} deg")

# %% [markdown]
# ## Two protocols
#
# The later papers (HPLFlowNet, PointPWC-Net, FLOT, PV-RAFT) count a point as accurate with a *strict*
# `<` and divide by $\|v^{gt}\| + 10^{-4}$. A static point predicted to move by exactly 0.05 is
# accurate at 0.05 for FlowNet3D ($e \le t$) and not for the later papers: on a scene of such points
# ACC(0.05) is 100 % or 0 % depending on the protocol alone. Numbers from the two families of papers
# are not comparable.

# %%
static_gt = np.zeros((8, 3))
off_by_005 = np.tile([0.05, 0.0, 0.0], (8, 1))
acc_fn3d = scene_flow_metrics(off_by_005, static_gt)["acc05"]
acc_hpl = scene_flow_metrics(off_by_005, static_gt, protocol="hpl")["acc05"]
print(f"ACC(0.05): flownet3d protocol {acc_fn3d:.2f}, hpl protocol {acc_hpl:.2f}")

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw=dict(width_ratios=[1.3, 1]))
ax = axes[0]                                                    # the construction, drawn in a plane
for k, length in enumerate((0.15, 0.3, 0.6, 1.0)):
    o, d, s_ = np.array([0.0, -0.45 * k]), np.array([1.0, 0.0]), np.array([0.0, 1.0])
    for v, c, lab in ((length * d, "k", "ground truth"), ((length + err) * d, "C2", "A: along"),
                      (length * d + err * s_, "C1", "B: sideways")):
        ax.annotate("", xy=o + v, xytext=o, arrowprops=dict(arrowstyle="->", color=c, lw=1.5))
        if k == 0:
            ax.plot([], [], c=c, label=lab)
    ax.text(o[0] + length + err + 0.05, o[1] - 0.03,
            f"B is {np.degrees(np.arctan2(err, length)):.0f} deg off", fontsize=8)
ax.set_xlim(-0.05, 1.5)
ax.set_ylim(-1.55, 0.2)
ax.set_aspect("equal")
ax.axis("off")
ax.legend(fontsize=8, loc="upper right")
ax.set_title(f"the same error ({err}), two directions")
ax = axes[1]
labels = ["EPE\nx 100", "ACC(0.05)\nx 100", "outliers\nx 100", "ADE\n(deg)"]
for t, (m, c, lab) in enumerate(((m_a, "C2", "A: along"), (m_b, "C1", "B: sideways"))):
    ax.bar(np.arange(4) + (t - 0.5) * 0.35, [100 * m["epe"], 100 * m["acc05"], 100 * m["outliers"], m["ade_deg"]],
           0.35, color=c, label=lab)
ax.set_xticks(range(4), labels)
ax.legend()
ax.set_title("only ADE tells them apart")
save(fig, "04_equal_epe_different_angle")

# %%
results = {"m4": {k: float(m4[k]) for k in KEYS}, "m_a": {k: float(m_a[k]) for k in KEYS},
           "m_b": {k: float(m_b[k]) for k in KEYS}, "ade_b_closed_form": ade_b_closed_form,
           "mean_angle_b": mean_angle_b, "acc_fn3d": float(acc_fn3d), "acc_hpl": float(acc_hpl)}
print(results)

# %% [markdown]
# ## Summary
#
# - EPE is the mean error length; ACC(t) the share of points within $t$ absolutely or relatively;
#   outliers the share beyond 0.3 m or 10 %; ADE the angle of the mean cosine.
# - Predictions can tie on every length-based metric and differ only in ADE.
# - FlowNet3D's and HPLFlowNet's protocols differ on ties and static points: compare a number only
#   with numbers of the same protocol.
#
# ## Exercises
#
# 1. Set `err = 0.04`. You should see ACC(0.05) and ACC(0.10) of both predictions reach 1.0 (every
#    error under both thresholds) and B's ADE fall to about 5.2 degrees from about 10.
# 2. Score `-gt` against `gt`, and zeros against `gt`. You should see ADE 180 and 90 degrees: a flow
#    reversed is as wrong in angle as it gets, and zero flow counts as perpendicular (cosine 0).
# 3. Move the static points of the last cell by 0.049 instead of 0.05. You should see both protocols
#    give ACC(0.05) = 1.0: they disagree only on errors exactly at the threshold (and relative errors
#    of static points).
