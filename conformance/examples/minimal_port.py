"""A worked example of a port: three specified functions in plain NumPy, written from docs/SPECIFICATION.md alone.

``CONFORMANCE_PORT=conformance.examples.minimal_port pytest conformance/`` passes `knn`, `l2_loss`
and `l2_loss_grad` and reports every other function as missing (conformance/README.md). A port in
another framework looks the same from the suite's side: a module of functions, NumPy in, NumPy out
(see README.md for a JAX adapter and a C++ extension).
"""
from __future__ import annotations

import numpy as np

__version__ = "0.1 (example)"


def _points(x, name: str) -> np.ndarray:
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.floating) or a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ValueError(f"{name} must be a non-empty float (N, 3) array, got {a.dtype} {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has a non-finite value")
    return a.astype(np.float64)


def _mask(mask, n: int) -> np.ndarray:
    if mask is None:
        return np.ones(n, bool)
    m = np.asarray(mask)
    if m.dtype != bool or m.shape != (n,):
        raise ValueError(f"mask must be a bool ({n},) array, got {m.dtype} {m.shape}")
    if not m.any():
        raise ValueError("mask selects no points")
    return m


def knn(points, queries, k):
    """Brute force: squared distances summed as NumPy does, a stable sort (ties: the lower index)."""
    x, q = _points(points, "points"), _points(queries, "queries")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= len(x):
        raise ValueError(f"k must be an integer in [1, {len(x)}], got {k!r}")
    d2 = ((q[:, None, :] - x[None, :, :]) ** 2).sum(axis=-1)      # (M, N)
    idx = np.argsort(d2, axis=1, kind="stable")[:, :k]
    return np.sqrt(np.take_along_axis(d2, idx, axis=1)), idx.astype(np.int64)


def _residual(pred, gt, mask):
    p, g = _points(pred, "pred"), _points(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"gt has shape {g.shape} but pred has {p.shape}")
    return p - g, _mask(mask, len(p))


def l2_loss(pred, gt, mask=None):
    r, m = _residual(pred, gt, mask)
    return float(np.linalg.norm(r[m], axis=1).mean())


def l2_loss_grad(pred, gt, mask=None):
    r, m = _residual(pred, gt, mask)
    norm = np.linalg.norm(r, axis=1, keepdims=True)
    grad = np.divide(r, norm, out=np.zeros_like(r), where=norm > 0) / m.sum()
    grad[~m] = 0.0
    return grad
