"""Bad input raises ValueError naming the argument, on both paths (docs/SPECIFICATION.md, Conventions)."""
from __future__ import annotations

import numpy as np
import pytest

import fast
import reference
from conformance.bad_inputs import naming

PATHS = {"reference": reference, "fast": fast}
rng = np.random.default_rng(0)
P = rng.uniform(size=(10, 3))
Q = rng.uniform(size=(4, 3))
F = rng.normal(size=(10, 3))
G = rng.normal(size=(10, 3))
N2 = P / np.linalg.norm(P, axis=1, keepdims=True)
MASK = np.ones(10, dtype=bool)


def nan_at(a, i=(2, 1)):
    a = a.copy()
    a[i] = np.nan
    return a


def inf_at(a):
    a = a.copy()
    a[0, 0] = np.inf
    return a


# (function, good kwargs, argument to break, bad value, word that must appear in the message)
CASES = [
    ("farthest_point_sample", dict(points=P, npoint=4), "points", nan_at(P), "points"),
    ("farthest_point_sample", dict(points=P, npoint=4), "points", inf_at(P), "points"),
    ("farthest_point_sample", dict(points=P, npoint=4), "points", P[:, :2], "points"),
    ("farthest_point_sample", dict(points=P, npoint=4), "points", (P * 10).astype(np.int64), "points"),
    ("farthest_point_sample", dict(points=P, npoint=4), "points", np.zeros((0, 3)), "points"),
    ("farthest_point_sample", dict(points=P, npoint=4), "npoint", 11, "npoint"),
    ("farthest_point_sample", dict(points=P, npoint=4), "npoint", 0, "npoint"),
    ("farthest_point_sample", dict(points=P, npoint=4), "npoint", 2.5, "npoint"),
    ("ball_query", dict(points=P, centers=Q, radius=0.3, nsample=4), "radius", -0.1, "radius"),
    ("ball_query", dict(points=P, centers=Q, radius=0.3, nsample=4), "radius", float("nan"), "radius"),
    ("ball_query", dict(points=P, centers=Q, radius=0.3, nsample=4), "nsample", 0, "nsample"),
    ("ball_query", dict(points=P, centers=Q, radius=0.3, nsample=4), "centers", nan_at(Q, (1, 0)), "centers"),
    ("ball_query", dict(points=P, centers=Q, radius=0.3, nsample=4), "centers", np.zeros((0, 3)), "centers"),
    ("ball_query", dict(points=P, centers=Q, radius=0.3, nsample=4), "points", np.zeros((0, 3)), "points"),
    ("knn", dict(points=P, queries=Q, k=3), "k", 11, "k"),
    ("knn", dict(points=P, queries=Q, k=3), "k", 0, "k"),
    ("knn", dict(points=P, queries=Q, k=3), "queries", Q[:, :2], "queries"),
    ("knn", dict(points=P, queries=Q, k=3), "points", nan_at(P), "points"),
    ("interpolate_three_nn", dict(known=P, known_feats=F, unknown=Q), "known", P[:2], "known"),
    ("interpolate_three_nn", dict(known=P, known_feats=F, unknown=Q), "known_feats", F[:5], "known_feats"),
    ("interpolate_three_nn", dict(known=P, known_feats=F, unknown=Q), "unknown", nan_at(Q, (0, 2)), "unknown"),
    ("estimate_normals", dict(points=P, k=5), "k", 11, "k"),
    ("estimate_normals", dict(points=P, k=5), "k", 2, "k"),
    ("estimate_normals", dict(points=P, k=5), "points", nan_at(P), "points"),
    ("l2_loss", dict(pred=F, gt=G), "gt", G[:9], "gt"),
    ("l2_loss", dict(pred=F, gt=G), "pred", nan_at(F), "pred"),
    ("l2_loss", dict(pred=F, gt=G, mask=MASK), "mask", MASK[:9], "mask"),
    ("l2_loss", dict(pred=F, gt=G, mask=MASK), "mask", MASK.astype(np.int64), "mask"),
    ("l2_loss", dict(pred=F, gt=G, mask=MASK), "mask", np.zeros(10, dtype=bool), "mask"),
    ("squared_l2_loss", dict(pred=F, gt=G), "gt", inf_at(G), "gt"),
    ("cosine_loss", dict(pred=F, gt=G, mask=MASK), "mask", MASK[:3], "mask"),
    ("cosine_loss", dict(pred=F, gt=G), "pred", F[:, :2], "pred"),
    ("point_to_plane_loss", dict(pc1=P, pred=F, pc2=P, normals2=N2), "normals2", N2[:5], "normals2"),
    ("point_to_plane_loss", dict(pc1=P, pred=F, pc2=P, normals2=N2), "pc2", nan_at(P), "pc2"),
    ("point_to_plane_loss", dict(pc1=P, pred=F, pc2=P, normals2=N2), "pc2", np.zeros((0, 3)), "pc2"),
    ("point_to_plane_loss", dict(pc1=P, pred=F, pc2=P, normals2=N2), "pred", F[:4], "pred"),
    ("point_to_plane_loss", dict(pc1=P, pred=F, pc2=P, normals2=N2, anchor="gt", gt=G), "gt", None, "gt"),
    ("point_to_plane_loss", dict(pc1=P, pred=F, pc2=P, normals2=N2), "anchor", "nearest", "anchor"),
    ("point_to_plane_loss", dict(pc1=P, pred=F, pc2=P, normals2=N2, mask=MASK), "mask", MASK[:-1], "mask"),
    ("combined_loss", dict(pc1=P, pred=F, gt=G, pc2=P, normals2=N2), "lambda_pp", -1.0, "lambda_pp"),
    ("combined_loss", dict(pc1=P, pred=F, gt=G, pc2=P, normals2=N2), "gt", nan_at(G), "gt"),
    ("scene_flow_metrics", dict(pred=F, gt=G), "protocol", "kitti", "protocol"),
    ("scene_flow_metrics", dict(pred=F, gt=G), "gt", G[:3], "gt"),
    ("scene_flow_metrics", dict(pred=F, gt=G, mask=MASK), "mask", MASK[:3], "mask"),
    ("scene_flow_metrics", dict(pred=F, gt=G), "pred", nan_at(F), "pred"),
]


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("case", CASES, ids=[f"{c[0]}-{c[2]}-{i}" for i, c in enumerate(CASES)])
def test_bad_input_raises_value_error_naming_the_argument(path, case):
    name, good, arg, bad, word = case
    fn = getattr(PATHS[path], name)
    fn(**good)                                        # the good call works
    with pytest.raises(ValueError, match=naming(word)):
        fn(**{**good, arg: bad})


def test_fast_rejects_mismatched_batches():
    import torch
    with pytest.raises(ValueError, match=naming("gt")):
        fast.l2_loss(torch.zeros(2, 5, 3), torch.zeros(3, 5, 3))
    with pytest.raises(ValueError, match=naming("queries")):
        fast.knn(torch.zeros(2, 5, 3), torch.zeros(3, 4, 3), 2)
    with pytest.raises(ValueError, match=naming("mask")):
        fast.l2_loss(torch.zeros(2, 5, 3), torch.zeros(2, 5, 3), torch.ones(3, 5, dtype=torch.bool))
