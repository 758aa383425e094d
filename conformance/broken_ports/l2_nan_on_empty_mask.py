"""Broken: the L2 loss returns NaN for a mask that selects nothing instead of raising ValueError."""
import numpy as np

from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: l2_loss NaN on an empty mask"


def l2_loss(pred, gt, mask=None):
    if mask is not None and not np.any(mask) and np.shape(mask) == (len(pred),):
        return float("nan")
    return _ref.l2_loss(pred, gt, mask)
