"""Checkpoints and weight files: writing, reading and strict loading, in one place.

Two kinds of file hold a trained FlowNet3D:

* a **weight file** (``.npz``, `save_weights` / `model_from_weights`): the state dict as NumPy arrays,
  the `FlowNet3DConfig` as JSON under ``"__config__"`` and what the model was trained at (`TrainedAt`)
  as JSON under ``"__trained_at__"``; ``reference.flownet3d_config.read_weights_npz`` reads it with
  NumPy alone. These are the shipped models (`fast/models/`).
* a **training checkpoint** (``last.pt`` / ``best.pt`` of ``python -m fast.train``, `load_checkpoint`
  / `model_from_checkpoint`): a dict read with ``torch.load(weights_only=True)`` holding the model's
  state dict and configuration, the optimiser, schedule and RNG states a resumed run needs
  (`fast.training.runs`), the run's configuration, and the same `TrainedAt` figures under
  ``"npoints"`` and ``"data_scale"``.

Loading is strict in both: a missing, unexpected or misshapen weight, or a configuration that
does not match the weights, is a `ValueError` naming each difference (`load_state_strict`).

**What a model was trained at** (`TrainedAt`): the points per frame of its training clouds
(``npoints``: its neighbourhoods mean what they meant at that density) and the scale of its
training data relative to metres (``data_scale``: 1.0 for the built-in data and FlyingThings3D).
`fast.load_model` keeps them on the model (``model.trained_npoints``, ``model.data_scale``), and
`fast.predict_flow`, ``fast.evaluate`` and ``fast.reconstruct`` run a model at its own density
unless told otherwise. A file written before these were recorded says neither: `trained_at` warns
once and leaves them unknown (None), and the callers fall back to what they did before
(``2 * sa_npoints[0]`` points a frame).
"""
from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from reference.flownet3d_config import CONFIG_KEY, TRAINED_AT_KEY, FlowNet3DConfig, read_weights_npz

from ._checks import as_int, as_positive
from ._files import reading, write_atomic
from .flownet3d import EXTRA_STATE_KEY, FlowNet3D, load_params

__all__ = ["TrainedAt", "save_weights", "model_from_weights", "load_checkpoint", "model_from_checkpoint",
           "load_state_strict", "trained_at", "checkpoint_trained_at", "CHECKPOINT_KEYS", "CHECKPOINT_VERSION"]

#: what a training checkpoint must hold to give a model (`load_checkpoint`)
CHECKPOINT_KEYS = ("model", "model_config")
#: the version of the training checkpoint's layout (`fast.training.runs.resume_run` checks it)
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class TrainedAt:
    """What a model was trained at: ``npoints`` points per frame and data at ``data_scale`` x metres
    (None where the file does not say: written before these were recorded)."""

    npoints: int | None = None
    data_scale: float | None = None

    def __post_init__(self):
        if self.npoints is not None:
            object.__setattr__(self, "npoints", as_int(self.npoints, "npoints", low=1))
        if self.data_scale is not None:
            object.__setattr__(self, "data_scale", as_positive(self.data_scale, "data_scale"))

    def to_dict(self) -> dict:
        return {"npoints": self.npoints, "data_scale": self.data_scale}

    @classmethod
    def of(cls, model) -> TrainedAt:
        """The figures `load_model` left on ``model`` (``trained_npoints``, ``data_scale``), or unknown."""
        return cls(getattr(model, "trained_npoints", None), getattr(model, "data_scale", None))


#: what a model of unknown density runs at, by caller (the behaviour before files recorded it)
UNKNOWN_DENSITY = ("fast.predict_flow and fast.evaluate: 2 x its sa1 points a frame; fast.reconstruct: "
                   "PipelineConfig.npoints")


def trained_at(record: dict | None, source: str) -> TrainedAt:
    """The `TrainedAt` of a file's record (a weight file's ``"__trained_at__"``, or a checkpoint dict;
    None: a file written before the record existed). Where it gives no ``npoints`` a warning says the
    density is unknown and what the model then runs at (`UNKNOWN_DENSITY`). A malformed record is a
    `ValueError` naming `source`."""
    try:
        found = TrainedAt((record or {}).get("npoints"), (record or {}).get("data_scale"))
    except ValueError as e:
        raise ValueError(f"{source}: bad training record: {e}") from None
    if found.npoints is None:
        why = "written before weight files recorded it" if record is None else "saved without one"
        warnings.warn(f"{source} does not say at what density its model was trained ({why}): it runs at the "
                      f"default ({UNKNOWN_DENSITY}) unless npoints is given", stacklevel=3)
    return found


# --------------------------------------------------------------------------------------------------
# weight files (.npz)
# --------------------------------------------------------------------------------------------------
def save_weights(model: FlowNet3D, path, trained: TrainedAt | None = None) -> Path:
    """Write ``model``'s state dict as NumPy arrays (names as in ``state_dict()``), its configuration as
    JSON under ``"__config__"`` and ``trained`` (default: what ``model`` carries, `TrainedAt.of`) as JSON
    under ``"__trained_at__"``, to ``path``, atomically (`fast._files.write_atomic`). Read it back with
    `model_from_weights`, or without torch with ``reference.flownet3d_config.read_weights_npz``."""
    path = Path(path)
    trained = TrainedAt.of(model) if trained is None else trained
    if not isinstance(trained, TrainedAt):
        raise ValueError(f"trained must be a TrainedAt, got {type(trained).__name__}")
    arrays = {k: v.detach().cpu().numpy() for k, v in model.state_dict().items() if k != EXTRA_STATE_KEY}
    arrays[CONFIG_KEY] = np.array(model.config.to_json())
    arrays[TRAINED_AT_KEY] = np.array(json.dumps(trained.to_dict()))
    return write_atomic(path, lambda f: np.savez(f, **arrays))


def model_from_weights(path, map_location="cpu") -> FlowNet3D:
    """The `FlowNet3D` saved by `save_weights`, strictly loaded (see `fast.flownet3d.load_params`), in the
    dtype it was saved in, on ``map_location``, carrying what it was trained at (``trained_npoints``,
    ``data_scale``: None, with a warning, for a file written before they were recorded)."""
    params, config, record = read_weights_npz(path, trained_at=True)
    dtypes = {v.dtype for v in params.values() if np.issubdtype(v.dtype, np.floating)}
    dtype = getattr(torch, np.result_type(*dtypes).name) if dtypes else torch.float32
    try:
        model = load_params(FlowNet3D(config).to(dtype), params)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    _carry(model, trained_at(record, f"weight file {path}"))
    return model.to(map_location)


def _carry(model: FlowNet3D, trained: TrainedAt) -> None:
    model.trained_npoints, model.data_scale = trained.npoints, trained.data_scale


# --------------------------------------------------------------------------------------------------
# training checkpoints (.pt)
# --------------------------------------------------------------------------------------------------
def load_checkpoint(path, map_location="cpu") -> dict:
    """The dictionary saved by ``python -m fast.train`` at `path`, checked to hold a model and its configuration."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist or is not a file")
    with reading(path, "checkpoint"):  # a truncated or foreign file: say which one, on one line
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in CHECKPOINT_KEYS):
        got = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"checkpoint {path} must be a dict with keys {CHECKPOINT_KEYS} as written by "
                         f"`python -m fast.train`, got {got}")
    return ckpt


def checkpoint_trained_at(ckpt: dict, source: str = "checkpoint") -> TrainedAt:
    """What a checkpoint's run trained at: its ``npoints`` and ``data_scale``; a checkpoint written before
    they were recorded gives the npoints of its run's config (``config.npoints``) and data scale 1
    (`fast.train` has only read data in metres), or unknown (with a warning) where it has no config."""
    if "npoints" in ckpt:
        return trained_at(ckpt, source)
    npoints = (ckpt.get("config") or {}).get("npoints")
    if npoints:
        return TrainedAt(npoints, 1.0)
    return trained_at(None, source)


def load_state_strict(model: torch.nn.Module, state: dict, source: str = "checkpoint", config: dict | None = None) -> None:
    """`model.load_state_dict(state)` that fails with a `ValueError` listing every missing or unexpected
    key and every shape mismatch (pretrained weights that silently miss layers are a known trap), and,
    for a `FlowNet3D`, every configuration field where the state dict's differs from the model's.

    `config` (a checkpoint's ``model_config``) stands in for the configuration of a state dict written
    before state dicts carried one."""
    own = model.state_dict()
    state = dict(state)
    if EXTRA_STATE_KEY in own and EXTRA_STATE_KEY not in state and config is not None:
        state[EXTRA_STATE_KEY] = {"config": dict(config)}
    arrays = lambda d: {k for k in d if k != EXTRA_STATE_KEY}  # noqa: E731
    missing = sorted(arrays(own) - arrays(state))
    unexpected = sorted(arrays(state) - arrays(own))
    shapes = sorted(f"{k}: {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                    for k in arrays(own) & arrays(state) if tuple(state[k].shape) != tuple(own[k].shape))
    if missing or unexpected or shapes:
        raise ValueError(f"{source} does not match the model: missing keys {missing}, unexpected keys "
                         f"{unexpected}, shape mismatches {shapes}")
    try:
        model.load_state_dict(state, strict=True)
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None


def model_from_checkpoint(ckpt: dict, source: str = "checkpoint", device="cpu") -> FlowNet3D:
    """The FlowNet3D described by ``ckpt["model_config"]`` with the weights ``ckpt["model"]``, strictly,
    carrying what its run trained at (`checkpoint_trained_at`)."""
    cfg = ckpt["model_config"]
    try:
        model = FlowNet3D(FlowNet3DConfig.from_dict(cfg))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: model_config {cfg} is not a FlowNet3DConfig: {e}") from e
    load_state_strict(model, ckpt["model"], source, config=cfg)
    _carry(model, checkpoint_trained_at(ckpt, source))
    return model.to(device)
