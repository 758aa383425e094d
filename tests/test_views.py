"""`fast.views`: the interactive 3D views, their traces, their bad input, and what a real browser draws of them.

The browser tests screenshot each page in headless Chromium and look at the pixels: the page has the
window's size, the plot area is not one colour, and each trace's colour is on the screen. They skip
where Chromium is absent (a user's machine), but fail when CI=true (.ci/run installs it).
"""
from __future__ import annotations

import os
import shutil
import subprocess

import numpy as np
import pytest

from fast.views import mesh_view, pair_view, write_mesh_view, write_pair_view

WINDOW = (1200, 900)  # width, height of the screenshots


def _pair(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    pc1 = rng.uniform([-4, -1, 5], [4, 1.5, 20], (n, 3))
    gt = np.tile([0.3, 0.0, -0.8], (n, 1))
    pred = gt + rng.normal(0, 0.1, (n, 3))
    pc2 = pc1[: n - 500] + gt[: n - 500] + rng.normal(0, 0.02, (n - 500, 3))
    mask = rng.random(n) > 0.1
    return pc1, pc2, pred, gt, mask


def test_pair_view_traces():
    pc1, pc2, pred, gt, mask = _pair()
    fig = pair_view(pc1, pc2, pred, gt, mask, title="a pair", max_segments=300)
    names = [t.name for t in fig.data]
    assert [n.split(" (")[0] for n in names] == ["frame 1", "frame 2", "predicted flow", "ground-truth flow"]
    assert names[1] == "frame 2 (2500 points)" and names[2] == f"predicted flow (300 of {mask.sum()} points)"
    assert [t.visible for t in fig.data[2:]] == [True, "legendonly"]    # ground truth: one click away
    seg = fig.data[2]
    x = np.asarray(seg.x, dtype=float)
    assert len(x) == 3 * 300 and np.isnan(x[2::3]).all()               # start, end, gap per segment
    start, end = np.c_[seg.x[0::3], seg.y[0::3], seg.z[0::3]], np.c_[seg.x[1::3], seg.y[1::3], seg.z[1::3]]
    rows = [int(np.flatnonzero((pc1 == s).all(1))[0]) for s in start]  # the points each segment starts at
    assert mask[rows].all()                                              # only points with a ground truth
    np.testing.assert_allclose(end - start, pred[rows])
    err = np.linalg.norm(pred - gt, axis=1)
    np.testing.assert_allclose(np.asarray(seg.line.color)[0::3], err[rows])  # coloured by end-point error
    gts = fig.data[3]
    np.testing.assert_allclose(np.c_[gts.x[1::3], gts.y[1::3], gts.z[1::3]] - start, gt[rows])
    assert fig.layout.scene.aspectmode == "data"                        # equal scale on the three axes
    assert f"EPE {err[mask].mean():.3f} m" in fig.layout.title.text


def test_pair_view_draws_every_point_up_to_its_limit():
    pc1, pc2, pred, gt, _ = _pair(n=800)
    fig = pair_view(pc1, pc2, pred, gt)
    assert len(fig.data[0].x) == 800 and len(fig.data[2].x) == 3 * 800


@pytest.mark.parametrize("change, match", [
    (dict(pc1=np.zeros((5, 2))), "pc1 must have shape"),
    (dict(flow_pred=np.zeros((4, 3))), "flow_pred .* must have pc1's shape"),
    (dict(pc2=np.full((5, 3), np.nan)), "pc2 holds non-finite"),
    (dict(mask=np.ones(4, bool)), r"mask must have shape \(5,\)"),
    (dict(max_segments=0), "max_segments"),
])
def test_pair_view_bad_input(change, match, tmp_path):
    args = dict(pc1=np.zeros((5, 3)), pc2=np.ones((6, 3)), flow_pred=np.zeros((5, 3)), flow_gt=np.zeros((5, 3)))
    args.update(change)
    with pytest.raises(ValueError, match=match):
        write_pair_view(tmp_path / "v.html", **args)
    assert not list(tmp_path.iterdir())                                  # nothing written


def _box():
    import trimesh

    box = trimesh.creation.box((0.3, 0.2, 0.1))
    return np.asarray(box.vertices) + [0, 0, 0.8], np.asarray(box.faces)


def test_mesh_view_colours():
    verts, faces = _box()
    colours = np.zeros((len(verts), 4), np.uint8)
    colours[:, 0], colours[:, 3] = np.arange(len(verts)) * 20, 255
    fig = mesh_view(verts, faces, colours, "box", scale=("viridis_r", 0.0, 5.0, "error (mm)"))
    mesh = fig.data[0]
    assert list(mesh.vertexcolor[:2]) == ["#000000", "#140000"]
    np.testing.assert_array_equal(np.c_[mesh.i, mesh.j, mesh.k], faces)
    assert fig.data[1].marker.cmax == 5.0                                # the colour bar's scale
    grey = mesh_view(verts, faces).data[0]
    assert grey.vertexcolor is None and grey.color == "#b0b0b0"
    floats = mesh_view(verts, faces, np.full((len(verts), 3), 0.5)).data[0]
    assert floats.vertexcolor[0] == "#808080"                            # floats 0-1 scaled to 0-255


@pytest.mark.parametrize("faces, colours, match", [
    (np.array([[0, 1, 8]]), None, "outside 0..7"),
    (np.array([[0.0, 1.0, 2.0]]), None, "integer"),
    (np.array([[0, 1, 2]]), np.zeros((7, 3)), r"colours must have shape \(8, 3\)"),
])
def test_mesh_view_bad_input(faces, colours, match, tmp_path):
    with pytest.raises(ValueError, match=match):
        write_mesh_view(tmp_path / "m.html", _box()[0], faces, colours)
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------------------------
# a real browser


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        msg = "chromium not found (apt-get install chromium)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg + " but CI=true: .ci/run installs it")
        pytest.skip(msg)
    return exe


def screenshot(page, png, tmp_path) -> np.ndarray:
    """`page` as headless Chromium draws it in a WINDOW-sized window, as an (H, W, 3) uint8 array."""
    from PIL import Image

    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}",
           f"--screenshot={png}", f"--window-size={WINDOW[0]},{WINDOW[1]}",
           "--virtual-time-budget=15000",        # plotly draws after load: let the page's clock run on first
           page.resolve().as_uri()]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0 and png.exists(), run.stderr[-2000:]
    with Image.open(png) as im:
        return np.asarray(im.convert("RGB"))


def plot_area(shot: np.ndarray) -> np.ndarray:
    """The middle of the page, where the scene is (below the title and legend, left of the colour bar)."""
    h, w = shot.shape[:2]
    return shot[int(0.25 * h):int(0.75 * h), int(0.1 * w):int(0.85 * w)]


def has_colour(pixels: np.ndarray, rgb, tol: int = 40) -> float:
    """The share of `pixels` within `tol` of `rgb` on every channel."""
    return float((np.abs(pixels.astype(int) - np.asarray(rgb)).max(axis=-1) <= tol).mean())


def test_chromium_sees_an_empty_page_as_empty(tmp_path):
    """The control: a page with no plot fails the checks the views pass."""
    page = tmp_path / "blank.html"
    page.write_text("<html><body style='background:white'></body></html>")
    area = plot_area(screenshot(page, tmp_path / "blank.png", tmp_path))
    assert len(np.unique(area.reshape(-1, 3), axis=0)) == 1


def test_pair_view_in_chromium(tmp_path):
    pc1, pc2, pred, gt, mask = _pair(n=4000)
    page = write_pair_view(tmp_path / "pair.html", pc1, pc2, pred, gt, mask, title="a pair")
    text = page.read_text()
    assert "<script" in text and "plotly" in text.lower() and "src=\"http" not in text  # self-contained
    shot = screenshot(page, tmp_path / "pair.png", tmp_path)
    assert shot.shape == (WINDOW[1], WINDOW[0], 3)
    area = plot_area(shot)
    assert len(np.unique(area.reshape(-1, 3), axis=0)) > 50             # not one colour: something drawn
    assert (area.min(axis=-1) < 200).mean() > 0.01                      # and not only faint grid lines
    assert has_colour(area, (31, 119, 180)) > 1e-4                      # frame 1's blue
    assert has_colour(area, (214, 39, 40)) > 1e-4                       # frame 2's red


def test_mesh_view_in_chromium(tmp_path):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    verts = np.asarray(sphere.vertices) + [0, 0, 0.8]
    colours = np.tile([230, 140, 20], (len(verts), 1)).astype(np.uint8)  # orange everywhere
    page = write_mesh_view(tmp_path / "mesh.html", verts, np.asarray(sphere.faces), colours, "a sphere")
    area = plot_area(screenshot(page, tmp_path / "mesh.png", tmp_path))
    orange = has_colour(area, (230, 140, 20), tol=90)                    # shaded: lighter and darker oranges
    assert orange > 0.02, orange
