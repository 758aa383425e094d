"""Speed of the `fast` foundation ops against the best CPU peers and the NumPy reference, in one run.

At the paper's sizes (FlowNet3D `model_concat_upsa`, batch 16):

| op | size |
| --- | --- |
| farthest_point_sample | 16 clouds, 8192 -> 1024 |
| ball_query | 1024 centres (the FPS picks), radius 0.5, nsample 16, in 8192 points |
| knn | k = 64, 2048 queries in 2048 points (the flow embedding) |
| interpolate_three_nn | 1024 known points with 256 features -> 2048 points (feature propagation) |
| estimate_normals | k = 16 on 8192 points (the point-to-plane loss's target normals) |
| each loss | forward + backward at 2048 points |

Peers, each timed on the same clouds: `scipy.spatial.cKDTree` (tree build included, `workers=-1`)
for kNN, three-NN (plus the NumPy weighting) and the ball query (`query_ball_point`, sorted, then
the first `nsample` / padding / nearest-if-empty post-processing, vectorised); `fpsample` for FPS
(only its vanilla `fps_sampling` honours `start_idx=0`: the bucket variants are timed and reported
beside it, not as the peer); Open3D `estimate_normals(KDTreeSearchParamKNN)` + orientation towards
the camera for the normals. The losses have no CPU peer. The reference (`reference.*`, NumPy
float64, per cloud) is timed on `--ref-clouds` clouds and scaled to 16, which the table says.

Clouds: FlyingThings3D-like, not uniform noise: a 960 x 540 depth map with f = 1050 (FT3D's
camera) of a slanted background at 20-35 m and 12 tilted rectangles ("flying objects") at 2-15 m,
back-projected, cut at 35 m, and 8192 pixels drawn at random. Frame 2 (the losses) moves each
object rigidly and is sampled independently of frame 1, as in FT3D.

Each time is the median of `--repeats` runs after one warm-up. The machine is shared: the load
average before and after is written beside the table.

    python benchmarks/ops.py                      # writes benchmarks/results/ops.md
    python benchmarks/ops.py --repeats 3 --out /tmp/ops.md
    python benchmarks/ops.py --only knn,normals --out /tmp/ops.md   # a subset
"""
from __future__ import annotations

import argparse
import concurrent.futures
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

import fast  # noqa: E402
import reference  # noqa: E402
from _results import write_keeping_findings  # noqa: E402 (benchmarks/_results.py, beside this script)

B = 16
FOCAL, WIDTH, HEIGHT = 1050.0, 960, 540


# --------------------------------------------------------------------------- data
def depth_map(rng: np.random.Generator) -> np.ndarray:
    """A FT3D-like depth map `(H, W)`: slanted background plus tilted rectangles, z-buffered."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    depth = rng.uniform(20, 35) + rng.uniform(-6, 6) * (u / WIDTH - 0.5) + rng.uniform(-6, 6) * (v / HEIGHT - 0.5)
    for _ in range(12):
        w, h = rng.uniform(80, 400), rng.uniform(60, 300)
        u0, v0 = rng.uniform(-w / 2, WIDTH - w / 2), rng.uniform(-h / 2, HEIGHT - h / 2)
        z = rng.uniform(2, 15) + rng.uniform(-2, 2) * (u - u0) / w + rng.uniform(-2, 2) * (v - v0) / h
        inside = (u >= u0) & (u < u0 + w) & (v >= v0) & (v < v0 + h) & (z > 0.5)
        depth = np.where(inside & (z < depth), z, depth)
    return depth


def ft3d_like(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two frames `(n, 3)` and frame 1's flow: one rigid motion per depth layer (object)."""
    depth = depth_map(rng)
    v, u = np.nonzero(depth < 35.0)
    z = depth[v, u]
    xyz = np.stack([(u - WIDTH / 2 + 0.5) * z / FOCAL, (v - HEIGHT / 2 + 0.5) * z / FOCAL, z], axis=1)
    label = np.digitize(z, np.quantile(z, np.linspace(0, 1, 9)[1:-1]))  # 8 depth layers move rigidly
    flow = np.zeros_like(xyz)
    for lab in range(8):
        a = rng.normal(scale=0.03, size=3)  # small rotation (rad), FT3D-like motion
        rot = np.array([[1, -a[2], a[1]], [a[2], 1, -a[0]], [-a[1], a[0], 1]])
        sel = label == lab
        centre = xyz[sel].mean(axis=0)
        flow[sel] = (xyz[sel] - centre) @ rot.T + centre + rng.normal(scale=0.3, size=3) - xyz[sel]
    i1 = rng.choice(len(xyz), n, replace=False)
    i2 = rng.choice(len(xyz), n, replace=False)
    return xyz[i1], xyz[i2] + flow[i2], flow[i1]


# --------------------------------------------------------------------------- timing
def median_time(fn, repeats: int, sync=None) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        if sync:
            sync()
        t0 = time.perf_counter()
        fn()
        if sync:
            sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


# --------------------------------------------------------------------------- peers
def peer_fps(clouds32: np.ndarray, npoint: int, workers: int):
    import fpsample

    def one(p):
        return fpsample.fps_sampling(p, npoint, start_idx=0)
    if workers <= 1:
        return lambda: [one(p) for p in clouds32]
    pool = concurrent.futures.ThreadPoolExecutor(workers)
    return lambda: list(pool.map(one, clouds32))


WORKERS = -1  # cKDTree workers, set from --peer-workers


def peer_ball_query(points: np.ndarray, centers: np.ndarray, radius: float, nsample: int):
    from scipy.spatial import cKDTree

    def run():
        out = np.empty((len(points), centers.shape[1], nsample), dtype=np.int64)
        slot = np.arange(nsample)
        for b, (p, c) in enumerate(zip(points, centers)):
            tree = cKDTree(p)
            found = tree.query_ball_point(c, radius, workers=WORKERS, return_sorted=True)  # |d| <= r
            lens = np.fromiter(map(len, found), dtype=np.int64, count=len(found))
            flat = np.concatenate([np.asarray(f, dtype=np.int64) for f in found])
            starts = np.cumsum(lens) - lens
            take = np.where(slot < lens[:, None], slot, 0)  # the first nsample, then the first found
            empty = lens == 0
            out[b] = flat[np.minimum(starts[:, None] + take, len(flat) - 1)] if len(flat) else 0
            if empty.any():
                out[b, empty] = tree.query(c[empty], k=1)[1][:, None]
        return out
    return run


def peer_knn(points: np.ndarray, queries: np.ndarray, k: int):
    from scipy.spatial import cKDTree
    return lambda: [cKDTree(p).query(q, k=k, workers=WORKERS) for p, q in zip(points, queries)]


def peer_three_nn(known: np.ndarray, feats: np.ndarray, unknown: np.ndarray):
    from scipy.spatial import cKDTree

    def run():
        out = []
        for x, f, u in zip(known, feats, unknown):
            d, i = cKDTree(x).query(u, k=3, workers=WORKERS)
            w = 1.0 / np.maximum(d, 1e-10) ** 2
            w /= w.sum(axis=1, keepdims=True)
            out.append(np.einsum("mk,mkc->mc", w, f[i]))
        return out
    return run


def peer_normals(points: np.ndarray, k: int):
    import open3d as o3d

    def run():
        out = []
        for p in points:
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
            pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
            pcd.orient_normals_towards_camera_location(np.zeros(3))
            out.append(np.asarray(pcd.normals))
        return out
    return run


# --------------------------------------------------------------------------- checks
def agree_idx(a: np.ndarray, b: np.ndarray) -> str:
    return f"idx = ref {100.0 * float(np.mean(np.asarray(a) == np.asarray(b))):.2f} %"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per op; the median is reported")
    ap.add_argument("--ref-clouds", type=int, default=1, help="clouds the reference is timed on (scaled to 16)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--peer-workers", type=int, default=-1,
                    help="threads of the peers (cKDTree workers, fpsample pool); -1: all cores")
    ap.add_argument("--device", default="cpu", help="device of the fast path (peers and reference: CPU)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default="", help="comma-separated subset of fps,ball_query,knn,three_nn,normals,losses "
                    "(default: all; ball_query and three_nn use the FPS picks, computed either way)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "ops.md")
    args = ap.parse_args(argv)
    only = {w.strip() for w in args.only.split(",") if w.strip()}
    unknown = only - {"fps", "ball_query", "knn", "three_nn", "normals", "losses"}
    if unknown:
        ap.error(f"--only: unknown op(s) {sorted(unknown)}")
    want = lambda op: not only or op in only  # noqa: E731
    global WORKERS
    WORKERS = args.peer_workers
    pool_size = os.cpu_count() if args.peer_workers == -1 else args.peer_workers
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else None
    rc = max(1, min(args.ref_clouds, B))
    scale = B / rc
    load_before = os.getloadavg()

    rng = np.random.default_rng(args.seed)
    frames = [ft3d_like(rng, 8192) for _ in range(B)]
    pc1_8k = np.stack([f[0] for f in frames])  # (B, 8192, 3)
    pc2_8k = np.stack([f[1] for f in frames])
    flow_8k = np.stack([f[2] for f in frames])
    pc1_2k, pc2_2k, gt_2k = pc1_8k[:, :2048], pc2_8k[:, :2048], flow_8k[:, :2048]  # random draws
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(dev)  # noqa: E731
    rows = []  # (op, fast, peer, peer_name, ref, check)

    def add(op, fast_fn, peer_fn, peer_name, ref_fn, check=""):
        tf = median_time(fast_fn, args.repeats, sync)
        tp = median_time(peer_fn, args.repeats) if peer_fn else None
        tr = median_time(ref_fn, max(1, args.repeats // 2)) * scale
        rows.append((op, tf, tp, peer_name, tr, check))
        print(f"{op:38s} fast {tf:8.4f} s   peer {tp if tp is not None else float('nan'):8.4f} s   ref {tr:8.3f} s  {check}",
              flush=True)

    # FPS 8192 -> 1024
    x8 = t(pc1_8k)
    fps_fast = fast.farthest_point_sample(x8, 1024).cpu().numpy()
    x2 = t(pc1_2k)
    if want("fps"):
        fps_ref = np.stack([reference.farthest_point_sample(p, 1024) for p in pc1_8k[:rc]])
        import fpsample
        p32 = np.ascontiguousarray(pc1_8k, dtype=np.float32)
        fps_peer = [fpsample.fps_sampling(p, 1024, start_idx=0) for p in p32]
        peers = {"fpsample.fps_sampling (1 thread)": peer_fps(p32, 1024, 1)}
        if (pool_size or 1) > 1:
            peers[f"fpsample.fps_sampling ({pool_size} threads, one cloud each)"] = peer_fps(p32, 1024, pool_size)
        peer_times = {name: median_time(fn, args.repeats) for name, fn in peers.items()}
        best = min(peer_times, key=peer_times.get)
        check = (agree_idx(fps_fast[:rc], fps_ref) + f"; fpsample = ref "
                 f"{100.0 * float(np.mean(np.stack(fps_peer)[:rc].astype(np.int64) == fps_ref)):.2f} %")
        add("farthest_point_sample 8192->1024", lambda: fast.farthest_point_sample(x8, 1024), peers[best], best,
            lambda: [reference.farthest_point_sample(p, 1024) for p in pc1_8k[:rc]], check)
        for h in (3, 5, 7):
            fn = lambda h=h: [fpsample.bucket_fps_kdline_sampling(p, 1024, h=h, start_idx=0) for p in p32]  # noqa: E731
            got = fn()
            same = sum(bool(np.array_equal(g, v)) for g, v in zip(got, fps_peer))
            rows.append((f"  (info) fpsample.bucket_fps_kdline h={h}", None, median_time(fn, args.repeats),
                         "bucket variant: not the peer (not exact FPS from index 0)", None,
                         f"equals vanilla in {same}/{B} clouds; first index {int(got[0][0])}"))

    # ball query: 1024 FPS centres, r = 0.5, nsample 16, in 8192 points
    if want('ball_query'):
        centers = np.take_along_axis(pc1_8k, fps_fast[..., None], axis=1)  # (B, 1024, 3)
        c8 = t(centers)
        bq_fast = fast.ball_query(x8, c8, 0.5, 16).cpu().numpy()
        bq_ref = np.stack([reference.ball_query(pc1_8k[b], centers[b], 0.5, 16) for b in range(rc)])
        fill = float(np.mean([len(np.unique(r)) for r in bq_fast.reshape(-1, 16)]))
        add("ball_query 1024 x 16 in 8192, r=0.5", lambda: fast.ball_query(x8, c8, 0.5, 16),
            peer_ball_query(pc1_8k, centers, 0.5, 16), "cKDTree.query_ball_point + first-16/pad",
            lambda: [reference.ball_query(pc1_8k[b], centers[b], 0.5, 16) for b in range(rc)],
            agree_idx(bq_fast[:rc], bq_ref) + f"; {fill:.1f} distinct of 16 per ball")

    # kNN k = 64, 2048 in 2048
    if want('knn'):
        _, kn_fast = fast.knn(x2, x2, 64)
        kn_ref = np.stack([reference.knn(pc1_2k[b], pc1_2k[b], 64)[1] for b in range(rc)])
        add("knn k=64, 2048 in 2048", lambda: fast.knn(x2, x2, 64), peer_knn(pc1_2k, pc1_2k, 64),
            "cKDTree.query (build + query)", lambda: [reference.knn(p, p, 64) for p in pc1_2k[:rc]],
            agree_idx(kn_fast.cpu().numpy()[:rc], kn_ref))

    # three-NN interpolation: the 1024 FPS points of the 2048 (sa1), 256 features -> 2048
    if want('three_nn'):
        fps_2k = fast.farthest_point_sample(x2, 1024).cpu().numpy()
        known = np.take_along_axis(pc1_2k, fps_2k[..., None], axis=1)  # (B, 1024, 3)
        feats = rng.standard_normal((B, known.shape[1], 256))
        kt, ft = t(known), t(feats)
        i_fast = fast.interpolate_three_nn(kt, ft, x2).cpu().numpy()
        i_ref = np.stack([reference.interpolate_three_nn(known[b], feats[b], pc1_2k[b]) for b in range(rc)])
        add(f"interpolate_three_nn {known.shape[1]}x256 -> 2048", lambda: fast.interpolate_three_nn(kt, ft, x2),
            peer_three_nn(known, feats, pc1_2k), "cKDTree.query k=3 + NumPy weights",
            lambda: [reference.interpolate_three_nn(known[b], feats[b], pc1_2k[b]) for b in range(rc)],
            f"max |fast - ref| {float(np.abs(i_fast[:rc] - i_ref).max()):.1e}")

    # normals k = 16 on 8192 points
    if want('normals'):
        n_fast = fast.estimate_normals(x8, 16).cpu().numpy()
        n_ref = np.stack([reference.estimate_normals(pc1_8k[b], 16) for b in range(rc)])
        cos = np.abs(np.sum(n_fast[:rc] * n_ref, axis=-1))
        add("estimate_normals k=16, 8192 points", lambda: fast.estimate_normals(x8, 16), peer_normals(pc1_8k, 16),
            "Open3D estimate_normals + orient", lambda: [reference.estimate_normals(p, 16) for p in pc1_8k[:rc]],
            f"|cos(fast, ref)| > 0.999 for {100.0 * float(np.mean(cos > 0.999)):.2f} %")

    # losses, forward + backward at 2048 points
    if want('losses'):
        n2 = np.stack([reference.estimate_normals(p, 16) for p in pc2_2k])
        pred_np = gt_2k + rng.normal(scale=0.1, size=gt_2k.shape)
        a1, a2, ag, an = t(pc1_2k), t(pc2_2k), t(gt_2k), t(n2)
        pred = t(pred_np).requires_grad_()

        def fwd_bwd(fn):
            def run():
                pred.grad = None
                fn().backward()
            return run

        losses = {
            "l2_loss": (lambda: fast.l2_loss(pred, ag),
                        lambda b: (reference.l2_loss(pred_np[b], gt_2k[b]), reference.l2_loss_grad(pred_np[b], gt_2k[b]))),
            "squared_l2_loss": (lambda: fast.squared_l2_loss(pred, ag),
                                lambda b: (reference.squared_l2_loss(pred_np[b], gt_2k[b]),
                                           reference.squared_l2_loss_grad(pred_np[b], gt_2k[b]))),
            "point_to_plane_loss": (lambda: fast.point_to_plane_loss(a1, pred, a2, an),
                                    lambda b: (reference.point_to_plane_loss(pc1_2k[b], pred_np[b], pc2_2k[b], n2[b]),
                                               reference.point_to_plane_loss_grad(pc1_2k[b], pred_np[b], pc2_2k[b], n2[b]))),
            "cosine_loss": (lambda: fast.cosine_loss(pred, ag),
                            lambda b: (reference.cosine_loss(pred_np[b], gt_2k[b]),
                                       reference.cosine_loss_grad(pred_np[b], gt_2k[b]))),
            "combined_loss": (lambda: fast.combined_loss(a1, pred, ag, a2, an),
                              lambda b: (reference.combined_loss(pc1_2k[b], pred_np[b], gt_2k[b], pc2_2k[b], n2[b]),
                                         reference.combined_loss_grad(pc1_2k[b], pred_np[b], gt_2k[b], pc2_2k[b], n2[b]))),
        }
        for name, (fast_fn, ref_fn) in losses.items():
            single = getattr(fast, name)
            args1 = {"point_to_plane_loss": (a1[:1], pred[:1].detach(), a2[:1], an[:1]),
                     "combined_loss": (a1[:1], pred[:1].detach(), ag[:1], a2[:1], an[:1])}.get(name, (pred[:1].detach(), ag[:1]))
            got = float(single(*args1))
            want = float(ref_fn(0)[0])
            add(f"{name} fwd+bwd, 2048 points", fwd_bwd(fast_fn), None, "-",
                lambda ref_fn=ref_fn: [ref_fn(b) for b in range(rc)],
                f"cloud 0: |fast - ref| / ref {abs(got - want) / abs(want):.1e}")

    load_after = os.getloadavg()
    write(args, rows, rc, load_before, load_after, dev)


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def write(args, rows, rc, load_before, load_after, dev) -> None:
    import scipy

    versions = [f"torch {torch.__version__}", f"numpy {np.__version__}", f"scipy {scipy.__version__}"]
    for mod in ("fpsample", "open3d"):
        try:
            versions.append(f"{mod} {__import__(mod).__version__}")
        except Exception:  # a peer missing on this machine
            pass
    fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    ratio = lambda a, b: "-" if a is None or b is None else f"{a / b:.2f}"  # noqa: E731
    lines = [
        "# Foundation ops: `fast` against the best CPU peers and the reference",
        "",
        f"Command: `{' '.join(['python', 'benchmarks/' + Path(__file__).name] + sys.argv[1:])}`",
        "",
        f"- Machine: {cpu_model()}, {os.cpu_count()} logical CPUs; torch threads {torch.get_num_threads()}; "
        f"peer threads {os.cpu_count() if args.peer_workers == -1 else args.peer_workers}; fast on `{dev}` in float32",
        f"- Versions: {', '.join(versions)}; Python {platform.python_version()}",
        f"- Load average (1, 5, 15 min) before: {', '.join(f'{v:.2f}' for v in load_before)}; "
        f"after: {', '.join(f'{v:.2f}' for v in load_after)} (the machine is shared)",
        f"- Times: median of {args.repeats} runs after a warm-up, batch {B}; reference (NumPy float64, "
        f"per cloud) timed on {rc} cloud(s) and scaled x{B / rc:g}",
        "- Data: FlyingThings3D-like clouds (back-projected synthetic depth maps, objects at 2-15 m, "
        "background 20-35 m; see the module docstring), seed " + str(args.seed),
        "",
        "| op | fast s | peer s | fast / peer | peer | reference s | fast / reference | check |",
        "| --- | ---: | ---: | ---: | --- | ---: | ---: | --- |",
    ]
    for op, tf, tp, pname, tr, check in rows:
        check = check.replace("|", "\\|")  # a literal bar would end the cell
        lines.append(f"| {op} | {fmt(tf)} | {fmt(tp)} | {ratio(tf, tp)} | {pname} | {fmt(tr)} | {ratio(tf, tr)} | {check} |")
    slower = [f"{op} (x{tf / tp:.2f})" for op, tf, tp, *_ in rows if tf is not None and tp is not None and tf > tp]
    lines += [
        "",
        "Slower than the best peer in this run: " + (", ".join(slower) if slower else "none") + ".",
        "",
        "Notes: the cKDTree ball query counts `d <= r` (the kernel's rule is `d^2 < r^2`: they differ only on the "
        "sphere); cKDTree kNN breaks distance ties in tree order, `fast`/reference towards the lower index. "
        "`check` compares with the reference on the cloud(s) it was timed on (float32 fast vs float64 "
        "reference: index agreement can fall below 100 % only at near-ties).",
        "",
    ]
    write_keeping_findings(args.out, lines)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
