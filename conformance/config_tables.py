"""The contract's tables of numbers: stored in ``conformance/cases/tables.json``, checked by `test_config_tables`.

A port reads two tables rather than computing anything from them: the FlowNet3D layer table
(`reference.flownet3d_config.FlowNet3DConfig`'s defaults, TF ``model_concat_upsa``: points, radii,
neighbours and widths of every layer, BatchNorm's epsilon, the input variants' channels) and the
reconstruction pipeline's numbers (`reference.pipeline_config.PipelineConfig`'s defaults, the
paper's Sec. 4.2.1: volume, voxel, truncation, iterations, steps, ICP's rejection distance, ...).
The golden cases of `flownet3d_forward` carry their own (small) configuration, so without this file
no golden case would change when a default of either table changed; with it, every default is
pinned, and changing one is a change of the contract (``python -m conformance.generate`` rewrites
the file, as it does the cases).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from .store import CASES_DIR

TABLES_FILE = "tables.json"


def tables() -> dict:
    """The tables as plain JSON values (tuples as lists, infinity as ``"inf"``)."""
    from reference import flownet3d_config, pipeline_config

    def plain(v):
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, float) and v == float("inf"):
            return "inf"
        return v.tolist() if hasattr(v, "tolist") else v

    pipeline = {f.name: plain(getattr(pipeline_config.PipelineConfig(), f.name))
                for f in dataclasses.fields(pipeline_config.PipelineConfig)}
    return {
        "FlowNet3DConfig": {k: plain(v) for k, v in flownet3d_config.FlowNet3DConfig().to_dict().items()},
        "flownet3d_config.INPUT_CHANNELS": dict(flownet3d_config.INPUT_CHANNELS),
        "PipelineConfig": pipeline,
        "pipeline_config.AUTO_EXTENT": plain(pipeline_config.AUTO_EXTENT),
        "pipeline_config.OPENCV_TO_FLYINGTHINGS": plain(pipeline_config.OPENCV_TO_FLYINGTHINGS),
        "pipeline_config.BASELINES": plain(pipeline_config.BASELINES),
    }


def save_tables(directory: Path = CASES_DIR) -> Path:
    """Write the tables, one entry a line."""
    lines = []
    for name, table in sorted(tables().items()):
        if isinstance(table, dict):
            body = ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in sorted(table.items()))
            lines.append(f" {json.dumps(name)}: {{\n{body}\n }}")
        else:
            lines.append(f" {json.dumps(name)}: {json.dumps(table)}")
    path = directory / TABLES_FILE
    path.write_text("{\n" + ",\n".join(lines) + "\n}\n")
    return path


def load_tables(directory: Path = CASES_DIR) -> dict:
    return json.loads((directory / TABLES_FILE).read_text())


def differences(fresh: dict, stored: dict) -> list[str]:
    """Readable lines ``table.key: reference X, stored Y`` for every entry that differs."""
    out = []
    for table in sorted(set(fresh) | set(stored)):
        a, b = fresh.get(table), stored.get(table)
        if isinstance(a, dict) and isinstance(b, dict):
            out += [f"{table}.{k}: reference {a.get(k)!r}, stored {b.get(k)!r}"
                    for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        elif a != b:
            out.append(f"{table}: reference {a!r}, stored {b!r}")
    return out
