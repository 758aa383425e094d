"""Broken: ADE as the mean of the per-point angles, not the angle of the mean cosine."""
import numpy as np

from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: ade_deg = mean of angles"


def scene_flow_metrics(pred, gt, mask=None, protocol="flownet3d"):
    out = _ref.scene_flow_metrics(pred, gt, mask, protocol)
    p, g = np.asarray(pred, float), np.asarray(gt, float)
    if mask is not None:
        p, g = p[mask], g[mask]
    gn = np.linalg.norm(g, axis=1)
    moving = gn > 1e-8
    if moving.any():
        cos = np.sum(p * g, axis=1) / np.maximum(np.linalg.norm(p, axis=1) * gn, 1e-8)
        out["ade_deg"] = float(np.degrees(np.arccos(np.clip(cos[moving], -1, 1))).mean())
    return out
