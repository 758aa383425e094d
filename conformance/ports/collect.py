"""pytest plugin for `conformance.ports.report`: every conformance test's outcome, as JSON.

``python -m pytest conformance -p conformance.ports.collect`` with ``CONFORMANCE_COLLECT=path``
appends one JSON line per test to ``path`` (after a first line ``{"port", "version"}``), each
``{"nodeid", "function", "kind", "outcome", "message"}``, as the test ends, and writes the node id of
the test that is running to ``path + ".running"``, so that a library that kills the interpreter
(a segmentation fault) leaves the records before it and the name of the test that did it: ``kind`` is
``golden``, ``live`` or ``bad_input`` (the test module), ``outcome`` ``pass``, ``fail``, ``missing``
or ``skip`` (as the suite's own summary counts them), ``message`` the suite's failure message (its
line naming the function) or the skip reason.
"""
from __future__ import annotations

import json
import os

from conformance import port

COLLECT_ENV = "CONFORMANCE_COLLECT"
_RECORDS: dict[str, dict] = {}
_KINDS = {"test_golden.py": "golden", "test_live.py": "live", "test_bad_input.py": "bad_input"}


def _message(report, fn: str) -> str:
    text = report.longreprtext if hasattr(report, "longreprtext") else str(report.longrepr)
    if report.skipped and isinstance(report.longrepr, tuple):
        text = report.longrepr[2]
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    for line in lines:                                  # the suite's own message: "fn(case): ..."
        bare = line.lstrip("|+ ").removeprefix("E ").strip().removeprefix("Failed: ")   # Hypothesis' groups
        if bare.startswith(fn + "("):
            return bare
    return lines[-1] if lines else ""


def _path() -> str | None:
    return os.environ.get(COLLECT_ENV) or None


def _write(line: dict) -> None:
    with open(_path(), "a") as f:
        f.write(json.dumps(line) + "\n")


def pytest_sessionstart(session):
    if _path():
        _write({"port": port.port_name(), "version": port.version()})


def pytest_runtest_logstart(nodeid, location):
    if _path():
        with open(_path() + ".running", "w") as f:
            f.write(nodeid)


def pytest_runtest_logreport(report):
    fn = dict(report.user_properties).get("port_function")
    if fn is None:
        return
    if report.failed:
        outcome = "fail"
    elif report.skipped:
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        outcome = "missing" if port.MISSING in reason else "skip"
    elif report.when == "call":
        outcome = "pass"
    else:
        return
    previous = _RECORDS.get(report.nodeid)
    if previous is not None and previous["outcome"] == "fail":
        return
    module = report.nodeid.split("::")[0].rsplit("/", 1)[-1]
    _RECORDS[report.nodeid] = record = {
        "nodeid": report.nodeid, "function": fn, "kind": _KINDS.get(module, module), "outcome": outcome,
        "message": _message(report, fn) if outcome != "pass" else ""}
    if _path():
        _write(record)                                 # a teardown's later report replaces this one (last wins)
