"""Input validation for the torch fast path (the twin of `reference/_checks.py`).

Each public function of `fast` validates its arguments here first, so bad input fails with a
`ValueError` that names the argument (docs/SPECIFICATION.md, Conventions). Tensors may be batched `(B, N, C)` or
unbatched `(N, C)`; `as_batched` turns both into `(B, N, C)` and says whether to squeeze back.
"""
from __future__ import annotations

import math
import numbers

import numpy as np
import torch


def as_tensor(x, name: str) -> torch.Tensor:
    """`x` as a floating-point tensor (NumPy arrays are wrapped without copying)."""
    if isinstance(x, np.ndarray):
        if x.dtype == object or not np.issubdtype(x.dtype, np.floating):
            raise ValueError(f"{name} must be a floating-point array, got dtype {x.dtype}")
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor or NumPy array, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    return x


def check_finite(x: torch.Tensor, name: str) -> None:
    if not bool(torch.isfinite(x).all()):
        bad = torch.nonzero(~torch.isfinite(x))[0].tolist()
        raise ValueError(f"{name} has a non-finite value (NaN or inf) at index {tuple(bad)}")


def coordinate_bound(dtype: torch.dtype) -> float:
    """The largest coordinate magnitude whose squared distances `dtype` holds: ``sqrt(max) / 4``, so
    that ``|a - b|^2 <= 3 (2 bound)^2 = 0.75 max`` (float32: 4.6e18, float64: 3.4e153, float16: 64).
    The twin of `reference._checks.coordinate_bound` (the same number for the same dtype)."""
    return math.sqrt(torch.finfo(dtype).max) / 4


def check_coordinates(x: torch.Tensor, name: str) -> None:
    """`check_finite`, and every value within `coordinate_bound` of `x`'s dtype (one pass when all is
    well): beyond it a squared distance overflows to inf, and neighbours, FPS and the losses would
    return garbage; a `ValueError` naming `name` and the bound instead."""
    bound = coordinate_bound(x.dtype)
    if bool((x.abs() <= bound).all()):
        return
    check_finite(x, name)
    mag = x.abs()
    at = tuple(torch.nonzero(mag > bound)[0].tolist())
    raise ValueError(f"{name} has a value of magnitude {float(mag[at]):.4g} at index {at}, beyond "
                     f"{bound:.4g}, the largest whose squared distances {str(x.dtype).removeprefix('torch.')} "
                     f"can hold (sqrt(max) / 4); rescale the input")


def as_points(x, name: str) -> torch.Tensor:
    """One non-empty, finite `(N, 3)` cloud as a tensor, else a `ValueError` naming `name`."""
    t = as_tensor(x, name)
    if t.dim() != 2 or t.shape[1] != 3 or t.shape[0] == 0:
        raise ValueError(f"{name} must have shape (N, 3) with N > 0, got {tuple(t.shape)}")
    check_coordinates(t, name)
    return t


def as_batched(x, name: str, dim: int | None = 3, allow_empty: bool = False) -> tuple[torch.Tensor, bool]:
    """`x` as a finite `(B, N, dim)` tensor; returns it and whether the input was unbatched `(N, dim)`.
    Three-vectors (``dim=3``: points, flows, normals) must also be within `coordinate_bound`."""
    x = as_tensor(x, name)
    unbatched = x.dim() == 2
    if unbatched:
        x = x.unsqueeze(0)
    if x.dim() != 3 or (dim is not None and x.shape[-1] != dim):
        want = f"(B, N, {dim}) or (N, {dim})" if dim is not None else "(B, N, C) or (N, C)"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape) if not unbatched else tuple(x.shape[1:])}")
    if not allow_empty and (x.shape[0] == 0 or x.shape[1] == 0):
        raise ValueError(f"{name} is empty (shape {tuple(x.shape)})")
    if dim == 3:
        check_coordinates(x, name)
    else:
        check_finite(x, name)
    return x, unbatched


def as_batched_mask(mask, shape: tuple, name: str = "mask", device=None) -> torch.Tensor:
    """`mask` as a `(B, N)` bool tensor matching points of `shape[:2]`; None means all True."""
    b, n = shape[0], shape[1]
    if mask is None:
        return torch.ones(b, n, dtype=torch.bool, device=device)
    if isinstance(mask, np.ndarray):
        mask = torch.from_numpy(mask)
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool tensor or array, got {getattr(mask, 'dtype', type(mask).__name__)}")
    if mask.dim() == 1:
        mask = mask.unsqueeze(0)
    if tuple(mask.shape) != (b, n):
        raise ValueError(f"{name} must have shape ({b}, {n}) or ({n},) to match the points, got {tuple(mask.shape)}")
    return mask.to(device) if device is not None else mask


def same_shape(a: torch.Tensor, b: torch.Tensor, name_a: str, name_b: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{name_b} has shape {tuple(b.shape)} but {name_a} has {tuple(a.shape)}; they must match")


def same_batch(a: torch.Tensor, b: torch.Tensor, name_a: str, name_b: str) -> None:
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"{name_b} has batch size {b.shape[0]} but {name_a} has {a.shape[0]}; they must match")


def as_int(v, name: str, low: int | None = None, high: int | None = None) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (numbers.Integral, np.integer)):
        raise ValueError(f"{name} must be an integer, got {v!r}")
    v = int(v)
    if low is not None and v < low:
        raise ValueError(f"{name} must be >= {low}, got {v}")
    if high is not None and v > high:
        raise ValueError(f"{name} must be <= {high}, got {v}")
    return v


def as_positive(v, name: str, allow_zero: bool = False) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (numbers.Real, np.floating, np.integer)):
        raise ValueError(f"{name} must be a real number, got {v!r}")
    v = float(v)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {v}")
    return v


def as_device(name, what: str = "--device") -> torch.device:
    """A torch device this machine has: ``auto`` (the GPU if there is one, else the CPU), ``cpu``,
    ``cuda``, ``cuda:N``, ``mps``; anything else, or a GPU that is not there, is a `ValueError`
    naming `what`."""
    if isinstance(name, str) and name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = name if isinstance(name, torch.device) else torch.device(name)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"{what} {name!r} is not a device (auto, cpu, cuda, cuda:N or mps)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{what} {name}: CUDA is not available on this machine (use cpu or auto)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"{what} {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif device.type == "mps":
        if not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
            raise ValueError(f"{what} {name}: MPS is not available on this machine (use cpu or auto)")
    elif device.type != "cpu":
        raise ValueError(f"{what} {name}: only cpu, cuda and mps devices are supported")
    return device
