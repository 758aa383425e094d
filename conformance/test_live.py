"""Live cases: the port against the reference on fresh inputs that Hypothesis builds.

For every function with a strategy in `strategies.STRATEGIES`, the reference is run on each drawn
input and the port must agree within the function's tolerance (the same comparators as the golden
cases). A failure names the function and the recipe of the input (``seed=.. n=..``).
"""
from __future__ import annotations

import pytest
from hypothesis import given, settings

import reference

from . import port
from .compare import compare
from .conftest import LIVE
from .strategies import STRATEGIES
from .tolerances import tolerance

#: functions whose every call costs ~0.1-1 s get a quarter of the examples (the golden cases cover them too)
EXPENSIVE = {"flownet3d_forward", "raycast", "sobolev_fusion", "killing_fusion", "refine_field"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.port_function(n)) for n in STRATEGIES])
def test_live(name):
    port.function(name)                                  # missing: skip before Hypothesis starts
    ref, tol = getattr(reference, name), tolerance(name)

    @settings(LIVE, max_examples=max(1, LIVE.max_examples // 4) if name in EXPENSIVE else LIVE.max_examples)
    @given(recipe=STRATEGIES[name])
    def agree(recipe):
        want = ref(**recipe.kwargs)
        got = port.call(name, recipe.label, recipe.kwargs)
        compare(name, recipe.label, got, want, recipe.kwargs, tol)

    agree()
