"""`fast.training.allocator.keep_freed_memory` A/B at the paper's size, one arm per fresh process.

    python benchmarks/allocator_ab.py with 4       # the setting applied at start-up, as fast.train does
    python benchmarks/allocator_ab.py without 4    # glibc's default allocator

FlowNet3D (TF model_concat_upsa, `xyz`), batch 16, 2048 points a frame, 1 thread, random clouds
(seeded), STEPS optimiser steps; one line a step: the process's CPU time, the wall time, the minor
page faults (`getrusage`) and the peak resident memory. CPU time and page faults hold up on a busy
machine where wall time does not; run the arms interleaved. The quick run's counterpart is
`python -m fast.train --preset quick --epochs 3 --threads 1 --workers 0` under `/usr/bin/time -v`,
as it is and with ``keep_freed_memory`` replaced by a no-op (``python -c "import sys, fast.train, fast.training.distributed as d;
d.keep_freed_memory = lambda: False; fast.train.main(sys.argv[1:])" ...``). Results: `results/train.md`.
"""
import resource
import sys
import time

import torch

from fast.flownet3d import FlowNet3D, FlowNet3DConfig
from fast.training.allocator import keep_freed_memory


def main(arm: str, steps: int) -> None:
    if arm not in ("with", "without"):
        raise SystemExit("usage: python benchmarks/allocator_ab.py with|without STEPS")
    if arm == "with" and not keep_freed_memory():
        raise SystemExit("keep_freed_memory is unavailable here (not glibc)")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = FlowNet3D(FlowNet3DConfig(features="xyz"))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    pc1 = torch.rand(16, 2048, 3) * torch.tensor([30.0, 16.0, 35.0])
    pc2 = pc1 + 0.3 * torch.rand(16, 2048, 3)
    gt = pc2 - pc1
    for step in range(steps):
        r0, c0, w0 = resource.getrusage(resource.RUSAGE_SELF), time.process_time(), time.perf_counter()
        loss = (model(pc1, pc2) - gt).norm(dim=-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        r1, c1, w1 = resource.getrusage(resource.RUSAGE_SELF), time.process_time(), time.perf_counter()
        print(f"{arm} step {step} cpu {c1 - c0:.2f} s wall {w1 - w0:.2f} s minor-faults "
              f"{r1.ru_minflt - r0.ru_minflt} maxrss {r1.ru_maxrss / 2**20:.2f} GiB", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 4)
