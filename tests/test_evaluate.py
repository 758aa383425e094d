"""`python -m fast.evaluate`: strict checkpoints, FT3D and KITTI folders, both protocols, re-orderings, scale."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from conformance.bad_inputs import naming
from fast.checkpoint import load_state_strict
from fast.data.formats import detect_format
from fast.evaluate import main
from fast.flownet3d import FlowNet3D, FlowNet3DConfig
from fast.inference import predict_flow

N = 300          # points per frame in the files
NPOINTS = 256    # points the evaluation draws


def small_config(features: str) -> FlowNet3DConfig:
    return FlowNet3DConfig(features=features, sa_npoints=(64, 32, 16, 8), embedding_k=16)


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """A FlowNet3D-format FT3D test split and a KITTI folder, both with a known ground truth."""
    root = tmp_path_factory.mktemp("data")
    rng = np.random.default_rng(0)
    (root / "ft3d" / "test").mkdir(parents=True)
    (root / "kitti").mkdir()
    for i in range(3):
        p1 = rng.uniform([-4, -2, 3], [4, 2, 10], size=(N, 3))
        flow = np.tile(rng.uniform(-0.5, 0.5, size=3), (N, 1)) + rng.normal(0, 0.05, size=(N, 3))
        mask = rng.uniform(size=N) < 0.8
        np.savez(root / "ft3d" / "test" / f"{i:04d}.npz", points1=p1, points2=rng.permutation(p1 + flow),
                 color1=rng.uniform(size=(N, 3)), color2=rng.uniform(size=(N, 3)), flow=flow, valid_mask1=mask)
        np.savez(root / "kitti" / f"{i:06d}.npz", pos1=p1, pos2=rng.permutation(p1 + flow)[: N - 10], gt=flow)
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = FlowNet3D(small_config("rgb"))
    path = tmp_path_factory.mktemp("ckpt") / "model.pt"
    torch.save({"model": model.state_dict(), "model_config": model.config.to_dict(), "config": {"npoints": NPOINTS}},
               path)
    return path


def zero_flow_epe(folder, npoints=NPOINTS, masked=True):
    """The zero-flow EPE computed by hand: mean over files of the mean |gt| over the first npoints (masked)."""
    out = []
    for f in sorted(folder.glob("*.npz")):
        d = np.load(f)
        gt = d["flow"][:npoints] if "flow" in d else None
        m = d["valid_mask1"][:npoints] if masked else np.ones(npoints, bool)
        out.append(np.linalg.norm(gt, axis=1)[m].mean())
    return float(np.mean(out))


def test_ft3d_table_json_csv_both_protocols(folders, checkpoint, tmp_path, capsys):
    report = main([str(checkpoint), "--data", str(folders / "ft3d"), "--json", str(tmp_path / "r.json"),
                   "--csv", str(tmp_path / "r.csv"), "--batch-size", "2"])
    out = capsys.readouterr().out
    for label in ("FlowNet3D [flownet3d]", "zero flow [flownet3d]", "FlowNet3D [hpl]", "zero flow [hpl]"):
        assert label in out and label in report["results"]
    for head in ("EPE", "ACC05 %", "ACC10 %", "ADE deg", "outliers %"):
        assert head in out
    zero = report["results"]["zero flow [flownet3d]"]
    assert zero["epe"] == pytest.approx(zero_flow_epe(folders / "ft3d" / "test"), rel=1e-5)
    assert zero["acc05"] == 0 and zero["samples"] == 3
    model = report["results"]["FlowNet3D [flownet3d]"]
    assert all(0 <= model[k] <= 1 for k in ("acc05", "acc10", "outliers")) and 0 <= model["ade_deg"] <= 180
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved["results"]["zero flow [hpl]"]["epe"] == pytest.approx(zero["epe"])
    with open(tmp_path / "r.csv", newline="") as f:
        assert [r["row"] for r in csv.DictReader(f)] == list(report["results"])


def test_kitti_folder_all_points_valid(folders, checkpoint, capsys):
    assert detect_format(folders / "kitti") == "kitti" and detect_format(folders / "ft3d") == "ft3d"
    with pytest.warns(UserWarning, match="rgb model but .* has no colours"):  # KITTI has none
        report = main([str(checkpoint), "--data", str(folders / "kitti"), "--protocol", "hpl", "--scale", "1", "2",
                       "0.5"])
    assert set(report["results"]) == {"FlowNet3D [hpl]", "zero flow [hpl]"}
    # KITTI: every point counts; the subset is random, so compare with the full-cloud figure loosely
    assert report["results"]["zero flow [hpl]"]["epe"] == pytest.approx(
        zero_flow_epe_kitti(folders / "kitti"), rel=0.05)


def test_figures_and_saved_flow(folders, checkpoint, tmp_path):
    figures, flows = tmp_path / "figures", tmp_path / "flow"
    main([str(checkpoint), "--data", str(folders / "ft3d"), "--batch-size", "2", "--figures", str(figures),
          "--figures-pairs", "2", "--save-flow", str(flows)])
    pngs = sorted(p.name for p in figures.glob("*.png"))
    assert pngs == ["pair-00000.png", "pair-00001.png"]  # the first two pairs, across batches of 2
    assert sorted(p.name for p in figures.glob("*.html")) == ["pair-00000.html", "pair-00001.html"]  # and 3D views
    assert all((figures / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    saved = sorted(flows.iterdir())
    assert [p.name for p in saved] == ["pair-00000.npz", "pair-00001.npz", "pair-00002.npz"]  # every pair
    with np.load(saved[0]) as f:
        assert {"pc1", "pc2", "flow_pred", "flow_gt", "mask"} <= set(f.files)
        assert f["pc1"].shape == f["flow_pred"].shape == f["flow_gt"].shape == (NPOINTS, 3)
        assert np.isfinite(f["flow_pred"]).all() and f["mask"].dtype == bool
    # the same again: refused before any work unless --overwrite
    with pytest.raises(SystemExit):
        main([str(checkpoint), "--data", str(folders / "ft3d"), "--save-flow", str(flows)])
    main([str(checkpoint), "--data", str(folders / "ft3d"), "--save-flow", str(flows), "--overwrite"])
    assert len(list(flows.iterdir())) == 3


def zero_flow_epe_kitti(folder):
    return float(np.mean([np.linalg.norm(np.load(f)["gt"], axis=1).mean() for f in sorted(folder.glob("*.npz"))]))


def test_checkpoint_loading_is_strict(checkpoint, folders, tmp_path, capsys):
    ckpt = torch.load(checkpoint, weights_only=True)
    state = dict(ckpt["model"])
    state.pop("head.conv.bias")
    state["extra.weight"] = torch.zeros(1)
    bad = tmp_path / "bad.pt"
    torch.save({**ckpt, "model": state}, bad)
    with pytest.raises(SystemExit) as exc:
        main([str(bad), "--data", str(folders / "ft3d")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "head.conv.bias" in err and "extra.weight" in err
    model = FlowNet3D(small_config("rgb"))
    with pytest.raises(ValueError, match="shape mismatches .*head.conv.weight"):
        load_state_strict(model, {**ckpt["model"], "head.conv.weight": torch.zeros(3, 7)})
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit):
        main([str(tmp_path / "junk.pt"), "--data", str(folders / "ft3d")])
    assert "junk.pt" in capsys.readouterr().err


class Constant(torch.nn.Module):
    """Predicts the same vector for every point: tests the unscaling of the flow."""

    def forward(self, pc1, pc2, feat1=None, feat2=None):
        return torch.ones_like(pc1)


class Relative(torch.nn.Module):
    """Order-equivariant but position-dependent: frame-2 mean minus each frame-1 point."""

    def forward(self, pc1, pc2, feat1=None, feat2=None):
        return pc2.mean(dim=1, keepdim=True) - pc1


def test_scale_multiplies_inputs_and_divides_the_flow():
    pc1, pc2 = torch.randn(2, 50, 3, dtype=torch.float64), torch.randn(2, 60, 3, dtype=torch.float64)
    out = predict_flow(Constant(), pc1, pc2, scale=(2.0, 4.0, 0.5))
    assert torch.allclose(out, torch.tensor([0.5, 0.25, 2.0], dtype=torch.float64).expand(2, 50, 3))
    # a model that is equivariant to scaling gives the same flow at any scale
    assert torch.allclose(predict_flow(Relative(), pc1, pc2, scale=(3.0, 0.2, 7.0)), predict_flow(Relative(), pc1, pc2))
    with pytest.raises(ValueError, match=naming("scale")):
        predict_flow(Relative(), pc1, pc2, scale=(1.0, -1.0, 1.0))


def test_reorderings_average_predictions_in_the_input_order():
    torch.manual_seed(1)
    pc1, pc2 = torch.randn(2, NPOINTS, 3), torch.randn(2, NPOINTS, 3)
    # an order-equivariant model is unchanged by re-ordering: the permutations are undone exactly
    assert torch.allclose(predict_flow(Relative(), pc1, pc2, reorderings=4), Relative()(pc1, pc2), atol=1e-6)
    model = FlowNet3D(small_config("xyz")).eval()
    with torch.no_grad():
        got = predict_flow(model, pc1, pc2, reorderings=3, generator=torch.Generator().manual_seed(5), npoints=NPOINTS)
        g = torch.Generator().manual_seed(5)
        want = torch.zeros_like(pc1)
        for _ in range(3):  # the same permutations by hand, one sample at a time
            o1 = torch.argsort(torch.rand(2, NPOINTS, generator=g), dim=1)
            o2 = torch.argsort(torch.rand(2, NPOINTS, generator=g), dim=1)
            for b in range(2):
                want[b, o1[b]] += model(pc1[b, o1[b]], pc2[b, o2[b]])
        single = predict_flow(model, pc1, pc2, npoints=NPOINTS)
    assert torch.allclose(got, want / 3, atol=1e-5)
    assert not torch.allclose(got, single, atol=1e-4)  # FPS and ball query do depend on the order
    with pytest.raises(ValueError, match="reorderings"):
        predict_flow(model, pc1, pc2, reorderings=0)


def test_pairs_without_a_valid_point_are_left_out_with_a_warning():
    from fast.evaluation import evaluate_model

    model = FlowNet3D(small_config("xyz"))
    g = torch.Generator().manual_seed(0)
    batch = {"pc1": torch.randn(3, 128, 3, generator=g), "pc2": torch.randn(3, 128, 3, generator=g),
             "flow": torch.randn(3, 128, 3, generator=g), "mask": torch.ones(3, 128, dtype=torch.bool)}
    batch["mask"][1] = False
    with pytest.warns(UserWarning, match="left out 1 pair"):
        res = evaluate_model(model, [batch], protocols=("flownet3d",))
    want = torch.linalg.vector_norm(batch["flow"][[0, 2]], dim=-1).mean(dim=1).double().numpy()
    np.testing.assert_allclose(res["zero"]["flownet3d"]["epe"], want, rtol=1e-6)
    assert model.training  # evaluation restores the mode it found
