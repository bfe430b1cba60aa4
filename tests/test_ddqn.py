"""Double DQN: TD targets, head choice, target syncs, gradient clamp, a falling loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.batch import TensorBatch, batch_to_tensors
from common.config import LearnerConfig
from common.goal_graph import default_graph
from common.model import QNetwork
from services.learner.ddqn import PLAIN, DDQNLearner, UpdateOptions, td_target
from services.replay.store import ReplayStore
from services.replay.synthetic import synthetic_episode

GRAPH = default_graph()
CPU = torch.device("cpu")


def small_model(init: str = "xavier") -> QNetwork:
    return QNetwork(GRAPH.state_size, 0.125, 0.16, init)


def filled_store(seed: int = 0, episodes: int = 30) -> ReplayStore:
    rng = np.random.default_rng(seed)
    store = ReplayStore(episodes, GRAPH, seed=seed)
    for _ in range(episodes):
        store.add(synthetic_episode(rng, GRAPH, int(rng.integers(2, 12))))
    return store


def batch(store: ReplayStore, size: int = 8) -> TensorBatch:
    return batch_to_tensors(store.sample(size), CPU, 0.16)


def test_terminal_steps_do_not_bootstrap_whatever_q_next() -> None:
    online = torch.randn(3, 90, 90) * 100
    target = torch.randn(3, 90, 90) * 100
    reached = torch.ones(3, dtype=torch.bool)
    assert torch.equal(td_target(torch.zeros(3), reached, online, target, 1.0), torch.zeros(3))
    shaped = torch.tensor([3.0, 0.0, 7.0])
    assert torch.equal(td_target(shaped, reached, online, target, 0.9), shaped)


def test_not_reached_bootstraps_from_target_at_online_argmax() -> None:
    online = torch.zeros(2, 90, 90)
    target = torch.zeros(2, 90, 90)
    online[0, 3, 4] = 5.0  # online's choice for sample 0 ...
    target[0, 3, 4] = -2.5  # ... valued by the target net,
    target[0, 80, 80] = 9.0  # not the target's own best pixel.
    online[1, 60, 7] = 1.0
    target[1, 60, 7] = -4.0
    reward, going = torch.full((2,), -1.0), torch.zeros(2, dtype=torch.bool)
    assert torch.equal(td_target(reward, going, online, target, 1.0), torch.tensor([-3.5, -5.0]))
    assert torch.equal(td_target(reward, going, online, target, 0.5), torch.tensor([-2.25, -3.0]))
    assert torch.equal(td_target(reward, going, online, target, 0.0), torch.tensor([-1.0, -1.0]))
    mixed = td_target(torch.tensor([-1.0, 0.0]), torch.tensor([False, True]), online, target, 1.0)
    assert torch.equal(mixed, torch.tensor([-3.5, 0.0]))
    shaped = td_target(torch.tensor([2.0, 0.0]), going, online, target, 0.9)
    assert torch.allclose(shaped, torch.tensor([2.0 - 0.9 * 2.5, -0.9 * 4.0]))


def test_learner_targets_use_the_next_holding_head_and_both_networks() -> None:
    torch.manual_seed(0)
    learner = DDQNLearner(small_model, LearnerConfig(gamma=1.0, precision="fp32"), CPU)
    with torch.no_grad():
        for p in learner.target.parameters():
            p.add_(0.05 * torch.randn_like(p))
    b = batch(filled_store(), 16)
    b.reward, b.done = torch.full((16,), -1.0), torch.zeros(16, dtype=torch.bool)
    assert b.next_holding.any() and not b.next_holding.all()
    with torch.no_grad():
        args = (b.next_heightmap, b.next_in_hand, b.next_state_goal)
        rows = torch.arange(16)
        head = b.next_holding.long()
        online = learner.online.q_maps(*args)[rows, head]
        target = learner.target.q_maps(*args)[rows, head]
    got = learner.targets(b)
    assert torch.equal(got, td_target(b.reward, b.done, online, target, 1.0))
    assert not torch.equal(got, td_target(b.reward, b.done, target, target, 1.0))
    assert not torch.equal(got, td_target(b.reward, b.done, online, online, 1.0))


def test_target_syncs_exactly_every_period() -> None:
    torch.manual_seed(0)
    learner = DDQNLearner(
        small_model(),
        LearnerConfig(gamma=1.0, target_update_period=3, lr=1e-3, precision="fp32"),
        CPU,
    )
    store = filled_store()

    def same() -> bool:
        pairs = zip(learner.online.parameters(), learner.target.parameters(), strict=True)
        return all(torch.equal(a, b) for a, b in pairs)

    assert same()
    for step in range(1, 8):
        out = learner.update(batch(store))
        assert learner.updates == step
        assert out["target_syncs"] == learner.target_syncs == step // 3
        assert same() == (step % 3 == 0)


def test_gradients_are_clamped_element_wise() -> None:
    torch.manual_seed(0)
    clamp = 1e-5
    learner = DDQNLearner(
        small_model(), LearnerConfig(gamma=1.0, grad_clamp=clamp, precision="fp32"), CPU
    )
    before = [p.detach().clone() for p in learner.online.parameters()]
    learner.update(batch(filled_store()))
    grads = torch.cat([p.grad.flatten() for p in learner.online.parameters()])
    assert grads.abs().max().item() == pytest.approx(clamp, rel=1e-6)
    assert (grads.abs() == grads.abs().max()).sum() > 100
    after = list(learner.online.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))


def test_update_reports_loss_and_mean_q() -> None:
    torch.manual_seed(0)
    learner = DDQNLearner(small_model(), LearnerConfig(gamma=1.0, precision="fp32"), CPU)
    b = batch(filled_store())
    with torch.no_grad():
        q = learner.online(b.heightmap, b.in_hand, b.state_goal, b.holding)
        q_taken = q[torch.arange(8), b.action[:, 0], b.action[:, 1]]
        loss = torch.mean((q_taken - learner.targets(b)) ** 2)
    out = learner.update(b)
    assert out["loss"] == pytest.approx(loss.item(), rel=1e-5)
    assert out["q_mean"] == pytest.approx(q_taken.mean().item(), rel=1e-5)
    assert out["target_syncs"] == 0


def test_bad_config_and_state_are_named() -> None:
    with pytest.raises(ValueError, match="target_update_period"):
        DDQNLearner(
            small_model(), LearnerConfig(gamma=1.0, target_update_period=0, precision="fp32"), CPU
        )
    with pytest.raises(ValueError, match="grad_clamp"):
        DDQNLearner(small_model(), LearnerConfig(gamma=1.0, grad_clamp=0.0, precision="fp32"), CPU)
    with pytest.raises(ValueError, match="precision.*'fp16'"):
        DDQNLearner(small_model(), LearnerConfig(gamma=1.0, precision="fp16"), CPU)
    learner = DDQNLearner(small_model(), LearnerConfig(gamma=1.0, precision="fp32"), CPU)
    state = learner.state_dict()
    del state["optimizer"]
    with pytest.raises(ValueError, match="optimizer"):
        learner.load_state_dict(state)


# The two fits below use PyTorch's initialisation: from the reference's Xavier-normal one
# this noise-image problem takes hundreds of updates to leave its plateau (docs/results.md).
def test_loss_falls_on_a_tiny_synthetic_problem() -> None:
    torch.manual_seed(0)
    config = LearnerConfig(gamma=1.0, lr=1e-3, target_update_period=1000, precision="fp32")
    learner = DDQNLearner(small_model("torch"), config, CPU)
    store = filled_store(seed=1, episodes=20)
    losses = [learner.update(batch(store, 16))["loss"] for _ in range(60)]
    first, last = np.mean(losses[:10]), np.mean(losses[-10:])
    assert last < 0.5 * first, (first, last)


def test_bf16_targets_stay_float32_and_track_the_fp32_ones() -> None:
    torch.manual_seed(0)
    fp32 = DDQNLearner(small_model(), LearnerConfig(gamma=1.0, precision="fp32"), CPU)
    bf16 = DDQNLearner(small_model(), LearnerConfig(gamma=1.0, precision="bf16"), CPU)
    bf16.online.load_state_dict(fp32.online.state_dict())
    bf16.sync_target()
    b = batch(filled_store())
    exact, approx = fp32.targets(b), bf16.targets(b)
    assert approx.dtype == torch.float32
    assert torch.allclose(approx, exact, atol=0.05), (approx, exact)


def test_bf16_updates_learn_the_tiny_problem_too() -> None:
    torch.manual_seed(0)
    config = LearnerConfig(gamma=1.0, lr=1e-3, precision="bf16")
    learner = DDQNLearner(small_model("torch"), config, CPU)
    store = filled_store(seed=1, episodes=20)
    losses = [learner.update(batch(store, 16))["loss"] for _ in range(60)]
    assert all(np.isfinite(losses))
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])
    assert all(p.dtype == torch.float32 for p in learner.online.parameters())


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_the_fast_update_is_the_plain_one(precision: str) -> None:
    """Every default UpdateOption gives the plain update's loss, gradients and weights."""
    torch.manual_seed(0)
    config = LearnerConfig(gamma=1.0, precision=precision)
    plain = DDQNLearner(small_model(), config, CPU, PLAIN)
    fast = DDQNLearner(small_model(), config, CPU, UpdateOptions())
    fast.online.load_state_dict(plain.online.state_dict())
    fast.sync_target()
    plain.sync_target()
    store = filled_store()
    for _ in range(3):
        b = batch(store, 8)
        a, f = plain.update(b), fast.update(b)
        assert f["loss"] == pytest.approx(a["loss"], rel=1e-5, abs=1e-7)
        for (name, p), q in zip(
            plain.online.named_parameters(), fast.online.parameters(), strict=True
        ):
            assert torch.allclose(p.grad, q.grad, rtol=1e-4, atol=1e-7), name
            assert torch.allclose(p, q, rtol=1e-5, atol=1e-6), name
