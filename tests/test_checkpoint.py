"""Learner checkpoints: save, stop, load, and the next update is bit-identical."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch

from common.batch import batch_to_tensors
from common.config import LearnerConfig
from common.goal_graph import default_graph
from common.model import QNetwork
from services.learner.checkpoint import read_checkpoint, restore_checkpoint, save_checkpoint
from services.learner.ddqn import DDQNLearner
from services.replay.store import ReplayStore
from services.replay.synthetic import synthetic_episode

GRAPH = default_graph()
CPU = torch.device("cpu")
CONFIG = LearnerConfig(gamma=1.0, lr=1e-3, target_update_period=2, precision="fp32")


def store_of(seed: int) -> ReplayStore:
    """Identical episodes whatever the seed; the seed only sets the sampler."""
    rng = np.random.default_rng(0)
    store = ReplayStore(20, GRAPH, seed=seed)
    for _ in range(20):
        store.add(synthetic_episode(rng, GRAPH, int(rng.integers(2, 10))))
    return store


def learner_of(seed: int) -> DDQNLearner:
    torch.manual_seed(seed)
    return DDQNLearner(QNetwork(GRAPH.state_size, 0.125, 0.16), CONFIG, CPU)


def step(learner: DDQNLearner, store: ReplayStore) -> float:
    return learner.update(batch_to_tensors(store.sample(8), CPU, 0.16))["loss"]


def test_resume_gives_a_bit_identical_next_update(tmp_path: Path) -> None:
    learner, store = learner_of(0), store_of(1)
    for _ in range(3):
        step(learner, store)
    path = tmp_path / "ckpt" / "learner.pt"
    save_checkpoint(path, learner, {"env_steps": 1234, "run": "t"}, {"replay": store.rng})
    draws = (random.random(), np.random.random(), torch.rand(3))
    loss = step(learner, store)
    weights = [p.detach().clone() for p in learner.online.parameters()]
    targets = [p.detach().clone() for p in learner.target.parameters()]

    resumed, resumed_store = learner_of(99), store_of(42)
    extra = restore_checkpoint(path, read_checkpoint(path), resumed, {"replay": resumed_store.rng})
    assert extra == {"env_steps": 1234, "run": "t"}
    assert (resumed.updates, resumed.target_syncs) == (3, 1)
    assert random.random() == draws[0]
    assert np.random.random() == draws[1]
    assert torch.equal(torch.rand(3), draws[2])
    assert step(resumed, resumed_store) == loss
    online = resumed.online.parameters()
    assert all(torch.equal(a, b) for a, b in zip(weights, online, strict=True))
    target = resumed.target.parameters()
    assert all(torch.equal(a, b) for a, b in zip(targets, target, strict=True))
    assert resumed.target_syncs == learner.target_syncs == 2
    assert [p.name for p in path.parent.iterdir()] == ["learner.pt"]


def test_checkpoint_is_plain_tensors_and_values(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    save_checkpoint(path, learner_of(0))
    payload = torch.load(path, weights_only=True)
    assert set(payload) == {"format", "learner", "rng", "generators", "extra"}
    assert isinstance(payload["rng"]["torch"], torch.Tensor)
    assert isinstance(payload["rng"]["numpy"]["state"]["key"], list)


def test_bad_extra_and_bad_files_are_named(tmp_path: Path) -> None:
    learner = learner_of(0)
    with pytest.raises(TypeError, match=r"extra\.stats\.hist"):
        save_checkpoint(tmp_path / "x.pt", learner, {"stats": {"hist": np.zeros(3)}})
    mt = np.random.Generator(np.random.MT19937(0))
    with pytest.raises(TypeError, match=r"generators\.mt\.state\.key"):
        save_checkpoint(tmp_path / "x.pt", learner, generators={"mt": mt})
    assert not list(tmp_path.iterdir())
    torch.save({"format": 99}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="not a gspl checkpoint of format 1 .99."):
        read_checkpoint(tmp_path / "old.pt")


def test_a_generator_the_checkpoint_lacks_keeps_its_state(tmp_path: Path) -> None:
    """The other runner's checkpoint: what it holds is restored, the rest starts afresh."""
    learner, path = learner_of(0), tmp_path / "c.pt"
    save_checkpoint(path, learner, generators={"replay": np.random.default_rng(5)})
    replay, goals = np.random.default_rng(0), np.random.default_rng(7)
    restore_checkpoint(
        path, read_checkpoint(path), learner_of(1), {"replay": replay, "goals": goals}
    )
    assert replay.random() == np.random.default_rng(5).random()
    assert goals.random() == np.random.default_rng(7).random()
