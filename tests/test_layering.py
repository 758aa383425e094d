"""The layering of the README, "Layout", checked in fresh interpreters.

`reference/` imports neither torch nor `fast`; the plain tables `fast` reads from it
(`reference.flownet3d_config`: `FlowNet3DConfig` and the weight-file format; `reference.pipeline_config`:
`PipelineConfig`) pull NumPy alone, so reading them loads none of the reference's SciPy, scikit-image or
trimesh code; and `fast` reads nothing else of `reference`. Each check is a subprocess: this test
process has long imported everything.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = "{'scipy', 'skimage', 'trimesh', 'torch'}"


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("module", ["reference.flownet3d_config", "reference.pipeline_config"])
def test_the_shared_tables_import_numpy_alone(module):
    proc = _python(f"import {module}, sys; loaded = {HEAVY} & set(sys.modules); assert not loaded, sorted(loaded)")
    assert proc.returncode == 0, f"import {module} pulled heavy modules:\n{proc.stderr}"


def test_the_reference_imports_neither_torch_nor_fast():
    proc = _python("import reference, sys; [getattr(reference, n) for n in reference.__all__]; "
                   "bad = sorted(m for m in sys.modules if m == 'torch' or m == 'fast' or m.startswith('fast.')); "
                   "assert not bad, bad")
    assert proc.returncode == 0, proc.stderr


def test_fast_reads_only_the_plain_tables_of_the_reference():
    allowed = "{'reference', 'reference._checks', 'reference.flownet3d_config', 'reference.pipeline_config'}"
    proc = _python("import fast, fast.pipeline, fast.inference, fast.evaluate, fast.train, fast.reconstruct, sys; "
                   f"extra = sorted(m for m in sys.modules if m.split('.')[0] == 'reference' and m not in {allowed}); "
                   "assert not extra, extra")
    assert proc.returncode == 0, f"fast imported more of reference than its tables:\n{proc.stderr}"


def test_the_lazy_package_still_exposes_every_name():
    import reference
    for name in reference.__all__:
        assert callable(getattr(reference, name)), name
    with pytest.raises(AttributeError, match="no_such_function"):
        reference.no_such_function  # noqa: B018
