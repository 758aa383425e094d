"""No silent result: a warning a user cannot act on never leaves a computation, `--no-progress` silences the
data generator's bar, and a data file with no usable point is named (skipped with a warning, or refused)."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from fast.data import FlyingThings3D
from fast.data.datasets import load_pair
from fast.data.hplflownet import HPLFlowNet
from fast.data.rays import Triangles, intersect

ROOT = Path(__file__).resolve().parents[1]


def test_warnings_are_errors_in_the_tests():
    """pyproject's filterwarnings turns every warning into an error first (exceptions after it are named)."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    filters = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]["filterwarnings"]
    assert filters[0] == "error" and all(f.startswith("ignore:") for f in filters[1:])
    with pytest.raises(RuntimeWarning):
        np.float64(1.0) / np.float64(0.0)  # NumPy's divide warning, raised as it would be in any test


def test_a_ray_in_a_triangles_plane_warns_nothing():
    """A ray parallel to the plane (det = 0) gives b1 = inf, b2 = -inf, whose sum is NaN: a miss, silently."""
    tri = Triangles.from_corners(np.array([[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]]))
    d = np.array([[1.0, -0.5, 0.0], [0.1, 0.2, 1.0]])                      # in the plane z = 1; through it
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t, b1, b2 = intersect(np.zeros(3), d, tri)
        t_pairs, _, _ = intersect(np.zeros(3), d, tri, faces=np.zeros(2, int))
    assert np.isinf(b1[0, 0]) and np.isinf(b2[0, 0]) and b1[0, 0] == -b2[0, 0]   # the case that warned
    assert t[0, 0] == np.inf and t[1, 0] == pytest.approx(1.0)              # a miss; a hit at depth 1
    np.testing.assert_array_equal(t_pairs, t[:, 0])


def test_synthetic_no_progress_is_silent(tmp_path, capfd):
    from fast.data.synthetic import main

    assert main([str(tmp_path / "a"), "--train", "1", "--test", "1", "--npoints", "64", "--no-progress"]) == 0
    assert capfd.readouterr().err == ""
    assert main([str(tmp_path / "b"), "--train", "1", "--test", "1", "--npoints", "64"]) == 0
    assert "synthetic pairs" in capfd.readouterr().err                       # the bar, without the flag


@pytest.mark.parametrize("progress", [False, True])
def test_train_passes_no_progress_to_the_built_in_data(tmp_path, monkeypatch, capfd, progress):
    """`fast.train --no-progress` (progress=False) reaches the generator of the built-in data set."""
    from fast.training.batches import data_root
    from fast.training.config import TrainConfig
    from fast.training.distributed import Dist

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    cfg = TrainConfig(synthetic_train=1, synthetic_test=1, synthetic_points=64, npoints=64, sa_npoints=(64, 32, 16, 8),
                      embedding_k=4)
    root = data_root(cfg, Dist(), progress=progress)
    assert sorted(p.name for p in (root / "train").iterdir()) == ["000000.npz"]
    assert ("synthetic pairs" in capfd.readouterr().err) == progress


def _ft3d_file(path: Path, n: int = 300, valid: bool = True, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    pc1 = rng.uniform(-5, 5, (n, 3)).astype(np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, points1=pc1, points2=pc1 + 0.1, color1=np.zeros_like(pc1), color2=np.zeros_like(pc1),
             flow=np.full_like(pc1, 0.1), valid_mask1=np.full(n, valid))
    return path


def test_a_file_with_no_valid_point_is_named(tmp_path):
    bad = _ft3d_file(tmp_path / "train" / "000001.npz", valid=False)
    _ft3d_file(tmp_path / "train" / "000000.npz")
    with pytest.raises(ValueError, match=r"000001\.npz: no usable point: valid_mask1 marks none of frame 1's 300"):
        load_pair(bad)
    with pytest.warns(UserWarning, match=r"(?s)left out 1 bad file.*000001\.npz: no usable point"):
        ds = FlyingThings3D(tmp_path, npoints=128, train=True, check_files=True)   # skipped, named
    assert [f.name for f in ds.files] == ["000000.npz"]
    ds = FlyingThings3D(tmp_path, npoints=128, train=True)
    with pytest.raises(ValueError, match=r"000001\.npz: no usable point"):
        ds.check()                                                             # refused, named


def test_training_on_files_with_no_usable_point_is_refused_by_name(tmp_path, capsys):
    from fast.train import main

    for split, count in (("train", 4), ("test", 2)):
        for i in range(count):
            _ft3d_file(tmp_path / "data" / split / f"{i:06d}.npz", n=300, valid=False, seed=i)
    with pytest.raises(SystemExit) as exc:
        main(["--data", str(tmp_path / "data"), "--npoints", "256", "--sa-npoints", "64", "32", "16", "8",
              "--embedding-k", "16", "--batch-size", "2", "--workers", "0", "--threads", "1",
              "--runs-dir", str(tmp_path / "runs"), "--no-progress", "--dry-run"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "000000.npz: no usable point" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) <= 2                                  # usage line + one message


def test_an_hplflownet_pair_with_no_usable_point_is_named(tmp_path):
    far = tmp_path / "val" / "0000000"
    far.mkdir(parents=True)
    pc = np.c_[np.zeros((50, 2)), np.full(50, -40.0)].astype(np.float32)      # z negated on loading: 40 m deep
    np.save(far / "pc1.npy", pc)
    np.save(far / "pc2.npy", pc)
    ds = HPLFlowNet(tmp_path, npoints=32, train=False)
    with pytest.raises(ValueError, match=r"0000000: no usable point: none of its 50 is finite and nearer than 35"):
        ds.check()
