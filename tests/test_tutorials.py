"""The tutorials run top to bottom (small sizes) and compute the numbers their prose states.

Each tutorial is run in-process with `runpy` under ``TUTORIAL_SMALL=1`` and ``TUTORIAL_FIGURES`` set
to a temporary folder; the test then checks the variables it left behind (the worked examples'
hand-computed values, the comparisons the prose draws) and that its figures are real PNG files.
"""
from __future__ import annotations

import math
import re
import runpy
from pathlib import Path

import numpy as np
import pytest

TUTORIALS = Path(__file__).resolve().parents[1] / "tutorials"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run_tutorial(name: str, tmp_path: Path, monkeypatch) -> dict:
    """Run ``tutorials/<name>`` as ``__main__`` with the small sizes; return its namespace."""
    monkeypatch.setenv("TUTORIAL_SMALL", "1")
    monkeypatch.setenv("TUTORIAL_FIGURES", str(tmp_path))
    monkeypatch.syspath_prepend(str(TUTORIALS))
    monkeypatch.delitem(__import__("sys").modules, "_tutorial", raising=False)   # re-read SMALL
    ns = runpy.run_path(str(TUTORIALS / name), run_name="__main__")
    return ns


def figures(tmp_path: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(tmp_path.glob("*.png"))}


def assert_figures(tmp_path: Path, *names: str) -> None:
    got = figures(tmp_path)
    for name in names:
        assert name in got, f"{name} not written; got {sorted(got)}"
        assert got[name].startswith(PNG_MAGIC) and len(got[name]) > 5000, f"{name} is not a real PNG figure"


# ---------------------------------------------------------------------------------------------
def test_every_tutorial_is_jupytext_percent_with_prose():
    files = sorted(TUTORIALS.glob("[0-9][0-9]_*.py"))
    assert files, "no tutorials found"
    for f in files:
        text = f.read_text()
        assert "format_name: percent" in text, f"{f.name}: no jupytext percent header"
        assert text.count("# %% [markdown]") >= 3, f"{f.name}: too little prose"
        assert re.search(r"\$\$.+\$\$", text, re.S), f"{f.name}: no displayed equation"
        assert "from reference" in text, f"{f.name}: does not use reference/"
    try:
        import jupytext
    except ImportError:                        # a docs extra, not a test dependency
        return
    for f in files:
        nb = jupytext.read(f)
        assert sum(c.cell_type == "markdown" for c in nb.cells) >= 3, f.name


def test_01_neighbourhoods(tmp_path, monkeypatch):
    ns = run_tutorial("01_neighbourhoods.py", tmp_path, monkeypatch)
    r = ns["results"]
    assert r["fps_line"] == [0, 4, 3, 1, 2]                  # the order the prose derives by hand
    assert r["ball_line"] == [[1, 2, 3, 1, 1], [3, 3, 3, 3, 3], [1, 2, 3, 1, 1]]
    assert r["ball_strict"] == [2, 2, 2]
    assert r["knn_idx"] == [1, 2, 0]
    assert math.isclose(r["f_interp"], (4 * 1 + 4 * 2) / (8 + 1 / 2.25), rel_tol=1e-12)
    assert r["cover_fps"] < 0.6 * r["cover_rand"]            # FPS covers the uneven cloud better
    # every kept neighbour lies strictly inside its ball
    assert np.linalg.norm(ns["grouped"], axis=-1).max() < ns["radius"]
    assert_figures(tmp_path, "01_neighbourhoods.png")


def test_03_losses(tmp_path, monkeypatch):
    ns = run_tutorial("03_losses.py", tmp_path, monkeypatch)
    r = ns["results"]
    l2_0, cos_0, comb_0 = r["two"]["v0"]
    l2_1, cos_1, comb_1 = r["two"]["v1"]
    assert math.isclose(l2_0, 0.5) and math.isclose(l2_1, 0.5)
    assert cos_0 == pytest.approx(0.0, abs=1e-15)
    assert cos_1 == pytest.approx(1 - 1 / math.sqrt(1.25), rel=1e-12)
    assert comb_1 > comb_0                                    # v1 is penalised more (paper Fig. 3)
    assert abs(r["cos_grad_dot_v"]) < 1e-12                   # the cosine gradient only turns v
    assert r["max_excess"] == pytest.approx(1 - math.cos(math.radians(30)), rel=1e-3)
    assert r["max_angle"] == pytest.approx(30.0, abs=2.0)
    assert r["pp_above"] == pytest.approx(0.01, rel=1e-9)
    assert r["pp_on"] == pytest.approx(0.0, abs=1e-20)
    t = r["terms"]
    assert t["tangential error"][0] == pytest.approx(t["normal error"][0], rel=1e-9)   # equal L2
    assert t["normal error"][1] == pytest.approx(r["sigma"] ** 2, rel=0.3)             # L_pp ~ sigma^2
    assert t["tangential error"][1] < 0.1 * t["normal error"][1]                       # L_pp blind to sliding
    assert t["ground truth"][0] == 0.0 and t["ground truth"][1] < 0.05 * r["sigma"] ** 2
    assert_figures(tmp_path, "03_fig3_contours.png", "03_terms_on_sphere.png")


def test_04_metrics(tmp_path, monkeypatch):
    ns = run_tutorial("04_metrics.py", tmp_path, monkeypatch)
    r = ns["results"]
    assert r["m4"] == pytest.approx({"epe": 0.1475, "acc05": 0.5, "acc10": 0.75, "ade_deg": 0.0, "outliers": 0.25})
    a, b = r["m_a"], r["m_b"]
    for key in ("epe", "acc05", "acc10", "outliers"):         # identical on everything but the angle
        assert a[key] == pytest.approx(b[key], rel=1e-12), key
    assert a["epe"] == pytest.approx(0.08, rel=1e-12)
    assert 0.0 < a["acc05"] < 1.0 and 0.0 < a["outliers"] < 1.0   # the thresholds are exercised
    assert a["ade_deg"] == pytest.approx(0.0, abs=1e-5)
    assert b["ade_deg"] == pytest.approx(r["ade_b_closed_form"], rel=1e-9)
    assert b["ade_deg"] > 5.0
    assert r["mean_angle_b"] < b["ade_deg"]                    # Jensen: ADE >= the mean angle
    assert (r["acc_fn3d"], r["acc_hpl"]) == (1.0, 0.0)
    assert_figures(tmp_path, "04_equal_epe_different_angle.png")
