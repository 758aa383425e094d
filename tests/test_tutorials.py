"""The tutorials run top to bottom as notebooks (small sizes) and compute the numbers their prose states.

Each tutorial is converted by jupytext and executed as a notebook by nbclient in a fresh kernel (the
``docs`` extra), under ``TUTORIAL_SMALL=1``, with ``TUTORIAL_FIGURES`` set to a temporary folder and
the working directory another empty one (nothing may depend on where it is run from); a last cell
added by the test pickles the variables the notebook left behind. The test then checks them (the
worked examples' hand-computed values, the comparisons the prose draws) and that its figures are
real PNG files. Without the ``docs`` extra (outside CI, where it is installed) the tutorials run as
scripts with `runpy` instead, and the notebook check skips.
"""
from __future__ import annotations

import math
import os
import pickle
import re
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = ROOT / "tutorials"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CELL_TIMEOUT_S = 900

# the notebook's last cell (added by the test): every picklable global, pickled one by one
DUMP_CELL = """\
import pickle as _pickle
_kept = {}
for _name, _value in list(globals().items()):
    if _name.startswith("_") or _name in ("In", "Out", "exit", "quit", "get_ipython"):
        continue
    try:
        _kept[_name] = _pickle.dumps(_value)
    except Exception:
        pass
with open(DUMP_PATH, "wb") as _f:
    _pickle.dump(_kept, _f)
"""


def _docs_extra() -> bool:
    """Whether the ``docs`` extra (jupytext, nbclient, ipykernel) is installed; under CI=true it must be."""
    try:
        import ipykernel  # noqa: F401
        import jupytext  # noqa: F401
        import nbclient  # noqa: F401
        import nbformat  # noqa: F401
    except ImportError as e:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"the docs extra is not installed ({e}), but CI=true: .ci/run installs it")
        return False
    return True


def run_notebook(path: Path, tmp_path: Path, monkeypatch) -> dict:
    """Convert `path` with jupytext, execute it with nbclient in a fresh kernel whose working directory
    is an empty folder, and return the globals it left behind (those that pickle)."""
    import jupytext
    import nbformat
    from nbclient import NotebookClient

    nb = jupytext.read(path)
    dump = tmp_path / "namespace.pickle"
    nb.cells.append(nbformat.v4.new_code_cell(DUMP_CELL.replace("DUMP_PATH", repr(str(dump)))))
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(TUTORIALS), str(ROOT),
                                                                    os.environ.get("PYTHONPATH")])))
    NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                   resources={"metadata": {"path": str(cwd)}}).execute()
    assert not any(cwd.iterdir()), f"{path.name} wrote into the working directory: {sorted(cwd.iterdir())}"
    ns = {}
    for name, blob in pickle.loads(dump.read_bytes()).items():
        try:
            ns[name] = pickle.loads(blob)
        except Exception:      # a value of a class the notebook defined: not needed by the checks
            pass
    return ns


def run_tutorial(name: str, tmp_path: Path, monkeypatch) -> dict:
    """Run ``tutorials/<name>`` with the small sizes, as a notebook (as a script without the docs
    extra); return its namespace."""
    monkeypatch.setenv("TUTORIAL_SMALL", "1")
    monkeypatch.setenv("TUTORIAL_FIGURES", str(tmp_path))
    if _docs_extra():
        return run_notebook(TUTORIALS / name, tmp_path, monkeypatch)
    monkeypatch.syspath_prepend(str(TUTORIALS))
    monkeypatch.delitem(sys.modules, "_tutorial", raising=False)   # re-read TUTORIAL_SMALL
    threads = torch.get_num_threads()             # fast.train sets its own; keep the suite's
    try:
        return runpy.run_path(str(TUTORIALS / name), run_name="__main__")
    finally:
        torch.set_num_threads(threads)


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
    if not _docs_extra():
        pytest.skip("the docs extra (jupytext) is not installed: pip install -e '.[docs]'")
    import jupytext

    for f in files:
        nb = jupytext.read(f)
        assert sum(c.cell_type == "markdown" for c in nb.cells) >= 3, f.name
        assert nb.metadata["kernelspec"]["name"] == "python3", f.name


def test_small_runs_never_write_the_committed_figures(monkeypatch):
    monkeypatch.delenv("TUTORIAL_FIGURES", raising=False)
    monkeypatch.syspath_prepend(str(TUTORIALS))
    for small, committed in (("1", False), ("", True)):
        monkeypatch.setenv("TUTORIAL_SMALL", small)
        monkeypatch.delitem(sys.modules, "_tutorial", raising=False)   # re-read TUTORIAL_SMALL
        import _tutorial
        assert (_tutorial.figures_dir().resolve() == (TUTORIALS / "figures").resolve()) is committed, small
    monkeypatch.delitem(sys.modules, "_tutorial", raising=False)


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


def test_02_flownet3d_layers(tmp_path, monkeypatch):
    ns = run_tutorial("02_flownet3d_layers.py", tmp_path, monkeypatch)
    r, c = ns["results"], ns["config"]
    rows = {name: (points, channels) for name, points, channels in r["rows"]}
    assert rows["sa1, frame 1"] == (f"{c.sa_npoints[0]} points", c.sa_mlps[0][-1])
    assert rows["sa2, frame 2 (same weights)"] == (f"{c.sa_npoints[1]} points", c.sa_mlps[1][-1])
    assert rows["flow embedding"] == (f"{c.sa_npoints[1]} points", c.embedding_mlp[-1])
    assert rows["sa4"] == (f"{c.sa_npoints[3]} points", c.sa_mlps[3][-1])
    assert rows["set upconv 3 (2 -> 1)"] == (f"{c.sa_npoints[0]} points", c.upconv_mlp2s[2][-1])
    assert rows["head"] == (f"{ns['n_points']} points", 3)
    assert r["flow_shape"] == [ns["n_points"], 3]
    assert r["diff_layers"] == 0.0                            # the layers chained are flownet3d_forward
    assert r["diff_fast"] < 1e-10                             # and the torch model, in float64
    assert r["diff_shift"] < 1e-10                            # translation does not change the flow
    assert r["n_weights"] == sum(p.numel() for p in ns["model"].parameters())
    assert_figures(tmp_path, "02_levels.png")


def test_05_training(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))   # the normals cache stays here
    monkeypatch.setenv("TUTORIAL_RUNS", str(tmp_path / "runs"))
    ns = run_tutorial("05_training.py", tmp_path, monkeypatch)
    r = ns["results"]
    epochs = r["sizes"]["epochs"]
    for unit in (1.0, 0.1):                                   # the same network in metres and decimetres
        h = r["history"][unit]
        assert [row["epoch"] for row in h] == list(range(1, epochs + 1))
        csv_rows = r["csv_rows"][unit]
        assert len(csv_rows) == epochs
        for row, logged in zip(h, csv_rows):                  # metrics.csv holds what train returned
            assert float(logged["val_epe"]) == pytest.approx(row["val_epe"], rel=1e-6)
            assert float(logged["train_loss"]) == pytest.approx(row["train_loss"], rel=1e-6)
        assert all(math.isfinite(row["train_loss"]) and row["val_epe"] > 0 for row in h)
    for a, b in zip(r["history"][1.0], r["history"][0.1]):
        assert a["val_epe_zero"] == b["val_epe_zero"]         # the same held-out pairs
        assert a["val_epe"] != b["val_epe"]                   # the unit changes what the network does
    assert r["sizes"]["loss"] == "l2+pp+cos" and r["sizes"]["input"] == "xyz"
    assert r["sum_gap"] < 1e-5                                # total = L2 + 1.3 L_pp + 0.9 L_cos
    assert r["ref_total"] == pytest.approx(r["fast_total"], rel=1e-4)   # fast.losses == reference, one pair
    assert 0 < r["ref_metrics"]["epe"] < 100 and 0 <= r["ref_metrics"]["acc10"] <= 1
    assert_figures(tmp_path, "05_training_curves.png")


def test_06_icp(tmp_path, monkeypatch, shared_data):
    shared_data("7scenes", "frame-000002.depth.png")
    ns = run_tutorial("06_icp.py", tmp_path, monkeypatch)
    r = ns["results"]
    assert r["start"][0] == pytest.approx(4.0, abs=1e-6) and r["start"][1] > 70   # started far off
    assert r["rot_err"] < 0.1 and r["trans_err"] < 3.0        # back to the ground truth (deg, mm)
    assert r["fitness"] > 0.95 and r["median_residual_mm"] < 5.0
    assert r["chain_gap"] < 1e-12                             # n chained single steps == one call
    if r["open3d_gap"] is not None:
        assert r["open3d_gap"][0] < 1e-3 and r["open3d_gap"][1] < 0.01
    assert_figures(tmp_path, "06_icp.png")


def test_07_tsdf_raycast(tmp_path, monkeypatch, shared_data):
    shared_data("snoopy", "snoopy_depth_000050.png")
    ns = run_tutorial("07_tsdf_raycast.py", tmp_path, monkeypatch)
    r = ns["results"]
    assert r["weights"] == [0.0, 1.0]                         # one frame: weight 1 where observed
    assert -1.0 <= r["tsdf_range"][0] < 0 < r["tsdf_range"][1] <= 1.0
    assert abs(r["z_cross"] - r["d0"]) < 0.5 * r["voxel"]     # the zero crossing is the measured depth
    assert r["profile_front"] == 1.0 and r["profile_back_weight"] == 0.0
    assert r["hits"] > 0.7 * r["object_pixels"]
    assert r["median_dist"] < 0.5 * r["voxel"]                # ray cast lands on the measured surface
    assert r["median_normal_deg"] < 25.0
    assert r["hits_side"] > 0.5 * r["hits"]
    assert_figures(tmp_path, "07_tsdf_raycast.png", "07_tsdf_profile.png")


def test_08_flow_integrator_refinement(tmp_path, monkeypatch):
    ns = run_tutorial("08_flow_integrator_refinement.py", tmp_path, monkeypatch)
    r = ns["results"]
    e = r["energy"]
    for curve in e.values():
        assert len(curve) == ns["iterations"] + 1
    for name in ("no flow", "flow with error"):               # Eq. 7 lowers Eq. 6 where the flow left work
        assert e[name][-1] < 0.9 * e[name][0], name
    assert e["exact flow"][0] < e["flow with error"][0] < e["no flow"][0]     # the flow starts it lower
    assert r["chain_gap"] == 0.0
    assert r["slope_fd"] < 0 and r["slope_eq8"] < 0           # -E' is a descent direction
    assert 0.5 < r["slope_fd"] / r["slope_eq8"] < 2.0
    err = r["errors"]
    assert err["exact flow|before"] < err["no flow|before"]
    assert err["no flow|after"] < 0.5 * err["no flow|before"]      # a strong descent from no flow
    assert err["flow with error|after"] < err["flow with error|before"]
    assert_figures(tmp_path, "08_refinement.png")


def test_09_dynamic_reconstruction(tmp_path, monkeypatch):
    ns = run_tutorial("09_dynamic_reconstruction.py", tmp_path, monkeypatch)
    r = ns["results"]
    mean = {name: e["mean"] for name, e in r["errors"].items()}
    assert mean["ground-truth flow"] < mean["rigid only"] and mean["ground-truth flow"] < mean["KillingFusion"]
    assert mean["ground-truth flow"] < ns["config"].voxel_size   # sub-voxel on average
    assert mean["KillingFusion"] > mean["rigid only"]         # what the text says of the small run
    for before, after in r["energy"]["ground-truth flow"]:
        assert after < before                                 # the refinement lowers Eq. 6 every frame
    assert all(len(v) == r["n_frames"] - 1 for v in r["icp_rmse"].values())
    assert all(rmse < 0.005 for v in r["icp_rmse"].values() for rmse in v)
    assert_figures(tmp_path, "09_error_meshes.png")


def test_10_flownet3d_vs_flownet3dpp(tmp_path, monkeypatch, shared_data):
    shared_data("kitti_sf2015", "disp_occ_0", "000002_10.png")
    ns = run_tutorial("10_flownet3d_vs_flownet3dpp.py", tmp_path, monkeypatch)
    r = ns["results"]
    zero = r["synthetic"]["zero flow"]["flownet3d"]["epe"]
    for label in ("FlowNet3D", "FlowNet3D++"):
        m = r["synthetic"][label]
        assert m["flownet3d"]["epe"] < 0.8 * zero             # both shipped models beat zero flow
        assert m["flownet3d"]["epe"] == m["hpl"]["epe"]       # EPE does not depend on the protocol
        assert r["kitti"][label]["epe"] < r["kitti"]["zero flow"]["epe"]
    assert r["parity"] < 1e-9                                 # fast.metrics == reference.metrics
    a = r["ablation"]
    assert a["epe_l2pp"] < a["epe_l2"] < a["epe_l2ppcos"]     # the reading the prose gives
    assert a["welch_t_ppcos_vs_l2"] > 2.5
    assert r["recon_order"] is True
    assert r["n_pairs"] == 16
    assert_figures(tmp_path, "10_flow_pictures.png", "10_ablation.png")
