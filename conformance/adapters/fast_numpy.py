"""The fast path (`fast`, PyTorch) as a port: NumPy in, NumPy out, the suite's default.

Each SPEC function that `fast` has is wrapped: floating-point arrays become tensors of the compute
dtype on the compute device, bool arrays bool tensors; everything else (integer arrays, lists,
scalars, strings) is passed through untouched, so `fast`'s own validation meets bad input as a user's
call would. Outputs come back as NumPy arrays, Python scalars, tuples and dicts of them. The losses'
gradients (``*_grad``) are `fast`'s autograd, the way a port in any differentiable framework
provides them.

Environment:
- ``CONFORMANCE_FAST_DTYPE``: ``float32`` (default, as a port computing in single precision) or
  ``float64``;
- ``CONFORMANCE_DEVICE``: ``cpu`` (default) or a torch device such as ``cuda``.
"""
from __future__ import annotations

import functools
import os

import numpy as np
import torch

import fast
from conformance.spec import FUNCTIONS, LOSSES

DTYPES = {"float32": torch.float32, "float64": torch.float64}
_dtype_name = os.environ.get("CONFORMANCE_FAST_DTYPE", "float32")
if _dtype_name not in DTYPES:
    raise ValueError(f"CONFORMANCE_FAST_DTYPE must be one of {sorted(DTYPES)}, got {_dtype_name!r}")
DTYPE = DTYPES[_dtype_name]
DEVICE = torch.device(os.environ.get("CONFORMANCE_DEVICE", "cpu"))

__version__ = f"fast {fast.__version__} (torch {torch.__version__}), {_dtype_name} on {DEVICE}"


def to_torch(value):
    """A NumPy float array as a compute-dtype tensor, a bool array as a bool tensor, a dict of
    arrays (model parameters) entry by entry; anything else unchanged."""
    if isinstance(value, np.ndarray):
        if value.dtype == bool:
            return torch.from_numpy(value).to(DEVICE)
        if np.issubdtype(value.dtype, np.floating):
            return torch.from_numpy(np.ascontiguousarray(value)).to(device=DEVICE, dtype=DTYPE)
        return value
    if isinstance(value, dict):
        return {k: to_torch(v) for k, v in value.items()}
    return value


def to_numpy(value):
    """Tensors back to NumPy (0-d tensors to Python scalars), through tuples and dicts."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        return value.item() if value.dim() == 0 else value.numpy()
    if isinstance(value, tuple):
        return tuple(to_numpy(v) for v in value)
    if isinstance(value, dict):
        return {k: to_numpy(v) for k, v in value.items()}
    return value


def wrap(fn):
    @functools.wraps(fn)
    def numpy_fn(*args, **kwargs):
        return to_numpy(fn(*(to_torch(a) for a in args), **{k: to_torch(v) for k, v in kwargs.items()}))
    return numpy_fn


def autograd(loss):
    """``loss_grad(**kwargs)``: d loss / d pred by torch autograd, as a NumPy array."""
    @functools.wraps(loss)
    def grad(**kwargs):
        args = {k: to_torch(v) for k, v in kwargs.items()}
        pred = args.get("pred")
        if isinstance(pred, torch.Tensor):
            pred = args["pred"] = pred.detach().requires_grad_(True)
        value = loss(**args)
        (g,) = torch.autograd.grad(value, pred)
        return g.detach().cpu().numpy()
    grad.__name__ = grad.__qualname__ = f"{loss.__name__}_grad"
    return grad


for _name in FUNCTIONS:
    if hasattr(fast, _name):
        globals()[_name] = wrap(getattr(fast, _name))
for _name in LOSSES:
    if hasattr(fast, _name):
        globals()[f"{_name}_grad"] = autograd(getattr(fast, _name))
