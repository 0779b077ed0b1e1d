"""`hgcr bench learner`: updates/s of the batched HGCR-DDPG update against the per-module loop."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from common.algo.adder import Item
from common.algo.hgcr import HGCRDDPG, HGCRConfig
from common.algo.naive import NaiveHGCR
from common.algo.networks import cpu_setup
from common.algo.replay import PrioritizedReplay
from common.tasks import task_spec


def _filled_buffer(state_dim: int, k: int, rng: np.random.Generator, size: int = 4096) -> PrioritizedReplay:
    buf = PrioritizedReplay(state_dim, capacity=size, demo_capacity=size)
    buf.add([Item(rng.normal(size=state_dim), int(rng.integers(k)), rng.uniform(-1, 1, 6),
                  float(rng.normal(0, 50)), rng.normal(size=state_dim), bool(rng.random() < 0.5),
                  float(rng.normal(0, 50)), rng.normal(size=state_dim), True, 0.97, i < size // 4, i < size // 4)
             for i in range(size)])
    return buf


def run(updates: int = 300, task: str = "diagonal-fold", depth: int = 50, width: int = 16,
        seed: int = 0) -> dict[str, Any]:
    """Both implementations on the same batches, one CPU thread, pre-training losses (all terms on)."""
    cpu_setup()
    spec = task_spec(task)
    rng = np.random.default_rng(seed)
    scale = spec.action_scale()
    agent = HGCRDDPG(1, spec.state_dim, spec.endpoints, scale, HGCRConfig(depth=depth, width=width), seed=seed)
    buf = _filled_buffer(spec.state_dim, spec.endpoints, rng)
    for _ in range(64):
        agent.selector.add(rng.normal(size=spec.state_dim), int(rng.integers(spec.endpoints)))
    agent.fit_grasp()
    naive = NaiveHGCR(agent)
    batches = [buf.sample(agent.cfg.batch) for _ in range(updates)]
    tensors = [agent.tensors(b) for b in batches]

    def fast() -> None:
        for b in batches:
            agent.update(b, pretrain=True)

    def plain() -> None:
        for t in tensors:
            naive.update(t, pretrain=True)

    rates = {}
    for name, fn, n in (("fast", fast, len(batches)), ("naive", plain, len(tensors))):
        fn()  # warm-up pass over the same batches
        start = time.perf_counter()
        fn()
        rates[name] = n / (time.perf_counter() - start)
    return {"updates_per_s": round(rates["fast"], 1), "naive_updates_per_s": round(rates["naive"], 1),
            "speedup": round(rates["fast"] / rates["naive"], 2), "batch": agent.cfg.batch,
            "depth": depth, "width": width, "threads": torch.get_num_threads(), "task": task,
            "includes": "batch sampling and H(s') for the fast path; the naive path gets ready tensors"}
