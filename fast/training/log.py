"""What the main process of a training run writes: `RunLog` (``config.json``, ``metrics.csv`` through
`MetricsCSV`, TensorBoard scalars, the checkpoints, ``curves.png`` and the printed lines)."""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter

from .._files import reading, save_torch, write_atomic
from ..figures import write_curves
from .config import TrainConfig
from .distributed import Dist
from .objective import loss_names
from .runs import Position


class MetricsCSV:
    """`metrics.csv`: one row per epoch, the whole file rewritten atomically at each row (a kill
    never leaves half a row); on resume, rows after the checkpoint's epoch are dropped."""

    def __init__(self, path: Path, columns: list[str], keep_epochs: int | None = None):
        self.path, self.columns, self.rows = path, columns, []
        if keep_epochs is not None and path.exists():
            with reading(path, "metrics file") as p, open(p, newline="") as f:
                self.rows = [r for r in csv.DictReader(f) if int(r["epoch"]) <= keep_epochs]
        self._write()

    def append(self, row: dict) -> None:
        self.rows.append(row)
        self._write()

    def _write(self) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.columns, lineterminator="\n")
        w.writeheader()
        w.writerows({k: r.get(k, "") for k in self.columns} for r in self.rows)
        write_atomic(self.path, buf.getvalue())


class RunLog:
    """What the main process writes: `config.json`, `metrics.csv`, TensorBoard scalars, the
    checkpoints and the printed lines (the other processes write nothing). `resumed`: the position
    of the checkpoint a resumed run starts from, whose later rows and scalars are dropped."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, ctx: Dist, resumed: Position | None = None,
                 dry_run: bool = False):
        self.run_dir, self.cfg, self.main, self.dry_run = run_dir, cfg, ctx.main, dry_run
        if not self.main:
            return
        columns = ["epoch", "step", "lr", "bn_momentum", *(f"train_{t}" for t in loss_names(cfg)),
                   "val_epe", "val_acc05", "val_acc10", "val_ade", "val_outliers", "val_epe_zero",
                   "train_samples_per_s", "epoch_time_s"]
        if dry_run:  # marks the folder: never resumed, replaced by the next dry run
            write_atomic(run_dir / "DRY_RUN", "a --dry-run of python -m fast.train: not a run to resume\n")
        write_atomic(run_dir / "config.json", json.dumps(cfg.to_dict(), indent=2) + "\n")
        self.csv = MetricsCSV(run_dir / "metrics.csv", columns, keep_epochs=None if resumed is None else resumed.epoch)
        self.writer = SummaryWriter(log_dir=str(run_dir / "tensorboard"), purge_step=None if resumed is None else resumed.step)

    def say(self, text: str) -> None:
        if self.main:
            print(text, flush=True)

    def step(self, values: dict[str, float], step: int) -> None:
        if self.main:
            for name, value in values.items():
                self.writer.add_scalar(f"train/{name}", value, step)

    def epoch(self, row: dict, ckpt: dict, improved: bool) -> None:
        """The epoch's row in metrics.csv and TensorBoard, `last.pt` (and `best.pt` if `improved`), a line."""
        if not self.main:
            return
        self.csv.append(row)
        for k, v in row.items():
            if k not in ("epoch", "step"):
                self.writer.add_scalar(k.replace("_", "/", 1) if k.startswith(("train_", "val_")) else f"opt/{k}",
                                       v, row["step"])
        self.writer.flush()
        save_torch(ckpt, self.run_dir / "last.pt")
        if improved:
            save_torch(ckpt, self.run_dir / "best.pt")
        write_curves(self.run_dir / "curves.png", self.csv.rows, title=self.run_dir.name)
        self.say(self.epoch_line(row))

    def epoch_line(self, row: dict) -> str:
        """The printed line of an epoch; a dry run's says what it ran instead of an epoch count."""
        figures = (f"loss {row['train_loss']:.4f}  val EPE {row['val_epe']:.4f} (zero flow {row['val_epe_zero']:.4f})  "
                   f"ACC05 {100 * row['val_acc05']:.1f} %")
        if self.dry_run:
            return f"dry run: one batch through data, forward, loss, backward, step, validation, checkpoint, logs: {figures}"
        return f"epoch {row['epoch']}/{self.cfg.epochs}: {figures}  {row['train_samples_per_s']:.1f} samples/s"

    def close(self, text: str) -> None:
        if self.main:
            self.writer.close()
            self.say(text)
