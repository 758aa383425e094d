"""What every tutorial shares: the size switch, the figures folder and the shared real-data path.

Each tutorial runs as a plain script (``python tutorials/01_neighbourhoods.py``), as a notebook
(``jupytext --to notebook``), or from the tests (``runpy``). Environment:

- ``TUTORIAL_SMALL=1``: the small sizes CI runs (seconds instead of a minute);
- ``TUTORIAL_FIGURES=dir``: where the PNG figures go (default ``tutorials/figures``, the committed
  figures; under ``TUTORIAL_SMALL=1`` a folder in the system's temporary directory instead, so a
  quick run never replaces them: ``TUTORIAL_FIGURES=tutorials/figures`` to write them there anyway).

As a notebook, ``_tutorial`` is found beside the notebook (Jupyter starts the kernel in the
notebook's folder) or through ``PYTHONPATH=tutorials`` from anywhere else.
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import matplotlib

if "ipykernel" not in sys.modules:          # a script or a test: no display, PNG files only
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent
SMALL = os.environ.get("TUTORIAL_SMALL", "").strip().lower() not in ("", "0", "false", "no")
SHARED_DATA = HERE.parent.parent / "shared" / "data"


def pick(full, small):
    """``small`` under ``TUTORIAL_SMALL=1``, ``full`` otherwise."""
    return small if SMALL else full


def figures_dir() -> Path:
    """The folder the figures are written to (created if missing): ``$TUTORIAL_FIGURES``, else
    ``tutorials/figures`` (full sizes) or ``<tmp>/flownet3dpp-tutorial-figures`` (``TUTORIAL_SMALL=1``)."""
    if os.environ.get("TUTORIAL_FIGURES"):
        out = Path(os.environ["TUTORIAL_FIGURES"])
    elif SMALL:
        out = Path(tempfile.gettempdir()) / "flownet3dpp-tutorial-figures"
    else:
        out = HERE / "figures"
    out.mkdir(parents=True, exist_ok=True)
    return out


def save(fig, name: str) -> Path:
    """Write ``fig`` as ``<figures>/<name>.png``; outside a notebook the figure is then closed."""
    path = figures_dir() / f"{name}.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    if "ipykernel" not in sys.modules:
        plt.close(fig)
    return path


def shared_data(*parts: str) -> Path:
    """A path under ``../shared/data`` (the real sensor samples next to the project). When it is
    absent (a clone without them) the tutorial says so and stops cleanly."""
    path = optional_shared_data(*parts)
    if path is None:
        print("This tutorial reads a real sample that is not here; nothing to show.")
        raise SystemExit(0)
    return path


def optional_shared_data(*parts: str) -> Path | None:
    """A path under ``../shared/data``, or None (with a printed note) when it is absent: for a
    tutorial that goes on without that section."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        print(f"The real sample {path} is not here (a clone without the project's data samples): "
              "this section is skipped.")
        return None
    return path


def table(rows: list[tuple], header: tuple) -> str:
    """A small fixed-width text table (what the tutorials print instead of a DataFrame)."""
    cells = [tuple(str(c) for c in header)] + [tuple(f"{c:.4g}" if isinstance(c, float) else str(c)
                                                     for c in r) for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def check_quoted(measured: dict, quoted: dict) -> str:
    """Check the numbers a tutorial's text quotes: ``quoted`` maps a name to ``(value, tolerance)``
    as the text states it, ``measured`` the name to what this run computed. Prints them side by
    side and raises ``AssertionError`` naming every one further than its tolerance from the text."""
    missing = sorted(set(quoted) - set(measured))
    if missing:
        raise ValueError(f"quoted: no measured value for {missing}")
    rows = [(name, float(value), float(tol), float(measured[name]),
             "ok" if abs(float(measured[name]) - value) <= tol else "DIFFERS")
            for name, (value, tol) in quoted.items()]
    text = table(rows, ("quoted", "text says", "+-", "this run", ""))
    print(text)
    off = [f"{name}: the text says {value:g} +- {tol:g}, this run {got:.4g}" for name, value, tol, got, flag in rows
           if flag != "ok"]
    assert not off, "the text and the run disagree: " + "; ".join(off)
    return text
