"""`python -m fast.data.prepare_ft3d`: FlyingThings3D's PFM files to FlowNet3D's `.npz`, on files the test writes."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from PIL import Image

from fast.data import FlyingThings3D
from fast.data.prepare_ft3d import FOCAL, gen_datapoint, main, pair_files, read_pfm, write_pfm

W, H = 128, 72                      # 9216 pixels: enough for FlowNet3D's 8192 points
Z, U, V = 10.0, 5.0, -3.0           # a wall 10 m away; optical flow 5 px right, 3 px up (v < 0 is up)


def write_pair(raw, split="TRAIN", abc="A", scene="0000", cam="left", v=6, occluder=False):
    """A fronto-parallel wall translating in the image plane; colours: the image's bottom rows red."""
    files = pair_files(raw, split, abc, scene, cam, v)
    for p in files.values():
        p.parent.mkdir(parents=True, exist_ok=True)
    disp = np.full((H, W), FOCAL / Z, np.float32)
    disp2 = disp.copy()
    if occluder:                    # frame 2: something 2 m in front of the wall over the left half
        disp2[:, : W // 2] = FOCAL / (Z - 2.0)
    write_pfm(files["disparity1"], disp)
    write_pfm(files["disparity2"], disp2)
    write_pfm(files["disparity_change"], np.zeros((H, W), np.float32))
    flow = np.zeros((H, W, 3), np.float32)
    flow[..., 0], flow[..., 1] = U, V
    write_pfm(files["optical_flow"], flow)
    rgb = np.full((H, W, 3), 40, np.uint8)
    rgb[-10:] = (255, 0, 0)         # the bottom 10 rows of the picture
    for key in ("rgb1", "rgb2"):
        Image.fromarray(rgb).save(files[key])
    return files


def _pfm_bytes(rows: np.ndarray, byte_order: str) -> bytes:
    """A PFM file made here, by the format's definition, not by `write_pfm`: ``Pf`` (grey) or ``PF`` (RGB),
    ``width height``, the scale (negative: little-endian), then the rows as given, the file's first row
    being the image's bottom one, each pixel's channels together, one float32 per value."""
    h, w = rows.shape[:2]
    header = (b"PF" if rows.ndim == 3 else b"Pf") + f"\n{w} {h}\n{-1.0 if byte_order == '<' else 1.0}\n".encode()
    return header + struct.pack(f"{byte_order}{rows.size}f", *rows.ravel().tolist())


@pytest.mark.parametrize("byte_order", ["<", ">"], ids=["little-endian", "big-endian"])
def test_pfm_reads_files_written_by_the_format_definition(tmp_path, byte_order):
    """Rows come back in the file's order (bottom row first: row 0 is the first row stored), width and
    height not swapped, both byte orders, grey and RGB; `write_pfm` writes exactly the bytes of the
    definition (little-endian)."""
    grey = np.arange(12, dtype=np.float32).reshape(3, 4) * 1.5 - 4     # 3 rows of 4, all values distinct
    rgb = np.random.default_rng(0).normal(size=(2, 5, 3)).astype(np.float32)
    for name, rows in (("grey", grey), ("rgb", rgb)):
        (tmp_path / f"{name}.pfm").write_bytes(_pfm_bytes(rows, byte_order))
        got = read_pfm(tmp_path / f"{name}.pfm")
        assert got.dtype == np.float32 and got.shape == rows.shape
        np.testing.assert_array_equal(got, rows)
        np.testing.assert_array_equal(got[0], rows[0])                  # the first row stored: the bottom row
        write_pfm(tmp_path / "w.pfm", rows)
        assert (tmp_path / "w.pfm").read_bytes() == _pfm_bytes(rows, "<")


def test_pfm_round_trip_keeps_the_stored_row_order(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_pfm(tmp_path / "a.pfm", a)
    np.testing.assert_array_equal(read_pfm(tmp_path / "a.pfm"), a)
    b = np.random.default_rng(0).normal(size=(5, 2, 3)).astype(np.float32)
    write_pfm(tmp_path / "b.pfm", b)
    np.testing.assert_array_equal(read_pfm(tmp_path / "b.pfm"), b)
    (tmp_path / "bad.pfm").write_bytes(b"P6\n1 1\n255\n\x00\x00\x00")
    with pytest.raises(ValueError, match="bad.pfm"):
        read_pfm(tmp_path / "bad.pfm")


def test_flownet3d_procedure_on_a_translating_wall(tmp_path):
    files = write_pair(tmp_path)
    d = gen_datapoint(*(read_pfm(files[k]) for k in ("disparity1", "disparity2", "disparity_change", "optical_flow")),
                      *(np.asarray(Image.open(files[k])) for k in ("rgb1", "rgb2")))
    assert d["points1"].shape == d["points2"].shape == (8192, 3) and d["points1"].dtype == np.float64
    np.testing.assert_allclose(d["points1"][:, 2], Z)
    # flow = the pixel motion back-projected at depth Z: x right, y up (optical flow's v < 0 is up)
    np.testing.assert_allclose(d["flow"], np.tile([U * Z / FOCAL, -V * Z / FOCAL, 0.0], (8192, 1)), atol=1e-12)
    # y up: the image's bottom rows (red) are the lowest points
    red = d["color1"][:, 0] > 0.99
    assert red.any() and d["points1"][red, 1].max() < d["points1"][~red, 1].min()
    np.testing.assert_allclose(d["color1"][~red], 40 / 255)
    # valid: the moved pixel inside the image (5 px right, 3 px up leaves a border out); one landing
    # on the last row or column is not: FlowNet3D's interpolation weights vanish there (clamped
    # corners), its frame-2 depth reads 0, in front of the point (FlowNet3D's quirk, kept)
    x_px = np.rint(d["points1"][:, 0] * FOCAL / Z + W / 2)
    y_px = np.rint(d["points1"][:, 1] * FOCAL / Z + H / 2)
    inside = (x_px + U < W - 1) & (y_px - V < H - 1)
    np.testing.assert_array_equal(d["valid_mask1"], inside)
    # repeatable: FlowNet3D seeds NumPy with 0 for every pair
    d2 = gen_datapoint(*(read_pfm(files[k]) for k in ("disparity1", "disparity2", "disparity_change", "optical_flow")),
                       *(np.asarray(Image.open(files[k])) for k in ("rgb1", "rgb2")))
    np.testing.assert_array_equal(d["points1"], d2["points1"])


def test_occluded_points_are_not_valid(tmp_path):
    files = write_pair(tmp_path, occluder=True)
    d = gen_datapoint(*(read_pfm(files[k]) for k in ("disparity1", "disparity2", "disparity_change", "optical_flow")),
                      *(np.asarray(Image.open(files[k])) for k in ("rgb1", "rgb2")))
    x_px = d["points1"][:, 0] * FOCAL / Z + W / 2 + U          # where each point lands in frame 2
    assert not d["valid_mask1"][x_px < W // 2 - 1].any()       # behind the occluder
    assert d["valid_mask1"][(x_px > W // 2 + 1) & (x_px < W - 1)].mean() > 0.9


def test_command_line_writes_flownet3d_files_that_the_loader_reads(tmp_path, capsys):
    raw = tmp_path / "raw"
    write_pair(raw, "TRAIN", v=6)
    write_pair(raw, "TEST", scene="0001", cam="right", v=6)
    out = tmp_path / "out"
    assert main([str(raw), str(out), "--float32"]) == 0
    text = capsys.readouterr().out
    assert "wrote 2 pairs" in text and "skipped TRAIN_A_0000_left_0007-0.npz: missing" in text
    assert sorted(p.name for p in out.iterdir()) == ["TEST_A_0001_right_0006-0.npz", "TRAIN_A_0000_left_0006-0.npz"]
    with np.load(out / "TRAIN_A_0000_left_0006-0.npz") as z:
        assert set(z.files) == {"points1", "points2", "color1", "color2", "flow", "valid_mask1"}
        assert z["points1"].dtype == np.float32 and z["valid_mask1"].dtype == bool
    train = FlyingThings3D(out, npoints=256, train=True)
    assert len(train) == 1 and train[0]["pc1"].shape == (256, 3)
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path / "nowhere"), str(tmp_path / "o2")])
    assert exc.value.code == 2 and "disparity/" in capsys.readouterr().err
