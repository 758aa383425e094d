"""The suite's diagnoses (`conformance.diagnose`): a failure that follows a known convention says which.

In-process and cheap: each test builds the output a port following one convention would give (from
the reference, or from the real library where the project's test dependencies have it) and checks
that the suite's failure message names that convention.
"""
from __future__ import annotations

import numpy as np
import pytest

import reference
from conformance import diagnose
from conformance.compare import compare
from conformance.store import load_all
from conformance.tolerances import tolerance

CASES = {(c.function, c.name): c for c in load_all()}


def _message(fn: str, name: str, got) -> str:
    case = CASES[(fn, name)]
    with pytest.raises(pytest.fail.Exception) as failure:
        compare(fn, name, got, case.output, case.kwargs, tolerance(fn))
    return str(failure.value.msg)


def _shifted(kwargs: dict) -> dict:
    return {**kwargs, "origin": np.asarray(kwargs["origin"]) + 0.5 * kwargs["voxel_size"]}


def test_integration_half_a_voxel_off_is_named():
    kw = CASES[("integrate_tsdf", "sphere_empty_volume")].kwargs
    msg = _message("integrate_tsdf", "sphere_empty_volume", reference.integrate_tsdf(**_shifted(kw)))
    assert "voxel centres half a voxel off (a voxel-corner origin" in msg, msg


def test_integration_along_the_ray_is_named():
    pytest.importorskip("open3d", exc_type=ImportError)   # the test-only library, absent or unusable; the port is ours
    from conformance.ports import open3d_port as o3d_port
    kw = CASES[("integrate_tsdf", "narrow_band")].kwargs
    msg = _message("integrate_tsdf", "narrow_band", o3d_port.integrate_tsdf(**kw))
    assert "it matches the TSDF measured along the ray" in msg and "(on every voxel)" in msg, msg


def test_mesh_half_a_voxel_off_and_reversed_winding_are_named():
    kw = CASES[("extract_mesh", "analytic_sphere")].kwargs
    verts, faces = reference.extract_mesh(**_shifted(kw))
    assert "vertices half a voxel off (a voxel-corner origin)" in _message("extract_mesh", "analytic_sphere",
                                                                            (verts, faces))
    verts, faces = reference.extract_mesh(**kw)
    assert "the faces are oriented the other way round" in _message("extract_mesh", "analytic_sphere",
                                                                     (verts, faces[:, ::-1]))


def test_mesh_of_the_cubes_below_the_observed_ones_is_named():
    from conformance.broken_ports import mesh_mask_lower_corner as broken
    kw = CASES[("extract_mesh", "sphere")].kwargs
    msg = _message("extract_mesh", "sphere", broken.extract_mesh(**kw))
    assert "the cubes one voxel below the observed ones" in msg, msg


def test_normals_about_the_point_are_named():
    kw = CASES[("estimate_normals", "curved_sheet")].kwargs
    got = diagnose._pca_normals(np.asarray(kw["points"]), kw["k"], np.asarray(kw["viewpoint"]), about_point=True)
    assert "PCA of each neighbourhood about the point itself" in _message("estimate_normals", "curved_sheet", got)


def test_fps_in_index_order_and_ties_are_named():
    want = CASES[("farthest_point_sample", "random")].output
    assert "the same points in another order" in _message("farthest_point_sample", "random", np.sort(want))
    got = CASES[("farthest_point_sample", "ties_square")].output.copy()
    got[[2, 3]] = got[[3, 2]]                                   # the two equally far points the other way round
    assert "a tie at step 2" in _message("farthest_point_sample", "ties_square", got)


def test_a_failure_without_a_known_convention_keeps_its_message():
    want = CASES[("knn", "random")].output
    msg = _message("knn", "random", (want[0] + 1.0, want[1]))
    assert msg.startswith("knn(random): got ") and ";" not in msg, msg
