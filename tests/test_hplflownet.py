"""HPLFlowNet's pc1.npy / pc2.npy folder layout: conventions, auto-detection by fast.evaluate and fast.train --data."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from fast.data import FlyingThings3D
from fast.data.hplflownet import HPLFlowNet, hpl_variant, is_hpl_folder, load_hpl_pair
from fast.data.formats import detect_format
from fast.evaluate import main as evaluate_main
from fast.flownet3d import FlowNet3D, FlowNet3DConfig

N = 400


def write_hpl(folder, seed, n=N, ground=False):
    rng = np.random.default_rng(seed)
    pc1 = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-1.3, 3, n), rng.uniform(2, 30, n)]).astype(np.float32)
    if ground:                               # KITTI: a road 1.65 m below the camera, and far points
        pc1[:50, 1] = -1.65
        pc1[50:60, 2] = 40.0
    pc2 = pc1 + np.float32([0.3, 0.0, -0.2])
    folder.mkdir(parents=True)
    np.save(folder / "pc1.npy", pc1)
    np.save(folder / "pc2.npy", pc2)
    return pc1, pc2


@pytest.fixture(scope="module")
def hpl(tmp_path_factory):
    root = tmp_path_factory.mktemp("hpl")
    for split, count in (("train", 4), ("val", 2)):
        for i in range(count):
            write_hpl(root / "ft3d" / split / f"{i:07d}", seed=10 * (split == "val") + i)
    for i in range(2):
        write_hpl(root / "kitti" / f"{i:06d}", seed=100 + i, ground=True)
    return root


def test_conventions_of_the_two_variants(hpl):
    assert is_hpl_folder(hpl / "ft3d") and not is_hpl_folder(hpl / "missing")
    assert hpl_variant(hpl / "ft3d") == "ft3d" and hpl_variant(hpl / "kitti") == "kitti"
    raw1 = np.load(hpl / "ft3d" / "val" / "0000000" / "pc1.npy")
    pc1, pc2 = load_hpl_pair(hpl / "ft3d" / "val" / "0000000", "ft3d")
    np.testing.assert_allclose(pc1, raw1 * [-1, 1, -1], rtol=1e-6)      # x and z negated (the subset's frame)
    np.testing.assert_allclose(pc2 - pc1, np.tile([-0.3, 0.0, 0.2], (N, 1)), atol=1e-5)
    k1, k2 = load_hpl_pair(hpl / "kitti" / "000000", "kitti")
    assert k1.shape[0] == N - 60                                        # 50 ground + 10 beyond 35 m removed
    assert (k1[:, 1] > -1.4).all() and (k1[:, 2] < 35).all()


def test_samples_match_flyingthings3d_samples(hpl, tmp_path):
    """One pair written both ways, HPLFlowNet's folder and FlowNet3D's `.npz` (built here from the raw
    arrays with HPLFlowNet's convention, x and z negated): every HPLFlowNet sample point is a point of
    the FlyingThings3D sample with the same flow (a rotation: each point's own), the same frame-2 normal,
    zero features, the same centring, keys and dtypes."""
    rng = np.random.default_rng(7)
    raw1 = np.column_stack([rng.uniform(-5, 5, N), rng.uniform(-1.3, 3, N), rng.uniform(-30, -2, N)])
    c, s_ = np.cos(0.1), np.sin(0.1)
    raw2 = raw1 @ np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]]).T + rng.normal(scale=0.02, size=(N, 3))
    raw1, raw2 = raw1.astype(np.float32), raw2.astype(np.float32)
    (tmp_path / "hpl" / "val" / "0000000").mkdir(parents=True)
    np.save(tmp_path / "hpl" / "val" / "0000000" / "pc1.npy", raw1)
    np.save(tmp_path / "hpl" / "val" / "0000000" / "pc2.npy", raw2)
    p1, p2 = raw1.astype(np.float64) * [-1, 1, -1], raw2.astype(np.float64) * [-1, 1, -1]
    (tmp_path / "ft3d").mkdir()
    np.savez(tmp_path / "ft3d" / "TEST_0.npz", points1=p1, points2=p2, color1=np.zeros((N, 3)),
             color2=np.zeros((N, 3)), flow=p2 - p1, valid_mask1=np.ones(N, bool))
    hs = HPLFlowNet(tmp_path / "hpl", npoints=N, train=False, cache_dir=tmp_path / "cache")[0]
    fs = FlyingThings3D(tmp_path / "ft3d", npoints=N, train=False, cache_dir=tmp_path / "cache")[0]
    assert set(hs) == set(fs) == {"pc1", "pc2", "feat1", "feat2", "flow", "mask", "normals2", "offset", "index"}
    for key in set(hs) - {"index"}:
        assert (hs[key].dtype, hs[key].shape) == (fs[key].dtype, fs[key].shape), key
    assert hs["mask"].all() and not hs["feat1"].any() and not hs["feat2"].any()
    torch.testing.assert_close(hs["offset"], fs["offset"], rtol=0, atol=1e-5)
    j1 = cKDTree(fs["pc1"].numpy()).query(hs["pc1"].numpy())[1]         # each HPL point in the FT3D sample
    j2 = cKDTree(fs["pc2"].numpy()).query(hs["pc2"].numpy())[1]
    assert len(set(j1)) == len(set(j2)) == N                            # a permutation of all the points
    torch.testing.assert_close(hs["pc1"], fs["pc1"][j1], rtol=0, atol=1e-5)
    torch.testing.assert_close(hs["flow"], fs["flow"][j1], rtol=0, atol=1e-5)  # each point's own flow
    torch.testing.assert_close(hs["normals2"], fs["normals2"][j2], rtol=0, atol=1e-5)
    assert fs["flow"].std(dim=0).max() > 0.1                            # the flows differ point to point


def test_samples_draw_subsets(hpl):
    test = HPLFlowNet(hpl / "ft3d", npoints=256, train=False)
    train = HPLFlowNet(hpl / "ft3d", npoints=256, train=True)
    assert (len(train), len(test)) == (4, 2)
    s = test[0]
    assert s["pc1"].shape == s["pc2"].shape == s["flow"].shape == (256, 3) and s["mask"].all()
    torch.testing.assert_close(s["flow"], torch.tensor([-0.3, 0.0, 0.2]).expand(256, 3), atol=1e-5, rtol=0)
    assert torch.equal(test[0]["pc1"], s["pc1"])                        # evaluation: one fixed draw
    a = train[0]["pc1"]
    train.set_epoch(1)
    assert not torch.equal(train[0]["pc1"], a)                          # training: a new draw each epoch
    with pytest.warns(UserWarning, match="with replacement"):
        HPLFlowNet(hpl / "kitti", npoints=512)[0]


def test_evaluate_and_train_detect_the_layout(hpl, tmp_path, capsys):
    assert detect_format(hpl / "ft3d") == "hpl" and detect_format(hpl / "kitti") == "hpl"
    torch.manual_seed(0)
    model = FlowNet3D(FlowNet3DConfig(features="xyz", sa_npoints=(64, 32, 16, 8), embedding_k=16))
    ckpt = tmp_path / "m.pt"
    torch.save({"model": model.state_dict(), "model_config": model.config.to_dict(), "config": {"npoints": 128}}, ckpt)
    report = evaluate_main([str(ckpt), "--data", str(hpl / "ft3d"), "--protocol", "hpl"])
    assert report["results"]["zero flow [hpl]"]["samples"] == 2
    assert report["results"]["zero flow [hpl]"]["epe"] == pytest.approx(np.hypot(0.3, 0.2), rel=1e-4)
    from fast.train import main as train_main

    res = train_main(["--data", str(hpl / "ft3d"), "--npoints", "128", "--sa-npoints", "64", "32", "16", "8",
                      "--embedding-k", "16", "--input", "xyz", "--batch-size", "2", "--workers", "0",
                      "--threads", "1", "--runs-dir", str(tmp_path / "runs"), "--no-progress", "--dry-run"])
    assert res.run_dir.is_dir()
