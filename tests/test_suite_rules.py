"""Rules that keep every test file runnable alone (`pytest FILE` as well as `python -m pytest FILE`).

* nothing imports `tests` as a package, nor `conftest` as a module (the console script does not put
  the repository root on sys.path, and a second import of conftest is a second copy of it): fixtures
  come from conftest as fixtures (`shared_data`), helpers from plain modules (`recon_scenes`, `inputs`);
* no `pytest.importorskip` of this repository's own packages: a broken import of ours must fail, not
  skip (importorskip is for optional third-party libraries).
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted(p for p in [*(ROOT / "tests").glob("*.py"), *(ROOT / "conformance").rglob("*.py")]
               if p != Path(__file__).resolve())     # this file spells the patterns out
OURS = ("fast", "reference", "conformance", "benchmarks", "tests", "tutorials")

IMPORTS_TESTS = re.compile(r"^\s*(?:from\s+(?:tests|conftest)\b|import\s+(?:tests|conftest)\b)", re.M)
SKIPS_OURS = re.compile(rf"importorskip\(\s*['\"](?:{'|'.join(OURS)})\b")


@pytest.mark.parametrize("rule, pattern", [("imports tests. or conftest", IMPORTS_TESTS),
                                           ("importorskip of our own module", SKIPS_OURS)])
def test_no_test_file_breaks_running_alone(rule, pattern):
    offenders = [f"{path.relative_to(ROOT)}:{path.read_text()[:m.start()].count(chr(10)) + 1}"
                 for path in FILES for m in pattern.finditer(path.read_text())]
    assert not offenders, f"{rule}: {offenders}"


def test_the_rules_see_what_they_forbid():
    assert IMPORTS_TESTS.search("from tests.conftest import shared_data_path")
    assert IMPORTS_TESTS.search("    from conftest import shared_data_path")
    assert IMPORTS_TESTS.search("import tests.recon_scenes")
    assert not IMPORTS_TESTS.search("from testsuite import x\nfrom conformance.bad_inputs import naming")
    assert SKIPS_OURS.search('pytest.importorskip("conformance.broken_ports.x")')
    assert SKIPS_OURS.search("pytest.importorskip('fast.models')")
    assert not SKIPS_OURS.search('pytest.importorskip("open3d")') and not SKIPS_OURS.search('importorskip("fastapi")')
