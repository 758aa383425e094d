"""Broken: the L2 loss as the mean *squared* norm (FlowNet3D's loss without the 1/2), not the norm."""
from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: l2_loss squared"


def l2_loss(pred, gt, mask=None):
    return 2.0 * _ref.squared_l2_loss(pred, gt, mask)
