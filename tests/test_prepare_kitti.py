"""KITTI Scene Flow 2015 -> FlowNet3D KITTI `.npz`: 16-bit PNGs, calibration, geometry, ground, depth cut."""
from __future__ import annotations

import numpy as np
import png
import pytest
from PIL import Image

from fast.data import KITTI
from fast.data import prepare_kitti as pk
from fast.data.io import read_png

# A small synthetic KITTI frame: 200 px focal length, 0.5 m baseline, 48 x 120 pixels.
F, CX, CY, BASE = 200.0, 60.0, 12.0, 0.5
H, W = 48, 120
MOTION = np.array([0.3, -0.0537, -0.8])   # every point's motion, KITTI axes (y down)


def write_png16(path, array):
    array = np.asarray(array, dtype=np.uint16)
    planes = 1 if array.ndim == 2 else array.shape[2]
    with open(path, "wb") as f:
        png.Writer(array.shape[1], array.shape[0], bitdepth=16, greyscale=planes == 1).write(
            f, array.reshape(array.shape[0], -1).tolist())


def write_calib(path, f=F, cx=CX, cy=CY, baseline=BASE, drop=None):
    p2 = [f, 0, cx, 0.06 * f, 0, f, cy, 0, 0, 0, 1, 0]
    p3 = [f, 0, cx, (0.06 - baseline) * f, 0, f, cy, 0, 0, 0, 1, 0]
    lines = ["calib_time: 09-Jan-2012 13:57:47", "P_rect_02: " + " ".join(map(str, p2)),
             "P_rect_03: " + " ".join(map(str, p3))]
    path.write_text("\n".join(line for line in lines if not (drop and line.startswith(drop))) + "\n")


def synthetic_frame():
    """Per-pixel KITTI-axes points: a wall (12-20 m, a far patch at 40 m) and the road 1.65 m down."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 12.0137 + 8.0 * u / W                                    # off-grid: no pixel sits on a threshold
    z[:8, :20] = 40.0                                             # beyond the 35 m cut
    ground = v > CY
    with np.errstate(divide="ignore"):
        z_road = F * 1.65 / (v - CY)
    road = ground & (z_road < z)
    z = np.where(road, z_road, z)
    p1 = np.stack([(u - CX) * z / F, (v - CY) * z / F, z], axis=-1)  # (H, W, 3), y down
    p2 = p1 + MOTION
    u2, v2 = CX + F * p2[..., 0] / p2[..., 2], CY + F * p2[..., 1] / p2[..., 2]
    disp1, disp2 = F * BASE / z, F * BASE / p2[..., 2]
    flow = np.stack([u2 - u, v2 - v], axis=-1)
    valid = np.ones((H, W), bool)
    valid[20, 30:40] = False                                      # no flow ground truth there
    disp1_png = np.round(disp1 * 256)
    disp1_png[30, 50:60] = 0                                        # no disparity there
    return {"p1": p1, "road": road, "far": z >= 35, "disp1": disp1_png, "disp2": np.round(disp2 * 256),
            "flow": np.dstack([np.round(flow * 64 + 2**15), valid.astype(np.float64)]), "valid": valid}


@pytest.fixture
def raw_dir(tmp_path):
    frame = synthetic_frame()
    for d in ("disp_occ_0", "disp_occ_1", "flow_occ", "calib_cam_to_cam"):
        (tmp_path / "raw" / d).mkdir(parents=True)
    write_png16(tmp_path / "raw/disp_occ_0/000004_10.png", frame["disp1"])
    write_png16(tmp_path / "raw/disp_occ_1/000004_10.png", frame["disp2"])
    write_png16(tmp_path / "raw/flow_occ/000004_10.png", frame["flow"])
    write_calib(tmp_path / "raw/calib_cam_to_cam/000004.txt")
    return tmp_path / "raw", frame


def expected_points(frame, extra_mask=True):
    keep = frame["valid"] & (frame["disp1"] > 0) & ~frame["far"] & extra_mask
    p = frame["p1"][keep] * [1, -1, 1]                            # y up
    return p, keep


def test_round_trip_recovers_points_and_motion(raw_dir, tmp_path):
    raw, frame = raw_dir
    [path] = pk.prepare(raw, tmp_path / "out", ground="none")
    assert path.name == "000004.npz"
    out = np.load(path)
    want, _ = expected_points(frame)
    assert out["pos1"].shape == want.shape
    np.testing.assert_allclose(out["pos1"], want, atol=0.03)      # disparity quantised to 1/256 px
    np.testing.assert_allclose(out["gt"], np.tile(MOTION * [1, -1, 1], (len(want), 1)), atol=0.03)
    np.testing.assert_array_equal(out["pos2"], out["pos1"] + out["gt"])
    assert (out["pos1"][:, 2] < 35).all() and (out["pos2"][:, 2] < 35).all()


@pytest.mark.parametrize("ground", ["height", "ransac"])
def test_ground_removal_takes_the_road_and_keeps_the_wall(raw_dir, ground):
    raw, frame = raw_dir
    d1, v1 = pk.read_disparity(raw / "disp_occ_0/000004_10.png")
    d2, v2 = pk.read_disparity(raw / "disp_occ_1/000004_10.png")
    fl, vf = pk.read_flow(raw / "flow_occ/000004_10.png")
    out = pk.scene_flow_from_kitti(d1, v1, d2, v2, fl, vf, pk.read_kitti_calibration(raw / "calib_cam_to_cam/000004.txt"),
                                   ground=ground)
    height = -frame["p1"][..., 1]                                 # y up; the road is at -1.65
    if ground == "height":   # FlowNet3D's rule: below -1.4 m in both frames; the motion lifts y by 0.054
        want, _ = expected_points(frame, ~frame["road"] & (height >= -1.4 + MOTION[1]))
        assert len(out["pos1"]) == len(want)
        np.testing.assert_allclose(out["pos1"], want, atol=0.03)
    else:  # the fitted road plane y = -1.65 and everything within 0.3 m above it go (a fit: 2 cm slack)
        must_keep, _ = expected_points(frame, ~frame["road"] & (height >= -1.35 + 0.02))
        may_keep, _ = expected_points(frame, ~frame["road"] & (height >= -1.35 - 0.02))
        assert len(must_keep) <= len(out["pos1"]) <= len(may_keep)
        assert out["pos1"][:, 1].min() >= -1.35 - 0.02
        np.testing.assert_allclose(out["pos1"][:len(must_keep) // 2], must_keep[:len(must_keep) // 2], atol=0.03)


def test_fit_ground_plane_finds_a_tilted_road():
    rng = np.random.default_rng(0)
    n_true = np.array([0.0, np.cos(0.1), np.sin(0.1)])            # pitched 5.7 degrees
    xz = rng.uniform(-10, 10, (400, 2)) + [0, 20]
    road = np.c_[xz[:, 0], np.zeros(400), xz[:, 1]]
    road[:, 1] = (-1.65 - road @ n_true) / n_true[1]              # on n . x = -1.65
    clutter = rng.uniform([-10, -1.6, 10], [10, -1.0, 30], (100, 3))  # low objects above it
    n, c = pk.fit_ground_plane(np.vstack([road, clutter]))
    np.testing.assert_allclose(n, n_true, atol=1e-6)
    assert c == pytest.approx(-1.65, abs=1e-6)
    with pytest.raises(ValueError, match="tilt"):
        pk.fit_ground_plane(np.c_[np.zeros(50), rng.normal(size=50), rng.normal(size=50)])  # a wall x = 0


@pytest.fixture(scope="module")
def kitti_sample(shared_data):
    return shared_data("kitti_sf2015")


def test_16bit_rgb_flow_png_keeps_all_bits(kitti_sample):
    path = kitti_sample / "flow_occ" / "000002_10.png"
    raw = read_png(path, bitdepth=16)
    assert raw.dtype == np.uint16 and raw.shape == (375, 1242, 3)
    assert raw[..., :2].max() > 255 and np.unique(raw[..., 0]).size > 256
    assert set(np.unique(raw[..., 2]).tolist()) == {0, 1}                        # the valid flag
    assert np.asarray(Image.open(path)).max() <= 255                              # what Pillow would give
    flow, valid = pk.read_flow(path)
    assert 0.2 < valid.mean() < 1 and np.abs(flow[valid]).max() < 512


def test_calibration_of_the_sample(kitti_sample):
    calib = pk.read_kitti_calibration(kitti_sample / "calib_cam" / "000002.txt")
    assert calib["f"] == pytest.approx(721.5377)
    assert (calib["cx"], calib["cy"]) == pytest.approx((609.5593, 172.854))
    assert calib["baseline"] == pytest.approx((44.85728 + 339.5242) / 721.5377)     # 0.533 m


def test_prepare_the_real_sample_and_load_it(kitti_sample, tmp_path):
    [path] = pk.prepare(kitti_sample, tmp_path)
    out = np.load(path)
    pos1, pos2, gt = out["pos1"], out["pos2"], out["gt"]
    assert pos1.shape == pos2.shape == gt.shape and pos1.shape[0] > 10_000
    assert np.isfinite(pos1).all() and np.isfinite(gt).all()
    assert (pos1[:, 2] < 35).all() and (pos2[:, 2] < 35).all() and (pos1[:, 2] > 0).all()
    assert not ((pos1[:, 1] < -1.4) & (pos2[:, 1] < -1.4)).any()                  # ground gone
    np.testing.assert_array_equal(pos2, pos1 + gt)
    assert 0.05 < np.median(np.linalg.norm(gt, axis=1)) < 3.0
    sample = KITTI(tmp_path, npoints=2048, cache_dir=tmp_path / "cache")[0]
    assert sample["pc1"].shape == (2048, 3) and sample["normals2"].shape == (2048, 3)


@pytest.mark.parametrize("case, pattern", [
    ("no_p3", r"missing \['P_rect_03'\]"), ("bad_numbers", "P_rect_02 must hold 12 numbers"),
    ("no_frames", "no disp_occ_0"), ("8bit_flow", "expected a 16-bit PNG"), ("grey_flow", "16-bit RGB"),
    ("shape", "disp2 has shape"), ("no_calib", "no calibration for frame 000004"), ("not_png", "not a readable PNG"),
])
def test_bad_raw_data_raise_value_error(raw_dir, case, pattern):
    raw, frame = raw_dir
    calib = raw / "calib_cam_to_cam/000004.txt"
    if case == "no_p3":
        write_calib(calib, drop="P_rect_03")
    elif case == "bad_numbers":
        calib.write_text("P_rect_02: 1 2 3\nP_rect_03: 1 2 3 4 5 6 7 8 9 10 11 12\n")
    elif case == "no_frames":
        (raw / "disp_occ_0/000004_10.png").unlink()
    elif case == "8bit_flow":
        Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(raw / "flow_occ/000004_10.png")
    elif case == "grey_flow":
        write_png16(raw / "flow_occ/000004_10.png", frame["disp1"])
    elif case == "shape":
        write_png16(raw / "disp_occ_1/000004_10.png", frame["disp2"][:-1])
    elif case == "no_calib":
        calib.unlink()
    elif case == "not_png":
        (raw / "disp_occ_1/000004_10.png").write_bytes(b"not a png at all")
    with pytest.raises(ValueError, match=pattern):
        pk.prepare(raw, raw.parent / "out")


def test_cli(raw_dir, tmp_path, capsys):
    raw, _ = raw_dir
    assert pk.main([str(raw), str(tmp_path / "o"), "--ground", "ransac", "--max-depth", "30"]) == 0
    assert "000004.npz" in capsys.readouterr().out
    assert (np.load(tmp_path / "o/000004.npz")["pos1"][:, 2] < 30).all()
    with pytest.raises(SystemExit):
        pk.main([str(raw), str(tmp_path / "o"), "--max-depth", "-1"])
    assert "max_depth" in capsys.readouterr().err


# --- HPLFlowNet's convention (docs/SPECIFICATION.md, "Deviations from the originals") ----------------

def _hpl_and_ours(raw, tmp_path):
    """The frame in HPLFlowNet's convention and in ours with nothing cut, so that rows correspond."""
    [folder] = pk.prepare(raw, tmp_path / "hpl", convention="hplflownet")
    [npz] = pk.prepare(raw, tmp_path / "ours", ground="none", max_depth=1e9)
    ours = np.load(npz)
    return np.load(folder / "pc1.npy"), np.load(folder / "pc2.npy"), ours["pos1"], ours["pos2"], folder


def test_hplflownet_convention_is_its_back_projection(raw_dir, tmp_path):
    """x and y negated (ours negates y only: mirrored in x), baseline 0.54 m with HPLFlowNet's 1e-5 in the
    disparity, and P_rect_02's offset 0.06 f (the reference camera's frame); every valid pixel, no cut."""
    raw, frame = raw_dir
    pc1, pc2, pos1, pos2, _ = _hpl_and_ours(raw, tmp_path)
    assert pc1.dtype == pc2.dtype == np.float32 and pc1.shape == pc2.shape == pos1.shape
    assert (pc1[:, 2] >= 35).any() and (pc1[:, 1] < -1.4).any()          # far patch and road kept
    for hpl, ours in ((pc1, pos1), (pc2, pos2)):
        d = F * BASE / ours[:, 2]                                         # the disparity behind each point
        k = (pk.HPL_BASELINE / BASE) * d / (d + 1e-5)
        want = np.stack([0.06 - k * ours[:, 0], k * ours[:, 1], k * ours[:, 2]], axis=1)
        np.testing.assert_allclose(hpl, want, rtol=2e-6, atol=2e-6)


def test_hplflownet_folder_reads_as_hplflownet_data(raw_dir, tmp_path):
    """fast.data's HPLFlowNet reader applies HPLFlowNet's loader: z < 35 and ground y < -1.4, both frames."""
    from fast.data.hplflownet import hpl_variant, load_hpl_pair
    raw, _ = raw_dir
    pc1, pc2, _, _, folder = _hpl_and_ours(raw, tmp_path)
    assert hpl_variant(folder.parent) == "kitti"
    a, b = load_hpl_pair(folder, "kitti")
    keep = (pc1[:, 2] < 35) & (pc2[:, 2] < 35) & ~((pc1[:, 1] < -1.4) & (pc2[:, 1] < -1.4))
    np.testing.assert_array_equal(a, pc1[keep].astype(np.float64))
    np.testing.assert_array_equal(b, pc2[keep].astype(np.float64))


def test_mapping_keeps_the_frames_it_lists(raw_dir, tmp_path):
    raw, _ = raw_dir
    listed = tmp_path / "train_mapping.txt"
    listed.write_text("2011_09_26 2011_09_26_drive_0005_sync 0000000109\n\n\n\n"
                      "2011_09_26 2011_09_26_drive_0009_sync 0000000386\n")      # line 4 = frame 000004
    assert [p.name for p in pk.prepare(raw, tmp_path / "a", mapping=listed)] == ["000004.npz"]
    listed.write_text("2011_09_26 2011_09_26_drive_0005_sync 0000000109\n\n\n\n\n")
    with pytest.raises(ValueError, match="lists none of the frames"):
        pk.prepare(raw, tmp_path / "b", mapping=listed, convention="hplflownet")
    with pytest.raises(ValueError, match="convention must be one of"):
        pk.prepare(raw, tmp_path / "c", convention="pointpwc")


def test_cli_hplflownet(raw_dir, tmp_path, capsys):
    raw, _ = raw_dir
    assert pk.main([str(raw), str(tmp_path / "o"), "--convention", "hplflownet"]) == 0
    assert "000004: " in capsys.readouterr().out
    assert (tmp_path / "o/000004/pc1.npy").is_file() and (tmp_path / "o/000004/pc2.npy").is_file()


def test_hplflownet_convention_on_the_real_sample(kitti_sample, tmp_path):
    """Frame 000002: HPLFlowNet's nominal baseline puts every point 0.54 / 0.5327 - 1 = 1.35 % deeper than
    the calibrated one, and its x runs against ours."""
    pc1, _, pos1, _, _ = _hpl_and_ours(kitti_sample, tmp_path)
    ratio = pc1[:, 2] / pos1[:, 2]
    assert np.median(ratio) == pytest.approx(0.54 / ((44.85728 + 339.5242) / 721.5377), rel=1e-4)
    assert np.corrcoef(pc1[:, 0], pos1[:, 0])[0, 1] < -0.99
