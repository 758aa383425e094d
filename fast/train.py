"""`python -m fast.train`: train FlowNet3D with the FlowNet3D++ losses.

With no arguments it trains a scaled-down FlowNet3D on the built-in procedural data set
(`fast.data.synthetic`, generated and cached on first use) in a few minutes on 2 CPU cores and ends with a
table of held-out metrics beside the zero-flow baseline. With `--data DIR` (FlowNet3D's processed
FlyingThings3D, or any folder of that format with `train/` and `test/`) the defaults are FlowNet3D's
training recipe, which FlowNet3D++ keeps:

* Adam, learning rate 1e-3, staircase decay x0.7 every 10 epochs (FlowNet3D: every 200k samples,
  about 10 epochs of its 20k pairs), floored at 1e-5 (`--lr-min`: FlowNet3D's `train.py` computes that
  floor but returns the unclipped rate, its `learing_rate` typo, so its rate fell to 4.7e-6 by epoch
  150; `--lr-min 0` reproduces that); batch 16; 2048 points per frame drawn at random
  from the file's 8192, afresh every epoch; 151 epochs; no weight decay, no augmentation.
* BatchNorm momentum following TensorFlow's `bn_decay` schedule, 0.5 -> 0.99 in TF's terms
  (PyTorch momentum 0.5, halved with every learning-rate step, floored at 0.01).
* Xavier-initialised weights (in `fast.flownet3d`).

The loss is selectable: `l2` (the paper's L2, the mean norm of the error), `sql2` (FlowNet3D's
`||error||^2 / 2`, averaged over the valid points where TF averages over all), each optionally plus
`pp` (point-to-plane, Eq. 2, weight 1.3) and `cos` (cosine distance, weight 0.9): `l2+pp+cos` is
FlowNet3D++.

Each run writes `runs/<name>/` (the name made of the data, the input, the loss, the sizes and the seed):
`config.json`, `metrics.csv` (one row per epoch: training loss terms, validation EPE / ACC05 / ACC10 /
ADE / outliers, learning rate, time), `curves.png` (the training loss and the validation EPE beside zero
flow's, per epoch, redrawn after each), TensorBoard scalars (`tensorboard --logdir runs`), and the
checkpoints `last.pt` (every epoch) and `best.pt` (lowest validation EPE) with model, optimiser,
scheduler, step, epoch, configuration and RNG states, each written atomically (a temporary file
renamed into place; a full disk or a kill mid-save leaves the previous file). A run folder is locked
by the process writing it, and a new run refuses a folder that holds a run, so two runs never share
one. `--resume RUN_DIR` continues a run of the same configuration (only `RESUME_OVERRIDES` may
change, `--epochs` only upwards; never a `--dry-run` folder) to the same weights an uninterrupted
run reaches. Under `torchrun --nproc_per_node=N`
the same command trains with DistributedDataParallel (gloo on CPU, nccl on GPU); `--batch-size` stays
the global batch, split over the processes.
"""
from __future__ import annotations

import argparse
import csv
import ctypes
import dataclasses
import fcntl
import io
import json
import math
import os
import random
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler, Subset
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from reference.flownet3d_config import dataclass_from_dict  # the plain-table reader (no computation)

from ._checks import as_device, as_int, as_positive
from ._cli import USER_ERRORS, ArgumentParser
from ._files import FileError, reading, remove_stale_temporaries, save_torch, write_atomic
from .data.datasets import FlyingThings3D
from .data.hplflownet import HPLFlowNet, is_hpl_folder
from .data.synthetic import builtin_dataset
from .evaluate import (
    PROTOCOLS, evaluate_model, format_table, load_checkpoint, load_state_strict, summarise, summary_rows,
)
from .figures import write_curves
from .flownet3d import FlowNet3D, FlowNet3DConfig, bn_momentum_at
from .losses import cosine_loss, l2_loss, point_to_plane_loss, squared_l2_loss

#: What --resume may change: --epochs (only upwards: extending a run) and how it is run (processes
#: and device), none of which changes what an epoch computes (--val-samples would: it changes the
#: validation that picks best.pt, so it is fixed like the rest).
RESUME_OVERRIDES = ("epochs", "workers", "threads", "device")
LOSSES = ("l2", "l2+pp", "l2+cos", "l2+pp+cos", "sql2", "sql2+pp", "sql2+cos", "sql2+pp+cos")
CHECKPOINT_VERSION = 1
RESUME_KEYS = ("model", "optimizer", "scheduler", "epoch", "step", "best_epe", "rng", "config")


def _opt(default, help: str, **meta):
    """A config field with its `--help` text (and optional argparse `choices`/`nargs`)."""
    return field(default=default, metadata={"help": help, **meta})


@dataclass
class TrainConfig:
    """Everything a training run depends on; the defaults are FlowNet3D's recipe (module docstring).

    `QUICK` (below) overrides the sizes for the few-minute run on the built-in data. Bad values raise
    `ValueError` naming the option; `from_dict` refuses unknown keys.
    """

    # --- data
    data: str | None = _opt(None, "FlyingThings3D-format folder (train/ and test/, or FlowNet3D's TRAIN_*/TEST_* "
                                  "files, or HPLFlowNet's train/ and val/ folders of pc1.npy, pc2.npy); "
                                  "none = the built-in procedural data set")
    synthetic_train: int = _opt(2000, "built-in data set only: training pairs to generate (cached)")
    synthetic_test: int = _opt(200, "built-in data set only: held-out pairs to generate (cached)")
    synthetic_points: int = _opt(8192, "built-in data set only: points per frame stored in each file "
                                       "(FlowNet3D's files: 8192)")
    synthetic_crop: float = _opt(1.0, "built-in data set only: keep this fraction of each image side, centred "
                                      "(a narrower view: the same points sample the scene 1/crop^2 times more densely)")
    npoints: int = _opt(2048, "points per frame, drawn at random from each file (FlowNet3D: 2048 of 8192)")
    input: str = _opt("rgb", "network input: rgb = colours as point features (FlowNet3D's model_concat_upsa), "
                             "xyz = coordinates only", choices=("rgb", "xyz"))
    # --- model (the layer widths are always the paper's; these scale the point counts down)
    sa_npoints: tuple = _opt((1024, 256, 64, 16), "points kept by farthest point sampling at sa1..sa4 "
                                                   "(FlowNet3D: 1024 256 64 16 for 2048 input points)", nargs=4)
    sa_radii: tuple = _opt((0.5, 1.0, 2.0, 4.0), "ball-query radii of sa1..sa4 in metres (FlowNet3D: 0.5 1 2 4 for "
                                                  "2048 points; sparser clouds want larger ones)", nargs=4)
    embedding_k: int = _opt(64, "frame-2 neighbours per frame-1 point in the flow embedding (FlowNet3D: 64)")
    embedding_init: str = _opt("xavier", "initial weights of the flow embedding's first layer on the frames' "
                                         "features: xavier (FlowNet3D's Glorot) or zero-features (zero, the "
                                         "displacement's kept: a much shorter zero-flow plateau on the "
                                         "translation probe, benchmarks/results/learnability.md)",
                               choices=("xavier", "zero-features"))
    length_unit: float = _opt(1.0, "the network's unit of length in metres: it computes on coordinates / unit and "
                                   "returns unit x its output (FlowNet3D: 1; the quick preset: 0.1, which cuts "
                                   "the zero-flow plateau, benchmarks/results/learnability.md)")
    # --- loss
    loss: str = _opt("l2+pp+cos", "training loss: l2 (mean error norm, the paper's), sql2 (FlowNet3D's "
                                  "mean squared error / 2), +pp point-to-plane, +cos cosine distance; "
                                  "l2+pp+cos is FlowNet3D++", choices=LOSSES)
    lambda_pp: float = _opt(1.3, "weight of the point-to-plane term (the paper's best)")
    lambda_cos: float = _opt(0.9, "weight of the cosine-distance term (the paper's best)")
    # --- optimisation
    epochs: int = _opt(151, "training epochs (FlowNet3D: 151; FlowNet3D++'s best rows: 200)")
    batch_size: int = _opt(16, "pairs per optimiser step, over all processes (FlowNet3D: 16)")
    lr: float = _opt(1e-3, "Adam learning rate at the start (FlowNet3D: 1e-3)")
    lr_decay: float = _opt(0.7, "staircase learning-rate factor (FlowNet3D: 0.7)")
    lr_decay_epochs: int = _opt(10, "epochs between learning-rate (and BatchNorm momentum) steps "
                                    "(FlowNet3D: 200k samples, about 10 epochs)")
    lr_min: float = _opt(1e-5, "floor of the learning rate, 0 = none (FlowNet3D's train.py computes a 1e-5 "
                               "floor but returns the unclipped rate, 4.7e-6 by epoch 150: --lr-min 0 is what it ran)")
    bn_momentum: float = _opt(0.5, "initial BatchNorm momentum, PyTorch's convention = 1 - TF decay "
                                   "(FlowNet3D: TF bn_decay 0.5)")
    bn_momentum_decay: float = _opt(0.5, "BatchNorm momentum factor at each step (FlowNet3D: 0.5)")
    bn_momentum_min: float = _opt(0.01, "floor of the BatchNorm momentum (FlowNet3D: TF decay capped at 0.99)")
    # --- run
    seed: int = _opt(0, "seed of the weights, the point sampling and the data order")
    val_samples: int = _opt(0, "held-out pairs evaluated each epoch (0 = all)")
    workers: int = _opt(2, "DataLoader worker processes per training process")
    threads: int = _opt(0, "torch CPU threads per process (0 = $OMP_NUM_THREADS if set, else the usable cores "
                           "/ local processes)")
    device: str = _opt("auto", "torch device (auto = the local GPU if there is one, else cpu)")
    deterministic: bool = _opt(False, "torch.use_deterministic_algorithms (bit-exact reruns on GPU, slower)")
    runs_dir: str = _opt("runs", "parent folder of the run folders")
    name: str = _opt("", "run folder name (empty = made from the data, input, loss, sizes and seed)")

    def __post_init__(self):
        def flag(name):
            return "--" + name.replace("_", "-")

        for name, low in (("synthetic_train", 1), ("synthetic_test", 1), ("synthetic_points", 1), ("npoints", 1),
                          ("embedding_k", 1), ("epochs", 1), ("batch_size", 1), ("lr_decay_epochs", 1), ("seed", 0),
                          ("val_samples", 0), ("workers", 0), ("threads", 0)):
            setattr(self, name, as_int(getattr(self, name), flag(name), low=low))
        for name, allow_zero in (("lambda_pp", True), ("lambda_cos", True), ("lr", False), ("lr_min", True),
                                 ("lr_decay", False), ("bn_momentum", False), ("bn_momentum_decay", False),
                                 ("bn_momentum_min", True), ("synthetic_crop", False), ("length_unit", False)):
            setattr(self, name, as_positive(getattr(self, name), flag(name), allow_zero=allow_zero))
        for name in ("lr_decay", "bn_momentum", "bn_momentum_decay", "bn_momentum_min", "synthetic_crop"):
            if getattr(self, name) > 1:
                raise ValueError(f"{flag(name)} must be <= 1, got {getattr(self, name)}")
        if self.lr_min > self.lr:
            raise ValueError(f"--lr-min ({self.lr_min}) must not exceed --lr ({self.lr})")
        for name in ("input", "loss", "embedding_init"):
            choices = TrainConfig.__dataclass_fields__[name].metadata["choices"]
            if getattr(self, name) not in choices:
                raise ValueError(f"{flag(name)} must be one of {', '.join(choices)}; got {getattr(self, name)!r}")
        try:
            self.sa_npoints = tuple(as_int(v, "--sa-npoints", low=1) for v in self.sa_npoints)
        except TypeError:
            raise ValueError(f"--sa-npoints must be 4 integers, got {self.sa_npoints!r}") from None
        if not isinstance(self.sa_radii, (tuple, list)) or len(self.sa_radii) != 4:
            raise ValueError(f"--sa-radii must be 4 numbers (sa1..sa4), got {self.sa_radii!r}")
        self.sa_radii = tuple(as_positive(v, "--sa-radii") for v in self.sa_radii)
        if len(self.sa_npoints) != 4:
            raise ValueError(f"--sa-npoints must be 4 integers (sa1..sa4), got {self.sa_npoints!r}")
        if self.data is None and self.npoints > self.synthetic_points:
            raise ValueError(f"--npoints {self.npoints} exceeds the --synthetic-points {self.synthetic_points} "
                             f"stored per frame")
        if self.sa_npoints[0] > self.npoints:
            raise ValueError(f"--sa-npoints: sa1 keeps {self.sa_npoints[0]} points, more than --npoints "
                             f"{self.npoints} per frame")
        if self.data is not None and not isinstance(self.data, str):
            self.data = str(self.data)
        for name in ("device", "runs_dir", "name"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"{flag(name)} must be a string, got {getattr(self, name)!r}")
        if "/" in self.name or self.name in (".", ".."):
            raise ValueError(f"--name must be a plain folder name, got {self.name!r}")
        if not isinstance(self.deterministic, bool):
            raise ValueError(f"--deterministic must be true or false, got {self.deterministic!r}")
        self.model_config()  # the network must accept the sizes (its own checks name the field)

    def model_config(self):
        """The `fast.flownet3d.FlowNet3DConfig` of this run: the paper's widths, these point counts."""
        try:
            return FlowNet3DConfig(features=self.input, sa_npoints=self.sa_npoints, sa_radii=self.sa_radii,
                                   embedding_k=self.embedding_k, bn_momentum=self.bn_momentum,
                                   length_unit=self.length_unit)
        except ValueError as e:
            raise ValueError(f"--sa-npoints / --sa-radii / --embedding-k / --length-unit: {e}") from None

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """Inverse of `to_dict`: unknown keys are an error, missing ones take the defaults."""
        return dataclass_from_dict(cls, d, "training config")

    def run_name(self) -> str:
        """The run folder's name: `<data>-<input>-<loss>-n<points>-b<batch>-e<epochs>-s<seed>`."""
        if self.name:
            return self.name
        data = Path(self.data).name if self.data else f"synthetic{self.synthetic_train}"
        if not self.data and self.synthetic_crop != 1.0:
            data += f"-crop{self.synthetic_crop:g}"
        return f"{data}-{self.input}-{self.loss}-n{self.npoints}-b{self.batch_size}-e{self.epochs}-s{self.seed}"


#: The built-in quick run (`python -m fast.train` with neither --data nor --preset): XYZ-FlowNet3D++
#: (`xyz` input, loss l2+pp+cos) with FlowNet3D's recipe on smaller problems, so that it ends below
#: zero flow within 10 minutes on 2 CPU cores: 640 + 64 generated pairs of 1024 points a frame in the
#: central half of the image (`--synthetic-crop 0.5`: 4x denser views, the flow large against the
#: point spacing), 256 drawn per frame, the point hierarchy of `FlowNet3DConfig.small()` (npoint 128
#: 64 16 8, flow-embedding k 16; radii and layer widths unchanged), batch 8, 20 epochs with the
#: learning-rate and BatchNorm steps every 8, and the network measuring lengths in decimetres
#: (`--length-unit 0.1`; FlowNet3D's 1 m leaves it at zero flow's EPE for thousands of steps:
#: benchmarks/results/plateau.md). Doubling the radii for the sparse clouds did worse (0.51 vs 0.38).
QUICK = dict(synthetic_train=640, synthetic_test=64, synthetic_points=1024, synthetic_crop=0.5, npoints=256,
             input="xyz", sa_npoints=(128, 64, 16, 8), embedding_k=16, length_unit=0.1, epochs=20, batch_size=8,
             lr_decay_epochs=8, workers=0)
PRESETS = {"flownet3d": {}, "quick": QUICK}


# --------------------------------------------------------------------------------------------------
# schedules
# --------------------------------------------------------------------------------------------------
def lr_factor(cfg: TrainConfig, epoch: int) -> float:
    r"""Learning-rate multiplier at `epoch` (0-based): FlowNet3D's staircase with the floor it meant to have,
    $\max(\gamma^{\lfloor e / E_d \rfloor}, \mathrm{lr}_{min} / \mathrm{lr})$."""
    return max(cfg.lr_decay ** (epoch // cfg.lr_decay_epochs), cfg.lr_min / cfg.lr)


def bn_momentum(cfg: TrainConfig, epoch: int) -> float:
    r"""BatchNorm momentum at `epoch` (PyTorch's convention): TF FlowNet3D's staircase
    `bn_decay = min(0.99, 1 - 0.5 \cdot 0.5^{\lfloor s / S_d \rfloor})` as `1 - bn_decay`, its steps
    counted in epochs like the learning rate's (`fast.flownet3d.bn_momentum_at` with epochs for samples)."""
    return bn_momentum_at(epoch, cfg.bn_momentum, cfg.bn_momentum_decay, every=cfg.lr_decay_epochs,
                          floor=cfg.bn_momentum_min)


# --------------------------------------------------------------------------------------------------
# processes, devices, RNG
# --------------------------------------------------------------------------------------------------
@dataclass
class Dist:
    """This process's place in a (possibly single-process) run."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(cfg: TrainConfig) -> Dist:
    """Join the torchrun process group if there is one (`WORLD_SIZE` > 1) and pick the device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    if cfg.device == "auto":
        device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    else:
        device = as_device(cfg.device)
        if device.type == "cuda" and world > 1 and device.index is None:
            device = torch.device(f"cuda:{local_rank}")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if world > 1 and cfg.batch_size % world:
        raise ValueError(f"--batch-size {cfg.batch_size} must be divisible by the {world} processes")
    return Dist(rank, world, local_rank, local_world, device)


def set_threads(cfg: TrainConfig, ctx: Dist) -> int:
    """CPU threads per process: --threads; else $OMP_NUM_THREADS when set (torchrun sets it to 1 for
    several local processes); else the cores this process may use, shared by the local processes."""
    n = cfg.threads
    if not n and os.environ.get("OMP_NUM_THREADS", "").isdigit():
        n = int(os.environ["OMP_NUM_THREADS"])
    if not n:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        n = max(1, cores // ctx.local_world)
    torch.set_num_threads(n)
    return n


def keep_freed_memory() -> bool:
    """glibc only: serve every allocation from the heap (``M_MMAP_MAX`` 0) and never trim it
    (``M_TRIM_THRESHOLD`` 2 GiB), so a freed tensor's pages are reused by the next one instead of
    being returned to the kernel and faulted in, zero-filled, again (by default glibc maps blocks
    above 32 MiB, such as every ``(B, M, K, C)`` tensor at batch 16, fresh each time). An A/B in fresh
    processes (`benchmarks/allocator_ab.py`, `benchmarks/results/train.md`): the paper network at
    batch 16 takes about 1.5x less CPU a step with it (a million page faults a step spared) and
    holds 0.6-0.8 GiB more at its peak; the quick run's tensors stay below the threshold and it
    makes no measurable difference there. So `train` calls it on every CPU run. The same as
    ``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=2147483647`` in the environment. False where
    unavailable (not glibc)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_max = -1, -4
        return bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 2**31 - 1))
    except (OSError, AttributeError):
        return False


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _worker_init(worker_id: int) -> None:
    """Seed Python's and NumPy's global RNGs in a DataLoader worker from its torch seed (which the
    loader derives from its generator, itself seeded per epoch), so augmentations stay repeatable."""
    s = torch.initial_seed() % 2**32
    random.seed(s)
    np.random.seed(s)


def rng_state() -> dict:
    """Python, NumPy, torch (and CUDA) RNG states in a form `torch.load(weights_only=True)` accepts."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"python": random.getstate(), "torch": torch.get_rng_state(),
             "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(_tuples(state["python"]))
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def _tuples(x):
    return tuple(_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


# --------------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------------
def data_root(cfg: TrainConfig, ctx: Dist, progress: bool = True) -> Path:
    """The data folder: --data, or the built-in set (generated by rank 0 once, then cached; `progress`: its bar)."""
    if cfg.data is not None:
        root = Path(cfg.data).expanduser()
        if not root.is_dir():
            raise ValueError(f"--data {cfg.data}: not a folder")
        return root

    def make():
        return builtin_dataset(n_train=cfg.synthetic_train, n_test=cfg.synthetic_test, seed=0,
                               npoints=cfg.synthetic_points, progress=progress and ctx.main, crop=cfg.synthetic_crop)

    root = make() if ctx.main else None  # rank 0 generates, the others then find it cached
    if ctx.world > 1:
        dist.barrier()
    return Path(root if ctx.main else make())


def build_datasets(cfg: TrainConfig, ctx: Dist, progress: bool = True):
    """`(root, training set, held-out set)`: the FlyingThings3D-format pairs of `data_root`, the
    held-out ones cut to --val-samples; every file is read once first (a bad one is a `ValueError`
    naming it); too few pairs for the batch or the processes is an error."""
    root = data_root(cfg, ctx, progress)
    if is_hpl_folder(root):  # HPLFlowNet's pc1.npy / pc2.npy folders: train/ and val/
        train_set = HPLFlowNet(root, npoints=cfg.npoints, train=True, seed=cfg.seed)
        val_set = HPLFlowNet(root, npoints=cfg.npoints, train=False, seed=cfg.seed)
    else:
        train_set = FlyingThings3D(root, npoints=cfg.npoints, train=True, seed=cfg.seed)
        val_set = FlyingThings3D(root, npoints=cfg.npoints, train=False, seed=cfg.seed)
    for dataset in (train_set, val_set):
        dataset.check()  # a bad file is found now, not when first drawn epochs later
    if cfg.val_samples:
        val_set = Subset(val_set, range(min(cfg.val_samples, len(val_set))))
    if len(val_set) < ctx.world:
        raise ValueError(f"{len(val_set)} held-out pairs cannot be shared by {ctx.world} processes")
    if len(train_set) < cfg.batch_size:
        raise ValueError(f"--batch-size {cfg.batch_size} exceeds the {len(train_set)} training pairs in {root}")
    return root, train_set, val_set


# --------------------------------------------------------------------------------------------------
# losses, validation, results
# --------------------------------------------------------------------------------------------------
def loss_terms(cfg: TrainConfig, batch: dict, pred: torch.Tensor) -> dict[str, torch.Tensor]:
    r"""The loss and its terms: `{"loss": total, "l2" | "sql2": ..., "pp": ..., "cos": ...}`,
    $\mathcal{L} = \mathcal{L}_2 + \lambda_{pp} \mathcal{L}_{pp} + \lambda_{\cos} \mathcal{L}_{\cos}$
    (the paper's Eq. 3, its cosine term as the distance `1 - cos`, docs/SPECIFICATION.md, Losses)."""
    gt, mask = batch["flow"], batch["mask"]  # (B, N, 3), (B, N)
    base, *extra = cfg.loss.split("+")
    terms = {base: (l2_loss if base == "l2" else squared_l2_loss)(pred, gt, mask)}
    if "pp" in extra:
        terms["pp"] = point_to_plane_loss(batch["pc1"], pred, batch["pc2"], batch["normals2"], mask)
    if "cos" in extra:
        terms["cos"] = cosine_loss(pred, gt, mask)
    total = terms[base] + cfg.lambda_pp * terms.get("pp", 0.0) + cfg.lambda_cos * terms.get("cos", 0.0)
    return {"loss": total, **terms}


def describe(cfg: TrainConfig) -> str:
    """One line with the sizes and the recipe of a run."""
    return (f"{cfg.input} FlowNet3D (sa npoints {' '.join(map(str, cfg.sa_npoints))}, radii "
            f"{' '.join(f'{r:g}' for r in cfg.sa_radii)}, embedding k {cfg.embedding_k}), "
            f"{cfg.npoints} points a frame, loss {cfg.loss}, {cfg.epochs} epochs of batch {cfg.batch_size}, "
            f"Adam lr {cfg.lr:g} x{cfg.lr_decay:g} every {cfg.lr_decay_epochs} epochs")


def _to(batch: dict, device, dtype) -> dict:
    return {k: (v.to(device, dtype) if v.is_floating_point() else v.to(device)) if torch.is_tensor(v) else v
            for k, v in batch.items()}


def _mean_over_processes(values: dict[str, float], ctx: Dist) -> dict[str, float]:
    if ctx.world == 1:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=ctx.device)
    dist.all_reduce(t)
    return {k: float(v) / ctx.world for k, v in zip(keys, t.tolist())}


def sync_buffers(model: torch.nn.Module, ctx: Dist) -> None:
    """Copy rank 0's BatchNorm statistics to every process. DDP broadcasts buffers at the start of each
    forward, but that forward then updates them with each process's own batch; without this the
    processes would end every epoch (and validate, and save) with slightly different statistics."""
    if ctx.world > 1:
        for b in model.buffers():
            dist.broadcast(b, 0)


def validate(model, val_set, cfg: TrainConfig, ctx: Dist, max_batches=None) -> dict:
    """Per-sample metrics (model and zero flow, both protocols) over the held-out pairs, each process
    evaluating every `world`-th pair and all of them receiving the union."""
    shard = Subset(val_set, range(ctx.rank, len(val_set), ctx.world)) if ctx.world > 1 else val_set
    loader = DataLoader(shard, batch_size=max(1, cfg.batch_size // ctx.world), shuffle=False,
                        num_workers=cfg.workers)
    results = evaluate_model(model, loader, ctx.device, PROTOCOLS, max_batches=max_batches)
    if ctx.world > 1:
        parts = [None] * ctx.world
        dist.all_gather_object(parts, results)
        results = {who: {p: {k: np.concatenate([r[who][p][k] for r in parts]) for k in d}
                         for p, d in by_p.items()} for who, by_p in parts[0].items()}
    return results


@dataclass
class TrainResult:
    """What `train` returns: the run folder, the trained model (unwrapped, on its device), one dict per
    epoch as in metrics.csv, and the final held-out summaries `(label, figures)`."""

    run_dir: Path
    model: torch.nn.Module
    history: list = field(default_factory=list)
    summary: list = field(default_factory=list)


def _summary_of(results: dict) -> dict[str, float]:
    s = summarise(results["model"]["flownet3d"])
    return {"val_epe": s["epe"], "val_acc05": s["acc05"], "val_acc10": s["acc10"], "val_ade": s["ade_deg"],
            "val_outliers": s["outliers"], "val_epe_zero": summarise(results["zero"]["flownet3d"])["epe"]}


# --------------------------------------------------------------------------------------------------
# training: `train`, then its steps in the order it takes them
# --------------------------------------------------------------------------------------------------
def train(cfg: TrainConfig, resume: str | os.PathLike | None = None, dry_run: bool = False,
          progress: bool | None = None) -> TrainResult:
    """Train FlowNet3D as `cfg` says (continuing the run folder `resume` if given; see the module
    docstring). `dry_run` takes one batch through everything (data, forward, loss, backward, step,
    validation, checkpoint, logs) into `<name>-dry-run/`. `progress` (default: stderr is a terminal)
    shows a tqdm bar with the loss. Works in a single process and under torchrun (DDP)."""
    ctx = init_distributed(cfg)
    threads = set_up_process(cfg, ctx)
    with open_run_folder(cfg, resume, dry_run, main=ctx.main) as run:  # locked until the run ends
        run_dir = run.path
        root, train_set, val_set = build_datasets(cfg, ctx, progress is not False)
        seed_everything(cfg.seed)
        model, optimizer, scheduler = build_model(cfg, ctx.device)  # same initial weights in every process
        at = resume_run(run_dir / "last.pt", cfg, model, optimizer, scheduler, ctx) if resume is not None else Position()
        net = (DistributedDataParallel(model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
               if ctx.world > 1 else model)  # buffers broadcast from rank 0: DDP's default (its flag warns, deprecated)
        batches = TrainBatches(train_set, cfg, ctx)
        log = RunLog(run_dir, cfg, ctx, at if resume is not None else None, dry_run=dry_run)
        log.say(f"run {run_dir}: {len(train_set)} training / {len(val_set)} held-out pairs from {root}, "
                f"{ctx.world} process(es) on {ctx.device}, {threads} thread(s) each\n{describe(cfg)}")
        progress = sys.stderr.isatty() if progress is None else progress
        history, results = [], None
        for epoch in range(at.epoch, at.epoch + 1) if dry_run else range(at.epoch, cfg.epochs):
            t0 = time.perf_counter()
            lr, momentum = optimizer.param_groups[0]["lr"], bn_momentum(cfg, epoch)
            model.set_bn_momentum(momentum)
            means, n_batches = train_epoch(net, batches.epoch(epoch), optimizer, cfg, ctx, at, log,
                                           progress=progress and ctx.main, one_batch=dry_run)
            train_time = time.perf_counter() - t0
            scheduler.step()
            sync_buffers(model, ctx)
            results = validate(model, val_set, cfg, ctx, max_batches=1 if dry_run else None)
            row = {"epoch": epoch + 1, "step": at.step, "lr": lr, "bn_momentum": momentum,
                   **{f"train_{t}": v for t, v in means.items()}, **_summary_of(results),
                   "train_samples_per_s": n_batches * cfg.batch_size / train_time,
                   "epoch_time_s": time.perf_counter() - t0}
            history.append(row)
            improved = row["val_epe"] < at.best_epe
            at = Position(epoch + 1, at.step, min(at.best_epe, row["val_epe"]))
            log.epoch(row, checkpoint(cfg, model, optimizer, scheduler, at, row, rng_states(ctx), dry_run), improved)
        if results is None:  # resumed a finished run: report its final weights
            sync_buffers(model, ctx)
            results = validate(model, val_set, cfg, ctx)
        rows = summary_rows(results, model_label=f"FlowNet3D ({cfg.loss})")
        log.close(f"\n{describe(cfg)}\n{held_out_line(rows, len(val_set), dry_run)}, final weights of {run_dir}:\n"
                  f"{format_table(rows)}\n{verdict(rows)}")
        if ctx.world > 1:
            dist.barrier()
        return TrainResult(run_dir, model, history, rows)


def set_up_process(cfg: TrainConfig, ctx: Dist) -> int:
    """This process's torch threads (`set_threads`, returned), glibc's allocator on CPU
    (`keep_freed_memory`) and, with --deterministic, torch's deterministic algorithms."""
    threads = set_threads(cfg, ctx)
    if ctx.device.type == "cpu":
        keep_freed_memory()
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True)
        torch.backends.cudnn.benchmark = False
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    return threads


RUN_FILES = ("config.json", "metrics.csv", "curves.png", "last.pt", "best.pt", "tensorboard", "DRY_RUN")  # what a run writes
LOCATION_FIELDS = ("runs_dir", "name")  # where a run folder was made: not part of what it computes


def config_differences(saved: dict, cfg: TrainConfig, allowed=RESUME_OVERRIDES) -> list[str]:
    """The options (as flags) on which `cfg` differs from the saved config dict `saved`, leaving out
    `allowed` and `LOCATION_FIELDS`: ``--sa-npoints 32 16 8 8 (now 64 32 16 8)``."""
    try:
        old = TrainConfig.from_dict(saved).to_dict()
    except (TypeError, ValueError) as e:
        return [f"(the saved configuration is not valid: {e})"]
    new = cfg.to_dict()
    flag = lambda k: "--" + k.replace("_", "-")  # noqa: E731
    return [f"{flag(k)} {_show(tuple(old[k]) if isinstance(old[k], list) else old[k])} "
            f"(now {_show(tuple(new[k]) if isinstance(new[k], list) else new[k])})"
            for k in new if k not in allowed and k not in LOCATION_FIELDS and old.get(k) != new[k]]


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


def _saved_config(path: Path) -> dict:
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
        diff = config_differences(_saved_config(path), cfg)
        if diff:
            raise ValueError(f"--resume {path}: the run's configuration differs: {'; '.join(diff)} "
                             f"(only {', '.join('--' + k.replace('_', '-') for k in RESUME_OVERRIDES)} may change)")
        saved_epochs = int(_saved_config(path).get("epochs", cfg.epochs))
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
        diff = config_differences(_saved_config(path), cfg, allowed=())
        if diff:
            raise ValueError(f"run folder {path} holds a run of another configuration ({'; '.join(diff)}); "
                             f"pick another --name")
    for name in held:  # an earlier dry run, or a start of this run that never finished an epoch
        target = path / name
        shutil.rmtree(target) if target.is_dir() and not target.is_symlink() else target.unlink()


def build_model(cfg: TrainConfig, device: torch.device):
    """FlowNet3D at its initial weights (`--embedding-init`), its Adam optimiser and the staircase
    learning-rate schedule (`lr_factor`, stepped once an epoch)."""
    model = FlowNet3D(cfg.model_config()).to(device)
    if cfg.embedding_init == "zero-features":
        model.zero_embedding_feature_weights()
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda e: lr_factor(cfg, e))
    return model, optimizer, scheduler


@dataclass
class Position:
    """Where a run stands: the epochs done, the optimiser steps taken, the lowest validation EPE yet."""

    epoch: int = 0
    step: int = 0
    best_epe: float = math.inf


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


class TrainBatches:
    """The training DataLoader: this process's share of the pairs (`DistributedSampler`, in one
    process too), reshuffled, given fresh point subsets and re-seeded workers each `epoch`, all from
    the run's seed, so a resumed run sees the batches an uninterrupted one would."""

    def __init__(self, train_set, cfg: TrainConfig, ctx: Dist):
        self.dataset, self.seed, self.rank = train_set, cfg.seed, ctx.rank
        self.sampler = DistributedSampler(train_set, num_replicas=ctx.world, rank=ctx.rank, shuffle=True,
                                          seed=cfg.seed, drop_last=True)
        self.generator = torch.Generator()
        self.loader = DataLoader(train_set, batch_size=cfg.batch_size // ctx.world, sampler=self.sampler,
                                 drop_last=True, num_workers=cfg.workers, worker_init_fn=_worker_init,
                                 generator=self.generator, pin_memory=ctx.device.type == "cuda")

    def epoch(self, epoch: int) -> DataLoader:
        self.sampler.set_epoch(epoch)
        self.dataset.set_epoch(epoch)  # fresh point subsets (fast.data draws them from (seed, epoch, index))
        self.generator.manual_seed(self.seed * 100_003 + epoch * 101 + self.rank)  # worker seeds of this epoch
        return self.loader


def loss_names(cfg: TrainConfig) -> list[str]:
    """The logged loss values: the total, then each term of --loss (`l2` or `sql2`, `pp`, `cos`)."""
    return ["loss", *cfg.loss.split("+")]


def train_epoch(net, loader, optimizer, cfg: TrainConfig, ctx: Dist, at: Position, log: RunLog,
                progress: bool, one_batch: bool = False) -> tuple[dict[str, float], int]:
    """One pass over `loader` (epoch `at.epoch`), one optimiser step a batch, each counted in
    `at.step` and logged; a non-finite loss stops the run. Returns each loss value's mean over the
    batches and the processes, and the number of batches (`one_batch`: stop after the first)."""
    net.train()
    dtype = next(net.parameters()).dtype
    names = loss_names(cfg)
    sums, n_batches = dict.fromkeys(names, 0.0), 0
    desc = "dry run" if one_batch else f"epoch {at.epoch + 1}/{cfg.epochs}"
    bar = tqdm(loader, desc=desc, unit="batch", leave=False, disable=not progress, dynamic_ncols=True)
    for batch in bar:
        values = train_step(net, _to(batch, ctx.device, dtype), optimizer, cfg)
        at.step += 1
        if not math.isfinite(values["loss"]):
            raise FloatingPointError(f"training loss is {values['loss']} at epoch {at.epoch + 1}, step {at.step}")
        for name in names:
            sums[name] += values[name]
        n_batches += 1
        bar.set_postfix(loss=f"{values['loss']:.4f}")
        log.step(values, at.step)
        if one_batch:
            break
    bar.close()
    return _mean_over_processes({name: sums[name] / max(n_batches, 1) for name in names}, ctx), n_batches


def train_step(net, batch: dict, optimizer, cfg: TrainConfig) -> dict[str, float]:
    """Forward, loss, backward and one optimiser step on `batch`; the loss values (`loss_names`)."""
    feats = (batch["feat1"], batch["feat2"]) if cfg.input == "rgb" else (None, None)
    pred = net(batch["pc1"], batch["pc2"], *feats)  # (B, N, 3)
    losses = loss_terms(cfg, batch, pred)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    optimizer.step()
    return {name: float(value.detach()) for name, value in losses.items()}


def rng_states(ctx: Dist) -> list[dict]:
    """Every process's RNG states (`rng_state`), gathered, so a resumed run continues each stream."""
    if ctx.world == 1:
        return [rng_state()]
    states = [None] * ctx.world
    dist.all_gather_object(states, rng_state())
    return states


def checkpoint(cfg: TrainConfig, model, optimizer, scheduler, at: Position, row: dict, rngs: list,
               dry_run: bool = False) -> dict:
    """What `last.pt` and `best.pt` hold: everything `resume_run` restores, the configurations (the
    model's for `fast.evaluate`) and the epoch's metrics row."""
    return {"version": CHECKPOINT_VERSION, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(), "epoch": at.epoch, "step": at.step, "best_epe": at.best_epe,
            "config": cfg.to_dict(), "model_config": cfg.model_config().to_dict(), "rng": rngs, "metrics": row,
            "dry_run": bool(dry_run)}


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


def held_out_line(rows: list[tuple[str, dict[str, float]]], held_out: int, dry_run: bool = False) -> str:
    """What the final table counts: the held-out pairs it was computed on, of how many there are."""
    n = rows[0][1]["samples"]
    if n == held_out:
        return f"held-out pairs ({n})"
    return f"held-out pairs ({n} of {held_out}{', one batch: a dry run' if dry_run else ''})"


def verdict(rows: list[tuple[str, dict[str, float]]]) -> str:
    """One line on the first protocol's rows of `summary_rows`: the model's EPE against zero flow's,
    and, where it is not below it, what to expect (FlowNet3D needs far more steps than minutes give)."""
    (_, model), (_, zero) = rows[0], rows[1]
    ratio = model["epe"] / zero["epe"] if zero["epe"] > 0 else float("inf")
    line = f"EPE {model['epe']:.4f} against {zero['epe']:.4f} for zero flow ({ratio:.2f} x)"
    if ratio < 1:
        return line + ": better than predicting no motion."
    return (line + ": not better than predicting no motion. FlowNet3D's recipe runs about 190k optimiser "
            "steps, far more than a few CPU minutes give (benchmarks/results/learnability.md).")


# --------------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="python -m fast.train", description="\n\n".join(__doc__.split("\n\n")[:4]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Defaults are FlowNet3D's recipe; [quick: ...] is what the no-argument run on the built-in "
               "data uses instead (--preset quick; --preset flownet3d = the recipe on the built-in data).")
    parser.add_argument("--preset", choices=("quick", "flownet3d"), default=argparse.SUPPRESS,
                        help="starting values: quick (default without --data: a few minutes on 2 CPU cores) or "
                             "flownet3d (default with --data: FlowNet3D's recipe); explicit options override it")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None,
                        help=f"continue the run in RUN_DIR from its last.pt with its config.json (only "
                             f"{', '.join('--' + k.replace('_', '-') for k in RESUME_OVERRIDES)} may change, "
                             f"--epochs only upwards; a --dry-run folder is not resumed)")
    parser.add_argument("--dry-run", action="store_true",
                        help="one batch through everything (data, forward, loss, backward, step, validation, "
                             "checkpoint, logs), written to <run name>-dry-run/")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        quick = f" [quick: {_show(QUICK[f.name])}]" if f.name in QUICK else ""
        help_text = f"{f.metadata['help']} (default: {_show(default)}){quick}"
        kw = dict(default=argparse.SUPPRESS, help=help_text)
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
            continue
        if "choices" in f.metadata:
            kw["choices"] = f.metadata["choices"]
        if "nargs" in f.metadata:
            kw["type"] = type(default[0])
            kw["nargs"], kw["metavar"] = f.metadata["nargs"], "N" if kw["type"] is int else "X"
        elif isinstance(default, (int, float)):
            kw["type"], kw["metavar"] = type(default), "N" if isinstance(default, int) else "X"
        else:
            kw["metavar"] = {"data": "DIR", "runs_dir": "DIR", "device": "DEVICE"}.get(f.name, "NAME")
        if "choices" in kw:
            kw.pop("metavar", None)
        parser.add_argument(flag, **kw)
    return parser


def _show(v) -> str:
    if v is None:
        return "none"
    if isinstance(v, tuple):
        return " ".join(map(str, v))
    return repr(v) if isinstance(v, str) else str(v)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of parsed arguments: preset values, then the options given."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if hasattr(args, f.name)}
    for key in ("sa_npoints", "sa_radii"):
        if key in given:
            given[key] = tuple(given[key])
    if args.resume is not None:
        cfg_path = Path(args.resume) / "config.json"
        if not cfg_path.is_file():
            raise ValueError(f"--resume {args.resume}: no config.json there (not a run folder)")
        if hasattr(args, "preset"):
            raise ValueError("--preset cannot be combined with --resume (the run folder has its config)")
        fixed = sorted(k for k in given if k not in RESUME_OVERRIDES)
        if fixed:
            raise ValueError(f"--resume keeps the run's config; these options cannot change: "
                             f"{', '.join('--' + k.replace('_', '-') for k in fixed)}")
        return TrainConfig.from_dict({**_saved_config(Path(args.resume)), **given})
    preset = getattr(args, "preset", "flownet3d" if "data" in given else "quick")
    if preset == "quick" and not hasattr(args, "preset"):
        print("no --data: the quick run on the built-in synthetic data (a scaled-down FlowNet3D, --preset quick; "
              "see --help)", flush=True)
    return TrainConfig(**{**PRESETS[preset], **given})


def main(argv: list[str] | None = None) -> TrainResult:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = config_from_args(args)
        return train(cfg, resume=args.resume, dry_run=args.dry_run, progress=False if args.no_progress else None)
    except USER_ERRORS as e:
        parser.error(str(e))
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    main()
