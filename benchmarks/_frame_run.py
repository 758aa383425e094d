"""One timed run of the reconstruction pipeline with the `fast` package of a given checkout (a helper of
benchmarks/reconstruction_speed.py, run in a subprocess so that two versions of the code can be timed side by side):

    python benchmarks/_frame_run.py --code DIR --data SEQ --flow {none,model} --frames 0:3 --out run.json

Imports `fast` from DIR (this checkout, or e.g. a `git worktree` of an older commit: reconstruction_speed.py runs it
with ``PYTHONPATH=DIR``, and it refuses to run if `fast` came from elsewhere) and runs what
`python -m fast.reconstruct` runs per frame (same depth, configuration and flow source), timing each
`process_frame` call alone (no file input, no meshing). Writes a JSON with the per-frame wall and CPU times,
the per-step times, the per-frame figures, a SHA-256 of the final TSDF, weight and pose bytes, and
(with `--save`) the final volumes.

Two layouts of `fast` are read: this one (`fast.load_model`, `fast.data.frames`) and the one of the
whole-volume code that reconstruction_speed.py times against by default (`--baseline-ref`), which had neither and
loaded models and frames through `fast.reconstruct.load_model` and `fast.frames`. That second branch is
what lets the baseline run at all; it goes once reconstruction_speed.py no longer times code that old.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--code", type=Path, required=True, help="checkout whose fast/ is timed")
    p.add_argument("--data", type=Path, required=True, help="depth-frame folder")
    p.add_argument("--flow", choices=("none", "model"), required=True)
    p.add_argument("--checkpoint", type=Path, help="FlowNet3D checkpoint for --flow model")
    p.add_argument("--frames", default="0:2", help="frame ids a:b (inclusive), the first is the canonical frame")
    p.add_argument("--volume", type=int, default=256)
    p.add_argument("--voxel", type=float, default=0.003)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--save", type=Path, default=None, help="also save the final (tsdf, weight) here (torch.save)")
    p.add_argument("--cpu-steps", action="store_true",
                   help="per-step times in CPU seconds of the process (the pipeline's clock read from "
                        "time.process_time): the work of each step on a machine shared with other jobs")
    a = p.parse_args(argv)
    import importlib.util

    import torch

    import fast
    if importlib.util.find_spec("fast.data.frames") is not None:     # this layout
        from fast.data.frames import open_frames

        def load_model(path):
            model = fast.load_model(str(path), device="cpu", dtype=torch.float32)
            return model, model.trained_npoints
    else:                                                               # the baseline's layout (docstring)
        from fast.frames import open_frames
        from fast.reconstruct import load_model as old_load

        def load_model(path):
            return old_load(path, torch.device("cpu"), torch.float32)
    from fast.pipeline import PipelineConfig, Reconstruction, downsample, flownet_flow

    if not Path(fast.__file__).resolve().is_relative_to(a.code.resolve()):
        raise SystemExit(f"imported {fast.__file__}, not the code under {a.code}")
    if a.threads is not None:
        torch.set_num_threads(a.threads)
    if a.cpu_steps:
        import types

        import fast.pipeline
        fast.pipeline.time = types.SimpleNamespace(perf_counter=time.process_time)
    frames = open_frames(a.data, a.frames)
    model, npoints = load_model(a.checkpoint) if a.flow == "model" else (None, None)
    cfg = PipelineConfig(volume=a.volume, voxel_size=a.voxel, npoints=npoints or PipelineConfig.npoints)
    K_full = torch.from_numpy(frames.K)

    def depth_of(i):
        return downsample(torch.from_numpy(frames.masked_depth(i)), K_full, 1)

    d0, K = depth_of(frames.ids[0])
    rec = Reconstruction(K.numpy(), d0.shape[0], d0.shape[1], cfg, dtype=torch.float32, device="cpu")
    rec.first_frame(d0)
    walls, cpus, infos = [], [], []
    for n, i in enumerate(frames.ids[1:], start=1):
        depth = depth_of(i)[0].to(torch.float32)
        flow_fn = None if a.flow == "none" else flownet_flow(model, cfg, frame=n)
        t, c = time.perf_counter(), time.process_time()
        info = rec.process_frame(depth, flow_fn)
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)   # every thread of the process: the work, whatever the load
        infos.append({k: (float(v) if isinstance(v, float) else v) for k, v in info.items()})
        print(f"frame {i}: {walls[-1]:.2f} s", flush=True)
    digest = hashlib.sha256()
    for t in (rec.tsdf, rec.weight, rec.pose):
        digest.update(t.contiguous().numpy().tobytes())
    if a.save is not None:
        torch.save((rec.tsdf, rec.weight), a.save)
    a.out.write_text(json.dumps({"code": str(a.code), "fast": fast.__file__, "flow": a.flow, "frames": frames.ids,
                                 "threads": torch.get_num_threads(), "npoints": cfg.npoints, "walls": walls, "cpus": cpus,
                                 "infos": infos, "sha256": digest.hexdigest()}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
