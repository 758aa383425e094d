"""Ship the two trained models and write their model card (`fast/models/README.md`).

Takes the run folders of the two committed training commands (below), writes each run's final
weights (`last.pt`, not the best on the held-out split) as `fast/models/<name>.npz` in float32
(`fast.checkpoint.save_weights`'s format, which `reference.flownet3d` reads without torch),
evaluates them with `python -m fast.evaluate` on pairs neither saw (256 pairs of the built-in
generator with another seed, 7) and on the KITTI sample (converted by `fast.data.prepare_kitti`)
beside zero flow, and writes the card: data and seed, command, steps, wall time, machine, metrics.

    python -m fast.train --synthetic-train 2000 --epochs 15 --lr-decay-epochs 7 --loss l2 \\
        --threads 1 --name flownet3d-xyz        # and --epochs 16 --loss l2+pp+cos --name flownet3dpp-xyz
    python benchmarks/model_card.py --runs runs                    # export, evaluate, write the card
"""
from __future__ import annotations

import argparse
import csv
import json
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
from _results import machine  # noqa: E402 (benchmarks/_results.py, beside this script)

MODELS = {"flownet3d-xyz": "l2", "flownet3dpp-xyz": "l2+pp+cos"}
TRAIN_COMMAND = ("python -m fast.train --synthetic-train 2000 --epochs {epochs} --lr-decay-epochs 7 --loss {loss} "
                 "--threads 1 --name {name}")
KITTI_RAW = ROOT.parent / "shared" / "data" / "kitti_sf2015"
UNSEEN_SEED, UNSEEN_PAIRS = 7, 256
HEADER = "| model | EPE (m) | ACC(0.05) % | ACC(0.10) % | ADE (deg) | outliers % |"
RULE = "| --- | ---: | ---: | ---: | ---: | ---: |"


def export(run_dir: Path, out: Path) -> dict:
    """``run_dir/last.pt``'s model as float32 ``.npz``; returns the run's config and training record."""
    from fast.checkpoint import save_weights
    from fast.inference import load_model

    save_weights(load_model(run_dir / "last.pt").float(), out)    # strictly, through the checkpoint's model_config
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return dict(config=json.loads((run_dir / "config.json").read_text()), rows=rows)


def evaluate(model: str, data: Path, fmt: str, tmp: Path) -> dict:
    out = tmp / f"{Path(model).stem}-{fmt}.json"
    subprocess.run([sys.executable, "-m", "fast.evaluate", model, "--data", str(data), "--format", fmt,
                    "--protocol", "flownet3d", "--device", "cpu", "--json", str(out)], check=True, cwd=ROOT,
                   stdout=subprocess.DEVNULL)
    rows = json.loads(out.read_text())["results"]
    model_row = next(v for k, v in rows.items() if "zero" not in k.lower())
    zero_row = next(v for k, v in rows.items() if "zero" in k.lower())
    return dict(model=model_row, zero=zero_row)


def row(name: str, m: dict) -> str:
    return (f"| {name} | {m['epe']:.4f} | {100 * m['acc05']:.1f} | {100 * m['acc10']:.1f} | {m['ade_deg']:.1f} | "
            f"{100 * m['outliers']:.1f} |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=Path, default=ROOT / "runs", help="folder holding the two run folders")
    ap.add_argument("--out", type=Path, default=ROOT / "fast" / "models")
    args = ap.parse_args(argv)
    from fast.data.synthetic import builtin_dataset

    runs = {name: export(args.runs / name, args.out / f"{name}.npz") for name in MODELS}
    crop = runs["flownet3dpp-xyz"]["config"]["synthetic_crop"]
    unseen = builtin_dataset(n_train=1, n_test=UNSEEN_PAIRS, seed=UNSEEN_SEED, npoints=1024, progress=False, crop=crop)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        kitti = None
        if KITTI_RAW.is_dir():
            kitti = tmp / "kitti"
            subprocess.run([sys.executable, "-m", "fast.data.prepare_kitti", str(KITTI_RAW), str(kitti)], check=True,
                           cwd=ROOT, stdout=subprocess.DEVNULL)
        for name in MODELS:
            results[name] = {"unseen": evaluate(name, unseen, "ft3d", tmp)}
            if kitti is not None:
                results[name]["kitti"] = evaluate(name, kitti, "kitti", tmp)

    lines = ["# Shipped models: model card", "",
             "`fast.load_model(NAME)` reads `fast/models/NAME.npz` (package data; the `.npz` format of "
             "`fast.checkpoint.save_weights`, which `reference.flownet3d` also reads, without torch). "
             "Both are XYZ models (coordinates only, no colour), trained on the built-in procedural data "
             "by one command each, on CPU, and written by `python benchmarks/model_card.py` (this file too).",
             "", "| name | model | loss | file size |", "| --- | --- | --- | --- |"]
    for name, loss in MODELS.items():
        size = (args.out / f"{name}.npz").stat().st_size / 2**20
        lines.append(f"| `{name}` | {'FlowNet3D++' if 'pp' in name else 'FlowNet3D'} | `{loss}` | {size:.1f} MB |")
    cfg = runs["flownet3dpp-xyz"]["config"]
    lines += ["", "## Training", "",
              f"Data: the built-in generator (`fast.data.synthetic`, seed 0): {cfg['synthetic_train']} training and "
              f"{cfg['synthetic_test']} held-out pairs of {cfg['synthetic_points']} points a frame, "
              f"`--synthetic-crop {cfg['synthetic_crop']}`; {cfg['npoints']} points drawn a frame, afresh every epoch. "
              f"Network: FlowNet3D's layer widths and radii, sa npoints {' '.join(map(str, cfg['sa_npoints']))}, "
              f"flow-embedding k {cfg['embedding_k']}, `--length-unit {cfg['length_unit']}` "
              f"(`benchmarks/results/plateau.md`). Adam {cfg['lr']:g}, x{cfg['lr_decay']} every {cfg['lr_decay_epochs']} "
              f"epochs, batch {cfg['batch_size']}, training seed {cfg['seed']}.", "",
              f"Machine: {machine()}; one thread a run, the two runs side by side (and beside other work: "
              "the wall times are loose).", "",
              "Each run was started with `--epochs 20` and stopped after the epoch given below for lack of time; "
              "the learning-rate and BatchNorm schedules and the data order depend on the epoch index only, so "
              "the weights are those of the command as written, with that `--epochs`.", "",
              "| name | command | epochs | optimiser steps | wall time | held-out EPE at the end (zero flow) |",
              "| --- | --- | ---: | ---: | ---: | --- |"]
    for name, loss in MODELS.items():
        rows = runs[name]["rows"]
        wall = sum(float(r["epoch_time_s"]) for r in rows)
        last = rows[-1]
        command = TRAIN_COMMAND.format(epochs=len(rows), loss=loss, name=name)
        lines.append(f"| `{name}` | `{command}` | {len(rows)} | {last['step']} | "
                     f"{wall / 60:.0f} min | {float(last['val_epe']):.4f} ({float(last['val_epe_zero']):.4f}) |")
    lines += ["", f"## Unseen synthetic pairs ({UNSEEN_PAIRS} pairs of the generator with seed {UNSEEN_SEED}, same crop)", "",
              "FlowNet3D protocol (`python -m fast.evaluate NAME --data DIR --protocol flownet3d`), "
              f"{cfg['npoints']} points a frame:", "",
              HEADER, RULE]
    for name in MODELS:
        lines.append(row(f"`{name}`", results[name]["unseen"]["model"]))
    z = results["flownet3dpp-xyz"]["unseen"]["zero"]
    lines.append(row("zero flow", z))
    for name in MODELS:
        m = results[name]["unseen"]["model"]
        lines.append("")
        lines.append(f"`{name}`: EPE {m['epe'] / z['epe']:.2f} x zero flow's ({100 * (1 - m['epe'] / z['epe']):.0f} % below).")
    if all("kitti" in r for r in results.values()):
        lines += ["", "## KITTI sample (one scene of KITTI Scene Flow 2015, `fast.data.prepare_kitti`)", "",
                  "Trained on synthetic data only, never on KITTI; a single scene, so a noisy figure:", "",
                  HEADER, RULE]
        for name in MODELS:
            lines.append(row(f"`{name}`", results[name]["kitti"]["model"]))
        lines.append(row("zero flow", results["flownet3dpp-xyz"]["kitti"]["zero"]))
    lines += ["", f"Written by `python benchmarks/model_card.py {shlex.join(argv if argv is not None else sys.argv[1:])}`."
              .replace(" `.", "`."), ""]
    (args.out / "README.md").write_text("\n".join(lines))
    (args.out / "model_card.json").write_text(json.dumps(results, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
