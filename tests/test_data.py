"""Loaders of FlowNet3D's processed FT3D / KITTI `.npz`: sampling, centring, normals cache, bad files."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import fast
import fast.data.datasets
from conformance.bad_inputs import naming
from fast.data.datasets import KITTI, FlyingThings3D, cached_normals, full_cloud_normals, load_pair


def ft3d_arrays(rng, n1=600, n2=500):
    """A frame pair whose frame 2 lies on the plane z = 6 + 0.3 x (so its normals are known)."""
    xy1, xy2 = rng.uniform(-2, 2, (n1, 2)), rng.uniform(-2, 2, (n2, 2))
    p1 = np.c_[xy1, 6 + 0.3 * xy1[:, 0]]
    p2 = np.c_[xy2, 6 + 0.3 * xy2[:, 0]] + [0.1, 0.0, 0.03]
    return {"points1": p1, "points2": p2, "color1": rng.uniform(0, 1, (n1, 3)), "color2": rng.uniform(0, 1, (n2, 3)),
            "flow": rng.normal(0, 0.2, (n1, 3)), "valid_mask1": rng.uniform(size=n1) < 0.8}


def write(path, **arrays):
    np.savez_compressed(path, **arrays)
    return path


@pytest.fixture
def ft3d_dir(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "ft3d"
    folder.mkdir()
    for i in range(3):
        write(folder / f"{i:03d}.npz", **ft3d_arrays(rng))
    return folder


def rows_of(points, haystack):
    """Index in `haystack` (M, 3) of each row of `points` (N, 3), asserting every row is found."""
    d = np.linalg.norm(np.asarray(points, np.float64)[:, None, :] - haystack[None, :, :], axis=2)
    assert d.min(axis=1).max() < 1e-5
    return d.argmin(axis=1)


def test_sample_dict_shapes_dtypes_centring_and_row_consistency(ft3d_dir, tmp_path):
    ds = FlyingThings3D(ft3d_dir, npoints=128, cache_dir=tmp_path / "cache", split="all")
    s = ds[1]
    assert set(s) == {"pc1", "pc2", "feat1", "feat2", "flow", "mask", "normals2", "offset", "index"}
    for key in ("pc1", "pc2", "feat1", "feat2", "flow", "normals2"):
        assert s[key].shape == (128, 3) and s[key].dtype == torch.float32
    assert s["mask"].shape == (128,) and s["mask"].dtype == torch.bool and s["index"] == 1
    assert torch.allclose(s["pc1"].mean(0), torch.zeros(3), atol=1e-5)        # centred on frame 1's mean
    raw = np.load(ft3d_dir / "001.npz")
    i1 = rows_of((s["pc1"] + s["offset"]).numpy(), raw["points1"])  # rows from the file
    assert len(set(i1.tolist())) == 128                                          # without replacement
    np.testing.assert_allclose(s["flow"].numpy(), raw["flow"][i1], rtol=1e-6)    # flow and mask follow pc1
    np.testing.assert_array_equal(s["mask"].numpy(), raw["valid_mask1"][i1])
    np.testing.assert_allclose(s["feat1"].numpy(), raw["color1"][i1], rtol=1e-6)  # colours kept in [0, 1]
    i2 = rows_of((s["pc2"] + s["offset"]).numpy(), raw["points2"])
    np.testing.assert_allclose(s["feat2"].numpy(), raw["color2"][i2], rtol=1e-6)


def test_training_subsets_fresh_per_epoch_reproducible_and_independent_per_frame(ft3d_dir, tmp_path):
    ds = FlyingThings3D(ft3d_dir, npoints=100, cache_dir=tmp_path, split="all")
    raw = np.load(ft3d_dir / "000.npz")
    idx = lambda s: (rows_of((s["pc1"] + s["offset"]).numpy(), raw["points1"]),  # noqa: E731
                     rows_of((s["pc2"] + s["offset"]).numpy(), raw["points2"]))
    a1, a2 = idx(ds[0])
    b1, _ = idx(ds[0])
    np.testing.assert_array_equal(a1, b1)                          # same epoch: same subset
    assert not np.array_equal(np.sort(a1), np.sort(a2[:100]))       # frames drawn independently
    ds.set_epoch(1)
    c1, _ = idx(ds[0])
    assert not np.array_equal(a1, c1)                               # a new epoch: a new subset
    other = FlyingThings3D(ft3d_dir, npoints=100, cache_dir=tmp_path, split="all", seed=1)
    assert not np.array_equal(a1, idx(other[0])[0])
    test = FlyingThings3D(ft3d_dir, npoints=100, train=False, cache_dir=tmp_path, split="all")
    t1, t2 = idx(test[0])
    np.testing.assert_array_equal(t1, np.arange(100))               # FlowNet3D's fixed first points
    np.testing.assert_array_equal(t2, np.arange(100))


def test_color_scale_reproduces_flownet3d_division(ft3d_dir, tmp_path):
    a = FlyingThings3D(ft3d_dir, npoints=64, train=False, cache_dir=tmp_path, split="all")[0]
    b = FlyingThings3D(ft3d_dir, npoints=64, train=False, cache_dir=tmp_path, split="all", color_scale=1 / 255)[0]
    np.testing.assert_allclose(b["feat1"].numpy(), a["feat1"].numpy() / 255, rtol=1e-6)
    np.testing.assert_array_equal(b["pc1"].numpy(), a["pc1"].numpy())


def test_normals_are_the_full_cloud_normals_facing_the_camera_and_cached(ft3d_dir, tmp_path):
    cache = tmp_path / "cache"
    ds = FlyingThings3D(ft3d_dir, npoints=200, train=False, cache_dir=cache, split="all", normals_k=12)
    s = ds[2]
    true_n = np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0.0, -1.0])  # plane z = 6 + 0.3x, facing -z
    np.testing.assert_allclose(s["normals2"].numpy() @ true_n, 1.0, atol=1e-5)
    full = np.load(ft3d_dir / "002.npz")["points2"]
    want = fast.estimate_normals(torch.from_numpy(full), k=12).numpy()[:200]  # estimated on all 500 points
    np.testing.assert_allclose(s["normals2"].numpy(), want, atol=1e-6)
    entries = sorted(cache.glob("*-k12.npy"))
    assert len(entries) == 1
    # The entry is used: a planted (valid) entry comes back as is.
    planted = np.tile([0.0, 1.0, 0.0], (500, 1)).astype(np.float32)
    np.save(entries[0], planted)
    np.testing.assert_array_equal(ds[2]["normals2"].numpy(), planted[:200])
    # A damaged entry (wrong shape) is recomputed, not trusted.
    np.save(entries[0], planted[:10])
    np.testing.assert_allclose(ds[2]["normals2"].numpy(), want, atol=1e-6)
    # The key is the file content: a changed file gets its own entry.
    arrays = dict(np.load(ft3d_dir / "002.npz"))
    arrays["points2"] = arrays["points2"] * 1.01
    write(ft3d_dir / "002.npz", **arrays)
    ds[2]
    assert len(list(cache.glob("*-k12.npy"))) == 2


@settings(max_examples=6)
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(3, 20))
def test_full_cloud_normals_is_fast_estimate_normals(seed, k):
    """The k-d-tree precompute and fast.estimate_normals agree (a curved, noisy cloud)."""
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, 2 * np.pi, (300, 2))
    pts = np.c_[np.cos(ang[:, 0]) * 2, np.sin(ang[:, 0]) * 2, 5 + ang[:, 1]] + rng.normal(0, 0.01, (300, 3))
    want = fast.estimate_normals(torch.from_numpy(pts), k=k).numpy()
    np.testing.assert_allclose(full_cloud_normals(pts, k), want, atol=1e-5)


def test_cached_normals_writes_atomically(tmp_path):
    pts = np.random.default_rng(1).normal(size=(50, 3))
    n = cached_normals(pts, "abc", 8, tmp_path)
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-6)
    assert [p.name for p in tmp_path.iterdir()] == ["abc-k8.npy"]   # no temporary file left


def test_dataloader_batches(ft3d_dir, tmp_path):
    ds = FlyingThings3D(ft3d_dir, npoints=64, cache_dir=tmp_path, split="all")
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch["pc1"].shape == (2, 64, 3) and batch["mask"].shape == (2, 64)
    assert batch["index"].tolist() == [0, 1] and batch["offset"].shape == (2, 3)


def test_split_layouts(tmp_path):
    rng = np.random.default_rng(2)
    flat = tmp_path / "flownet3d"
    flat.mkdir()
    for name in ("TRAIN_A_0001_left_0006-0.npz", "TRAIN_A_0001_left_0007-0.npz", "TEST_A_0002_left_0006-0.npz"):
        write(flat / name, **ft3d_arrays(rng, 100, 100))
    assert len(FlyingThings3D(flat, npoints=50, cache_dir=tmp_path)) == 2
    assert len(FlyingThings3D(flat, npoints=50, train=False, cache_dir=tmp_path)) == 1
    assert len(FlyingThings3D(flat, npoints=50, split="all", cache_dir=tmp_path)) == 3
    files = sorted(flat.glob("*.npz"))[:1]
    assert FlyingThings3D(files, npoints=50, cache_dir=tmp_path).files == files
    with pytest.raises(ValueError, match=naming("root")):
        FlyingThings3D(tmp_path / "missing", npoints=50)
    with pytest.raises(ValueError, match=naming("split")):
        FlyingThings3D(flat, split="val")
    with pytest.raises(ValueError, match=naming("npoints")):
        FlyingThings3D(flat, npoints=0)


def kitti_arrays(rng, n1, n2):
    p1 = rng.uniform(-10, 10, (n1, 3)) + [0, 0, 15]
    gt = rng.normal(0, 0.3, (n1, 3))
    p2 = (p1 + gt)[rng.permutation(n1)][:n2] if n2 <= n1 else rng.uniform(-10, 10, (n2, 3)) + [0, 0, 15]
    return {"pos1": p1, "pos2": p2, "gt": gt}


def test_kitti_sample_zero_features_all_valid_fixed_subset(tmp_path):
    rng = np.random.default_rng(3)
    write(tmp_path / "000000.npz", **kitti_arrays(rng, 400, 350))
    ds = KITTI(tmp_path, npoints=256, cache_dir=tmp_path / "c")
    s = ds[0]
    assert s["pc1"].shape == (256, 3) and s["pc2"].shape == (256, 3)
    assert not s["feat1"].any() and not s["feat2"].any() and s["mask"].all()
    np.testing.assert_array_equal(ds[0]["pc1"].numpy(), s["pc1"].numpy())                       # evaluation: fixed subset
    raw = np.load(tmp_path / "000000.npz")
    i1 = rows_of((s["pc1"] + s["offset"]).numpy(), raw["pos1"])
    np.testing.assert_allclose(s["flow"].numpy(), raw["gt"][i1], atol=1e-5)
    assert len(set(i1.tolist())) == 256


def test_kitti_fewer_points_than_asked_for(tmp_path):
    rng = np.random.default_rng(4)
    path = write(tmp_path / "000007.npz", **kitti_arrays(rng, 300, 120))
    with pytest.raises(ValueError, match="000007.npz.*frame 2 has 120"):
        KITTI(tmp_path, npoints=200, cache_dir=tmp_path / "c")[0]
    s = KITTI(tmp_path, npoints=200, cache_dir=tmp_path / "c", pad_with_replacement=True)[0]
    i2 = rows_of((s["pc2"] + s["offset"]).numpy(), np.load(path)["pos2"])
    assert set(i2.tolist()) == set(range(120))                                  # every point, plus repeats


def test_load_pair_detects_the_format_and_drops_a_few_nan_rows_with_a_warning(tmp_path):
    rng = np.random.default_rng(5)
    arrays = ft3d_arrays(rng, 500, 400)
    arrays["flow"][[3, 17]] = np.nan
    arrays["points2"][5, 1] = np.inf
    path = write(tmp_path / "nan.npz", **arrays)
    with pytest.warns(UserWarning) as rec:
        d = load_pair(path)
    messages = sorted(str(w.message) for w in rec)
    assert messages == sorted([f"{path}: dropped 2 non-finite row(s) of frame 1 out of 500",
                               f"{path}: dropped 1 non-finite row(s) of frame 2 out of 400"])
    assert d["format"] == "ft3d" and d["pc1"].shape == (498, 3) and d["pc2"].shape == (399, 3)
    np.testing.assert_array_equal(d["pc1"], np.delete(arrays["points1"], [3, 17], axis=0))
    np.testing.assert_array_equal(d["mask"], np.delete(arrays["valid_mask1"], [3, 17]))
    assert load_pair(write(tmp_path / "k.npz", **kitti_arrays(rng, 50, 40)))["format"] == "kitti"


def corrupt(tmp_path, name, rng):
    """(path, message pattern) for each kind of broken file."""
    a = ft3d_arrays(rng, 300, 300)
    path = tmp_path / f"{name}.npz"
    if name == "missing_key":
        del a["valid_mask1"]
        return write(path, **a), r"missing \['valid_mask1'\]"
    if name == "wrong_shape":
        a["flow"] = a["flow"][:, :2]
        return write(path, **a), r"flow must have shape \(N, 3\)"
    if name == "row_mismatch":
        a["color1"] = a["color1"][:-1]
        return write(path, **a), "color1 has 299 rows"
    if name == "int_points":
        a["points1"] = a["points1"].astype(np.int64)
        return write(path, **a), "points1 must be floating point"
    if name == "float_mask":
        a["valid_mask1"] = a["valid_mask1"] * 0.5
        return write(path, **a), "valid_mask1 must be bool"
    if name == "many_nans":
        a["points1"][:100] = np.nan
        return write(path, **a), "100 of 300 rows of frame 1 are non-finite"
    if name == "truncated":
        write(path, **a)
        path.write_bytes(path.read_bytes()[:5000])
        return path, "not a readable .npz"
    if name == "garbage":
        path.write_bytes(rng.bytes(2000))
        return path, "not a readable .npz"
    if name == "npy":
        np.save(tmp_path / "x.npy", a["points1"])
        (tmp_path / "x.npy").rename(path)
        return path, "not an .npz"
    if name == "too_few":
        return write(path, **ft3d_arrays(rng, 300, 90)), "frame 2 has 90 valid points, fewer than npoints=100"
    raise AssertionError(name)


BROKEN = ["missing_key", "wrong_shape", "row_mismatch", "int_points", "float_mask", "many_nans", "truncated",
          "garbage", "npy", "too_few"]


@pytest.mark.parametrize("name", BROKEN)
def test_bad_files_raise_value_error_naming_the_file(tmp_path, name):
    path, pattern = corrupt(tmp_path, name, np.random.default_rng(6))
    with pytest.raises(ValueError, match=pattern) as err:
        load_pair(path, npoints=100)
    assert str(path) in str(err.value)
    with pytest.raises(ValueError, match=str(path.name)):
        FlyingThings3D([path], npoints=100, cache_dir=tmp_path / "c")[0]


def test_check_files_leaves_out_bad_files_with_one_warning(ft3d_dir, tmp_path):
    bad, _ = corrupt(ft3d_dir, "truncated", np.random.default_rng(7))
    with pytest.warns(UserWarning, match="left out 1 bad file") as rec:
        ds = FlyingThings3D(ft3d_dir, npoints=100, cache_dir=tmp_path, split="all", check_files=True)
    assert bad.name in str(rec[0].message) and len(ds) == 3 and bad not in ds.files
    with pytest.raises(ValueError, match="a kitti file in a FlyingThings3D"):
        write(tmp_path / "k.npz", **kitti_arrays(np.random.default_rng(0), 300, 300))
        FlyingThings3D([tmp_path / "k.npz"], npoints=100, cache_dir=tmp_path)[0]


def test_index_out_of_range(ft3d_dir, tmp_path):
    ds = FlyingThings3D(ft3d_dir, npoints=10, cache_dir=tmp_path, split="all")
    with pytest.raises(ValueError, match=naming("index")):
        ds[3]
    assert ds[-1]["index"] == 2


@settings(max_examples=10)
@given(seed=st.integers(0, 2**31 - 1), n_bad=st.integers(0, 5), n=st.integers(600, 900))
def test_nan_rows_are_exactly_the_dropped_ones(tmp_path_factory, seed, n_bad, n):
    """Property: with at most 1 % non-finite rows in frame 1, load_pair returns the other rows, in order."""
    rng = np.random.default_rng(seed)
    arrays = ft3d_arrays(rng, n, 300)
    bad = rng.choice(n, n_bad, replace=False)
    key = ["points1", "color1", "flow"][seed % 3]
    arrays[key][bad, seed % 3] = [np.nan, np.inf, -np.inf][seed % 3]
    path = write(tmp_path_factory.mktemp("nan") / "p.npz", **arrays)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d = load_pair(path)
    keep = np.setdiff1d(np.arange(n), bad)
    np.testing.assert_array_equal(d["pc1"], arrays["points1"][keep])
    np.testing.assert_array_equal(d["flow"], arrays["flow"][keep])
    assert np.isfinite(d["feat1"]).all()


def test_cli_checks_a_folder_and_fills_the_cache(ft3d_dir, tmp_path, capsys):
    cache = tmp_path / "cache"
    assert fast.data.datasets.main([str(ft3d_dir), "--cache-dir", str(cache), "--normals-k", "10"], progress=True) == 0
    out, err = capsys.readouterr()
    assert "3 good files (3 FlyingThings3D, 0 KITTI), 0 bad" in out
    assert "check files, cache normals" in err and "3/3" in err  # the progress bar, on stderr
    assert len(list(cache.glob("*-k10.npy"))) == 3
    bad, _ = corrupt(ft3d_dir, "missing_key", np.random.default_rng(8))
    assert fast.data.datasets.main([str(ft3d_dir), "--cache-dir", str(cache)]) == 1
    out = capsys.readouterr().out
    assert "1 bad" in out and f"bad: {bad}" in out
    with pytest.raises(SystemExit):
        fast.data.datasets.main([str(tmp_path / "empty_nothing_here")])
