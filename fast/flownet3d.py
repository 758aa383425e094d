r"""FlowNet3D (Liu, Qi & Guibas, CVPR 2019) in PyTorch, layer for layer the TF `model_concat_upsa`.

The network FlowNet3D++ trains (docs/SPECIFICATION.md, "FlowNet3D"); its numbers live in `FlowNet3DConfig`
(`reference/flownet3d_config.py`, a torch-free table both sides read). Given two clouds it returns
the flow of every point of the first:

    pc1, pc2 --sa1, sa2 (shared weights)--> level-2 points and features of each frame
             --flow embedding (frame 2 around frame 1)--> sa3 --> sa4
             --set-upconv x3 (with skips)--> feature propagation to all points --> head --> flow

Features are channels-last, `(B, N, C)` per point and `(B, M, K, C)` per neighbour, and a "1x1
convolution" is a Linear on the last axis, the same map TF's `conv2d(kernel [1, 1])` computes. Every
concatenation keeps TF's channel order, so TF FlowNet3D weights port by transposing each kernel.
A first layer fed a concatenation of gathered neighbour features is computed block by block
(`SharedMLP.forward_concat`: project the N source points, then gather), the same map with a third
fewer FLOPs than projecting the gathered copies (10.9 instead of 16.2 GFLOP a training sample at
2048 points); `reference/flownet3d.py` computes the plain concatenation, and the tests compare.
The max-pool over the neighbours is taken before the last layer's BatchNorm and ReLU, which commute
with it per channel (`SharedMLP.forward_pool`, `_PooledBNReLU`; statistics still over every
neighbour), so that layer's normalisation, activation and pooling run on `(B, M, C)`, not
`(B, M, K, C)`; the tests check values, gradients and running statistics against the plain order.
Neighbour search (`fast.neighbours`) selects indices and carries no gradient; the gathered
coordinates and features do. Two frames of one size go through sa1/sa2's neighbour search as one
batch (one FPS loop), while in training each keeps its own BatchNorm statistics, as TF's two calls.

Weights travel as a NumPy `.npz` of the state dict (`fast.checkpoint.save_weights` /
`model_from_weights`), which `reference.flownet3d_config.read_weights_npz` reads without torch:

    model = FlowNet3D(FlowNet3DConfig(features="xyz"))      # the paper's net, no colour input
    flow = model(pc1, pc2)                                  # (B, N, 3) from (B, N, 3) clouds
    fast.checkpoint.save_weights(model, "flownet3d_xyz.npz")
    model = fast.checkpoint.model_from_weights("flownet3d_xyz.npz")   # strict: any mismatch is a ValueError
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn

# the plain layer table (torch-free, no forward computation)
from reference.flownet3d_config import FlowNet3DConfig

from ._checks import as_batched, same_batch
from .neighbours import ball_query, farthest_point_sample, interpolate_three_nn, knn

__all__ = ["FlowNet3D", "FlowNet3DConfig", "SetAbstraction", "FlowEmbedding", "SetUpConv",
           "FeaturePropagation", "FlowHead", "SharedMLP", "flownet3d_forward", "load_params",
           "bn_momentum_at", "config_differences", "check_same_config"]


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[b, idx[b, ...]]`` for every batch element: (B, N, C) and (B, *S) int64 -> (B, *S, C)."""
    b, c = x.shape[0], x.shape[-1]
    flat = idx.reshape(b, -1, 1).expand(-1, -1, c)                   # (B, prod(S), C)
    return x.gather(1, flat).reshape(*idx.shape, c)


class Conv1x1(nn.Linear):
    """A 1x1 convolution on channels-last features, ``y = x W^T + b``; Glorot-uniform weights and
    zero bias, as TF's ``xavier_initializer`` (fan-in C_in, fan-out C_out for a 1x1 kernel)."""

    def reset_parameters(self) -> None:
        nn.init.xavier_uniform_(self.weight)
        nn.init.zeros_(self.bias)


class ConvBNReLU(nn.Module):
    """``relu(BN(x W^T + b))``, TF's ``tf_util.conv2d(..., bn=True)``; the ReLU runs in place on
    the BatchNorm output (BatchNorm's backward keeps its input, not its output)."""

    def __init__(self, c_in: int, c_out: int, eps: float, momentum: float):
        super().__init__()
        self.conv = Conv1x1(c_in, c_out)
        self.bn = nn.BatchNorm1d(c_out, eps=eps, momentum=momentum)

    def forward(self, x: torch.Tensor) -> torch.Tensor:             # (M, C_in) -> (M, C_out)
        return self.bn(self.conv(x)).relu_()


def _bn_factor(bn: nn.BatchNorm1d) -> float:
    """The running-average factor `nn.BatchNorm1d.forward` would use, counting the batch as it does."""
    if bn.training and bn.track_running_stats:
        bn.num_batches_tracked.add_(1)
        if bn.momentum is None:
            return 1.0 / float(bn.num_batches_tracked)
    return 0.0 if bn.momentum is None else bn.momentum


class _PooledBNReLU(torch.autograd.Function):
    r""":math:`\max_k \mathrm{relu}(s_c (y_{rkc} - \mu_c) + \beta_c) = \mathrm{relu}(s_c (\hat y_{rc} - \mu_c)
    + \beta_c)`, :math:`\hat y_{rc} = \max_k y_{rkc}` where :math:`s_c = \gamma_c / \sigma_c \ge 0`
    and :math:`\min_k` where :math:`s_c < 0` (an affine map with a positive slope and the ReLU are
    non-decreasing, so they commute with the maximum; a negative slope turns it into the minimum).

    ``y`` ``(R, K, C)``; ``mean``, ``invstd`` ``(C,)`` are the statistics BatchNorm normalises with:
    over all ``R K`` rows in training (the gradient then flows through them as well, written out
    in `backward`), the running ones in eval mode. The map only ever touches the ``(R, K, C)``
    tensor to select, and in `backward` once to write its gradient: BatchNorm's gradient through the
    batch statistics is an affine function of ``y`` per channel, plus the selected entries' own term.
    Ties within ``K`` (the ball query's padding repeats a neighbour) send the whole gradient to one
    of the equal entries, where ``amax`` splits it: equal rows have equal inputs all the way down,
    so the gradients of the parameters and inputs are the same sums. At a scale of exactly 0 the
    pooled value is the constant ``relu(beta)`` and the two take different subgradients for gamma.
    """

    @staticmethod
    def forward(ctx, y, weight, bias, mean, invstd, training: bool):
        scale = weight * invstd                                      # (C,) s = gamma / sigma
        neg = weight < 0
        if any(ctx.needs_input_grad[:3]):
            sel, arg = y.max(dim=1)                                  # (R, C), (R, C)
            if bool(neg.any()):
                low, arg_low = y.min(dim=1)
                sel, arg = torch.where(neg, low, sel), torch.where(neg, arg_low, arg)
        else:                                                        # no gradient: no indices
            sel = y.amax(dim=1)
            if bool(neg.any()):
                sel = torch.where(neg, y.amin(dim=1), sel)
            arg = None
        out = torch.addcmul(bias - mean * scale, sel, scale).relu_()  # (R, C)
        if arg is not None:
            ctx.save_for_backward(y, sel, arg, out, weight, mean, invstd)
        ctx.training = training
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        y, sel, arg, out, weight, mean, invstd = ctx.saved_tensors
        g = grad * (out > 0)                                         # (R, C) through the ReLU
        d_beta = g.sum(0)                                            # (C,)
        d_gamma = (g * (sel - mean)).sum(0) * invstd                 # (C,) sum g x_hat
        d_y = None
        if ctx.needs_input_grad[0]:
            scale = weight * invstd
            if ctx.training:                                         # through mean and variance
                n = y.shape[0] * y.shape[1]
                slope = -scale * invstd * d_gamma / n                # (C,) coefficient of y
                d_y = torch.addcmul(-scale * d_beta / n - slope * mean, y, slope)   # (R, K, C)
            else:
                d_y = torch.zeros_like(y)
            d_y.scatter_add_(1, arg.unsqueeze(1), (g * scale).unsqueeze(1))      # the selected entries
        return d_y, d_gamma, d_beta, None, None, None


def pooled_bn_relu(bn: nn.BatchNorm1d, y: torch.Tensor) -> torch.Tensor:
    """``relu(bn(y)).amax(dim=1)`` for ``y`` ``(R, K, C)``, pooling first (`_PooledBNReLU`); in
    training the batch statistics pool all ``R K`` rows and update the running ones as ``bn`` would."""
    factor = _bn_factor(bn)
    if bn.training:
        with torch.no_grad():                                        # statistics only; running update
            _, mean, invstd = torch.native_batch_norm(y.reshape(-1, y.shape[-1]), None, None,
                                                      bn.running_mean, bn.running_var, True, factor, bn.eps)
    else:
        mean, invstd = bn.running_mean, torch.rsqrt(bn.running_var + bn.eps)
    return _PooledBNReLU.apply(y, bn.weight, bn.bias, mean, invstd, bn.training)


class Grouped(NamedTuple):
    """The neighbourhood copy ``gather(feats, idx)`` of per-point features, ``(B, M, K, C)``, kept
    as the pair ``feats (B, N, C)``, ``idx (B, M, K)`` until a `SharedMLP` has projected ``feats``."""

    feats: torch.Tensor
    idx: torch.Tensor


class SharedMLP(nn.Sequential):
    """The same MLP applied to every point (and every neighbour), layers of `ConvBNReLU`.

    BatchNorm statistics pool every point and neighbour of every sample, as TF's
    ``batch_norm_for_conv2d`` (moments over batch, points and neighbours). No layers: the identity.
    """

    def __init__(self, c_in: int, widths: tuple, eps: float, momentum: float):
        layers = []
        for c_out in widths:
            layers.append(ConvBNReLU(c_in, c_out, eps, momentum))
            c_in = c_out
        super().__init__(*layers)
        self.out_channels = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:             # (..., C_in) -> (..., C_out)
        if not len(self):
            return x
        lead = x.shape[:-1]
        y = x.reshape(-1, x.shape[-1])                               # (M, C_in), one BN sample a row
        for layer in self:
            y = layer(y)
        return y.reshape(*lead, y.shape[-1])

    def forward_concat(self, pieces: list, groups: int = 1) -> torch.Tensor:
        r"""``self(torch.cat(pieces, -1))``, the pieces in channel order, without the concatenation.

        The first layer is linear in each block of its input, :math:`W [p_1, \dots, p_n] + b =
        \sum_q W_q p_q + b`, so each column block :math:`W_q` multiplies its piece where the piece
        is smallest: a `Grouped` piece on its N source points before the gather (K times fewer
        products: the bulk of the flow embedding's and set-upconvs' cost), a ``(B, M, 1, C)`` piece
        once per centre. Pieces broadcast to ``(B, M, K, C_q)``; without layers they are concatenated.
        ``groups`` > 1: the batch stacks that many equal groups (frames) whose BatchNorm statistics
        stay apart in training, as if the MLP were called on each group in turn.
        """
        return self._grouped(pieces, groups, pool=False)

    def forward_pool(self, pieces: list, groups: int = 1) -> torch.Tensor:
        r"""``self.forward_concat(pieces, groups).amax(dim=2)``, the max-pool over the neighbours
        ``(B, M, K, C) -> (B, M, C)``, taken before the last layer's BatchNorm and ReLU
        (`pooled_bn_relu`: the same values, and the same gradients, with that layer's BatchNorm,
        ReLU and pooling passing over the ``(B, M, K, C)`` tensor three times (statistics, selection,
        gradient) instead of about ten)."""
        return self._grouped(pieces, groups, pool=True)

    def _grouped(self, pieces: list, groups: int, pool: bool) -> torch.Tensor:
        if groups > 1 and self.training and len(self):
            split = [[Grouped(*fi) for fi in zip(p.feats.chunk(groups), p.idx.chunk(groups))]
                     if isinstance(p, Grouped) else p.chunk(groups) for p in pieces]
            return torch.cat([self._grouped(list(group), 1, pool) for group in zip(*split)])
        if not len(self):
            full = [gather(p.feats, p.idx) if isinstance(p, Grouped) else p for p in pieces]
            lead = torch.broadcast_shapes(*(f.shape[:-1] for f in full))
            y = torch.cat([f.expand(*lead, f.shape[-1]) for f in full], dim=-1)
            return y.amax(dim=2) if pool else y
        y = self._first_conv(pieces)                                 # (B, M, K, C_1)
        lead = y.shape[:-1]
        y = y.reshape(-1, y.shape[-1])                               # (B M K, C_1), one BN sample a row
        last = len(self) - 1 if pool else len(self)
        for i, layer in enumerate(self):
            if i:
                y = layer.conv(y)                                    # (B M K, C_i)
            if i < last:
                y = layer.bn(y).relu_()
        if not pool:
            return y.reshape(*lead, y.shape[-1])
        b, m, k = lead
        return pooled_bn_relu(self[last].bn, y.reshape(b * m, k, -1)).reshape(b, m, -1)   # (B, M, C')

    def _first_conv(self, pieces: list) -> torch.Tensor:
        """``W [p_1, ..., p_n] + b`` block by block, ``(B, M, K, C_1)``: each block's product where it
        is smallest (a `Grouped` block on its source points, the bias joining the first small block),
        then one `_GatherSum` of the gathered, per-centre and full ``(B, M, K, C_q)`` terms."""
        conv = self[0].conv
        blocks, start = [], 0
        for p in pieces:
            x = p.feats if isinstance(p, Grouped) else p
            blocks.append((p, x, conv.weight[:, start:start + x.shape[-1]]))   # (C_1, C_q) W_q
            start += x.shape[-1]
        if start != conv.in_features:
            raise ValueError(f"pieces hold {start} channels but the MLP takes {conv.in_features}")
        lead = torch.broadcast_shapes(*(p.idx.shape if isinstance(p, Grouped) else p.shape[:-1] for p in pieces))
        kind = [0 if isinstance(p, Grouped) else 2 if tuple(x.shape[:-1]) == tuple(lead) else 1
                for p, x, _ in blocks]                               # gathered, per centre, full
        grouped, small, full = ([b for b, t in zip(blocks, kind) if t == want] for want in range(3))
        parts, bias = [], conv.bias
        for _, x, w in grouped + small:                              # W_q p_q (+ b) on the few rows
            parts.append(torch.addmm(bias, x.reshape(-1, x.shape[-1]), w.T).view(*x.shape[:-1], -1)
                         if bias is not None else x @ w.T)
            bias = None
        if len(grouped) == 1 and len(small) <= 1 and len(full) == 1 and len(lead) == 3:
            (p, _, _), (_, x, w) = grouped[0], full[0]
            return _GatherSum.apply(parts[0], p.idx, parts[1] if small else None, x, w)
        y = None                                                     # any other layout: plain sums
        for (p, _, _), part in zip(grouped + small, parts):
            part = gather(part, p.idx) if isinstance(p, Grouped) else part
            y = part if y is None else y + part
        for _, x, w in full:
            y = x @ w.T + (y if y is not None else bias)
        return y


class _GatherSum(torch.autograd.Function):
    r"""``gather(P, idx) + Q + X W^T``, ``(B, M, K, C)``: the first layer of a grouped MLP summed
    into one tensor in place. ``P`` ``(B, N, C)`` per source point, ``idx`` ``(B, M, K)``, ``Q``
    ``(B, M, 1, C)`` per centre or None, ``X`` ``(B, M, K, C_x)`` with ``W`` ``(C, C_x)``. Written
    as one function so that autograd does not copy the in-place sums back (``CopySlices``);
    the backward is the three terms' own: scatter-add over ``idx``, a sum over K, two products."""

    @staticmethod
    def forward(ctx, p, idx, q, x, w):
        b, m, k = idx.shape
        flat = idx.reshape(b, -1, 1).expand(-1, -1, p.shape[-1])     # (B, M K, C)
        y = p.gather(1, flat)                                        # (B, M K, C)
        y4 = y.view(b, m, k, -1)
        if q is not None:
            y4.add_(q)
        y.view(-1, y.shape[-1]).addmm_(x.reshape(-1, x.shape[-1]), w.T)
        ctx.save_for_backward(flat, x, w)
        ctx.n, ctx.has_q = p.shape[1], q is not None
        return y4

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        flat, x, w = ctx.saved_tensors
        b, m, k, c = grad.shape
        g2 = grad.reshape(-1, c)                                     # (B M K, C)
        d_p = d_q = d_x = d_w = None
        if ctx.needs_input_grad[0]:
            d_p = grad.new_zeros(b, ctx.n, c).scatter_add_(1, flat, grad.reshape(b, -1, c))
        if ctx.has_q and ctx.needs_input_grad[2]:
            d_q = grad.sum(2, keepdim=True)                          # (B, M, 1, C)
        if ctx.needs_input_grad[3]:
            d_x = (g2 @ w).view(x.shape)                             # (B, M, K, C_x)
        if ctx.needs_input_grad[4]:
            d_w = g2.T @ x.reshape(-1, x.shape[-1])                  # (C, C_x)
        return d_p, None, d_q, d_x, d_w


class SetAbstraction(nn.Module):
    r"""PointNet++ set abstraction (TF ``pointnet_sa_module``, ``use_xyz=True``, max-pool).

    :math:`f'_i = \max_{j \in B(x_i)} h([x_j - x_i, f_j])` at the farthest-point-sampled centres
    :math:`x_i`, :math:`B` the ball query; without features :math:`h` sees :math:`x_j - x_i` alone.
    """

    def __init__(self, npoint: int, radius: float, nsample: int, c_in: int, mlp: tuple,
                 eps: float, momentum: float):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp = SharedMLP(3 + c_in, mlp, eps, momentum)
        self.out_channels = self.mlp.out_channels

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None, frames: int = 1):
        # xyz (B, N, 3), features (B, N, C) or None; frames > 1: the batch stacks that many frames,
        # one neighbour search for all, BatchNorm statistics per frame in training (`forward_concat`)
        new_xyz = gather(xyz, farthest_point_sample(xyz, self.npoint))   # (B, M, 3)   x_i
        idx = ball_query(xyz, new_xyz, self.radius, self.nsample)         # (B, M, K)   j in B(x_i)
        dx = gather(xyz, idx) - new_xyz.unsqueeze(2)                      # (B, M, K, 3) x_j - x_i
        pieces = [dx] if features is None else [dx, Grouped(features, idx)]   # [x_j - x_i, f_j]
        return new_xyz, self.mlp.forward_pool(pieces, frames)              # (B, M, 3), (B, M, C')


class FlowEmbedding(nn.Module):
    r"""FlowNet3D's flow embedding (TF ``flow_embedding_module``, ``knn=True``, ``corr_func='concat'``).

    :math:`e_i = \max_{j \in \mathcal N_k(x^1_i)} h([f^2_j, f^1_i, x^2_j - x^1_i])`, the :math:`k`
    nearest frame-2 points of each frame-1 point.
    """

    def __init__(self, k: int, c_in: int, mlp: tuple, eps: float, momentum: float):
        super().__init__()
        self.k = k
        self.mlp = SharedMLP(2 * c_in + 3, mlp, eps, momentum)
        self.out_channels = self.mlp.out_channels

    def forward(self, xyz1, xyz2, feat1, feat2) -> torch.Tensor:
        # xyz1 (B, N1, 3), xyz2 (B, N2, 3), feat1 (B, N1, C), feat2 (B, N2, C)
        _, idx = knn(xyz2, xyz1, self.k)                                  # (B, N1, K)
        dx = gather(xyz2, idx) - xyz1.unsqueeze(2)                        # (B, N1, K, 3)  x2_j - x1_i
        pieces = [Grouped(feat2, idx), feat1.unsqueeze(2), dx]            # [f2_j, f1_i (B, N1, 1, C), dx]
        return self.mlp.forward_pool(pieces)                              # (B, N1, C')


class SetUpConv(nn.Module):
    r"""FlowNet3D's set-upconv (TF ``set_upconv_module``, ``knn=True``): sparse -> dense level.

    :math:`g_i = h_2([\max_{j \in \mathcal N_k(x^1_i)} h_1([f^2_j, x^2_j - x^1_i]),\ f^1_i])`, the
    :math:`k` nearest sparse points of each dense point; :math:`h_1` may be empty (the identity).
    """

    def __init__(self, k: int, c_in: int, c_skip: int, mlp: tuple, mlp2: tuple,
                 eps: float, momentum: float):
        super().__init__()
        self.k = k
        self.mlp = SharedMLP(c_in + 3, mlp, eps, momentum)
        self.mlp2 = SharedMLP(self.mlp.out_channels + c_skip, mlp2, eps, momentum)
        self.out_channels = self.mlp2.out_channels

    def forward(self, xyz1, xyz2, feat1, feat2) -> torch.Tensor:
        # xyz1 (B, N1, 3) dense, xyz2 (B, N2, 3) sparse, feat1 (B, N1, C1) skip, feat2 (B, N2, C2)
        _, idx = knn(xyz2, xyz1, self.k)                                  # (B, N1, K)
        dx = gather(xyz2, idx) - xyz1.unsqueeze(2)                        # (B, N1, K, 3)  x2_j - x1_i
        x = self.mlp.forward_pool([Grouped(feat2, idx), dx])              # (B, N1, C')
        return self.mlp2(torch.cat([x, feat1], dim=-1))                   # (B, N1, C'')


class FeaturePropagation(nn.Module):
    r"""PointNet++ feature propagation (TF ``pointnet_fp_module``) to the dense points.

    :math:`g_i = h([\sum_j w_{ij} f^2_j / \sum_j w_{ij},\ f^1_i])` over the three nearest sparse
    points, :math:`w_{ij} = 1 / \max(\|x^2_j - x^1_i\|, 10^{-10})^2`; no :math:`f^1`: nothing is
    concatenated.
    """

    def __init__(self, c_in: int, mlp: tuple, eps: float, momentum: float):
        super().__init__()
        self.mlp = SharedMLP(c_in, mlp, eps, momentum)
        self.out_channels = self.mlp.out_channels

    def forward(self, xyz1, xyz2, feat1, feat2) -> torch.Tensor:
        # xyz1 (B, N1, 3) dense, xyz2 (B, N2, 3) sparse, feat1 (B, N1, C1) or None, feat2 (B, N2, C2)
        x = interpolate_three_nn(xyz2, feat2, xyz1, power=2.0)            # (B, N1, C2)
        if feat1 is not None:
            x = torch.cat([x, feat1], dim=-1)                             # (B, N1, C2 + C1)
        return self.mlp(x)                                                # (B, N1, C')


class FlowHead(nn.Module):
    """The per-point regressor: `SharedMLP` (128) then a plain 1x1 conv to 3 (bias, no BN, no ReLU)."""

    def __init__(self, c_in: int, mlp: tuple, eps: float, momentum: float):
        super().__init__()
        self.mlp = SharedMLP(c_in, mlp, eps, momentum)
        self.conv = Conv1x1(self.mlp.out_channels, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:              # (B, N, C) -> (B, N, 3)
        return self.conv(self.mlp(x))


class FlowNet3D(nn.Module):
    """FlowNet3D; ``forward(pc1, pc2, feat1=None, feat2=None)`` returns the flow of ``pc1``'s points.

    Clouds are ``(B, N, 3)`` (or unbatched ``(N, 3)``; the output follows), each frame with at least
    ``config.sa_npoints[0]`` points, the two frames' counts free. The ``rgb`` variant needs colours
    ``feat1`` ``(B, N1, 3)`` and ``feat2`` ``(B, N2, 3)``; ``xyz`` takes none. Inputs must have the
    parameters' dtype and device (``model.double()``, ``model.to(device)``).
    """

    def __init__(self, config: FlowNet3DConfig | None = None):
        super().__init__()
        if config is None:
            config = FlowNet3DConfig()
        if not isinstance(config, FlowNet3DConfig):
            raise ValueError(f"config must be a FlowNet3DConfig, got {type(config).__name__}")
        self.config = c = config
        bn = dict(eps=c.bn_eps, momentum=c.bn_momentum)

        def sa(level: int, c_in: int) -> SetAbstraction:
            return SetAbstraction(c.sa_npoints[level], c.sa_radii[level] / c.length_unit, c.sa_nsamples[level], c_in,
                                  c.sa_mlps[level], **bn)

        self.sa1 = sa(0, c.in_channels)                                   # shared by both frames
        self.sa2 = sa(1, self.sa1.out_channels)                           # shared by both frames
        self.embedding = FlowEmbedding(c.embedding_k, self.sa2.out_channels, c.embedding_mlp, **bn)
        self.sa3 = sa(2, self.embedding.out_channels)
        self.sa4 = sa(3, self.sa3.out_channels)
        k, mlps, mlp2s = c.upconv_k, c.upconv_mlps, c.upconv_mlp2s
        self.up1 = SetUpConv(k, self.sa4.out_channels, self.sa3.out_channels, mlps[0], mlp2s[0], **bn)
        self.up2 = SetUpConv(k, self.up1.out_channels, self.sa2.out_channels + self.embedding.out_channels,
                             mlps[1], mlp2s[1], **bn)
        self.up3 = SetUpConv(k, self.up2.out_channels, self.sa1.out_channels, mlps[2], mlp2s[2], **bn)
        self.fp = FeaturePropagation(self.up3.out_channels + c.in_channels, c.fp_mlp, **bn)
        self.head = FlowHead(self.fp.out_channels, c.head_mlp, **bn)

    def forward(self, pc1, pc2, feat1=None, feat2=None) -> torch.Tensor:
        pc1, pc2, feat1, feat2, unbatched = self._check_inputs(pc1, pc2, feat1, feat2)
        unit = self.config.length_unit                                    # u: lengths in the net's unit
        pc1, pc2 = pc1 / unit, pc2 / unit
        l1_xyz1, l1_f1, l2_xyz1, l2_f1, l2_xyz2, l2_f2 = self._encode(pc1, pc2, feat1, feat2)
        emb = self.embedding(l2_xyz1, l2_xyz2, l2_f1, l2_f2)              # (B, 256, 128)
        l3_xyz, l3_f = self.sa3(l2_xyz1, emb)                             # (B, 64, 3), (B, 64, 256)
        l4_xyz, l4_f = self.sa4(l3_xyz, l3_f)                             # (B, 16, 3), (B, 16, 512)
        up = self.up1(l3_xyz, l4_xyz, l3_f, l4_f)                         # (B, 64, 256)
        up = self.up2(l2_xyz1, l3_xyz, torch.cat([l2_f1, emb], dim=-1), up)  # (B, 256, 256)
        up = self.up3(l1_xyz1, l2_xyz1, l1_f1, up)                        # (B, 1024, 256)
        x = self.fp(pc1, l1_xyz1, feat1, up)                              # (B, N, 256)
        flow = self.head(x) * unit                                        # (B, N, 3), back to input units
        return flow[0] if unbatched else flow

    def _encode(self, pc1, pc2, feat1, feat2):
        """sa1 and sa2 on both frames, with shared weights; BatchNorm statistics per frame in
        training, as TF's two calls. Frames of one size go through the neighbour search together."""
        if pc1.shape != pc2.shape:
            l1_xyz1, l1_f1 = self.sa1(pc1, feat1)                         # (B, 1024, 3), (B, 1024, 64)
            l2_xyz1, l2_f1 = self.sa2(l1_xyz1, l1_f1)                     # (B, 256, 3), (B, 256, 128)
            l1_xyz2, l1_f2 = self.sa1(pc2, feat2)
            l2_xyz2, l2_f2 = self.sa2(l1_xyz2, l1_f2)
            return l1_xyz1, l1_f1, l2_xyz1, l2_f1, l2_xyz2, l2_f2
        b = pc1.shape[0]
        feats = None if feat1 is None else torch.cat([feat1, feat2])      # (2B, N, C)
        l1_xyz, l1_f = self.sa1(torch.cat([pc1, pc2]), feats, frames=2)   # (2B, 1024, 3), (2B, 1024, 64)
        l2_xyz, l2_f = self.sa2(l1_xyz, l1_f, frames=2)                   # (2B, 256, 3), (2B, 256, 128)
        return l1_xyz[:b], l1_f[:b], l2_xyz[:b], l2_f[:b], l2_xyz[b:], l2_f[b:]

    def _check_inputs(self, pc1, pc2, feat1, feat2):
        ref = next(self.parameters())
        pc1, unbatched1 = as_batched(pc1, "pc1")
        pc2, unbatched2 = as_batched(pc2, "pc2")
        if unbatched1 != unbatched2:
            raise ValueError(f"pc1 and pc2 must both be batched (B, N, 3) or both (N, 3), got "
                             f"{'un' if unbatched1 else ''}batched pc1 and {'un' if unbatched2 else ''}batched pc2")
        same_batch(pc1, pc2, "pc1", "pc2")
        feats = {"feat1": feat1, "feat2": feat2}
        if self.config.in_channels == 0:
            given = [name for name, f in feats.items() if f is not None]
            if given:
                raise ValueError(f"{', '.join(given)} given, but this is the 'xyz' variant, which takes no "
                                 f"input features (build FlowNet3DConfig(features='rgb') to use colours)")
        else:
            for (name, f), pc, pc_name in zip(feats.items(), (pc1, pc2), ("pc1", "pc2")):
                if f is None:
                    raise ValueError(f"{name} is required: the '{self.config.features}' variant takes "
                                     f"{self.config.in_channels} feature channels per point")
                f, unbatched_f = as_batched(f, name, dim=self.config.in_channels)
                if unbatched_f != unbatched1 or f.shape[:2] != pc.shape[:2]:
                    raise ValueError(f"{name} must have shape {tuple(pc.shape[:2]) + (self.config.in_channels,)} "
                                     f"to match {pc_name} (unbatched: without the batch axis), got "
                                     f"{tuple(f.shape[1:]) if unbatched_f else tuple(f.shape)}")
                feats[name] = f
        tensors = {"pc1": pc1, "pc2": pc2, **{k: v for k, v in feats.items() if v is not None}}
        for name, t in tensors.items():
            if t.dtype != ref.dtype:
                raise ValueError(f"{name} has dtype {t.dtype} but the model's parameters are {ref.dtype}; "
                                 f"cast the input or the model (model.double() / model.float())")
            if t.device != ref.device:
                raise ValueError(f"{name} is on {t.device} but the model is on {ref.device}")
        need = self.config.min_points
        for name, t in (("pc1", pc1), ("pc2", pc2)):
            if t.shape[1] < need:
                raise ValueError(f"{name} has {t.shape[1]} points but sa1 samples {need}; each frame needs "
                                 f"at least {need} points (config.sa_npoints[0])")
        return pc1, pc2, feats["feat1"], feats["feat2"], unbatched1

    def zero_embedding_feature_weights(self) -> None:
        """Zero the flow embedding's first-layer weights on the two frames' features, keeping those on
        the displacement `x2_j - x1_i` (an initialisation; the architecture is unchanged).

        At TF's Glorot initialisation the 2 x 128 feature channels dominate that layer's 3 displacement
        channels, and the whole network sits at the zero-flow plateau for thousands of steps before
        it finds the motion (`benchmarks/results/learnability.md`); from zero, the features come in
        as their weights learn. `python -m fast.train --embedding-init zero-features` calls this.
        """
        conv = self.embedding.mlp[0].conv                             # columns [f2_j (C), f1_i (C), dx (3)]
        with torch.no_grad():
            conv.weight[:, :conv.in_features - 3] = 0.0

    def set_bn_momentum(self, momentum: float) -> None:
        """Set every BatchNorm's momentum (PyTorch convention: 1 - TF's ``bn_decay``)."""
        if not 0.0 <= float(momentum) <= 1.0:
            raise ValueError(f"momentum must be in [0, 1], got {momentum}")
        for m in self.modules():
            if isinstance(m, nn.BatchNorm1d):
                m.momentum = float(momentum)

    # --- the state dict carries the configuration: loading weights never changes the model silently
    def get_extra_state(self) -> dict:
        """``state_dict()["_extra_state"]``: ``{"config": self.config.to_dict()}`` (plain JSON types,
        so ``torch.load(..., weights_only=True)`` reads it)."""
        return {"config": self.config.to_dict()}

    def set_extra_state(self, state) -> None:
        """Check that a state dict's configuration is this model's (`config_differences`)."""
        config = state.get("config") if isinstance(state, dict) else None
        if config is None:
            raise ValueError(f"state dict's {EXTRA_STATE_KEY!r} holds no 'config' (got {state!r})")
        check_same_config(self.config, config, "the state dict")

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """`nn.Module.load_state_dict`, after checking the configuration the weights were saved with:
        weights of another configuration (say sa npoints 128 64 16 8 and embedding k 16 into the
        paper's 1024 ... and 64, which have the same shapes) are a `ValueError` naming each field that
        differs, before anything is copied. A state dict without a configuration (written before it
        carried one) is a `ValueError` when ``strict``; `fast.load_model` reads such a checkpoint's
        ``model_config`` instead."""
        if strict and EXTRA_STATE_KEY not in state_dict:
            raise ValueError(f"the state dict carries no configuration ({EXTRA_STATE_KEY!r}), so it cannot be "
                             f"checked against this model's; load a checkpoint with fast.load_model (which "
                             f"reads its 'model_config'), or pass strict=False to skip the check")
        return super().load_state_dict(state_dict, strict=strict, assign=assign)


def bn_momentum_at(samples_seen: int, initial: float = 0.5, rate: float = 0.5,
                   every: int = 200_000, floor: float = 0.01) -> float:
    """TF FlowNet3D's BatchNorm schedule in PyTorch's convention: ``max(floor, initial *
    rate ** (samples_seen // every))`` (TF: ``bn_decay = min(0.99, 1 - momentum)``, staircase)."""
    if isinstance(samples_seen, bool) or not isinstance(samples_seen, (int, np.integer)) or samples_seen < 0:
        raise ValueError(f"samples_seen must be a non-negative integer, got {samples_seen!r}")
    return max(floor, initial * rate ** (int(samples_seen) // every))


def load_params(model: FlowNet3D, params: dict) -> FlowNet3D:
    """Load a name -> array mapping into ``model``, strictly: missing, unexpected or misshapen
    entries raise one `ValueError` listing all of them (never a silently half-loaded model).
    ``bn.num_batches_tracked`` counters may be absent (they do not change the forward pass)."""
    if not isinstance(params, dict):
        raise ValueError(f"params must be a dict of name -> array, got {type(params).__name__}")
    state = {k: v for k, v in model.state_dict().items() if k != EXTRA_STATE_KEY}   # the config: not an array
    optional = {k for k in state if k.endswith(".num_batches_tracked")}
    missing = sorted(set(state) - set(params) - optional)
    unexpected = sorted(set(params) - set(state))
    misshapen = sorted(f"{k}: {tuple(np.shape(params[k]))} (want {tuple(state[k].shape)})"
                       for k in set(state) & set(params) if tuple(np.shape(params[k])) != tuple(state[k].shape))
    problems = [f"{what} {items}" for what, items in
                (("missing", missing), ("unexpected", unexpected), ("misshapen", misshapen)) if items]
    if problems:
        raise ValueError("params do not match the FlowNet3D configuration: " + "; ".join(problems))
    with torch.no_grad():
        for k, v in params.items():
            v = torch.as_tensor(np.asarray(v) if not isinstance(v, torch.Tensor) else v)
            if state[k].is_floating_point() and not bool(torch.isfinite(v).all()):
                raise ValueError(f"params[{k!r}] has a non-finite value (NaN or inf)")
            state[k].copy_(v)
    return model


def flownet3d_forward(params: dict, pc1, pc2, feat1=None, feat2=None,
                      config: FlowNet3DConfig | None = None) -> torch.Tensor:
    """The reference's functional form (`reference.flownet3d.flownet3d_forward`): eval-mode flow
    ``(N, 3)`` (or ``(B, N, 3)``) of ``pc1`` for the weights ``params`` (state-dict names).

    ``config`` defaults to the paper's, with the variant read off the call (``rgb`` if ``feat1``
    is given, else ``xyz``). Computes in the dtype of ``pc1`` on its device.
    """
    if config is None:
        config = FlowNet3DConfig(features="rgb" if feat1 is not None else "xyz")
    pc1_t, _ = as_batched(pc1, "pc1")
    model = FlowNet3D(config).to(device=pc1_t.device, dtype=pc1_t.dtype)
    model = load_params(model, params).eval()
    with torch.no_grad():
        return model(pc1, pc2, feat1, feat2)


# --------------------------------------------------------------------------------------------------
# the configuration a state dict carries (FlowNet3D.get_extra_state / set_extra_state)
# --------------------------------------------------------------------------------------------------
EXTRA_STATE_KEY = "_extra_state"   # where nn.Module.state_dict puts get_extra_state()


def config_differences(a, b) -> list[str]:
    """``"field: A vs B"`` for every field where configurations ``a`` and ``b`` (each a `FlowNet3DConfig`
    or its `to_dict`) differ, over the whole `to_dict` (a field added later is compared too; one absent
    from an older dict takes its default, as `FlowNet3DConfig.from_dict` gives it)."""
    da, db = (c.to_dict() if isinstance(c, FlowNet3DConfig) else FlowNet3DConfig.from_dict(dict(c)).to_dict()
              for c in (a, b))
    return [f"{k}: {da.get(k)!r} vs {db.get(k)!r}" for k in sorted(set(da) | set(db)) if da.get(k) != db.get(k)]


def check_same_config(model_config: FlowNet3DConfig, other, source: str = "the state dict") -> None:
    """A `ValueError` naming each field where ``other`` (``source``'s configuration) differs from the
    model's; ``other`` may be a `FlowNet3DConfig` or its `to_dict`."""
    try:
        diffs = config_differences(other, model_config)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: its configuration is not a FlowNet3DConfig: {exc}") from None
    if diffs:
        raise ValueError(f"{source} was saved from another FlowNet3D configuration than this model's; "
                         f"fields that differ (saved vs model): {'; '.join(diffs)}")
