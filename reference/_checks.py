"""Input validation shared by the reference functions.

Every public function of `reference` validates its arguments here first, so bad input fails with a
`ValueError` that names the argument and says what was wrong (docs/SPECIFICATION.md, Conventions), never with a
silent NaN or an `IndexError` from deep inside.
"""
from __future__ import annotations

import numbers

import numpy as np


def coordinate_bound(dtype) -> float:
    """The largest coordinate magnitude whose squared distances `dtype` holds: ``sqrt(max) / 4``, so
    that ``|a - b|^2 <= 3 (2 bound)^2 = 0.75 max`` (float32: 4.6e18, float64: 3.4e153, float16: 64).
    The bound is that of the dtype the caller passed, though the reference computes in float64, so
    that it refuses what a port computing in the caller's dtype must refuse (`fast` does)."""
    return float(np.sqrt(float(np.finfo(dtype).max)) / 4)


def as_float_array(x, name: str, shape: tuple | None = None, allow_empty: bool = False,
                   bounded: bool = False) -> np.ndarray:
    """`x` as a finite float64 array; `shape` entries that are None are free, -1 means "any >= 0".
    `bounded`: every value within `coordinate_bound` of `x`'s own dtype, else a `ValueError`."""
    try:
        arr = np.asarray(x)
    except Exception as exc:  # ragged lists and the like
        raise ValueError(f"{name} could not be read as an array: {exc}") from None
    if arr.dtype == object or not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{name} must be a floating-point array, got dtype {arr.dtype}")
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != -1 and s != a for s, a in zip(shape, arr.shape)):
            want = "(" + ", ".join("*" if s in (None, -1) else str(s) for s in shape) + ")"
            raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if arr.size == 0 and not allow_empty:
        raise ValueError(f"{name} is empty (shape {arr.shape})")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} has a non-finite value (NaN or inf) at index {tuple(int(i) for i in bad)}")
    if bounded and arr.size:
        bound = coordinate_bound(arr.dtype)
        mag = np.abs(arr)
        if mag.max() > bound:
            at = tuple(int(i) for i in np.argwhere(mag > bound)[0])
            raise ValueError(f"{name} has a value of magnitude {float(mag[at]):.4g} at index {at}, beyond "
                             f"{bound:.4g}, the largest whose squared distances {arr.dtype} can hold "
                             f"(sqrt(max) / 4); rescale the input")
    return arr.astype(np.float64, copy=False)


def as_points(x, name: str, dim: int = 3) -> np.ndarray:
    """A non-empty, finite `(N, dim)` float64 point array, within `coordinate_bound` of its dtype."""
    return as_float_array(x, name, shape=(None, dim), bounded=True)


def as_mask(mask, n: int, name: str = "mask") -> np.ndarray:
    """`mask` as a `(n,)` bool array; None means every point counts."""
    if mask is None:
        return np.ones(n, dtype=bool)
    arr = np.asarray(mask)
    if arr.dtype != bool:
        raise ValueError(f"{name} must be a bool array, got dtype {arr.dtype}")
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) to match the points, got {arr.shape}")
    return arr


def as_int(v, name: str, low: int | None = None, high: int | None = None) -> int:
    """An integer within [low, high] (either bound optional)."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (numbers.Integral, np.integer)):
        raise ValueError(f"{name} must be an integer, got {v!r}")
    v = int(v)
    if low is not None and v < low:
        raise ValueError(f"{name} must be >= {low}, got {v}")
    if high is not None and v > high:
        raise ValueError(f"{name} must be <= {high}, got {v}")
    return v


def as_positive(v, name: str, allow_zero: bool = False) -> float:
    """A finite real number > 0 (or >= 0)."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (numbers.Real, np.floating, np.integer)):
        raise ValueError(f"{name} must be a real number, got {v!r}")
    v = float(v)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {v}")
    return v


def same_length(a: np.ndarray, b: np.ndarray, name_a: str, name_b: str) -> None:
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"{name_b} has {b.shape[0]} rows but {name_a} has {a.shape[0]}; they must match")


def as_matching_points(x, like: np.ndarray, name: str, like_name: str) -> np.ndarray:
    """A point array of the same shape as `like` (e.g. `gt` beside `pred`)."""
    arr = as_points(x, name)
    if arr.shape != like.shape:
        raise ValueError(f"{name} has shape {arr.shape} but {like_name} has {like.shape}; they must match")
    return arr


def as_nonempty_mask(mask, n: int, name: str = "mask") -> np.ndarray:
    """`as_mask`, and it must select at least one point (a mean over nothing is undefined)."""
    m = as_mask(mask, n, name)
    if not m.any():
        raise ValueError(f"{name} selects no points: the mean over valid points is undefined")
    return m
