"""The learner benchmarks' data: a replay store of synthetic episodes and a batch from it."""

from __future__ import annotations

import numpy as np
import torch

from common.batch import TensorBatch, batch_to_tensors
from common.episode import reference_heightmap_max_m
from common.goal_graph import GoalGraph
from services.replay.store import ReplayStore
from services.replay.synthetic import synthetic_episode

STORE_EPISODES = 200
BENCH_HEIGHTMAP_MAX_M = reference_heightmap_max_m(5)  # the paper's full task; speed ignores it


def filled_store(graph: GoalGraph, seed: int) -> ReplayStore:
    """A replay store of synthetic episodes, after seeding torch (the network comes next)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    store = ReplayStore(STORE_EPISODES, graph, seed=seed)
    for _ in range(STORE_EPISODES):
        store.add(synthetic_episode(rng, graph, int(rng.integers(1, 26))))
    return store


def sampled_batch(store: ReplayStore, batch_size: int, device: torch.device) -> TensorBatch:
    """One batch sampled from ``store``, as tensors on ``device``."""
    return batch_to_tensors(store.sample(batch_size), device, BENCH_HEIGHTMAP_MAX_M)
