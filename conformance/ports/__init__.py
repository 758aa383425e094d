"""Real libraries as ports: one adapter module per library, each exposing the protocol's names
(`conformance.spec.FUNCTIONS`) over that library and nothing of this project's.

An adapter translates conventions only (argument order, units, index bases, voxel-corner vs
voxel-centre origins, output layout) and never results: no validation, no re-ranking, no fix-ups.
Each translation is stated in the adapter's docstring with the library documentation it follows.
What an adapter cannot express in the library (a parameter the library lacks) raises
`NotImplementedError` saying so, which the suite reports as a failure of that case.

`python -m conformance.ports.report` runs `pytest conformance/` once per adapter and writes
`conformance/results/ports.md`; `PORTS` below is the list it runs, with the distribution that
provides each library (the `ports` extra of pyproject.toml installs them).
"""
from __future__ import annotations

#: adapter module (under conformance.ports) -> (library as the table names it, PyPI distribution)
PORTS: dict[str, tuple[str, str]] = {
    "open3d_port": ("Open3D", "open3d"),
    "scipy_port": ("SciPy", "scipy"),
    "pykdtree_port": ("pykdtree", "pykdtree"),
    "sklearn_port": ("scikit-learn", "scikit-learn"),
    "fpsample_port": ("fpsample", "fpsample"),
    "pcu_port": ("point-cloud-utils", "point-cloud-utils"),
    "trimesh_port": ("trimesh", "trimesh"),
    "skimage_port": ("scikit-image", "scikit-image"),
    "pymcubes_port": ("PyMCubes", "pymcubes"),
    "numpy_port": ("NumPy", "numpy"),
}
