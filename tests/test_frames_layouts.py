"""Depth-frame folders of 7-Scenes (frame-NNNNNN.depth.png + poses) and TUM RGB-D (depth.txt), with --depth-scale."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from fast.data.frames import TUM_INTRINSICS, open_frames
from fast.reconstruct import main as reconstruct_main


def write_u16(path, values):
    Image.fromarray(np.asarray(values, dtype=np.uint16)).save(path)


def test_the_shared_7scenes_sample_opens_with_poses(shared_data):
    root = shared_data("7scenes")
    frames = open_frames(root)
    assert frames.layout == "7scenes" and frames.ids == [0, 1, 2] and (frames.width, frames.height) == (640, 480)
    np.testing.assert_allclose(frames.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    d = frames.depth(0)
    assert d.max() < 10 and (d > 0).mean() > 0.5                   # metres; 65535 (none) is 0
    pose = frames.pose(1)
    assert pose.shape == (4, 4) and np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-2)  # 7-Scenes: nearly rigid
    assert frames.color(0).shape == (480, 640, 3)


def test_7scenes_layout_and_its_no_measurement_value(tmp_path):
    d = np.full((8, 10), 1500, np.uint16)
    d[0, 0] = 65535
    for i in range(2):
        write_u16(tmp_path / f"frame-{i:06d}.depth.png", d)
        np.savetxt(tmp_path / f"frame-{i:06d}.pose.txt", np.eye(4))
    np.savetxt(tmp_path / "camera-intrinsics.txt", [[5, 0, 5], [0, 5, 4], [0, 0, 1]])
    frames = open_frames(tmp_path)
    assert frames.layout == "7scenes" and frames.has_poses and not frames.has_masks
    depth = frames.depth(1)
    assert depth[0, 0] == 0.0 and depth[1, 1] == 1.5
    (tmp_path / "frame-000001.pose.txt").unlink()
    with pytest.raises(ValueError, match="no pose file"):
        open_frames(tmp_path)


def test_tum_layout_depth_scale_and_intrinsics(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    (root / "depth").mkdir(parents=True)
    lines = ["# depth maps", "# timestamp filename"]
    for k, t in enumerate(("1305031102.160407", "1305031102.194330", "1305031102.226738")):
        write_u16(root / "depth" / f"{t}.png", np.full((6, 8), 5000 * (k + 1), np.uint16))
        lines.append(f"{t} depth/{t}.png")
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    frames = open_frames(root)
    assert frames.layout == "tum" and frames.ids == [0, 1, 2] and frames.depth_scale == 5000
    assert frames.depth(2)[0, 0] == 3.0                             # 15000 / 5000 per metre
    fx, fy, cx, cy = TUM_INTRINSICS["freiburg1"]
    np.testing.assert_allclose(frames.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    assert open_frames(root, depth_scale=1000.0).depth(0)[0, 0] == 5.0   # --depth-scale overrides
    other = tmp_path / "mine"
    root.rename(other)
    with pytest.warns(UserWarning, match="TUM's default"):
        open_frames(other)


def test_reconstruct_refuses_a_bad_depth_scale_and_names_the_layouts(tmp_path, capsys):
    assert reconstruct_main([str(tmp_path), "--flow", "none", "--out", str(tmp_path / "o"), "--depth-scale", "0"]) == 2
    assert "--depth-scale" in capsys.readouterr().err
    assert reconstruct_main([str(tmp_path), "--flow", "none", "--out", str(tmp_path / "o")]) == 2
    assert "7-Scenes" in capsys.readouterr().err
