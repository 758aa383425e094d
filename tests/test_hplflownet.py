"""HPLFlowNet's pc1.npy / pc2.npy folder layout: conventions, auto-detection by fast.evaluate and fast.train --data."""
from __future__ import annotations

import numpy as np
import pytest
import torch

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


def test_samples_match_flyingthings3d_samples(hpl):
    test = HPLFlowNet(hpl / "ft3d", npoints=256, train=False)
    train = HPLFlowNet(hpl / "ft3d", npoints=256, train=True)
    assert (len(train), len(test)) == (4, 2)
    s = test[0]
    assert set(s) == {"pc1", "pc2", "feat1", "feat2", "flow", "mask", "normals2", "offset", "index"}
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
