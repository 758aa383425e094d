"""Deliberately broken ports for the suite's self-test (`tests/test_conformance_selftest.py`).

Each module is the reference with exactly one function wrong, in a way a real port gets it wrong;
``CONFORMANCE_PORT=conformance.broken_ports.<module> pytest conformance/`` must fail naming that
function, and only that one. `BROKEN` maps each module to the function it breaks.
"""
BROKEN = {
    "cosine_wrong_sign": "cosine_loss",
    "ball_query_by_distance": "ball_query",
    "ball_query_inclusive": "ball_query",
    "fps_random_start": "farthest_point_sample",
    "l2_squared": "l2_loss",
    "knn_ties_high_index": "knn",
    "interpolate_inverse_distance": "interpolate_three_nn",
    "normals_unoriented": "estimate_normals",
    "metrics_mean_of_angles": "scene_flow_metrics",
    "point_to_plane_grad_half": "point_to_plane_loss_grad",
    "cosine_raises_when_static": "cosine_loss",
    "l2_nan_on_empty_mask": "l2_loss",
    "zbuffer_farthest": "project_to_depth",
    "integrate_no_band_skip": "integrate_tsdf",
    "mesh_mask_lower_corner": "extract_mesh",
}
