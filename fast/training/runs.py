"""A run folder and what it holds: opening it for writing under its lock (`open_run_folder`, `RunFolder`),
where a run stands (`Position`), the checkpoint record (`checkpoint_record`) and resuming from it
(`resume_run`)."""
from __future__ import annotations

import fcntl
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from .._files import FileError, reading, remove_stale_temporaries
from ..checkpoint import CHECKPOINT_VERSION, load_checkpoint, load_state_strict
from .config import RESUME_OVERRIDES, TrainConfig, config_differences
from .distributed import Dist
from .rng import set_rng_state


#: what a checkpoint must hold to be resumed
RESUME_KEYS = ("model", "optimizer", "scheduler", "epoch", "step", "best_epe", "rng", "config")
RUN_FILES = ("config.json", "metrics.csv", "curves.png", "last.pt", "best.pt", "tensorboard", "DRY_RUN")  # what a run writes


class RunFolder:
    """A run folder opened for writing by this process (`open_run_folder`): held under an exclusive
    lock (``flock`` on ``<folder>/.lock``, released when the process ends, however it ends) until
    `close`, so no second process can write into it."""

    def __init__(self, path: Path, lock_fd: int | None):
        self.path, self._fd = path, lock_fd

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunFolder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _lock(path: Path) -> int:
    """An exclusive, non-blocking ``flock`` on ``path/.lock`` (its pid written in), or a ValueError."""
    lock = path / ".lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise ValueError(f"run folder {path} is in use by another process (pid {holder}): wait for it to end, "
                         f"or pick another --name") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def saved_config(path: Path) -> dict:
    with reading(path / "config.json", "run config") as p:
        saved = json.loads(p.read_text())
    if not isinstance(saved, dict):
        raise FileError(p, f"run config {p} is not a JSON object")
    return saved


def open_run_folder(cfg: TrainConfig, resume, dry_run: bool, main: bool = True) -> RunFolder:
    """The run folder, locked for this process (`RunFolder`), after checking that it may be written:

    * `resume`: the folder must hold a run (``config.json`` and ``last.pt``) of the same configuration
      as `cfg` (only `RESUME_OVERRIDES` may differ; ``--epochs`` only grow) that is not a dry run;
    * else ``<runs_dir>/<run name>`` (``-dry-run`` appended for a dry run), created if absent. A new
      run refuses a folder holding anything but the start of a run of the same configuration that
      never finished an epoch (no ``last.pt``: it is started afresh); a dry run refuses all but an
      earlier dry run (replaced).

    Temporary files left by a process killed mid-write are deleted. Processes other than the main
    one (`main` False) only get the path: they write nothing."""
    if resume is not None:
        path = Path(resume)
        if dry_run:
            raise ValueError(f"--dry-run cannot be combined with --resume {resume} (a dry run writes its own folder)")
        if not (path / "config.json").is_file():
            raise ValueError(f"--resume {resume}: no config.json there (not a run folder)")
    else:
        runs_dir = Path(cfg.runs_dir)
        if runs_dir.exists() and not runs_dir.is_dir():
            raise ValueError(f"--runs-dir {cfg.runs_dir} is a file, not a folder")
        path = runs_dir / (cfg.run_name() + ("-dry-run" if dry_run else ""))
        if path.exists() and not path.is_dir():
            raise ValueError(f"run folder {path} is a file, not a folder")
    if not main:
        return RunFolder(path, None)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd = _lock(path)
    except OSError as e:
        raise ValueError(f"run folder {path} cannot be written ({e.strerror or e})") from None
    folder = RunFolder(path, fd)
    try:
        remove_stale_temporaries(path, include_own=True)  # we hold the lock: no other writer is there
        _check_run_folder(folder.path, cfg, resume is not None, dry_run)
    except BaseException:
        folder.close()
        raise
    return folder


def _check_run_folder(path: Path, cfg: TrainConfig, resume: bool, dry_run: bool) -> None:
    """`open_run_folder`'s rules for what `path` holds (see there); clears what a fresh start replaces."""
    held = sorted(e.name for e in path.iterdir() if e.name != ".lock")
    is_dry = (path / "DRY_RUN").exists()
    if resume:
        if is_dry:
            raise ValueError(f"--resume {path}: a --dry-run folder cannot be resumed (run without --dry-run)")
        diff = config_differences(saved_config(path), cfg)
        if diff:
            raise ValueError(f"--resume {path}: the run's configuration differs: {'; '.join(diff)} "
                             f"(only {', '.join('--' + k.replace('_', '-') for k in RESUME_OVERRIDES)} may change)")
        saved_epochs = int(saved_config(path).get("epochs", cfg.epochs))
        if cfg.epochs < saved_epochs:
            raise ValueError(f"--resume {path}: --epochs {cfg.epochs} is fewer than the run's {saved_epochs}; "
                             f"a resumed run can only be extended")
        if not (path / "last.pt").is_file():
            raise ValueError(f"--resume {path}: no last.pt (the run ended before its first epoch did): start it "
                             f"again with the same options")
        return
    if not held:
        return
    if dry_run:
        if not is_dry:
            raise ValueError(f"run folder {path} holds something other than a dry run ({', '.join(held[:3])}); "
                             f"pick another --name")
    else:
        if is_dry:
            raise ValueError(f"run folder {path} holds a dry run; pick another --name")
        if (path / "last.pt").exists():
            raise ValueError(f"run folder {path} already holds a checkpoint: continue it with --resume {path}, "
                             f"or pick another --name")
        if not (path / "config.json").is_file() or set(held) - set(RUN_FILES):
            raise ValueError(f"run folder {path} is not empty and holds no run ({', '.join(held[:3])}); "
                             f"pick another --name")
        diff = config_differences(saved_config(path), cfg, allowed=())
        if diff:
            raise ValueError(f"run folder {path} holds a run of another configuration ({'; '.join(diff)}); "
                             f"pick another --name")
    for name in held:  # an earlier dry run, or a start of this run that never finished an epoch
        target = path / name
        shutil.rmtree(target) if target.is_dir() and not target.is_symlink() else target.unlink()


@dataclass
class Position:
    """Where a run stands: the epochs done, the optimiser steps taken, the lowest validation EPE yet."""

    epoch: int = 0
    step: int = 0
    best_epe: float = math.inf


#: the scale of every data set ``python -m fast.train`` reads, relative to metres (the built-in data,
#: FlyingThings3D, KITTI and HPLFlowNet's layout are all in metres)
DATA_SCALE = 1.0


def checkpoint_record(cfg: TrainConfig, model, optimizer, scheduler, at: Position, row: dict, rngs: list,
                      dry_run: bool = False) -> dict:
    """What `last.pt` and `best.pt` hold: everything `resume_run` restores, the configurations (the
    model's for `fast.evaluate`), what the model is trained at (``npoints``, ``data_scale``:
    `fast.checkpoint.TrainedAt`) and the epoch's metrics row."""
    return {"version": CHECKPOINT_VERSION, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(), "epoch": at.epoch, "step": at.step, "best_epe": at.best_epe,
            "config": cfg.to_dict(), "model_config": cfg.model_config().to_dict(), "rng": rngs, "metrics": row,
            "npoints": cfg.npoints, "data_scale": DATA_SCALE, "dry_run": bool(dry_run)}


def resume_run(path: Path, cfg: TrainConfig, model, optimizer, scheduler, ctx: Dist) -> Position:
    """Load the checkpoint `path` into the model, the optimiser, the schedule and this process's RNGs
    (its own where the run had as many processes, else the first's); returns where it stood. A
    checkpoint of another configuration than `cfg` (beyond `RESUME_OVERRIDES`) or of a dry run is a
    `ValueError`."""
    ckpt = load_checkpoint(path, map_location="cpu")  # RNG states must stay on the CPU
    if ckpt.get("dry_run"):
        raise ValueError(f"checkpoint {path} is a --dry-run's: it cannot be resumed")
    diff = config_differences(ckpt.get("config") or {}, cfg)
    if diff:
        raise ValueError(f"checkpoint {path} is of another configuration: {'; '.join(diff)}")
    if ckpt.get("version") != CHECKPOINT_VERSION or any(k not in ckpt for k in RESUME_KEYS):
        raise ValueError(f"checkpoint {path} cannot be resumed: it is not a version-{CHECKPOINT_VERSION} training "
                         f"checkpoint with {', '.join(RESUME_KEYS)}")
    load_state_strict(model, ckpt["model"], f"checkpoint {path}", ckpt.get("model_config"))
    optimizer.load_state_dict(ckpt["optimizer"])
    scheduler.load_state_dict(ckpt["scheduler"])
    rngs = ckpt["rng"]
    set_rng_state(rngs[ctx.rank] if len(rngs) == ctx.world else rngs[0])
    return Position(ckpt["epoch"], ckpt["step"], ckpt["best_epe"])
