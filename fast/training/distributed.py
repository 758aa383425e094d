"""The processes of a training run: this process's place (`Dist`, `init_distributed` under torchrun),
its CPU threads and set-up (`set_up_process`), and what the processes share (`mean_over_processes`,
`sync_buffers`). A single process is a world of one, where what the processes share is left as it is."""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from .._checks import as_device
from .allocator import keep_freed_memory
from .config import TrainConfig


@dataclass
class Dist:
    """This process's place in a (possibly single-process) run."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(cfg: TrainConfig) -> Dist:
    """Join the torchrun process group if there is one (`WORLD_SIZE` > 1) and pick the device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    if cfg.device == "auto":
        device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    else:
        device = as_device(cfg.device)
        if device.type == "cuda" and world > 1 and device.index is None:
            device = torch.device(f"cuda:{local_rank}")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if world > 1 and cfg.batch_size % world:
        raise ValueError(f"--batch-size {cfg.batch_size} must be divisible by the {world} processes")
    return Dist(rank, world, local_rank, local_world, device)


def set_threads(cfg: TrainConfig, ctx: Dist) -> int:
    """CPU threads per process: --threads; else $OMP_NUM_THREADS when set (torchrun sets it to 1 for
    several local processes); else the cores this process may use, shared by the local processes."""
    n = cfg.threads
    if not n and os.environ.get("OMP_NUM_THREADS", "").isdigit():
        n = int(os.environ["OMP_NUM_THREADS"])
    if not n:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        n = max(1, cores // ctx.local_world)
    torch.set_num_threads(n)
    return n


def set_up_process(cfg: TrainConfig, ctx: Dist) -> int:
    """This process's torch threads (`set_threads`, returned), glibc's allocator on CPU
    (`keep_freed_memory`) and, with --deterministic, torch's deterministic algorithms."""
    threads = set_threads(cfg, ctx)
    if ctx.device.type == "cpu":
        keep_freed_memory()
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True)
        torch.backends.cudnn.benchmark = False
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    return threads


def mean_over_processes(values: dict[str, float], ctx: Dist) -> dict[str, float]:
    if ctx.world == 1:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=ctx.device)
    dist.all_reduce(t)
    return {k: float(v) / ctx.world for k, v in zip(keys, t.tolist())}


def sync_buffers(model: torch.nn.Module, ctx: Dist) -> None:
    """Copy rank 0's BatchNorm statistics to every process. DDP broadcasts buffers at the start of each
    forward, but that forward then updates them with each process's own batch; without this the
    processes would end every epoch (and validate, and save) with slightly different statistics."""
    if ctx.world > 1:
        for b in model.buffers():
            dist.broadcast(b, 0)
