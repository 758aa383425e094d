"""NumPy as a port: `numpy.gradient` is the protocol's `sdf_gradient`.

Translation (https://numpy.org/doc/stable/reference/generated/numpy.gradient.html): ``np.gradient``
"is computed using second order accurate central differences in the interior points and either
first or second order accurate one-sides (forward or backwards) differences at the boundaries";
``edge_order=1`` (the default) is the first-order one-sided difference, unit spacing is one voxel.
NumPy returns one array per axis; the adapter stacks them on a last axis of 3 (the protocol's
``(X, Y, Z, 3)``, component ``a`` the derivative along axis ``a``).
"""
from __future__ import annotations

import numpy as np

__version__ = f"numpy {np.__version__}"


def sdf_gradient(volume):
    return np.stack(np.gradient(np.asarray(volume), edge_order=1), axis=-1)
