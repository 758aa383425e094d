"""Broken: TSDF integration also updates voxels far behind the surface (eta < -mu), with -1."""
import numpy as np

from reference import *  # noqa: F401,F403
import reference as _ref

__version__ = "broken: integrate_tsdf ignores the truncation band behind the surface"


def integrate_tsdf(tsdf, weight, depth, K, cam_to_world, origin, voxel_size, trunc_voxels=4, max_weight=np.inf):
    # a band of 1000 voxels: nothing is "too far behind"; the clamp at -1 then stands in for the skip
    F, W = _ref.integrate_tsdf(tsdf, weight, depth, K, cam_to_world, origin, voxel_size, 1000 * trunc_voxels, max_weight)
    F_ref, _ = _ref.integrate_tsdf(tsdf, weight, depth, K, cam_to_world, origin, voxel_size, trunc_voxels, max_weight)
    return np.where(W > np.asarray(weight), np.clip(F * 1000, -1, F_ref), F), W
