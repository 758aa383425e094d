"""`fast.figures`: a run's curves.png and a pair's figure are PNG files, written atomically; what the
final training table says it counts."""
from __future__ import annotations

import numpy as np

from fast.figures import write_curves, write_pair_figure
from fast.evaluation import held_out_line

PNG = b"\x89PNG\r\n\x1a\n"


def test_curves_from_metrics_rows_as_written_and_as_read_back(tmp_path):
    rows = [{"epoch": e, "train_loss": 1.0 / e, "val_epe": 0.3 / e, "val_epe_zero": 0.35} for e in (1, 2, 3)]
    assert write_curves(tmp_path / "curves.png", rows).read_bytes()[:8] == PNG
    as_csv = [{k: str(v) for k, v in r.items()} | {"val_epe": ""} for r in rows[:1]]  # a resumed run's rows; a blank
    write_curves(tmp_path / "curves.png", as_csv)
    assert (tmp_path / "curves.png").read_bytes()[:8] == PNG
    assert sorted(p.name for p in tmp_path.iterdir()) == ["curves.png"]  # no temporary file left


def test_pair_figure(tmp_path):
    rng = np.random.default_rng(0)
    pc1 = rng.uniform([-3, -2, 4], [3, 2, 8], (600, 3))
    gt = np.tile([0.2, 0.0, -0.1], (600, 1))
    pc2 = rng.permutation(pc1 + gt)[:500]  # N2 != N1
    mask = rng.uniform(size=600) < 0.9
    path = write_pair_figure(tmp_path / "pair.png", pc1, pc2, gt + rng.normal(0, 0.05, gt.shape), gt, mask, "pair 0")
    assert path.read_bytes()[:8] == PNG
    write_pair_figure(tmp_path / "perfect.png", pc1, pc2, gt, gt)  # zero error everywhere: still a colour scale
    assert (tmp_path / "perfect.png").read_bytes()[:8] == PNG


def test_the_final_table_says_how_many_pairs_it_counts():
    rows = [("model", {"samples": 4}), ("zero", {"samples": 4})]
    assert held_out_line(rows, 4) == "held-out pairs (4)"
    assert held_out_line(rows, 64, dry_run=True) == "held-out pairs (4 of 64, one batch: a dry run)"
