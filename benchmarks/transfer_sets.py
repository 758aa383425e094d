"""The evaluation sets of the transfer study (`benchmarks/transfer.py`), each built the same way every time.

Three kinds of pair, none of which any training or tuning decision of the study looked at:

* ``translated``: frame 1 of held-out pairs and the same points translated (0.2-0.5 m);
* ``synthetic-heldout``: pairs of the built-in generator drawn with seed 7 (the training data uses
  seed 0), either the whole 960 x 540 view (FlyingThings3D's camera) or its central half (the crop
  the shipped models were trained on);
* ``kitti``: KITTI Scene Flow 2015 frames converted by `fast.data.prepare_kitti` (FlowNet3D's
  conversion: depth < 35 m, ground below y = -1.4 m removed), read from a folder of `.npz` files;
* ``deforming``: a deforming object of `fast.data.sequences` (a 0.3 m arm, bar or sheet bending,
  twisting or waving 0.8 m in front of the camera, the DeepDeform / KillingFusion set-up), frame
  ``t`` against frame 0 with its exact ground-truth flow, in FlyingThings3D's axes (x right, y up,
  z forward). Its flows are centimetres; the models see it scaled as `fast.reconstruct` scales a
  live frame (`fast.pipeline.flyingthings_scale`: the object's larger image-plane span made 8 m,
  about 26 here), a rule fixed from the geometry alone, before any model was run on it; the pair
  carries its factor as ``scale``.

Each set is a list of dicts ``points1 (N1, 3), points2 (N2, 3), flow (N1, 3), mask (N1,)`` in
metres, float64.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import torch

from fast.data import sequences, synthetic
from fast.pipeline import flyingthings_scale

DEFORMING = (("arm", "bend", 3), ("bar", "twist", 4), ("sheet", "wave", 5))   # (shape, motion, seed)


def synthetic_pairs(n: int, seed: int = 7, npoints: int = 8192, crop: float = 1.0, motion: str = "objects") -> list[dict]:
    """`n` test-split pairs of the built-in generator with `seed` (never the training seed 0)."""
    out = []
    for i in range(n):
        p = synthetic.make_pair(np.random.default_rng((seed, 1, i)), npoints, crop=crop, motion=motion)
        out.append({"points1": p["points1"], "points2": p["points2"], "flow": p["flow"], "mask": p["valid_mask1"]})
    return out


TRANSLATIONS = ((0.2, 0.0, 0.1), (0.5, 0.0, 0.0), (0.0, 0.1, -0.3), (-0.3, 0.0, 0.2))


def translated_pairs(n: int = 8, seed: int = 7) -> list[dict]:
    """The easiest flow there is: frame 1 of a held-out pair (crop 0.5, 2048 points) and the same points
    moved by one translation, cycling through `TRANSLATIONS` (metres)."""
    out = []
    for i, p in enumerate(synthetic_pairs(n, seed=seed, npoints=2048, crop=0.5)):
        t = np.asarray(TRANSLATIONS[i % len(TRANSLATIONS)])
        flow = np.broadcast_to(t, p["points1"].shape).copy()
        out.append({"points1": p["points1"], "points2": p["points1"] + t, "flow": flow,
                    "mask": np.ones(len(flow), bool)})
    return out


def kitti_pairs(folder) -> list[dict]:
    """FlowNet3D-format KITTI files (``pos1``, ``pos2``, ``gt``) of `folder`; every point valid."""
    out = []
    for f in sorted(Path(folder).glob("*.npz")):
        with np.load(f) as d:
            p1, p2, gt = (np.asarray(d[k], dtype=np.float64) for k in ("pos1", "pos2", "gt"))
        out.append({"points1": p1, "points2": p2, "flow": gt, "mask": np.ones(len(p1), bool), "name": f.stem})
    return out


def deforming_pair(shape: str, motion: str, seed: int, frames: int = 12, t: int | None = None) -> dict:
    """Frame `t` (default: the deformation's peak) of a generated sequence against its frame 0.

    `points1` are the live frame's back-projected pixels, `flow` their exact motion to the canonical
    surface, `points2` frame 0's pixels; y is negated so that the axes are FlyingThings3D's (y up).
    """
    spec = sequences.SequenceSpec.from_seed(shape, motion, frames, seed)
    if t is None:
        t = int(np.argmax([abs(spec.strength(i)) for i in range(frames)]))
    rest = sequences.rest_shape(shape)
    rng = np.random.default_rng([seed, 7])
    K = sequences.intrinsics()

    def cloud(frame):
        rows, cols = np.nonzero(frame["mask"])
        z = frame["depth"][rows, cols]
        pts = np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], axis=1)
        return pts, frame["flow"][rows, cols].astype(np.float64)

    p1, flow = cloud(sequences.render_frame(spec, rest, t, rng))
    p2, _ = cloud(sequences.render_frame(spec, rest, 0, rng))
    flip = np.array([1.0, -1.0, 1.0])
    scale = float(flyingthings_scale(torch.from_numpy(p1))[0])
    return {"points1": p1 * flip, "points2": p2 * flip, "flow": flow * flip, "mask": np.ones(len(p1), bool),
            "name": f"{shape}-{motion}-s{seed}-t{t}", "scale": scale}


def deforming_pairs() -> list[dict]:
    return [deforming_pair(*d) for d in DEFORMING]
