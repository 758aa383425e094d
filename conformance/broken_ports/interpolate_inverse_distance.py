"""Broken: three-NN interpolation weighted by 1/d whatever `power` says (PyTorch ports' habit)."""
from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: interpolate_three_nn ignores power"


def interpolate_three_nn(known, known_feats, unknown, power=2.0):
    _ref.interpolate_three_nn(known, known_feats, unknown, power)       # the reference's validation
    return _ref.interpolate_three_nn(known, known_feats, unknown, power=1.0)
