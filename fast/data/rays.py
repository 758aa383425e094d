"""Exact ray/triangle intersection (Moller-Trumbore) for rays that share one origin: the generators' ray caster.

Moller and Trumbore (1997) solve ``o + t d = v0 + b1 e1 + b2 e2`` by Cramer's rule: with
``p = d x e2`` and ``q = (o - v0) x e1``,

    det = e1 . p,  b1 = (o - v0) . p / det,  b2 = d . q / det,  t = e2 . q / det,

a hit where ``b1, b2 >= 0``, ``b1 + b2 <= 1`` and `t` is past the origin. When every ray starts at
the same `o` (a camera centre), `q` and the numerator of `t` belong to the triangle, not the ray.
`intersect` tests rays against triangles in one of two layouts:

* every ray against every triangle (`fast.data.synthetic`: a camera's rays against one object's
  front faces): by the scalar triple product ``det = -d . (e1 x e2)`` and ``b1 = d . (e2 x (o - v0))``,
  so `det`, `b1` and `b2` are three (rays x 3) @ (3 x triangles) products;
* given (ray, triangle) pairs (`fast.data.sequences`: those its screen-space binning keeps): `p`
  per pair as written above, as cheap there as gathering a per-triangle vector.

`Triangles` holds what depends on neither the ray nor `o` (``n = e1 x e2``, ``v0 x e1``, ``e2 x v0``).
Each layout keeps the arithmetic the generators had when they had one caster each, so the data sets
they write stay bit-identical (the synthetic set's cache is keyed by its format version).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (F, 3) arrays (np.cross's axis handling costs more than the product)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


@dataclass(frozen=True)
class Triangles:
    """Triangles ``v0 + b1 e1 + b2 e2`` (each (F, 3)) with the origin-free terms of Moller-Trumbore:
    ``n = e1 x e2`` (the unnormalised normal), ``v0_e1 = v0 x e1``, ``e2_v0 = e2 x v0`` and ``v0_n = v0 . n``."""

    v0: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    n: np.ndarray
    v0_e1: np.ndarray
    e2_v0: np.ndarray
    v0_n: np.ndarray

    @classmethod
    def from_corners(cls, tri: np.ndarray) -> Triangles:
        """From the corners `tri` (F, 3, 3) (``tri[:, k]`` is corner k; e1 = c1 - c0, e2 = c2 - c0)."""
        v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        n = cross_rows(e1, e2)
        return cls(v0, e1, e2, n, cross_rows(v0, e1), cross_rows(e2, v0), np.einsum("fi,fi->f", v0, n))

    def subset(self, index: np.ndarray) -> Triangles:
        return Triangles(*(getattr(self, f)[index] for f in self.__dataclass_fields__))

    def facing(self, o: np.ndarray) -> np.ndarray:
        """Indices of the triangles whose front (the side `n` points to) the point `o` sees: ``(o - v0) . n > 0``."""
        return np.nonzero(self.n @ o - self.v0_n > 0)[0]


def intersect(o: np.ndarray, d: np.ndarray, tris: Triangles, faces: np.ndarray | None = None,
              det_eps: float = 1e-14, t_min: float = 1e-9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Moller-Trumbore for the rays ``o + t d`` (`o` (3,), `d` (R, 3)) against `tris`: ``(t, b1, b2)``.

    `faces` None: every ray against every triangle, arrays (R, F). Otherwise `faces` (R,) gives the one
    triangle each ray is tested against, arrays (R,). `t` is inf where the ray misses: ``|det| <=
    det_eps`` (the ray parallel to the plane), outside the triangle, or ``t <= t_min``; with
    ``d = K^-1 (u, v, 1)`` (z = 1) `t` is the depth. The hit is ``(1 - b1 - b2) v0 + b1 v1 + b2 v2``.
    """
    skew = np.array([[0.0, -o[2], o[1]], [o[2], 0.0, -o[0]], [-o[1], o[0], 0.0]])  # o x . = skew @ .
    qvec = tris.e1 @ skew.T - tris.v0_e1                             # (F, 3) (o - v0) x e1
    t_num = np.einsum("fi,fi->f", tris.e2, qvec)                     # (F,) e2 . qvec
    if faces is None:
        pvec_t = -(tris.e2 @ skew.T) - tris.e2_v0                    # (F, 3) e2 x (o - v0)
        det = -(d @ tris.n.T)                                        # (R, F) = e1 . (d x e2)
        b1_num, b2_num, t_num = d @ pvec_t.T, d @ qvec.T, t_num[None, :]
    else:                                                            # one row per (ray, triangle) pair
        pvec = cross_rows(d, tris.e2[faces])                         # (R, 3) d x e2: as cheap as a gather here
        det = np.einsum("ri,ri->r", tris.e1[faces], pvec)
        b1_num = np.einsum("ri,ri->r", o - tris.v0[faces], pvec)
        b2_num, t_num = np.einsum("ri,ri->r", d, qvec[faces]), t_num[faces]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        b1, b2, t = b1_num * inv, b2_num * inv, t_num * inv
        ok = (np.abs(det) > det_eps) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > t_min)  # inf + -inf: NaN, False
    return np.where(ok, t, np.inf), b1, b2
