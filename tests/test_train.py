"""`python -m fast.train`: options, dry run, run folder, checkpoints, resume, schedules, bad config.

Runs on tiny FlyingThings3D-format folders written here (256 points a frame, a 4x thinner point
hierarchy), so the whole file takes seconds on 2 cores.
"""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

from fast.flownet3d import FlowNet3D
from fast.evaluation import verdict
from fast.train import main
from fast.training.config import QUICK, TrainConfig, bn_momentum, lr_factor

N_FILE = 320  # points per frame in the test files (>= the 256 the runs draw)


def write_ft3d(folder, count: int, seed: int, n: int = N_FILE) -> None:
    """`count` FT3D `.npz` pairs: a box of points moved rigidly, frame 2 sampled on its own."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(count):
        pts = rng.uniform([-3, -2, 4], [3, 2, 8], size=(n, 3))
        angle = rng.uniform(-0.1, 0.1)
        rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
        moved = pts @ rot.T + rng.uniform(-0.3, 0.3, size=3)
        pts2 = rng.permutation(moved + rng.normal(0, 0.01, size=moved.shape))
        color = rng.uniform(0, 1, size=(n, 3))
        np.savez(folder / f"{i:06d}.npz", points1=pts.astype(np.float32), points2=pts2.astype(np.float32),
                 color1=color.astype(np.float32), color2=rng.permutation(color).astype(np.float32),
                 flow=(moved - pts).astype(np.float32), valid_mask1=rng.uniform(size=n) < 0.9)


@pytest.fixture(scope="module")
def ft3d(tmp_path_factory):
    root = tmp_path_factory.mktemp("ft3d")
    write_ft3d(root / "train", 8, seed=1)
    write_ft3d(root / "test", 3, seed=2)
    return root


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))  # the normals cache of fast.data


def tiny(ft3d, runs, *extra) -> list[str]:
    return ["--data", str(ft3d), "--npoints", "256", "--sa-npoints", "64", "32", "16", "8", "--embedding-k", "16",
            "--batch-size", "4", "--workers", "0", "--threads", "1", "--runs-dir", str(runs), "--no-progress", *extra]


def test_help_lists_every_option_with_defaults(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--loss", "--input", "--data", "--resume", "--dry-run", "--preset", "--lambda-pp", "--sa-npoints"):
        assert opt in out
    assert "l2+pp+cos" in out and "(default: 0.001)" in out and f"[quick: {QUICK['npoints']}]" in out


def test_dry_run_writes_the_run_folder(ft3d, tmp_path, capsys):
    res = main(tiny(ft3d, tmp_path / "runs", "--dry-run", "--input", "xyz", "--loss", "l2+pp+cos"))
    run = res.run_dir
    assert run.name.endswith("-dry-run") and run.parent == tmp_path / "runs"
    cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    assert cfg.loss == "l2+pp+cos" and cfg.input == "xyz" and cfg.npoints == 256
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1 and rows[0]["epoch"] == "1" and rows[0]["step"] == "1"
    for key in ("train_loss", "train_l2", "train_pp", "train_cos", "val_epe", "val_acc05", "val_acc10", "val_ade",
                "val_outliers", "val_epe_zero", "lr", "epoch_time_s"):
        assert math.isfinite(float(rows[0][key])), key
    loss = float(rows[0]["train_loss"])
    parts = float(rows[0]["train_l2"]) + 1.3 * float(rows[0]["train_pp"]) + 0.9 * float(rows[0]["train_cos"])
    assert loss == pytest.approx(parts, rel=1e-6)
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    ckpt = torch.load(run / "last.pt", weights_only=True)
    for key in ("model", "optimizer", "scheduler", "epoch", "step", "config", "model_config", "rng"):
        assert key in ckpt
    assert ckpt["step"] == 1 and ckpt["epoch"] == 1 and (run / "best.pt").exists()
    assert {"python", "numpy", "torch"} <= set(ckpt["rng"][0])
    assert (run / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # loss and EPE per epoch
    assert not list(run.glob(".*tmp*"))  # atomic writes leave no temporary file behind
    out = capsys.readouterr().out
    assert "zero flow [flownet3d]" in out and "zero flow [hpl]" in out and "EPE" in out and "ACC05" in out
    assert "dry run: one batch through" in out and "epoch 1/" not in out  # not an epoch of the recipe's count
    assert "held-out pairs (3)" in out  # one batch of 4 holds all 3 held-out pairs: the table counts them


def _state(run):
    return torch.load(run / "last.pt", weights_only=True)


def test_resume_reaches_the_weights_of_an_uninterrupted_run(ft3d, tmp_path):
    common = ("--input", "rgb", "--loss", "l2+pp+cos", "--lr-decay-epochs", "1", "--workers", "1")
    full = main(tiny(ft3d, tmp_path, "--name", "full", "--epochs", "2", *common)).run_dir
    part = main(tiny(ft3d, tmp_path, "--name", "part", "--epochs", "1", *common)).run_dir
    main(["--resume", str(part), "--epochs", "2", "--no-progress"])
    a, b = _state(full), _state(part)
    assert a["epoch"] == b["epoch"] == 2 and a["step"] == b["step"] == 4
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:  # parameters and BatchNorm buffers, bit for bit (and the configuration)
        va, vb = a["model"][k], b["model"][k]
        assert torch.equal(va, vb) if torch.is_tensor(va) else va == vb, k
    for pa, pb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert all(torch.equal(pa[k], pb[k]) for k in ("exp_avg", "exp_avg_sq", "step"))
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"] == 2
    assert a["optimizer"]["param_groups"][0]["lr"] == pytest.approx(1e-3 * 0.7 ** 2)
    with open(part / "metrics.csv", newline="") as f:
        assert [r["epoch"] for r in csv.DictReader(f)] == ["1", "2"]
    torch.manual_seed(0)  # the run's initial weights (seed 0): training moved them
    init = FlowNet3D(TrainConfig.from_dict(a["config"]).model_config()).state_dict()
    assert not torch.equal(a["model"]["head.conv.weight"], init["head.conv.weight"])


def test_resume_refuses_to_change_the_recipe(ft3d, tmp_path, capsys):
    run = main(tiny(ft3d, tmp_path, "--name", "r", "--epochs", "1", "--input", "xyz")).run_dir
    with pytest.raises(SystemExit) as exc:
        main(["--resume", str(run), "--lr", "0.1"])
    assert exc.value.code == 2 and "--lr" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a fresh run into a folder that holds a checkpoint
        main(tiny(ft3d, tmp_path, "--name", "r", "--epochs", "1", "--input", "xyz"))
    assert "--resume" in capsys.readouterr().err


def test_embedding_init_zero_features_reaches_the_trained_model(ft3d, tmp_path):
    res = main(tiny(ft3d, tmp_path / "runs", "--dry-run", "--input", "xyz", "--embedding-init", "zero-features"))
    w = torch.load(res.run_dir / "last.pt", weights_only=True)["model"]["embedding.mlp.0.conv.weight"]
    features, dx = w[:, :-3], w[:, -3:]          # after one Adam step of lr 1e-3 from zero / from Glorot
    assert float(features.abs().max()) <= 1.01e-3 and float(dx.abs().max()) > 0.05
    assert TrainConfig.from_dict(json.loads((res.run_dir / "config.json").read_text())).embedding_init == "zero-features"


@pytest.mark.parametrize("args, option", [
    (["--lr", "-1"], "--lr"),
    (["--lr", "nan"], "--lr"),
    (["--batch-size", "0"], "--batch-size"),
    (["--lr-decay", "1.5"], "--lr-decay"),
    (["--bn-momentum", "2"], "--bn-momentum"),
    (["--lambda-pp", "-0.5"], "--lambda-pp"),
    (["--loss", "l3"], "--loss"),
    (["--input", "hsv"], "--input"),
    (["--embedding-init", "glorot"], "--embedding-init"),
    (["--npoints", "32"], "--sa-npoints"),
    (["--sa-npoints", "64", "128", "16", "8"], "--sa-npoints"),
    (["--epochs", "1.5"], "--epochs"),
    (["--sa-radii", "0.5", "-1", "2", "4"], "--sa-radii"),
    (["--no-such-option", "3"], "--no-such-option"),
    (["--synthetic-crop", "0"], "--synthetic-crop"),
    (["--synthetic-crop", "1.5"], "--synthetic-crop"),
])
def test_bad_options_are_errors_naming_the_option(args, option, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--runs-dir", str(tmp_path), *args])
    assert exc.value.code == 2
    assert option in capsys.readouterr().err


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError, match="--lr-min"):
        TrainConfig(lr=1e-4, lr_min=1e-3)
    with pytest.raises(ValueError, match="training config has unknown keys \\['lerning_rate'\\]"):
        TrainConfig.from_dict({"lerning_rate": 1e-3})
    cfg = TrainConfig(**{**QUICK, "loss": "sql2+cos"})
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert cfg.run_name() == (f"synthetic{QUICK['synthetic_train']}-crop{QUICK['synthetic_crop']:g}-xyz-sql2+cos"
                              f"-n{QUICK['npoints']}-b{QUICK['batch_size']}-e{QUICK['epochs']}-s0")
    assert cfg.model_config().sa_npoints == QUICK["sa_npoints"] and cfg.model_config().in_channels == 0
    assert cfg.model_config().sa_radii == (0.5, 1.0, 2.0, 4.0)
    assert cfg.model_config().length_unit == QUICK["length_unit"] == 0.1     # the quick run measures in dm
    assert TrainConfig().model_config().length_unit == 1.0                   # FlowNet3D's recipe: metres


def test_schedules_follow_flownet3d():
    cfg = TrainConfig()
    assert [lr_factor(cfg, e) for e in (0, 9, 10, 19, 20)] == pytest.approx([1, 1, 0.7, 0.7, 0.49])
    assert lr_factor(cfg, 10_000) == pytest.approx(1e-5 / 1e-3)  # floored at lr_min
    assert [bn_momentum(cfg, e) for e in (0, 10, 20, 30)] == pytest.approx([0.5, 0.25, 0.125, 0.0625])
    assert bn_momentum(cfg, 1000) == pytest.approx(0.01)  # TF's decay capped at 0.99


def test_the_verdict_compares_the_model_with_zero_flow():
    rows = [("FlowNet3D (l2) [flownet3d]", {"epe": 0.2, "acc10": 0.121}), ("zero flow [flownet3d]", {"epe": 0.4, "acc10": 0.039}),
            ("FlowNet3D (l2) [hpl]", {"epe": 9.0, "acc10": 0.0}), ("zero flow [hpl]", {"epe": 0.1, "acc10": 1.0})]
    assert verdict(rows) == ("EPE 0.2000 against 0.4000 for zero flow (0.50 x), ACC(0.10) 12.1 % against 3.9 %: "
                             "better than predicting no motion.")              # the first protocol's rows only
    worse = verdict([("m", {"epe": 0.333, "acc10": 0.02}), ("z", {"epe": 0.319, "acc10": math.nan})])
    assert worse.startswith("EPE 0.3330 against 0.3190 for zero flow (1.04 x), ACC(0.10) 2.0 % against n/a: "
                            "not better than predicting no motion.")
    assert "learnability.md" in worse


def test_lr_min_zero_is_the_schedule_flownet3d_ran():
    """TF FlowNet3D's train.py computes a 1e-5 floor into `learing_rate` and returns the unclipped rate:
    1e-3 * 0.7**15 = 4.7e-6 from epoch 150. `--lr-min 0` is that schedule; the default floors at 1e-5."""
    ran, meant = TrainConfig(lr_min=0.0), TrainConfig()
    assert ran.lr * lr_factor(ran, 150) == pytest.approx(1e-3 * 0.7 ** 15) == pytest.approx(4.75e-6, rel=1e-3)
    assert meant.lr * lr_factor(meant, 150) == pytest.approx(1e-5)
    assert all(lr_factor(ran, e) == lr_factor(meant, e) for e in range(130))     # they differ from epoch 130
    assert lr_factor(ran, 130) < lr_factor(meant, 130)
