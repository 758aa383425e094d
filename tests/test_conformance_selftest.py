"""Self-test of `pytest conformance/`: it passes the reference and the fast path, and catches broken ports.

Each run is a subprocess ``python -m pytest conformance`` with ``CONFORMANCE_PORT`` set, as a port
author would run it. The reference and the fast path (float64 here; the project's own test run
already covers the default float32 adapter in-process) must pass everything; each deliberately
broken port of `conformance.broken_ports` (the tests of its function only, ``-k``) must fail,
naming that function and no other, with the ``function(case): got X at index I, reference Y,
tolerance T`` message; the worked example of conformance/README.md must pass its three functions
and report the rest as missing. The runs go two at a time (two cores).
"""
from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _broken_ports() -> dict[str, str]:
    """`conformance.broken_ports.BROKEN` (module -> the function it breaks), read from its file: the
    project root need not be on sys.path when pytest collects tests/."""
    spec = importlib.util.spec_from_file_location("_broken_ports", ROOT / "conformance" / "broken_ports" / "__init__.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.BROKEN


BROKEN = _broken_ports()
VALUE_MISMATCH = r"{fn}\([^\n]*\): got [^\n]* at index [^\n]*, reference [^\n]*, tolerance "
#: what each broken port's failure must say besides the function's name (default: a value mismatch)
EXPECTED = {
    "cosine_raises_when_static": r"cosine_loss\(all_gt_zero\): raised ZeroDivisionError where it must return",
    "l2_nan_on_empty_mask": r"l2_loss\(mask selects nothing\): returned float where bad input must raise ValueError",
    "mesh_mask_lower_corner": r"extract_mesh\(sphere\): got shape \(201, 3\) verts, reference shape \(228, 3\)",
}

#: the convention a broken port follows, as the suite's diagnosis (`conformance.diagnose`) names it in
#: the failure message, so that a port author sees the difference at once
DIAGNOSED = {
    "ball_query_by_distance": r"ball_query\([^\n]*; the port lists the points in the ball nearest first",
    "ball_query_inclusive": r"ball_query\([^\n]*; point \d+ lies exactly at the radius",
    "knn_ties_high_index": r"knn\([^\n]*; a tie: points \d+ and \d+ are equally far",
    "fps_random_start": r"farthest_point_sample\([^\n]*; the first index is \d+: the protocol starts at index 0",
    "normals_unoriented": r"estimate_normals\([^\n]*the normal faces away from the viewpoint",
    "mesh_mask_lower_corner": r"extract_mesh\(sphere\)[^\n]*the cubes one voxel below the observed ones",
}


@dataclass(frozen=True)
class Run:
    port: str                      # CONFORMANCE_PORT ("" = the default, the fast adapter)
    args: tuple = ()               # extra pytest arguments (-k ...)
    env: tuple = ()                # extra environment, as (name, value) pairs
    quiet: bool = True             # -q; off where the test reads the header


RUNS = {
    "reference": Run("reference", quiet=False),
    "fast_float64": Run("", env=(("CONFORMANCE_FAST_DTYPE", "float64"),), quiet=False),
    "minimal_port": Run("conformance.examples.minimal_port"),
    **{name: Run(f"conformance.broken_ports.{name}", ("-k", fn)) for name, fn in BROKEN.items()},
}


def _run(run: Run) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CONFORMANCE_")}
    env.update(CONFORMANCE_PORT=run.port, CONFORMANCE_EXAMPLES="2", HYPOTHESIS_PROFILE="ci", **dict(run.env))
    cmd = [sys.executable, "-m", "pytest", "conformance", *(["-q"] if run.quiet else []), "-p", "no:cacheprovider",
           *run.args]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def runs() -> dict[str, subprocess.CompletedProcess]:
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {name: pool.submit(_run, run) for name, run in RUNS.items()}
        return {name: f.result() for name, f in futures.items()}


def _summary(run: subprocess.CompletedProcess) -> dict[str, str]:
    """function -> verdict, read off the suite's terminal summary table."""
    table = re.findall(r"^(\w+)\s+\d+\s+\d+\s+\d+\s+\d+\s+(pass|FAIL|missing|skipped)$", run.stdout, re.M)
    assert table, f"no conformance summary in the output:\n{run.stdout[-3000:]}\n{run.stderr[-2000:]}"
    return dict(table)


@pytest.mark.parametrize("name", ["reference", "fast_float64"])
def test_reference_and_fast_pass(runs, name):
    run = runs[name]
    assert run.returncode == 0, f"{name} fails its own conformance suite:\n{run.stdout[-5000:]}\n{run.stderr[-2000:]}"
    verdicts = _summary(run)
    assert set(verdicts.values()) == {"pass"}, verdicts
    assert "conformance port: " in run.stdout and "version" in run.stdout   # the header names the port


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_broken_port_fails_naming_the_function(runs, name):
    run, fn = runs[name], BROKEN[name]
    assert run.returncode == 1, f"broken port {name} was not caught:\n{run.stdout[-4000:]}\n{run.stderr[-2000:]}"
    verdicts = _summary(run)
    assert verdicts.pop(fn) == "FAIL", f"{name}: {fn} not reported as failing"
    assert set(verdicts.values()) <= {"pass"}, f"{name} breaks only {fn}, yet: {verdicts}"
    pattern = EXPECTED.get(name, VALUE_MISMATCH.format(fn=re.escape(fn)))
    assert re.search(pattern, run.stdout), f"{name}: no message matching {pattern!r} in\n{run.stdout[-4000:]}"
    assert re.search(rf"^failing: {fn}$", run.stdout, re.M)


@pytest.mark.parametrize("name", sorted(DIAGNOSED))
def test_broken_port_failure_names_the_convention(runs, name):
    assert re.search(DIAGNOSED[name], runs[name].stdout), \
        f"{name}: no diagnosis matching {DIAGNOSED[name]!r} in\n{runs[name].stdout[-4000:]}"


def test_missing_functions_are_reported_missing_never_passed(runs):
    run = runs["minimal_port"]
    assert run.returncode == 0, run.stdout[-4000:]
    verdicts = _summary(run)
    assert {fn for fn, v in verdicts.items() if v == "pass"} == {"knn", "l2_loss", "l2_loss_grad"}
    assert {v for fn, v in verdicts.items() if fn not in ("knn", "l2_loss", "l2_loss_grad")} == {"missing"}
    assert "MISSING: conformance.examples.minimal_port has no function ball_query" in run.stdout
    assert re.search(r"^missing from the port: .*\bball_query\b", run.stdout, re.M)
