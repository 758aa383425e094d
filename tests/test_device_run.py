"""`benchmarks/device.py`, the prepared GPU run: every stage at a tiny size on CPU, and its report.

The whole script runs once (about a minute on 2 CPU cores: two short pytest runs, a few steps of
the small network, one epoch of the quick training); the stage runner's failure and time-out paths
are checked on their own with trivial commands.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import device  # noqa: E402


@pytest.fixture(scope="module")
def tiny_report(tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("device") / "device.md"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "device.py"), "--device", "cpu", "--tiny",
                           "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=4 * 900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out.read_text()


def test_the_tiny_run_writes_every_stage_with_its_command_and_status(tiny_report):
    text = tiny_report
    assert text.startswith("# The device run")
    assert "Command: `python benchmarks/device.py --device cpu --tiny" in text
    assert "Machine: no GPU;" in text and "device `cpu`" in text
    for name in device.STAGES:
        assert f"\n## {name}\n" in text, name
        row = next(line for line in text.splitlines() if line.startswith(f"| {name} |"))
        assert "| ok |" in row, row                                  # every stage passes at the tiny size
    assert "CONFORMANCE_DEVICE=cpu CONFORMANCE_EXAMPLES=4 python -m pytest" in text
    assert "python -m fast.train --preset quick" in text and "--device cpu" in text


def test_the_tiny_throughput_stage_reports_float32_and_both_mixed_precisions(tiny_report):
    section = tiny_report.split("\n## throughput\n")[1].split("\n## ")[0]
    rows = [line for line in section.splitlines() if line.startswith("| ") and "precision" not in line
            and "---" not in line]
    assert [r.split(" | ")[0] for r in rows] == ["| float32", "| bfloat16 autocast", "| float16 autocast"]
    samples = float(rows[0].split(" | ")[3])
    assert samples > 0
    for row in rows[1:]:            # either timed within the tolerance, or its deviation stated beside it
        assert "outside the tolerance" in row or row.count(" s |") == 1, row


def test_a_failing_or_overrunning_stage_is_reported_not_raised(tmp_path):
    failed = device.run_stage("x", [sys.executable, "-c", "import sys; print('boom'); sys.exit(3)"], {}, 30, tmp_path)
    assert failed["status"] == "failed (exit status 3)" and failed["tail"] == ["boom"]
    slow = device.run_stage("y", [sys.executable, "-c", "import time; print('started', flush=True); time.sleep(30)"],
                            {}, 1, tmp_path)
    assert slow["status"] == "timed out after 1 s" and slow["wall_s"] < 20
    missing = device.run_stage("z", [str(tmp_path / "no-such-program")], {}, 5, tmp_path)
    assert missing["status"].startswith("failed to start")


def test_the_limits_fit_in_eight_minutes():
    assert set(device.LIMITS) == set(device.STAGES) == set(device.TINY_LIMITS)
    assert sum(device.LIMITS.values()) <= 8 * 60 - 20               # room for the start-up and the report
