"""What keeps a FlowNet3D trained on the built-in data from transferring: measurements for `transfer.md`.

    python benchmarks/transfer.py stats  --kitti KITTI_NPZ_DIR                 # data statistics, what the layers see
    python benchmarks/transfer.py models --kitti KITTI_NPZ_DIR --synthetic 16  # shipped models at 256 / 1024 / 2048 points
    python benchmarks/transfer.py train base augment ...                       # the probe runs (PROBES), into runs/transfer
    python benchmarks/transfer.py probe base augment ... --kitti KITTI_NPZ_DIR --synthetic 16   # evaluate them
    python benchmarks/transfer.py probe --runs runs/ship --section retrained --kitti ...       # the retrained runs

Each subcommand writes its section to `benchmarks/results/transfer.json` (merged with the others) and
`benchmarks/results/transfer.md` is regenerated from that file, keeping its hand-written
`## Findings`. KITTI_NPZ_DIR holds FlowNet3D-format KITTI files
(`python -m fast.data.prepare_kitti KITTI_SF2015/training KITTI_NPZ_DIR`). The evaluation sets are
`benchmarks/transfer_sets.py`'s, none of them used to choose anything that was trained.

**What the flow embedding sees.** FlowNet3D's flow embedding pairs each level-2 point of frame 1
with its k nearest level-2 points of frame 2 (farthest point sampling to ``sa_npoints[0]``, then to
``sa_npoints[1]``). A point's true position in frame 2, ``x + v``, is *in view* when the nearest
level-2 frame-2 point to ``x + v`` is among those k: otherwise no entry of the max-pool can hold
the match. We report that fraction, ``|v|`` against the level-2 spacing (mean nearest-neighbour
distance) and the k-th neighbour's distance, and how many of sa1's ``nsample`` ball-query slots hold
distinct points (the rest repeat the first: a sparse cloud leaves the first layer a single point).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

import fast
from fast.metrics import scene_flow_metrics
from fast.neighbours import ball_query, farthest_point_sample, knn

from _results import machine, write_keeping_findings  # benchmarks/_results.py, beside this script
from transfer_sets import deforming_pairs, kitti_pairs, synthetic_pairs, translated_pairs  # likewise

RESULTS = Path(__file__).resolve().parent / "results"
JSON = RESULTS / "transfer.json"
MD = RESULTS / "transfer.md"

#: (name, points a frame, sa_npoints, sa radii (m), embedding k): the hierarchies compared
HIERARCHIES = (
    ("quick (shipped)", 256, (128, 64, 16, 8), (0.5, 1.0, 2.0, 4.0), 16),
    ("mid", 1024, (512, 128, 32, 8), (0.5, 1.0, 2.0, 4.0), 32),
    ("paper", 2048, (1024, 256, 64, 16), (0.5, 1.0, 2.0, 4.0), 64),
)


#: The probe runs: the first 10 epochs of the no-argument run's recipe (`python -m fast.train`: quick
#: preset, xyz, l2+pp+cos, 640 pairs, learning-rate step at epoch 8; `--resume RUN --epochs 20`
#: completes it) with one change each; `scenes-160` takes the same steps over a quarter of the
#: scenes, `density-1024` (four times the cost a step) half the epochs. `python benchmarks/transfer.py
#: train NAME ...` runs them one after another.
PROBE_EPOCHS = ["--epochs", "10"]
PROBES = {
    "base": [],
    "augment": ["--augment-rotation", "10", "--augment-scale", "0.05", "--augment-shift2", "0.3"],
    "ego": ["--synthetic-motion", "ego"],
    "whole-view": ["--synthetic-crop", "1.0"],
    "density-1024": ["--epochs", "5", "--npoints", "1024", "--synthetic-points", "2048",
                     "--sa-npoints", "512", "128", "32", "8", "--embedding-k", "32"],
    "scenes-160": ["--synthetic-train", "160", "--epochs", "40", "--lr-decay-epochs", "32"],
    # the two that helped, together: the first 10 epochs of the shipped flownet3dpp-xyz's run
    "augment-mixed": ["--augment-rotation", "10", "--augment-scale", "0.05", "--augment-shift2", "0.3",
                      "--synthetic-motion", "mixed"],
}


def sets(kitti: str | None, n_synthetic: int = 16) -> dict[str, tuple[list[dict], float]]:
    """The evaluation sets, each with the scale factor a model sees it at."""
    out = {
        "synthetic, crop 0.5": (synthetic_pairs(n_synthetic, crop=0.5, npoints=2048), 1.0),
        "synthetic, whole view": (synthetic_pairs(n_synthetic, crop=1.0, npoints=2048), 1.0),
        "synthetic, ego motion": (synthetic_pairs(n_synthetic, crop=1.0, npoints=2048, motion="ego"), 1.0),
        "translated frames": (translated_pairs(), 1.0),
    }
    if kitti:
        out["KITTI"] = (kitti_pairs(kitti), 1.0)
    out["deforming objects"] = (deforming_pairs(), 1.0)
    return out


def _scaled(p: dict, scale: float) -> dict:
    """The pair in the model's metres: times its own ``scale`` where it has one, else `scale`."""
    k = p.get("scale", scale)
    return {**p, "points1": p["points1"] * k, "points2": p["points2"] * k, "flow": p["flow"] * k}


def _sample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    idx = rng.choice(len(points), n, replace=len(points) < n)
    return idx


def data_statistics(pairs: list[dict], scale: float) -> dict:
    """Flow magnitudes, the mean (ego-like) motion, depth range and point spacing, in the model's metres."""
    pairs = [_scaled(p, scale) for p in pairs]
    flows = np.concatenate([p["flow"][p["mask"]] for p in pairs])
    mag = np.linalg.norm(flows, axis=1)
    means = np.array([np.linalg.norm(p["flow"][p["mask"]].mean(0)) for p in pairs])
    spread = np.array([np.linalg.norm(p["flow"][p["mask"]] - p["flow"][p["mask"]].mean(0), axis=1).mean()
                       for p in pairs])
    z = np.concatenate([p["points1"][:, 2] for p in pairs])
    width = np.array([np.ptp(p["points1"][:, 0]) for p in pairs])
    rng = np.random.default_rng(0)
    spacing = {}
    for n in (256, 1024, 2048):
        d = []
        for p in pairs:
            pts = torch.as_tensor(p["points1"][_sample(p["points1"], n, rng)])
            dist, _ = knn(pts, pts, 2)
            d.append(float(dist[:, 1].mean()))
        spacing[n] = float(np.mean(d))
    return {"pairs": len(pairs), "points": int(np.mean([len(p["points1"]) for p in pairs])),
            "flow_mean": float(mag.mean()), "flow_median": float(np.median(mag)), "flow_p90": float(np.percentile(mag, 90)),
            "mean_motion": float(means.mean()), "spread": float(spread.mean()),
            "depth_p5": float(np.percentile(z, 5)), "depth_p95": float(np.percentile(z, 95)),
            "width": float(width.mean()), "spacing": spacing}


def embedding_view(pairs: list[dict], scale: float, npoints: int, sa_npoints, radii, k: int) -> dict:
    """What FlowNet3D's sa1 and flow embedding see at this density (module docstring)."""
    rng = np.random.default_rng(1)
    seen, ratio_spacing, ratio_k, fill = [], [], [], []
    for p in pairs:
        p = _scaled(p, scale)
        i1, i2 = _sample(p["points1"], npoints, rng), _sample(p["points2"], npoints, rng)
        x1 = torch.as_tensor(p["points1"][i1])
        x2 = torch.as_tensor(p["points2"][i2])
        v1 = torch.as_tensor(p["flow"][i1])
        m1 = torch.as_tensor(p["mask"][i1])
        c1 = farthest_point_sample(x1, sa_npoints[0])
        ball = ball_query(x1, x1[c1], radii[0], 16)                         # (M, 16)
        fill.append(float(np.mean([len(set(r.tolist())) for r in ball])))
        l2a = c1[farthest_point_sample(x1[c1], sa_npoints[1])]
        c2 = farthest_point_sample(x2, sa_npoints[0])
        l2b = c2[farthest_point_sample(x2[c2], sa_npoints[1])]
        y1, y2, v, m = x1[l2a], x2[l2b], v1[l2a], m1[l2a]
        dist, nbr = knn(y2, y1, k)                                           # (M, k) frame-2 around frame 1
        _, match = knn(y2, y1 + v, 1)                                        # nearest frame-2 point to x + v
        inside = (nbr == match).any(dim=1)
        sp, _ = knn(y2, y2, 2)
        spacing = float(sp[:, 1].mean())
        mag = torch.linalg.vector_norm(v, dim=1)
        seen.append(float(inside[m].double().mean()))
        ratio_spacing.append(float(mag[m].mean()) / spacing)
        ratio_k.append(float((mag[m] / dist[m][:, -1]).mean()))
    return {"in_view": float(np.mean(seen)), "flow_over_spacing": float(np.mean(ratio_spacing)),
            "flow_over_kth": float(np.mean(ratio_k)), "sa1_distinct": float(np.mean(fill))}


def extents(points: np.ndarray) -> np.ndarray:
    """The paper's box measure of a cloud: x and y extents (peak to peak) and the largest depth z."""
    return np.array([np.ptp(points[:, 0]), np.ptp(points[:, 1]), points[:, 2].max()])


def training_extents(crop: float = 0.5, motion: str = "objects") -> np.ndarray:
    """The median `extents` of frame 1 over 16 pairs of the training data's kind (training seed 0)."""
    pairs = synthetic_pairs(16, seed=0, npoints=2048, crop=crop, motion=motion)
    return np.median([extents(p["points1"]) for p in pairs], axis=0)


def evaluate(model, pairs: list[dict], scale: float, npoints: int | None, fit: np.ndarray | None = None) -> dict:
    """Mean metrics over the pairs, every point of frame 1 given a flow (`fast.predict_flow`).

    `fit`: the paper's KITTI protocol instead of `scale` — each pair resized per axis so that its
    `extents` are these (the training data's), the flow resized back; the metrics in the same
    metres as without it (the data's, times the pair's or the set's `scale`)."""
    rows, zero = [], []
    for p in pairs:
        k = p.get("scale", scale)
        s = k if fit is None else tuple(fit / extents(p["points1"]))
        pred = fast.predict_flow(model, p["points1"], p["points2"], scale=s, npoints=npoints)
        m = torch.as_tensor(p["mask"])
        gt = torch.as_tensor(p["flow"]) * k                                  # metrics in the model's metres
        rows.append(scene_flow_metrics(torch.as_tensor(pred) * k, gt, m))
        zero.append(scene_flow_metrics(torch.zeros_like(gt), gt, m))
    mean = lambda rs, k: float(np.mean([r[k] for r in rs]))
    return {"epe": mean(rows, "epe"), "acc10": mean(rows, "acc10"), "acc05": mean(rows, "acc05"),
            "zero_epe": mean(zero, "epe"), "ratio": mean(rows, "epe") / mean(zero, "epe")}


def _update(section: str, value) -> None:
    data = json.loads(JSON.read_text()) if JSON.exists() else {}
    data[section] = value
    JSON.write_text(json.dumps(data, indent=1) + "\n")
    render(data)


def render(data: dict) -> None:
    lines = ["# Transfer: what keeps the model trained on the built-in data from working on real scenes", "",
             f"Written by `python benchmarks/transfer.py {{stats,models,train,probe}}` (the commands in its "
             f"docstring; {JSON.name} holds the numbers, KITTI_NPZ_DIR is the KITTI sample converted by "
             f"`python -m fast.data.prepare_kitti`); machine: {data.get('machine', '?')}, shared with other work "
             f"(load average 5-12 while these ran).", ""]
    if "stats" in data:
        lines += ["## The data: flows, motion, depth, density", "",
                  "Per set, in the metres the model sees (the deforming objects scaled to span 8 m, as "
                  "`fast.reconstruct` does). *mean motion*: the "
                  "norm of a pair's mean flow (ego-motion and a dominant object), *spread*: the mean distance "
                  "of the flows from it (how far from one translation); *spacing*: mean nearest-neighbour "
                  "distance of frame 1 at N points.", "",
                  "| set | pairs | |v| mean / median / p90 (m) | mean motion | spread | depth p5-p95 (m) | width (m) "
                  "| spacing at 256 / 1024 / 2048 (m) |", "| --- | ---: | --- | ---: | ---: | --- | ---: | --- |"]
        for name, s in data["stats"]["sets"].items():
            sp = s["spacing"]
            lines.append(f"| {name} | {s['pairs']} | {s['flow_mean']:.3f} / {s['flow_median']:.3f} / {s['flow_p90']:.3f} "
                         f"| {s['mean_motion']:.3f} | {s['spread']:.3f} | {s['depth_p5']:.1f}-{s['depth_p95']:.1f} "
                         f"| {s['width']:.1f} | {sp['256']:.3f} / {sp['1024']:.3f} / {sp['2048']:.3f} |")
        lines += ["", "## What the flow embedding sees at each density", "",
                  "*in view*: fraction of level-2 frame-1 points whose true frame-2 position's nearest level-2 point "
                  "is among the k the flow embedding pools (module docstring); |v| / spacing: flow against the "
                  "level-2 spacing; |v| / r_k: against the k-th neighbour's distance; sa1 distinct: distinct points "
                  "among sa1's 16 ball-query slots (radius 0.5 m).", "",
                  "| set | hierarchy | points | sa_npoints | k | in view | |v| / spacing | |v| / r_k | sa1 distinct |",
                  "| --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |"]
        for row in data["stats"]["views"]:
            lines.append(f"| {row['set']} | {row['hierarchy']} | {row['npoints']} | {' '.join(map(str, row['sa_npoints']))} "
                         f"| {row['k']} | {100 * row['in_view']:.1f} % | {row['flow_over_spacing']:.2f} "
                         f"| {row['flow_over_kth']:.2f} | {row['sa1_distinct']:.1f} |")
        lines.append("")
    for section, title in (("models", "The models shipped before this study, at each density"), ("probe", "Probe runs"),
                           ("retrained", "The models retrained with what the probes found")):
        if section not in data:
            continue
        rows = data[section]["rows"]
        names = list(dict.fromkeys(r["set"] for r in rows))
        zero = {r["set"]: r["zero_epe"] for r in rows}
        lines += [f"## {title}", "", data[section].get("note", ""), "",
                  "Each cell: EPE / zero flow's EPE, and ACC(0.10) in %; *resize* `fit` is the paper's KITTI protocol "
                  "(each pair resized per axis to the training data's extents). Zero flow's EPE (m): "
                  + ", ".join(f"{n} {zero[n]:.3f}" for n in names) + ".", "",
                  "| model | points | resize | " + " | ".join(names) + " |",
                  "| --- | ---: | --- | " + " | ".join("---:" for _ in names) + " |"]
        keys = list(dict.fromkeys((r["model"], r["npoints"], r.get("resize", "")) for r in rows))
        cell = {(r["model"], r["npoints"], r.get("resize", ""), r["set"]): r for r in rows}
        for key in keys:
            cells = [cell.get((*key, n)) for n in names]
            lines.append(f"| {key[0]} | {key[1]} | {key[2]} | " + " | ".join(
                f"{c['ratio']:.3f} ({100 * c['acc10']:.1f})" if c else "" for c in cells) + " |")
        lines.append("")
    write_keeping_findings(MD, lines)


def cmd_stats(args) -> None:
    all_sets = sets(args.kitti)
    out = {"sets": {}, "views": []}
    for name, (pairs, scale) in all_sets.items():
        out["sets"][name] = data_statistics(pairs, scale)
        for hname, n, sa, radii, k in HIERARCHIES:
            out["views"].append({"set": name, "hierarchy": hname, "npoints": n, "sa_npoints": sa, "k": k,
                                 **embedding_view(pairs, scale, n, sa, radii, k)})
        print(name, json.dumps(out["sets"][name]))
    _update("machine", machine())
    _update("stats", json.loads(json.dumps(out)))


def _eval_rows(models: dict, all_sets: dict, densities, fits: dict | None = None) -> list[dict]:
    """Rows per model, set and density; with `fits` (model -> training extents) also the paper's resize."""
    rows = []
    for mname, model in models.items():
        for sname, (pairs, scale) in all_sets.items():
            for n in densities:
                first = n == densities[0]                                    # the paper's resize at one density
                for fit in [None] + ([fits[mname]] if fits and mname in fits and first else []):
                    t = time.perf_counter()
                    r = evaluate(model, pairs, scale, n, fit)
                    rows.append({"model": mname, "set": sname, "npoints": n or "own",
                                 "resize": "fit" if fit is not None else "as given", **r})
                    print(mname, sname, n, rows[-1]["resize"], f"{r['ratio']:.3f} acc10 {r['acc10']:.3f} "
                          f"({time.perf_counter() - t:.0f} s)", flush=True)
    return rows


def cmd_models(args) -> None:
    torch.manual_seed(0)
    models = {name: fast.load_model(name) for name in ("flownet3d-xyz", "flownet3dpp-xyz")}
    fit = training_extents()
    rows = _eval_rows(models, sets(args.kitti, args.synthetic), (256, 1024, 2048), {m: fit for m in models})
    _update("models", {"note": "Every point of frame 1 gets a flow (`fast.predict_flow`, chunks of N points with N "
                               "drawn from frame 2); the models were trained at 256 points.", "rows": rows})


def cmd_train(args) -> None:
    import subprocess
    import sys
    unknown = [n for n in args.names if n not in PROBES]
    if unknown or not args.names:
        raise SystemExit(f"train: name probes among {', '.join(PROBES)}; got {unknown or 'none'}")
    for name in args.names:
        cmd = [sys.executable, "-m", "fast.train", "--threads", str(args.threads), "--runs-dir", args.runs,
               "--name", name, "--no-progress", *PROBE_EPOCHS, *PROBES[name]]
        print(" ".join(cmd[1:]), flush=True)
        subprocess.run(cmd, check=True)


def cmd_probe(args) -> None:
    models, fits = {}, {}
    for run in sorted(Path(args.runs).iterdir()):
        ckpt = run / "last.pt"
        if ckpt.exists() and (not args.names or run.name in args.names):
            models[run.name] = fast.load_model(str(ckpt))
            cfg = json.loads((run / "config.json").read_text())
            fits[run.name] = training_extents(cfg.get("synthetic_crop", 1.0), cfg.get("synthetic_motion", "objects"))
    rows = _eval_rows(models, sets(args.kitti, args.synthetic), (None,), fits)
    old = json.loads(JSON.read_text()).get(args.section, {}).get("rows", []) if JSON.exists() else []
    rows = [r for r in old if r["model"] not in models] + rows                  # runs evaluated earlier stay
    _update(args.section, {"note": args.note, "rows": sorted(rows, key=lambda r: list(PROBES).index(r["model"])
                                                        if r["model"] in PROBES else len(PROBES))})


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=("stats", "models", "train", "probe"))
    p.add_argument("names", nargs="*", help=f"train: the probes to run, one after another ({', '.join(PROBES)})")
    p.add_argument("--kitti", help="folder of FlowNet3D-format KITTI .npz files")
    p.add_argument("--synthetic", type=int, default=16, help="held-out synthetic pairs per view")
    p.add_argument("--runs", default="runs/transfer", help="train, probe: folder of fast.train run folders")
    p.add_argument("--note", default="", help="probe: the sentence above the table")
    p.add_argument("--section", default="probe", choices=("probe", "retrained"), help="probe: the table it goes in")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    {"stats": cmd_stats, "models": cmd_models, "train": cmd_train, "probe": cmd_probe}[args.what](args)


if __name__ == "__main__":
    main()
