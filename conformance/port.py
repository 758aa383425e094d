"""The port under test: which module it is, and calling its functions the way the suite needs.

``CONFORMANCE_PORT=pkg.module`` names it; without the variable the suite tests the fast path through
its NumPy adapter (`conformance.adapters.fast_numpy`); ``CONFORMANCE_PORT=reference`` tests the
reference itself. A function the port lacks is *missing*: its tests are skipped with a reason that
starts with ``MISSING`` and are counted as missing in the final summary, never as passed.
"""
from __future__ import annotations

import copy
import functools
import importlib
import os
from types import ModuleType

import numpy as np
import pytest

PORT_ENV = "CONFORMANCE_PORT"
DEFAULT_PORT = "conformance.adapters.fast_numpy"
MISSING = "MISSING"  # the first word of a missing function's skip reason


def port_name() -> str:
    return os.environ.get(PORT_ENV, "").strip() or DEFAULT_PORT


@functools.cache
def load() -> ModuleType:
    """Import the port once; an import error is reported as a usage error, not as failed tests."""
    name = port_name()
    try:
        return importlib.import_module(name)
    except Exception as exc:  # the port's own import error, whatever it is
        raise pytest.UsageError(f"{PORT_ENV}={name}: the port module could not be imported: "
                                f"{type(exc).__name__}: {exc}") from exc


def version() -> str:
    return str(getattr(load(), "__version__", "unknown (the module has no __version__)"))


def has(name: str) -> bool:
    return callable(getattr(load(), name, None))


def function(name: str):
    """The port's `name`, or a skip that the summary counts as missing."""
    fn = getattr(load(), name, None)
    if not callable(fn):
        pytest.skip(f"{MISSING}: {port_name()} has no function {name}")
    return fn


def call(name: str, case: str, kwargs: dict):
    """Call the port's `name` on (a copy of) `kwargs`; raising is a failure, and so is changing an input.

    The failure message names the function and the case: ``name(case): raised ValueError: ...``.
    """
    fn = function(name)
    given = copy.deepcopy(kwargs)
    try:
        out = fn(**given)
    except Exception as exc:  # any exception from a call that must return is the port's failure
        pytest.fail(f"{name}({case}): raised {type(exc).__name__} where it must return: {exc}", pytrace=False)
    for key, value in kwargs.items():
        if isinstance(value, np.ndarray) and not np.array_equal(given[key], value):
            pytest.fail(f"{name}({case}): modified its input {key!r} in place", pytrace=False)
    return out
