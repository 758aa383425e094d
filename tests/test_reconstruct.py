"""`python -m fast.reconstruct`: outputs, the printed mesh error, and clear errors for bad requests."""
from __future__ import annotations

import contextlib
import csv
import io
import json
import shutil

import numpy as np
import pytest
import torch
import trimesh

from fast import figures, reconstruct
from fast.checkpoint import save_weights
from fast.flownet3d import FlowNet3D, FlowNet3DConfig
from fast.data.sequences import generate_sequence

SMALL = ["--volume", "24", "--voxel", "0.016", "--downsample", "8", "--no-progress", "--baseline-iterations", "2"]


@pytest.fixture(scope="module")
def bar(tmp_path_factory):
    return generate_sequence(tmp_path_factory.mktemp("bar") / "bar", "bar", "twist", frames=3, seed=0)


@pytest.fixture(scope="module")
def oracle_run(bar, tmp_path_factory):
    """One `--flow oracle` run of the bar: (output folder, stdout, stderr)."""
    out = tmp_path_factory.mktemp("runs") / "oracle"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        # at 16 mm voxels and every 8th pixel the default step (0.1 on voxel distances) overshoots at the
        # band's edges and can raise Eq. 6 (docs/SPECIFICATION.md, section 10); a quarter of it descends
        assert reconstruct.main([str(bar), "--flow", "oracle", "--out", str(out), "--refine-step", "0.025",
                                 *SMALL]) == 0
    return out, stdout.getvalue(), stderr.getvalue()


def test_oracle_run_writes_mesh_csv_pictures_and_prints_the_error(oracle_run):
    out, printed, err = oracle_run
    assert "mean error" in printed and " mm" in printed and "symmetric" in printed  # both directions named
    assert "outside the volume" not in err
    for name in ("canonical.ply", "frames.csv", "render.png", "error.png", "summary.json"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader((out / "frames.csv").read_text().splitlines()))
    assert [int(r["frame"]) for r in rows] == [1, 2]
    assert all(float(r["energy_after"]) < float(r["energy_before"]) for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mesh_error_mm"]["mean"] < 16.0                    # within a voxel of the truth
    assert summary["command"].startswith("python -m fast.reconstruct")


def ply_header(path) -> list[str]:
    head = path.read_bytes().split(b"end_header", 1)[0].decode("ascii")
    return [line.strip() for line in head.splitlines()]


def test_canonical_ply_carries_the_error_colours_of_error_png(bar, oracle_run):
    out = oracle_run[0]
    header = ply_header(out / "canonical.ply")
    for channel in ("red", "green", "blue"):
        assert f"property uchar {channel}" in header, header
    mesh = trimesh.load(out / "canonical.ply", process=False)
    rgb = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(int)
    gt = trimesh.load(bar / "gt_mesh.ply", process=False)
    err_mm = trimesh.proximity.closest_point(gt, mesh.vertices)[1] * 1000
    assert err_mm.max() > 2 * err_mm.min()                            # errors that differ ...
    assert np.array_equal(rgb, figures.error_colours(err_mm)[:, :3].astype(int))   # ... are its colours
    near, far = err_mm < np.quantile(err_mm, 0.2), err_mm > np.quantile(err_mm, 0.8)
    assert np.abs(rgb[near].mean(axis=0) - rgb[far].mean(axis=0)).sum() > 60  # and the colours vary with them
    png = (out / "error.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_without_a_ground_truth_mesh_canonical_ply_has_no_colours(bar, tmp_path):
    data = tmp_path / "bar"
    shutil.copytree(bar, data)
    (data / "gt_mesh.ply").unlink()
    out = tmp_path / "out"
    assert reconstruct.main([str(data), "--flow", "zero", "--out", str(out), "--frames", "0:1", *SMALL]) == 0
    assert not any("red" in line for line in ply_header(out / "canonical.ply"))
    assert not (out / "error.png").exists()


def test_the_error_scale_tells_1_5_mm_from_3_mm():
    """Reversed viridis over 0-5 mm, red beyond: the five colours pinned to viridis's published table
    (#fde725 at its top, #44bf70 at 0.7, #2a788e at 0.4, #440154 at its bottom), opaque."""
    c = figures.error_colours(np.array([0.0, 1.5, 3.0, 5.0, 7.0])).astype(int)
    assert c.dtype == int and c.shape == (5, 4)
    assert np.abs(c[1, :3] - c[2, :3]).sum() > 100                   # green against teal on the 0-5 mm scale
    assert [tuple(x) for x in c] == [(253, 231, 37, 255),             # 0 mm: yellow, on the surface
                                     (68, 191, 112, 255),             # 1.5 mm: green
                                     (42, 120, 142, 255),             # 3 mm: teal
                                     (68, 1, 84, 255),                # 5 mm: purple, the top of the scale
                                     (214, 39, 40, 255)]              # beyond 5 mm: red, off the scale


def test_render_mesh_shades_and_interpolates_over_the_nearest_triangle():
    # a square 1 m in front of the camera facing it, and a second one behind it
    square = np.array([[-0.5, -0.5, 1.0], [0.5, -0.5, 1.0], [0.5, 0.5, 1.0], [-0.5, 0.5, 1.0]])
    verts = np.concatenate([square, square * [2, 2, 2]])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    K = np.array([[20.0, 0, 20], [0, 20.0, 20], [0, 0, 1]])
    r = figures.render_mesh(verts, faces, K, 40, 40, vertex_values=np.array([0, 1, 1, 0, 9, 9, 9, 9.0]),
                                light=(0, 0, -1))
    assert r["seen"][20, 20] and not r["seen"][0, 0] and r["shade"][0, 0] == 1.0
    assert r["shade"][20, 20] == pytest.approx(1.0)                   # facing the light
    assert r["value"][20, 20] == pytest.approx(0.5, abs=0.05)          # the front square, interpolated in x
    assert np.nanmax(r["value"]) <= 1.0 and np.isnan(r["value"][0, 0])


def test_a_volume_that_crops_the_object_is_reported(bar, tmp_path, capsys):
    small = ["--volume", "10", "--voxel", "0.016", "--downsample", "8", "--no-progress", "--refine-iterations", "1",
             "--frames", "0:1"]
    assert reconstruct.main([str(bar), "--flow", "zero", "--out", str(tmp_path / "crop"), *small]) == 0
    err = capsys.readouterr().err
    assert "outside the volume" in err and "--volume" in err


def test_zero_flow_run_refines_without_moving_the_points(bar, tmp_path):
    out = tmp_path / "zero"
    assert reconstruct.main([str(bar), "--flow", "zero", "--out", str(out), *SMALL]) == 0
    rows = list(csv.DictReader((out / "frames.csv").read_text().splitlines()))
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
    rows = list(csv.DictReader((out / "frames.csv").read_text().splitlines()))
    assert len(rows) == 1 and float(rows[0]["flow_mean"]) > 0
    # without --npoints the network sees clouds as dense as in its training run (the checkpoint's npoints)
    assert json.loads((out / "summary.json").read_text())["config"]["npoints"] == 384


def test_flow_model_takes_the_shipped_flownet3dpp_and_refuses_an_rgb_model(bar, tmp_path, capsys):
    parser = reconstruct.build_parser()
    assert "flownet3dpp-xyz" in parser.format_help()
    rgb = tmp_path / "rgb.npz"
    save_weights(FlowNet3D(FlowNet3DConfig.small("rgb")), rgb)
    with pytest.warns(UserWarning, match="does not say at what density"):   # saved without one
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


def test_oracle_on_data_without_flow_is_an_error(tmp_path, capsys, shared_data):
    snoopy = shared_data("snoopy")
    assert reconstruct.main([str(snoopy), "--flow", "oracle", "--out", str(tmp_path), *SMALL]) == 2
    assert "no flow/ folder" in capsys.readouterr().err
