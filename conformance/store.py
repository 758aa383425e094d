"""Golden cases on disk: one compressed ``.npz`` per function in ``conformance/cases/``.

Keys are ``<case>/in/<argument>`` (the keyword arguments), ``<case>/out/<part>`` (the reference's
output) and ``<case>/meta/<what>``; 0-d arrays hold scalars (floats, ints, strings, bools) and are
handed to the port as Python scalars. ``meta/none`` lists the arguments passed as None; ``meta/out``
says how the output was stored (``array``, ``scalar``, ``tuple`` as parts 0, 1, ... or ``dict``).
Plain NumPy arrays only, so ``np.load(..., allow_pickle=False)`` reads everything. A model case
stores its inputs but not its weights: ``meta/weights`` names ``cases/weights/<name>.npz`` (the
``fast.checkpoint.save_weights`` format, read without torch), which `load` turns back into the ``params``
and ``config`` arguments.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CASES_DIR = Path(__file__).resolve().parent / "cases"
WEIGHTS_DIR = "weights"      # model cases: meta/weights names cases/weights/<name>.npz (fast.checkpoint.save_weights format)


@dataclass
class Case:
    function: str
    name: str
    kwargs: dict
    output: object = None
    meta: dict = field(default_factory=dict)


def _scalar(v):
    return v.item() if isinstance(v, np.ndarray) and v.ndim == 0 else v


def encode(case: Case) -> dict:
    out: dict = {}
    kwargs = {k: v for k, v in case.kwargs.items() if not ("weights" in case.meta and k in ("params", "config"))}
    none = [k for k, v in kwargs.items() if v is None]
    for key, value in kwargs.items():
        if value is not None:
            out[f"{case.name}/in/{key}"] = np.asarray(value)
    out[f"{case.name}/meta/none"] = np.array(",".join(none))
    o = case.output
    if isinstance(o, tuple):
        kind = "tuple"
        parts = {str(i): v for i, v in enumerate(o)}
    elif isinstance(o, dict):
        kind, parts = "dict", o
    elif isinstance(o, np.ndarray):
        kind, parts = "array", {"value": o}
    else:
        kind, parts = "scalar", {"value": o}
    for key, value in parts.items():
        out[f"{case.name}/out/{key}"] = np.asarray(value)
    out[f"{case.name}/meta/out"] = np.array(kind)
    for key, value in case.meta.items():
        out[f"{case.name}/meta/{key}"] = np.asarray(value)
    return out


def save(function: str, cases: list[Case], directory: Path = CASES_DIR) -> Path:
    arrays: dict = {}
    for case in cases:
        arrays.update(encode(case))
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{function}.npz"
    np.savez_compressed(path, **arrays)
    return path


def save_weights(name: str, params: dict, config, directory: Path = CASES_DIR) -> Path:
    """A weight set in the format of ``fast.checkpoint.save_weights`` (state-dict names, config JSON)."""
    from reference.flownet3d_config import CONFIG_KEY

    path = directory / WEIGHTS_DIR / f"{name}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **params, **{CONFIG_KEY: np.array(config.to_json())})
    return path


def load_weights(name: str, directory: Path = CASES_DIR) -> tuple[dict, object]:
    from reference.flownet3d_config import read_weights_npz

    return read_weights_npz(directory / WEIGHTS_DIR / f"{name}.npz")


def load(path: Path) -> list[Case]:
    """The cases of one ``<function>.npz``, in the order they were written."""
    function = path.stem
    with np.load(path, allow_pickle=False) as z:
        grouped: dict[str, dict] = {}
        for key in z.files:
            name, kind, part = key.split("/", 2)
            grouped.setdefault(name, {"in": {}, "out": {}, "meta": {}})[kind][part] = z[key]
    cases = []
    for name, g in grouped.items():
        kwargs = {k: _scalar(v) for k, v in g["in"].items()}
        none = str(g["meta"].pop("none").item())
        kwargs.update({k: None for k in none.split(",") if k})
        kind = str(g["meta"].pop("out").item())
        parts = g["out"]
        if kind == "tuple":
            output = tuple(parts[str(i)] for i in range(len(parts)))
        elif kind == "dict":
            output = {k: _scalar(v) for k, v in parts.items()}
        elif kind == "array":
            output = parts["value"]
        else:
            output = _scalar(parts["value"])
        meta = {k: _scalar(v) for k, v in g["meta"].items()}
        if "weights" in meta:
            kwargs["params"], kwargs["config"] = load_weights(meta["weights"], path.parent)
        cases.append(Case(function, name, kwargs, output, meta))
    return cases


def load_all(directory: Path = CASES_DIR, functions=None) -> list[Case]:
    """Every stored case, or those of `functions` (names) only."""
    return [case for path in sorted(directory.glob("*.npz")) if functions is None or path.stem in functions
            for case in load(path)]
