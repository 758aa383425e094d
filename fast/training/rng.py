"""Random state of a training run: seeding (`seed_everything`, `seed_worker` for DataLoader workers) and
the Python, NumPy, torch and CUDA states a checkpoint saves and a resumed run restores (`rng_state`,
`set_rng_state`, `rng_states` over the processes)."""
from __future__ import annotations

import random

import numpy as np
import torch
import torch.distributed as dist

from .distributed import Dist


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def seed_worker(worker_id: int) -> None:
    """Seed Python's and NumPy's global RNGs in a DataLoader worker from its torch seed (which the
    loader derives from its generator, itself seeded per epoch), so augmentations stay repeatable."""
    s = torch.initial_seed() % 2**32
    random.seed(s)
    np.random.seed(s)


def rng_state() -> dict:
    """Python, NumPy, torch (and CUDA) RNG states in a form `torch.load(weights_only=True)` accepts."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"python": random.getstate(), "torch": torch.get_rng_state(),
             "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(_tuples(state["python"]))
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def _tuples(x):
    return tuple(_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


def rng_states(ctx: Dist) -> list[dict]:
    """Every process's RNG states (`rng_state`), gathered, so a resumed run continues each stream."""
    if ctx.world == 1:
        return [rng_state()]
    states = [None] * ctx.world
    dist.all_gather_object(states, rng_state())
    return states
