"""Shared test set-up: Hypothesis profiles and the path to the shared real-data samples.

HYPOTHESIS_PROFILE=ci (set by .ci/run) is derandomised with no deadline and a fixed number of
examples, so CI is repeatable on a noisy 2-core machine; `dev` (the default) explores more.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:          # `pytest tests/FILE` (the console script) does not put the root there,
    sys.path.insert(0, str(ROOT))      # `python -m pytest` does: both can then import `conformance` and `benchmarks`

settings.register_profile(
    "ci", derandomize=True, deadline=None, max_examples=20, print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile("dev", deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))

SHARED_DATA = ROOT.parent / "shared" / "data"


def shared_data_path(*parts: str) -> Path:
    """Path under ../shared/data; skips the test when it is absent, but fails when CI=true
    (CI always has it, so a wrong path cannot pass unseen)."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        msg = f"shared data sample {path} not found (a user's clone has no ../shared/)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg + " but CI=true: CI always has it")
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def shared_data():
    """The `shared_data_path` helper as a fixture: ``shared_data("7scenes", "frame-000000.depth.png")``.
    Test files take it as this fixture and import nothing from conftest (``from tests.conftest import``
    fails under ``pytest FILE`` without the root on sys.path, and loads this file a second time with it)."""
    return shared_data_path


@pytest.fixture
def one_thread():
    """Run the test on one torch thread: on the tiny volumes of the reconstruction tests the thread
    pool costs more than it gives (20x on a loaded 2-core box). Use with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
