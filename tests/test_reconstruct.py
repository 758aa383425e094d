"""`python -m fast.reconstruct`: outputs, the printed mesh error, and clear errors for bad requests."""
from __future__ import annotations

import csv
import json

import pytest
import torch

from fast import reconstruct
from fast.flownet3d import FlowNet3D, FlowNet3DConfig, save_weights
from fast.data.sequences import generate_sequence
from tests.conftest import shared_data_path

SMALL = ["--volume", "24", "--voxel", "0.016", "--downsample", "8", "--no-progress", "--baseline-iterations", "2"]


@pytest.fixture(scope="module")
def bar(tmp_path_factory):
    return generate_sequence(tmp_path_factory.mktemp("bar") / "bar", "bar", "twist", frames=3, seed=0)


def test_oracle_run_writes_mesh_csv_pictures_and_prints_the_error(bar, tmp_path, capsys):
    out = tmp_path / "oracle"
    # at 16 mm voxels and every 8th pixel the default step (0.1 on voxel distances) overshoots at the
    # band's edges and can raise Eq. 6 (docs/SPECIFICATION.md, section 10); a quarter of it descends
    assert reconstruct.main([str(bar), "--flow", "oracle", "--out", str(out), "--refine-step", "0.025", *SMALL]) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "mean error" in printed and " mm" in printed and "symmetric" in printed  # both directions named
    assert "outside the volume" not in captured.err
    for name in ("canonical.ply", "frames.csv", "render.png", "error.png", "summary.json"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert [int(r["frame"]) for r in rows] == [1, 2]
    assert all(float(r["energy_after"]) < float(r["energy_before"]) for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mesh_error_mm"]["mean"] < 16.0                    # within a voxel of the truth
    assert summary["command"].startswith("python -m fast.reconstruct")


def test_a_volume_that_crops_the_object_is_reported(bar, tmp_path, capsys):
    small = ["--volume", "10", "--voxel", "0.016", "--downsample", "8", "--no-progress", "--refine-iterations", "1",
             "--frames", "0:1"]
    assert reconstruct.main([str(bar), "--flow", "zero", "--out", str(tmp_path / "crop"), *small]) == 0
    err = capsys.readouterr().err
    assert "outside the volume" in err and "--volume" in err


def test_zero_flow_run_refines_without_moving_the_points(bar, tmp_path):
    out = tmp_path / "zero"
    assert reconstruct.main([str(bar), "--flow", "zero", "--out", str(out), *SMALL]) == 0
    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert [float(r["flow_mean"]) for r in rows] == [0.0, 0.0]
    assert all(float(r["energy_after"]) < float(r["energy_before"]) for r in rows)
    assert all(int(r["refine_iterations"]) == 30 for r in rows)       # Eq. 6-8, not the baseline's solver
    assert json.loads((out / "summary.json").read_text())["label"] == "zero flow + refinement"


def test_model_run_reads_a_training_checkpoint(bar, tmp_path):
    cfg = FlowNet3DConfig(features="xyz", sa_npoints=(256, 128, 32, 8))
    ckpt = tmp_path / "best.pt"
    torch.save({"model": FlowNet3D(cfg).state_dict(), "model_config": cfg.to_dict(),
                "config": {"npoints": 384}}, ckpt)
    out = tmp_path / "model"
    assert reconstruct.main([str(bar), "--flow", "model", "--checkpoint", str(ckpt), "--out", str(out),
                             "--frames", "0:1", *SMALL]) == 0
    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert len(rows) == 1 and float(rows[0]["flow_mean"]) > 0
    # without --npoints the network sees clouds as dense as in its training run (the checkpoint's npoints)
    assert json.loads((out / "summary.json").read_text())["config"]["npoints"] == 384


def test_flow_model_takes_the_shipped_flownet3dpp_and_refuses_an_rgb_model(bar, tmp_path, capsys):
    parser = reconstruct.build_parser()
    assert "flownet3dpp-xyz" in parser.format_help()
    rgb = tmp_path / "rgb.npz"
    save_weights(FlowNet3D(FlowNet3DConfig.small("rgb")), rgb)
    assert reconstruct.main([str(bar), "--flow", "model", "--checkpoint", str(rgb), "--out", str(tmp_path / "x"),
                             *SMALL]) == 2
    err = capsys.readouterr().err
    assert "rgb.npz" in err and "needs an 'xyz' model" in err and "flownet3dpp-xyz" in err


@pytest.mark.parametrize("argv, message", [
    (["--flow", "oracle", "--frames", "2:2"], "at least two frames"),
    (["--flow", "none", "--downsample", "0"], "--downsample"),
])
def test_bad_requests_are_reported(bar, tmp_path, capsys, argv, message):
    assert reconstruct.main([str(bar), "--out", str(tmp_path / "x"), *argv]) == 2
    assert message in capsys.readouterr().err


def test_oracle_on_data_without_flow_is_an_error(tmp_path, capsys):
    snoopy = shared_data_path("snoopy")
    assert reconstruct.main([str(snoopy), "--flow", "oracle", "--out", str(tmp_path), *SMALL]) == 2
    assert "no flow/ folder" in capsys.readouterr().err
