"""h-DQN on hand-made episodes whose subgoal attempts and meta-controller transitions are
known in advance; episodes it cannot parse refused; the meta-controller's exploration
checked statistically; its batches on the wire; and its double DQN learning the value of
a subgoal choice from the episode's outcome."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from handmade_episodes import handmade_episode

from common.batch import (
    META_FIELDS,
    TensorBatch,
    batch_from_arrays,
    batch_to_arrays,
    batch_to_tensors,
)
from common.config import LearnerConfig, load_config
from common.episode import Episode
from common.goal_graph import AbstractState, default_graph
from common.model import QNetwork
from common.network import build_network
from common.run_graph import meta_subgoals
from services.learner.ddqn import DDQNLearner
from services.methods import build_method
from services.methods.hdqn import Hdqn, MetaSubgoals
from services.replay.store import ReplayStore

GRAPH = default_graph()
idx = GRAPH.index
SUBGOALS = GRAPH.goals(2)
END = idx("c_c,_b_")
CPU = torch.device("cpu")


def episode(
    names: list[str], subgoals: list[str], left: list[bool] | None = None, end_goal: int = END
) -> Episode:
    """Pick/place alternating through the named structures, pursuing the named subgoals."""
    holding = [i % 2 == 1 for i in range(len(names))]
    return handmade_episode(GRAPH, names, holding, subgoals, end_goal, left=left)


# m = 2: c__ reached at step 1; c_c times out at step 3; c_c chosen again and reached at
# step 5; the end goal chosen and built at step 7.
BUILD = episode(
    ["___", "___", "c__", "c__", "c__", "c__", "c_c", "c_c", "c_c,_b_"],
    ["c__", "c__", "c_c", "c_c", "c_c", "c_c", "c_c,_b_", "c_c,_b_"],
)
HDQN = Hdqn(GRAPH, subgoals=SUBGOALS, subgoal_max_steps=2)


def pair(name: str) -> np.ndarray:
    return GRAPH.encode_pair(AbstractState(idx(name), False), END)


def test_attempts_end_at_the_subgoal_at_m_steps_and_at_the_end_goal() -> None:
    assert HDQN.attempts(BUILD) == [(0, 1), (2, 3), (4, 5), (6, 7)]
    # The end goal reached while pursuing another subgoal also ends the attempt.
    early = episode(["___", "___", "_b_"], ["c_c", "c_c"], end_goal=idx("_b_"))
    assert HDQN.attempts(early) == [(0, 1)]
    # The last step ends an attempt, whatever its length.
    cut = episode(["___", "___", "c__", "c__"], ["c__", "c__", "c_c"])
    assert HDQN.attempts(cut) == [(0, 1), (2, 2)]


def test_each_choice_s_transition_is_known_in_advance() -> None:
    expected = {
        0: (pair("___"), SUBGOALS.index(idx("c__")), 0.0, False, pair("c__")),
        2: (pair("c__"), SUBGOALS.index(idx("c_c")), 0.0, False, pair("c__")),
        4: (pair("c__"), SUBGOALS.index(idx("c_c")), 0.0, False, pair("c_c")),
        6: (pair("c_c"), SUBGOALS.index(idx("c_c,_b_")), 1.0, True, pair("c_c,_b_")),
    }
    start_of = {(row[1], row[0].tobytes(), row[4].tobytes()): s for s, row in expected.items()}
    counts = dict.fromkeys(expected, 0)
    draws = 4000
    meta = HDQN.meta_batch([BUILD] * draws, np.random.default_rng(0))
    for i in range(draws):
        key = (int(meta.action[i]), meta.state_goal[i].tobytes(), meta.next_state_goal[i].tobytes())
        start = start_of[key]  # a KeyError: a transition no attempt has
        _, _, reward, done, _ = expected[start]
        assert (float(meta.reward[i]), bool(meta.done[i])) == (reward, done)
        counts[start] += 1
    for hits in counts.values():  # one attempt uniformly per sampled episode
        assert abs(hits - draws / 4) <= 5 * np.sqrt(draws * 0.25 * 0.75)


def test_a_block_leaving_ends_the_choice_and_the_step_limit_only_truncates() -> None:
    left = episode(["___", "___", "___"], ["c__", "c__"], left=[False, False, True])
    meta = HDQN.meta_batch([left], np.random.default_rng(0))
    assert meta.reward.tolist() == [0.0] and meta.done.tolist() == [True]
    cut = episode(["___", "___", "___"], ["c__", "c__"])
    meta = HDQN.meta_batch([cut], np.random.default_rng(0))
    assert meta.reward.tolist() == [0.0] and meta.done.tolist() == [False]


def test_episodes_the_meta_controller_cannot_have_made_are_refused() -> None:
    tall = GRAPH.goals(3)[-1]  # height 3: not among Λ2's subgoals
    foreign = episode(["___", "___", "c__"], ["c__", "c__"])
    foreign.subgoals[1] = tall
    with pytest.raises(ValueError, match="is not among the meta-controller's 12 subgoals"):
        HDQN.check(foreign)
    switched = episode(["___", "___", "c__"], ["c__", "c_c"])
    with pytest.raises(ValueError, match="changes subgoal at step 1 inside an attempt"):
        HDQN.check(switched)
    store = ReplayStore(4, GRAPH, HDQN)
    with pytest.raises(ValueError, match="changes subgoal"):
        store.add(switched)
    assert len(store) == 0


def test_the_run_config_builds_the_meta_controller_over_lambda_h_goals() -> None:
    cfg = load_config("smoke", overrides=["run.method=hdqn", "run.max_height=2"])
    method = build_method(GRAPH, cfg)
    assert isinstance(method, Hdqn) and method.subgoals == SUBGOALS and len(SUBGOALS) == 12
    assert method.m == cfg.policy.subgoal_max_steps
    assert build_network(GRAPH, cfg).meta_actions == 12
    ours = load_config("smoke", overrides=["run.max_height=2"])
    assert meta_subgoals(GRAPH, ours) == [] and build_network(GRAPH, ours).meta_actions == 0
    assert not hasattr(build_network(GRAPH, ours), "meta")


def test_the_meta_controller_leaves_the_q_network_s_initial_weights_alone() -> None:
    torch.manual_seed(7)
    plain = QNetwork(GRAPH.state_size, 0.125, 0.07).state_dict()
    torch.manual_seed(7)
    with_meta = QNetwork(GRAPH.state_size, 0.125, 0.07, meta_actions=12).state_dict()
    assert set(with_meta) - set(plain) == {
        f"meta.{i}.{p}" for i in (0, 2) for p in ("weight", "bias")
    }
    for name, tensor in plain.items():  # same seed, same Q-map weights: paired comparisons
        assert torch.equal(tensor, with_meta[name]), name


def meta_model(best: int) -> QNetwork:
    model = QNetwork(GRAPH.state_size, 0.125, 0.07, meta_actions=len(SUBGOALS))
    with torch.no_grad():
        model.meta[2].weight.zero_()
        model.meta[2].bias.zero_()
        model.meta[2].bias[best] = 1.0
    return model


def test_the_meta_controller_chooses_greedily_or_explores_at_its_rate() -> None:
    best = SUBGOALS.index(idx("_b_"))
    state = AbstractState(GRAPH.root, False)
    rng = np.random.default_rng(3)
    greedy = MetaSubgoals(meta_model(best), GRAPH, SUBGOALS, lambda: None, rng, 0.25)
    assert {greedy.next_subgoal(state, END) for _ in range(200)} == {idx("_b_")}
    n = 6000
    for eps, rate in ((0.0, 0.25), (0.6, 0.6)):  # max(eps, eps_min)
        explorer = MetaSubgoals(meta_model(best), GRAPH, SUBGOALS, lambda e=eps: e, rng, 0.25)
        others = sum(explorer.next_subgoal(state, END) != idx("_b_") for _ in range(n))
        p = rate * (len(SUBGOALS) - 1) / len(SUBGOALS)
        assert abs(others - n * p) <= 5 * np.sqrt(n * p * (1 - p))


def test_meta_batches_round_trip_the_wire_and_forged_ones_are_refused() -> None:
    store = ReplayStore(4, GRAPH, HDQN)
    store.add(BUILD)
    arrays = batch_to_arrays(store.sample(6))
    assert set(META_FIELDS) <= set(arrays) and arrays["meta_action"].shape == (6,)
    batch = batch_from_arrays(arrays, GRAPH.state_size, len(SUBGOALS))
    np.testing.assert_array_equal(batch.meta.action, arrays["meta_action"])
    with pytest.raises(ValueError, match="unknown array 'meta_action'"):
        batch_from_arrays(arrays, GRAPH.state_size)  # a run without a meta-controller
    forged = dict(arrays, meta_action=np.full(6, len(SUBGOALS), np.int64))
    with pytest.raises(ValueError, match="'meta_action' holds a subgoal outside 0..11"):
        batch_from_arrays(forged, GRAPH.state_size, len(SUBGOALS))
    forged = dict(arrays, meta_reward=np.full(6, 2.0, np.float32))
    with pytest.raises(ValueError, match="'meta_reward' holds values outside 0..1"):
        batch_from_arrays(forged, GRAPH.state_size, len(SUBGOALS))
    short = {k: v for k, v in arrays.items() if k != "meta_done"}
    with pytest.raises(ValueError, match="lacks array 'meta_done'"):
        batch_from_arrays(short, GRAPH.state_size, len(SUBGOALS))


def test_meta_dqn_learns_the_outcome_of_a_choice_and_discounts_it_back() -> None:
    """Choosing ``c_c,_b_`` from ``c_c`` builds the end goal (1, terminal); ``c__`` there
    fails (0, terminal); ``c_c`` from ``c__`` leads to ``c_c`` (0, bootstrapped). The
    learned values: 1, 0 and gamma * 1."""
    torch.manual_seed(0)
    model = QNetwork(GRAPH.state_size, 0.125, 0.07, meta_actions=len(SUBGOALS))
    cfg = LearnerConfig(
        lr=3e-3, gamma=1.0, target_update_period=20, meta_gamma=0.9, precision="fp32"
    )
    learner = DDQNLearner(model, cfg, CPU)
    store = ReplayStore(4, GRAPH, HDQN)
    store.add(BUILD)
    base = batch_to_tensors(store.sample(3), CPU, 0.07)
    a = {name: SUBGOALS.index(idx(name)) for name in ("c_c,_b_", "c__", "c_c")}
    rows = [
        (pair("c_c"), a["c_c,_b_"], 1.0, True, pair("c_c,_b_")),
        (pair("c_c"), a["c__"], 0.0, True, pair("c_c")),
        (pair("c__"), a["c_c"], 0.0, False, pair("c_c")),
    ]
    state, action, reward, done, nxt = (np.array(col) for col in zip(*rows, strict=True))
    meta = type(base.meta)(
        state_goal=torch.from_numpy(state.astype(np.float32)),
        action=torch.from_numpy(action.astype(np.int64)),
        reward=torch.from_numpy(reward.astype(np.float32)),
        done=torch.from_numpy(done),
        next_state_goal=torch.from_numpy(nxt.astype(np.float32)),
    )
    fixed = TensorBatch(**{**base.__dict__, "meta": meta})
    for _ in range(400):
        info = learner.update(fixed)
    assert info["meta_loss"] < 1e-3
    with torch.no_grad():
        q = learner.online.meta_q(meta.state_goal).numpy()
    assert q[0, a["c_c,_b_"]] == pytest.approx(1.0, abs=0.05)
    assert q[1, a["c__"]] == pytest.approx(0.0, abs=0.05)
    assert q[2, a["c_c"]] == pytest.approx(0.9 * q[0].max(), abs=0.05)
