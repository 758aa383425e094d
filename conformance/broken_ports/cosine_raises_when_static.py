"""Broken: the cosine loss raises on a static scene (no |gt| > eps) instead of returning 0."""
import numpy as np

from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: cosine_loss raises without moving points"


def cosine_loss(pred, gt, mask=None, eps=1e-8):
    _ref.cosine_loss(pred, gt, mask, eps)                              # the reference's validation
    g = np.asarray(gt, float)
    valid = np.linalg.norm(g, axis=1) > eps
    if mask is not None:
        valid &= np.asarray(mask)
    if not valid.any():
        raise ZeroDivisionError("no moving point")
    return _ref.cosine_loss(pred, gt, mask, eps)
