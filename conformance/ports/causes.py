"""Why each failure of `conformance/results/ports.md` happens: one statement per (adapter, function).

`kind` is one of
- ``convention``: a genuine convention difference; the text says which side is the paper's;
- ``library bug``: the library is wrong by its own documentation; the text gives a minimal reproduction;
- ``missing feature``: the library cannot express an argument of the protocol (the adapter raises
  `NotImplementedError` saying which);
- ``reference bug``: this project's reference is wrong by PROTOCOL.md, and the library is right; the
  fix belongs in ``reference/`` (then ``python -m conformance.generate``), the text gives the
  reproduction.
A flaw of the suite itself is fixed in the suite, so it has no entry here. `BAD_INPUT` says, per
adapter, why the library does not reject bad input as the protocol asks.

`conformance.ports.report` writes "cause not stated" (and exits 1) for a failure without an entry.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Cause:
    kind: str
    text: str


_TIES = ("the order among equidistant points: {lib} returns them in its tree's order, the protocol breaks "
         "ties towards the lower index (ranking by squared distance, then index). The protocol's side is the "
         "paper's code's: FlowNet3D's kernels scan the points in index order and keep the first of equals; "
         "no case fails where the distances differ.")
_NEAREST_FIRST = ("{lib} returns the points within the radius nearest first, so with more than `nsample` "
                  "inside it keeps the nearest ones and it pads with the nearest; the protocol keeps the first "
                  "`nsample` in increasing index order and pads with the lowest index, as FlowNet3D's "
                  "`query_ball_point` CUDA kernel does (the paper's side).")
_AT_RADIUS = ("{lib} counts a point at exactly the radius as inside (distance <= r), the protocol outside "
              "(squared distance < r^2, strictly, as FlowNet3D's CUDA kernel: the paper's side); the golden "
              "cases `at_radius` and `only_point_on_sphere` put a point on the sphere.")
CAUSES: dict[tuple[str, str], Cause] = {
    ("open3d_port", "knn"): Cause("convention", _TIES.format(lib="Open3D's KDTreeFlann")),
    ("open3d_port", "ball_query"): Cause("convention", _NEAREST_FIRST.format(lib="Open3D's `search_radius_vector_3d`")
                                         + " Open3D's radius test itself is strict, as the protocol's: its "
                                           "`at_radius` cases pass."),
    ("open3d_port", "farthest_point_sample"): Cause(
        "convention", "Open3D's `farthest_point_down_sample` returns a point cloud of the chosen points in index "
        "order (it selects them with `select_by_index`), not the indices in the order they were chosen, and a "
        "point chosen twice (a cloud of duplicates) comes back once, so fewer than `num_samples` points; the "
        "protocol returns `npoint` distinct indices in sampling order (index 0, then each farthest), as "
        "PointNet++'s and FlowNet3D's sampling kernel does (the paper's side: the next layer's grouping "
        "depends on that order). The set of points chosen agrees wherever there are no duplicates."),
    ("open3d_port", "integrate_tsdf"): Cause(
        "convention", "Open3D's legacy `UniformTSDFVolume` measures the signed distance along the ray (the depth "
        "difference times the ray length per unit depth of the voxel's pixel, its depth-to-camera-distance "
        "multiplier), the protocol along the optical axis, `eta = D(u, v) - z`, as KinectFusion's implementation "
        "(the paper's side); the suite's diagnosis rebuilds Open3D's values from the reference's update with "
        "that factor to within 1e-6 on every voxel. Besides, Open3D has no weight cap: the `max_weight` cases "
        "raise `NotImplementedError` in the adapter (a missing feature). With the half-voxel origin translated "
        "(Open3D's origin is the volume's corner), no origin difference remains."),
    ("scipy_port", "knn"): Cause("convention", _TIES.format(lib="`cKDTree.query`")),
    ("scipy_port", "ball_query"): Cause(
        "convention", _AT_RADIUS.format(lib="`cKDTree.query_ball_point`") + " In an empty ball SciPy's nearest "
        "point (`query(k=1)`) can be another of equally near points than the protocol's lower index (the "
        "live case)."),
    ("pykdtree_port", "knn"): Cause("convention", _TIES.format(lib="pykdtree")),
    ("pykdtree_port", "ball_query"): Cause(
        "convention", _NEAREST_FIRST.format(lib="pykdtree's `query(k=nsample, distance_upper_bound=radius)`")
        + " Its bound is strict, as the protocol's radius: the `at_radius` cases pass."),
    ("sklearn_port", "knn"): Cause("convention", _TIES.format(lib="`sklearn.neighbors.KDTree.query`")),
    ("sklearn_port", "ball_query"): Cause(
        "convention", _NEAREST_FIRST.format(lib="`KDTree.query_radius(..., sort_results=True)`") + " "
        + _AT_RADIUS.format(lib="It also")),
    ("fpsample_port", "farthest_point_sample"): Cause(
        "convention", "fpsample breaks ties between equally far points towards a higher index, and once every "
        "remaining point is at distance 0 from those chosen (duplicate points) it chooses an index again; the "
        "protocol takes the lower index (the first maximum, as FlowNet3D's kernel: the paper's side) and excludes "
        "the points already chosen (this project's decision, PROTOCOL.md: the kernel would repeat index 0). "
        "Clouds without ties agree."),
    ("pcu_port", "knn"): Cause(
        "library bug", "with a single query point (a `(1, 3)` array) `k_nearest_neighbors` answers for another "
        "point and drops the query axis; with two or more queries it is right (every failing case has one "
        "query). Reproduction (point-cloud-utils 0.34.0): `x = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], "
        "[0, 0, 1.]]); q = np.array([[0.9, 0, 0]]); pcu.k_nearest_neighbors(q, x, 1)` returns `(0.9, 0)`, "
        "`pcu.k_nearest_neighbors(np.vstack([q, q]), x, 1)` returns `([0.1, 0.1], [1, 1])`."),
    ("pcu_port", "estimate_normals"): Cause(
        "convention", "point-cloud-utils fits each plane about the point itself (the covariance of `x_j - x_i`), "
        "the protocol about the neighbourhood's mean (`x_j - mean`, the least-squares plane, as PCL and Open3D "
        "do: Open3D passes every case); the suite's diagnosis reproduces pcu's normals from that rule to 1e-6. "
        "The protocol's PCA is the paper's side (the normals of the point-to-plane loss, as the reference "
        "pipeline computes them). Orientation towards the viewpoint agrees."),
    ("open3d_port", "extract_mesh"): Cause(
        "convention", "where the TSDF reaches 0 without turning negative (the golden `touching_zero`: values "
        "0.75 and exactly 0), scikit-image's Lewiner marching cubes, the protocol's, counts a voxel at the level "
        "as below it and puts the surface on the zero voxels; Open3D's marching cubes meshes only where the "
        "values change sign, so it returns no surface there. The paper fixes no rule for a level that is "
        "touched, not crossed; the protocol's is scikit-image's (PROTOCOL.md: marching cubes at level 0). Every "
        "case where the TSDF crosses 0 agrees."),
    ("pymcubes_port", "extract_mesh"): Cause(
        "convention", "PyMCubes winds its triangles the other way round: their right-hand normals point towards "
        "negative TSDF (into the surface), the protocol's towards positive TSDF (outwards, scikit-image's default "
        "`gradient_direction=\"descent\"`); the vertices agree (`analytic_sphere`). The paper fixes no winding; "
        "outward is the reference pipeline's. PyMCubes also has no mask (a missing feature): it meshes cubes "
        "with unobserved voxels too, so a partly observed volume (`sphere`) gets a spurious surface between "
        "the unobserved TSDF 1 and the observed negative values."),
}

BAD_INPUT: dict[str, str] = {
    "open3d_port": ("Open3D computes on NaN, inf, integer and out-of-range inputs, or fails inside C++ with "
                    "`RuntimeError` (\"search_knn_vector_3d() error!\") or pybind11's `TypeError`, never a "
                    "`ValueError` naming the argument (convention: that contract is this project's). One is a "
                    "library bug: `o3d.geometry.KDTreeFlann(np.random.rand(3, 12)).search_knn_vector_3d("
                    "np.zeros(3), 0)` kills the interpreter (SIGSEGV) in Open3D 0.20.0."),
    "scipy_port": ("`cKDTree` rejects non-finite coordinates and mismatched dimensions with `ValueError`s in its "
                   "own words (\"data must be finite\", \"x must consist of vectors of length 3\"), naming its "
                   "parameters, not the protocol's, and computes on integer and empty clouds; "
                   "`ndimage.map_coordinates` fails on wrong shapes with `RuntimeError` or `IndexError`; "
                   "convention: the protocol's `ValueError` naming the argument is this project's."),
    "pykdtree_port": ("pykdtree computes on NaN, inf and integer coordinates and rejects empty clouds, k = 0, a "
                      "negative bound and mismatched dimensions with `ValueError`s in its own words (\"data_pts "
                      "should be non-empty\", \"Number of neighbours must be greater than zero\") that name none "
                      "of the protocol's arguments; convention."),
    "sklearn_port": ("scikit-learn rejects NaN, inf, empty and 1-D arrays with `ValueError`s in its own words "
                     "(\"Input contains NaN.\", \"Found array with 0 sample(s)\"), naming no argument, and computes "
                     "on integer coordinates, a radius <= 0 and k = 0; convention."),
    "fpsample_port": ("fpsample computes on NaN, inf, integer and two-column clouds and checks sizes with "
                      "`assert` (`AssertionError: n_pts should be >= n_samples`), not `ValueError`; convention."),
    "pcu_port": ("point-cloud-utils computes on NaN and inf (kNN, normals, distances) and on faces indexing "
                 "missing vertices, and rejects wrong shapes and dtypes with `ValueError`s naming its own "
                 "parameters (`query_points`, `v`, `f`); convention."),
    "trimesh_port": ("trimesh rejects NaN, inf and wrong shapes with `ValueError`s in its own words (\"'x' must "
                     "be finite\", \"points must be (n,3)!\"), fails with `IndexError` on faces indexing missing "
                     "vertices, and computes on integer coordinates and float faces; convention."),
    "skimage_port": ("scikit-image's `marching_cubes` computes on NaN, inf, integer and out-of-range TSDF values and "
                     "rejects wrong shapes in its own words (\"Input volume should be a 3D numpy array.\"); it takes "
                     "no weights or voxel size to check; convention."),
    "pymcubes_port": ("PyMCubes computes on any three-dimensional volume (NaN, inf, TSDF beyond [-1, 1], one voxel "
                      "thick), rejects a 2-D one with `RuntimeError`, and takes no weights; convention."),
    "numpy_port": ("`numpy.gradient` computes on NaN, inf, integer and 2-D volumes; a one-voxel-thick one raises "
                   "`ValueError(\"Shape of array too small ...\")`, which does not name `volume`; convention."),
}
