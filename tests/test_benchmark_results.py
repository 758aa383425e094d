"""Regenerating a benchmark's results file keeps its hand-written `## Findings` sections."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._results import write_keeping_findings  # noqa: E402


def test_regeneration_replaces_the_measured_part_and_keeps_the_findings(tmp_path):
    out = tmp_path / "results" / "x.md"  # the folder does not exist yet
    write_keeping_findings(out, ["# X", "", "| a | 1 |", ""])
    assert out.read_text() == "# X\n\n| a | 1 |\n"
    out.write_text(out.read_text() + "\n## Findings (by hand)\n\n- a is 1.\n")
    write_keeping_findings(out, ["# X", "", "| a | 2 |", ""])
    assert out.read_text() == "# X\n\n| a | 2 |\n\n## Findings (by hand)\n\n- a is 1.\n"
