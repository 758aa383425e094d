"""Open3D as a port: kNN and radius search, FPS, normals, TSDF integration and meshing, depth
back-projection and z-buffer projection, point-to-plane ICP, point-to-mesh distances.

Translations (Open3D's Python API reference, https://www.open3d.org/docs/release/python_api/):
- `knn`: ``KDTreeFlann(points.T)`` (a ``(3, N)`` matrix) and ``search_knn_vector_3d(query, k)``
  per query, which returns ``(k, idx, distance2)``, the *squared* distances
  (open3d.geometry.KDTreeFlann): the adapter takes their square root. The order among equidistant
  points is Open3D's.
- `ball_query`: ``search_radius_vector_3d(center, radius)`` per center, "all points within the
  radius", in Open3D's order (its KDTreeFlann returns them nearest first). The adapter lays the list
  out as the protocol's ``(M, nsample)``: the first ``nsample``, padded with the first; an empty ball
  is filled with Open3D's nearest point (``search_knn_vector_3d(center, 1)``).
- `farthest_point_sample`: ``PointCloud.farthest_point_down_sample(num_samples, start_index=0)``
  (the protocol starts at index 0). Open3D returns the sampled points, not indices; it selects
  them with ``select_by_index``, which carries each point's normal along, so the adapter stores
  every point's index in its normal (exact: float64) and reads the indices back from the result.
- `estimate_normals`: ``PointCloud.estimate_normals(KDTreeSearchParamKNN(knn=k))`` then
  ``orient_normals_towards_camera_location(viewpoint)`` (the documented way to orient them).
- `integrate_tsdf`: ``pipelines.integration.UniformTSDFVolume`` (Curless and Levoy), cubic only:
  ``length = n * voxel_size``, ``resolution = n`` with ``n`` the volume's largest side. Open3D puts
  voxel (i, j, k)'s centre at ``origin + (i + 1/2, j + 1/2, k + 1/2) * voxel_length`` (its origin is
  the volume's corner), the protocol at ``origin + (i, j, k) * voxel_size`` (the first voxel's
  centre): the adapter passes ``origin - voxel_size / 2``. ``sdf_trunc = trunc_voxels * voxel_size``
  (metres; both store the TSDF divided by it). The input volume is injected with
  ``inject_volume_tsdf`` (``(tsdf, weight)`` per voxel, x-major as NumPy's C order), padded to the
  cube with unobserved voxels (TSDF 1, weight 0) that are cropped off again after
  ``extract_volume_tsdf``. The frame goes in as an ``RGBDImage`` (float32 depth in metres,
  ``depth_scale=1``, ``depth_trunc=inf``: the protocol truncates no depth) with a black colour
  image (``TSDFVolumeColorType.NoColor``); the pose as Open3D's ``extrinsic``, world-to-camera,
  i.e. ``inv(cam_to_world)``; ``K`` as ``PinholeCameraIntrinsic(width, height, fx, fy, cx, cy)``.
  Open3D has neither a weight cap nor a skew: ``max_weight < inf`` or ``K[0, 1] != 0`` raise
  `NotImplementedError`.
- `extract_mesh`: the same volume set-up (``inject_volume_tsdf``, corner origin
  ``origin - voxel_size / 2``, padding with unobserved voxels, which Open3D skips like the protocol),
  then ``extract_triangle_mesh()``; vertices and triangles as they come (world units).
- `depth_to_points`: ``PointCloud.create_from_depth_image(depth, intrinsic, extrinsic,
  depth_scale=1, depth_trunc=inf, stride=1, project_valid_depth_only=True)`` with the float32
  depth image; points in Open3D's order.
- `project_to_depth`: ``t.geometry.PointCloud.project_to_depth_image(width, height, intrinsics=K,
  extrinsics=inv(cam_to_world), depth_scale=1, depth_max=inf)``; the ``(H, W, 1)`` image is returned
  as ``(H, W)``. The points go in as float32: Open3D 0.20's projection reads float32 positions only
  (float64 raises "Requested values have type Float32 but Tensor has type Float64").
- `point_to_plane_icp`: ``pipelines.registration.registration_icp(source, target,
  max_correspondence_distance=max_distance, init, TransformationEstimationPointToPlane(),
  ICPConvergenceCriteria(relative_fitness=0, relative_rmse=0, max_iteration=iterations))`` with the
  target's normals set to ``dst_normals``. The protocol runs ``iterations`` Gauss-Newton steps; the
  relative criteria 0 keep Open3D from stopping earlier on its own rule (``tolerance`` has no
  Open3D counterpart and is not used). Returns ``result.transformation``.
- `mesh_error`: ``t.geometry.RaycastingScene.add_triangles`` and ``compute_distance`` (unsigned
  distance from each query point to the closest triangle, float32); the adapter reduces the
  distances with NumPy to the protocol's ``mean``, ``median``, ``rmse`` and ``symmetric_mean``.

Not exposed: `raycast`. The legacy ``UniformTSDFVolume`` casts no rays; the tensor API's
``t.geometry.VoxelBlockGrid.ray_cast`` works on its own hashed grid of voxel blocks and offers no
documented way to load a given dense volume, so an adapter would have to lay the volume out in blocks
itself, more than a translation of conventions.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

__version__ = f"open3d {o3d.__version__}"

_integration = o3d.pipelines.integration
_registration = o3d.pipelines.registration


def _cloud(points) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def _tree(points) -> o3d.geometry.KDTreeFlann:
    return o3d.geometry.KDTreeFlann(np.ascontiguousarray(np.asarray(points, dtype=np.float64).T))


def knn(points, queries, k):
    tree = _tree(points)
    q = np.asarray(queries, dtype=np.float64)
    dist, idx = np.empty((len(q), k)), np.empty((len(q), k), dtype=np.int64)
    for m, query in enumerate(q):
        _, i, d2 = tree.search_knn_vector_3d(query, int(k))
        idx[m], dist[m] = np.asarray(i), np.sqrt(np.asarray(d2))
    return dist, idx


def ball_query(points, centers, radius, nsample):
    tree = _tree(points)
    c = np.asarray(centers, dtype=np.float64)
    out = np.empty((len(c), nsample), dtype=np.int64)
    for m, center in enumerate(c):
        _, inside, _ = tree.search_radius_vector_3d(center, float(radius))
        inside = np.asarray(inside, dtype=np.int64)
        if inside.size == 0:
            _, nearest, _ = tree.search_knn_vector_3d(center, 1)
            out[m] = nearest[0]
        else:
            take = inside[:nsample]
            out[m, : take.size] = take
            out[m, take.size:] = take[0]
    return out


def farthest_point_sample(points, npoint):
    pcd = _cloud(points)
    tag = np.zeros((len(pcd.points), 3))
    tag[:, 0] = np.arange(len(tag))
    pcd.normals = o3d.utility.Vector3dVector(tag)
    sampled = pcd.farthest_point_down_sample(int(npoint), start_index=0)
    return np.asarray(sampled.normals)[:, 0].astype(np.int64)


def estimate_normals(points, k=16, viewpoint=(0.0, 0.0, 0.0)):
    pcd = _cloud(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=int(k)))
    pcd.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=np.float64))
    return np.asarray(pcd.normals)


def _intrinsic(K, height, width) -> o3d.camera.PinholeCameraIntrinsic:
    K = np.asarray(K, dtype=np.float64)
    if K[0, 1] != 0:
        raise NotImplementedError(f"Open3D's PinholeCameraIntrinsic has no skew; K[0, 1] = {K[0, 1]}")
    return o3d.camera.PinholeCameraIntrinsic(int(width), int(height), K[0, 0], K[1, 1], K[0, 2], K[1, 2])


def _volume(tsdf, weight, origin, voxel_size, trunc_voxels=4.0):
    """A UniformTSDFVolume holding (tsdf, weight), padded to a cube of unobserved voxels."""
    tsdf, weight = np.asarray(tsdf, dtype=np.float64), np.asarray(weight, dtype=np.float64)
    n = max(tsdf.shape)
    f, w = np.ones((n, n, n)), np.zeros((n, n, n))
    sx, sy, sz = tsdf.shape
    f[:sx, :sy, :sz], w[:sx, :sy, :sz] = tsdf, weight
    corner = np.asarray(origin, dtype=np.float64) - 0.5 * float(voxel_size)
    volume = _integration.UniformTSDFVolume(length=n * float(voxel_size), resolution=n,
                                            sdf_trunc=float(trunc_voxels) * float(voxel_size),
                                            color_type=_integration.TSDFVolumeColorType.NoColor,
                                            origin=corner.reshape(3, 1))
    volume.inject_volume_tsdf(o3d.utility.Vector2dVector(np.stack([f.ravel(), w.ravel()], axis=1)))
    return volume, n


def integrate_tsdf(tsdf, weight, depth, K, cam_to_world, origin, voxel_size, trunc_voxels=4, max_weight=np.inf):
    if max_weight != np.inf:
        raise NotImplementedError(f"Open3D's UniformTSDFVolume has no weight cap; max_weight = {max_weight}")
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    height, width = depth.shape
    intrinsic = _intrinsic(K, height, width)
    volume, n = _volume(tsdf, weight, origin, voxel_size, trunc_voxels)
    colour = o3d.geometry.Image(np.zeros((height, width, 3), dtype=np.uint8))
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(colour, o3d.geometry.Image(depth), depth_scale=1.0,
                                                              depth_trunc=np.inf, convert_rgb_to_intensity=False)
    volume.integrate(rgbd, intrinsic, np.linalg.inv(np.asarray(cam_to_world, dtype=np.float64)))
    fw = np.asarray(volume.extract_volume_tsdf()).reshape(n, n, n, 2)
    sx, sy, sz = np.shape(tsdf)
    return fw[:sx, :sy, :sz, 0].copy(), fw[:sx, :sy, :sz, 1].copy()


def extract_mesh(tsdf, weight, origin, voxel_size):
    volume, _ = _volume(tsdf, weight, origin, voxel_size)
    mesh = volume.extract_triangle_mesh()
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles).astype(np.int64)


def depth_to_points(depth, K, cam_to_world):
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    pcd = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(depth), _intrinsic(K, *depth.shape), np.linalg.inv(np.asarray(cam_to_world, np.float64)),
        depth_scale=1.0, depth_trunc=np.inf, stride=1, project_valid_depth_only=True)
    return np.asarray(pcd.points)


def project_to_depth(points_world, K, cam_to_world, height, width):
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points_world, dtype=np.float32)))
    image = pcd.project_to_depth_image(int(width), int(height), o3d.core.Tensor(np.asarray(K, np.float64)),
                                       o3d.core.Tensor(np.linalg.inv(np.asarray(cam_to_world, np.float64))),
                                       depth_scale=1.0, depth_max=np.inf)
    return image.as_tensor().numpy().reshape(int(height), int(width))


def point_to_plane_icp(src, dst, dst_normals, init=None, iterations=20, max_distance=0.05, tolerance=1e-10,
                       return_info=False):
    init = np.eye(4) if init is None else init
    if return_info:
        raise NotImplementedError("return_info has no Open3D counterpart in this adapter")
    source, target = _cloud(src), _cloud(dst)
    target.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(dst_normals, dtype=np.float64))
    result = _registration.registration_icp(
        source, target, float(max_distance), np.asarray(init, dtype=np.float64),
        _registration.TransformationEstimationPointToPlane(),
        _registration.ICPConvergenceCriteria(relative_fitness=0.0, relative_rmse=0.0, max_iteration=int(iterations)))
    return np.asarray(result.transformation)


def mesh_error(verts, faces, gt_verts, gt_faces):
    def distances(v, f, points):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float32)),
                            o3d.core.Tensor(np.ascontiguousarray(f, dtype=np.uint32)))
        return scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))).numpy()

    d_rec = distances(gt_verts, gt_faces, verts).astype(np.float64)
    d_gt = distances(verts, faces, gt_verts).astype(np.float64)
    return {"mean": float(np.mean(d_rec)), "median": float(np.median(d_rec)),
            "rmse": float(np.sqrt(np.mean(d_rec ** 2))), "symmetric_mean": float(0.5 * (np.mean(d_rec) + np.mean(d_gt)))}
