"""The specification lives in the repository: no file cites a document a clone does not have, and every
section of docs/SPECIFICATION.md that a file cites by name exists."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "docs" / "SPECIFICATION.md"
OUTSIDE = re.compile(r"\b(SPEC|NOTES|STYLE)\.md\b")
CITATION = re.compile(r"docs/SPECIFICATION\.md,\s+[\"*]?([A-Z][A-Za-z0-9 ]*[A-Za-z0-9])[\"*]?[).,:;\s]")


def _tracked_text_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    files = [ROOT / name for name in out.splitlines() if name.endswith((".py", ".md", ".toml", ".txt", ".cfg"))]
    return [f for f in files if f.is_file()]


def test_no_file_cites_a_document_outside_the_repository():
    bad = []
    for f in _tracked_text_files():
        for n, line in enumerate(f.read_text(errors="replace").splitlines(), 1):
            if OUTSIDE.search(line):
                bad.append(f"{f.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not bad, "cite docs/SPECIFICATION.md instead:\n" + "\n".join(bad)


def test_cited_sections_exist():
    headings = [line.lstrip("#").strip() for line in SPEC.read_text().splitlines() if line.startswith("## ")]
    missing = []
    for f in _tracked_text_files():
        text = re.sub(r"\s+", " ", f.read_text(errors="replace"))
        for name in CITATION.findall(text):
            if not any(name.lower() in h.lower() for h in headings):
                missing.append(f"{f.relative_to(ROOT)}: {name!r}")
    assert not missing, f"sections not in docs/SPECIFICATION.md ({headings}):\n" + "\n".join(missing)
