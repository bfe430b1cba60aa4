"""Training methods on hand-made episodes whose relabelled goals and rewards are known in
advance: exact labels and rewards per method, relabelling probabilities checked against
a binomial bound, the curriculum's levels, and the registry against the config."""

from __future__ import annotations

import numpy as np
import pytest
from handmade_episodes import handmade_episode

from common.config import METHOD_DEFAULTS, load_config
from common.episode import Episode
from common.goal_graph import default_graph
from services.methods import METHOD_CLASSES, build_method, method_class, training_goals
from services.methods.base import END_GOAL_ACTING, META_ACTING, SUBGOAL_ACTING
from services.methods.curriculum import CurriculumGoals
from services.methods.her import Her
from services.methods.neighbor import Neighbor
from services.methods.shaped import Shaped

GRAPH = default_graph()
idx = GRAPH.index
END = idx("c_c,_b_")


def episode(
    names: list[str],
    holding: list[bool],
    flags: list[bool] | None = None,
    end_goal: int = END,
) -> Episode:
    """An episode through the named structures (one per observation), pursuing c__."""
    return handmade_episode(GRAPH, names, holding, ["c__"] * (len(names) - 1), end_goal, flags)


# pick, place c__, pick, place c_c, pick, place _b_ on top: the end goal.
BUILD = episode(
    ["___", "___", "c__", "c__", "c_c", "c_c", "c_c,_b_"],
    [False, True, False, True, False, True, False],
)
# pick, place a right cube alone (__c: not a goal), pick, place a left cube: c_c but cluttered.
WRONG = episode(
    ["___", "___", "__c", "__c", "c_c"],
    [False, True, False, True, False],
    flags=[False, False, False, False, True],
)


class AlwaysRelabel:
    """An rng stand-in: ``random`` says relabel, ``integers`` returns scripted values."""

    def __init__(self, *ints: int) -> None:
        self.ints = list(ints)

    def random(self) -> float:
        return 0.0

    def integers(self, low: int, high: int | None = None) -> int:
        value = self.ints.pop(0)
        lo, hi = (0, low) if high is None else (low, high)
        assert lo <= value < hi, f"scripted {value} outside {lo}..{hi - 1}"
        return value


def binomial_ok(hits: int, n: int, p: float) -> bool:
    """Within 5 standard deviations of n * p."""
    return abs(hits - n * p) <= 5 * np.sqrt(n * p * (1 - p))


def test_the_registry_is_the_config_s_method_list() -> None:
    assert set(METHOD_CLASSES) == set(METHOD_DEFAULTS)
    for name, cls in METHOD_CLASSES.items():
        assert cls.name == name
    assert method_class("ours").acting == SUBGOAL_ACTING
    assert method_class("hdqn").acting == META_ACTING
    others = {method_class(m).acting for m in METHOD_DEFAULTS if m not in ("ours", "hdqn")}
    assert others == {END_GOAL_ACTING}


@pytest.mark.parametrize(
    ("method", "gamma", "relabel"),
    [("ours", 1.0, 0.0), ("uvfa", 1.0, 0.0), ("her", 1.0, 0.4), ("neighbor", 1.0, 0.8),
     ("shaped", 0.9, 0.0), ("curriculum", 1.0, 0.0)],
)  # fmt: skip
def test_each_method_resolves_its_discount_and_relabelling(
    method: str, gamma: float, relabel: float
) -> None:
    cfg = load_config("smoke", overrides=[f"run.method={method}"])
    assert (cfg.learner.gamma, cfg.replay.relabel_prob) == (gamma, relabel)
    for preset in ("paper", "cpu"):
        assert load_config(preset, overrides=[f"run.method={method}"]).learner.gamma == gamma
    own = load_config("smoke", overrides=[f"run.method={method}", "learner.gamma=0.5"])
    assert own.learner.gamma == 0.5
    assert build_method(GRAPH, cfg).relabel_prob == relabel


def test_her_relabels_to_a_later_achieved_goal_structure() -> None:
    her = Her(GRAPH, relabel_prob=0.4)
    # step 1 (placing c__): future observations 2..6; 4 holds c_c, 6 the end goal
    assert her.label(BUILD, 1, AlwaysRelabel(4)) == idx("c_c")
    assert her.label(BUILD, 1, AlwaysRelabel(2)) == idx("c__")
    assert her.label(BUILD, 5, AlwaysRelabel(6)) == END
    # the root and a lone right cube are no goals; a cluttered state is no achieved goal
    assert her.label(BUILD, 0, AlwaysRelabel(1)) == END
    assert her.label(WRONG, 1, AlwaysRelabel(2)) == END
    assert her.label(WRONG, 3, AlwaysRelabel(4)) == END
    # the relabelled step is rewarded by the paper's rule towards its new goal
    assert her.reward(BUILD, 1, idx("c__")) == (0.0, True)
    assert her.reward(BUILD, 1, idx("c_c")) == (-1.0, False)


def test_her_relabels_with_probability_p_to_uniform_future_steps() -> None:
    her, rng, n = Her(GRAPH, relabel_prob=0.4), np.random.default_rng(0), 20_000
    labels = [her.label(BUILD, 1, rng) for _ in range(n)]
    # future observations 2..6 hold c__, c__, c_c, c_c, end: each drawn with p/5
    counts = {name: labels.count(idx(name)) for name in ("c__", "c_c")}
    assert binomial_ok(counts["c__"], n, 0.4 * 2 / 5)
    assert binomial_ok(counts["c_c"], n, 0.4 * 2 / 5)
    assert binomial_ok(labels.count(END), n, 0.6 + 0.4 / 5)


def test_neighbor_relabels_to_a_node_of_the_path_to_the_end_goal() -> None:
    neighbor = Neighbor(GRAPH, relabel_prob=0.8)
    # from the root the plan is c__, c_c, c_c,_b_; from c_c it is the end goal alone
    assert [neighbor.label(BUILD, 0, AlwaysRelabel(i)) for i in range(3)] == [
        idx("c__"),
        idx("c_c"),
        END,
    ]
    assert neighbor.label(BUILD, 4, AlwaysRelabel(0)) == END
    # a lone right cube still leads there (c_c next); a roof or clutter does not
    assert neighbor.label(WRONG, 2, AlwaysRelabel(0)) == idx("c_c")
    roof = episode(["___", "___", "_r_", "_r_"], [False, True, False, True])
    assert neighbor.label(roof, 2, AlwaysRelabel()) == END
    cluttered = episode(
        ["___", "___", "c__", "c__"], [False, True, False, True], [False] + [True] * 3
    )
    assert neighbor.label(cluttered, 2, AlwaysRelabel()) == END
    rng, n = np.random.default_rng(1), 20_000
    labels = [neighbor.label(BUILD, 2, rng) for _ in range(n)]  # plan from c__: c_c, end
    assert set(labels) == {idx("c_c"), END}
    assert binomial_ok(labels.count(idx("c_c")), n, 0.8 / 2)


def test_shaped_rewards_the_index_of_the_planned_structure_reached() -> None:
    shaped = Shaped(GRAPH)
    rewards = [shaped.reward(BUILD, t, END) for t in range(BUILD.num_steps)]
    # plan from the root: c__ (1), c_c (2), c_c,_b_ (3); holding a block earns nothing
    assert rewards == [
        (0.0, False),
        (1.0, False),
        (0.0, False),
        (2.0, False),
        (0.0, False),
        (3.0, True),
    ]
    assert [shaped.label(BUILD, t, np.random.default_rng()) for t in range(6)] == [END] * 6
    # off the plan (a lone right cube) and on it but cluttered: 0
    assert [shaped.reward(WRONG, t, END) for t in range(4)] == [(0.0, False)] * 4


def test_the_paper_reward_is_minus_one_until_the_label_is_reached() -> None:
    uvfa = method_class("uvfa")(GRAPH)
    rewards = [uvfa.reward(BUILD, t, END) for t in range(BUILD.num_steps)]
    assert rewards == [(-1.0, False)] * 5 + [(0.0, True)]
    ours = method_class("ours")(GRAPH)
    assert [ours.label(BUILD, t, np.random.default_rng()) for t in range(6)] == [idx("c__")] * 6


def test_the_curriculum_adds_a_block_once_the_level_is_mastered() -> None:
    goals = GRAPH.end_goals(2)  # _r_ (1 block); _b_,_b_ and _b_,_r_ (2); three of 3; c_c,c_c
    curriculum = CurriculumGoals(GRAPH, goals, np.random.default_rng(0), threshold=0.9, window=10)
    assert curriculum.level == 1 and curriculum.level_goals() == [idx("_r_")]
    assert {curriculum.draw() for _ in range(20)} == {idx("_r_")}
    for success in [True] * 9 + [False]:  # 90% is not above 90%
        curriculum.record(idx("_r_"), success)
    assert curriculum.level == 1
    for _ in range(9):
        curriculum.record(idx("_r_"), True)  # the last 10 still hold the failure: 90%
    assert curriculum.level == 1
    curriculum.record(idx("_r_"), True)  # 10 of the last 10
    assert curriculum.level == 2
    assert set(curriculum.level_goals()) == {idx("_r_"), idx("_b_,_b_"), idx("_b_,_r_")}
    curriculum.record(idx("c_c,_b_"), True)  # three blocks: drawn before a change, ignored
    for _ in range(9):
        curriculum.record(idx("_b_,_r_"), True)
    assert curriculum.level == 2  # the window restarted with the level: 9 so far
    curriculum.record(idx("_b_,_b_"), True)
    assert curriculum.level == 3 and len(curriculum.level_goals()) == 6
    for _ in range(10):
        curriculum.record(END, True)
    assert curriculum.level == 4 and curriculum.level_goals() == goals
    for _ in range(20):
        curriculum.record(END, True)
    assert curriculum.level == 4  # the last level is the whole goal set


def test_the_curriculum_runs_over_every_goal_and_its_state_round_trips() -> None:
    curriculum = method_class("curriculum")(GRAPH).goal_sampler(
        GRAPH.end_goals(2), np.random.default_rng(0)
    )
    assert isinstance(curriculum, CurriculumGoals) and curriculum.goals == GRAPH.goals(2)
    assert set(curriculum.level_goals()) == {idx("c__"), idx("_b_"), idx("_r_")}
    for _ in range(100):
        curriculum.record(idx("_b_"), True)
    curriculum.record(idx("c_c"), False)
    saved = curriculum.state()
    assert saved == {"level": 2, "recent": [False]}
    fresh = method_class("curriculum")(GRAPH).goal_sampler(
        GRAPH.end_goals(2), np.random.default_rng(0)
    )
    fresh.restore(saved)
    assert fresh.level == 2 and fresh.state() == saved
    assert fresh.level_goals() == curriculum.level_goals()
    with pytest.raises(ValueError, match="level 9"):
        fresh.restore({"level": 9, "recent": []})


def test_training_goals_follow_the_switch() -> None:
    ends = load_config("smoke", overrides=["run.max_height=2"])
    everything = load_config("smoke", overrides=["run.max_height=2", "run.train_goals=all_goals"])
    assert training_goals(GRAPH, ends) == GRAPH.end_goals(2) and len(GRAPH.end_goals(2)) == 7
    assert training_goals(GRAPH, everything) == GRAPH.goals(2) and len(GRAPH.goals(2)) == 12
