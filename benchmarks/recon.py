"""Speed of the reconstruction core: fast (torch) against reference (NumPy) and Open3D, in one run.

    python benchmarks/recon.py [--repeats 3] [--out benchmarks/results/recon.md]

Tasks (issue 4): integrating one 640x480 depth frame into a 256^3 TSDF (the paper's Snoopy setting,
3 mm voxels, truncation 4 voxels; out of place as `fast.integrate_tsdf` returns by default, and in place
as Open3D works); one `refine_field` iteration on 256^3, restricted to the band;
point-to-plane ICP on 20k points (7-Scenes frame 2 -> 0, 30 iterations). Each time is the median of
`--repeats` runs after one warm-up, fast and Open3D timed in interleaved rounds (so that they share the
machine's spells of load); all on the CPU, torch at its default thread count unless `--threads` says
otherwise.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import fast  # noqa: E402
import reference  # noqa: E402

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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "recon.md")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch (and cKDTree) threads; default torch's own choice. On a shared, loaded "
                             "machine 1 avoids the thread pool's spin-waits, which cost 10-20x there")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        import open3d as o3d
    except ImportError:  # Open3D is optional: a test/bench extra
        o3d = None
    load_before = os.getloadavg()
    rows = [*bench_integrate(args.repeats, o3d), bench_refine(args.repeats), *bench_icp(args.repeats, o3d)]
    load_after = os.getloadavg()
    lines = [
        "# Reconstruction core: speed (fast vs reference vs Open3D)", "",
        f"Command: `python benchmarks/recon.py --repeats {args.repeats}"
        + (f" --threads {args.threads}" if args.threads is not None else "")
        + f"` (median of {args.repeats} runs after a warm-up; fast and Open3D interleaved, round by round).",
        f"Machine: {platform.platform()}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores; "
        f"Python {platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"NumPy {np.__version__}" + (f", Open3D {o3d.__version__}" if o3d is not None else ", Open3D absent") + ".",
        f"Load average (1, 5, 15 min) before: {', '.join(f'{x:.1f}' for x in load_before)}; after: "
        f"{', '.join(f'{x:.1f}' for x in load_after)} (other jobs share these cores: read the ratios, "
        "which were measured side by side, rather than the absolute times).",
        "fast runs in float32, the reference in float64.", "",
        "| task | reference (s) | fast (s) | Open3D (s) | reference / fast | Open3D / fast |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        o = r.get("open3d")
        o_time = "" if o is None else f"{o:.4f}"
        o_ratio = "n/a" if o is None else f"{o / r['fast']:.2f}x"
        lines.append(f"| {r['task']} | {r['reference']:.4f} | {r['fast']:.4f} | {o_time} | "
                     f"{r['reference'] / r['fast']:.1f}x | {o_ratio} |")
    notes = [f"- {r['task']}: {r['note']}" for r in rows if "note" in r]
    lines += ["", "Notes:", *notes,
              "- Open3D has no counterpart of `refine_field` (the paper's Eq. 6-8).", ""]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
