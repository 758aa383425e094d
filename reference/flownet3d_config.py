"""The FlowNet3D layer table: one configuration object both `reference/` and `fast/` read.

Torch-free and free of computation: a frozen dataclass of numbers whose defaults are the exact
TensorFlow `model_concat_upsa` that FlowNet3D (and FlowNet3D++) train (docs/SPECIFICATION.md, "FlowNet3D"):

| level | layer                          | points      | radius / k | nsample | mlp (then mlp2)      |
| ----- | ------------------------------ | ----------- | ---------- | ------- | -------------------- |
| 1     | sa1, both frames, shared       | 1024        | r 0.5      | 16      | 32-32-64             |
| 2     | sa2, both frames, shared       | 256         | r 1.0      | 16      | 64-64-128            |
| 2     | flow embedding                 | (frame 1's) | k 64       | -       | 128-128-128          |
| 3     | sa3 on the embedding           | 64          | r 2.0      | 8       | 128-128-256          |
| 4     | sa4                            | 16          | r 4.0      | 8       | 256-256-512          |
| 3     | set-upconv 1 (4 -> 3)          | -           | k 8        | -       | - then 256-256       |
| 2     | set-upconv 2 (3 -> 2)          | -           | k 8        | -       | 128-128-256 then 256 |
| 1     | set-upconv 3 (2 -> 1)          | -           | k 8        | -       | 128-128-256 then 256 |
| 0     | feature propagation (1 -> 0)   | all N       | 3-NN       | -       | 256-256              |
| 0     | head                           | all N       | -          | -       | 128, then conv 3     |

Every MLP layer is a 1x1 convolution with bias + BatchNorm (eps 1e-3) + ReLU; the last conv of the
head has a bias and neither BatchNorm nor activation.

The weights file format (`read_weights_npz`) sits here too, next to the configuration it stores.

`fast/` reads this table (docs/SPECIFICATION.md, "Layering": a table both sides need is written once where the
reference can read it without importing torch); nothing here computes a forward pass.
"""
from __future__ import annotations

import dataclasses
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: The input variants of the paper's Table 1: ``rgb`` feeds the colours as per-point features (3
#: channels); ``xyz`` feeds no features at all (sa1 groups only the relative coordinates
#: ``x_j - x_i`` and the feature propagation concatenates nothing), the choice that keeps the
#: network free of any absolute-position input, as FlowNet3D's own layers are.
INPUT_CHANNELS = {"xyz": 0, "rgb": 3}


def _int_tuple(v, name: str) -> tuple:
    try:
        out = tuple(v)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of positive integers, got {v!r}") from None
    for x in out:
        if isinstance(x, bool) or not isinstance(x, int) or x < 1:
            raise ValueError(f"{name} must hold positive integers, got {v!r}")
    return out


@dataclass(frozen=True)
class FlowNet3DConfig:
    r"""Every number of the FlowNet3D network; the defaults are the paper's (TF `model_concat_upsa`).

    ``sa_*`` are per set-abstraction level (sa1..sa4); ``upconv_mlps[i]`` / ``upconv_mlp2s[i]`` are
    set-upconv ``i + 1``'s MLP before the max-pool and after the skip concatenation. ``bn_momentum``
    is PyTorch's (``1 - decay`` in TensorFlow's terms; TF FlowNet3D starts at 0.5 and decays it to
    0.01, see `fast.flownet3d.bn_momentum_at`). ``FlowNet3DConfig.small()`` is the scaled-down net the
    tests use.

    ``length_unit`` :math:`u` is the unit in which the network measures lengths: it computes on
    :math:`X / u` (radii :math:`r / u`, so every neighbourhood holds the same points) and returns
    :math:`u` times its head's output, :math:`V = u\,\mathrm{net}(X^1 / u, X^2 / u)`. TensorFlow's
    FlowNet3D computes in the data's own unit, metres (:math:`u = 1`, the default). A smaller unit
    makes the relative coordinates and displacements that carry the motion large against the
    BatchNorm-normalised features they are concatenated with, and the head's initial output small
    against the flow (`benchmarks/results/learnability.md` measures the effect on the zero-flow
    plateau). Every layer but the head ends in BatchNorm, so a layer fed coordinates alone (sa1 of
    the ``xyz`` variant) does not see :math:`u`; the others see it through the balance of their
    inputs.
    """

    features: str = "rgb"                    # input variant: "rgb" (3 colour channels) or "xyz" (none)
    sa_npoints: tuple = (1024, 256, 64, 16)  # points kept by farthest point sampling at sa1..sa4
    sa_radii: tuple = (0.5, 1.0, 2.0, 4.0)   # ball-query radii (strict <), in input units (metres)
    sa_nsamples: tuple = (16, 16, 8, 8)      # neighbours per ball (first found in index order)
    sa_mlps: tuple = ((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 512))
    embedding_k: int = 64                    # frame-2 neighbours (kNN) of each frame-1 point
    embedding_mlp: tuple = (128, 128, 128)
    upconv_k: int = 8                        # sparse-level neighbours (kNN) of each dense point
    upconv_mlps: tuple = ((), (128, 128, 256), (128, 128, 256))
    upconv_mlp2s: tuple = ((256, 256), (256,), (256,))
    fp_mlp: tuple = (256, 256)               # feature propagation to all input points
    head_mlp: tuple = (128,)                 # then a plain 1x1 conv to the 3 flow components
    bn_eps: float = 1e-3                     # TF `tf.contrib.layers.batch_norm`'s epsilon
    bn_momentum: float = 0.5                 # PyTorch convention; TF's initial 1 - bn_decay
    length_unit: float = 1.0                 # the network's unit of length in input units (TF: 1, metres)

    def __post_init__(self):
        if self.features not in INPUT_CHANNELS:
            raise ValueError(f"features must be one of {sorted(INPUT_CHANNELS)}, got {self.features!r}")
        for name in ("sa_npoints", "sa_nsamples"):
            v = _int_tuple(getattr(self, name), name)
            if len(v) != 4:
                raise ValueError(f"{name} must have 4 entries (sa1..sa4), got {v!r}")
            object.__setattr__(self, name, v)
        radii = tuple(self.sa_radii) if isinstance(self.sa_radii, (tuple, list)) else None
        if radii is None or len(radii) != 4 or not all(
                isinstance(r, (int, float)) and not isinstance(r, bool) and math.isfinite(r) and r > 0
                for r in radii):
            raise ValueError(f"sa_radii must be 4 finite positive numbers, got {self.sa_radii!r}")
        object.__setattr__(self, "sa_radii", tuple(float(r) for r in radii))
        if self.sa_npoints[0] < 3:
            raise ValueError(f"sa_npoints[0] must be >= 3 (feature propagation interpolates from the "
                             f"three nearest level-1 points), got {self.sa_npoints!r}")
        if any(b > a for a, b in zip(self.sa_npoints, self.sa_npoints[1:])):
            raise ValueError(f"sa_npoints must not increase from level to level, got {self.sa_npoints!r}")
        for name, count, allow_empty in (("sa_mlps", 4, False), ("upconv_mlps", 3, True),
                                         ("upconv_mlp2s", 3, False)):
            raw = getattr(self, name)
            if not isinstance(raw, (tuple, list)) or len(raw) != count:
                raise ValueError(f"{name} must have {count} entries, got {raw!r}")
            mlps = tuple(_int_tuple(m, f"{name}[{i}]") for i, m in enumerate(raw))
            for i, m in enumerate(mlps):
                if not m and not allow_empty:
                    raise ValueError(f"{name}[{i}] must not be empty")
            object.__setattr__(self, name, mlps)
        for name in ("embedding_mlp", "fp_mlp", "head_mlp"):
            v = _int_tuple(getattr(self, name), name)
            if not v:
                raise ValueError(f"{name} must not be empty")
            object.__setattr__(self, name, v)
        for name, high in (("embedding_k", self.sa_npoints[1]), ("upconv_k", self.sa_npoints[3])):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= high:
                raise ValueError(f"{name} must be an integer in [1, {high}] (the points of the level it "
                                 f"searches), got {v!r}")
        for name, ok in (("bn_eps", lambda x: x > 0), ("bn_momentum", lambda x: 0 <= x <= 1),
                         ("length_unit", lambda x: x > 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not ok(v):
                raise ValueError(f"{name} out of range, got {v!r}")
            object.__setattr__(self, name, float(v))

    @property
    def in_channels(self) -> int:
        """Per-point input feature channels of the variant (0 for ``xyz``, 3 for ``rgb``)."""
        return INPUT_CHANNELS[self.features]

    @property
    def min_points(self) -> int:
        """The fewest points a frame may have: sa1 samples ``sa_npoints[0]`` of them."""
        return self.sa_npoints[0]

    @classmethod
    def small(cls, features: str = "rgb", **overrides) -> FlowNet3DConfig:
        """The paper's network scaled down for tests: clouds of >= 128 points (256 in the tests),
        npoint 1024 -> 128, 256 -> 64, 64 -> 16, 16 -> 8, flow-embedding k 64 -> 16; radii and
        widths unchanged."""
        fields = dict(features=features, sa_npoints=(128, 64, 16, 8), embedding_k=16)
        fields.update(overrides)
        return cls(**fields)

    def to_dict(self) -> dict:
        """Plain JSON-able dict (tuples become lists); `from_dict` inverts it."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> FlowNet3DConfig:
        """Inverse of `to_dict` (`dataclass_from_dict`)."""
        return dataclass_from_dict(cls, d, "config")

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> FlowNet3DConfig:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"config is not valid JSON: {exc}") from None
        return cls.from_dict(d)


def parameter_shapes(config: FlowNet3DConfig) -> dict:
    """Name -> shape of every tensor in the model's ``state_dict`` (the fast model's names).

    Each MLP layer ``P.i`` (``P`` one of ``sa1.mlp``, ``embedding.mlp``, ``up2.mlp``, ``up2.mlp2``,
    ``fp.mlp``, ``head.mlp``, ...) holds ``P.i.conv.weight (C_out, C_in)``, ``P.i.conv.bias``,
    ``P.i.bn.weight`` (gamma), ``P.i.bn.bias`` (beta), ``P.i.bn.running_mean``,
    ``P.i.bn.running_var`` (all ``(C_out,)``) and ``P.i.bn.num_batches_tracked`` (``()``, a training
    counter the forward pass does not use); the head's last conv is ``head.conv.weight (3, C)``,
    ``head.conv.bias (3,)``. Channel order is TensorFlow's, so its weights port by transposition:
    sa input ``[x_j - x_i, f_j]``; embedding ``[f2_j, f1_i, x2_j - x1_i]``; upconv
    ``[f_j, x_j - x_i]`` then ``[pooled, skip]``; feature propagation ``[interpolated, input]``.
    """
    shapes: dict = {}

    def mlp(prefix: str, c_in: int, widths: tuple) -> int:
        for i, c_out in enumerate(widths):
            p = f"{prefix}.{i}"
            shapes[f"{p}.conv.weight"] = (c_out, c_in)
            for name in ("conv.bias", "bn.weight", "bn.bias", "bn.running_mean", "bn.running_var"):
                shapes[f"{p}.{name}"] = (c_out,)
            shapes[f"{p}.bn.num_batches_tracked"] = ()
            c_in = c_out
        return c_in

    c = config
    c1 = mlp("sa1.mlp", 3 + c.in_channels, c.sa_mlps[0])                          # level-1 features
    c2 = mlp("sa2.mlp", 3 + c1, c.sa_mlps[1])                                      # level-2 features
    ce = mlp("embedding.mlp", 2 * c2 + 3, c.embedding_mlp)                         # flow embedding
    c3 = mlp("sa3.mlp", 3 + ce, c.sa_mlps[2])
    c4 = mlp("sa4.mlp", 3 + c3, c.sa_mlps[3])
    skips = (c3, c2 + ce, c1)                                                      # up1, up2, up3
    c_up = c4
    for i, skip in enumerate(skips):
        pooled = mlp(f"up{i + 1}.mlp", c_up + 3, c.upconv_mlps[i])
        c_up = mlp(f"up{i + 1}.mlp2", pooled + skip, c.upconv_mlp2s[i])
    c0 = mlp("fp.mlp", c_up + c.in_channels, c.fp_mlp)
    ch = mlp("head.mlp", c0, c.head_mlp)
    shapes["head.conv.weight"] = (3, ch)
    shapes["head.conv.bias"] = (3,)
    return shapes


def dataclass_from_dict(cls, d: dict, what: str = "config"):
    """The dataclass `cls` from the plain dict its ``to_dict`` wrote: lists become tuples again,
    missing keys take the defaults, and an unknown key is a `ValueError` naming it, `what` and the
    known keys (a typo must not fall back to a default). A table of plain values like this module's
    own (`fast.training.config.TrainConfig` reads its run configurations with it)."""
    if not isinstance(d, dict):
        raise ValueError(f"{what} must be a dict, got {type(d).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"{what} has unknown keys {unknown}; known keys: {sorted(known)}")

    def tuples(v):
        return tuple(tuples(x) for x in v) if isinstance(v, (list, tuple)) else v

    return cls(**{k: tuples(v) for k, v in d.items()})


CONFIG_KEY = "__config__"
#: what the model was trained at, ``{"npoints": points per frame, "data_scale": its data's scale relative to
#: metres}`` as JSON (``fast.checkpoint.TrainedAt``); absent from files written before it was recorded
TRAINED_AT_KEY = "__trained_at__"


def read_weights_npz(path, trained_at: bool = False):
    """Read a FlowNet3D weights file: (name -> array, config), with NumPy alone; with ``trained_at``,
    (name -> array, config, record), the record the dict of ``"__trained_at__"`` (``npoints``,
    ``data_scale``), or None for a file written before it was recorded.

    The format (written by ``fast.checkpoint.save_weights``): an uncompressed ``.npz`` holding every
    ``state_dict`` entry under its name, the `FlowNet3DConfig` as a JSON string under
    ``"__config__"`` and the training record as a JSON string under ``"__trained_at__"``. Nothing is
    unpickled.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:  # np.load(path) leaks its file on a bad zip
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # BadZipFile: a truncated file
        raise ValueError(f"{path}: not a readable .npz file ({type(exc).__name__}: {exc})") from None
    if CONFIG_KEY not in arrays:
        raise ValueError(f"{path}: no {CONFIG_KEY!r} entry; not a FlowNet3D weights file (fast.checkpoint.save_weights)")
    try:
        config = FlowNet3DConfig.from_json(str(arrays.pop(CONFIG_KEY)))
    except ValueError as exc:
        raise ValueError(f"{path}: bad {CONFIG_KEY!r} entry: {exc}") from None
    record = None
    if TRAINED_AT_KEY in arrays:
        try:
            record = json.loads(str(arrays.pop(TRAINED_AT_KEY)))
        except ValueError as exc:
            raise ValueError(f"{path}: bad {TRAINED_AT_KEY!r} entry: {exc}") from None
        if not isinstance(record, dict):
            raise ValueError(f"{path}: bad {TRAINED_AT_KEY!r} entry: not a JSON object")
    return (arrays, config, record) if trained_at else (arrays, config)
