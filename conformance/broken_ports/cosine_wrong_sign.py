"""Broken: the cosine loss with the sign of the cosine flipped, mean(1 + cos), which rewards reversed flow."""
from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: cosine_loss = mean(1 + cos)"


def cosine_loss(pred, gt, mask=None, eps=1e-8):
    value = _ref.cosine_loss(pred, gt, mask, eps)
    return 0.0 if value == 0.0 else 2.0 - value
