"""Hypothesis strategies that build the core ops' inputs structurally, for the parity and invariant tests.

Each strategy draws the sizes and every coordinate as small integers on a grid (not one seed for
NumPy), so a failure shrinks to a small input: few points, small coordinates, zero flows, equal rows.
The grid makes ties and duplicates happen on purpose, and exactly: with a step of 1/4 or 1/64 every
coordinate, difference and squared distance of a cloud in [-1, 1]^3 is exact in float64, so two
equal squared distances are a true tie whatever order a sum is taken in.

* `clouds`: n points on the grid, optionally all distinct, else with some rows repeated;
* `vectors`: n flow vectors on a 1/32 grid in [-2, 2]^3, some rows zero or repeated on purpose;
* `masks`: n booleans with at least one True;
* `volumes`: a small 3-D array (each side 2-6) of grid values, optionally with a trailing channel axis;
* `depth_maps`: an image of integer millimetres with holes (0), as a depth camera gives.
"""
from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

STEPS = (0.25, 1 / 64)        # coarse (ties everywhere) and fine (ties rare) grids


def _repeat_rows(draw, a: np.ndarray) -> np.ndarray:
    """`a` with some rows overwritten by copies of others (chosen by the draw; none when it shrinks)."""
    n = len(a)
    if n < 2:
        return a
    pairs = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=max(1, n // 3)))
    a = a.copy()
    for dst, src in pairs:
        a[dst] = a[src]
    return a


@st.composite
def clouds(draw, min_n: int = 1, max_n: int = 40, distinct: bool = False, span: float = 1.0, step=None,
           n=None) -> np.ndarray:
    """`(n, 3)` float64 points on a grid of `step` (drawn from `STEPS` when None) in [-span, span]^3;
    `distinct`: no two equal, else some rows repeated on purpose. `n` fixes the size."""
    step = draw(st.sampled_from(STEPS)) if step is None else step
    m = int(round(span / step))
    n = draw(st.integers(min_n, max_n)) if n is None else n
    coord = st.tuples(st.integers(-m, m), st.integers(-m, m), st.integers(-m, m))
    rows = draw(st.lists(coord, min_size=n, max_size=n, unique=distinct))
    pts = np.array(rows, dtype=np.float64).reshape(n, 3) * step
    return pts if distinct else _repeat_rows(draw, pts)


@st.composite
def vectors(draw, n: int, limit: int = 64, step: float = 1 / 32) -> np.ndarray:
    """`(n, 3)` float64 vectors with components in `step * [-limit, limit]` (default [-2, 2] on a 1/32
    grid): shrinking makes them zero; some rows repeated on purpose."""
    comp = st.integers(-limit, limit)
    rows = draw(st.lists(st.tuples(comp, comp, comp), min_size=n, max_size=n))
    return _repeat_rows(draw, np.array(rows, dtype=np.float64).reshape(n, 3) * step)


@st.composite
def masks(draw, n: int) -> np.ndarray:
    """`(n,)` bool with at least one True (a mask that selects nothing is bad input, tested elsewhere)."""
    m = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)), dtype=bool)
    m[draw(st.integers(0, n - 1))] = True
    return m


@st.composite
def volumes(draw, min_side: int = 2, max_side: int = 6, channels: bool | None = False, step: float = 1 / 8,
            limit: int = 16, shape=None) -> np.ndarray:
    """A `(X, Y, Z)` (or `(X, Y, Z, 3)` with `channels`; None: either) float64 volume of values in
    `step * [-limit, limit]`, each side in [min_side, max_side] (or of the given `shape`)."""
    shape = tuple(draw(st.integers(min_side, max_side)) for _ in range(3)) if shape is None else tuple(shape)
    if channels is None:
        channels = draw(st.booleans())
    shape = shape + ((3,) if channels else ())
    values = draw(st.lists(st.integers(-limit, limit), min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
    return np.array(values, dtype=np.float64).reshape(shape) * step


@st.composite
def depth_maps(draw, height: int, width: int, near_mm: int = 300, far_mm: int = 600) -> np.ndarray:
    """`(height, width)` float64 depths in metres, whole millimetres in [near_mm, far_mm], some pixels 0
    (no measurement), some equal neighbours (flat patches)."""
    mm = st.one_of(st.just(0), st.integers(near_mm, far_mm))
    values = draw(st.lists(mm, min_size=height * width, max_size=height * width))
    return np.array(values, dtype=np.float64).reshape(height, width) / 1000.0
