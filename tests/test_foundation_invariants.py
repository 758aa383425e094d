"""Invariants and closed forms of the foundation functions, on both paths (each can fail)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import fast
import reference
from inputs import clouds

PATHS = {"reference": reference, "fast": fast}


def as_np(x):
    if isinstance(x, torch.Tensor):
        return x.detach().numpy()
    if isinstance(x, tuple):
        return tuple(as_np(v) for v in x)
    return x


def rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.mark.parametrize("path", PATHS)
@given(seed=st.integers(0, 2**32 - 1))
def test_rigid_motion_of_a_plane_gives_zero_point_to_plane_loss(path, seed):
    """Frame 2 sampled independently of frame 1 on the moved plane: no point-to-point correspondence,
    yet every warped point lies on a frame-2 tangent plane."""
    mod, rng = PATHS[path], np.random.default_rng(seed)
    R, t = rotation(rng), rng.normal(size=3)
    plane = lambda n: np.c_[rng.uniform(-1, 1, size=(n, 2)), np.zeros(n)]  # noqa: E731  z = 0
    pc1 = plane(200) @ R.T + t
    R2, t2 = rotation(rng), rng.normal(size=3)
    flow = pc1 @ R2.T + t2 - pc1                                       # rigid motion of frame 1
    pc2 = (plane(300) @ R.T + t) @ R2.T + t2                           # independent samples of the moved plane
    normals2 = mod.estimate_normals(pc2, k=8)
    loss = mod.point_to_plane_loss(pc1, flow, pc2, normals2)
    assert float(loss) < 1e-20
    # and a displacement along the normal is seen: (offset)^2
    n = (R2 @ R)[:, 2]
    off = float(mod.point_to_plane_loss(pc1, flow + 0.1 * n, pc2, normals2))
    assert off == pytest.approx(0.01, rel=1e-6)


@pytest.mark.parametrize("path", PATHS)
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(1e-3, 1e3))
def test_cosine_loss_of_positive_multiple_is_zero_and_of_negation_two(path, seed, scale):
    mod, rng = PATHS[path], np.random.default_rng(seed)
    gt = rng.normal(size=(30, 3))
    assert float(mod.cosine_loss(scale * gt, gt)) == pytest.approx(0.0, abs=1e-12)
    assert float(mod.cosine_loss(-scale * gt, gt)) == pytest.approx(2.0, abs=1e-12)


@pytest.mark.parametrize("path", PATHS)
def test_cosine_loss_ignores_zero_ground_truth(path):
    mod = PATHS[path]
    gt = np.array([[1.0, 0, 0], [0, 0, 0]])
    pred = np.array([[2.0, 0, 0], [5.0, 1, 0]])       # the static point's prediction does not count
    assert float(mod.cosine_loss(pred, gt)) == pytest.approx(0.0, abs=1e-12)
    assert float(mod.cosine_loss(pred, np.zeros((2, 3)))) == 0.0


@pytest.mark.parametrize("path", PATHS)
@given(seed=st.integers(0, 2**32 - 1), grow=st.floats(1.0, 4.0))
def test_accuracy_monotone_in_threshold_and_error(path, seed, grow):
    mod, rng = PATHS[path], np.random.default_rng(seed)
    gt = rng.normal(scale=0.3, size=(100, 3))
    err = rng.normal(scale=0.08, size=(100, 3))
    for protocol in ("flownet3d", "hpl"):
        small = mod.scene_flow_metrics(gt + err, gt, protocol=protocol)
        big = mod.scene_flow_metrics(gt + grow * err, gt, protocol=protocol)
        assert float(small["acc05"]) <= float(small["acc10"])
        assert float(big["acc05"]) <= float(small["acc05"]) and float(big["acc10"]) <= float(small["acc10"])
        assert float(big["outliers"]) >= float(small["outliers"])


@pytest.mark.parametrize("path", PATHS)
def test_metrics_closed_forms(path):
    mod = PATHS[path]
    gt = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0], [0, 0, 2.0]])
    pred = np.array([[1.04, 0, 0], [0, 1.2, 0], [0, 0, 0], [0, 2.0, 0]])   # errors 0.04, 0.2, 0, 2.83
    m = mod.scene_flow_metrics(pred, gt)
    assert float(m["epe"]) == pytest.approx((0.04 + 0.2 + 0 + np.sqrt(8)) / 4)
    assert float(m["acc05"]) == 0.5 and float(m["acc10"]) == 0.5     # 0.2 / 1.0 > 0.1
    assert float(m["outliers"]) == 0.5                                 # rel 0.2 > 0.1 and err 2.83 > 0.3
    mean_cos = (1 + 1 + 0) / 3                                         # the zero vector is left out
    assert float(m["ade_deg"]) == pytest.approx(np.degrees(np.arccos(mean_cos)))
    assert int(m["n_points"]) == 4 and int(m["n_moving"]) == 3
    # an error exactly at the threshold (a static point predicted to move by 0.05): flownet3d counts
    # it (<=), hpl does not (<)
    at = (np.array([[0.0, 0, 0.05]]), np.zeros((1, 3)))
    assert float(mod.scene_flow_metrics(*at)["acc05"]) == 1.0
    assert float(mod.scene_flow_metrics(*at, protocol="hpl")["acc05"]) == 0.0
    # hpl's relative error is over |gt| + 1e-4
    rel = mod.scene_flow_metrics(np.array([[0.0, 0, 1.09]]), np.array([[0.0, 0, 1.0]]), protocol="hpl")
    assert float(rel["acc10"]) == 1.0 and float(rel["acc05"]) == 0.0
    static = mod.scene_flow_metrics(np.zeros((3, 3)), np.zeros((3, 3)))
    assert np.isnan(float(static["ade_deg"])) and int(static["n_moving"]) == 0 and float(static["epe"]) == 0


@pytest.mark.parametrize("path", PATHS)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 60), dup=st.booleans())
def test_fps_indices_distinct_and_first_zero(path, seed, n, dup):
    mod, rng = PATHS[path], np.random.default_rng(seed)
    pts = rng.uniform(size=(n, 3))
    if dup:
        pts[n // 2:] = pts[0]                      # many duplicates: distances run out early
    npoint = int(rng.integers(1, n + 1))
    idx = as_np(mod.farthest_point_sample(pts, npoint))
    assert idx.shape == (npoint,) and idx.dtype == np.int64
    assert idx[0] == 0 and len(set(idx.tolist())) == npoint and idx.min() >= 0 and idx.max() < n


@pytest.mark.parametrize("path", PATHS)
@given(seed=st.integers(0, 2**32 - 1), radius=st.floats(0.05, 0.6), nsample=st.integers(1, 16))
def test_ball_query_indices_within_radius_in_index_order(path, seed, radius, nsample):
    mod, rng = PATHS[path], np.random.default_rng(seed)
    pts, centers = rng.uniform(size=(50, 3)), rng.uniform(size=(10, 3))
    idx = as_np(mod.ball_query(pts, centers, radius, nsample))
    assert idx.shape == (10, nsample)
    d2 = np.sum((pts[idx] - centers[:, None]) ** 2, -1)
    for row, c in enumerate(centers):
        inside = np.flatnonzero(np.sum((pts - c) ** 2, -1) < radius**2)
        if inside.size:
            assert np.all(d2[row] < radius**2 * (1 + 1e-6))
            k = min(nsample, inside.size)
            np.testing.assert_array_equal(idx[row, :k], inside[:k])          # first found, index order
            np.testing.assert_array_equal(idx[row, k:], inside[0])           # padded with the first
        else:
            np.testing.assert_array_equal(idx[row], np.argmin(np.sum((pts - c) ** 2, -1)))  # nearest


@pytest.mark.parametrize("path", PATHS)
@settings(max_examples=60)                     # cheap: a few ms an example
@given(pts=clouds(1, 30), q=clouds(1, 8, span=1.25), data=st.data())
def test_knn_distances_ascend_and_are_true_distances(path, pts, q, data):
    """On grid clouds (duplicates and equidistant points on purpose): ascending, true distances, the
    k-th is the k-th smallest, and the indices are k distinct points."""
    mod, k = PATHS[path], data.draw(st.integers(1, len(pts)), label="k")
    dist, idx = as_np(mod.knn(pts, q, k))
    assert all(len(set(row)) == k for row in idx.tolist())
    assert np.all(np.diff(dist, axis=1) >= 0)
    np.testing.assert_allclose(dist, np.linalg.norm(pts[idx] - q[:, None], axis=-1), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(dist[:, -1], np.sort(np.linalg.norm(q[:, None] - pts[None], axis=-1))[:, k - 1],
                               rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("path", PATHS)
def test_ties_go_to_the_lower_index(path):
    mod = PATHS[path]
    pts = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, 0, 5.0]])
    _, idx = as_np(mod.knn(pts, np.zeros((1, 3)), 2))
    np.testing.assert_array_equal(idx[0], [0, 1])
    # empty ball: nearest point, tie -> lower index
    np.testing.assert_array_equal(as_np(mod.ball_query(pts, np.zeros((1, 3)), 0.5, 3))[0], [0, 0, 0])


@pytest.mark.parametrize("path", PATHS)
def test_interpolation_reproduces_known_values_and_constants(path):
    mod, rng = PATHS[path], np.random.default_rng(0)
    known = rng.uniform(size=(20, 3))
    feats = rng.normal(size=(20, 4))
    got = as_np(mod.interpolate_three_nn(known, feats, known))          # at a known point: its own value
    np.testing.assert_allclose(got, feats, atol=1e-9)
    const = as_np(mod.interpolate_three_nn(known, np.ones((20, 2)) * 3.5, rng.uniform(size=(7, 3))))
    np.testing.assert_allclose(const, 3.5, rtol=1e-12)
    # between known values: known points 1, 2 and 4 away from the query (and a fourth, farther, left
    # out); by default the weights are 1/d^2 (TF FlowNet3D's), f = (10 + 20/4 + 40/16) / (1 + 1/4 + 1/16);
    # `power` p gives 1/d^p
    known = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, -4.0], [5.0, 5, 5]])
    feats = np.array([[10.0], [20.0], [40.0], [1000.0]])
    q = np.zeros((1, 3))
    want = lambda p: np.dot(np.array([1, 2, 4.0]) ** -p, [10, 20, 40]) / np.sum(np.array([1, 2, 4.0]) ** -p)  # noqa: E731
    np.testing.assert_allclose(as_np(mod.interpolate_three_nn(known, feats, q))[0, 0], want(2), rtol=1e-12)
    for p in (1.0, 3.0):
        np.testing.assert_allclose(as_np(mod.interpolate_three_nn(known, feats, q, power=p))[0, 0], want(p),
                                   rtol=1e-12)


@pytest.mark.parametrize("path", PATHS)
def test_normals_of_a_plane_face_the_viewpoint_and_degenerate_cases_are_unit(path):
    mod, rng = PATHS[path], np.random.default_rng(1)
    pts = np.c_[rng.uniform(-1, 1, size=(50, 2)), np.full(50, 2.0)]   # plane z = 2, camera at origin
    n = as_np(mod.estimate_normals(pts, k=10))
    np.testing.assert_allclose(n, np.tile([0, 0, -1.0], (50, 1)), atol=1e-9)
    n_up = as_np(mod.estimate_normals(pts, k=10, viewpoint=(0.0, 0.0, 10.0)))
    np.testing.assert_allclose(n_up, np.tile([0, 0, 1.0], (50, 1)), atol=1e-9)
    line = np.c_[np.linspace(0, 1, 20), np.zeros(20), np.zeros(20)]
    same = np.ones((10, 3))
    for degenerate in (line, same):
        nd = as_np(mod.estimate_normals(degenerate, k=5))
        assert np.all(np.isfinite(nd))
        np.testing.assert_allclose(np.linalg.norm(nd, axis=1), 1.0, rtol=1e-9)
    nl = as_np(mod.estimate_normals(line, k=5))
    np.testing.assert_allclose(nl[:, 0], 0.0, atol=1e-9)               # perpendicular to the line


def _block_edge_clouds():
    """Clouds that stress the CPU Z-order block search: ties on a grid, one repeated point, two clusters
    far apart relative to the radius (huge extent), queries outside the points' box."""
    rng = np.random.default_rng(5)
    grid = rng.integers(0, 4, (300, 3)).astype(np.float64) * 0.25              # exact ties and box boundaries
    same = np.ones((200, 3))
    far = np.r_[rng.uniform(size=(150, 3)) * 0.1, 1e6 + rng.uniform(size=(150, 3)) * 0.1]
    out = [(grid, np.r_[grid[:40], rng.uniform(-1, 2, (20, 3))]), (same, np.r_[same[:5], rng.uniform(size=(5, 3))]),
           (far, np.r_[far[::7], rng.uniform(-5, 5, (10, 3)), 1e6 + rng.uniform(size=(10, 3))])]
    return out


@pytest.mark.parametrize("case", range(3))
def test_block_search_edge_clouds_match_reference(case):
    pts, q = _block_edge_clouds()[case]
    for k in (1, 3, 17, 64):
        dist, idx = fast.knn(pts, q, k)
        rd, ri = reference.knn(pts, q, k)
        np.testing.assert_array_equal(idx.numpy(), ri)
        np.testing.assert_allclose(dist.numpy(), rd, rtol=1e-14)
    for radius, nsample in ((0.3, 16), (0.05, 4), (2.0, 40)):
        np.testing.assert_array_equal(fast.ball_query(pts, q, radius, nsample).numpy(),
                                      reference.ball_query(pts, q, radius, nsample))
    # float32: grid coordinates are exact in float32, so ties and radii decide the same way
    if case == 0:
        p32, q32 = torch.from_numpy(pts).float(), torch.from_numpy(q).float()
        np.testing.assert_array_equal(fast.knn(p32, q32, 17)[1].numpy(), reference.knn(pts, q, 17)[1])
        np.testing.assert_array_equal(fast.ball_query(p32, q32, 0.3, 16).numpy(), reference.ball_query(pts, q, 0.3, 16))


@pytest.mark.parametrize("n", [3, 5, 17, 40])
def test_knn_seed_window_edges_match_reference(n):
    """The kNN bound takes the k-th smallest distance to the `2k` Morton neighbours of a query; k near N
    (window = the whole cloud), batches of unlike clouds and queries far outside the box must still be exact."""
    rng = np.random.default_rng(n)
    pts = np.stack([rng.uniform(size=(n, 3)), rng.uniform(size=(n, 3)) * [1e-3, 1, 10] + 5.0])  # (2, n, 3)
    q = np.concatenate([pts[:, : max(1, n // 2)], rng.uniform(-20, 20, (2, 7, 3))], axis=1)
    for k in sorted({1, max(1, n // 2), max(1, n // 2 + 1), n - 1, n} - {0}):
        dist, idx = fast.knn(torch.from_numpy(pts), torch.from_numpy(q), k)
        for b in range(2):
            rd, ri = reference.knn(pts[b], q[b], k)
            np.testing.assert_array_equal(idx[b].numpy(), ri)
            np.testing.assert_allclose(dist[b].numpy(), rd, rtol=1e-14)


def test_knn_across_morton_split_matches_reference():
    """Two sheets a hair apart across the Morton order's top split plane: a query's neighbours in Z-order
    rank lie on its own sheet, the true nearest on the other; the bound is loose there but still exact."""
    rng = np.random.default_rng(11)
    a = np.c_[0.5 - 1e-4 * rng.uniform(size=400), rng.uniform(size=(400, 2))]
    b = np.c_[0.5 + 1e-4 * rng.uniform(size=400), rng.uniform(size=(400, 2))]
    pts = np.r_[np.c_[[0.0], [0.0], [0.0]], a, b, np.c_[[1.0], [1.0], [1.0]]]  # box corners fix the split at 0.5
    q = np.r_[a[::9], b[::9]]
    for k in (1, 3, 16, 64):
        for dt in (torch.float64, torch.float32):
            p_t, q_t = torch.from_numpy(pts).to(dt), torch.from_numpy(q).to(dt)
            dist, idx = fast.knn(p_t, q_t, k)
            if dt == torch.float64:
                rd, ri = reference.knn(pts, q, k)
                np.testing.assert_array_equal(idx.numpy(), ri)
            else:  # float32: the exact rule on the float32 coordinates, by brute force
                d2 = ((q_t[:, None] - p_t[None]) ** 2)
                d2 = (d2[..., 0] + d2[..., 1]) + d2[..., 2]
                order = np.lexsort((np.broadcast_to(np.arange(len(pts)), d2.shape), d2.numpy()), axis=-1)[:, :k]
                np.testing.assert_array_equal(idx.numpy(), order)


def test_interpolate_three_nn_chunks_equal_one_product():
    """Wide features make the no-gradient path run in many row chunks; it must equal the reference and the
    single product of the gradient path."""
    rng = np.random.default_rng(3)
    known, unknown = rng.uniform(size=(2, 60, 3)), rng.uniform(size=(2, 300, 3))
    feats = rng.standard_normal((2, 60, 1500))
    got = fast.interpolate_three_nn(torch.from_numpy(known), torch.from_numpy(feats), torch.from_numpy(unknown))
    for b in range(2):
        np.testing.assert_allclose(got[b].numpy(), reference.interpolate_three_nn(known[b], feats[b], unknown[b]),
                                   rtol=1e-10, atol=1e-12)
    f_grad = torch.from_numpy(feats).requires_grad_()
    with_grad = fast.interpolate_three_nn(torch.from_numpy(known), f_grad, torch.from_numpy(unknown))
    assert torch.equal(with_grad.detach(), got)
