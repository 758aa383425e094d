"""The GPU run in one command: CUDA tests, conformance on the device, throughput, a short training.

    python benchmarks/device.py                       # on a machine with a GPU: at most 8 minutes
    python benchmarks/device.py --device cpu --tiny   # the same stages at a tiny size (the test runs this)

Four stages, each in its own process with its own time limit (a stage that fails, crashes or runs
out of time is reported as such and the others still run; the limits add up to under 8 minutes):

1. ``tests``: the project's CUDA tests, ``python -m pytest -q -k cuda`` over `CUDA_TEST_FILES` (the
   tests that need a GPU carry ``cuda`` in their names or test ids and skip without one);
2. ``conformance``: ``CONFORMANCE_DEVICE=<device> python -m pytest -q conformance/`` (the fast path's
   adapter computes on that device, `conformance/adapters/fast_numpy.py`), 4 live examples a
   function as in CI (``CONFORMANCE_EXAMPLES=4``);
3. ``throughput``: training steps of the paper's network (FlowNet3D's defaults, 2048 points a
   frame, batch 16, loss l2+pp+cos, Adam) in float32, then under ``torch.autocast`` in bfloat16 and
   float16: a mixed-precision step is timed only if its flow stays within `MIXED_TOLERANCE` of
   float32's on the same batch and weights (largest difference over the largest float32 value);
4. ``train``: ``python -m fast.train`` with the paper's network at 2048 points for `TRAIN_STEPS`
   steps (96 built-in synthetic pairs, 6 steps an epoch, 16 held-out pairs evaluated after each),
   timed, data generation included.

It writes ``benchmarks/results/device.md`` (``--out``): the machine, then per stage the command, its
limit, its wall time, its status and its results.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CUDA_TEST_FILES = ("tests/test_fast_ops_smoke.py", "tests/test_model.py", "tests/test_mixed_precision.py")
MIXED_TOLERANCE = 0.02      # mixed precision: largest |flow - flow_fp32| / largest |flow_fp32|
TRAIN_STEPS = 300           # the paper-size training stage: optimiser steps (batch 16)
#: stage name -> seconds it may run
LIMITS = {"tests": 45, "conformance": 170, "throughput": 90, "train": 150}
#: the tiny run (a test of this script): 10-30 s of CPU time a stage, but the limits are wall time
#: and a shared CI machine may give it a small share of a core
TINY_LIMITS = {"tests": 900, "conformance": 900, "throughput": 900, "train": 900}
STAGES = tuple(LIMITS)


def stage_commands(device: str, tiny: bool, work: Path) -> dict:
    """Stage name -> (argv, extra environment) of its process."""
    py = sys.executable
    me = [py, str(Path(__file__).resolve())]
    tests = [py, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", "cuda", *CUDA_TEST_FILES]
    conformance = [py, "-m", "pytest", "-q", "-p", "no:cacheprovider", "conformance/"]
    if tiny:
        tests = [py, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", "cuda", CUDA_TEST_FILES[0]]
        conformance += ["-k", "l2_loss"]
    if tiny:
        train = ["--preset", "quick", "--synthetic-train", "8", "--synthetic-test", "2", "--epochs", "1",
                 "--batch-size", "4", "--val-samples", "2"]
    else:
        train = ["--preset", "flownet3d", "--synthetic-train", "96", "--synthetic-test", "16",
                 "--epochs", str(TRAIN_STEPS // 6), "--batch-size", "16", "--npoints", "2048", "--val-samples", "16",
                 "--lr-decay-epochs", "20", "--workers", "4"]
    train = [py, "-m", "fast.train", *train, "--device", device, "--no-progress",
             "--runs-dir", str(work / "runs"), "--name", "device", "--threads", "0"]
    return {
        "tests": (tests, {}),
        "conformance": (conformance, {"CONFORMANCE_DEVICE": device, "CONFORMANCE_EXAMPLES": "4"}),
        "throughput": (me + ["--stage", "throughput", "--device", device, "--json", str(work / "throughput.json")]
                       + (["--tiny"] if tiny else []), {}),
        "train": (train, {}),
    }


def run_stage(name: str, argv: list, env: dict, limit: float, cwd: Path) -> dict:
    """Run one stage's process for at most ``limit`` seconds: status, wall time, output's tail."""
    t = time.perf_counter()
    full_env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
                **env}
    text = lambda x: x.decode(errors="replace") if isinstance(x, bytes) else (x or "")  # noqa: E731
    try:
        proc = subprocess.run(argv, cwd=cwd, env=full_env, capture_output=True, text=True, timeout=limit)
        status = "ok" if proc.returncode == 0 else f"failed (exit status {proc.returncode})"
        out, err = proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as exc:
        status = f"timed out after {limit:.0f} s"
        out, err = text(exc.stdout), text(exc.stderr)
    except OSError as exc:
        status, out, err = f"failed to start ({exc})", "", ""
    tail = out.strip().splitlines()[-12:]
    if status != "ok":                                              # the error message is on stderr
        tail += [line for line in err.strip().splitlines() if line.strip()][-10:]
    return {"name": name, "status": status, "wall_s": time.perf_counter() - t, "limit_s": limit,
            "command": " ".join(f"{k}={v}" for k, v in env.items()) + (" " if env else "") + _shown(argv),
            "tail": tail}


def _shown(argv: list) -> str:
    """A stage's command as a reader would type it, from the repository root."""
    words = ["python" if a == sys.executable else os.path.relpath(a, ROOT) if a.startswith(str(ROOT)) else a
             for a in argv]
    return " ".join(words)


# --------------------------------------------------------------------------------------------------
# the throughput stage (run in its own process: `--stage throughput`)
# --------------------------------------------------------------------------------------------------
def random_batch(batch_size: int, npoints: int, device) -> dict:
    """A batch of random pairs (the tiny run's: no data set to generate): frame 1 uniform in a 4 m
    cube, frame 2 frame 1 moved by a flow of about 0.1 m, colours uniform, normals random unit vectors."""
    import torch

    g = torch.Generator().manual_seed(0)
    pc1 = torch.rand(batch_size, npoints, 3, generator=g) * 4 - 2
    flow = torch.randn(batch_size, npoints, 3, generator=g) * 0.1
    normals = torch.nn.functional.normalize(torch.randn(batch_size, npoints, 3, generator=g), dim=-1)
    feat = torch.rand(batch_size, npoints, 3, generator=g)
    batch = {"pc1": pc1, "pc2": pc1 + flow, "feat1": feat, "feat2": feat, "flow": flow, "normals2": normals,
             "mask": torch.ones(batch_size, npoints, dtype=torch.bool)}
    batch = {k: v.to(device) for k, v in batch.items()}
    batch["inputs"] = (batch["pc1"], batch["pc2"], batch["feat1"], batch["feat2"])
    return batch


def throughput(device: str, tiny: bool) -> dict:
    import torch

    from benchmarks.train import load_batch, make_loss
    from fast.flownet3d import FlowNet3D, FlowNet3DConfig

    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device {device}: CUDA is not available")
    cfg = FlowNet3DConfig.small() if tiny else FlowNet3DConfig()
    npoints, batch_size, steps = (256, 2, 2) if tiny else (2048, 16, 10)
    batch = random_batch(batch_size, npoints, dev) if tiny else load_batch(batch_size, npoints, dev, "rgb")[0]
    loss_fn = make_loss()
    torch.manual_seed(0)
    base = FlowNet3D(cfg).to(dev).train()
    initial = {k: v.clone() for k, v in base.state_dict().items() if isinstance(v, torch.Tensor)}

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    def timed(dtype) -> tuple[float, float]:
        """(median step s, peak memory GiB or nan) of ``steps`` steps after 2 warm-up steps."""
        base.load_state_dict({**base.state_dict(), **initial})
        opt = torch.optim.Adam(base.parameters(), lr=1e-3)
        scaler = torch.amp.GradScaler(dev.type, enabled=dtype == torch.float16)
        times = []
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        for i in range(steps + 2):
            sync()
            t = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            with torch.autocast(dev.type, dtype=dtype, enabled=dtype is not None):
                loss = loss_fn(batch, base(*batch["inputs"]).float())
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
            sync()
            if i >= 2:
                times.append(time.perf_counter() - t)
        peak = torch.cuda.max_memory_allocated() / 2**30 if dev.type == "cuda" else float("nan")
        return sorted(times)[len(times) // 2], peak

    def flow(dtype):
        base.load_state_dict({**base.state_dict(), **initial})
        with torch.no_grad(), torch.autocast(dev.type, dtype=dtype, enabled=dtype is not None):
            return base(*batch["inputs"]).float()

    result = {"config": "FlowNet3DConfig.small(), 256 points, batch 2" if tiny else
              "FlowNet3DConfig() (the paper's), 2048 points, batch 16", "batch_size": batch_size,
              "steps": steps, "tolerance": MIXED_TOLERANCE, "rows": []}
    ref = flow(None)
    with torch.no_grad():                                  # the yardstick: float32's own distance from float64
        wide = copy.deepcopy(base).double()                # base holds the initial weights (flow() loaded them)
        f64 = wide(*(x.double() for x in batch["inputs"]))
        result["float32_vs_float64"] = float((ref.double() - f64).abs().max() / f64.abs().max())
        del wide, f64
    step_s, peak = timed(None)
    result["rows"].append({"precision": "float32", "step_s": step_s, "samples_s": batch_size / step_s,
                           "peak_gib": peak, "deviation": 0.0, "timed": True})
    for name, dtype in (("bfloat16 autocast", torch.bfloat16), ("float16 autocast", torch.float16)):
        row = {"precision": name}
        try:
            dev_rel = float((flow(dtype) - ref).abs().max() / ref.abs().max().clamp_min(1e-30))
            row["deviation"] = dev_rel
            row["timed"] = dev_rel <= MIXED_TOLERANCE
            if row["timed"]:
                row["step_s"], row["peak_gib"] = timed(dtype)
                row["samples_s"] = batch_size / row["step_s"]
        except (RuntimeError, TypeError) as exc:      # an op without that precision on this device
            row.update(timed=False, error=f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}")
        result["rows"].append(row)
    return result


# --------------------------------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------------------------------
def machine(device: str) -> str:
    import torch

    from benchmarks._results import machine as cpu_machine

    gpu = "no GPU"
    if torch.cuda.is_available():
        p = torch.cuda.get_device_properties(0)
        gpu = f"{p.name}, {p.total_memory / 2**30:.0f} GiB, CUDA {torch.version.cuda}"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{gpu}; {cpu_machine()} (load average {load:.1f} at the start); device `{device}`"


def report(device: str, tiny: bool, stages: list, started: str, total_s: float, cmd: str) -> list[str]:
    lines = [
        "# The device run: CUDA tests, conformance, throughput, a short training",
        "",
        f"Command: `{cmd}`  ",
        f"Machine: {machine(device)}  ",
        f"Started {started}; all stages {total_s:.0f} s (limits {sum(s['limit_s'] for s in stages):.0f} s)."
        + (" **Tiny run** (`--tiny`: every stage at a small size; its numbers say nothing about speed)." if tiny
           else ""),
        "",
        "| stage | status | wall time | limit |",
        "| --- | --- | --- | --- |",
        *(f"| {s['name']} | {s['status']} | {s['wall_s']:.1f} s | {s['limit_s']:.0f} s |" for s in stages),
        "",
    ]
    for s in stages:
        lines += [f"## {s['name']}", "", f"`{s['command']}`", "", f"Status: {s['status']}, {s['wall_s']:.1f} s.", ""]
        if s["name"] == "throughput" and s.get("result"):
            r = s["result"]
            lines += [f"{r['config']}; loss l2+pp+cos, Adam; median of {r['steps']} steps after 2 warm-up steps. "
                      f"A mixed-precision row is timed only if its flow (no gradient, the same weights and batch) "
                      f"stays within {r['tolerance']:g} of float32's (largest difference over the largest "
                      f"float32 value).", "",
                      "| precision | flow deviation from float32 | step | samples/s | peak GPU memory |",
                      "| --- | --- | --- | --- | --- |"]
            for row in r["rows"]:
                if row.get("timed"):
                    peak = "-" if row["peak_gib"] != row["peak_gib"] else f"{row['peak_gib']:.2f} GiB"   # nan: CPU
                    lines.append(f"| {row['precision']} | {row['deviation']:.1e} | {row['step_s']:.3f} s | "
                                 f"{row['samples_s']:.3g} | {peak} |")
                elif "error" in row:
                    lines.append(f"| {row['precision']} | not run: {row['error']} | | | |")
                else:
                    lines.append(f"| {row['precision']} | {row['deviation']:.1e} (outside the tolerance: not "
                                 f"timed) | | | |")
            if "float32_vs_float64" in r:
                lines.append(f"\nThe yardstick: float32's own flow differs from float64's by {r['float32_vs_float64']:.1e} "
                             f"(the same measure).")
            lines.append("")
        if s["tail"]:
            lines += ["Last lines of its output:", "", "```", *s["tail"], "```", ""]
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--device", default="cuda", help="torch device of every stage")
    parser.add_argument("--tiny", action="store_true", help="every stage at a small size (a CPU test of this script)")
    parser.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES), help="the stages to run")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "device.md")
    parser.add_argument("--stage", choices=("throughput",), help=argparse.SUPPRESS)   # a stage's own process
    parser.add_argument("--json", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.stage:
        result = throughput(args.device, args.tiny)
        args.json.write_text(json.dumps(result))
        print("; ".join(f"{r['precision']}: deviation {r.get('deviation', float('nan')):.1e}"
                        + (f", {r['samples_s']:.2f} samples/s" if r.get("timed") else ", not timed")
                        for r in result["rows"]))
        return 0

    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    t0 = time.perf_counter()
    limits = TINY_LIMITS if args.tiny else LIMITS
    stages = []
    with tempfile.TemporaryDirectory(prefix="device_run_") as tmp:
        work = Path(tmp)
        commands = stage_commands(args.device, args.tiny, work)
        for name in args.stages:
            argv_, env = commands[name]
            print(f"[device] {name}: {_shown(argv_)} (limit {limits[name]} s)", flush=True)
            s = run_stage(name, argv_, env, limits[name], ROOT)
            if name == "throughput" and (work / "throughput.json").exists():
                s["result"] = json.loads((work / "throughput.json").read_text())
            print(f"[device] {name}: {s['status']}, {s['wall_s']:.1f} s", flush=True)
            stages.append(s)
    cmd = "python benchmarks/device.py" + (" " + " ".join(argv if argv is not None else sys.argv[1:])).rstrip()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(report(args.device, args.tiny, stages, started, time.perf_counter() - t0, cmd)))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
