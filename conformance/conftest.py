"""pytest plumbing of the conformance suite: the port, the header, the per-function summary.

- ``CONFORMANCE_PORT=pkg.module`` picks the port (default: the fast path's NumPy adapter).
- The header names the port module, its file and its ``__version__``.
- Each test is marked ``port_function(name)``; the terminal summary lists, per function, how many of
  its tests passed, failed, were missing (the port lacks the function) or were skipped otherwise.
- Hypothesis: the conformance tests carry their own settings (`LIVE`), derandomised under
  ``HYPOTHESIS_PROFILE=ci`` or ``CI=true``, so the suite is repeatable without the project's
  ``tests/conftest.py``; ``CONFORMANCE_EXAMPLES=n`` sets the examples per live test (default 10, 4 in CI).
- ``CONFORMANCE_STRICT=1``: a missing function fails the run (exit status 1), for a port that claims
  to be complete.
"""
from __future__ import annotations

import os
from collections import defaultdict

import pytest
from hypothesis import HealthCheck, settings

from . import port

_CI = os.environ.get("HYPOTHESIS_PROFILE") == "ci" or os.environ.get("CI", "").lower() == "true"
EXAMPLES = int(os.environ.get("CONFORMANCE_EXAMPLES", "4" if _CI else "10"))
LIVE = settings(max_examples=EXAMPLES, derandomize=_CI, deadline=None, database=None if _CI else settings().database,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture],
                print_blob=True)

_OUTCOMES: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
_SEEN: dict[str, str] = {}


def pytest_configure(config):
    config.addinivalue_line("markers", "port_function(name): the SPEC function a conformance test checks")
    port.load()                                  # a port that does not import stops the run here, said once


def pytest_report_header(config):
    module = port.load()
    return [f"conformance port: {port.port_name()} (version {port.version()}, "
            f"{getattr(module, '__file__', 'no file')}); set {port.PORT_ENV}=pkg.module to test another"]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    marker = item.get_closest_marker("port_function")
    if marker is not None:
        report.user_properties.append(("port_function", marker.args[0]))


def _status(report) -> str | None:
    if report.failed:
        return "fail"
    if report.skipped:
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        return "missing" if port.MISSING in reason else "skip"
    if report.passed and report.when == "call":
        return "pass"
    return None


def pytest_runtest_logreport(report):
    fn = dict(report.user_properties).get("port_function")
    status = _status(report)
    if fn is None or status is None:
        return
    previous = _SEEN.get(report.nodeid)
    if previous == "fail":                       # a teardown after a failed call stays a failure
        return
    if previous is not None:
        _OUTCOMES[fn][previous] -= 1
    _SEEN[report.nodeid] = status
    _OUTCOMES[fn][status] += 1


def pytest_sessionfinish(session, exitstatus):
    strict = os.environ.get("CONFORMANCE_STRICT", "") not in ("", "0")
    if strict and exitstatus == 0 and any(o["missing"] for o in _OUTCOMES.values()):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter):
    if not _OUTCOMES:
        return
    tr = terminalreporter
    tr.section(f"conformance of {port.port_name()} (version {port.version()})")
    width = max(len(fn) for fn in _OUTCOMES)
    tr.write_line(f"{'function':<{width}}  {'pass':>5} {'fail':>5} {'missing':>8} {'skip':>5}  verdict")
    verdicts = defaultdict(list)
    for fn in sorted(_OUTCOMES):
        o = _OUTCOMES[fn]
        verdict = "FAIL" if o["fail"] else "missing" if o["missing"] and not o["pass"] else \
            "pass" if o["pass"] else "skipped"
        verdicts[verdict].append(fn)
        tr.write_line(f"{fn:<{width}}  {o['pass']:>5} {o['fail']:>5} {o['missing']:>8} {o['skip']:>5}  {verdict}")
    tr.write_line(", ".join(f"{len(v)} {k}" for k, v in sorted(verdicts.items())) + " (functions)")
    if verdicts["FAIL"]:
        tr.write_line("failing: " + ", ".join(verdicts["FAIL"]))
    if verdicts["missing"]:
        tr.write_line("missing from the port: " + ", ".join(verdicts["missing"])
                      + (" (CONFORMANCE_STRICT: the run fails)" if os.environ.get("CONFORMANCE_STRICT", "") not in ("", "0")
                         else ""))
