"""Accuracy of the reconstruction: the shape of the paper's Table 3 on generated deforming sequences, and the
pipeline's frame rate (the speed of its steps is `benchmarks/reconstruction_speed.py`'s).

    python benchmarks/reconstruction_accuracy.py            # the shipped flownet3d-xyz and flownet3dpp-xyz

For each sequence of `fast.data.sequences` (arm bending, bar twisting, sheet waving) it runs
`python -m fast.reconstruct` with every flow source and reports the mean distance of the canonical
mesh to the ground truth (mm): KillingFusion alone, SobolevFusion alone, zero flow + the Eq. 6-8
refinement (the control: what the model rows owe to the refinement rather than to the flow),
KF + FlowNet3D, KF + FlowNet3D++ (the checkpoints given; a row without one is marked "no
checkpoint") and the ground-truth flow (the upper bound); `--reuse` keeps finished runs. Then one
timing run of the fast pipeline at `--timing-volume` (256^3, the paper's size) gives frames per
second and the share of each step. Writes a Markdown report (`--out`, default
benchmarks/results/reconstruction_accuracy.md) with the command and the machine (a `## Findings` part written
by hand below it is kept), and each run's folder (meshes, CSVs, Fig. 4-style error pictures) under
`--work`.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]

from _results import write_keeping_findings  # noqa: E402 (benchmarks/_results.py, beside this script)
from fast import reconstruct  # noqa: E402
from fast.pipeline import STEPS  # noqa: E402
from fast.data.sequences import generate_sequence  # noqa: E402

SEQUENCES = (("arm", "bend"), ("bar", "twist"), ("sheet", "wave"))


def methods(args) -> list[tuple[str, list[str] | None]]:
    """(row label, reconstruct arguments or None when its checkpoint is missing)."""
    model = lambda c: ["--flow", "model", "--checkpoint", str(c)] if c else None  # noqa: E731
    return [("KillingFusion", ["--flow", "none", "--baseline", "killing"]),
            ("SobolevFusion", ["--flow", "none", "--baseline", "sobolev"]),
            ("zero flow + refinement", ["--flow", "zero"]),
            ("KF + FlowNet3D", model(args.f3d)), ("KF + FlowNet3D++", model(args.f3dpp)),
            ("ground-truth flow", ["--flow", "oracle"])]


def run_one(data: Path, out: Path, extra: list[str], common: list[str], reuse: bool = False) -> dict:
    """One `python -m fast.reconstruct` run; `reuse`: an earlier run's summary in `out` made by the same command."""
    argv = [str(data), "--out", str(out), "--no-progress", *common, *extra]
    done = out / "summary.json"
    if reuse and done.is_file():
        summary = json.loads(done.read_text())
        if summary.get("command") == "python -m fast.reconstruct " + " ".join(argv):
            return summary
    args = reconstruct.build_parser().parse_args(argv)
    args.command = "python -m fast.reconstruct " + " ".join(argv)
    return reconstruct.run(args)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--f3d", default="flownet3d-xyz",
                   help="FlowNet3D: a shipped model name, .npz or checkpoint (default %(default)s, trained with --loss l2)")
    p.add_argument("--f3dpp", default="flownet3dpp-xyz",
                   help="FlowNet3D++: a shipped model name, .npz or checkpoint (default %(default)s, --loss l2+pp+cos)")
    p.add_argument("--frames", type=int, default=12, help="frames per sequence (default 12)")
    p.add_argument("--sequences", type=int, default=len(SEQUENCES), help="how many of the three sequences")
    p.add_argument("--volume", type=int, default=128, help="voxels per side for the table (default 128)")
    p.add_argument("--voxel", type=float, default=0.004, help="voxel size in metres (default 0.004)")
    p.add_argument("--downsample", type=int, default=2, help="pixel step for the table (default 2)")
    p.add_argument("--baseline-step", type=float, default=None, help="override the baselines' step")
    p.add_argument("--refine-step", type=float, default=None,
                   help="override Eq. 7's step (0.1 / trunc^2 = 0.00625: the normalised TSDF's units)")
    p.add_argument("--timing-volume", type=int, default=256, help="volume of the timing run (0: skip)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reuse", action="store_true",
                   help="keep the runs already in --work that were made by the same command (resume an interrupted run)")
    p.add_argument("--work", type=Path, default=ROOT / "runs" / "reconstruction-benchmark")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "reconstruction_accuracy.md")
    a = p.parse_args(argv)
    common = ["--volume", str(a.volume), "--voxel", str(a.voxel), "--downsample", str(a.downsample)]
    if a.baseline_step is not None:
        common += ["--baseline-step", str(a.baseline_step)]
    if a.refine_step is not None:
        common += ["--refine-step", str(a.refine_step)]
    table, started = {}, time.time()
    for shape, motion in SEQUENCES[:a.sequences]:
        name = f"{shape}-{motion}"
        data = a.work / "data" / f"{name}-s{a.seed}-f{a.frames}"
        if not (data / "sequence.json").is_file():
            generate_sequence(data, shape, motion, frames=a.frames, seed=a.seed)
        for label, extra in methods(a):
            if extra is None:
                table[(name, label)] = None
                continue
            out = a.work / name / label.replace(" ", "").replace("+", "_")
            summary = run_one(data, out, extra, common, reuse=a.reuse)
            table[(name, label)] = summary
            print(f"{name:12s} {label:20s} mean {summary['mesh_error_mm']['mean']:.3f} mm", flush=True)
    timing = None
    if a.timing_volume:
        data = a.work / "data" / f"arm-bend-s{a.seed}-f{a.frames}"
        timing = run_one(data, a.work / f"timing-{a.timing_volume}", ["--flow", "oracle", "--frames", "0:2"],
                         ["--volume", str(a.timing_volume), "--voxel", "0.003"], reuse=a.reuse)
    write_report(a, table, timing, time.time() - started, argv if argv is not None else sys.argv[1:])
    return 0


def write_report(a, table, timing, seconds, argv) -> None:
    names = sorted({n for n, _ in table}, key=[f"{s}-{m}" for s, m in SEQUENCES].index)
    labels = [label for label, _ in methods(a)]
    lines = ["# Dynamic reconstruction: the shape of the paper's Table 3", "",
             f"Command: `python benchmarks/reconstruction_accuracy.py {' '.join(map(str, argv))}` "
             f"({seconds / 60:.1f} min)", "",
             f"Machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, "
             f"torch {torch.__version__}, "
             f"{'CUDA ' + torch.cuda.get_device_name() if torch.cuda.is_available() else 'CPU only'}", "",
             f"Sequences: `fast.data.sequences`, {a.frames} frames each, seed {a.seed}, 640x480 Snoopy camera, "
             f"every {a.downsample}. pixel; volume {a.volume}^3 at {a.voxel * 1000:g} mm; 30 refinement "
             "iterations; baselines to their stopping rule (largest update < 0.01 voxel) or their cap of 100 iterations.", "",
             "Mean distance of the canonical mesh's vertices to the ground-truth surface (mm; median in "
             "parentheses; the last row averages the sequences' means):", "",
             "| sequence | " + " | ".join(labels) + " |", "|---" * (len(labels) + 1) + "|"]
    for n in names:
        cells = [f"{table[(n, lab)]['mesh_error_mm']['mean']:.3f} ({table[(n, lab)]['mesh_error_mm']['median']:.3f})"
                 if table[(n, lab)] else "no checkpoint" for lab in labels]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    means = [[table[(n, lab)]["mesh_error_mm"]["mean"] for n in names if table[(n, lab)]] for lab in labels]
    lines.append("| **mean** | " + " | ".join(f"**{sum(m) / len(m):.3f}**" if len(m) == len(names) else "-"
                                             for m in means) + " |")
    lines += ["", "Frames per second of each run (its frame loop: reading the depth map, the flow source and "
              "`process_frame`, over the live frames; the last row: all the sequences' frames over their time):", "",
              "| sequence | " + " | ".join(labels) + " |", "|---" * (len(labels) + 1) + "|"]
    for n in names:
        lines.append(f"| {n} | " + " | ".join(f"{table[(n, lab)]['fps']:.2f}" if table[(n, lab)] else "-" for lab in labels)
                     + " |")
    overall = [[table[(n, lab)] for n in names if table[(n, lab)]] for lab in labels]
    lines.append("| **all** | " + " | ".join(
        f"**{sum(len(s['frames']) - 1 for s in runs) / sum(s['seconds'] for s in runs):.2f}**" if runs else "-"
        for runs in overall) + " |")
    lines += ["", "For orientation, the paper's Table 3 (real KillingFusion data, its own trained models; "
              "no SobolevFusion or oracle rows): Snoopy KF 3.543, KF + FlowNet3D 2.348, KF + FlowNet3D++ 2.297; "
              "Duck 3.896, 3.012, 2.561 mm."]
    if timing:
        total = sum(timing["step_seconds"].values())
        share = ", ".join(f"{s} {100 * timing['step_seconds'][s] / total:.0f} %" for s in STEPS)
        lines += ["", f"Speed (fast pipeline, {timing['device']}, {timing['dtype']}, "
                      f"{timing['config']['volume']}^3 at 3 mm, 640x480, ground-truth flow): "
                      f"{timing['fps']:.3f} frames/s; share of each step: {share}."]
    write_keeping_findings(a.out, lines + [""])
    (a.out.with_suffix(".json")).write_text(json.dumps({f"{n}|{lab}": (s["mesh_error_mm"] if s else None)
                                                        for (n, lab), s in table.items()}, indent=2) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    sys.exit(main())
