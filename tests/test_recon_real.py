"""Real data (../shared/data): 7-Scenes ICP against the ground-truth poses and Open3D, TSDF fusion against
Open3D's UniformTSDFVolume, and the depth-frame readers on every shared layout.

Open3D is a test-only cross-check (pytest.importorskip). Frames are subsampled (every 6th pixel for
ICP, a 64^3 volume of 3 cm voxels for fusion) to keep the file within a few seconds.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import fast
import reference
from conformance.bad_inputs import naming


pytestmark = pytest.mark.usefixtures("one_thread")


def seven_scenes(shared_data):
    root = shared_data("7scenes")
    K = fast.read_intrinsics(root / "camera-intrinsics.txt")
    depths = [fast.read_depth(root / f"frame-00000{i}.depth.png") for i in range(3)]
    poses = [fast.read_pose(root / f"frame-00000{i}.pose.txt") for i in range(3)]
    return K, depths, poses


def rotation_error_deg(R) -> float:
    """Angle of a rotation, stable near 0 (atan2 of sin and cos, not arccos of the trace)."""
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    c = 0.5 * (np.trace(R) - 1)
    return float(np.degrees(np.arctan2(s, c)))


def pose_error(T, gt) -> tuple[float, float]:
    E = np.linalg.inv(gt) @ T
    return rotation_error_deg(E[:3, :3]), float(np.linalg.norm(E[:3, 3]) * 1000)


def subsampled_cloud(depth, K, stride=6):
    sparse = np.zeros_like(depth)
    sparse[::stride, ::stride] = depth[::stride, ::stride]
    return reference.depth_to_points(sparse, K, np.eye(4))


def test_readers_on_the_shared_layouts(shared_data):
    K, depths, poses = seven_scenes(shared_data)
    assert np.allclose(K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    assert depths[0].shape == (480, 640) and 0.3 < np.median(depths[0][depths[0] > 0]) < 5.0   # metres
    snoopy = shared_data("snoopy")
    assert np.allclose(fast.read_intrinsics(snoopy / "snoopy_calib.txt"), [[517, 0, 320], [0, 517, 240], [0, 0, 1]])
    mask = fast.read_mask(snoopy / "snoopy_omask_000050.png")
    depth = fast.read_depth(snoopy / "snoopy_depth_000050.png")
    assert mask.dtype == bool and mask.shape == depth.shape and 0 < mask.mean() < 0.5
    deform = shared_data("deepdeform_seq017")
    assert np.allclose(fast.read_intrinsics(deform / "intrinsics.txt"),
                       [[575.548, 0, 323.172], [0, 577.46, 236.417], [0, 0, 1]])


def test_depth_png_round_trip(tmp_path):
    depth = np.round(np.random.default_rng(0).uniform(0, 4, size=(5, 7)), 3)
    depth[0, 0] = 0.0
    fast.write_depth(tmp_path / "d.png", depth)
    np.testing.assert_allclose(fast.read_depth(tmp_path / "d.png"), depth, atol=1e-12)
    with pytest.raises(ValueError, match=naming("depth")):
        fast.write_depth(tmp_path / "bad.png", -depth - 1)


@pytest.mark.parametrize("frame", [1, 2])
def test_icp_recovers_the_ground_truth_relative_pose_as_well_as_open3d(frame, record_property, shared_data):
    o3d = pytest.importorskip("open3d")
    K, depths, poses = seven_scenes(shared_data)
    dst = subsampled_cloud(depths[0], K)
    src = subsampled_cloud(depths[frame], K)
    normals = reference.estimate_normals(dst, k=16)
    gt = np.linalg.inv(poses[0]) @ poses[frame]                   # camera `frame` -> camera 0
    T_ref = reference.point_to_plane_icp(src, dst, normals, iterations=30, max_distance=0.05)
    T_fast = fast.point_to_plane_icp(torch.from_numpy(src), torch.from_numpy(dst), torch.from_numpy(normals),
                                     iterations=30, max_distance=0.05).numpy()
    pcd_src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    pcd_dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
    pcd_dst.normals = o3d.utility.Vector3dVector(normals)        # the same normals: ICP against ICP
    reg = o3d.pipelines.registration
    T_o3d = reg.registration_icp(pcd_src, pcd_dst, 0.05, np.eye(4), reg.TransformationEstimationPointToPlane(),
                                 reg.ICPConvergenceCriteria(1e-6, 1e-6, 30)).transformation
    errors = {name: pose_error(T, gt) for name, T in
              (("reference", T_ref), ("fast", T_fast), ("open3d", T_o3d), ("identity", np.eye(4)))}
    for name, (rot, trans) in errors.items():
        record_property(f"{name}_rotation_deg", rot)
        record_property(f"{name}_translation_mm", trans)
    print(f"7-Scenes frame {frame} -> 0: " + ", ".join(f"{k} {r:.4f} deg / {t:.3f} mm" for k, (r, t) in errors.items()))
    o3d_rot, o3d_trans = errors["open3d"]
    for name in ("reference", "fast"):
        rot, trans = errors[name]
        assert rot <= o3d_rot + 0.01 and trans <= o3d_trans + 0.1, (name, errors)
        assert rot < 0.1 and trans < 3.0
    assert errors["reference"][1] < errors["identity"][1]         # it moved towards the truth
    assert np.abs(T_fast - T_ref).max() < 1e-9


def test_tsdf_fusion_mesh_is_within_a_voxel_of_open3d(shared_data):
    o3d = pytest.importorskip("open3d")
    K, depths, poses = seven_scenes(shared_data)
    n, vs = 64, 0.03
    origin = poses[0][:3, :3] @ np.array([0.0, 0.0, 1.6]) + poses[0][:3, 3] - (n - 1) / 2 * vs
    F, W = reference.empty_volume((n, n, n))
    Ff, Wf = fast.empty_volume((n, n, n), dtype=torch.float32)
    volume = o3d.pipelines.integration.UniformTSDFVolume(
        length=n * vs, resolution=n, sdf_trunc=4 * vs, color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor,
        origin=origin - 0.5 * vs)                                 # Open3D puts voxel centres at origin + (i + 1/2) vs
    intrinsic = o3d.camera.PinholeCameraIntrinsic(640, 480, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    for depth, T in zip(depths, poses):
        F, W = reference.integrate_tsdf(F, W, depth, K, T, origin, vs)
        Ff, Wf = fast.integrate_tsdf(Ff, Wf, torch.from_numpy(depth), K, T, origin, vs)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.zeros((480, 640, 3), np.uint8)),
            o3d.geometry.Image(np.round(depth * 1000).astype(np.uint16)), depth_scale=1000.0, depth_trunc=10.0,
            convert_rgb_to_intensity=False)
        volume.integrate(rgbd, intrinsic, np.linalg.inv(T))      # Open3D's extrinsic is world-to-camera
    assert np.abs(Ff.double().numpy() - F).max() < 1e-4
    verts, faces = reference.extract_mesh(F, W, origin, vs)
    mesh = volume.extract_triangle_mesh()
    assert len(faces) > 1000
    err = reference.mesh_error(verts, faces, np.asarray(mesh.vertices), np.asarray(mesh.triangles))
    print("7-Scenes fusion vs Open3D, in voxels: " + ", ".join(f"{k} {v / vs:.3f}" for k, v in err.items()))
    assert err["median"] < 0.1 * vs and err["mean"] < 0.5 * vs and err["symmetric_mean"] < 0.5 * vs
