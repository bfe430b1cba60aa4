"""Algorithm 1 on a scripted environment: subgoal switching, m-step failure, records."""

from __future__ import annotations

import numpy as np
import pytest

from common.episode import Observation
from common.goal_graph import AbstractState, default_graph
from services.actor.episode_loop import SubgoalEpisode
from services.methods import acting_rule
from services.methods.base import UniformGoals
from services.planner.search import Planner

GRAPH = default_graph()
PLANNER = Planner(GRAPH)
idx = GRAPH.index


class ScriptedEnv:
    """Each step moves to the next scripted (structure, flag, holding, left) tuple."""

    def __init__(self, script):
        self.script = list(script)
        self.now = (0, False, False, False)
        self.resets = []

    def _obs(self):
        return Observation(
            heightmap=np.full((90, 90), 0.01 * len(self.resets), np.float32),
            in_hand=np.zeros((24, 24), np.float32),
            holding=self.now[2],
        )

    def reset(self, goal):
        self.resets.append(goal)
        self.now = (0, False, False, False)
        return self._obs()

    def step(self, px, py):
        self.now = self.script.pop(0)
        return self._obs()

    def abstract_state(self):
        return AbstractState(self.now[0], self.now[1])

    def left_workspace(self):
        return self.now[3]

    def progress(self, goal):
        return GRAPH.progress(self.abstract_state(), goal)


def hold(structure):
    return (idx(structure), False, True, False)


def put(structure, flag=False):
    return (idx(structure), flag, False, False)


def run(env, goal, method="ours"):
    ep = SubgoalEpisode(
        env, GRAPH, PLANNER, idx(goal), acting_rule(method), max_height=2, heightmap_max_m=0.07
    )
    inputs, outcome = [], None
    while outcome is None:
        inputs.append(ep.policy_input())
        outcome = ep.advance(1, 2)
    return outcome, inputs


def test_subgoals_switch_when_reached_and_the_episode_succeeds():
    env = ScriptedEnv(
        [hold("___"), put("c__"), hold("c__"), put("c_c"), hold("c_c"), put("c_c,_b_")]
    )
    outcome, inputs = run(env, "c_c,_b_")
    assert outcome.success and outcome.progress == 1.0
    names = [GRAPH.name(p.goal) for p in inputs]
    assert names == ["c__", "c__", "c_c", "c_c", "c_c,_b_", "c_c,_b_"]
    expected = [(idx("c__"), True), (idx("c_c"), True), (idx("c_c,_b_"), True)]
    assert outcome.subgoal_results == expected
    episode = outcome.episode
    assert episode.num_steps == 6 and episode.heightmaps.shape == (7, 90, 90)
    assert episode.reached(episode.subgoals).tolist() == [False, True] * 3
    assert episode.success()


def test_a_subgoal_not_reached_in_m_steps_fails_the_episode():
    env = ScriptedEnv([hold("___"), put("___"), hold("___"), put("___"), hold("___")])
    outcome, inputs = run(env, "_b_,_r_")
    assert not outcome.success
    assert outcome.steps == 4
    assert outcome.subgoal_results == [(idx("_b_"), False)]
    assert len(env.script) == 1


def test_reaching_the_structure_while_holding_is_not_reaching_it():
    env = ScriptedEnv([hold("_b_"), put("_b_")])
    outcome, _ = run(env, "_b_")
    assert outcome.success and outcome.steps == 2


def test_a_flagged_state_is_not_the_subgoal():
    env = ScriptedEnv([hold("___"), put("_b_", flag=True), hold("___"), put("___")])
    outcome, _ = run(env, "_b_")
    assert not outcome.success and outcome.steps == 4


def test_a_block_leaving_the_workspace_ends_the_episode_at_once():
    env = ScriptedEnv([hold("___"), (0, False, False, True), hold("___")])
    outcome, _ = run(env, "_b_,_r_")
    assert not outcome.success and outcome.steps == 2
    assert outcome.episode.left_workspace.tolist() == [False, False, True]


def test_uvfa_is_conditioned_on_the_end_goal_and_not_cut_by_subgoals():
    script = [hold("___"), put("___")] * 2 + [hold("___"), put("_b_"), hold("_b_"), put("_b_,_r_")]
    outcome, inputs = run(ScriptedEnv(script), "_b_,_r_", method="uvfa")
    assert outcome.success and outcome.steps == 8
    assert {p.goal for p in inputs} == {idx("_b_,_r_")}
    assert outcome.episode.subgoals.tolist()[-2:] == [idx("_b_,_r_")] * 2


def test_episode_step_limit_is_m_plus_one_times_height():
    script = [hold("___"), put("___")] * 10
    outcome, _ = run(ScriptedEnv(script), "_b_,_r_", method="uvfa")
    assert not outcome.success and outcome.steps == 10


def test_unknown_method_is_rejected():
    with pytest.raises(ValueError, match="unknown method 'her-ish'"):
        acting_rule("her-ish")


def test_end_goal_sampling_is_uniform_over_lambda():
    support = GRAPH.end_goals(2)
    goals = UniformGoals(support, np.random.default_rng(0))
    draws = [goals.draw() for _ in range(7000)]
    counts = np.bincount([support.index(d) for d in draws], minlength=len(support))
    assert counts.min() > 850 and counts.max() < 1150


def test_training_episodes_draw_from_lambda_h_with_the_run_settings():
    from common.config import load_config
    from services.actor.episode_pool import training_episodes

    cfg = load_config("smoke", overrides=["run.max_height=2", "policy.subgoal_max_steps=3"])
    envs = [ScriptedEnv([]), ScriptedEnv([])]
    ours = acting_rule("ours")
    start = training_episodes(
        envs, GRAPH, PLANNER, cfg, UniformGoals(GRAPH.end_goals(2), np.random.default_rng(4)), ours
    )
    episodes = [start(i % 2) for i in range(40)]
    assert {e.end_goal for e in episodes} <= set(GRAPH.end_goals(2))
    assert len({e.end_goal for e in episodes}) > 3
    assert all(e.max_steps == (3 + 1) * 2 and e.subgoal_max_steps == 3 for e in episodes)
    assert envs[0].resets and len(envs[0].resets) == len(envs[1].resets) == 20
    again = training_episodes(
        envs, GRAPH, PLANNER, cfg, UniformGoals(GRAPH.end_goals(2), np.random.default_rng(4)), ours
    )
    assert [again(0).end_goal for _ in range(40)] == [e.end_goal for e in episodes]


class ScriptedSubgoals:
    """A subgoal source that hands out the named subgoals in order."""

    def __init__(self, *names: str) -> None:
        self.names = list(names)
        self.asked: list[AbstractState] = []

    def next_subgoal(self, state: AbstractState, end_goal: int) -> int:
        self.asked.append(state)
        return idx(self.names.pop(0))


def test_hdqn_hands_a_timed_out_subgoal_to_the_next_choice():
    # _r_ is chosen and missed for m = 4 steps; then _b_ is chosen and reached; then the
    # end goal is chosen and built, two steps later.
    script = [hold("___"), put("___")] * 2 + [hold("___"), put("_b_"), hold("_b_"), put("_b_,_r_")]
    subgoals = ScriptedSubgoals("_r_", "_b_", "_b_,_r_")
    ep = SubgoalEpisode(
        ScriptedEnv(script),
        GRAPH,
        subgoals,
        idx("_b_,_r_"),
        acting_rule("hdqn"),
        max_height=2,
        heightmap_max_m=0.07,
    )
    inputs, outcome = [], None
    while outcome is None:
        inputs.append(ep.policy_input())
        outcome = ep.advance(1, 2)
    assert outcome.success and outcome.steps == 8
    assert [GRAPH.name(p.goal) for p in inputs] == ["_r_"] * 4 + ["_b_"] * 2 + ["_b_,_r_"] * 2
    assert outcome.subgoal_results == [
        (idx("_r_"), False),
        (idx("_b_"), True),
        (idx("_b_,_r_"), True),
    ]
    assert [GRAPH.name(s.structure) for s in subgoals.asked] == ["___", "___", "_b_"]
