"""Golden cases: the port on the stored inputs against the reference's stored outputs.

One test per case of ``conformance/cases/<function>.npz`` (`python -m conformance.generate` writes
them); the comparison and its tolerance are the function's entries in `compare.COMPARATORS` and
`tolerances.TOLERANCE`. A function the port lacks skips as missing; one that raises fails.
"""
from __future__ import annotations

import os

import pytest

from . import port
from .compare import compare
from .store import load_all
from .tolerances import tolerance

#: ``CONFORMANCE_GOLDEN=knn,ball_query``: load (and test) only these functions' cases; the mutation
#: run sets it to the functions of a mutant's tests (conformance/mutation/select.py). Default: all.
ONLY = {f for f in os.environ.get("CONFORMANCE_GOLDEN", "").split(",") if f} or None
CASES = load_all(functions=ONLY)


@pytest.mark.parametrize("case", [pytest.param(c, id=f"{c.function}-{c.name}", marks=pytest.mark.port_function(c.function))
                                  for c in CASES])
def test_golden(case):
    got = port.call(case.function, case.name, case.kwargs)
    compare(case.function, case.name, got, case.output, case.kwargs, tolerance(case.function),
            stable=case.meta.get("stable"))


def test_cases_exist():
    """The suite is not vacuous: the stored cases are there (a broken checkout would pass nothing)."""
    if ONLY is not None:
        pytest.skip(f"CONFORMANCE_GOLDEN={','.join(sorted(ONLY))}: a part of the cases only")
    assert len(CASES) >= 100, f"only {len(CASES)} golden cases found; run python -m conformance.generate"


def test_every_protocol_function_is_covered():
    """Each function of the protocol has golden cases, a live strategy, bad input, a tolerance, and
    exists in the reference: a function added to spec.py without them would go unchecked."""
    import reference

    from .bad_inputs import bad_inputs
    from .spec import FUNCTIONS
    from .strategies import STRATEGIES
    from .tolerances import TOLERANCE

    golden, bad = {c.function for c in CASES}, {fn for fn, *_ in bad_inputs()}
    for what, have in (("golden cases", golden), ("a live strategy", set(STRATEGIES)), ("bad input", bad),
                       ("a tolerance", set(TOLERANCE)), ("a reference function", set(dir(reference)))):
        lacking = sorted(set(FUNCTIONS) - have)
        assert not lacking, f"without {what}: {lacking}"
