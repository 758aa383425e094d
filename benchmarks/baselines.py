"""Speed of the KillingFusion / SobolevFusion baselines: fast (torch, float32) against reference (NumPy, float64).

    python benchmarks/baselines.py [--sizes 64 128] [--repeats 3] [--threads 1] [--out benchmarks/results/baselines.md]

The scene: two truncated sphere SDFs normalised to [-1, 1] (truncation 4 voxels, radius n / 4), the live
one shifted by (1.3, -0.7, 0.4) voxels, on an n^3 grid. Seconds per iteration are set-up free: each
solver runs with `iterations=1` and with `iterations=1 + k` (`min_update=0`, so every iteration runs),
in interleaved rounds (fast and reference share the machine's spells of load), and the difference of
the medians is divided by k (k = 10 for fast, 1 for the reference, whose iterations take seconds).
A call with 1 iteration (set-up included: validation, scaling, the gradient volume, the kernel) is
reported beside it. The last
column checks that both computed the same field: max |u_fast - u_reference| after 1 + k_reference
iterations, in voxels, with fast in float64 and in float32.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
import fast  # noqa: E402
import reference  # noqa: E402

SOLVERS = ("killing_fusion", "sobolev_fusion")


def sphere_pair(n: int) -> tuple[np.ndarray, np.ndarray]:
    grid = np.stack(np.meshgrid(*(np.arange(n, dtype=float),) * 3, indexing="ij"), -1)
    centre = np.full(3, n / 2)

    def tsdf(c):
        return np.clip((np.linalg.norm(grid - c, axis=-1) - n / 4) / 4.0, -1.0, 1.0)

    return tsdf(centre + (1.3, -0.7, 0.4)), tsdf(centre)          # live, canonical


def timed_rounds(fns: dict, repeats: int) -> dict:
    """Median wall time of each function over `repeats` interleaved rounds, after one warm-up each."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return {name: statistics.median(ts) for name, ts in times.items()}


def bench(n: int, solver: str, repeats: int, k_fast: int, k_ref: int) -> dict:
    live, canon = sphere_pair(n)
    live32, canon32 = torch.from_numpy(live).float(), torch.from_numpy(canon).float()
    f, r = getattr(fast, solver), getattr(reference, solver)
    fns = {"fast 1": lambda: f(live32, canon32, iterations=1, min_update=0.0),
           "fast 1+k": lambda: f(live32, canon32, iterations=1 + k_fast, min_update=0.0),
           "ref 1": lambda: r(live, canon, iterations=1, min_update=0.0),
           "ref 1+k": lambda: r(live, canon, iterations=1 + k_ref, min_update=0.0)}
    t = timed_rounds(fns, repeats)
    per_fast = max(t["fast 1+k"] - t["fast 1"], 0.0) / k_fast
    per_ref = max(t["ref 1+k"] - t["ref 1"], 0.0) / k_ref
    u_ref = r(live, canon, iterations=1 + k_ref, min_update=0.0)
    diff = {}
    for dtype in (torch.float64, torch.float32):
        a, b = torch.from_numpy(live).to(dtype), torch.from_numpy(canon).to(dtype)
        diff[dtype] = float(np.abs(f(a, b, iterations=1 + k_ref, min_update=0.0).double().numpy() - u_ref).max())
    return {"n": n, "solver": solver, "fast": per_fast, "ref": per_ref,
            "fast_one": t["fast 1"], "ref_one": t["ref 1"],
            "diff64": diff[torch.float64], "diff32": diff[torch.float32], "u_max": float(np.abs(u_ref).max())}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1: see the notes)")
    parser.add_argument("--k-fast", type=int, default=10, help="extra iterations timed for fast")
    parser.add_argument("--k-ref", type=int, default=1, help="extra iterations timed for the reference")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "baselines.md")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    load_before = os.getloadavg()
    rows = []
    for n in args.sizes:
        for solver in SOLVERS:
            row = bench(n, solver, args.repeats, args.k_fast, args.k_ref)
            rows.append(row)
            print(f"{solver} {n}^3: reference {row['ref']:.3f} s/iteration, fast {row['fast']:.4f} s/iteration "
                  f"({row['ref'] / row['fast']:.1f}x); a 1-iteration call {row['ref_one']:.3f} / {row['fast_one']:.3f} s; "
                  f"max |u_fast - u_ref| {row['diff64']:.2g} (float64), {row['diff32']:.2g} (float32) voxel", flush=True)
    load_after = os.getloadavg()
    cmd = "python benchmarks/baselines.py" + (" --sizes " + " ".join(map(str, args.sizes))) + \
        f" --repeats {args.repeats} --threads {args.threads}"
    lines = [
        "# KillingFusion / SobolevFusion: seconds per iteration (fast vs reference)", "",
        f"Command: `{cmd}` (medians of {args.repeats} interleaved rounds after a warm-up; per iteration = "
        f"(t(1 + k iterations) - t(1 iteration)) / k, k = {args.k_fast} for fast, {args.k_ref} for the reference).",
        f"Machine: {platform.platform()}, {platform.machine()}, {os.cpu_count()} CPU cores; Python "
        f"{platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} threads), NumPy {np.__version__}.",
        f"Load average (1, 5, 15 min) before: {', '.join(f'{x:.1f}' for x in load_before)}; after: "
        f"{', '.join(f'{x:.1f}' for x in load_after)} (other jobs share these cores: read the ratios, which were "
        "measured side by side, rather than the absolute times).",
        "Scene: two sphere TSDFs (radius n/4, truncation 4 voxels, normalised to [-1, 1]), the live one shifted by "
        "(1.3, -0.7, 0.4) voxels; default parameters; `min_update=0` so that every iteration runs. fast runs in "
        "float32, the reference in float64.", "",
        "| solver | volume | reference (s / iteration) | fast (s / iteration) | reference / fast "
        "| a 1-iteration call, set-up included: reference, fast (s) "
        "| max abs(u_fast - u_ref), fast in float64 / float32 (voxels; max abs(u) in brackets) |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in rows:
        lines.append(f"| {row['solver']} | {row['n']}^3 | {row['ref']:.3f} | {row['fast']:.4f} | "
                     f"{row['ref'] / row['fast']:.1f}x | {row['ref_one']:.3f}, {row['fast_one']:.3f} | "
                     f"{row['diff64']:.1e} / {row['diff32']:.1e} ({row['u_max']:.2f}) |")
    lines += [
        "", "Notes:",
        "- fast per iteration: the data and level-set gradients from one int32 gather of the 8 cell corners of the "
        "4-channel volume [psi, grad psi] (value and exact derivatives by lerps, in cache-sized chunks), the Killing "
        "gradient by in-place slicing stencils, and (SobolevFusion) the 7^3 smoothing as FFTs of the nearest-padded "
        "field (fast/baselines.py).",
        "- The last column runs fast on the same inputs in float64 (the algorithm: agreement to rounding) and in "
        "float32 (as timed). The float32 gap is not the solvers' arithmetic: the derivative of a trilinear "
        "interpolant jumps across cell faces, and where a component of u is below float32's resolution of x + u "
        "(the Sobolev smoothing and the Killing term's Laplacian spread updates of ~1e-6 voxel next to the "
        "truncation band; e.g. u_z = -8e-7 at z = 19 after one SobolevFusion iteration at 24^3), float32 rounds "
        "the point onto the face and takes the other cell's one-sided derivative (psi "
        "truncated on one side: a different gradient there); the implementation before this one, measured "
        "at 16^3, 24^3 and 64^3, gives the same float32 field to 1e-8.",
        "- `--threads 1` is the default: on this shared, oversubscribed 2-core machine torch's second thread waits "
        "for a core at every parallel op and an iteration becomes several times slower and erratic; the reference "
        "(NumPy) runs on one core as well.",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
