"""pytest plugin: which tests run which function of ``reference/`` (``-p conformance.mutation.trace``).

Writes ``$MUTATION_TRACE`` (JSON): ``{"<file>:<first line of the def>": [test node ids]}`` for every
function (nested ones and lambdas included) that a test calls, directly or through others. `select`
uses it to run, for a mutant, only the tests that execute the mutated function.
"""
from __future__ import annotations

import json
import os
import sys
from collections import defaultdict
from pathlib import Path

import pytest

_ROOT = str(Path.cwd() / "reference") + os.sep
_CALLS: dict[str, set[str]] = defaultdict(set)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    nodeid = item.nodeid

    def profile(frame, event, arg):
        if event == "call":
            code = frame.f_code
            if code.co_filename.startswith(_ROOT):
                _CALLS[f"{Path(code.co_filename).name}:{code.co_firstlineno}"].add(nodeid)

    sys.setprofile(profile)
    try:
        return (yield)
    finally:
        sys.setprofile(None)


def pytest_sessionfinish(session, exitstatus):
    out = os.environ.get("MUTATION_TRACE")
    if out:
        Path(out).write_text(json.dumps({k: sorted(v) for k, v in sorted(_CALLS.items())}, indent=0))
