"""Epsilon-greedy exploration: schedules, noise, random pixels, the batched policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.config import PolicyConfig
from common.episode import Observation
from common.goal_graph import AbstractState, default_graph
from common.model import QNetwork
from common.schedule import LinearSchedule
from services.actor.policy import Draw, Policy, draw, exploration, pick

GRAPH = default_graph()


def test_linear_schedule_values() -> None:
    eps = LinearSchedule(1.0, 0.0, 100)
    assert eps(0) == 1.0
    assert eps(25) == 0.75
    assert eps(50) == 0.5
    assert eps(100) == 0.0
    assert eps(10_000) == 0.0
    assert eps(-3) == 1.0
    assert LinearSchedule(1.0, 0.2, 0)(0) == 0.2
    assert LinearSchedule(0.5, 1.0, 10)(5) == 0.75
    with pytest.raises(ValueError, match="steps"):
        LinearSchedule(1.0, 0.0, -1)


def test_exploration_noise_and_random_pixel_probability() -> None:
    assert exploration(1.0) == (0.5, 0.01)
    std, prob = exploration(0.5)
    assert std == pytest.approx(0.275)
    assert prob == pytest.approx(0.005)
    assert exploration(0.0) == (0.05, 0.0)
    custom = PolicyConfig(noise_std_start=1.0, noise_std_end=0.0, random_pixel_prob=0.2)
    assert exploration(0.25, custom) == (0.25, 0.05)
    with pytest.raises(ValueError, match="eps"):
        exploration(1.5)


def peaked_map() -> np.ndarray:
    q = np.zeros((90, 90), dtype=np.float32)
    q[17, 63] = 1.0
    return q


def select_action(
    q: np.ndarray, eps: float | None, rng: np.random.Generator, config: PolicyConfig | None = None
) -> tuple[int, int]:
    """One action on one Q-map: its draw, then its pick."""
    return pick(q, draw(eps, rng, config, q.shape))


def test_greedy_is_the_pure_argmax_and_draws_nothing() -> None:
    rng = np.random.default_rng(0)
    before = rng.bit_generator.state
    q = np.random.default_rng(1).normal(size=(90, 90))
    px, py = np.unravel_index(np.argmax(q), q.shape)
    assert draw(None, rng) == Draw() and select_action(q, None, rng) == (px, py)
    assert rng.bit_generator.state == before


def test_a_draw_is_the_coin_then_a_pixel_or_a_noise_seed() -> None:
    config = PolicyConfig(random_pixel_prob=0.5)
    draws = [draw(1.0, np.random.default_rng(s), config) for s in range(40)]
    pixels = [d for d in draws if d.pixel is not None]
    noisy = [d for d in draws if d.pixel is None]
    assert pixels and noisy and all(d.noise_std == 0.5 for d in noisy)
    assert len({d.noise_seed for d in noisy}) == len(noisy)
    q = peaked_map()
    assert pick(q, noisy[0]) == pick(q, noisy[0])  # the seed fixes the noise
    assert pick(q, Draw(noise_std=0.0, noise_seed=3)) == (17, 63)  # no noise: the argmax


def test_eps_zero_keeps_the_end_noise_of_training() -> None:
    q = np.zeros((90, 90))
    q[10, 10], q[50, 50] = 1.0, 0.99  # closer than the 0.05 end noise
    rng = np.random.default_rng(0)
    picks = {select_action(q, 0.0, rng) for _ in range(200)}
    assert picks == {(10, 10), (50, 50)}


def test_small_eps_mostly_argmax_large_eps_spread() -> None:
    rng = np.random.default_rng(0)
    q = peaked_map()
    small = [select_action(q, 0.02, rng) for _ in range(300)]
    assert sum(a == (17, 63) for a in small) >= 297
    spread = [select_action(q, 1.0, rng) for _ in range(300)]
    assert sum(a == (17, 63) for a in spread) < 30
    assert len(set(spread)) > 250
    xs = np.array([a[0] for a in spread])
    ys = np.array([a[1] for a in spread])
    assert xs.min() < 10 and xs.max() > 80 and ys.min() < 10 and ys.max() > 80


def test_random_pixels_are_uniform() -> None:
    rng = np.random.default_rng(0)
    always = PolicyConfig(noise_std_start=0.0, noise_std_end=0.0, random_pixel_prob=1.0)
    picks = np.array([select_action(peaked_map(), 1.0, rng, always) for _ in range(9000)])
    assert (picks != (17, 63)).any(axis=1).sum() > 8900
    for axis in (0, 1):
        counts = np.bincount(picks[:, axis] // 9, minlength=10)  # 10 bins of 9 pixels
        assert counts.min() > 800 and counts.max() < 1000


def test_pick_rejects_a_non_2d_map() -> None:
    with pytest.raises(ValueError, match="2-D"):
        pick(np.zeros((1, 90, 90)), Draw())


def observation(seed: int, holding: bool) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(
        heightmap=rng.uniform(0, 0.1, (90, 90)).astype(np.float32),
        in_hand=rng.uniform(0, 0.03, (24, 24)).astype(np.float32),
        holding=holding,
    )


@pytest.fixture(scope="module")
def policy() -> Policy:
    torch.manual_seed(0)
    return Policy.of_network(QNetwork(GRAPH.state_size, 0.125, 0.04), GRAPH)


def test_policy_batches_observations(policy: Policy) -> None:
    obs = [observation(0, False), observation(1, True), observation(2, False)]
    states = [AbstractState(0), AbstractState(1), AbstractState(2, True)]
    goals = [1, 3, GRAPH.end_goals()[5]]
    maps = policy.actions.q_maps(obs, states, goals)
    assert maps.shape == (3, 90, 90)
    with torch.no_grad():
        for i, (o, s, g) in enumerate(zip(obs, states, goals, strict=True)):
            single = policy.actions.model(
                torch.from_numpy(o.heightmap)[None, None],
                torch.from_numpy(o.in_hand)[None, None],
                torch.from_numpy(GRAPH.encode_pair(s, g))[None],
                torch.tensor([o.holding]),
            )[0].numpy()
            np.testing.assert_allclose(maps[i], single, rtol=1e-5, atol=1e-6)
    actions = policy.act(obs, states, goals, None, np.random.default_rng(0))
    assert actions == [np.unravel_index(int(np.argmax(m)), m.shape) for m in maps]


def test_policy_checks_its_inputs(policy: Policy) -> None:
    with pytest.raises(ValueError, match="goals"):
        policy.actions.q_maps([observation(0, False)], [AbstractState(0)], [])
    with pytest.raises(ValueError, match="state_size"):
        Policy.of_network(QNetwork(GRAPH.extended().state_size, 0.125, 0.04), GRAPH)
