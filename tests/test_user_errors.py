"""User errors and faults, table-driven: each case states its exact outcome (conformance/PROTOCOL.md,
"User errors, run folders, numbers").

* library: a `ValueError` naming the argument (and, for a coordinate too large for its dtype, the bound),
  the same in `reference` and `fast`;
* data files: a `ValueError` (`fast._files.FileError` for an unreadable file) naming the file;
* every CLI (run in-process through its `main(argv)`): exit status 2 and exactly one line on stderr,
  ``<prog>: error: ...`` naming the argument or file, no traceback;
* faults (kill mid-write, kill mid-epoch, full disk, read-only target, a second process on a run
  folder): nothing lost, the earlier file or folder intact, no temporary file left in the way.
"""
from __future__ import annotations

import builtins
import errno
import io
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

import fast
import reference
from conformance.bad_inputs import naming
from fast import _files
from fast.data import datasets, frames, prepare_kitti, sequences, synthetic
from fast.data import io as fio
from fast.checkpoint import load_checkpoint
from fast.evaluate import main as evaluate_main
from fast.reconstruct import main as reconstruct_main
from fast.train import train
from fast.train import main as train_main
from fast.training.config import TrainConfig
from fast.training.model import build_model
from fast.training.rng import rng_state
from fast.training.runs import Position, open_run_folder
from fast.training.runs import checkpoint_record as checkpoint

ROOT = Path(__file__).resolve().parents[1]
N_FILE = 300


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


# ----------------------------------------------------------------------------------------------
# helpers


def cli(main, argv, capsys) -> tuple[int, str]:
    """Run a CLI's `main(argv)` in-process: (exit status, stderr)."""
    try:
        code = main([str(a) for a in argv])
        code = code if isinstance(code, int) else 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    return code, capsys.readouterr().err


def assert_user_error(main, argv, capsys, *words) -> str:
    """Exit status 2, one line on stderr holding every word, no traceback."""
    code, err = cli(main, argv, capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    assert ": error: " in lines[0], err
    for w in words:
        assert str(w) in lines[0], (w, lines[0])
    return lines[0]


def write_ft3d(folder: Path, count: int, seed: int, n: int = N_FILE) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(count):
        pts = rng.uniform([-3, -2, 4], [3, 2, 8], size=(n, 3))
        moved = pts + rng.uniform(-0.3, 0.3, size=3)
        np.savez(folder / f"{i:06d}.npz", points1=pts.astype(np.float32), points2=rng.permutation(moved).astype(np.float32),
                 color1=rng.uniform(size=(n, 3)).astype(np.float32), color2=rng.uniform(size=(n, 3)).astype(np.float32),
                 flow=(moved - pts).astype(np.float32), valid_mask1=rng.uniform(size=n) < 0.9)
    return folder


def truncate(path: Path, keep: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: max(1, int(len(data) * keep))])
    return path


def tiny_args(data, runs, *extra) -> list[str]:
    return ["--data", str(data), "--npoints", "256", "--sa-npoints", "64", "32", "16", "8", "--embedding-k", "16",
            "--batch-size", "4", "--workers", "0", "--threads", "1", "--runs-dir", str(runs), "--no-progress",
            "--input", "xyz", "--loss", "l2", *extra]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` (bar the lock file) by relative path: what 'nothing lost' compares."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != ".lock"}


def temporaries(folder: Path) -> list[Path]:
    return [p for p in Path(folder).rglob(".*") if ".tmp-" in p.name or ".old-" in p.name]


# ----------------------------------------------------------------------------------------------
# shared inputs (module scope: built once)


@pytest.fixture(scope="module")
def ft3d(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ft3d")
    write_ft3d(root / "train", 8, seed=1)
    write_ft3d(root / "test", 3, seed=2)
    return root


@pytest.fixture(scope="module")
def ckpt_file(tmp_path_factory) -> Path:
    """A checkpoint as fast.train writes it (initial weights: no training needed to test the readers)."""
    folder = tmp_path_factory.mktemp("ckpt")
    cfg = TrainConfig(data=str(folder), npoints=256, sa_npoints=(64, 32, 16, 8), embedding_k=16, batch_size=4,
                      workers=0, threads=1, input="xyz", loss="l2", epochs=1)
    torch.manual_seed(0)
    model, optimizer, scheduler = build_model(cfg, torch.device("cpu"))
    path = folder / "best.pt"
    _files.save_torch(checkpoint(cfg, model, optimizer, scheduler, Position(), {}, [rng_state()]), path)
    return path


@pytest.fixture(scope="module")
def runs(ft3d, tmp_path_factory) -> dict[str, Path]:
    """A finished one-epoch run, and a dry run, of the tiny configuration."""
    folder = tmp_path_factory.mktemp("runs")
    old = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(folder / "cache")
    try:
        done = train_main(tiny_args(ft3d, folder, "--name", "done", "--epochs", "1")).run_dir
        dry = train_main(tiny_args(ft3d, folder, "--dry-run", "--name", "tiny")).run_dir
    finally:
        if old is None:
            os.environ.pop("XDG_CACHE_HOME")
        else:
            os.environ["XDG_CACHE_HOME"] = old
    return {"root": folder, "done": done, "dry": dry}


W, H = 24, 18
CALIB = f"{W} {H}\n30 30\n12 9\n\n{W} {H}\n30 30\n12 9\n\n1 0 0 0\n0 1 0 0\n0 0 1 0\n\n0 0\n"


def depth_image(value=0.8) -> np.ndarray:
    d = np.zeros((H, W))
    d[4:14, 6:18] = value
    return d


@pytest.fixture
def frames_dir(tmp_path) -> Path:
    """A tiny depth/ layout of three frames (24 x 18 pixels), with a ground-truth mesh."""
    root = tmp_path / "seq"
    (root / "depth").mkdir(parents=True)
    for i in range(3):
        fio.write_depth(root / "depth" / f"{i:06d}.png", depth_image())
    (root / "calib.txt").write_text(CALIB)
    import trimesh

    trimesh.creation.box(extents=(0.1, 0.1, 0.1)).export(root / "gt_mesh.ply")
    return root


@pytest.fixture
def kf_dir(tmp_path) -> Path:
    """A tiny KillingFusion layout (snoopy_depth_000050.png, ...)."""
    root = tmp_path / "kf"
    root.mkdir()
    for i in (50, 51):
        fio.write_depth(root / f"snoopy_depth_{i:06d}.png", depth_image())
    (root / "snoopy_calib.txt").write_text(CALIB)
    return root


RECON = ["--flow", "none", "--volume", "8", "--voxel", "0.06", "--no-progress", "--baseline-iterations", "1"]


# ==============================================================================================
# 1. library: ValueError naming the argument; coordinates beyond their dtype's bound
# ==============================================================================================
rng = np.random.default_rng(0)
P0, Q0 = rng.uniform(size=(12, 3)), rng.uniform(size=(5, 3))
F0, G0 = rng.normal(size=(12, 3)), rng.normal(size=(12, 3))
N0 = P0 / np.linalg.norm(P0, axis=1, keepdims=True)

# (function, keyword arguments, the argument made huge)
HUGE_SLOTS = [
    ("farthest_point_sample", lambda: dict(points=P0, npoint=3), "points"),
    ("ball_query", lambda: dict(points=P0, centers=Q0, radius=0.5, nsample=4), "points"),
    ("ball_query", lambda: dict(points=P0, centers=Q0, radius=0.5, nsample=4), "centers"),
    ("knn", lambda: dict(points=P0, queries=Q0, k=3), "points"),
    ("knn", lambda: dict(points=P0, queries=Q0, k=3), "queries"),
    ("interpolate_three_nn", lambda: dict(known=P0, known_feats=F0, unknown=Q0), "known"),
    ("interpolate_three_nn", lambda: dict(known=P0, known_feats=F0, unknown=Q0), "unknown"),
    ("estimate_normals", lambda: dict(points=P0, k=4), "points"),
    ("l2_loss", lambda: dict(pred=F0, gt=G0), "pred"),
    ("l2_loss", lambda: dict(pred=F0, gt=G0), "gt"),
    ("squared_l2_loss", lambda: dict(pred=F0, gt=G0), "pred"),
    ("cosine_loss", lambda: dict(pred=F0, gt=G0), "gt"),
    ("point_to_plane_loss", lambda: dict(pc1=P0, pred=F0, pc2=P0, normals2=N0), "pc1"),
    ("point_to_plane_loss", lambda: dict(pc1=P0, pred=F0, pc2=P0, normals2=N0), "pred"),
    ("point_to_plane_loss", lambda: dict(pc1=P0, pred=F0, pc2=P0, normals2=N0), "pc2"),
    ("scene_flow_metrics", lambda: dict(pred=F0, gt=G0), "pred"),
]
HUGE = {np.float32: (3e19, "4.612e+18"), np.float64: (1e200, "3.352e+153")}


@pytest.mark.parametrize("path", ["reference", "fast"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("fn, kwargs, arg", HUGE_SLOTS, ids=[f"{f}-{a}" for f, _, a in HUGE_SLOTS])
def test_coordinates_beyond_the_dtype_bound_are_an_error(path, dtype, fn, kwargs, arg):
    value, bound = HUGE[dtype]
    kw = {k: (v.astype(dtype) if isinstance(v, np.ndarray) else v) for k, v in kwargs().items()}
    kw[arg] = kw[arg].copy()
    kw[arg][2, 1] = value
    with pytest.raises(ValueError) as exc:
        getattr({"reference": reference, "fast": fast}[path], fn)(**kw)
    assert str(exc.value).startswith(f"{arg} has a value of magnitude") and bound in str(exc.value)


@pytest.mark.parametrize("dtype", [np.float32, np.float64], ids=["float32", "float64"])
def test_coordinates_just_inside_the_bound_give_finite_equal_neighbours(dtype):
    bound = reference._checks.coordinate_bound(dtype)
    pts = (rng.uniform(-1, 1, size=(12, 3)) * 0.9 * bound).astype(dtype)
    d_ref, i_ref = reference.knn(points=pts, queries=pts[:4], k=3)
    d_fast, i_fast = fast.knn(torch.from_numpy(pts), torch.from_numpy(pts[:4]), 3)
    assert np.isfinite(d_ref).all() and torch.isfinite(d_fast).all()
    assert (i_fast.numpy() == i_ref).all()
    assert fast._checks.coordinate_bound(torch.float32 if dtype == np.float32 else torch.float64) == pytest.approx(bound)


def test_float16_normals_are_computed_as_knn_accepts_them():
    pts = torch.from_numpy(P0).half()
    n = fast.estimate_normals(pts, k=4)
    assert n.dtype == torch.float16 and torch.allclose(n.float().norm(dim=-1), torch.ones(12), atol=1e-2)
    with pytest.raises(ValueError, match="points has a value of magnitude 100 .* beyond 63.98"):
        fast.estimate_normals(torch.full((5, 3), 100.0, dtype=torch.float16), k=3)


@pytest.mark.parametrize("scale", [float("inf"), 0.0, -1.0, float("nan")])
def test_read_depth_refuses_a_depth_scale(frames_dir, scale):
    with pytest.raises(ValueError, match=naming("depth_scale")):
        fio.read_depth(frames_dir / "depth" / "000000.png", depth_scale=scale)


@pytest.mark.parametrize("kwargs, words", [
    (dict(max_depth=-1.0), "max_depth"),
    (dict(max_depth=float("inf")), "max_depth"),
])
def test_read_depth_refuses_a_max_depth(frames_dir, kwargs, words):
    with pytest.raises(ValueError, match=words):
        fio.read_depth(frames_dir / "depth" / "000000.png", **kwargs)


@pytest.mark.parametrize("value, words", [
    (0.0004, "below the 16-bit resolution"),   # would read back as 0, no measurement
    (70.0, "does not fit 16 bits"),
    (-0.1, "depth"),
])
def test_write_depth_refuses_what_16_bits_cannot_hold(tmp_path, value, words):
    d = depth_image()
    d[5, 7] = value
    with pytest.raises(ValueError, match=words):
        fio.write_depth(tmp_path / "d.png", d)
    assert not (tmp_path / "d.png").exists() and not temporaries(tmp_path)


def test_write_depth_keeps_the_smallest_depth_it_can_hold(tmp_path):
    d = depth_image()
    d[5, 7] = 0.0006
    fio.write_depth(tmp_path / "d.png", d)
    assert fio.read_depth(tmp_path / "d.png")[5, 7] == pytest.approx(0.001)


@pytest.mark.parametrize("name, words", [
    ("bogus", "--device 'bogus' is not a device"),
    ("cuda:99", "--device cuda:99"),
    ("meta", "only cpu, cuda and mps"),
])
def test_devices_the_machine_lacks_are_an_error(name, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(")):
        fast._checks.as_device(name)


@pytest.mark.parametrize("change, words", [
    (dict(sa_npoints=(32, 16, 8, 8)), "--sa-npoints 64 32 16 8 (now 32 16 8 8)"),
    (dict(lr=0.01), "--lr 0.001 (now 0.01)"),
    (dict(val_samples=1), "--val-samples 0 (now 1)"),
    (dict(epochs=0 + 1, loss="l2+cos"), "--loss 'l2' (now 'l2+cos')"),
])
def test_library_resume_of_another_configuration_is_refused(runs, ft3d, change, words):
    saved = json.loads((runs["done"] / "config.json").read_text())
    cfg = TrainConfig.from_dict({**saved, **change})
    before = snapshot(runs["done"])
    with pytest.raises(ValueError, match="configuration differs") as exc:
        train(cfg, resume=runs["done"], progress=False)
    assert words in str(exc.value)
    assert snapshot(runs["done"]) == before


def test_library_resume_of_a_checkpoint_of_another_configuration_is_refused(runs, tmp_path):
    """config.json agrees but last.pt was written by another configuration: the checkpoint's own config counts."""
    import shutil

    run = tmp_path / "mixed"
    shutil.copytree(runs["done"], run)
    ckpt = torch.load(run / "last.pt", weights_only=True)
    ckpt["config"]["sa_npoints"] = [32, 16, 8, 8]
    torch.save(ckpt, run / "last.pt")
    cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    with pytest.raises(ValueError, match=r"checkpoint .*last.pt is of another configuration: --sa-npoints"):
        train(cfg, resume=run, progress=False)


# ==============================================================================================
# 2. data files: ValueError naming the file
# ==============================================================================================
def _npz_pair(tmp_path) -> Path:
    return sorted(write_ft3d(tmp_path / "one", 1, seed=3).glob("*.npz"))[0]


def _weights(tmp_path) -> Path:
    model = fast.FlowNet3D(fast.FlowNet3DConfig(features="xyz", sa_npoints=(64, 32, 16, 8), embedding_k=16))
    return fast.checkpoint.save_weights(model, tmp_path / "w.npz")


def _png(tmp_path) -> Path:
    fio.write_depth(tmp_path / "d.png", depth_image())
    return tmp_path / "d.png"


# (label, make the bad file from tmp_path, read it, exception type, words the message must hold)
FILE_CASES = [
    ("pair truncated", lambda t: truncate(_npz_pair(t)), datasets.load_pair, ValueError, "not a readable .npz"),
    ("pair empty", lambda t: truncate(_npz_pair(t), 0), datasets.load_pair, ValueError, "not a readable .npz"),
    ("pair text", lambda t: _text(t / "p.npz", "hello"), datasets.load_pair, ValueError, "not a readable .npz"),
    ("pair wrong keys", lambda t: _npz(t / "p.npz", a=np.zeros(3)), datasets.load_pair, ValueError, "neither FlyingThings3D"),
    ("pair missing", lambda t: t / "none.npz", datasets.load_pair, ValueError, "cannot read"),
    ("weights truncated", lambda t: truncate(_weights(t)), reference.flownet3d_config.read_weights_npz, ValueError,
     "not a readable .npz"),
    ("weights truncated (fast)", lambda t: truncate(_weights(t)), fast.checkpoint.model_from_weights, ValueError,
     "not a readable .npz"),
    ("weights not npz", lambda t: _text(t / "w.npz", "x" * 100), reference.flownet3d_config.read_weights_npz, ValueError,
     "not a readable .npz"),
    ("checkpoint truncated", lambda t: truncate(_copy(t, "ckpt")), load_checkpoint, ValueError, "not a readable checkpoint"),
    ("checkpoint text", lambda t: _text(t / "c.pt", "not a checkpoint"), load_checkpoint, ValueError,
     "not a readable checkpoint"),
    ("checkpoint missing", lambda t: t / "none.pt", load_checkpoint, ValueError, "does not exist"),
    ("depth truncated", lambda t: truncate(_png(t)), fio.read_depth, _files.FileError, "not a readable depth file"),
    ("depth not png", lambda t: _text(t / "d.png", "GIF89a" + "x" * 50), fio.read_depth, _files.FileError,
     "not a readable depth file"),
    ("depth missing", lambda t: t / "none.png", fio.read_depth, _files.FileError, "depth file"),
    ("depth 8-bit", lambda t: _png8(t / "d.png"), fio.read_depth, ValueError, "not a single-channel 16-bit PNG"),
    ("mask truncated", lambda t: truncate(_png(t)), fio.read_mask, _files.FileError, "not a readable mask file"),
    ("intrinsics binary", lambda t: _bytes(t / "k.txt", b"\xff\xfe\x00\x81" * 20), fio.read_intrinsics,
     _files.FileError, "not a readable intrinsics file"),
    ("intrinsics words", lambda t: _text(t / "k.txt", "a b c\n"), fio.read_intrinsics, ValueError, "not a 3x3"),
    ("intrinsics missing", lambda t: t / "none.txt", fio.read_intrinsics, _files.FileError, "does not exist"),
    ("pose garbage", lambda t: _text(t / "p.txt", "1 2 x\n"), fio.read_pose, _files.FileError, "not a readable pose file"),
    ("kitti png truncated", lambda t: truncate(_png(t)), lambda p: fio.read_png(p, "PNG", bitdepth=16), _files.FileError,
     "not a readable PNG"),
    ("kitti calib missing", lambda t: t / "none.txt", prepare_kitti.read_kitti_calibration, _files.FileError,
     "does not exist"),
    ("kitti calib binary", lambda t: _bytes(t / "c.txt", b"\xff\xfe\x81" * 9), prepare_kitti.read_kitti_calibration,
     _files.FileError, "not a readable calibration file"),
]


def _text(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _bytes(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _npz(path: Path, **arrays) -> Path:
    np.savez(path, **arrays)
    return path


def _png8(path: Path) -> Path:
    from PIL import Image

    Image.fromarray(np.zeros((4, 4), np.uint8)).save(path)
    return path


_CKPT = {}


def _copy(tmp_path: Path, what: str) -> Path:
    import shutil

    return Path(shutil.copy(_CKPT[what], tmp_path / "c.pt"))


@pytest.mark.parametrize("label, make, read, exc_type, words", FILE_CASES, ids=[c[0] for c in FILE_CASES])
def test_a_bad_file_is_an_error_naming_it(tmp_path, ckpt_file, label, make, read, exc_type, words):
    _CKPT["ckpt"] = ckpt_file
    path = make(tmp_path)
    with pytest.raises(exc_type) as exc:
        read(path)
    assert str(path) in str(exc.value) and words in str(exc.value), str(exc.value)
    assert "\n" not in str(exc.value).strip()


# (label, break the folder, words) for open_frames / DepthFrames
FRAME_CASES = [
    ("kf duplicate id", lambda r: fio.write_depth(r / "snoopy_depth_51.png", depth_image()), "kf",
     "frame id 51 appears twice"),
    ("kf name without number", lambda r: fio.write_depth(r / "snoopy_depth_final.png", depth_image()), "kf",
     "snoopy_depth_final.png has no frame number"),
    ("depth/ duplicate id", lambda r: fio.write_depth(r / "depth" / "1.png", depth_image()), "dir", "frame id 1 appears twice"),
    ("depth/ name without number", lambda r: fio.write_depth(r / "depth" / "last.png", depth_image()), "dir",
     "last.png has no frame number"),
    ("mask/ missing frames", lambda r: (r / "mask").mkdir(), "dir", "frames [0, 1, 2] have none"),
    ("calibration missing", lambda r: (r / "calib.txt").unlink(), "dir", "no intrinsics file"),
    ("calibration size", lambda r: (r / "calib.txt").write_text(CALIB.replace(f"{W} {H}", "640 480")), "dir",
     "640x480"),
    ("first depth truncated", lambda r: truncate(r / "depth" / "000000.png"), "dir", "000000.png"),
]


@pytest.mark.parametrize("label, brk, layout, words", FRAME_CASES, ids=[c[0] for c in FRAME_CASES])
def test_a_bad_frame_folder_is_an_error_naming_it(frames_dir, kf_dir, label, brk, layout, words):
    root = kf_dir if layout == "kf" else frames_dir
    brk(root)
    with pytest.raises(ValueError) as exc:
        frames.open_frames(root)
    assert words in str(exc.value), str(exc.value)


@pytest.mark.parametrize("label, brk, read, words", [
    ("depth truncated", lambda r: truncate(r / "depth" / "000001.png"), lambda f: f.depth(1), "000001.png"),
    ("flow truncated", lambda r: _flow(r, truncate_it=True), lambda f: f.flow(1), "flow/000001.npz"),
    ("flow without array", lambda r: _flow(r, key="other"), lambda f: f.flow(1), "has no array 'flow'"),
    ("gt mesh truncated", lambda r: truncate(r / "gt_mesh.ply", 0.3), lambda f: f.gt_mesh(), "gt_mesh.ply"),
    ("gt mesh garbage", lambda r: _bytes(r / "gt_mesh.ply", b"ply\nformat ascii 1.0\nend_header\n"),
     lambda f: f.gt_mesh(), "gt_mesh.ply"),
], ids=["depth truncated", "flow truncated", "flow without array", "gt mesh truncated", "gt mesh garbage"])
def test_a_bad_frame_file_is_an_error_naming_it(frames_dir, label, brk, read, words):
    brk(frames_dir)
    f = frames.open_frames(frames_dir)
    with pytest.raises(ValueError) as exc:
        read(f)
    assert words in str(exc.value), str(exc.value)


def _flow(root: Path, truncate_it=False, key="flow") -> None:
    (root / "flow").mkdir(exist_ok=True)
    for i in range(3):
        np.savez(root / "flow" / f"{i:06d}.npz", **{key: np.zeros((H, W, 3), np.float32)})
    if truncate_it:
        truncate(root / "flow" / "000001.npz")


def test_a_bad_training_file_is_found_before_training(ft3d, tmp_path, capsys):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(ft3d, data)
    truncate(data / "train" / "000005.npz")
    line = assert_user_error(train_main, tiny_args(data, tmp_path / "runs", "--epochs", "3"), capsys,
                             "000005.npz", "not a readable .npz")
    assert "epoch" not in line
    assert not (tmp_path / "runs" / "data-xyz-l2-n256-b4-e3-s0" / "last.pt").exists()


# ==============================================================================================
# 3. every CLI: exit 2, one line, no traceback
# ==============================================================================================
def _file(tmp_path, name="a-file"):
    p = tmp_path / name
    p.write_text("x")
    return p


def _nonempty(tmp_path, name="full"):
    p = tmp_path / name
    p.mkdir()
    (p / "old.txt").write_text("earlier")
    return p


TRAIN_CASES = [
    ("runs-dir a file", lambda t, d, r: tiny_args(d, _file(t)), ["--runs-dir", "is a file"]),
    ("device bogus", lambda t, d, r: tiny_args(d, t, "--device", "bogus"), ["--device 'bogus'"]),
    ("device meta", lambda t, d, r: tiny_args(d, t, "--device", "meta"), ["--device meta"]),
    ("name with slash", lambda t, d, r: tiny_args(d, t, "--name", "a/b"), ["--name"]),
    ("epochs 0", lambda t, d, r: tiny_args(d, t, "--epochs", "0"), ["--epochs"]),
    ("npoints 0", lambda t, d, r: tiny_args(d, t, "--npoints", "0"), ["--npoints"]),
    ("npoints not a number", lambda t, d, r: tiny_args(d, t, "--npoints", "x"), ["--npoints"]),
    ("unknown option", lambda t, d, r: tiny_args(d, t, "--bogus"), ["--bogus"]),
    ("loss choice", lambda t, d, r: tiny_args(d, t, "--loss", "l3"), ["--loss"]),
    ("sa-npoints above npoints", lambda t, d, r: tiny_args(d, t, "--sa-npoints", "512", "64", "16", "8"), ["--sa-npoints"]),
    ("data missing", lambda t, d, r: tiny_args(t / "nothing", t), ["--data", "not a folder"]),
    ("data without npz", lambda t, d, r: tiny_args(_nonempty(t), t), ["no .npz files"]),
    ("batch above pairs", lambda t, d, r: tiny_args(d, t, "--batch-size", "64"), ["--batch-size 64"]),
    ("resume missing", lambda t, d, r: ["--resume", t / "nothing"], ["--resume", "no config.json"]),
    ("resume a file", lambda t, d, r: ["--resume", _file(t)], ["--resume", "no config.json"]),
    ("resume dry run", lambda t, d, r: ["--resume", r["dry"], "--no-progress"], ["--dry-run folder cannot be resumed"]),
    ("resume with dry-run", lambda t, d, r: ["--resume", r["done"], "--dry-run"], ["--dry-run cannot be combined"]),
    ("resume changing lr", lambda t, d, r: ["--resume", r["done"], "--lr", "0.1"], ["cannot change: --lr"]),
    ("resume changing sa-npoints", lambda t, d, r: ["--resume", r["done"], "--sa-npoints", "32", "16", "8", "8"],
     ["cannot change: --sa-npoints"]),
    ("resume changing val-samples", lambda t, d, r: ["--resume", r["done"], "--val-samples", "1"],
     ["cannot change: --val-samples"]),
    ("resume with preset", lambda t, d, r: ["--resume", r["done"], "--preset", "quick"], ["--preset"]),
    ("resume fewer epochs", lambda t, d, r: ["--resume", _grown(t, r), "--epochs", "1", "--no-progress"],
     ["--epochs 1 is fewer than the run's 2"]),
    ("resume without last.pt", lambda t, d, r: ["--resume", _started(t, r), "--no-progress"], ["no last.pt"]),
    ("resume a corrupt config", lambda t, d, r: ["--resume", _bad_config(t, r)], ["config.json", "not a readable"]),
    ("new run into a finished run", lambda t, d, r: tiny_args(d, r["root"], "--name", "done", "--epochs", "1"),
     ["already holds a checkpoint", "--resume"]),
    ("new run of another configuration", lambda t, d, r: tiny_args(d, t, "--name", _started(t, r).name, "--lr", "0.01"),
     ["holds a run of another configuration", "--lr 0.001 (now 0.01)"]),
    ("new run into a foreign folder", lambda t, d, r: tiny_args(d, t, "--name", _nonempty(t, "foreign").name),
     ["holds no run", "old.txt"]),
    ("new run into a dry-run folder", lambda t, d, r: tiny_args(d, r["dry"].parent, "--name", r["dry"].name),
     ["holds a dry run"]),
    ("dry run into a real run", lambda t, d, r: tiny_args(d, t, "--dry-run", "--name", _real_named_dry(t, r)),
     ["something other than a dry run"]),
]


def _grown(tmp_path, runs) -> Path:
    """A copy of the finished run whose config.json plans 2 epochs."""
    import shutil

    run = Path(shutil.copytree(runs["done"], tmp_path / "grown"))
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "epochs": 2, "runs_dir": str(tmp_path), "name": "grown"}))
    return run


def _started(tmp_path, runs) -> Path:
    """A run of the tiny configuration that never finished an epoch: config.json, no last.pt."""
    run = tmp_path / "started"
    run.mkdir(exist_ok=True)
    cfg = json.loads((runs["done"] / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "runs_dir": str(tmp_path), "name": "started"}))
    return run


def _bad_config(tmp_path, runs) -> Path:
    run = tmp_path / "badcfg"
    run.mkdir()
    (run / "config.json").write_text('{"epochs": 1, ')
    return run


def _real_named_dry(tmp_path, runs) -> str:
    import shutil

    shutil.copytree(runs["done"], tmp_path / "x-dry-run")
    return "x"


@pytest.mark.parametrize("label, argv, words", TRAIN_CASES, ids=[c[0] for c in TRAIN_CASES])
def test_train_user_errors(ft3d, runs, tmp_path, capsys, label, argv, words):
    protected = {k: snapshot(v) for k, v in runs.items() if k in ("done", "dry")}
    assert_user_error(train_main, argv(tmp_path, ft3d, runs), capsys, *words)
    assert {k: snapshot(runs[k]) for k in protected} == protected  # nothing of the earlier runs changed


def test_train_cuda_without_cuda(ft3d, tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert_user_error(train_main, tiny_args(ft3d, tmp_path, "--device", "cuda"), capsys, "CUDA is not available")


def _ft3d_for_eval(tmp_path) -> Path:
    return write_ft3d(tmp_path / "ev" / "test", 2, seed=4).parent


EVAL_CASES = [
    ("npoints above the files'", lambda t, c: [c, "--data", _ft3d_for_eval(t), "--npoints", "100000"],
     ["fewer than npoints=100000"]),
    ("csv a folder", lambda t, c: [c, "--data", _ft3d_for_eval(t), "--csv", t], ["--csv", "is a folder"]),
    ("json a folder", lambda t, c: [c, "--data", _ft3d_for_eval(t), "--json", t], ["--json", "is a folder"]),
    ("csv under a file", lambda t, c: [c, "--data", _ft3d_for_eval(t), "--csv", _file(t) / "x.csv"], ["is a file"]),
    ("device bogus", lambda t, c: [c, "--data", _ft3d_for_eval(t), "--device", "bogus"], ["--device 'bogus'"]),
    ("checkpoint missing", lambda t, c: [t / "none.pt", "--data", _ft3d_for_eval(t)], ["none.pt", "does not exist"]),
    ("checkpoint truncated", lambda t, c: [truncate(_copy_to(c, t)), "--data", _ft3d_for_eval(t)],
     ["c.pt", "not a readable checkpoint"]),
    ("data missing", lambda t, c: [c, "--data", t / "nothing"], ["does not exist"]),
    ("data corrupt file", lambda t, c: [c, "--data", _corrupt_eval(t)], ["000001.npz", "not a readable .npz"]),
    ("batch-size 0", lambda t, c: [c, "--data", _ft3d_for_eval(t), "--batch-size", "0"], ["--batch-size"]),
    ("reorderings 0", lambda t, c: [c, "--data", _ft3d_for_eval(t), "--reorderings", "0"], ["--reorderings"]),
    ("scale 0", lambda t, c: [c, "--data", _ft3d_for_eval(t), "--scale", "0", "1", "1"], ["--scale"]),
    ("format choice", lambda t, c: [c, "--data", _ft3d_for_eval(t), "--format", "x"], ["--format"]),
    ("missing --data", lambda t, c: [c], ["--data"]),
]


def _copy_to(src: Path, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copy(src, tmp_path / "c.pt"))


def _corrupt_eval(tmp_path) -> Path:
    root = _ft3d_for_eval(tmp_path)
    truncate(root / "test" / "000001.npz")
    return root


@pytest.mark.parametrize("label, argv, words", EVAL_CASES, ids=[c[0] for c in EVAL_CASES])
def test_evaluate_user_errors(ckpt_file, tmp_path, capsys, label, argv, words):
    assert_user_error(evaluate_main, argv(tmp_path, ckpt_file), capsys, *words)


RECON_CASES = [
    ("out a file", lambda t, s, k: [s, "--out", _file(t), *RECON], ["--out", "is a file"]),
    ("out not empty", lambda t, s, k: [s, "--out", _nonempty(t), *RECON], ["--out", "is not empty", "--overwrite"]),
    ("device bogus", lambda t, s, k: [s, "--out", t / "o", *RECON, "--device", "bogus"], ["--device 'bogus'"]),
    ("kf duplicate", lambda t, s, k: [_kf_dup(k), "--out", t / "o", *RECON], ["frame id 51 appears twice"]),
    ("kf final", lambda t, s, k: [_kf_final(k), "--out", t / "o", *RECON], ["snoopy_depth_final.png"]),
    ("gt mesh truncated", lambda t, s, k: [_gt_truncated(s), "--out", t / "o", *RECON], ["gt_mesh.ply"]),
    ("zero-depth live frame", lambda t, s, k: [_zero_frame(s, 1), "--out", t / "o", *RECON],
     ["frame 1", "000001.png", "no depth measurement"]),
    ("zero-depth first frame", lambda t, s, k: [_zero_frame(s, 0), "--out", t / "o", *RECON],
     ["frame 0", "000000.png", "no depth measurement"]),
    ("truncated live depth", lambda t, s, k: [_trunc_frame(s, 2), "--out", t / "o", *RECON], ["000002.png"]),
    ("model checkpoint missing", lambda t, s, k: [s, "--out", t / "o", "--flow", "model", "--checkpoint",
                                                  t / "missing.pt"], ["missing.pt"]),
    ("checkpoint with none", lambda t, s, k: [s, "--out", t / "o", "--flow", "none", "--checkpoint", t / "c.pt"],
     ["--checkpoint is only used"]),
    ("downsample 0", lambda t, s, k: [s, "--out", t / "o", *RECON, "--downsample", "0"], ["--downsample"]),
    ("data missing", lambda t, s, k: [t / "nothing", "--out", t / "o", *RECON], ["does not exist"]),
    ("frames bad", lambda t, s, k: [s, "--out", t / "o", *RECON, "--frames", "3:1"], ["frames"]),
    ("oracle without flow", lambda t, s, k: [s, "--out", t / "o", "--flow", "oracle"], ["no flow/ folder"]),
    ("flow choice", lambda t, s, k: [s, "--out", t / "o", "--flow", "x"], ["--flow"]),
    ("checkpoint truncated", lambda t, s, k: [s, "--out", t / "o", "--flow", "model", "--checkpoint",
                                             _bytes(t / "c.pt", b"PK\x03\x04xx")], ["c.pt", "not a readable checkpoint"]),
]


def _kf_dup(root):
    fio.write_depth(root / "snoopy_depth_51.png", depth_image())
    return root


def _kf_final(root):
    fio.write_depth(root / "snoopy_depth_final.png", depth_image())
    return root


def _gt_truncated(root):
    truncate(root / "gt_mesh.ply", 0.3)
    return root


def _zero_frame(root, i):
    fio.write_depth(root / "depth" / f"{i:06d}.png", np.zeros((H, W)))
    return root


def _trunc_frame(root, i):
    truncate(root / "depth" / f"{i:06d}.png")
    return root


@pytest.mark.parametrize("label, argv, words", RECON_CASES, ids=[c[0] for c in RECON_CASES])
def test_reconstruct_user_errors(frames_dir, kf_dir, tmp_path, capsys, label, argv, words):
    args = argv(tmp_path, frames_dir, kf_dir)
    out = Path(args[args.index("--out") + 1])
    before = snapshot(out) if out.is_dir() else None
    assert_user_error(reconstruct_main, args, capsys, *words)
    if before is None:  # a failed run leaves no output folder behind
        assert not out.exists() or (out.is_file() and out.read_text() == "x")
    else:
        assert snapshot(out) == before
    assert not temporaries(tmp_path)


def test_reconstruct_cuda_without_cuda(frames_dir, tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert_user_error(reconstruct_main, [frames_dir, "--out", tmp_path / "o", *RECON, "--device", "cuda"], capsys,
                      "CUDA is not available")


SYNTH_CASES = [
    ("out not empty", lambda t: [_nonempty(t), "--train", "1", "--test", "0", "--npoints", "50"], ["is not empty"]),
    ("out a file", lambda t: [_file(t), "--train", "1", "--test", "0", "--npoints", "50"], ["is a file"]),
    ("train -1", lambda t: [t / "o", "--train", "-1"], ["n_train"]),
    ("npoints 0", lambda t: [t / "o", "--npoints", "0"], ["npoints"]),
    ("crop 2", lambda t: [t / "o", "--crop", "2"], ["crop"]),
    ("seed not a number", lambda t: [t / "o", "--seed", "x"], ["--seed"]),
]


@pytest.mark.parametrize("label, argv, words", SYNTH_CASES, ids=[c[0] for c in SYNTH_CASES])
def test_synthetic_user_errors(tmp_path, capsys, label, argv, words):
    assert_user_error(synthetic.main, argv(tmp_path), capsys, *words)
    assert not (tmp_path / "o").exists() and not temporaries(tmp_path)


SEQ_CASES = [
    ("out not empty", lambda t: [_nonempty(t), "--frames", "2"], ["is not empty"]),
    ("out a file", lambda t: [_file(t), "--frames", "2"], ["is a file"]),
    ("frames 0", lambda t: [t / "o", "--frames", "0"], ["frames"]),
    ("noise -1", lambda t: [t / "o", "--frames", "2", "--noise", "-1"], ["noise"]),
    ("shape choice", lambda t: [t / "o", "--shape", "cube"], ["--shape"]),
]


@pytest.mark.parametrize("label, argv, words", SEQ_CASES, ids=[c[0] for c in SEQ_CASES])
def test_sequences_user_errors(tmp_path, capsys, label, argv, words):
    assert_user_error(sequences.main, argv(tmp_path), capsys, *words)
    assert not (tmp_path / "o").exists() and not temporaries(tmp_path)


def _kitti_raw(tmp_path) -> Path:
    raw = tmp_path / "raw"
    for d in ("disp_occ_0", "disp_occ_1", "flow_occ", "calib_cam_to_cam"):
        (raw / d).mkdir(parents=True)
    fio.write_depth(raw / "disp_occ_0" / "000000_10.png", depth_image())
    return raw


KITTI_CASES = [
    ("out a file", lambda t: [_kitti_raw(t), _file(t)], ["is a file"]),
    ("out not empty", lambda t: [_kitti_raw(t), _nonempty(t)], ["is not empty"]),
    ("raw missing", lambda t: [t / "nothing", t / "o"], ["raw", "is not a folder"]),
    ("max-depth -1", lambda t: [_kitti_raw(t), t / "o", "--max-depth", "-1"], ["max_depth"]),
    ("truncated disparity", lambda t: [_kitti_trunc(t), t / "o"], ["000000_10.png", "not a readable PNG"]),
    ("missing disparity of frame 2", lambda t: [_kitti_raw(t), t / "o"], ["disp_occ_1", "does not exist"]),
    ("ground choice", lambda t: [_kitti_raw(t), t / "o", "--ground", "x"], ["--ground"]),
]


def _kitti_trunc(tmp_path) -> Path:
    raw = _kitti_raw(tmp_path)
    truncate(raw / "disp_occ_0" / "000000_10.png")
    return raw


@pytest.mark.parametrize("label, argv, words", KITTI_CASES, ids=[c[0] for c in KITTI_CASES])
def test_prepare_kitti_user_errors(tmp_path, capsys, label, argv, words):
    assert_user_error(prepare_kitti.main, argv(tmp_path), capsys, *words)
    assert not (tmp_path / "o").exists() and not temporaries(tmp_path)


DATA_CASES = [
    ("npoints -1", lambda t, d: [d, "--npoints", "-1"], ["--npoints"]),
    ("normals-k 2", lambda t, d: [d, "--normals-k", "2"], ["--normals-k"]),
    ("root missing", lambda t, d: [t / "nothing"], ["is not a folder"]),
    ("root a file", lambda t, d: [_file(t)], ["is not a folder"]),
    ("no npz", lambda t, d: [_nonempty(t)], ["no .npz files"]),
    ("cache-dir a file", lambda t, d: [d, "--cache-dir", _file(t)], ["--cache-dir", "is a file"]),
]


@pytest.mark.parametrize("label, argv, words", DATA_CASES, ids=[c[0] for c in DATA_CASES])
def test_data_check_user_errors(ft3d, tmp_path, capsys, label, argv, words):
    assert_user_error(datasets.main, argv(tmp_path, ft3d), capsys, *words)


def test_data_check_names_only_the_bad_file(ft3d, tmp_path, capsys):
    import shutil

    data = Path(shutil.copytree(ft3d, tmp_path / "d"))
    truncate(data / "test" / "000002.npz")
    assert datasets.main([str(data), "--cache-dir", str(tmp_path / "c")]) == 1
    out = capsys.readouterr().out
    assert "10 good files" in out and "1 bad" in out and "000002.npz" in out and "000001.npz" not in out


# ==============================================================================================
# 4. faults: nothing lost
# ==============================================================================================
def _full_disk(monkeypatch, after: int = 10):
    """Every file opened for writing takes `after` bytes, then fails with ENOSPC (a full disk)."""
    real_open = builtins.open

    class Full(io.RawIOBase):
        def __init__(self, f):
            self.f, self.n = f, 0

        def writable(self):
            return True

        def write(self, b):
            if self.n + len(b) > after:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            self.n += len(b)
            return self.f.write(b)

        def close(self):
            self.f.close()
            super().close()

    def fake_open(file, mode="r", *a, **k):
        f = real_open(file, mode, *a, **k)
        return Full(f) if ("w" in mode or "x" in mode or "a" in mode) and "b" in mode else f

    monkeypatch.setattr(builtins, "open", fake_open)


WRITERS = [
    ("text", lambda p: _files.write_atomic(p, "new text " * 10)),
    ("bytes", lambda p: _files.write_atomic(p, b"new bytes " * 10)),
    ("torch", lambda p: _files.save_torch({"w": torch.ones(100)}, p)),
    ("npz", lambda p: _files.write_npz(p, {"a": np.ones(100)})),
    ("depth png", lambda p: fio.write_depth(p, depth_image())),
    ("mask png", lambda p: fio.write_mask(p, depth_image() > 0)),
]


@pytest.mark.parametrize("label, write", WRITERS, ids=[w[0] for w in WRITERS])
def test_full_disk_keeps_the_earlier_file_and_names_it(tmp_path, monkeypatch, label, write):
    target = tmp_path / "target.bin"
    target.write_bytes(b"earlier")
    _full_disk(monkeypatch)
    with pytest.raises(_files.WriteError) as exc:
        write(target)
    assert str(target) in str(exc.value) and "No space left on device" in str(exc.value)
    assert isinstance(exc.value, OSError) and exc.value.errno == errno.ENOSPC
    assert target.read_bytes() == b"earlier" and not temporaries(tmp_path)


def test_full_disk_in_a_subprocess_under_rlimit_fsize(tmp_path):
    """A real write past the file-size limit (EFBIG, SIGXFSZ ignored): the earlier checkpoint stays."""
    target = tmp_path / "last.pt"
    target.write_bytes(b"earlier")
    code = textwrap.dedent(f"""
        import resource, signal, sys
        {LOAD_FILES}
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
        try:
            _files.write_npz({str(target)!r}, {{"w": __import__("numpy").ones(100_000)}}, compress=False)
        except _files.WriteError as e:
            print(e); sys.exit(3)
    """)
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 3, res.stderr
    assert str(target) in res.stdout and "File too large" in res.stdout
    assert target.read_bytes() == b"earlier" and not temporaries(tmp_path)


#: fast._files alone, without importing the package (torch and all): a subprocess that starts in a second
LOAD_FILES = ("import importlib.util as u; s = u.spec_from_file_location('_files', "
              f"{str(ROOT / 'fast' / '_files.py')!r}); _files = u.module_from_spec(s); s.loader.exec_module(_files)")


def _kill_mid_write(target: Path) -> None:
    """A process that writes half of `target`'s new contents and is SIGKILLed."""
    code = textwrap.dedent(f"""
        import os, signal
        {LOAD_FILES}
        def half(f):
            f.write(b"half of the new")
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        _files.write_atomic({str(target)!r}, half)
    """)
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, timeout=600)
    assert res.returncode == -9


def test_kill_during_save_keeps_the_earlier_file(tmp_path):
    target = tmp_path / "last.pt"
    target.write_bytes(b"earlier")
    _kill_mid_write(target)
    assert target.read_bytes() == b"earlier"
    left = temporaries(tmp_path)
    assert len(left) == 1 and left[0].name.startswith(".last.pt.tmp-")
    assert _files.remove_stale_temporaries(tmp_path) == left and not temporaries(tmp_path)


def test_stale_temporaries_of_live_processes_are_kept(tmp_path):
    mine = tmp_path / f".x.tmp-{os.getpid()}-abcd1234"
    mine.write_text("being written")
    assert _files.remove_stale_temporaries(tmp_path) == [] and mine.exists()


def test_kill_during_a_checkpoint_save_does_not_block_resume(runs, tmp_path, capsys):
    import shutil

    run = Path(shutil.copytree(runs["done"], tmp_path / "run"))
    before = (run / "last.pt").read_bytes()
    _kill_mid_write(run / "last.pt")
    assert temporaries(run) and (run / "last.pt").read_bytes() == before
    res = train_main(["--resume", str(run), "--epochs", "2", "--no-progress"])
    assert res.history[-1]["epoch"] == 2 and not temporaries(run)
    assert torch.load(run / "last.pt", weights_only=True)["epoch"] == 2


def test_kill_mid_epoch_then_resume_loses_nothing(runs, tmp_path, monkeypatch):
    """An interrupted second epoch leaves epoch 1's checkpoint and metrics; --resume finishes the run."""
    import shutil

    import fast.train as ft

    run = Path(shutil.copytree(runs["done"], tmp_path / "run"))
    before = snapshot(run)
    real_step, calls = ft.train_step, []

    def dying_step(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # what a kill does to the process's work: it stops mid-epoch
        return real_step(*a, **k)

    monkeypatch.setattr(ft, "train_step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        train_main(["--resume", str(run), "--epochs", "2", "--no-progress"])
    monkeypatch.setattr(ft, "train_step", real_step)
    after = snapshot(run)
    assert after["last.pt"] == before["last.pt"] and after["best.pt"] == before["best.pt"]
    assert after["metrics.csv"] == before["metrics.csv"] and not temporaries(run)
    assert torch.load(run / "last.pt", weights_only=True)["epoch"] == 1
    train_main(["--resume", str(run), "--epochs", "2", "--no-progress"])
    rows = (run / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2"]


def test_full_disk_during_training_names_the_checkpoint(runs, tmp_path, monkeypatch, capsys):
    import shutil


    run = Path(shutil.copytree(runs["done"], tmp_path / "run"))
    before = (run / "last.pt").read_bytes()

    def full(obj, path):
        raise _files.WriteError(path, os.strerror(errno.ENOSPC), errno.ENOSPC)

    monkeypatch.setattr(fast.training.log, "save_torch", full)
    assert_user_error(train_main, ["--resume", run, "--epochs", "2", "--no-progress"], capsys,
                      "cannot write", "last.pt", "No space left on device")
    assert (run / "last.pt").read_bytes() == before and not temporaries(run)


def test_a_second_process_on_a_run_folder_is_refused(runs, tmp_path, capsys):
    """Another process holds the folder's lock (a run in progress): a run of the same --name is refused."""
    import shutil

    run = Path(shutil.copytree(runs["done"], tmp_path / "run"))
    before = snapshot(run)
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import fcntl, os, sys, time
        fd = os.open({str(run / ".lock")!r}, os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        print("locked", flush=True)
        time.sleep(600)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert_user_error(train_main, ["--resume", run, "--epochs", "2", "--no-progress"], capsys,
                          "is in use by another process", f"pid {holder.pid}")
        cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
        cfg.runs_dir, cfg.name = str(tmp_path), "run"
        with pytest.raises(ValueError, match="in use by another process"):
            open_run_folder(cfg, None, False)
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    assert snapshot(run) == before


def test_the_lock_goes_with_the_process(runs, tmp_path):
    """A killed process's lock is released: a child process takes the folder's lock (its pid written
    in, as a run does) and is killed with SIGKILL, no clean-up; the folder then opens again, its lock
    file now naming this process."""
    import shutil
    import signal

    run = Path(shutil.copytree(runs["done"], tmp_path / "run"))
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import fcntl, os, time
        fd = os.open({str(run / ".lock")!r}, os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        print("locked", flush=True)
        time.sleep(600)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
        with pytest.raises(ValueError, match="in use by another process"):
            open_run_folder(cfg, run, False)                          # alive: refused
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    assert holder.returncode == -signal.SIGKILL
    assert (run / ".lock").read_text().strip() == str(holder.pid)     # the dead holder's pid is still there
    with open_run_folder(cfg, run, False) as folder:
        assert folder.path == run
        assert (run / ".lock").read_text().strip() == str(os.getpid())


def test_a_start_that_never_finished_an_epoch_is_started_afresh(runs, ft3d, tmp_path):
    started = _started(tmp_path, runs)
    (started / "metrics.csv").write_text("epoch,step\n")
    cfg = TrainConfig.from_dict(json.loads((started / "config.json").read_text()))
    with open_run_folder(cfg, None, False) as folder:
        assert folder.path == started and not (started / "metrics.csv").exists()


def _readonly(monkeypatch, folder: Path):
    """Simulate a read-only file system at `folder` (chmod does not stop root): creating anything there fails."""
    folder = folder.absolute()
    real_open, real_os_open, real_mkdir = builtins.open, os.open, os.mkdir

    def inside(p) -> bool:
        try:
            return Path(os.fsdecode(p)).absolute().is_relative_to(folder)
        except TypeError:
            return False

    def ro(*_):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    def fake_open(file, mode="r", *a, **k):
        if inside(file) and any(c in mode for c in "wxa+"):
            ro()
        return real_open(file, mode, *a, **k)

    def fake_os_open(path, flags, *a, **k):
        if inside(path) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            ro()
        return real_os_open(path, flags, *a, **k)

    def fake_mkdir(path, *a, **k):
        if inside(path):
            ro()
        return real_mkdir(path, *a, **k)

    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(io, "open", fake_open)
    monkeypatch.setattr(os, "open", fake_os_open)
    monkeypatch.setattr(os, "mkdir", fake_mkdir)


READONLY_CASES = [
    ("synthetic", lambda t, d, f: (synthetic.main, [t / "ro" / "out", "--train", "1", "--test", "0", "--npoints", "50"])),
    ("sequences", lambda t, d, f: (sequences.main, [t / "ro" / "out", "--frames", "2"])),
    ("reconstruct", lambda t, d, f: (reconstruct_main, [f, "--out", t / "ro" / "out", *RECON])),
    ("train runs-dir", lambda t, d, f: (train_main, tiny_args(d, t / "ro", "--epochs", "1"))),
    ("evaluate csv", lambda t, d, f: (evaluate_main, [_CKPT["ckpt"], "--data", d, "--csv", t / "ro" / "r.csv"])),
]


@pytest.mark.parametrize("label, case", READONLY_CASES, ids=[c[0] for c in READONLY_CASES])
def test_a_read_only_target_is_one_line(ft3d, frames_dir, ckpt_file, tmp_path, monkeypatch, capsys, label, case):
    _CKPT["ckpt"] = ckpt_file
    (tmp_path / "ro").mkdir()
    main, argv = case(tmp_path, ft3d, frames_dir)
    _readonly(monkeypatch, tmp_path / "ro")
    assert_user_error(main, argv, capsys, "ro")
    assert list((tmp_path / "ro").iterdir()) == []


def test_overwrite_replaces_a_folder_only_when_the_new_one_is_complete(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    assert synthetic.main([str(out), "--train", "2", "--test", "1", "--npoints", "50"]) == 0
    before = snapshot(out)
    real, calls = synthetic.make_pair, []

    def failing(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise ValueError("generation failed half-way")
        return real(*a, **k)

    monkeypatch.setattr(synthetic, "make_pair", failing)
    capsys.readouterr()
    code, err = cli(synthetic.main, [out, "--train", "1", "--test", "1", "--npoints", "50", "--overwrite"], capsys)
    assert code == 2 and "Traceback" not in err  # the progress bar's lines, then the one-line error
    assert err.strip().splitlines()[-1] == "python -m fast.data.synthetic: error: generation failed half-way"
    assert snapshot(out) == before and not temporaries(tmp_path)  # the earlier data set, whole
    monkeypatch.setattr(synthetic, "make_pair", real)
    assert synthetic.main([str(out), "--train", "1", "--test", "0", "--npoints", "50", "--overwrite"]) == 0
    assert sorted(snapshot(out)) == ["train/000000.npz"]  # no pair of the earlier run is left to count


def test_an_interrupted_builtin_generation_is_cleaned_up(tmp_path):
    cache = tmp_path / "cache"
    stale = cache / ".synthetic-abc.tmp-999999999-deadbeef"
    (stale / "train").mkdir(parents=True)
    root = synthetic.builtin_dataset(cache_dir=cache, n_train=1, n_test=1, npoints=50, progress=False)
    assert not stale.exists() and (root / "params.json").exists()
    assert [p.name for p in cache.iterdir()] == [root.name]
