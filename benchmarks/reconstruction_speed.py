"""Speed of the reconstruction at 256^3: this code against an older commit's and Open3D, in one run.

    python benchmarks/reconstruction_speed.py --checkpoint CKPT --baseline-ref REF [--frames 4] [--repeats 3]

(the accuracy of the reconstruction is `benchmarks/reconstruction_accuracy.py`'s). Part 1, the pipeline
per frame: `python -m fast.reconstruct`'s frames (`process_frame`
alone, no file input or meshing) at its defaults, 256^3 at 3 mm, 640x480, on a generated arm-bend
sequence (`fast.data.sequences`), with `--flow none` (KillingFusion to its cap of 100 iterations) and
`--flow model` (the FlowNet3D checkpoint given, then the 30 Eq. 6-8 iterations), timed for this
checkout and for a `git worktree` of `--baseline-ref` (the commit the results file names), each in a subprocess
(`benchmarks/_frame_run.py`), one after the other in the same run; the final volumes are compared
(SHA-256 of the TSDF, weight and pose). The baseline code runs KillingFusion over the whole volume
(minutes a frame), so it runs one live frame; this code runs `--frames`.

Part 2, the core steps: integrating one 640x480 depth frame into a 256^3 TSDF (the paper's
Snoopy setting, 3 mm voxels, truncation 4 voxels; out of place as `fast.integrate_tsdf` returns by
default, and in place as Open3D works); ray casting that volume; one `refine_field` iteration and one
KillingFusion iteration on 256^3, restricted to the band; point-to-plane ICP on 20k points (7-Scenes
frame 2 -> 0, 30 iterations). Each time is the median of `--repeats` runs after one warm-up, fast and
Open3D timed in interleaved rounds (so that they share the machine's spells of load); all on the CPU,
torch at its default thread count unless `--threads` says otherwise.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
import fast  # noqa: E402
import reference  # noqa: E402
from _results import write_keeping_findings  # noqa: E402 (benchmarks/_results.py, beside this script)
from fast.pipeline import STEPS  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
ITERATIONS = 30  # refine_field iterations timed (the paper's fixed count), set-up subtracted


def timed(fn, repeats: int) -> float:
    """Median wall time of `repeats` runs after one warm-up."""
    return timed_rounds({"": fn}, repeats)[""][0]


def timed_rounds(fns: dict, repeats: int) -> dict:
    """Median wall and CPU time (all threads of this process) of each function, after one warm-up each,
    timed in `repeats` interleaved rounds (f1, f2, ..., f1, f2, ...), so that competitors share the same
    spells of load on a busy machine; CPU / wall says how many cores a call kept busy."""
    for fn in fns.values():
        fn()  # warm-up (allocator, caches, lazy imports)
    walls = {name: [] for name in fns}
    cpus = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t, c = time.perf_counter(), time.process_time()
            fn()
            walls[name].append(time.perf_counter() - t)
            cpus[name].append(time.process_time() - c)
    return {name: (statistics.median(walls[name]), statistics.median(cpus[name])) for name in fns}


def snoopy_volume():
    K = fast.read_intrinsics(DATA / "snoopy" / "snoopy_calib.txt")
    depths = [fast.read_depth(DATA / "snoopy" / f"snoopy_depth_0000{i}.png") for i in (50, 51)]
    pts = fast.depth_to_points(torch.from_numpy(depths[0]), K, np.eye(4)).numpy()
    n, vs = 256, 0.003
    origin = np.median(pts, axis=0) - (n - 1) / 2 * vs
    return K, depths, n, vs, origin


def bench_integrate(repeats, o3d):
    K, depths, n, vs, origin = snoopy_volume()
    T = np.eye(4)
    F64, W64 = reference.empty_volume((n, n, n))
    F32, W32 = fast.empty_volume((n, n, n), dtype=torch.float32)
    Fi, Wi = fast.empty_volume((n, n, n), dtype=torch.float32)
    d32 = torch.from_numpy(depths[0]).float()
    fns = {"fast": lambda: fast.integrate_tsdf(F32, W32, d32, K, T, origin, vs),
           # the same frame again and again: weights grow, the work per call does not change
           "inplace": lambda: fast.integrate_tsdf(Fi, Wi, d32, K, T, origin, vs, inplace=True)}
    if o3d is not None:
        volume = o3d.pipelines.integration.UniformTSDFVolume(
            length=n * vs, resolution=n, sdf_trunc=4 * vs,
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor, origin=origin - 0.5 * vs)
        intrinsic = o3d.camera.PinholeCameraIntrinsic(640, 480, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.zeros((480, 640, 3), np.uint8)),
            o3d.geometry.Image(np.round(depths[0] * 1000).astype(np.uint16)), depth_scale=1000.0, depth_trunc=10.0,
            convert_rgb_to_intensity=False)
        fns["open3d"] = lambda: volume.integrate(rgbd, intrinsic, np.eye(4))
    t = timed_rounds(fns, repeats)
    task = "integrate one 640x480 frame into 256^3 (3 mm voxels)"
    ref = timed(lambda: reference.integrate_tsdf(F64, W64, depths[0], K, T, origin, vs), max(1, repeats // 2))
    row = {"task": task, "reference": ref, "fast": t["fast"][0]}
    inplace = {"task": task + ", in place (`inplace=True`, as Open3D updates its volume)", "reference": ref,
               "fast": t["inplace"][0]}
    dense = timed(lambda: fast.integrate_tsdf(F32, W32, d32, K, T, origin, vs, cull=False), 1)
    row["note"] = (f"fast returns new volumes (two 64 MiB copies included); with `cull=False` (every voxel projected, "
                   f"no box culling) it takes {dense:.3f} s. CPU seconds per call: fast {t['fast'][1]:.3f}, "
                   f"in place {t['inplace'][1]:.3f}")
    if o3d is not None:
        row["open3d"] = inplace["open3d"] = t["open3d"][0]
        row["note"] += (f", Open3D {t['open3d'][1]:.3f}. Open3D's `UniformTSDFVolume.integrate` is the same dense "
                        "256^3 float32 volume, updated in place: it projects every voxel (no frustum or block "
                        "culling, no hashing), with the same truncation (4 voxels) and no weight cap; it measures "
                        "eta along the ray rather than the optical axis (one more multiply per voxel)")
    return [row, inplace]


def bench_refine(repeats):
    K, depths, n, vs, origin = snoopy_volume()
    vols = []
    for depth in depths:
        F, W = fast.empty_volume((n, n, n), dtype=torch.float32)
        vols.append(fast.integrate_tsdf(F, W, torch.from_numpy(depth).float(), K, np.eye(4), origin, vs))
    (phi_l, w_l), (phi_g, w_g) = vols
    band = int(fast.band_mask(phi_l, phi_g, w_l, w_g).sum())
    v0 = torch.zeros((n, n, n, 3))
    args32 = dict(phi_live=phi_l, phi_global=phi_g, v0=v0, weight_live=w_l, weight_global=w_g)
    args64 = {k: v.double().numpy() for k, v in args32.items()}

    def per_iteration(fn, args, reps):
        """(cost of 1 + k iterations - cost of 1) / k: one iteration without the per-call set-up."""
        one = timed(lambda: fn(**args, iterations=1), reps)
        many = timed(lambda: fn(**args, iterations=1 + ITERATIONS), reps)
        return (many - one) / ITERATIONS, one

    ref_it, ref_one = per_iteration(reference.refine_field, args64, 1)
    fast_it, fast_one = per_iteration(fast.refine_field, args32, repeats)
    return {"task": f"one refine_field iteration, 256^3, band of {band} voxels (set-up excluded)",
            "reference": ref_it, "fast": fast_it,
            "note": f"one call with 1 iteration including set-up (validation, band, copy of v0; the reference also "
                    f"builds the (X, Y, Z, 3) gradient volume, fast does not): reference {ref_one:.3f} s, "
                    f"fast {fast_one:.3f} s"}


def bench_raycast(repeats, o3d):
    """Ray casting the Snoopy frame's 256^3 volume from a camera 1 cm to the side (fast), and Open3D's
    VoxelBlockGrid (its hashed, block-sparse TSDF; the dense UniformTSDFVolume has no ray casting)
    integrating the same frame and casting the same rays."""
    K, depths, n, vs, origin = snoopy_volume()
    F, W = fast.integrate_tsdf(*fast.empty_volume((n, n, n), dtype=torch.float32), torch.from_numpy(depths[0]).float(),
                               K, np.eye(4), origin, vs)
    T = np.eye(4)
    T[0, 3] = 0.01
    Tt = torch.from_numpy(T).float()
    fns = {"fast": lambda: fast.raycast(F, W, K, Tt, 480, 640, origin, vs)}
    hits = int(torch.isfinite(fns["fast"]()[0][..., 0]).sum())
    row = {"task": f"ray cast 640x480 rays into that 256^3 volume ({hits} hits)", "reference": None}
    if o3d is not None:
        o3c = o3d.core
        cpu = o3c.Device("CPU:0")
        vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
                                            attr_channels=((1), (1)), voxel_size=vs, block_resolution=8,
                                            block_count=100000, device=cpu)
        depth_img = o3d.t.geometry.Image(o3c.Tensor(np.round(depths[0] * 1000).astype(np.uint16)))
        intr = o3c.Tensor(K, o3c.float64)
        extr = o3c.Tensor(np.linalg.inv(T), o3c.float64)
        eye = o3c.Tensor(np.eye(4), o3c.float64)

        def integrate():
            coords = vbg.compute_unique_block_coordinates(depth_img, intr, eye, 1000.0, 3.0, 4.0)
            vbg.integrate(coords, depth_img, intr, eye, 1000.0, 3.0, 4.0)
            return coords

        integrate()
        frustum = vbg.compute_unique_block_coordinates(depth_img, intr, extr, 1000.0, 3.0, 4.0)
        fns["open3d"] = lambda: vbg.ray_cast(frustum, intr, extr, 640, 480, ["depth", "normal"], 1000.0, 0.1, 3.0,
                                             0.5, 4.0, 8)
        fns["open3d integrate"] = integrate
    t = timed_rounds(fns, repeats)
    row["fast"] = t["fast"][0]
    row["note"] = (f"fast marches each ray only where it passes 2^3-voxel cells holding an observed voxel with TSDF "
                   f"<= 0 (the result is the full half-voxel march's, bit for bit) and takes the normals' gradient "
                   f"at the hits alone; CPU seconds per call {t['fast'][1]:.3f}")
    if o3d is not None:
        row["open3d"] = t["open3d"][0]
        row["note"] += (f"; Open3D `VoxelBlockGrid.ray_cast` (8^3 blocks, the blocks in the frustum, depth and "
                        f"normal, CPU seconds {t['open3d'][1]:.3f}); integrating the frame into that grid takes "
                        f"{t['open3d integrate'][0]:.3f} s (against fast's dense 256^3 in the rows above)")
    return row


def bench_killing(repeats):
    """One KillingFusion iteration at 256^3 on the observed-only Snoopy pair, band and whole volume."""
    K, depths, n, vs, origin = snoopy_volume()
    vols = [fast.integrate_tsdf(*fast.empty_volume((n, n, n), dtype=torch.float32), torch.from_numpy(d).float(),
                                K, np.eye(4), origin, vs) for d in depths]
    (phi_l, w_l), (phi_g, w_g) = vols
    from fast.pipeline import observed_only

    live, canonical = observed_only(phi_l, w_l, phi_g, w_g)
    band = int(fast.solver_band(live, canonical).sum())
    kw = dict(min_update=0.0)

    def per_iteration(band_only, reps):
        one = timed(lambda: fast.killing_fusion(live, canonical, iterations=1, band_union_only=band_only, **kw), reps)
        many = timed(lambda: fast.killing_fusion(live, canonical, iterations=1 + 10, band_union_only=band_only, **kw),
                     reps)
        return (many - one) / 10, one

    band_it, band_one = per_iteration(True, repeats)
    whole_it, whole_one = per_iteration(False, 1)
    return {"task": f"one KillingFusion iteration, 256^3, band (union) of {band} voxels (set-up excluded)",
            "reference": None, "fast": band_it, "whole": whole_it,
            "note": f"fast on the band (the default, `band_union_only=True`) against fast over the whole volume "
                    f"(`band_union_only=False`, the whole-volume solver part 1's baseline runs): {whole_it:.3f} s an iteration, "
                    f"{whole_it / band_it:.0f}x; one call with 1 iteration including set-up (band, Killing rows, "
                    f"the (X, Y, Z, 3) result): band {band_one:.3f} s, whole volume {whole_one:.3f} s"}


def sequence(work: Path, frames: int) -> Path:
    """The generated arm-bend sequence of part 1 (made once under `work`)."""
    from fast.data.sequences import generate_sequence

    data = work / f"arm-bend-s0-f{frames}"
    if not (data / "sequence.json").is_file():
        generate_sequence(data, "arm", "bend", frames=frames, seed=0)
    return data


def baseline_checkout(ref: str, work: Path) -> Path:
    """A detached `git worktree` of `ref` under `work` (made once)."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", ref], check=True, capture_output=True,
                         text=True).stdout.strip()
    path = work / f"code-{sha[:7]}"
    if not (path / "fast" / "__init__.py").is_file():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), sha], check=True,
                       capture_output=True)
    return path


def run_frames(code: Path, data: Path, flow: str, frames: str, work: Path, checkpoint, threads, save=False) -> dict:
    """`benchmarks/_frame_run.py` in a subprocess; its JSON (plus the saved volumes' path with `save`)."""
    tag = f"{code.name}-{flow}-{frames.replace(':', '_')}"
    out = work / f"{tag}.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "_frame_run.py"), "--code", str(code), "--data", str(data),
           "--flow", flow, "--frames", frames, "--out", str(out)]
    if checkpoint is not None:
        cmd += ["--checkpoint", str(checkpoint)]
    if threads is not None:
        cmd += ["--threads", str(threads)]
    if save:
        cmd += ["--save", str(work / f"{tag}.pt")]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env={**os.environ, "PYTHONPATH": str(code)})
    result = json.loads(out.read_text())
    result["volumes"] = str(work / f"{tag}.pt") if save else None
    return result


def bench_frames(args) -> list[dict]:
    """Part 1: per frame at 256^3, this code against the baseline checkout, `--flow none` and `--flow model`."""
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    data = sequence(work, max(args.frames + 1, 4))
    base = baseline_checkout(args.baseline_ref, work)
    rows = []
    flows = ["none"] + (["model"] if args.checkpoint is not None else [])
    for flow in flows:
        ckpt = args.checkpoint if flow == "model" else None
        many = run_frames(ROOT, data, flow, f"0:{args.frames}", work, ckpt, args.threads, save=flow == "model")
        if flow == "none":                                                    # the old solver: minutes a frame
            first = run_frames(ROOT, data, flow, "0:1", work, ckpt, args.threads, save=True)
            old = run_frames(base, data, flow, "0:1", work, ckpt, args.threads, save=True)
        else:                                                                 # the same frames, the same volumes
            first = many
            old = run_frames(base, data, flow, f"0:{args.frames}", work, ckpt, args.threads, save=True)
        a, b = torch.load(first["volumes"]), torch.load(old["volumes"])
        diff = (a[0] - b[0]).abs()
        rows.append({"flow": flow, "new": many, "old": old, "compared": old["frames"],
                     "same": first["sha256"] == old["sha256"], "max_tsdf_diff": float(diff.max()),
                     "voxels_differing": int((diff > 0).sum()), "weights_equal": bool(torch.equal(a[1], b[1]))})
        for r in {id(first): first, id(old): old}.values():
            Path(r["volumes"]).unlink()
    return rows


def bench_icp(repeats, o3d):
    root = DATA / "7scenes"
    K = fast.read_intrinsics(root / "camera-intrinsics.txt")
    clouds = [reference.depth_to_points(fast.read_depth(root / f"frame-00000{i}.depth.png"), K, np.eye(4)) for i in (0, 2)]
    rng = np.random.default_rng(0)
    dst, src = (c[rng.choice(len(c), 20000, replace=False)] for c in clouds)
    normals = fast.estimate_normals(torch.from_numpy(dst), k=16).numpy()
    s32, d32, n32 = (torch.from_numpy(x).float() for x in (src, dst, normals))
    kw = dict(iterations=30, max_distance=0.05, tolerance=0.0)
    fns = {"fast": lambda: fast.point_to_plane_icp(s32, d32, n32, **kw)}
    if o3d is not None:
        reg = o3d.pipelines.registration
        pcd_src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
        pcd_dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
        pcd_dst.normals = o3d.utility.Vector3dVector(normals)

        def run(crit):
            return reg.registration_icp(pcd_src, pcd_dst, 0.05, np.eye(4), reg.TransformationEstimationPointToPlane(),
                                        reg.ICPConvergenceCriteria(*crit))
        fns["open3d"] = lambda: run((0.0, 0.0, 30))
        fns["open3d default"] = lambda: run((1e-6, 1e-6, 30))
        # how many iterations the default stopping ran: the k whose fixed-count result it equals
        stopped = run((1e-6, 1e-6, 30)).transformation
        k = next((k for k in range(1, 31) if np.array_equal(run((0.0, 0.0, k)).transformation, stopped)), None)
        if k is not None:
            fns["fast k"] = lambda: fast.point_to_plane_icp(s32, d32, n32, **{**kw, "iterations": k})
    t = timed_rounds(fns, repeats)
    rows = [{"task": "point-to-plane ICP, 20k points, 30 iterations",
             "reference": timed(lambda: reference.point_to_plane_icp(src, dst, normals, **kw), max(1, repeats // 2)),
             "fast": t["fast"][0],
             "note": "fast on CPU searches with SciPy's cKDTree (search='auto'), re-querying only the points whose "
                     f"match the triangle inequality cannot prove unchanged (CPU seconds per call {t['fast'][1]:.3f})"}]
    grid = timed(lambda: fast.point_to_plane_icp(s32, d32, n32, **kw, search="grid"), 1)
    rows[0]["note"] += f"; the torch grid search (search='grid', for accelerators) takes {grid:.3f} s here"
    if o3d is not None:
        rows[0]["open3d"] = t["open3d"][0]
        rows[0]["note"] += (f"; Open3D (`registration_icp`, point-to-plane, KD-tree built once per call, float64, "
                            f"thresholds 0 so exactly 30 iterations; CPU seconds per call {t['open3d'][1]:.3f}); "
                            f"with its default stopping (1e-6, 1e-6, 30) it takes {t['open3d default'][0]:.3f} s")
        if k is not None:
            rows.append({"task": f"point-to-plane ICP, 20k points, {k} iterations (where Open3D's default "
                                 "stopping ends)",
                         "reference": timed(lambda: reference.point_to_plane_icp(src, dst, normals,
                                                                                 **{**kw, "iterations": k}), 1),
                         "fast": t["fast k"][0], "open3d": t["open3d default"][0]})
        else:
            rows[0]["note"] += " (it stops early, so that figure is not 30 iterations)"
    return rows


def frame_lines(rows, ref: str) -> list[str]:
    """Part 1 of the report."""
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    lines = ["## Part 1: the pipeline per frame, 256^3 at 3 mm, 640x480", "",
             f"| flow source | commit {ref} (s/frame) | this code, the same frames (s/frame) | ratio | this code, "
             "all its frames (s/frame) | frames/s | frames/s after the first frame | final volumes |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
    for r in rows:
        n = len(r["old"]["walls"])
        old, walls = mean(r["old"]["walls"]), r["new"]["walls"]
        same_frames = mean(walls[:n])
        label = ("`--flow none`: KillingFusion to its cap (100 iterations)" if r["flow"] == "none" else
                 "`--flow model`: FlowNet3D, then 30 Eq. 6-8 iterations")
        frames = f"frames {r['compared'][1]}-{r['compared'][-1]}" if n > 1 else f"frame {r['compared'][1]}"
        same = (f"identical after {frames} (SHA-256 of TSDF, weight and pose)" if r["same"] else
                f"differ after {frames}: {r['voxels_differing']} TSDF voxels, by up to {r['max_tsdf_diff']:.3g}; "
                f"weights {'equal' if r['weights_equal'] else 'differ'}")
        later = f"{1 / mean(walls[1:]):.2f}" if len(walls) > 1 else "-"
        lines.append(f"| {label} | {old:.2f} ({n} frame{'s' if n > 1 else ''}) | {same_frames:.3f} | "
                     f"{old / same_frames:.0f}x | {mean(walls):.3f} ({len(walls)} frames) | {1 / mean(walls):.2f} | "
                     f"{later} | {same} |")
    lines += ["", "Per step (s/frame, mean over the frames run; `live_volume` includes the synthetic depth map; "
              "the first frame includes one-off costs such as the network's first call):", "",
              "| flow source | code | " + " | ".join(STEPS) + " | band voxels | iterations |",
              "| --- | --- |" + " ---: |" * (len(STEPS) + 2)]
    for r in rows:
        for name, run in ((f"commit {ref}", r["old"]), ("this code", r["new"])):
            steps = [mean([i[f"time_{s}"] for i in run["infos"]]) for s in STEPS]
            lines.append(f"| `--flow {r['flow']}` | {name} | " + " | ".join(f"{t:.3f}" for t in steps)
                         + f" | {mean([i['band_voxels'] for i in run['infos']]):.0f}"
                         + f" | {mean([i['refine_iterations'] for i in run['infos']]):.0f} |")
    lines += ["", "Per frame (s): " + "; ".join(
        f"`--flow {r['flow']}` commit {ref} " + ", ".join(f"{w:.3f}" for w in r["old"]["walls"])
        + ", this code " + ", ".join(f"{w:.3f}" for w in r["new"]["walls"]) for r in rows) + "."]
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "reconstruction_speed.md")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch (and cKDTree) threads; default torch's own choice. On a shared, loaded "
                             "machine 1 avoids the thread pool's spin-waits, which cost 10-20x there")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="FlowNet3D checkpoint (xyz variant) for the `--flow model` frames; without it part 1 "
                             "times `--flow none` only")
    parser.add_argument("--baseline-ref", default=None,
                        help="the commit this code is timed against in part 1 (needed unless --skip-frames)")
    parser.add_argument("--frames", type=int, default=4, help="live frames this code runs per flow source in part 1")
    parser.add_argument("--work", type=Path, default=Path("/tmp/recon-benchmark"),
                        help="sequence, baseline checkout and per-run files of part 1")
    parser.add_argument("--skip-frames", action="store_true", help="part 2 only")
    args = parser.parse_args(argv)
    if args.baseline_ref is None and not args.skip_frames:
        parser.error("--baseline-ref REF is needed for part 1 (or --skip-frames for part 2 alone)")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        import open3d as o3d
    except ImportError:  # Open3D is optional: a test/bench extra
        o3d = None
    load_before = os.getloadavg()
    started = time.time()
    frames = [] if args.skip_frames else bench_frames(args)
    rows = [*bench_integrate(args.repeats, o3d), bench_raycast(args.repeats, o3d), bench_refine(args.repeats),
            bench_killing(args.repeats), *bench_icp(args.repeats, o3d)]
    load_after = os.getloadavg()
    command = "python benchmarks/reconstruction_speed.py " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [
        "# Reconstruction: speed at 256^3 (this code vs commit " + args.baseline_ref + ", the reference and Open3D)", "",
        f"Command: `{command}` ({(time.time() - started) / 60:.0f} min; part 2: median of {args.repeats} runs after a "
        "warm-up, fast and Open3D interleaved, round by round).",
        f"Machine: {platform.platform()}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores; "
        f"Python {platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"NumPy {np.__version__}" + (f", Open3D {o3d.__version__}" if o3d is not None else ", Open3D absent") + ".",
        f"Load average (1, 5, 15 min) before: {', '.join(f'{x:.1f}' for x in load_before)}; after: "
        f"{', '.join(f'{x:.1f}' for x in load_after)} (other jobs share these cores: read the ratios, "
        "which were measured side by side, rather than the absolute times).",
        "fast runs in float32, the reference in float64.", ""]
    if frames:
        lines += frame_lines(frames, args.baseline_ref) + [""]
    lines += ["## Part 2: the core steps", "",
              "| task | reference (s) | fast (s) | Open3D (s) | reference / fast | Open3D / fast |",
              "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        o = r.get("open3d")
        o_time = "" if o is None else f"{o:.4f}"
        o_ratio = "n/a" if o is None else f"{o / r['fast']:.2f}x"
        ref = r.get("reference")
        ref_time = "" if ref is None else f"{ref:.4f}"
        ref_ratio = "n/a" if ref is None else f"{ref / r['fast']:.1f}x"
        lines.append(f"| {r['task']} | {ref_time} | {r['fast']:.4f} | {o_time} | {ref_ratio} | {o_ratio} |")
    notes = [f"- {r['task']}: {r['note']}" for r in rows if "note" in r]
    lines += ["", "Notes:", *notes,
              "- Open3D has no counterpart of `refine_field` (the paper's Eq. 6-8) or KillingFusion; the reference "
              "is not timed for ray casting and KillingFusion at 256^3 (minutes a call).", ""]
    if frames:
        lines += ["Part 1 runs: " + "; ".join(f"`--flow {r['flow']}` on frames {r['new']['frames']} (this code, "
                                               f"{r['new']['threads']} threads, npoints {r['new']['npoints']}) and "
                                               f"{r['old']['frames']} (commit {args.baseline_ref})" for r in frames)
                  + f"; checkpoint `{args.checkpoint}`." if args.checkpoint else ".", ""]
    write_keeping_findings(args.out, lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
