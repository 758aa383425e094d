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
# # 2. The FlowNet3D layers, and the shapes through the whole network
#
# FlowNet3D++ keeps FlowNet3D's network (TF `model_concat_upsa`) and changes only the loss. The network
# is four kinds of layer, each in `reference/flownet3d.py` with its equation:
#
# | layer | equation |
# | --- | --- |
# | set abstraction (PointNet++) | $f'_i = \max_{j \in B(x_i)} h([x_j - x_i,\ f_j])$, centres $x_i$ by FPS |
# | flow embedding | $e_i = \max_{j \in \mathcal N_k(x^1_i)} h([f^2_j,\ f^1_i,\ x^2_j - x^1_i])$ |
# | set upconv | $g_i = h_2([\max_{j \in \mathcal N_k(x^1_i)} h_1([f^2_j,\ x^2_j - x^1_i]),\ f^1_i])$ |
# | feature propagation | $g_i = h([\sum_j w_{ij} f^2_j / \sum_j w_{ij},\ f^1_i])$, $w_{ij} = 1/d_{ij}^2$ over 3-NN |
#
# $h$ is a shared MLP (1x1 conv + BatchNorm + ReLU per layer, the same weights at every point). The
# network chains them (skip connections aside) as
#
# $$ V = \mathrm{head} \circ \mathrm{FP} \circ \mathrm{UP}_3 \circ \mathrm{UP}_2 \circ \mathrm{UP}_1 \circ
#    \mathrm{SA}_4 \circ \mathrm{SA}_3 \circ \mathrm{FE}\big(\mathrm{SA}_2 \circ \mathrm{SA}_1(X^1),\
#    \mathrm{SA}_2 \circ \mathrm{SA}_1(X^2)\big). $$
#
# This
# tutorial runs the layers one by one on a FlyingThings3D-like pair, prints the shape after each,
# and checks that chaining them is exactly `flownet3d_forward` and the PyTorch model `fast.FlowNet3D`.

# %%
import numpy as np
import matplotlib.pyplot as plt
import torch

from _tutorial import SMALL, pick, save, table
from fast import FlowNet3D
from fast.data.synthetic import make_pair
from reference import (
    FlowNet3DConfig, feature_propagation, flow_embedding, flow_head, flownet3d_forward, parameter_shapes,
    set_abstraction, set_upconv,
)
from reference.flownet3d import mlp_layers  # the list of ConvBN layers under one state_dict prefix

# %% [markdown]
# ## The input: a pair in FlowNet3D's FlyingThings3D format
#
# `fast.data.synthetic.make_pair` renders a procedural scene (rigid objects before a floor and a wall) from
# two camera poses, as FlyingThings3D's processed files: frame 2 sampled independently of frame 1,
# colours in [0, 1]. As FlowNet3D does, both clouds are centred on frame 1's mean. The paper's
# network takes 2048 points a frame; `TUTORIAL_SMALL` uses its scaled-down copy
# (`FlowNet3DConfig.small()`: 128/64/16/8 centres instead of 1024/256/64/16) on 256 points.

# %%
config = FlowNet3DConfig.small() if SMALL else FlowNet3DConfig()
n_points = pick(2048, 256)
pair = make_pair(np.random.default_rng(0), npoints=n_points)
centre = pair["points1"].mean(axis=0)
pc1, pc2 = pair["points1"] - centre, pair["points2"] - centre
rgb1, rgb2 = pair["color1"], pair["color2"]
print(f"pc1 {pc1.shape}, pc2 {pc2.shape}, colours {rgb1.shape}; flow magnitudes "
      f"{np.linalg.norm(pair['flow'], axis=1).min():.2f}-{np.linalg.norm(pair['flow'], axis=1).max():.2f} m")

# %% [markdown]
# ## Weights
#
# The reference takes its weights as the PyTorch model's `state_dict`, mapped to NumPy. A freshly
# initialised model (Xavier weights, BatchNorm running statistics 0 and 1) is enough to follow the
# shapes; the numbers are the same for trained weights. `parameter_shapes(config)` lists every
# tensor the network holds.

# %%
torch.manual_seed(0)
model = FlowNet3D(config).double().eval()
params = {k: v.detach().numpy() for k, v in model.state_dict().items() if torch.is_tensor(v)}  # not the config
shapes = parameter_shapes(config)
n_weights = sum(int(np.prod(s)) for k, s in shapes.items() if not k.endswith(("running_mean", "running_var",
                                                                               "num_batches_tracked")))
print(f"{len(shapes)} tensors, {n_weights:,} trainable numbers")

# %% [markdown]
# ## The forward pass, layer by layer
#
# The same `set_abstraction` weights see both frames (a Siamese encoder); the flow embedding mixes
# them at level 2; two more set abstractions summarise the embedding; three set-upconvs and a feature
# propagation carry it back to every input point; the head regresses three numbers per point.
# The channel counts follow from the concatenations: sa1 sees $3 + 3 = 6$ channels per neighbour
# ($x_j - x_i$ and the colour), the flow embedding $128 + 128 + 3 = 259$.

# %%
eps = config.bn_eps
rows = []


def sa(level, xyz, feats, name):
    out = set_abstraction(xyz, feats, config.sa_npoints[level], config.sa_radii[level], config.sa_nsamples[level],
                          mlp_layers(params, f"sa{level + 1}.mlp"), eps)
    rows.append((name, f"{out[0].shape[0]} points", out[1].shape[1]))
    return out


def up(i, xyz_dense, xyz_sparse, skip, feats, name):
    out = set_upconv(xyz_dense, xyz_sparse, skip, feats, config.upconv_k, mlp_layers(params, f"up{i}.mlp"),
                     mlp_layers(params, f"up{i}.mlp2"), eps)
    rows.append((name, f"{out.shape[0]} points", out.shape[1]))
    return out


rows.append(("input (frame 1)", f"{pc1.shape[0]} points", rgb1.shape[1]))
l1_xyz1, l1_f1 = sa(0, pc1, rgb1, "sa1, frame 1")
l2_xyz1, l2_f1 = sa(1, l1_xyz1, l1_f1, "sa2, frame 1")
l1_xyz2, l1_f2 = sa(0, pc2, rgb2, "sa1, frame 2 (same weights)")
l2_xyz2, l2_f2 = sa(1, l1_xyz2, l1_f2, "sa2, frame 2 (same weights)")
emb = flow_embedding(l2_xyz1, l2_xyz2, l2_f1, l2_f2, config.embedding_k, mlp_layers(params, "embedding.mlp"), eps)
rows.append(("flow embedding", f"{emb.shape[0]} points", emb.shape[1]))
l3_xyz, l3_f = sa(2, l2_xyz1, emb, "sa3 (on the embedding)")
l4_xyz, l4_f = sa(3, l3_xyz, l3_f, "sa4")
u3 = up(1, l3_xyz, l4_xyz, l3_f, l4_f, "set upconv 1 (level 4 -> 3)")
u2 = up(2, l2_xyz1, l3_xyz, np.concatenate([l2_f1, emb], axis=-1), u3, "set upconv 2 (3 -> 2)")
u1 = up(3, l1_xyz1, l2_xyz1, l1_f1, u2, "set upconv 3 (2 -> 1)")
g = feature_propagation(pc1, l1_xyz1, rgb1, u1, mlp_layers(params, "fp.mlp"), eps)
rows.append(("feature propagation (1 -> 0)", f"{g.shape[0]} points", g.shape[1]))
flow_layers = flow_head(g, mlp_layers(params, "head.mlp"), params["head.conv.weight"], params["head.conv.bias"], eps)
rows.append(("head", f"{flow_layers.shape[0]} points", flow_layers.shape[1]))
print(table(rows, ("layer", "points", "channels")))

# %% [markdown]
# ## Three implementations, one answer
#
# Chaining the layers by hand, `reference.flownet3d_forward` and the PyTorch model (float64, eval mode)
# give the same flow.

# %%
flow_ref = flownet3d_forward(params, pc1, pc2, rgb1, rgb2, config=config)
with torch.no_grad():
    flow_fast = model(torch.from_numpy(pc1)[None], torch.from_numpy(pc2)[None],
                      torch.from_numpy(rgb1)[None], torch.from_numpy(rgb2)[None])[0].numpy()
diff_layers = float(np.abs(flow_layers - flow_ref).max())
diff_fast = float(np.abs(flow_fast - flow_ref).max() / np.abs(flow_ref).max())
print(f"max |layers - flownet3d_forward| = {diff_layers:.2e};  max relative |fast - reference| = {diff_fast:.2e}")

# %% [markdown]
# ## Nothing sees absolute positions
#
# Every layer looks at coordinate *differences* ($x_j - x_i$), and FPS, the ball query and kNN depend
# only on distances: moving both clouds by the same vector changes the flow only by rounding. (This is
# also why FlowNet3D centres its inputs only for numerical range, not for the network's sake.)

# %%
shift = np.array([5.0, -3.0, 10.0])
flow_shifted = flownet3d_forward(params, pc1 + shift, pc2 + shift, rgb1, rgb2, config=config)
diff_shift = float(np.abs(flow_shifted - flow_ref).max())
print(f"max |flow(pc + t) - flow(pc)| = {diff_shift:.2e}")

# %%
fig, axes = plt.subplots(1, 5, figsize=(15, 3.2), sharex=True, sharey=True)
levels = [(pc1, "input", rgb1.shape[1]), (l1_xyz1, "level 1 (sa1)", l1_f1.shape[1]),
          (l2_xyz1, "level 2 (sa2, embedding)", emb.shape[1]), (l3_xyz, "level 3 (sa3)", l3_f.shape[1]),
          (l4_xyz, "level 4 (sa4)", l4_f.shape[1])]
for ax, (xyz, name, channels) in zip(axes, levels):
    ax.scatter(pc1[:, 0], pc1[:, 2], s=1, c="0.85")
    ax.scatter(xyz[:, 0], xyz[:, 2], s=max(2, 3000 / len(xyz) ** 1.2), c="C3")
    ax.set_title(f"{name}\n({len(xyz)}, {channels})", fontsize=9)
    ax.set_xlabel("x (m)")
axes[0].set_ylabel("z, depth (m)")
fig.suptitle("Frame 1 at each level of the encoder (top view), with (points, channels)", y=1.04)
save(fig, "02_levels")

# %%
results = {"rows": rows, "diff_layers": diff_layers, "diff_fast": diff_fast, "diff_shift": diff_shift,
           "n_weights": n_weights, "flow_shape": list(flow_ref.shape)}
print({k: v for k, v in results.items() if k != "rows"})

# %% [markdown]
# ## Summary
#
# - FlowNet3D is four set-abstraction levels (shared by both frames up to the flow embedding), a flow
#   embedding that groups frame-2 neighbours around each frame-1 centre, set upconvs and feature
#   propagation back to every input point, and a per-point head.
# - The layers chained by hand, `reference.flownet3d_forward` and the torch model give one answer.
# - Every layer sees coordinate differences: a common translation does not change the flow.
#
# ## Exercises
#
# 1. Rotate both clouds by 90 degrees about the vertical axis and rotate the flow back. You should
#    see it differ from the original flow by as much as the flow itself is large (under
#    `TUTORIAL_SMALL`: 0.11 against a largest component of 0.14): translation invariance is built
#    in, rotation invariance is not.
# 2. Swap `rgb1` and `rgb2`. You should see the flow change (by up to 0.06 under `TUTORIAL_SMALL`):
#    colours are features the layers mix, not just labels.
# 3. Print `shapes` for `FlowNet3DConfig()` and for `FlowNet3DConfig.small()`. You should see the
#    same tensors with the same shapes: the small configuration keeps every layer width and changes
#    only how many centres each level samples, so weights carry over between the two.
