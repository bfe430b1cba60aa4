"""Episode replay: eviction, learning starts, uniform sampling, labels, rewards, tensors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.batch import batch_to_tensors
from common.episode import IN_HAND_MAX_M, Episode, dequantize
from common.goal_graph import AbstractState, default_graph
from services.methods import method_class
from services.replay.store import ReplayStore
from services.replay.synthetic import synthetic_episode

GRAPH = default_graph()


def tagged_episode(tag: int, num_steps: int, end_goal: int = 1) -> Episode:
    """Actions are (tag, t); image pixels are 10*t + tag, so a sample shows where it came from."""
    n = num_steps + 1
    pixel = (10 * np.arange(n) + tag).astype(np.uint8)
    return Episode(
        end_goal=end_goal,
        heightmaps=np.broadcast_to(pixel[:, None, None], (n, 90, 90)).copy(),
        in_hands=np.broadcast_to(pixel[:, None, None], (n, 24, 24)).copy(),
        holding=np.zeros(n, dtype=bool),
        structures=np.zeros(n, dtype=np.int16),
        flags=np.zeros(n, dtype=bool),
        left_workspace=np.zeros(n, dtype=bool),
        actions=np.stack([np.full(num_steps, tag), np.arange(num_steps)], axis=1).astype(np.int16),
        subgoals=np.ones(num_steps, dtype=np.int16),
    )


def test_eviction_drops_the_oldest_and_keeps_the_step_count() -> None:
    store = ReplayStore(3, GRAPH)
    for tag in range(5):
        store.add(tagged_episode(tag, num_steps=tag + 1))
    assert len(store) == 3
    assert [int(e.actions[0, 0]) for e in store.episodes()] == [2, 3, 4]
    assert store.num_steps == 3 + 4 + 5
    store.add(tagged_episode(5, num_steps=1))
    assert [int(e.actions[0, 0]) for e in store.episodes()] == [3, 4, 5]
    assert store.num_steps == 4 + 5 + 1


def test_learning_starts_after_enough_stored_steps() -> None:
    store = ReplayStore(10, GRAPH)
    assert not store.can_sample(0)
    store.add(tagged_episode(0, 4))
    store.add(tagged_episode(1, 4))
    assert store.can_sample(8)
    assert not store.can_sample(9)
    store.add(tagged_episode(2, 4))
    assert store.can_sample(9)


def test_sampling_is_uniform_over_episodes_then_steps() -> None:
    store = ReplayStore(10, GRAPH, seed=3)
    store.add(tagged_episode(0, num_steps=1))
    store.add(tagged_episode(1, num_steps=9))
    n = 18_000
    batch = store.sample(n)
    tags, steps = batch.action[:, 0], batch.action[:, 1]
    # Episode first: the 1-step episode gets half the samples, not a tenth.
    assert abs((tags == 0).sum() - n / 2) < 4 * np.sqrt(n / 4)
    per_step = np.bincount(steps[tags == 1], minlength=9)
    expected = (tags == 1).sum() / 9
    chi2 = ((per_step - expected) ** 2 / expected).sum()
    assert chi2 < 26.1  # chi-square, 8 degrees of freedom, p = 0.001
    assert (steps[tags == 0] == 0).all()


def test_samples_pair_each_observation_with_its_successor() -> None:
    store = ReplayStore(10, GRAPH, seed=1)
    for tag in range(3):
        store.add(tagged_episode(tag, num_steps=5))
    batch = store.sample(64)
    want = 10 * batch.action[:, 1] + batch.action[:, 0]
    assert (batch.heightmap[:, 45, 45] == want).all()
    assert (batch.in_hand[:, 3, 3] == want).all()
    assert (batch.next_heightmap[:, 0, 89] == want + 10).all()
    assert (batch.next_in_hand[:, 23, 0] == want + 10).all()
    assert batch.heightmap.dtype == np.uint8 and batch.in_hand.dtype == np.uint8
    assert batch.action.dtype == np.int64 and batch.action.shape == (64, 2)
    assert batch.state_goal.dtype == np.float32 and batch.state_goal.shape == (64, 314)


def hand_made_episode(end_goal: int) -> Episode:
    """Pick, place (reaches structure 1), pick, place (reaches 3 but clutters), pick."""
    n = 6
    return Episode(
        end_goal=end_goal,
        heightmaps=np.zeros((n, 90, 90), np.uint8),
        in_hands=np.zeros((n, 24, 24), np.uint8),
        holding=np.array([False, True, False, True, False, True]),
        structures=np.array([0, 0, 1, 1, 3, 3], np.int16),
        flags=np.array([False, False, False, False, True, True]),
        left_workspace=np.zeros(n, bool),
        actions=np.full((5, 2), 7, np.int16),
        subgoals=np.array([1, 1, 3, 3, 3], np.int16),
    )


@pytest.mark.parametrize(
    ("method", "end_goal", "labels", "rewards"),
    [
        ("ours", 3, [1, 1, 3, 3, 3], [0, 1, 0, 0, 0]),
        ("uvfa", 1, [1, 1, 1, 1, 1], [0, 1, 0, 0, 0]),
        ("uvfa", 3, [3, 3, 3, 3, 3], [0, 0, 0, 0, 0]),
    ],
)
def test_labels_and_rewards_by_method(
    method: str, end_goal: int, labels: list[int], rewards: list[int]
) -> None:
    episode = hand_made_episode(end_goal)
    store = ReplayStore(1, GRAPH, method_class(method)(GRAPH), seed=0)
    store.add(episode)
    store.rng = np.random.default_rng(7)
    slots, steps = store.sample_indices(200)
    store.rng = np.random.default_rng(7)
    batch = store.sample(200)
    assert set(steps.tolist()) == {0, 1, 2, 3, 4}
    for i, t in enumerate(steps):
        state, goal = GRAPH.decode_pair(batch.state_goal[i])
        assert goal == AbstractState(labels[t], False)
        assert state == AbstractState(int(episode.structures[t]), bool(episode.flags[t]))
        nxt, nxt_goal = GRAPH.decode_pair(batch.next_state_goal[i])
        assert nxt == AbstractState(int(episode.structures[t + 1]), bool(episode.flags[t + 1]))
        assert nxt_goal == goal
        assert batch.reward[i] == rewards[t] - 1 and batch.done[i] == bool(rewards[t])
        assert batch.holding[i] == episode.holding[t]
        assert batch.next_holding[i] == episode.holding[t + 1]


def test_unknown_method_and_bad_episodes_are_named() -> None:
    with pytest.raises(ValueError, match="unknown method 'hindsight'"):
        method_class("hindsight")
    with pytest.raises(ValueError, match="capacity"):
        ReplayStore(0, GRAPH)
    store = ReplayStore(5, GRAPH)
    with pytest.raises(ValueError, match="empty"):
        store.sample(4)
    with pytest.raises(ValueError, match="no steps"):
        store.add(tagged_episode(0, num_steps=0))
    bad = tagged_episode(0, 3)
    bad.subgoals[1] = len(GRAPH)
    with pytest.raises(ValueError, match="subgoals"):
        store.add(bad)
    wrong_dtype = tagged_episode(0, 3)
    wrong_dtype.actions = wrong_dtype.actions.astype(np.int64)
    with pytest.raises(ValueError, match="actions"):
        store.add(wrong_dtype)
    with pytest.raises(ValueError, match="end_goal"):
        store.add(tagged_episode(0, 3, end_goal=-1))


def test_same_seed_same_batches() -> None:
    rng = np.random.default_rng(0)
    episodes = [synthetic_episode(rng, GRAPH, int(rng.integers(1, 12))) for _ in range(20)]
    a, b = ReplayStore(20, GRAPH, seed=5), ReplayStore(20, GRAPH, seed=5)
    for e in episodes:
        a.add(e)
        b.add(e)
    for x, y in zip(vars(a.sample(16)).values(), vars(b.sample(16)).values(), strict=True):
        assert np.array_equal(x, y)


def test_batch_to_tensors_dequantizes_to_metres() -> None:
    rng = np.random.default_rng(0)
    store = ReplayStore(5, GRAPH)
    for _ in range(5):
        store.add(synthetic_episode(rng, GRAPH, 6))
    batch = store.sample(8)
    t = batch_to_tensors(batch, torch.device("cpu"), 0.07)
    assert t.heightmap.shape == (8, 1, 90, 90) and t.heightmap.dtype == torch.float32
    assert t.next_in_hand.shape == (8, 1, 24, 24)
    np.testing.assert_array_equal(t.heightmap[:, 0].numpy(), dequantize(batch.heightmap, 0.07))
    np.testing.assert_array_equal(
        t.next_in_hand[:, 0].numpy(), dequantize(batch.next_in_hand, IN_HAND_MAX_M)
    )
    assert t.holding.dtype == torch.bool and t.action.dtype == torch.int64
    assert t.reward.dtype == torch.float32 and t.state_goal.shape == (8, 314)
    assert torch.equal(t.next_holding, torch.from_numpy(batch.next_holding))


def test_synthetic_episodes_are_valid_graph_walks() -> None:
    rng = np.random.default_rng(2)
    for steps in (1, 2, 25):
        e = synthetic_episode(rng, GRAPH, steps)
        e.validate()
        for t in range(steps):
            before, after = int(e.structures[t]), int(e.structures[t + 1])
            assert after == before or after in GRAPH.children(before)
    with pytest.raises(ValueError, match="num_steps"):
        synthetic_episode(rng, GRAPH, 0)
