"""Training augmentation (`FlyingThings3D._augment`) and the generator's driving-camera motion."""
from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from fast.data import synthetic
from fast.data.datasets import FlyingThings3D


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("aug") / "data"
    return synthetic.generate(out, n_train=3, n_test=1, seed=0, npoints=600, crop=0.5)


def _pair(root, **aug):
    return FlyingThings3D(root, npoints=200, train=True, seed=3, **aug)


def test_no_augmentation_is_the_identity(root):
    a, b = _pair(root)[1], _pair(root, augment_rotation=0.0, augment_scale=0.0, augment_shift2=0.0)[1]
    for key in ("pc1", "pc2", "flow", "normals2", "mask"):
        assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize("aug", [dict(augment_rotation=30.0), dict(augment_scale=0.5), dict(augment_shift2=0.4),
                                 dict(augment_rotation=10.0, augment_scale=0.05, augment_shift2=0.3)])
def test_augmentation_is_one_rigid_similarity_and_a_frame2_shift(root, aug):
    plain, out = _pair(root)[2], _pair(root, **aug)[2]
    p1, p2, f, n2 = (plain[k].double().numpy() for k in ("pc1", "pc2", "flow", "normals2"))
    q1, q2, g, m2 = (out[k].double().numpy() for k in ("pc1", "pc2", "flow", "normals2"))
    assert torch.equal(plain["mask"], out["mask"])
    # frame 1 = k R p1 (a similarity about frame 1's centroid, the origin after centring)
    a, *_ = np.linalg.lstsq(p1, q1, rcond=None)            # q1 = p1 @ a, a = k R^T
    k = np.cbrt(np.linalg.det(a))
    rot = (a / k).T
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(rot[1], [0, 1, 0], atol=1e-5)           # about the vertical axis only
    angle = np.degrees(np.arctan2(rot[0, 2], rot[0, 0]))
    assert abs(angle) <= aug.get("augment_rotation", 0.0) + 1e-3
    s = aug.get("augment_scale", 0.0)
    assert 1 / (1 + s) - 1e-5 <= k <= 1 + s + 1e-5
    # frame 2 and the flow: the same similarity plus one shift d, the same for both
    d2 = q2 - p2 @ a
    dflow = g - f @ a
    np.testing.assert_allclose(d2, d2.mean(0, keepdims=True).repeat(len(d2), 0), atol=1e-4)
    np.testing.assert_allclose(dflow, d2[: len(dflow)].mean(0, keepdims=True).repeat(len(dflow), 0), atol=1e-4)
    assert np.all(np.abs(d2.mean(0)) <= aug.get("augment_shift2", 0.0) + 1e-4)
    np.testing.assert_allclose(m2, n2 @ rot.T, atol=1e-5)              # normals rotate, stay unit


def test_augmentation_changes_with_the_epoch_not_the_points(root):
    ds = _pair(root, augment_rotation=45.0)
    a = ds[0]
    ds.set_epoch(1)
    b = ds[0]
    assert not torch.allclose(a["pc1"], b["pc1"])
    plain = _pair(root)
    plain.set_epoch(1)
    assert torch.equal(plain[0]["mask"], b["mask"])


@pytest.mark.parametrize("name", ["augment_rotation", "augment_scale", "augment_shift2"])
def test_bad_augmentation_names_the_argument(root, name):
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        _pair(root, **{name: -1.0})
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        FlyingThings3D(root, npoints=200, train=False, **{name: 1.0})


def test_ego_motion_moves_the_camera_forward_and_keeps_half_the_objects():
    static, moving, forward = 0, 0, []
    for i in range(8):
        scene = synthetic.random_scene(np.random.default_rng(i), motion="ego")
        rot, t = scene.camera2
        forward.append(t[2])
        assert abs(t[0]) <= 0.1 and abs(t[1]) <= 0.1
        assert np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1))) <= 3.1
        for mesh in scene.meshes:
            (r1, t1), (r2, t2) = mesh.poses
            same = np.array_equal(r1, r2) and np.array_equal(t1, t2)
            static += same
            moving += not same
    assert all(0.1 <= z <= 1.5 for z in forward)
    assert 0.3 < static / (static + moving) < 0.7


def test_ego_pairs_static_flow_is_the_camera_motion():
    rng = np.random.default_rng(5)
    scene = synthetic.random_scene(rng, motion="ego")
    pair = synthetic.make_pair(rng, 400, scene=scene)
    rot, t = scene.camera2
    expected = (pair["points1"] - t) @ rot - pair["points1"]           # a static point seen from camera 2
    err = np.linalg.norm(pair["flow"] - expected, axis=1)
    assert np.mean(err < 1e-6) > 0.3                                   # background and static objects
    assert np.mean(err > 1e-3) > 0.01                                  # and the moving objects are not


def test_default_motion_is_unchanged_and_bad_motion_named():
    a = synthetic.make_pair(np.random.default_rng(3), 300)
    b = synthetic.make_pair(np.random.default_rng(3), 300, motion="objects")
    assert all(np.array_equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match=re.escape("motion")):
        synthetic.random_scene(np.random.default_rng(0), motion="drive")


def test_mixed_motion_draws_both_kinds():
    """An "ego" scene keeps some objects exactly where they were; an "objects" scene moves every one."""
    def has_static(scene):
        return any(np.array_equal(m.poses[0][1], m.poses[1][1]) for m in scene.meshes)

    kinds = [has_static(synthetic.random_scene(np.random.default_rng(i), motion="mixed")) for i in range(10)]
    assert 0 < sum(kinds) < len(kinds)
    assert not any(has_static(synthetic.random_scene(np.random.default_rng(i))) for i in range(4))
