"""Bad input raises `ValueError` naming the argument (docs/SPECIFICATION.md, Conventions), for every function.

Never a silent NaN, never a `TypeError` or `IndexError` from deep inside: a port that returns, or
raises anything else, fails with the function, the broken argument and what happened.
"""
from __future__ import annotations

import re

import pytest

from . import port
from .bad_inputs import bad_inputs, naming


@pytest.mark.parametrize("fn, label, kwargs, arg", [
    pytest.param(fn, label, kw, arg, id=f"{fn}-{label}", marks=pytest.mark.port_function(fn))
    for fn, label, kw, arg in bad_inputs()])
def test_bad_input_raises_value_error(fn, label, kwargs, arg):
    f = port.function(fn)
    try:
        out = f(**kwargs)
    except ValueError as exc:
        if not re.search(naming(arg), str(exc)):
            pytest.fail(f"{fn}({label}): raised ValueError {str(exc)!r}, which does not name the argument {arg!r}",
                        pytrace=False)
        return
    except Exception as exc:  # any other exception is the wrong contract
        pytest.fail(f"{fn}({label}): raised {type(exc).__name__} ({exc}); bad input must raise ValueError naming "
                    f"{arg!r}", pytrace=False)
    pytest.fail(f"{fn}({label}): returned {type(out).__name__} where bad input must raise ValueError naming {arg!r}",
                pytrace=False)
