"""Prioritized replay: new steps at top priority, draws in proportion, importance weights,
stale updates ignored, and the store and learner sides of it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import typer

from common.batch import batch_to_tensors
from common.config import ConfigError, LearnerConfig, check_distributed, load_config
from common.goal_graph import default_graph
from common.model import QNetwork
from services.cli.config_cmd import resolve_config
from services.learner.ddqn import DDQNLearner
from services.replay.priorities import EPSILON, StepPriorities
from services.replay.store import ReplayStore
from services.replay.synthetic import synthetic_episode

GRAPH = default_graph()
CPU = torch.device("cpu")


def test_new_steps_share_the_top_priority_and_draws_follow_updates():
    p = StepPriorities(capacity=3, max_steps=4, alpha=1.0)
    p.store(0, 4)
    p.store(1, 2)
    assert p.probability(0, 0) == pytest.approx(1 / 6)
    assert p.probability(1, 2) == 0.0  # past the end of a 2-step episode
    p.update(np.array([0, 1]), np.array([0, 1]), np.array([9.0 - EPSILON, 0.0]))
    # Priorities now 9 (0,0), 1 (0,1..3: three steps), 1 (1,0), EPSILON (1,1).
    total = 9 + 3 + 1 + EPSILON
    assert p.probability(0, 0) == pytest.approx(9 / total)
    rng = np.random.default_rng(0)
    slots, steps, weights = p.sample(rng, 20_000, beta=1.0)
    hits = np.mean((slots == 0) & (steps == 0))
    assert hits == pytest.approx(9 / total, abs=0.01)
    assert not np.any((slots == 1) & (steps >= 2)) and not np.any(slots == 2)
    # Weights (N P)^-1 normalised by the batch's largest: the rarest step weighs 1.
    n = 6
    expected = (n * 9 / total) ** -1.0 / (n * EPSILON / total) ** -1.0
    assert weights[(slots == 0) & (steps == 0)][0] == pytest.approx(expected, rel=1e-5)
    assert weights.max() == 1.0
    # A newly stored episode starts at the largest priority seen (9).
    p.store(2, 1)
    assert p.probability(2, 0) == pytest.approx(9 / (total + 9))


def test_updates_for_a_refilled_slot_are_dropped_and_bad_input_is_named():
    p = StepPriorities(capacity=1, max_steps=5, alpha=0.6)
    p.store(0, 5)
    p.store(0, 2)  # the slot now holds a shorter episode
    p.update(np.array([0]), np.array([4]), np.array([3.0]))
    assert p.probability(0, 4) == 0.0
    with pytest.raises(ValueError, match="at most 5 steps"):
        p.store(0, 6)
    with pytest.raises(ValueError, match="priority exponent"):
        StepPriorities(1, 1, alpha=0.0)
    with pytest.raises(ValueError, match="importance exponent"):
        p.sample(np.random.default_rng(0), 2, beta=1.5)
    with pytest.raises(ValueError, match="finite"):
        p.update(np.array([0]), np.array([0]), np.array([np.nan]))


def test_store_draws_batches_by_priority_from_the_right_steps():
    rng = np.random.default_rng(3)
    store = ReplayStore(8, GRAPH, seed=3, priorities=StepPriorities(8, 12, alpha=0.6))
    episodes = [synthetic_episode(rng, GRAPH, int(rng.integers(2, 12))) for _ in range(8)]
    for e in episodes:
        store.add(e)
    sample = store.sample_prioritized(16, beta=0.4)
    for i, (slot, step) in enumerate(zip(sample.slots, sample.steps, strict=True)):
        episode = episodes[slot]
        assert step < episode.num_steps
        assert np.array_equal(sample.batch.action[i], episode.actions[step])
        assert np.array_equal(sample.batch.next_heightmap[i], episode.heightmaps[step + 1])
    store.update_priorities(sample, np.full(16, 0.5))
    with pytest.raises(ValueError, match="without step priorities"):
        ReplayStore(4, GRAPH).sample_prioritized(4, 0.4)


def test_weighted_loss_and_td_errors_of_the_learner():
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    store = ReplayStore(10, GRAPH, seed=1)
    for _ in range(10):
        store.add(synthetic_episode(rng, GRAPH, 5))
    batch = batch_to_tensors(store.sample(8), CPU, 0.16)
    plain = DDQNLearner(
        QNetwork(GRAPH.state_size, 0.125, 0.16), LearnerConfig(gamma=1.0, precision="fp32"), CPU
    )
    weighted = DDQNLearner(
        QNetwork(GRAPH.state_size, 0.125, 0.16), LearnerConfig(gamma=1.0, precision="fp32"), CPU
    )
    weighted.online.load_state_dict(plain.online.state_dict())
    weighted.sync_target()
    with torch.no_grad():
        q = plain.online(batch.heightmap, batch.in_hand, batch.state_goal, batch.holding)
        taken = q[torch.arange(8), batch.action[:, 0], batch.action[:, 1]]
        errors = (taken - plain.targets(batch)).abs()
    out = plain.update(batch)
    assert torch.allclose(plain.last_td_errors, errors)
    w = torch.zeros(8)
    w[0] = 8.0  # all the weight on the first sample
    assert weighted.update(batch, w)["loss"] == pytest.approx(errors[0].item() ** 2, rel=1e-5)
    assert out["loss"] == pytest.approx(torch.mean(errors**2).item(), rel=1e-5)


def test_the_cluster_services_refuse_prioritized_replay_before_any_work():
    cfg = load_config("smoke", overrides=["replay.priority_exponent=0.6"])
    with pytest.raises(ConfigError, match="replay.priority_exponent.*gspl train"):
        check_distributed(cfg)
    with pytest.raises(typer.Exit):
        resolve_config("smoke", None, ["replay.priority_exponent=0.6"], distributed=True)
    assert resolve_config("smoke", None, ["replay.priority_exponent=0.6"]).replay
