"""The procedural FT3D-format generator: format, determinism, exact geometry, flow and occlusion mask."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings, strategies as st

from conformance.bad_inputs import naming
from fast.data import synthetic
from fast.data import FlyingThings3D, load_pair

NPTS = 1024  # small frames keep the suite fast; the geometry does not depend on the count


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn")
    synthetic.generate(out, n_train=3, n_test=1, seed=5, npoints=NPTS)
    return out


def test_layout_keys_shapes_and_ranges(small_set):
    assert sorted(p.name for p in (small_set / "train").iterdir()) == ["000000.npz", "000001.npz", "000002.npz"]
    assert [p.name for p in (small_set / "test").iterdir()] == ["000000.npz"]
    with np.load(small_set / "train" / "000001.npz") as npz:
        assert sorted(npz.files) == sorted(["points1", "points2", "color1", "color2", "flow", "valid_mask1"])
        for key in ("points1", "points2", "color1", "color2", "flow"):
            assert npz[key].shape == (NPTS, 3) and npz[key].dtype == np.float32
            assert np.isfinite(npz[key]).all()
        assert npz["valid_mask1"].shape == (NPTS,) and npz["valid_mask1"].dtype == bool
        for key in ("points1", "points2"):
            z = npz[key][:, 2]
            assert (z > 0).all() and (z < synthetic.MAX_DEPTH).all()
        for key in ("color1", "color2"):
            assert npz[key].min() >= 0 and npz[key].max() <= 1
        flow = np.linalg.norm(npz["flow"], axis=1)
        assert 0.05 < np.median(flow) < 1.5                # FlyingThings3D's range
        assert 0.3 < npz["valid_mask1"].mean() < 1.0       # some occlusion, mostly visible
    assert load_pair(small_set / "train" / "000000.npz", npoints=NPTS)["format"] == "ft3d"
    assert len(FlyingThings3D(small_set, npoints=256, train=True)) == 3
    assert len(FlyingThings3D(small_set, npoints=256, train=False)) == 1


def test_same_seed_gives_byte_identical_files_and_pairs_do_not_depend_on_the_count(small_set, tmp_path):
    synthetic.generate(tmp_path / "a", n_train=2, n_test=0, seed=5, npoints=NPTS)
    for name in ("000000.npz", "000001.npz"):
        assert (tmp_path / "a" / "train" / name).read_bytes() == (small_set / "train" / name).read_bytes()
    synthetic.generate(tmp_path / "b", n_train=1, n_test=0, seed=6, npoints=NPTS)
    with np.load(tmp_path / "b" / "train" / "000000.npz") as a, np.load(small_set / "train" / "000000.npz") as b:
        assert not np.array_equal(a["points1"], b["points1"])


def _distance_to_frame2_surfaces(scene: synthetic.Scene, points_cam2: np.ndarray) -> np.ndarray:
    """Distance of points (camera-2 coordinates) to the nearest frame-2 surface, by trimesh's proximity query."""
    rot, tc = scene.camera2
    world = points_cam2 @ rot.T + tc
    dist = np.min([np.abs(world @ p.normal - p.offset) for p in scene.planes], axis=0)
    for mesh in scene.meshes:
        r, tr = mesh.poses[1]
        _, d, _ = trimesh.proximity.closest_point(trimesh.Trimesh(mesh.vertices @ r.T + tr, mesh.faces,
                                                                  process=False), world)
        dist = np.minimum(dist, d)
    return dist


def test_flow_moves_visible_frame1_points_onto_the_frame2_surfaces():
    """Checked against trimesh's point-to-mesh distance, not against the generator's own ray caster;
    and frame 2 (sampled independently) lies on those surfaces too."""
    rng = np.random.default_rng(11)
    scene = synthetic.random_scene(rng)
    pair = synthetic.make_pair(rng, 300, scene=scene)
    p1, flow, mask = pair["points1"], pair["flow"], pair["valid_mask1"]
    assert _distance_to_frame2_surfaces(scene, (p1 + flow)[mask]).max() < 1e-6
    assert _distance_to_frame2_surfaces(scene, pair["points2"]).max() < 1e-6
    assert np.median(_distance_to_frame2_surfaces(scene, p1[mask])) > 1e-3   # without the flow: off the surface


def _first_hit(scene: synthetic.Scene, frame: int, dirs: np.ndarray) -> np.ndarray:
    """The smallest t > 0 at which camera `frame`'s ray centre + t dirs (`dirs` in that camera's
    coordinates) meets a surface of the scene at that frame, inf where none: the planes' closed form and
    trimesh's own (independent) ray/mesh intersector, not the generator's caster. (M,)"""
    rot, origin = (np.eye(3), np.zeros(3)) if frame == 1 else scene.camera2
    d = dirs @ rot.T                                                  # world directions
    first = np.full(len(d), np.inf)
    for plane in scene.planes:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (plane.offset - origin @ plane.normal) / (d @ plane.normal)
        first = np.where((t > 0) & (t < first), t, first)
    for mesh in scene.meshes:
        r, tr = mesh.poses[frame - 1]
        world = trimesh.Trimesh(mesh.vertices @ r.T + tr, mesh.faces, process=False)
        locs, ray, _ = world.ray.intersects_location(np.tile(origin, (len(d), 1)), d, multiple_hits=True)
        t = np.einsum("ij,ij->i", np.reshape(locs, (-1, 3)) - origin, d[ray]) / np.einsum("ij,ij->i", d[ray], d[ray])
        np.minimum.at(first, ray[t > 0], t[t > 0])
    return first


def _random_rays(rng, n):
    u, v = rng.uniform(0, synthetic.WIDTH - 1, n), rng.uniform(0, synthetic.HEIGHT - 1, n)
    return synthetic._pixel_rays(u, v)


@settings(max_examples=3)
@given(seed=st.integers(0, 2**31 - 1), frame=st.sampled_from([1, 2]))
def test_cast_agrees_with_trimesh_ray_intersection(seed, frame):
    """Our shared-origin Moller-Trumbore against trimesh's own (independent) ray/mesh intersector."""
    rng = np.random.default_rng(seed)
    scene = synthetic.random_scene(rng)
    dirs = _random_rays(rng, 200)
    ours = synthetic.cast(scene, frame, dirs)
    want = _first_hit(scene, frame, dirs)          # the rays have depth 1 in the camera: t is the depth
    np.testing.assert_allclose(ours["t"], want, rtol=1e-7)


def _box_scene(camera2=None, shift=(0.6, 0.0, 0.0)) -> synthetic.Scene:
    """A 1 m cube 5 m ahead moving by `shift`, a wall at z = 10 and a floor 3 m down."""
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    t1 = np.array([0.0, 0.0, 5.0])
    mesh = synthetic.Mesh(np.asarray(box.vertices, float), np.asarray(box.faces),
                          ((np.eye(3), t1), (np.eye(3), t1 + np.asarray(shift))), np.array([[1, 0, 0], [0, 1, 0.0]]), 0.2)
    wall = synthetic.Plane(np.array([0.0, 0.0, -1.0]), -10.0, np.array([[0.2, 0.2, 0.2], [0.8, 0.8, 0.8]]), 1.0)
    floor = synthetic.Plane(np.array([0.0, 1.0, 0.0]), -3.0, np.array([[0.1, 0.5, 0.1], [0.3, 0.3, 0.3]]), 1.0)
    camera2 = (np.eye(3), np.zeros(3)) if camera2 is None else camera2
    return synthetic.Scene([mesh], [floor, wall], camera2, np.array([0.0, 0.0, -1.0]))


def _hits_aabb(origin, dirs, lo, hi):
    """Slab test: does the ray origin + t d (t > 0) cross the box [lo, hi]? (M,) bool."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - origin) / dirs, (hi - origin) / dirs
    near = np.nanmax(np.minimum(t0, t1), axis=1)
    far = np.nanmin(np.maximum(t0, t1), axis=1)
    return (far >= near) & (far > 0)


def test_static_camera_flow_is_the_object_motion_and_the_mask_is_the_occlusion():
    pair = synthetic.make_pair(np.random.default_rng(0), 4096, scene=_box_scene())
    p1, flow, mask = pair["points1"], pair["flow"], pair["valid_mask1"]
    on_box = np.abs(p1[:, 2] - 5.0) <= 0.5 + 1e-9
    on_box &= (np.abs(p1[:, 0]) <= 0.5 + 1e-9) & (np.abs(p1[:, 1]) <= 0.5 + 1e-9)
    assert on_box.sum() > 20
    np.testing.assert_allclose(flow[on_box], np.tile([0.6, 0.0, 0.0], (on_box.sum(), 1)), atol=1e-9)
    np.testing.assert_allclose(flow[~on_box], 0.0, atol=1e-9)           # static background
    # A background point is occluded in frame 2 exactly when the moved cube lies on its line of sight.
    bg = ~on_box
    hidden = _hits_aabb(np.zeros(3), p1[bg], np.array([0.1, -0.5, 4.5]), np.array([1.1, 0.5, 5.5]))
    assert hidden.sum() > 5 and (~hidden).sum() > 100
    np.testing.assert_array_equal(mask[bg], ~hidden)
    # The cube's own faces: front face stays visible, nothing of it leaves the image.
    front = on_box & (np.abs(p1[:, 2] - 4.5) < 1e-9)
    assert mask[front].all()


def test_camera_motion_moves_the_static_background():
    rot = synthetic._small_rotation(np.random.default_rng(3), 2.0)
    tc = np.array([0.1, -0.05, 0.2])
    pair = synthetic.make_pair(np.random.default_rng(1), 2048, scene=_box_scene((rot, tc), shift=(0.0, 0.0, 0.0)))
    p1, flow = pair["points1"], pair["flow"]
    np.testing.assert_allclose(p1 + flow, (p1 - tc) @ rot, atol=1e-9)  # everything static: pure ego-motion
    # points2 are in camera 2: every one of them is on the wall, the floor or the cube, seen from camera 2
    world2 = pair["points2"] @ rot.T + tc
    on_wall = np.abs(world2[:, 2] - 10.0) < 1e-7
    on_floor = np.abs(world2[:, 1] + 3.0) < 1e-7
    on_cube = (np.abs(world2 - [0.0, 0.0, 5.0]) <= 0.5 + 1e-7).all(axis=1)
    assert (on_wall | on_floor | on_cube).all()


def test_builtin_dataset_is_cached_by_parameters(tmp_path):
    a = synthetic.builtin_dataset(cache_dir=tmp_path, n_train=2, n_test=1, seed=0, npoints=256, progress=False)
    stamp = (a / "train" / "000000.npz").stat().st_mtime_ns
    assert synthetic.builtin_dataset(cache_dir=tmp_path, n_train=2, n_test=1, seed=0, npoints=256, progress=False) == a
    assert (a / "train" / "000000.npz").stat().st_mtime_ns == stamp          # reused, not regenerated
    assert json.loads((a / "params.json").read_text())["n_train"] == 2
    b = synthetic.builtin_dataset(cache_dir=tmp_path, n_train=1, n_test=1, seed=0, npoints=256, progress=False)
    assert b != a and len(list((b / "train").glob("*.npz"))) == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folders left


def test_cli_writes_the_set_and_rejects_bad_arguments(tmp_path, capsys):
    assert synthetic.main([str(tmp_path / "out"), "--train", "1", "--test", "1", "--npoints", "300"]) == 0
    assert (tmp_path / "out" / "test" / "000000.npz").exists()
    assert "wrote 2 pairs" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        synthetic.main([str(tmp_path / "bad"), "--train", "-1"])
    assert "n_train" in capsys.readouterr().err


@pytest.mark.parametrize("kwargs, name", [({"n_train": -1}, "n_train"), ({"n_test": 1.5}, "n_test"),
                                          ({"npoints": 0}, "npoints"), ({"seed": -3}, "seed"),
                                          ({"npoints": 10**7}, "npoints")])
def test_generate_rejects_bad_arguments(tmp_path, kwargs, name):
    args = {"n_train": 1, "n_test": 0, "seed": 0, "npoints": 100} | kwargs
    with pytest.raises(ValueError, match=naming(name)):
        synthetic.generate(tmp_path, **args)


def _pixels(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = points[:, 2]
    return synthetic.CX + synthetic.FOCAL * points[:, 0] / z, synthetic.CY - synthetic.FOCAL * points[:, 1] / z


def _hidden_in_frame2(scene: synthetic.Scene, moved: np.ndarray) -> np.ndarray:
    """Whether something lies between camera 2 and each point `moved` (camera-2 coordinates) at frame 2:
    a hit on the segment short of the point by more than 1e-6 of its length. (M,) bool."""
    return _first_hit(scene, 2, moved) < 1 - 1e-6                   # t = 1 at the point itself


def test_crop_keeps_the_central_window_of_both_frames_and_its_mask():
    u0, v0, w, h = synthetic.crop_window(0.5)
    assert (u0, v0, w, h) == (240, 135, 480, 270)
    assert synthetic.crop_window(1.0) == (0, 0, synthetic.WIDTH, synthetic.HEIGHT)
    rng = np.random.default_rng(3)
    scene = synthetic.random_scene(rng, 0.5)
    pair = synthetic.make_pair(rng, 2000, scene=scene, crop=0.5)
    for key in ("points1", "points2"):
        u, v = _pixels(pair[key])
        assert (u > u0 - 0.5).all() and (u < u0 + w - 0.5).all()
        assert (v > v0 - 0.5).all() and (v < v0 + h - 0.5).all()
    # The mask both ways: a point is valid exactly when, at frame 2, it is in front of camera 2, inside
    # the window, and nothing hides it; each invalid point is out of the window, behind the camera or hidden.
    moved = pair["points1"] + pair["flow"]
    u, v = _pixels(moved)
    inside = (moved[:, 2] > 0) & (u >= u0 - 0.5) & (u < u0 + w - 0.5) & (v >= v0 - 0.5) & (v < v0 + h - 0.5)
    hidden = _hidden_in_frame2(scene, moved)
    assert (inside & hidden).sum() > 20 and (~inside).sum() > 20      # both reasons occur in this scene
    np.testing.assert_array_equal(pair["valid_mask1"], inside & ~hidden)
    assert 0.3 < pair["valid_mask1"].mean() < 1.0
    # A narrower view samples the scene more densely: nearest-neighbour spacing shrinks.
    from scipy.spatial import cKDTree
    full = synthetic.make_pair(np.random.default_rng(3), 2000)
    spacing = {name: np.median(cKDTree(p["points1"]).query(p["points1"], k=2)[0][:, 1])
               for name, p in (("full", full), ("crop", pair))}
    assert spacing["crop"] < 0.75 * spacing["full"]


@pytest.mark.parametrize("crop", [0.0, -0.5, 1.5, "half", True])
def test_crop_out_of_range_is_a_value_error(crop):
    with pytest.raises(ValueError, match=naming("crop")):
        synthetic.make_pair(np.random.default_rng(0), 100, crop=crop)
