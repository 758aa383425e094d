"""Writing a results file whose hand-written part survives regeneration.

A results file is what its benchmark measured, followed (optionally) by sections written by hand
from a `## Findings` heading on: what a person concluded from the numbers, experiments tried beside
the script, negative results. Regenerating the file replaces the measured part and keeps those.
"""
from __future__ import annotations

import os
import platform
from pathlib import Path

HAND_WRITTEN = "## Findings"  # from this heading on, a results file is written by hand and kept


def write_keeping_findings(path: Path, lines: list[str]) -> None:
    """Write `lines` to `path`, followed by what `path` held from its `## Findings` heading on."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    old = path.read_text() if path.exists() else ""
    kept = old[old.index(HAND_WRITTEN):] if HAND_WRITTEN in old else ""
    path.write_text("\n".join(lines) + ("\n" + kept if kept else ""))


def machine() -> str:
    """The CPU model, logical CPUs, Python and torch versions, for a results file's machine line."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import torch
    return f"{cpu}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}, torch {torch.__version__}"
