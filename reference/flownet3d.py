r"""FlowNet3D's forward pass in eval mode, NumPy float64, one layer (one equation) per function.

The TF `model_concat_upsa` of FlowNet3D (Liu, Qi & Guibas, CVPR 2019), the network FlowNet3D++
trains (docs/SPECIFICATION.md, "FlowNet3D"); the numbers are `FlowNet3DConfig` (`flownet3d_config.py`). Weights
come as ``params``, the fast model's ``state_dict`` names mapped to arrays
(``{k: v.numpy() for k, v in model.state_dict().items()}``, or the ``params`` that
`flownet3d_config.read_weights_npz` reads from `fast.checkpoint.save_weights`'s file). BatchNorm uses
its running statistics (eval mode).

Notation: :math:`x_i` a point of the level being computed, :math:`x_j` a neighbour, :math:`f` features,
:math:`h` a `shared_mlp`, :math:`[\cdot, \cdot]` concatenation in TF's channel order. Channels-last:
features are ``(N, C)``, grouped neighbourhoods ``(N, K, C)``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._checks import as_float_array, as_int, as_points, as_positive, same_length
from .flownet3d_config import FlowNet3DConfig, parameter_shapes
from .neighbours import ball_query, farthest_point_sample, interpolate_three_nn, knn


class ConvBN(NamedTuple):
    """One shared-MLP layer: 1x1 conv ``weight (C_out, C_in)``, ``bias``, then BatchNorm ``gamma``,
    ``beta``, running ``mean`` and ``var`` (all ``(C_out,)``)."""

    weight: np.ndarray
    bias: np.ndarray
    gamma: np.ndarray
    beta: np.ndarray
    mean: np.ndarray
    var: np.ndarray


def conv1x1(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    r"""A 1x1 convolution over the channel axis: the same affine map at every point.

    .. math:: y = W x + b, \qquad W \in \mathbb R^{C_{out} \times C_{in}}

    x: (..., C_in) -> (..., C_out).
    """
    return x @ weight.T + bias


def batch_norm(x: np.ndarray, gamma, beta, mean, var, eps: float) -> np.ndarray:
    r"""BatchNorm at inference, with the running statistics.

    .. math:: \mathrm{BN}(y) = \gamma \, \frac{y - \mu}{\sqrt{\sigma^2 + \epsilon}} + \beta

    (TF FlowNet3D: :math:`\epsilon = 10^{-3}`.) x: (..., C), the rest (C,).
    """
    return gamma * (x - mean) / np.sqrt(var + eps) + beta


def shared_mlp(x: np.ndarray, layers: list, eps: float) -> np.ndarray:
    r"""The shared MLP :math:`h`: the same layers at every point and neighbour.

    .. math:: h(x) = \rho_L \circ \dots \circ \rho_1(x), \qquad
              \rho_l(y) = \max\!\big(0, \mathrm{BN}_l(W_l y + b_l)\big)

    No layers: the identity. x: (..., C_in) -> (..., C_out); ``layers`` a list of `ConvBN`.
    """
    for layer in layers:
        x = np.maximum(0.0, batch_norm(conv1x1(x, layer.weight, layer.bias), layer.gamma, layer.beta,
                                       layer.mean, layer.var, eps))
    return x


def set_abstraction(xyz, features, npoint: int, radius: float, nsample: int, mlp: list, eps: float):
    r"""PointNet++ set abstraction (TF ``pointnet_sa_module`` with ``use_xyz=True``, max-pool).

    .. math::
        f'_i = \max_{j \in B(x_i)} h\big([x_j - x_i,\ f_j]\big), \qquad
        \{x_i\} = \mathrm{FPS}(\{x_j\}, \text{npoint})

    :math:`B(x_i)`: the first ``nsample`` points with :math:`\|x_j - x_i\| < r` in index order,
    padded with the first found (`ball_query`). Without features (the ``xyz`` input variant, or a
    choice of the caller) :math:`h` sees :math:`x_j - x_i` alone: the relative coordinates come first,
    as TF concatenates them.

    xyz: (N, 3); features: (N, C) or None. Returns (new_xyz (npoint, 3), new_features (npoint, C')).
    """
    xyz = as_points(xyz, "xyz")
    centres = xyz[farthest_point_sample(xyz, npoint)]                 # x_i, (M, 3)
    idx = ball_query(xyz, centres, radius, nsample)                   # j in B(x_i), (M, K)
    grouped = xyz[idx] - centres[:, None, :]                          # x_j - x_i, (M, K, 3)
    if features is not None:
        features = as_float_array(features, "features", shape=(xyz.shape[0], None))
        grouped = np.concatenate([grouped, features[idx]], axis=-1)   # [x_j - x_i, f_j], (M, K, 3 + C)
    return centres, shared_mlp(grouped, mlp, eps).max(axis=1)        # (M, 3), (M, C')


def flow_embedding(xyz1, xyz2, feat1, feat2, k: int, mlp: list, eps: float) -> np.ndarray:
    r"""FlowNet3D's flow embedding (TF ``flow_embedding_module``, ``knn=True``, ``corr_func='concat'``).

    .. math::
        e_i = \max_{j \in \mathcal N_k(x^1_i)} h\big([f^2_j,\ f^1_i,\ x^2_j - x^1_i]\big)

    :math:`\mathcal N_k(x^1_i)`: the ``k`` nearest frame-2 points of frame-1 point :math:`x^1_i`
    (FlowNet3D ignores the layer's radius when ``knn=True``).

    xyz1: (N1, 3); xyz2: (N2, 3); feat1: (N1, C); feat2: (N2, C). Returns (N1, C').
    """
    xyz1, xyz2 = as_points(xyz1, "xyz1"), as_points(xyz2, "xyz2")
    feat1 = as_float_array(feat1, "feat1", shape=(xyz1.shape[0], None))
    feat2 = as_float_array(feat2, "feat2", shape=(xyz2.shape[0], feat1.shape[1]))
    _, idx = knn(xyz2, xyz1, k)                                       # j in N_k(x1_i), (N1, K)
    f1 = np.broadcast_to(feat1[:, None, :], (xyz1.shape[0], idx.shape[1], feat1.shape[1]))
    x = np.concatenate([feat2[idx], f1, xyz2[idx] - xyz1[:, None, :]], axis=-1)  # (N1, K, 2C + 3)
    return shared_mlp(x, mlp, eps).max(axis=1)                        # (N1, C')


def set_upconv(xyz1, xyz2, feat1, feat2, k: int, mlp: list, mlp2: list, eps: float) -> np.ndarray:
    r"""FlowNet3D's set-upconv (TF ``set_upconv_module``, ``knn=True``): from the sparse level
    ``xyz2`` to the dense level ``xyz1``, with the skip features ``feat1``.

    .. math::
        g_i = h_2\Big(\big[\max_{j \in \mathcal N_k(x^1_i)} h_1([f^2_j,\ x^2_j - x^1_i]),\ f^1_i\big]\Big)

    :math:`\mathcal N_k(x^1_i)`: the ``k`` nearest sparse points of dense point :math:`x^1_i`;
    :math:`h_1` may have no layers (the first set-upconv), then it is the identity.

    xyz1: (N1, 3); xyz2: (N2, 3); feat1: (N1, C1); feat2: (N2, C2). Returns (N1, C').
    """
    xyz1, xyz2 = as_points(xyz1, "xyz1"), as_points(xyz2, "xyz2")
    feat1 = as_float_array(feat1, "feat1", shape=(xyz1.shape[0], None))
    feat2 = as_float_array(feat2, "feat2", shape=(xyz2.shape[0], None))
    _, idx = knn(xyz2, xyz1, k)                                       # j in N_k(x1_i), (N1, K)
    x = np.concatenate([feat2[idx], xyz2[idx] - xyz1[:, None, :]], axis=-1)   # (N1, K, C2 + 3)
    pooled = shared_mlp(x, mlp, eps).max(axis=1)                      # max_j h_1, (N1, C)
    return shared_mlp(np.concatenate([pooled, feat1], axis=-1), mlp2, eps)   # (N1, C')


def feature_propagation(xyz1, xyz2, feat1, feat2, mlp: list, eps: float) -> np.ndarray:
    r"""PointNet++ feature propagation (TF ``pointnet_fp_module``): sparse ``xyz2`` to dense ``xyz1``.

    .. math::
        g_i = h\Big(\Big[\frac{\sum_{j \in \mathcal N_3(x^1_i)} w_{ij} f^2_j}{\sum_j w_{ij}},\ f^1_i\Big]\Big),
        \qquad w_{ij} = \frac{1}{\max(\|x^2_j - x^1_i\|, 10^{-10})^2}

    (`interpolate_three_nn` with power 2, as TF's ``three_nn`` returns squared distances). Without
    ``feat1`` (the ``xyz`` variant at level 0) nothing is concatenated.

    xyz1: (N1, 3); xyz2: (N2, 3), N2 >= 3; feat1: (N1, C1) or None; feat2: (N2, C2). Returns (N1, C').
    """
    xyz1 = as_points(xyz1, "xyz1")
    x = interpolate_three_nn(xyz2, feat2, xyz1, power=2.0)            # (N1, C2)
    if feat1 is not None:
        feat1 = as_float_array(feat1, "feat1", shape=(xyz1.shape[0], None))
        x = np.concatenate([x, feat1], axis=-1)                       # (N1, C2 + C1)
    return shared_mlp(x, mlp, eps)


def flow_head(x, mlp: list, weight, bias, eps: float) -> np.ndarray:
    r"""The per-point flow regressor: a shared MLP (128) then a plain 1x1 conv to 3 components.

    .. math:: v_i = W\, h(g_i) + b \qquad \text{(no BatchNorm, no activation on the last layer)}

    x: (N, C). Returns (N, 3).
    """
    return conv1x1(shared_mlp(x, mlp, eps), weight, bias)


def check_params(params, config: FlowNet3DConfig) -> dict:
    """``params`` as float64 arrays, checked against the names and shapes of
    `parameter_shapes(config)`: missing, unexpected or misshapen entries raise one `ValueError`
    listing all of them. ``*.num_batches_tracked`` (a training counter) may be absent."""
    if not isinstance(params, dict):
        raise ValueError(f"params must be a dict of name -> array, got {type(params).__name__}")
    want = parameter_shapes(config)
    optional = {k for k in want if k.endswith(".num_batches_tracked")}
    missing = sorted(set(want) - set(params) - optional)
    unexpected = sorted(set(params) - set(want))
    misshapen = sorted(f"{k}: {np.shape(params[k])} (want {want[k]})"
                       for k in set(want) & set(params) if tuple(np.shape(params[k])) != want[k])
    problems = [f"{what} {items}" for what, items in
                (("missing", missing), ("unexpected", unexpected), ("misshapen", misshapen)) if items]
    if problems:
        raise ValueError(f"params do not match the FlowNet3D configuration ({config.features} variant): "
                         + "; ".join(problems))
    return {k: as_float_array(v, f"params[{k!r}]", allow_empty=True)
            for k, v in params.items() if k not in optional}


def mlp_layers(p: dict, prefix: str) -> list:
    """The `ConvBN` layers ``prefix.0``, ``prefix.1``, ... of a `check_params`-checked dict, for
    calling one layer function by hand (``shared_mlp(x, mlp_layers(p, "fp.mlp"), eps)``)."""
    layers, i = [], 0
    while f"{prefix}.{i}.conv.weight" in p:
        q = f"{prefix}.{i}"
        layers.append(ConvBN(p[f"{q}.conv.weight"], p[f"{q}.conv.bias"], p[f"{q}.bn.weight"],
                             p[f"{q}.bn.bias"], p[f"{q}.bn.running_mean"], p[f"{q}.bn.running_var"]))
        i += 1
    return layers


def flownet3d_forward(params, pc1, pc2, feat1=None, feat2=None, config: FlowNet3DConfig | None = None):
    r"""FlowNet3D in eval mode: the flow of each point of ``pc1`` towards ``pc2``.

    .. math::
        \begin{aligned}
        (X^1_l, F^1_l) &= \mathrm{SA}_l(X^1_{l-1}, F^1_{l-1}),\ (X^2_l, F^2_l) \text{ likewise},
            \quad l = 1, 2 \text{ (shared weights)} \\
        E &= \mathrm{FE}(X^1_2, X^2_2, F^1_2, F^2_2), \quad
            (X_3, F_3) = \mathrm{SA}_3(X^1_2, E), \quad (X_4, F_4) = \mathrm{SA}_4(X_3, F_3) \\
        U_3 &= \mathrm{UP}_1(X_3, X_4, F_3, F_4), \quad
            U_2 = \mathrm{UP}_2(X^1_2, X_3, [F^1_2, E], U_3), \quad
            U_1 = \mathrm{UP}_3(X^1_1, X^1_2, F^1_1, U_2) \\
        V &= u\,\mathrm{head}(\mathrm{FP}(X^1_0, X^1_1, F^1_0, U_1))
        \end{aligned}

    with :math:`X^1_0 = \mathrm{pc1} / u`, :math:`X^2_0 = \mathrm{pc2} / u` and every radius divided by
    :math:`u`, ``config.length_unit`` (1 in FlowNet3D: the network computes in the data's unit).

    ``config`` defaults to the paper's with the variant read off the call: ``rgb`` when ``feat1``
    is given, ``xyz`` (no input features) otherwise. pc1: (N1, 3); pc2: (N2, 3), each with at least
    ``config.sa_npoints[0]`` points; feat1: (N1, 3), feat2: (N2, 3) for ``rgb``, None for ``xyz``.
    Returns (N1, 3) float64.
    """
    if config is None:
        config = FlowNet3DConfig(features="rgb" if feat1 is not None else "xyz")
    if not isinstance(config, FlowNet3DConfig):
        raise ValueError(f"config must be a FlowNet3DConfig, got {type(config).__name__}")
    c = config
    p = check_params(params, c)
    pc1, pc2 = as_points(pc1, "pc1"), as_points(pc2, "pc2")
    for name, pc in (("pc1", pc1), ("pc2", pc2)):
        as_int(pc.shape[0], f"the number of points of {name}", low=c.min_points)
    if c.in_channels == 0:
        given = [n for n, f in (("feat1", feat1), ("feat2", feat2)) if f is not None]
        if given:
            raise ValueError(f"{', '.join(given)} given, but the 'xyz' variant takes no input features")
    else:
        for name, f in (("feat1", feat1), ("feat2", feat2)):
            if f is None:
                raise ValueError(f"{name} is required: the '{c.features}' variant takes {c.in_channels} "
                                 f"feature channels per point")
        feat1 = as_float_array(feat1, "feat1", shape=(None, c.in_channels))
        feat2 = as_float_array(feat2, "feat2", shape=(None, c.in_channels))
        same_length(pc1, feat1, "pc1", "feat1")
        same_length(pc2, feat2, "pc2", "feat2")
    eps = as_positive(c.bn_eps, "config.bn_eps")
    unit = as_positive(c.length_unit, "config.length_unit")
    pc1, pc2 = pc1 / unit, pc2 / unit                                 # X_0 in the network's unit

    def sa(level, xyz, features):
        return set_abstraction(xyz, features, c.sa_npoints[level], c.sa_radii[level] / unit,
                               c.sa_nsamples[level], mlp_layers(p, f"sa{level + 1}.mlp"), eps)

    l1_xyz1, l1_f1 = sa(0, pc1, feat1)                                # X^1_1, F^1_1
    l2_xyz1, l2_f1 = sa(1, l1_xyz1, l1_f1)                            # X^1_2, F^1_2
    l1_xyz2, l1_f2 = sa(0, pc2, feat2)                                # frame 2, the same weights
    l2_xyz2, l2_f2 = sa(1, l1_xyz2, l1_f2)
    emb = flow_embedding(l2_xyz1, l2_xyz2, l2_f1, l2_f2, c.embedding_k, mlp_layers(p, "embedding.mlp"), eps)
    l3_xyz, l3_f = sa(2, l2_xyz1, emb)                                # X_3, F_3
    l4_xyz, l4_f = sa(3, l3_xyz, l3_f)                                # X_4, F_4

    def up(i, xyz1, xyz2, skip, feats):
        return set_upconv(xyz1, xyz2, skip, feats, c.upconv_k, mlp_layers(p, f"up{i}.mlp"),
                          mlp_layers(p, f"up{i}.mlp2"), eps)

    u = up(1, l3_xyz, l4_xyz, l3_f, l4_f)                             # U_3
    u = up(2, l2_xyz1, l3_xyz, np.concatenate([l2_f1, emb], axis=-1), u)   # U_2
    u = up(3, l1_xyz1, l2_xyz1, l1_f1, u)                             # U_1
    g = feature_propagation(pc1, l1_xyz1, feat1, u, mlp_layers(p, "fp.mlp"), eps)
    return unit * flow_head(g, mlp_layers(p, "head.mlp"), p["head.conv.weight"], p["head.conv.bias"], eps)
