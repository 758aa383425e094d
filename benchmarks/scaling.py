"""How cost grows with the work: reconstruction against the volume, evaluation against points and files,
a training step against points and batch; time and peak memory of each, exponents fitted.

    python benchmarks/scaling.py [--work /tmp/scaling] [--volumes 64 128 256 512] [--out benchmarks/results/scaling.md]

Every measurement is one child process (the command in its row), run on ONE torch thread
(``OMP_NUM_THREADS=1``), so that its CPU seconds (user + system, `os.wait4`'s rusage, or
`time.process_time` inside it) measure its work even on a machine shared with other jobs, where wall
time says more about the neighbours than about the code; wall seconds are given beside them. Peak
memory is the child's peak resident set size (`ru_maxrss` of `os.wait4`: the whole process, the
interpreter and torch included; the first table's "import only" row is that floor). Exponents are
least-squares slopes of log(CPU seconds) against log(size).

1. `fast.reconstruct` per frame against the volume: `benchmarks/_frame_run.py` runs what
   `python -m fast.reconstruct --flow model --checkpoint flownet3dpp-xyz` runs per frame
   (`process_frame`: ray cast, ICP, flow, live volume, Eq. 6-8 refinement, fusion) on a generated
   arm-bend sequence (`python -m fast.data.sequences arm`), 640x480 depth, a 0.48 m cube cut into
   n^3 voxels (voxel 0.48/n m), for each n of `--volumes`. A size whose volumes would not fit in
   half the memory available (predicted from the size below it, x8) is not run, and the file says so.
2. `python -m fast.evaluate flownet3dpp-xyz` against points per frame (`--npoints`, 2048 up to the
   whole frame) on a KITTI frame in FlowNet3D's `.npz` format and in HPLFlowNet's layout (both made
   from the data in `--kitti`, KITTI Scene Flow 2015's layout, by `fast.data.prepare_kitti`), and
   against the number of files (generated FlyingThings3D-format pairs, 2048 points).
3. One training step (forward, combined loss L2 + point-to-plane + cosine, backward, Adam) of the
   default FlowNet3D against points per frame and against the batch: `python benchmarks/scaling.py
   step --npoints N --batch B` (median of 3 steps after one warm-up).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks._results import machine, write_keeping_findings  # noqa: E402

SIDE = 0.48                    # m: the reconstruction volume's side at every resolution (the README's 80 x 6 mm)
MODEL = "flownet3dpp-xyz"      # the shipped weights every evaluation and reconstruction here uses
PY = sys.executable


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"{one:.1f}, {five:.1f}, {fifteen:.1f}"


def run_child(cmd: list[str], log: Path, cwd: Path = ROOT) -> dict:
    """Run `cmd` on one thread; its wall and CPU seconds and peak RSS (MiB). A failure stops the script
    with the command and its log's tail. The peak counts the pages the child starts with, the parent's
    until it execs: keep the parent small (this script imports torch only at its very end)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    with open(log, "w") as out:
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"failed ({proc.returncode}): {' '.join(cmd)}\n{log.read_text()[-3000:]}")
    return {"wall": wall, "cpu": usage.ru_utime + usage.ru_stime, "rss_mib": usage.ru_maxrss / 1024}


def shown(cmd: list[str]) -> str:
    """A command as a reader types it: `python` for this interpreter, paths relative to the checkout."""
    words = ["python" if w == PY else "." if w == str(ROOT) else w.replace(str(ROOT) + "/", "") for w in cmd]
    return " ".join(words)


def slope(xs, ys) -> float:
    """Least-squares slope of log(y) against log(x)."""
    lx, ly = [math.log(x) for x in xs], [math.log(y) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / sum((a - mx) ** 2 for a in lx)


def mem_available_mib() -> float:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    return math.inf


# ----------------------------------------------------------------------------------------------
# 1. reconstruction per frame against the volume

STEPS = ("raycast", "icp", "flow", "live_volume", "refine", "fuse")


def bench_reconstruct(work: Path, volumes: list[int], lines: list[str]) -> None:
    seq = work / "arm"
    if not (seq / "gt_mesh.ply").exists():
        run_child([PY, "-m", "fast.data.sequences", str(seq), "--frames", "4", "--overwrite"], work / "seq.log")
    rows, done = [], []
    for n in volumes:
        frames = "0:3" if n <= 256 else "0:2"
        out = work / f"frames-{n}.json"
        cmd = [PY, str(ROOT / "benchmarks" / "_frame_run.py"), "--code", str(ROOT), "--data", str(seq),
               "--flow", "model", "--checkpoint", MODEL, "--frames", frames, "--volume", str(n),
               "--voxel", f"{SIDE / n:.6g}", "--threads", "1", "--cpu-steps", "--out", str(out)]
        if done:
            need = done[-1][1]["rss_mib"] * (n / done[-1][0]) ** 3
            have = mem_available_mib()
            if need > 0.5 * have:
                rows.append(f"| {n}^3 | not run: its volumes would need about {need / 1024:.1f} GiB ({done[-1][0]}^3's "
                            f"peak x{(n / done[-1][0]) ** 3:.0f}), more than half the {have / 1024:.1f} GiB available "
                            f"now | | | | | | `{shown(cmd)}` |")
                break
        print(f"reconstruct {n}^3 ...", flush=True)
        res = run_child(cmd, work / f"frames-{n}.log")
        data = json.loads(out.read_text())
        live = data["cpus"][1:] if len(data["cpus"]) > 1 else data["cpus"]   # the first live frame pays one-offs
        cpu = sorted(live)[len(live) // 2]
        wall = sorted(data["walls"][1:] or data["walls"])[len(live) // 2]
        band = sum(i["band_voxels"] for i in data["infos"]) / len(data["infos"])
        step = {s: sum(i[f"time_{s}"] for i in data["infos"][1:] or data["infos"]) / len(live) for s in STEPS}
        done.append((n, {**res, "cpu_frame": cpu, "wall_frame": wall, "band": band, "step": step}))
        rows.append(f"| {n}^3 | {SIDE / n * 1000:.2f} mm | {cpu:.2f} | {wall:.2f} | {band:.0f} | {res['rss_mib']:.0f} "
                    f"| {load()} | `{shown(cmd)}` |")
    lines += ["## 1. `fast.reconstruct` per frame against the volume", "",
              f"Arm-bend sequence (`python -m fast.data.sequences arm --frames 4`), 640x480 depth, `--flow model "
              f"--checkpoint {MODEL}`, a {SIDE} m cube of n^3 voxels; per live frame after the first (which pays "
              f"one-off costs: the network's first call), median. CPU s = one thread's seconds (the work); "
              f"peak RSS of the whole child process.", "",
              "| volume | voxel | CPU s/frame | wall s/frame | band voxels (refined) | peak RSS (MiB) | load (1, 5, 15 min) "
              "after | command |", "| --- | ---: | ---: | ---: | ---: | ---: | --- | --- |", *rows, ""]
    if len(done) >= 2:
        ns = [n for n, _ in done]
        fit = lambda key: slope(ns, [d[key] for _, d in done])  # noqa: E731
        lines += [f"Exponents over {ns[0]}^3-{ns[-1]}^3 (time ~ n^k, n voxels a side; the volume grows as n^3, "
                  f"the surface as n^2): CPU per frame **k = {fit('cpu_frame'):.2f}**, band voxels k = {fit('band'):.2f}, "
                  f"peak RSS k = {fit('rss_mib'):.2f}.", "",
                  "Per step, CPU s/frame (`--cpu-steps`; `live_volume` includes the synthetic depth map) and its exponent:", "",
                  "| volume | " + " | ".join(STEPS) + " |", "| --- |" + " ---: |" * len(STEPS)]
        for n, d in done:
            lines.append(f"| {n}^3 | " + " | ".join(f"{d['step'][s]:.3f}" for s in STEPS) + " |")
        ks = [slope(ns, [max(d["step"][s], 1e-6) for _, d in done]) for s in STEPS]
        lines += ["| k | " + " | ".join(f"{k:.2f}" for k in ks) + " |", ""]


# ----------------------------------------------------------------------------------------------
# 2. evaluation against points per frame and files

KITTI_POINTS = """
import sys
from fast.data import KITTI
from fast.data.datasets import load_pair
from fast.data.hplflownet import HPLFlowNet, is_hpl_folder, load_hpl_pair
folder = sys.argv[1]
if is_hpl_folder(folder):
    ds = HPLFlowNet(folder)
    print(len(load_hpl_pair(ds.folders[0], ds.variant)[0]))
else:
    d = load_pair(KITTI(folder).files[0])
    print(min(len(d["pc1"]), len(d["pc2"])))
"""


def kitti_points(folder: Path) -> int:
    """The fewest points a frame of the one pair in `folder` holds as `fast.evaluate` loads it; read in a
    child, so that this process never holds torch (a child's ru_maxrss counts the pages it starts with)."""
    out = subprocess.run([PY, "-c", KITTI_POINTS, str(folder)], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    return int(out.stdout.split()[-1])


def bench_evaluate(work: Path, kitti_raw: Path, lines: list[str]) -> None:
    rows = []
    fits = []
    for convention, name in (("flownet3d", "FlowNet3D's KITTI `.npz`"), ("hplflownet", "HPLFlowNet's KITTI layout")):
        data = work / f"kitti-{convention}"
        if not data.exists():
            run_child([PY, "-m", "fast.data.prepare_kitti", str(kitti_raw), str(data), "--convention", convention],
                      work / f"prepare-{convention}.log")
        full = kitti_points(data)
        sizes = [n for n in (2048, 4096, 8192, 16384, 32768) if n < full] + [full]
        cpus = []
        for n in sizes:
            print(f"evaluate {convention} {n} ...", flush=True)
            cmd = [PY, "-m", "fast.evaluate", MODEL, "--data", str(data), "--npoints", str(n), "--batch-size", "1"]
            res = run_child(cmd, work / f"evaluate-{convention}-{n}.log")
            cpus.append(res["cpu"])
            rows.append(f"| {name} | {n}{' (whole frame)' if n == full else ''} | 1 | {res['cpu']:.2f} | {res['wall']:.2f} "
                        f"| {res['rss_mib']:.0f} | {load()} | `{shown(cmd)}` |")
        fits.append(f"{name}: k = {slope(sizes, cpus):.2f} over {sizes[0]}-{sizes[-1]} points "
                    f"({slope(sizes[-3:], cpus[-3:]):.2f} over the largest three)")
    synth = work / "ft3d"
    if not (synth / "test").is_dir():
        run_child([PY, "-m", "fast.data.synthetic", str(synth), "--train", "0", "--test", "64", "--npoints", "4096",
                   "--overwrite", "--no-progress"], work / "synthetic.log")
    files_cpu, counts = [], (4, 16, 64)
    for count in counts:
        sub = work / f"ft3d-{count}"
        if not sub.exists():
            sub.mkdir()
            for f in sorted((synth / "test").glob("*.npz"))[:count]:
                (sub / f.name).symlink_to(f)
        print(f"evaluate {count} files ...", flush=True)
        cmd = [PY, "-m", "fast.evaluate", MODEL, "--data", str(sub), "--npoints", "2048", "--batch-size", "4"]
        res = run_child(cmd, work / f"evaluate-files-{count}.log")
        files_cpu.append(res["cpu"])
        rows.append(f"| generated FlyingThings3D-format pairs | 2048 | {count} | {res['cpu']:.2f} | {res['wall']:.2f} "
                    f"| {res['rss_mib']:.0f} | {load()} | `{shown(cmd)}` |")
    per_file = (files_cpu[-1] - files_cpu[0]) / (counts[-1] - counts[0])
    fits.append(f"files: k = {slope(counts, files_cpu):.2f} over {counts[0]}-{counts[-1]} files (a fixed start-up "
                f"of about {files_cpu[0] - counts[0] * per_file:.1f} CPU s, then {per_file:.2f} CPU s a file)")
    lines += ["## 2. `fast.evaluate` against points per frame and files", "",
              f"The shipped `{MODEL}` on one KITTI Scene Flow 2015 frame converted by `python -m "
              "fast.data.prepare_kitti RAW OUT [--convention hplflownet]`, each whole command timed (start-up, "
              "loading, normals, both metric protocols); `--npoints` points drawn from each frame and the "
              "network run on all of them at once, as `fast.evaluate` does.", "",
              "| data | points per frame | files | CPU s | wall s | peak RSS (MiB) | load after | command |",
              "| --- | ---: | ---: | ---: | ---: | ---: | --- | --- |", *rows, "",
              "Exponents (CPU s ~ size^k; the whole command, so a constant start-up flattens the small sizes): "
              + "; ".join(fits) + ".", ""]


# ----------------------------------------------------------------------------------------------
# 3. a training step against points per frame and batch

def step_main(argv) -> int:
    """``scaling.py step --npoints N --batch B``: median seconds (wall, CPU) of a training step, as JSON."""
    p = argparse.ArgumentParser(prog="benchmarks/scaling.py step")
    p.add_argument("--npoints", type=int, required=True)
    p.add_argument("--batch", type=int, required=True)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    import torch

    import fast

    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    pc1 = torch.rand(a.batch, a.npoints, 3, generator=gen) * 20 - 10       # FlyingThings3D-sized scenes
    flow = torch.randn(a.batch, a.npoints, 3, generator=gen) * 0.3
    pc2 = pc1 + flow + torch.randn(a.batch, a.npoints, 3, generator=gen) * 0.01
    normals2 = torch.nn.functional.normalize(torch.randn(a.batch, a.npoints, 3, generator=gen), dim=-1)
    mask = torch.ones(a.batch, a.npoints, dtype=torch.bool)
    model = fast.FlowNet3D(fast.FlowNet3DConfig(features="xyz"))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)

    def step():
        opt.zero_grad()
        pred = model(pc1, pc2)
        loss = fast.combined_loss(pc1, pred, flow, pc2, normals2, mask)
        loss.backward()
        opt.step()

    step()  # warm-up
    walls, cpus = [], []
    for _ in range(a.repeats):
        t, c = time.perf_counter(), time.process_time()
        step()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    a.out.write_text(json.dumps({"wall": sorted(walls)[len(walls) // 2], "cpu": sorted(cpus)[len(cpus) // 2],
                                 "threads": torch.get_num_threads()}) + "\n")
    return 0


def bench_train(work: Path, lines: list[str]) -> None:
    rows, series = [], {"points": [], "batch": []}
    for kind, npoints, batch in [("points", n, 4) for n in (1024, 2048, 4096, 8192)] + \
                                [("batch", 2048, b) for b in (1, 2, 8)]:
        print(f"train step {npoints} x {batch} ...", flush=True)
        out = work / f"step-{npoints}-{batch}.json"
        cmd = [PY, str(ROOT / "benchmarks" / "scaling.py"), "step", "--npoints", str(npoints), "--batch", str(batch),
               "--out", str(out)]
        res = run_child(cmd, work / f"step-{npoints}-{batch}.log")
        d = json.loads(out.read_text())
        series[kind].append((npoints if kind == "points" else batch, d["cpu"]))
        if kind == "points" and npoints == 2048:
            series["batch"].append((4, d["cpu"]))
        rows.append(f"| {npoints} | {batch} | {d['cpu']:.3f} | {d['wall']:.3f} | {res['rss_mib']:.0f} | {load()} "
                    f"| `{shown(cmd)}` |")
    pts, bat = sorted(series["points"]), sorted(series["batch"])
    lines += ["## 3. A training step against points per frame and batch", "",
              "The default FlowNet3D (FlowNet3D's `model_concat_upsa`: 1024, 256, 64, 16 points kept by its set "
              "abstractions), xyz input, `fast.combined_loss`, Adam; random FlyingThings3D-sized clouds (the cost "
              "does not depend on what they show). Median of 3 steps after one warm-up.", "",
              "| points per frame | batch | CPU s/step | wall s/step | peak RSS (MiB) | load after | command |",
              "| ---: | ---: | ---: | ---: | ---: | --- | --- |", *rows, "",
              f"Exponents: against points per frame (batch 4) k = {slope(*zip(*pts)):.2f} over {pts[0][0]}-{pts[-1][0]}; "
              f"against the batch (2048 points) k = {slope(*zip(*bat)):.2f} over {bat[0][0]}-{bat[-1][0]}.", ""]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["step"]:
        return step_main(argv[1:])
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=Path("/tmp/scaling"), help="scratch folder (data, logs); reused")
    p.add_argument("--volumes", type=int, nargs="+", default=[64, 128, 256, 512])
    p.add_argument("--kitti", type=Path, default=ROOT.parent / "shared" / "data" / "kitti_sf2015",
                   help="KITTI Scene Flow 2015 training/ folder (one frame is enough)")
    p.add_argument("--parts", nargs="+", choices=("reconstruct", "evaluate", "train"),
                   default=["reconstruct", "evaluate", "train"])
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "scaling.md")
    a = p.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    start, before = time.perf_counter(), load()
    base = run_child([PY, "-c", "import fast, torch"], a.work / "import.log")
    body: list[str] = []
    if "reconstruct" in a.parts:
        bench_reconstruct(a.work, a.volumes, body)
    if "evaluate" in a.parts:
        bench_evaluate(a.work, a.kitti, body)
    if "train" in a.parts:
        bench_train(a.work, body)
    minutes = (time.perf_counter() - start) / 60
    head = ["# How cost grows with the work: reconstruction, evaluation, training", "",
            f"Command: `python benchmarks/scaling.py {' '.join(argv)}`".rstrip() + f" ({minutes:.0f} min).",
            f"Machine: {machine()}; every child on one torch thread (`OMP_NUM_THREADS=1`).",
            f"Load average (1, 5, 15 min) before: {before}; after: {load()}. The machine was shared with other jobs "
            "(a training run and other work): read the CPU seconds, which count this work alone, rather than the "
            "wall seconds, which count the wait for a core too.",
            f"Peak memory: each child's peak resident set size (`ru_maxrss` from `os.wait4`), the whole process; "
            f"`python -c \"import fast, torch\"` alone peaks at {base['rss_mib']:.0f} MiB "
            f"({base['cpu']:.1f} CPU s), the floor under every row.", ""]
    write_keeping_findings(a.out, head + body)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
