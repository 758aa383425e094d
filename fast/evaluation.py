"""Scene-flow metrics of a model over a data set, and the tables that report them.

`evaluate_model` runs a FlowNet3D over a loader's pairs (through `fast.predict_flow`) and computes the
per-sample metrics of docs/SPECIFICATION.md (`fast.scene_flow_metrics`) for the model and for the zero-flow
baseline under each protocol (`flownet3d`: FlowNet3D's evaluation; `hpl`: HPLFlowNet and later papers);
`summarise` turns them into a data set's figures (the mean over samples of a per-sample mean, as
FlowNet3D's `evaluate.py`), `summary_rows` / `format_table` into the table ``python -m fast.evaluate``
and ``python -m fast.train`` print, and `verdict` into the one line the training run ends with.
"""
from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable

import numpy as np
import torch

from ._checks import as_int
from .inference import predict_flow
from .metrics import scene_flow_metrics

PROTOCOLS = ("flownet3d", "hpl")
METRICS = ("epe", "acc05", "acc10", "ade_deg", "outliers")  # the per-sample figures a table shows
# header, scale factor and format of each metric in a printed table (ACC and outliers in percent)
_COLUMNS = {"epe": ("EPE", 1.0, "{:.4f}"), "acc05": ("ACC05 %", 100.0, "{:.2f}"),
            "acc10": ("ACC10 %", 100.0, "{:.2f}"), "ade_deg": ("ADE deg", 1.0, "{:.2f}"),
            "outliers": ("outliers %", 100.0, "{:.2f}")}


def _features(batch: dict, model: torch.nn.Module, device) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Frame colours for an `rgb` model, None for an `xyz` one."""
    if model.config.in_channels == 0:
        return None, None
    return batch["feat1"].to(device), batch["feat2"].to(device)


@torch.no_grad()
def evaluate_model(model: torch.nn.Module, loader: Iterable[dict], device=None,
                   protocols: Iterable[str] = PROTOCOLS, reorderings: int = 1, scale=None, seed: int = 0,
                   max_batches: int | None = None, progress: bool = False,
                   on_batch: Callable[[dict, torch.Tensor], object] | None = None) -> dict[str, dict[str, dict]]:
    """Per-sample metrics of `model` and of the zero-flow baseline over the batches of `loader`.

    Returns `{"model": {protocol: {metric: (S,) array}}, "zero": {...}}` for the S samples seen, the
    metrics being those of `fast.scene_flow_metrics` (epe, acc05, acc10, ade_deg, outliers, n_points,
    n_moving). The model is put in eval mode (BatchNorm running statistics) and restored afterwards.
    `max_batches` stops early (used by `--dry-run`). Pairs whose mask selects no point are left out
    with a warning (their metrics are undefined). Re-orderings are drawn from a generator seeded
    with `seed`, so an evaluation is repeatable. `on_batch(batch, pred)` is called with each batch as
    loaded and its predicted flow (B, N, 3), for figures and saved flow (`--figures`, `--save-flow`).
    """
    protocols = tuple(protocols)
    for p in protocols:
        if p not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {p!r}")
    if device is None:
        device = next(model.parameters()).device
    generator = torch.Generator().manual_seed(as_int(seed, "seed"))
    dtype = next(model.parameters()).dtype
    was_training = model.training
    model.eval()
    out = {who: {p: {} for p in protocols} for who in ("model", "zero")}
    skipped = 0
    try:
        batches = loader
        if progress:
            from tqdm import tqdm
            batches = tqdm(loader, desc="evaluate", unit="batch", leave=False)
        for i, batch in enumerate(batches):
            if max_batches is not None and i >= max_batches:
                break
            pc1, pc2 = batch["pc1"].to(device, dtype), batch["pc2"].to(device, dtype)  # (B, N, 3)
            gt, mask = batch["flow"].to(device, dtype), batch["mask"].to(device)  # (B, N, 3), (B, N)
            feat1, feat2 = _features(batch, model, device)
            if feat1 is not None:
                feat1, feat2 = feat1.to(dtype), feat2.to(dtype)
            pred = predict_flow(model, pc1, pc2, feat1, feat2, reorderings, scale, generator,
                                npoints=max(pc1.shape[1], pc2.shape[1]))  # (B, N, 3), the clouds as loaded
            if on_batch is not None:
                on_batch(batch, pred)
            keep = mask.any(dim=1)  # (B,): a pair without any valid point has no metrics
            if not bool(keep.all()):
                skipped += int((~keep).sum())
                pred, gt, mask = pred[keep], gt[keep], mask[keep]
                if not bool(keep.any()):
                    continue
            for who, flow in (("model", pred), ("zero", torch.zeros_like(gt))):
                for p in protocols:
                    for key, value in scene_flow_metrics(flow, gt, mask, protocol=p).items():
                        out[who][p].setdefault(key, []).append(value.detach().double().cpu().numpy())
    finally:
        model.train(was_training)
    if skipped:
        warnings.warn(f"left out {skipped} pair(s) whose mask selects no point (their metrics are undefined)",
                      stacklevel=2)
    if not out["model"][protocols[0]]:
        raise ValueError("loader yielded no pair to evaluate (none, or none with a valid point)")
    return {who: {p: {k: np.concatenate(v) for k, v in d.items()} for p, d in by_p.items()}
            for who, by_p in out.items()}


def summarise(per_sample: dict[str, np.ndarray]) -> dict[str, float]:
    """A data set's figures: the mean over samples of each per-sample metric (FlowNet3D's convention).

    Samples where a metric is undefined (ADE of a sample without moving points is NaN) are left out of
    that metric's mean; a metric undefined on every sample stays NaN and prints as `n/a`.
    """
    summary = {}
    for key in METRICS:
        v = np.asarray(per_sample[key], dtype=np.float64)
        ok = np.isfinite(v)
        summary[key] = float(v[ok].mean()) if ok.any() else math.nan
    summary["samples"] = int(len(per_sample["epe"]))
    return summary


def format_table(rows: list[tuple[str, dict[str, float]]]) -> str:
    """A plain-text table with one row per `(label, summary)` and the columns of `METRICS`."""
    header = ["", *(_COLUMNS[k][0] for k in METRICS), "samples"]
    body = [[label, *("n/a" if math.isnan(s[k]) else _COLUMNS[k][2].format(s[k] * _COLUMNS[k][1])
                      for k in METRICS), str(s["samples"])] for label, s in rows]
    widths = [max(len(r[c]) for r in [header, *body]) for c in range(len(header))]
    line = lambda r: "  ".join(x.ljust(w) if c == 0 else x.rjust(w) for c, (x, w) in enumerate(zip(r, widths)))
    return "\n".join([line(header), "  ".join("-" * w for w in widths), *map(line, body)])


def summary_rows(results: dict, model_label: str = "FlowNet3D") -> list[tuple[str, dict[str, float]]]:
    """`(label, summary)` rows of an `evaluate_model` result: the model and zero flow, per protocol."""
    rows = []
    for p in results["model"]:
        rows.append((f"{model_label} [{p}]", summarise(results["model"][p])))
        rows.append((f"zero flow [{p}]", summarise(results["zero"][p])))
    return rows


def held_out_line(rows: list[tuple[str, dict[str, float]]], held_out: int, dry_run: bool = False) -> str:
    """What the final table counts: the held-out pairs it was computed on, of how many there are."""
    n = rows[0][1]["samples"]
    if n == held_out:
        return f"held-out pairs ({n})"
    return f"held-out pairs ({n} of {held_out}{', one batch: a dry run' if dry_run else ''})"


def verdict(rows: list[tuple[str, dict[str, float]]]) -> str:
    """One line on the first protocol's rows of `summary_rows`: the model's EPE against zero flow's and
    its ACC(0.10) against zero flow's (the share of points it gets right, which a lower EPE alone does
    not show), and, where the EPE is not below zero flow's, what to expect (FlowNet3D needs far more
    steps than minutes give)."""
    (_, model), (_, zero) = rows[0], rows[1]
    ratio = model["epe"] / zero["epe"] if zero["epe"] > 0 else float("inf")
    acc = lambda s: "n/a" if math.isnan(s["acc10"]) else f"{100 * s['acc10']:.1f} %"  # noqa: E731
    line = (f"EPE {model['epe']:.4f} against {zero['epe']:.4f} for zero flow ({ratio:.2f} x), "
            f"ACC(0.10) {acc(model)} against {acc(zero)}")
    if ratio < 1:
        return line + ": better than predicting no motion."
    return (line + ": not better than predicting no motion. FlowNet3D's recipe runs about 190k optimiser "
            "steps, far more than a few CPU minutes give (benchmarks/results/learnability.md).")
