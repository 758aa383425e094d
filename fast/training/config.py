"""What a training run depends on: `TrainConfig` (every option of ``python -m fast.train``, FlowNet3D's recipe
by default), the presets (`QUICK`, the no-argument run), the learning-rate and BatchNorm schedules, and how
two configurations differ (`config_differences`, what ``--resume`` checks)."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from reference.flownet3d_config import dataclass_from_dict  # the plain-table reader (no computation)

from .._checks import as_int, as_positive
from ..flownet3d import FlowNet3DConfig, bn_momentum_at


#: What --resume may change: --epochs (only upwards: extending a run) and how it is run (processes
#: and device), none of which changes what an epoch computes (--val-samples would: it changes the
#: validation that picks best.pt, so it is fixed like the rest).
RESUME_OVERRIDES = ("epochs", "workers", "threads", "device")

LOSSES = ("l2", "l2+pp", "l2+cos", "l2+pp+cos", "sql2", "sql2+pp", "sql2+cos", "sql2+pp+cos")
LOCATION_FIELDS = ("runs_dir", "name")  # where a run folder was made: not part of what it computes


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
    synthetic_motion: str = _opt("objects", "built-in data set only: objects = every object moves, the camera a "
                                            "little; ego = a driving camera moving forward, half the objects static "
                                            "(KITTI's kind of flow); mixed = either, with equal odds",
                                 choices=("objects", "ego", "mixed"))
    augment_rotation: float = _opt(0.0, "training augmentation: rotation about the vertical axis, uniform in "
                                        "+-this many degrees (FlowNet3D: none)")
    augment_scale: float = _opt(0.0, "training augmentation: scale factor log-uniform in [1/(1+a), 1+a] "
                                     "(FlowNet3D: none)")
    augment_shift2: float = _opt(0.0, "training augmentation: frame 2 (and so the flow) shifted by a vector uniform "
                                      "in [-s, s]^3 metres (FlowNet3D: none; HPLFlowNet: 0.3)")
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
                                 ("bn_momentum_min", True), ("synthetic_crop", False), ("length_unit", False),
                                 ("augment_rotation", True), ("augment_scale", True), ("augment_shift2", True)):
            setattr(self, name, as_positive(getattr(self, name), flag(name), allow_zero=allow_zero))
        for name in ("lr_decay", "bn_momentum", "bn_momentum_decay", "bn_momentum_min", "synthetic_crop"):
            if getattr(self, name) > 1:
                raise ValueError(f"{flag(name)} must be <= 1, got {getattr(self, name)}")
        if self.lr_min > self.lr:
            raise ValueError(f"--lr-min ({self.lr_min}) must not exceed --lr ({self.lr})")
        for name in ("input", "loss", "embedding_init", "synthetic_motion"):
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
        if not self.data and self.synthetic_motion != "objects":
            data += f"-{self.synthetic_motion}"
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


def describe(cfg: TrainConfig) -> str:
    """One line with the sizes and the recipe of a run."""
    return (f"{cfg.input} FlowNet3D (sa npoints {' '.join(map(str, cfg.sa_npoints))}, radii "
            f"{' '.join(f'{r:g}' for r in cfg.sa_radii)}, embedding k {cfg.embedding_k}), "
            f"{cfg.npoints} points a frame, loss {cfg.loss}, {cfg.epochs} epochs of batch {cfg.batch_size}, "
            f"Adam lr {cfg.lr:g} x{cfg.lr_decay:g} every {cfg.lr_decay_epochs} epochs")


def show(v) -> str:
    """An option's value as a command line spells it (`--help`'s defaults, `config_differences`)."""
    if v is None:
        return "none"
    if isinstance(v, tuple):
        return " ".join(map(str, v))
    return repr(v) if isinstance(v, str) else str(v)


def config_differences(saved: dict, cfg: TrainConfig, allowed=RESUME_OVERRIDES) -> list[str]:
    """The options (as flags) on which `cfg` differs from the saved config dict `saved`, leaving out
    `allowed` and `LOCATION_FIELDS`: ``--sa-npoints 32 16 8 8 (now 64 32 16 8)``."""
    try:
        old = TrainConfig.from_dict(saved).to_dict()
    except (TypeError, ValueError) as e:
        return [f"(the saved configuration is not valid: {e})"]
    new = cfg.to_dict()
    flag = lambda k: "--" + k.replace("_", "-")  # noqa: E731
    return [f"{flag(k)} {show(tuple(old[k]) if isinstance(old[k], list) else old[k])} "
            f"(now {show(tuple(new[k]) if isinstance(new[k], list) else new[k])})"
            for k in new if k not in allowed and k not in LOCATION_FIELDS and old.get(k) != new[k]]
