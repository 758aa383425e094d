"""Results-file helpers: regeneration keeps the hand-written `## Findings` part; plot_runs reads run CSVs."""
from __future__ import annotations

import pytest

from benchmarks._results import write_keeping_findings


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
    mpimg.imsave(a, np.tile([1.0, 0.0, 0.0], (40, 60, 1)))          # red, 40 x 60
    mpimg.imsave(b, np.tile([0.0, 0.0, 1.0], (30, 60, 1)))          # blue, 30 x 60
    assert main([str(tmp_path / "s.png"), "title", str(a), "first", str(b), "second"]) == 0
    out = mpimg.imread(tmp_path / "s.png")[..., :3]
    assert out.shape[0] > 70                                        # room for both pictures
    boxes = []
    for colour in ([1.0, 0.0, 0.0], [0.0, 0.0, 1.0]):               # each picture is there, whole
        rows, cols = np.nonzero(np.abs(out - colour).max(axis=-1) < 0.1)
        assert len(rows), f"no pixel of colour {colour}"
        height, width = rows.max() - rows.min() + 1, cols.max() - cols.min() + 1
        assert len(rows) == height * width                          # one solid rectangle
        boxes.append((rows.min(), rows.max(), height, width))
    (top_a, bottom_a, h_a, w_a), (top_b, _, h_b, w_b) = boxes
    assert bottom_a < top_b                                         # the first above the second
    assert abs(w_a / h_a - 60 / 40) < 0.1 and abs(w_b / h_b - 60 / 30) < 0.1   # neither distorted
    with pytest.raises(SystemExit, match="missing.png"):
        main([str(tmp_path / "t.png"), "title", str(tmp_path / "missing.png"), "x"])
