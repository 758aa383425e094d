"""`conformance/results/ports.md` and its generator (`python -m conformance.ports.report`).

Cheap checks only: the committed table lists every adapter of `conformance.ports.PORTS` and states a
cause for every failure; the generator runs one small adapter end to end (one subprocess, a few
seconds) and reports a library that is not installed as such. CI rebuilds the whole table
(`.ci/run`), which fails there if a failure has no stated cause.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from conformance.ports import PORTS, report  # noqa: E402


def test_committed_table_lists_every_adapter_and_every_cause():
    text = report.OUTPUT.read_text()
    assert text.startswith("# Real libraries through `pytest conformance/`")
    for module, (library, _) in PORTS.items():
        assert f"| {library} | `conformance.ports.{module}` |" in text, f"{module} is not in {report.OUTPUT}"
    assert report.NO_CAUSE not in text, "a failure without a stated cause: add it to conformance/ports/causes.py"


def test_generator_runs_an_adapter(tmp_path):
    out = tmp_path / "ports.md"
    proc = subprocess.run([sys.executable, "-m", "conformance.ports.report", "--only", "numpy_port", "--output", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    assert "| `sdf_gradient` | pass 3 |" in text, text
    assert "| NumPy | `conformance.ports.numpy_port` | numpy " in text


def test_a_library_that_is_not_installed_is_reported(monkeypatch):
    monkeypatch.setitem(report.PORTS, "absent_port", ("Absent", "no-such-distribution-for-flownet3dpp"))
    outcome = report.run("absent_port")
    assert outcome.status == "not installed"
    text, unstated = report.render([outcome])
    assert "| Absent | `conformance.ports.absent_port` | not installed: the distribution " in text
    assert unstated == []
