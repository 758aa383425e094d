"""The deforming-sequence generator (`fast.data.sequences`) and the depth-frame folder reader (`fast.data.frames`)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from conformance.bad_inputs import naming
from fast.data import frames as fr
from fast.data import sequences as sq
from fast.data.io import read_calibration, read_depth, write_depth


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    """One short sequence per (shape, motion) pair the benchmark uses, written once for the module."""
    root = tmp_path_factory.mktemp("seq")
    return {(s, m): sq.generate_sequence(root / f"{s}-{m}", s, m, frames=3, seed=1)
            for s, m in (("arm", "bend"), ("bar", "twist"), ("sheet", "wave"))}


def _points(frames: fr.DepthFrames, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Back-projected object pixels of frame `i` and their flow."""
    d = frames.masked_depth(i)
    rows, cols = np.nonzero(d > 0)
    z = d[rows, cols]
    K = frames.K
    pts = np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return pts, frames.flow(i)[rows, cols]


def _distance_to(mesh_path, points) -> np.ndarray:
    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    return trimesh.proximity.closest_point(mesh, points)[1]


@pytest.mark.parametrize("key", [("arm", "bend"), ("bar", "twist"), ("sheet", "wave")])
def test_flow_carries_every_live_point_onto_the_canonical_mesh(sequences, key):
    """Ground truth is exact: live point + flow lies on the canonical surface; the live point alone
    (frame 2, deformed) does not, and frame 0 lies on it to the millimetre rounding of the PNG."""
    frames = fr.open_frames(sequences[key])
    rng = np.random.default_rng(0)
    p0, _ = _points(frames, 0)
    sel = rng.choice(len(p0), 150, replace=False)
    assert _distance_to(frames.gt_mesh_file, p0[sel]).max() < 6e-4           # 0.5 mm rounding along z
    p2, f2 = _points(frames, 2)
    sel = rng.choice(len(p2), 150, replace=False)
    assert _distance_to(frames.gt_mesh_file, p2[sel] + f2[sel]).max() < 1e-5
    assert np.percentile(_distance_to(frames.gt_mesh_file, p2[sel]), 90) > 2e-3  # it really deforms


def test_generator_is_deterministic_from_the_seed(sequences):
    spec = sq.SequenceSpec.from_seed("arm", "bend", 3, 1)
    assert spec == sq.SequenceSpec.from_seed("arm", "bend", 3, 1)
    assert spec != sq.SequenceSpec.from_seed("arm", "bend", 3, 2)
    again = sq.render_frame(spec, sq.rest_shape("arm"), 2, np.random.default_rng(0))
    written = fr.open_frames(sequences[("arm", "bend")])
    np.testing.assert_array_equal(again["depth"], written.depth(2))
    np.testing.assert_array_equal(again["flow"], written.flow(2))
    assert json.loads((written.root / "sequence.json").read_text())["seed"] == 1


def test_sequence_folder_has_the_snoopy_camera_and_a_watertight_ground_truth(sequences):
    frames = fr.open_frames(sequences[("bar", "twist")])
    assert (frames.width, frames.height) == (640, 480)
    np.testing.assert_array_equal(frames.K, [[517, 0, 320], [0, 517, 240], [0, 0, 1]])
    assert frames.ids == [0, 1, 2] and frames.has_masks and frames.has_flow
    d, m = frames.depth(1), frames.mask(1)
    assert np.all(d[~m] == sq.WALL_DEPTH) and 0.7 < d[m].min() < d[m].max() < 1.0
    assert trimesh.load(frames.gt_mesh_file, force="mesh").is_watertight


@given(tilt=st.floats(-0.6, 0.6), z0=st.floats(0.4, 2.0), shift=st.floats(-0.1, 0.1))
def test_cast_mesh_matches_the_analytic_plane_depth(tilt, z0, shift):
    """Two triangles spanning a tilted plane z = z0 + tilt * x + shift * y: every pixel whose ray
    meets the square gets exactly the plane's depth along its ray."""
    corners = np.array([[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2], [-0.2, 0.2]])
    verts = np.column_stack([corners, z0 + tilt * corners[:, 0] + shift * corners[:, 1]])
    K = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]])
    hit = sq.cast_mesh(verts, np.array([[0, 1, 2], [0, 2, 3]]), K, 48, 64)
    v, u = np.nonzero(np.isfinite(hit["depth"]))
    assert len(u) > 0
    a, b = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    expected = z0 / (1 - tilt * a - shift * b)   # ray (a, b, 1) t meets z = z0 + tilt x + shift y
    np.testing.assert_allclose(hit["depth"][v, u], expected, rtol=1e-10)
    x, y = a * expected, b * expected
    assert np.all((np.abs(x) <= 0.2 + 1e-9) & (np.abs(y) <= 0.2 + 1e-9))


def test_bad_generator_arguments_name_the_argument(tmp_path):
    with pytest.raises(ValueError, match=naming("shape")):
        sq.generate_sequence(tmp_path, "teapot", "bend")
    with pytest.raises(ValueError, match=naming("motion")):
        sq.generate_sequence(tmp_path, "arm", "jump")
    with pytest.raises(ValueError, match=naming("frames")):
        sq.generate_sequence(tmp_path, "arm", "bend", frames=1)
    with pytest.raises(ValueError, match=naming("noise_std")):
        sq.generate_sequence(tmp_path, "arm", "bend", noise_std=-1.0)


# --- the reader ---------------------------------------------------------------------------------


def test_depth_png_round_trip_keeps_millimetres(tmp_path):
    d = np.random.default_rng(0).integers(0, 65535, (5, 7)) / 1000.0
    write_depth(tmp_path / "d.png", d)
    np.testing.assert_array_equal(read_depth(tmp_path / "d.png"), d)
    with pytest.raises(ValueError, match=naming("depth")):
        write_depth(tmp_path / "e.png", np.full((2, 2), np.nan))


def test_reads_the_killingfusion_snoopy_layout(shared_data):
    frames = fr.open_frames(shared_data("snoopy"))
    assert frames.layout == "killingfusion" and frames.ids == [50, 51] and frames.has_masks
    np.testing.assert_array_equal(frames.K, [[517, 0, 320], [0, 517, 240], [0, 0, 1]])
    d, m = frames.depth(50), frames.mask(50)
    assert d.shape == (480, 640) and m.sum() > 10_000
    assert 0.6 < np.median(d[m]) < 0.9                                 # Snoopy sits about 0.74 m away
    assert np.all(frames.masked_depth(50)[~m] == 0)


def test_reads_the_deepdeform_layout_with_a_4x4_matrix(shared_data):
    frames = fr.open_frames(shared_data("deepdeform_seq017"), frames="300:600")
    assert frames.layout == "folder" and frames.ids == [300, 600] and not frames.has_masks
    np.testing.assert_allclose(frames.K[[0, 1, 0, 1], [0, 1, 2, 2]], [575.548, 577.46, 323.172, 236.417])
    assert frames.color(300).shape == (480, 640, 3)
    assert fr.open_frames(shared_data("deepdeform_seq017"), frames="301:").ids == [600]


def test_infinitam_calibration_gives_the_depth_camera_size_and_k(tmp_path):
    calib = tmp_path / "calib.txt"   # colour camera 1280x960, depth camera 640x480 (InfiniTAM's order)
    calib.write_text("1280 960\n1000 1000\n639.5 479.5\n\n640 480\n517 517\n320 240\n\n1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    K, size = read_calibration(calib)
    assert size == (640, 480)
    np.testing.assert_array_equal(K, [[517, 0, 320], [0, 517, 240], [0, 0, 1]])
    calib.write_text("640 480\n517 517\n320 240\n")   # one block: that camera
    assert read_calibration(calib)[1] == (640, 480)
    calib.write_text("517 0 320\n0 517 240\n0 0 1\n")   # a matrix states no size
    assert read_calibration(calib)[1] is None
    calib.write_text("fx fy\n")
    with pytest.raises(ValueError, match="calib.txt: not a 3x3"):
        read_calibration(calib)


def test_a_killingfusion_folder_with_two_sequences_is_an_error(tmp_path):
    for name in ("duck", "snoopy"):
        write_depth(tmp_path / f"{name}_depth_000001.png", np.ones((4, 4)))
    with pytest.raises(ValueError, match=r"several KillingFusion sequences \(duck, snoopy\)"):
        fr.open_frames(tmp_path)


def test_frame_ranges_are_inclusive_ids():
    assert fr.parse_frame_range("50:51") == (50, 51, 1)
    assert fr.parse_frame_range(":9:2") == (None, 9, 2)
    for bad in ("5", "a:b", "9:3", "1:5:0"):
        with pytest.raises(ValueError, match=naming("frames")):
            fr.parse_frame_range(bad)


def test_reader_errors_name_the_missing_or_inconsistent_file(tmp_path, sequences):
    src = sequences[("arm", "bend")]
    with pytest.raises(ValueError, match="does not exist"):
        fr.open_frames(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="is no depth-frame folder: it has no depth/ folder"):
        fr.open_frames(tmp_path)
    data = tmp_path / "copy"
    shutil.copytree(src, data)
    (data / "mask" / "000001.png").unlink()
    with pytest.raises(ValueError, match=r"mask files but frames \[1\]"):
        fr.open_frames(data)
    assert fr.open_frames(data, frames="2:2").ids == [2]               # the frames asked for are complete
    with pytest.raises(ValueError, match="no depth frame has an id"):
        fr.open_frames(data, frames="7:9")
    (data / "calib.txt").write_text("320 240\n517 517\n160 120\n")
    with pytest.raises(ValueError, match="640x480 but calib.txt says 320x240"):
        fr.open_frames(data, frames="2:2")
    (data / "calib.txt").unlink()
    with pytest.raises(ValueError, match="no intrinsics file"):
        fr.open_frames(data, frames="2:2")
    (data / "intrinsics.txt").write_text("517 0 320\n0 517 240\n0 0 1\n")
    frames = fr.open_frames(data, frames="2:2")
    Image.fromarray(np.zeros((480, 640), np.uint8)).save(data / "depth" / "000002.png")
    with pytest.raises(ValueError, match="16-bit"):
        frames.depth(2)
    np.savez(data / "flow" / "000002.npz", flow=np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="flow file .* has shape"):
        frames.flow(2)
    (data / "intrinsics.txt").write_text("1 2\n3 4 5\n")
    with pytest.raises(ValueError, match="intrinsics.txt"):
        fr.open_frames(data, frames="2:2")
