"""Bad input to the reconstruction core: ValueError naming the argument, on both paths.

Invalid intrinsics, non-rigid poses, depth with NaN or negative values, volumes of the wrong shape
or dtype, mismatched shapes and voxel sizes, out-of-range integers.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import fast
import reference
from recon_scenes import camera, sphere_tsdf
from conformance.bad_inputs import naming

K = camera(8, 10)
DEPTH = np.full((8, 10), 0.5)
VOL = (np.ones((6, 6, 6)), np.zeros((6, 6, 6)))
PHI = sphere_tsdf((6, 6, 6), (2.5, 2.5, 2.5), 2.0)
FIELD = np.zeros((6, 6, 6, 3))
ORIGIN = np.zeros(3)


def _bad_K():
    yield "K", K * np.array([[-1, 1, 1], [1, 1, 1], [1, 1, 1]])        # negative fx
    wrong = K.copy()
    wrong[2, 2] = 2.0
    yield "K", wrong                                                   # not a pinhole last row
    yield "K", K[:2]                                                   # wrong shape
    nan = K.copy()
    nan[0, 2] = np.nan
    yield "K", nan


def _bad_pose():
    scaled = np.eye(4)
    scaled[:3, :3] *= 1.1
    yield "cam_to_world", scaled                                       # not rigid: a scale
    sheared = np.eye(4)
    sheared[0, 1] = 0.2
    yield "cam_to_world", sheared
    mirror = np.eye(4)
    mirror[0, 0] = -1
    yield "cam_to_world", mirror                                       # det -1
    projective = np.eye(4)
    projective[3, 0] = 0.1
    yield "cam_to_world", projective
    yield "cam_to_world", np.eye(3)


def _bad_depth():
    nan = DEPTH.copy()
    nan[1, 1] = np.nan
    yield "depth", nan
    neg = DEPTH.copy()
    neg[2, 3] = -0.1
    yield "depth", neg
    yield "depth", DEPTH[None]
    yield "depth", (DEPTH * 1000).astype(np.uint16)                   # millimetres as integers: use read_depth


CASES = (
    [("depth_to_points", dict(depth=DEPTH, K=K, cam_to_world=np.eye(4)), a, v) for a, v in _bad_K()]
    + [("depth_to_points", dict(depth=DEPTH, K=K, cam_to_world=np.eye(4)), a, v) for a, v in _bad_pose()]
    + [("depth_to_points", dict(depth=DEPTH, K=K, cam_to_world=np.eye(4)), a, v) for a, v in _bad_depth()]
    + [("integrate_tsdf", dict(tsdf=VOL[0], weight=VOL[1], depth=DEPTH, K=K, cam_to_world=np.eye(4),
                               origin=ORIGIN, voxel_size=0.01), a, v) for a, v in
       [*_bad_depth(), *_bad_pose(), ("tsdf", np.ones((6, 6))), ("tsdf", np.ones((6, 6, 6), dtype=np.int64)),
        ("tsdf", np.full((6, 6, 6), 2.0)), ("weight", np.zeros((6, 6, 5))), ("weight", -np.ones((6, 6, 6))),
        ("voxel_size", -0.01), ("voxel_size", 0.0), ("origin", np.zeros(2)), ("trunc_voxels", 0),
        ("max_weight", 0.5)]]
    + [("project_to_depth", dict(points_world=np.ones((4, 3)), K=K, cam_to_world=np.eye(4), height=8, width=10), a, v)
       for a, v in [("points_world", np.ones((4, 2))), ("points_world", np.full((4, 3), np.inf)), ("height", 0),
                    ("width", 2.5)]]
    + [("raycast", dict(tsdf=VOL[0], weight=VOL[1], K=K, cam_to_world=np.eye(4), height=8, width=10,
                        origin=ORIGIN, voxel_size=0.01), a, v) for a, v in
       [*_bad_K(), *_bad_pose(), ("voxel_size", -1.0), ("height", -3), ("weight", np.zeros((5, 6, 6)))]]
    + [("extract_mesh", dict(tsdf=VOL[0], weight=VOL[1], origin=ORIGIN, voxel_size=0.01), a, v) for a, v in
       [("tsdf", np.ones((1, 6, 6))), ("voxel_size", np.nan), ("weight", np.ones((6, 6, 7)))]]
    + [("trilinear_sample", dict(volume=PHI, coords_vox=np.ones((3, 3))), a, v) for a, v in
       [("volume", np.ones((6, 6))), ("coords_vox", np.ones((3, 2))), ("coords_vox", np.full((3, 3), np.nan)),
        ("volume", np.ones((6, 6, 6), dtype=np.int32))]]
    + [("sdf_gradient", dict(volume=PHI), "volume", np.ones((6, 6, 6, 2, 2)))]
    + [("refine_field", dict(phi_live=PHI, phi_global=PHI, v0=FIELD), a, v) for a, v in
       [("phi_global", PHI[:5]), ("v0", FIELD[..., :2]), ("v0", np.zeros((5, 6, 6, 3))), ("iterations", -1),
        ("step", 0.0), ("phi_live", PHI.astype(np.int64))]]
    + [("warp_volume", dict(phi=PHI, v=FIELD), "v", FIELD[:, :, :4])]
    + [("fuse", dict(phi_g=PHI, w_g=VOL[1], phi_l=PHI, w_l=VOL[1]), a, v) for a, v in
       [("w_l", -np.ones((6, 6, 6))), ("phi_l", PHI[:, :5]), ("w_g", np.zeros((6, 6, 6, 1)))]]
    + [(solver, dict(phi_live=PHI, phi_global=PHI), a, v) for solver in ("killing_fusion", "sobolev_fusion")
       for a, v in [("phi_global", PHI[:, :, :5]), ("v0", FIELD[:5]), ("step", -0.1), ("trunc_voxels", 0.0),
                    ("band_union_only", 1), ("band_union_only", "yes")]]
    + [("killing_energy_grad", dict(u=FIELD), "u", FIELD[..., 0])]
    + [("point_to_plane_icp", dict(src=np.ones((10, 3)), dst=np.ones((10, 3)), dst_normals=np.ones((10, 3))), a, v)
       for a, v in [("dst_normals", np.ones((9, 3))), ("src", np.zeros((0, 3))), ("dst", np.full((10, 3), np.nan)),
                    ("init", 2 * np.eye(4)), ("max_distance", -1.0), ("iterations", 0)]]
)


def _fast_arg(x):
    return torch.from_numpy(x) if isinstance(x, np.ndarray) and x.dtype.kind == "f" else x


@pytest.mark.parametrize("impl", ["reference", "fast"])
@pytest.mark.parametrize("name, good, arg, bad", CASES, ids=[f"{c[0]}-{c[2]}-{i}" for i, c in enumerate(CASES)])
def test_bad_input_names_the_argument(impl, name, good, arg, bad):
    kwargs = dict(good, **{arg: bad})
    if impl == "fast":
        if arg in ("depth", "tsdf", "weight", "volume", "phi_live", "phi_global", "src", "dst") and \
                isinstance(bad, np.ndarray) and bad.dtype.kind != "f":
            kwargs[arg] = torch.from_numpy(bad)                        # integer tensors must fail too
        kwargs = {k: _fast_arg(v) for k, v in kwargs.items()}
    fn = getattr(reference if impl == "reference" else fast, name)
    with pytest.raises(ValueError, match=naming(arg)):
        fn(**kwargs)


@pytest.mark.parametrize("impl", ["reference", "fast"])
def test_good_inputs_of_the_table_run(impl):
    """The table's `good` arguments are valid, so each case fails for its bad argument alone."""
    seen = set()
    for name, good, _, _ in CASES:
        if name in seen or name == "point_to_plane_icp":               # identical points: no planes to match
            continue
        seen.add(name)
        fn = getattr(reference if impl == "reference" else fast, name)
        fn(**({k: _fast_arg(v) for k, v in good.items()} if impl == "fast" else good))
