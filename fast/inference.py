r"""Using a trained FlowNet3D on your own clouds: `load_model` and `predict_flow`.

    import fast
    model = fast.load_model("flownet3dpp-xyz")         # a shipped model, a .npz weights file or a checkpoint
    flow = fast.predict_flow(model, pc1, pc2)          # (N1, 3) NumPy -> (N1, 3) NumPy, flow of every point of pc1

**Clouds of any size.** The network is trained on a fixed number of points per frame
(``npoints``, 2048 in FlowNet3D, drawn at random from each file's 8192), and its neighbourhoods
(ball-query radii, the number of neighbours) only mean what they meant in training at that density.
`predict_flow` therefore never feeds it a whole large cloud. It uses FlowNet3D's own evaluation
procedure, repeated sampling: ``pc1``'s points are shuffled and cut into chunks of ``npoints``
(the last one filled up with points of the first), each chunk goes through the network with
``npoints`` points of ``pc2`` drawn without replacement, and every point of ``pc1`` receives the
flow predicted for it in its chunk (points that sit in two chunks, the mean of both). Each chunk
is a uniform random subsample of the whole scene, the distribution the network was trained on.
``reorderings`` R repeats this with R independent shuffles and averages (FlowNet3D's test-time
averaging; it also smooths the dependence on which points share a chunk). Clouds of at most
``npoints`` points go through in one pass, in the input order for R = 1 (frames with fewer than
the network's ``sa_npoints[0]`` points are padded with repeated points).

``npoints`` defaults to the model's own training ``npoints``, which weight files and checkpoints
record (`fast.checkpoint`), else (a file written before they did) to ``2 * config.sa_npoints[0]``
(FlowNet3D's ratio: 2048 points into sa1's 1024).

**Scale.** FlowNet3D's radii are in FlyingThings3D's metres (scenes of about 30 x 16 x 35 m).
Data at another scale (a 30 cm object, a lidar sweep of 100 m) is brought into that range with
``scale`` (3 per-axis factors, or one number): the clouds are multiplied by it before the network
and the flow divided by it after, so the result is in the input's units.
"""
from __future__ import annotations

import numbers
from pathlib import Path

import numpy as np
import torch

from ._checks import as_batched, as_int, as_positive, same_batch
from .checkpoint import load_checkpoint, model_from_checkpoint, model_from_weights
from .flownet3d import FlowNet3D, gather

__all__ = ["load_model", "predict_flow", "shipped_models", "MODELS_DIR", "SHIPPED_MODELS"]

MODELS_DIR = Path(__file__).resolve().parent / "models"
#: the models the package ships as ``fast/models/<name>.npz`` (`fast.checkpoint.save_weights`'s format)
SHIPPED_MODELS = {
    "flownet3d-xyz": "FlowNet3D, xyz input (coordinates only), trained with the L2 loss",
    "flownet3dpp-xyz": "FlowNet3D++, xyz input, trained with L2 + point-to-plane + cosine",
}


def shipped_models(models_dir=None) -> list[str]:
    """The names `load_model` resolves: the ``.npz`` files present in ``fast/models/``."""
    folder = Path(models_dir) if models_dir is not None else MODELS_DIR
    return sorted(p.stem for p in folder.glob("*.npz")) if folder.is_dir() else []


def load_model(name_or_path, device="cpu", dtype=None, models_dir=None) -> FlowNet3D:
    """A trained `FlowNet3D` in eval mode, strictly loaded.

    ``name_or_path`` is a shipped model's name (``"flownet3d-xyz"``, ``"flownet3dpp-xyz"``: the
    ``.npz`` files in ``fast/models/``, or in ``models_dir``), a ``.npz`` weights file written by
    `fast.checkpoint.save_weights`, or a checkpoint (``best.pt`` / ``last.pt``) written by
    ``python -m fast.train``. Strict: a missing, unexpected or misshapen weight, or a configuration
    that does not match the weights (a checkpoint whose ``model_config`` differs from the one its state
    dict was saved with), is a `ValueError` naming the difference. What the model was trained at
    (`fast.checkpoint.TrainedAt`) is kept as ``model.trained_npoints`` (`predict_flow`'s default chunk
    size) and ``model.data_scale`` (None, with a warning, for a file that does not record them).
    ``dtype`` casts the parameters (default: as saved).
    """
    if isinstance(name_or_path, str) and not name_or_path.endswith((".npz", ".pt", ".pth")) and \
            "/" not in name_or_path and "\\" not in name_or_path:
        folder = Path(models_dir) if models_dir is not None else MODELS_DIR
        path = folder / f"{name_or_path}.npz"
        if not path.is_file():
            have = shipped_models(folder)
            expected = sorted(SHIPPED_MODELS)
            raise ValueError(
                f"no model named {name_or_path!r}: available here {have or 'none'} (in {folder}); the package "
                f"ships {expected}" + ("" if set(expected) <= set(have) else ", not all of them present in this copy")
                + "; or give the path of a .npz weights file or a fast.train checkpoint")
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ValueError(f"model file {path} does not exist (give a shipped name: "
                             f"{shipped_models(models_dir) or sorted(SHIPPED_MODELS)}, a .npz or a checkpoint)")
    if path.suffix == ".npz":
        model = model_from_weights(path)
    else:
        model = model_from_checkpoint(load_checkpoint(path), f"checkpoint {path}")
    if dtype is not None:
        model = model.to(dtype)
    return model.to(device).eval()


def default_npoints(model) -> int:
    """The points per chunk `predict_flow` feeds ``model``: its training ``npoints`` if known, else
    ``2 * config.sa_npoints[0]`` (FlowNet3D: 2048 for 1024); 2048 for a model without a config."""
    known = getattr(model, "trained_npoints", None)
    if known:
        return int(known)
    config = getattr(model, "config", None)
    return 2 * config.sa_npoints[0] if config is not None else 2048


def _min_points(model) -> int:
    config = getattr(model, "config", None)
    return config.min_points if config is not None else 1


def _scale_vector(scale, like: torch.Tensor) -> torch.Tensor:
    if scale is None:
        return torch.ones(3, dtype=like.dtype, device=like.device)
    if isinstance(scale, numbers.Real) and not isinstance(scale, bool):
        scale = (scale,) * 3
    scale = [as_positive(v, "scale") for v in scale]
    if len(scale) != 3:
        raise ValueError(f"scale must be one factor or 3 (x, y, z), got {len(scale)}")
    return torch.tensor(scale, dtype=like.dtype, device=like.device)   # (3,)


def predict_flow(model: torch.nn.Module, pc1, pc2, feat1=None, feat2=None, reorderings: int = 1, scale=None,
                 generator: torch.Generator | None = None, npoints: int | None = None,
                 chunks_per_pass: int = 8):
    """The flow of every point of frame 1 ``pc1`` towards frame 2 ``pc2``, as predicted by ``model``.

    ``pc1`` ``(N1, 3)`` or ``(B, N1, 3)``, ``pc2`` ``(N2, 3)`` or ``(B, N2, 3)``, ``N1 != N2`` allowed,
    any size (module docstring: clouds larger than ``npoints`` go through in chunks by repeated
    sampling); ``feat1`` / ``feat2`` the per-point colours of an ``rgb`` model. NumPy in, NumPy out
    (no gradient); torch in, torch out, in the input's dtype and on its device (computed in the
    model's, under the caller's grad mode). The result has ``pc1``'s shape.

    ``scale``: one factor or 3 per-axis factors applied to both clouds before the network; the flow
    is divided by them, so it is in the input's units. ``reorderings`` R > 1 averages over R random
    orderings / chunkings drawn from ``generator`` (default: seeded with 0, so a call is repeatable).
    ``chunks_per_pass``: chunks stacked into one forward pass (memory, not results: eval-mode BatchNorm).
    The model runs in eval mode (running BatchNorm statistics) and is put back in the mode it was in.
    """
    numpy_in = isinstance(pc1, np.ndarray)
    out_dtype = pc1.dtype
    ref = next(model.parameters(), None)
    work = {"dtype": ref.dtype if ref is not None else torch.as_tensor(pc1).dtype,
            "device": ref.device if ref is not None else (pc1.device if isinstance(pc1, torch.Tensor) else "cpu")}
    out_device = pc1.device if isinstance(pc1, torch.Tensor) else None
    pc1, unbatched1 = as_batched(pc1, "pc1")
    pc2, unbatched2 = as_batched(pc2, "pc2")
    if unbatched1 != unbatched2:
        raise ValueError(f"pc1 and pc2 must both be batched (B, N, 3) or both (N, 3), got shapes "
                         f"{tuple(pc1.shape[1:]) if unbatched1 else tuple(pc1.shape)} and "
                         f"{tuple(pc2.shape[1:]) if unbatched2 else tuple(pc2.shape)}")
    same_batch(pc1, pc2, "pc1", "pc2")
    if (feat1 is None) != (feat2 is None):
        raise ValueError("feat1 and feat2 must be given together (or both None)")
    if feat1 is not None:
        feat1, _ = as_batched(feat1, "feat1", dim=None)
        feat2, _ = as_batched(feat2, "feat2", dim=None)
        if feat1.shape[:2] != pc1.shape[:2] or feat2.shape[:2] != pc2.shape[:2]:
            raise ValueError(f"feat1 {tuple(feat1.shape)} / feat2 {tuple(feat2.shape)} must have one row "
                             f"per point of pc1 {tuple(pc1.shape)} / pc2 {tuple(pc2.shape)}")
        feat1, feat2 = feat1.to(**work), feat2.to(**work)
    reorderings = as_int(reorderings, "reorderings", low=1)
    npoints = default_npoints(model) if npoints is None else as_int(npoints, "npoints", low=1)
    npoints = max(npoints, _min_points(model))
    chunks_per_pass = as_int(chunks_per_pass, "chunks_per_pass", low=1)
    pc1, pc2 = pc1.to(**work), pc2.to(**work)
    s = _scale_vector(scale, pc1)
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    was_training = model.training
    model.eval()
    try:
        with torch.set_grad_enabled(torch.is_grad_enabled() and not numpy_in):
            flow = _predict(model, pc1 * s, pc2 * s, feat1, feat2, reorderings, generator, npoints,
                            chunks_per_pass) / s                                  # (B, N1, 3)
    finally:
        model.train(was_training)
    if unbatched1:
        flow = flow[0]
    if numpy_in:
        return flow.detach().cpu().numpy().astype(out_dtype, copy=False)
    return flow.to(dtype=out_dtype, device=out_device)


def _predict(model, pc1, pc2, feat1, feat2, reorderings, generator, npoints, chunks_per_pass):
    b, n, m = pc1.shape[0], pc1.shape[1], pc2.shape[1]
    need = _min_points(model)
    if n <= npoints and m <= npoints and n >= need and m >= need:                   # one pass a round
        if reorderings == 1:
            return model(pc1, pc2, feat1, feat2)                                    # the input order
        total = torch.zeros_like(pc1)                                               # (B, N, 3)
        for _ in range(reorderings):
            order1 = torch.argsort(torch.rand(b, n, generator=generator), dim=1).to(pc1.device)  # (B, N)
            order2 = torch.argsort(torch.rand(b, m, generator=generator), dim=1).to(pc1.device)  # (B, M)
            feats = (None, None) if feat1 is None else (gather(feat1, order1), gather(feat2, order2))
            flow = model(gather(pc1, order1), gather(pc2, order2), *feats)          # (B, N, 3), permuted
            total.scatter_add_(1, order1.unsqueeze(-1).expand(-1, -1, 3), flow)     # back to the input order
        return total / reorderings
    # repeated sampling: chunks of k1 points of pc1, each with k2 points of pc2
    k1, k2 = max(min(n, npoints), need), max(min(m, npoints), need)
    chunks = -(-n // k1)                                                            # ceil(n / k1)
    total = torch.zeros_like(pc1)                                                   # (B, N, 3)
    count = torch.zeros(b, n, 1, dtype=pc1.dtype, device=pc1.device)                # predictions per point
    for _ in range(reorderings):
        perm1 = torch.argsort(torch.rand(b, n, generator=generator), dim=1).to(pc1.device)   # (B, N)
        perm2 = torch.argsort(torch.rand(b, m, generator=generator), dim=1).to(pc1.device)   # (B, M)
        pos1 = torch.arange(chunks * k1, device=pc1.device) % n                     # wraps: the last chunk filled up
        idx1 = perm1[:, pos1].reshape(b, chunks, k1)                                # (B, C, k1)
        pos2 = (torch.arange(chunks, device=pc1.device)[:, None] * k2
                + torch.arange(k2, device=pc1.device)) % m                          # (C, k2), windows of perm2
        idx2 = perm2[:, pos2]                                                       # (B, C, k2)
        for c0 in range(0, chunks, chunks_per_pass):
            i1 = idx1[:, c0:c0 + chunks_per_pass].reshape(-1, k1)                   # (B c, k1)
            i2 = idx2[:, c0:c0 + chunks_per_pass].reshape(-1, k2)
            c = i1.shape[0] // b
            rows = torch.arange(b, device=pc1.device).repeat_interleave(c)[:, None]   # (B c, 1): the sample
            feats = (None, None) if feat1 is None else (feat1[rows, i1], feat2[rows, i2])
            flow = model(pc1[rows, i1], pc2[rows, i2], *feats)                      # (B c, k1, 3)
            flat1 = i1.reshape(b, c * k1)                                           # (B, c k1)
            total.scatter_add_(1, flat1.unsqueeze(-1).expand(-1, -1, 3), flow.reshape(b, c * k1, 3))
            count.scatter_add_(1, flat1.unsqueeze(-1), torch.ones(b, c * k1, 1, dtype=pc1.dtype, device=pc1.device))
    return total / count
