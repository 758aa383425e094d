"""Results-file helpers: regeneration keeps the hand-written `## Findings` part; plot_runs reads run CSVs."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._results import write_keeping_findings  # noqa: E402


def test_regeneration_replaces_the_measured_part_and_keeps_the_findings(tmp_path):
    out = tmp_path / "results" / "x.md"  # the folder does not exist yet
    write_keeping_findings(out, ["# X", "", "| a | 1 |", ""])
    assert out.read_text() == "# X\n\n| a | 1 |\n"
    out.write_text(out.read_text() + "\n## Findings (by hand)\n\n- a is 1.\n")
    write_keeping_findings(out, ["# X", "", "| a | 2 |", ""])
    assert out.read_text() == "# X\n\n| a | 2 |\n\n## Findings (by hand)\n\n- a is 1.\n"


def test_plot_runs_reads_metrics_csvs_and_rejects_other_files(tmp_path):
    from benchmarks.plot_runs import main, read_curve

    run = tmp_path / "metrics.csv"
    run.write_text("epoch,step,val_epe,val_epe_zero\n1,250,0.4,0.5\n2,500,0.25,0.5\n")
    assert read_curve(run) == ([250, 500], [0.8, 0.5])
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="other.csv"):
        read_curve(other)
    assert main([str(tmp_path / "curves.png"), f"a run={run}"]) == 0 and (tmp_path / "curves.png").stat().st_size > 0


def test_stack_figures_stacks_pictures_and_names_a_missing_one(tmp_path):
    import matplotlib.image as mpimg
    import numpy as np

    from benchmarks.stack_figures import main

    a, b = tmp_path / "a.png", tmp_path / "b.png"
    mpimg.imsave(a, np.zeros((40, 60, 3)))
    mpimg.imsave(b, np.ones((30, 60, 3)))
    assert main([str(tmp_path / "s.png"), "title", str(a), "first", str(b), "second"]) == 0
    assert mpimg.imread(tmp_path / "s.png").shape[0] > 70           # both pictures, one above the other
    with pytest.raises(SystemExit, match="missing.png"):
        main([str(tmp_path / "t.png"), "title", str(tmp_path / "missing.png"), "x"])
