"""`fast.data.rays`: Moller-Trumbore from one origin, every ray against every triangle or given pairs."""
from __future__ import annotations

import numpy as np
import pytest

from fast.data.rays import Triangles, intersect


def _scene(seed: int):
    rng = np.random.default_rng(seed)
    o = rng.normal(size=3)
    tri = rng.normal(size=(40, 3, 3)) + np.array([0.0, 0.0, 4.0])
    d = rng.normal(size=(200, 3)) * 0.3 + (np.array([0.0, 0.0, 4.0]) - o)
    return o, d, tri


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hits_lie_on_the_ray_and_on_the_triangle(seed):
    o, d, tri = _scene(seed)
    t, b1, b2 = intersect(o, d, Triangles.from_corners(tri))
    r, f = np.nonzero(np.isfinite(t))
    assert len(r) > 50
    on_ray = o + t[r, f, None] * d[r]
    on_tri = (1 - b1[r, f, None] - b2[r, f, None]) * tri[f, 0] + b1[r, f, None] * tri[f, 1] + b2[r, f, None] * tri[f, 2]
    np.testing.assert_allclose(on_ray, on_tri, atol=1e-9)
    assert (b1[r, f] >= 0).all() and (b2[r, f] >= 0).all() and (b1[r, f] + b2[r, f] <= 1).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pairs_agree_with_every_ray_against_every_triangle(seed):
    o, d, tri = _scene(seed)
    tris = Triangles.from_corners(tri)
    dense, b1, b2 = intersect(o, d, tris)
    r, f = np.meshgrid(np.arange(len(d)), np.arange(len(tri)), indexing="ij")
    t, p1, p2 = intersect(o, d[r.ravel()], tris, f.ravel())
    edge = np.minimum(np.minimum(b1, b2), 1 - b1 - b2).ravel()     # how far inside the triangle
    clear = np.abs(edge) > 1e-9                                    # away from an edge the two agree on hit/miss
    np.testing.assert_array_equal(np.isfinite(t)[clear], np.isfinite(dense.ravel())[clear])
    both = np.isfinite(t) & np.isfinite(dense.ravel())
    np.testing.assert_allclose(t[both], dense.ravel()[both], rtol=1e-12)
    np.testing.assert_allclose(p1[both], b1.ravel()[both], atol=1e-12)


def test_misses_parallel_rays_and_hits_behind_the_origin():
    tri = np.array([[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]])
    tris = Triangles.from_corners(tri)
    d = np.array([[0.2, 0.2, 1.0], [1.0, 0.0, 0.0], [0.2, 0.2, -1.0], [0.9, 0.9, 1.0]])
    t, b1, b2 = intersect(np.zeros(3), d, tris)
    assert t[0, 0] == pytest.approx(1.0) and (b1[0, 0], b2[0, 0]) == pytest.approx((0.2, 0.2))
    assert np.isinf(t[1:, 0]).all()                                # parallel, behind, outside
    assert list(tris.facing(np.zeros(3))) == [] and list(tris.facing(np.array([0.0, 0.0, 2.0]))) == [0]
