"""Acting with a classifier as the abstraction: planning and subgoal checks read it, every
trial is scored by the privileged abstraction; the scripted oracle as the subgoal policy;
the comparison of both abstractions on the same seeds and `gspl abstraction act`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.goal_graph import AbstractState, default_graph
from services.abstraction.acting_comparison import (
    compare_abstractions,
    comparison_json,
    comparison_markdown,
    paired_standard_error,
)
from services.abstraction.classifier import SideViewNet, save_classifier
from services.abstraction.learned_env import LearnedAbstractionEnv, privileged_score
from services.actor.episode_loop import PolicyInput
from services.actor.evaluate import evaluate
from services.actor.oracle_policy import subgoal_policy
from services.blocks import geometry as g
from services.blocks.env import BlockEnv
from services.blocks.oracle import Oracle, Target, next_target
from services.cli.main import app
from services.methods import acting_rule

GRAPH = default_graph()
HM_MAX = 0.04  # heightmap range of Λ1
GOALS = [GRAPH.index("c_c"), GRAPH.index("_b_")]


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


class RightClassifier:
    """Reads the privileged abstraction of ``env``, keeping the images it was given."""

    def __init__(self, env: BlockEnv, supersample: int = 1, cross_view: bool = False) -> None:
        self.env, self.supersample, self.cross_view = env, supersample, cross_view
        self.images: list[np.ndarray] = []

    def predict(self, images: np.ndarray) -> list[AbstractState]:
        self.images.append(images)
        return [self.env.abstract_state()] * len(images)


class FixedClassifier:
    """Always reads ``state``."""

    supersample, cross_view = 1, False

    def __init__(self, state: AbstractState) -> None:
        self.state = state

    def predict(self, images: np.ndarray) -> list[AbstractState]:
        return [self.state] * len(images)


class ClaimingClassifier:
    """Always reads the episode's goal as built."""

    supersample, cross_view = 1, False

    def __init__(self, env: BlockEnv | None) -> None:
        self.env = env

    def predict(self, images: np.ndarray) -> list[AbstractState]:
        assert self.env is not None
        return [AbstractState(self.env.goal, False)] * len(images)


def _run(classifier_for, trials: int = 2):
    with BlockEnv(GRAPH, seed=7) as inner:
        env = LearnedAbstractionEnv(inner, classifier_for(inner))
        outcomes: list = []
        results = evaluate(
            [env],
            GRAPH,
            GOALS,
            trials,
            subgoal_policy(inner),
            acting_rule("ours"),
            on_episode=outcomes.append,
            heightmap_max_m=HM_MAX,
            score=privileged_score([env]),
        )
        return results, env, outcomes


def test_the_oracle_as_subgoal_policy_builds_goals_through_the_episode_loop() -> None:
    goals = [GRAPH.index(n) for n in ("c_c,_b_", "_b_,c_c", "c_c,c_c,_r_")]
    outcomes: list = []
    with BlockEnv(GRAPH, seed=3) as env:
        results = evaluate(
            [env],
            GRAPH,
            goals,
            2,
            subgoal_policy(env),
            acting_rule("ours"),
            on_episode=outcomes.append,
            heightmap_max_m=0.1,
        )
    assert [r.successes for r in results] == [2, 2, 2]
    # One pick and one place per block, each subgoal reached at its first try.
    assert [o.steps for o in outcomes] == [6, 6, 6, 6, 10, 10]
    assert all(ok for o in outcomes for _, ok in o.subgoal_results)
    with pytest.raises(ValueError, match="acts on one env, got 2 inputs"):
        subgoal_policy(env)([outcomes[0].episode] * 2)  # type: ignore[list-item]


def test_place_jitter_is_bounded_and_drawn_per_episode() -> None:
    goal = GRAPH.index("c_c")
    with BlockEnv(GRAPH, seed=3) as env:

        def holding() -> PolicyInput:
            """A new episode, its first block picked."""
            obs = env.reset(goal)
            pick = subgoal_policy(env)([PolicyInput(obs, env.abstract_state(), goal)])
            return PolicyInput(env.step(*pick[0]), env.abstract_state(), goal)

        def offsets(policy, state: PolicyInput, n: int) -> list[tuple[int, int]]:
            """The first ``n`` place pixels drawn for ``state``, less the exact one."""
            x0, y0 = subgoal_policy(env)([state])[0]
            return [(x - x0, y - y0) for x, y in (policy([state])[0] for _ in range(n))]

        jittered = subgoal_policy(env, 2, jitter_seed=5)
        first = offsets(jittered, holding(), 60)
        assert set(first) <= {(dx, dy) for dx in range(-2, 3) for dy in range(-2, 3)}
        assert len(set(first)) >= 15
        # The next episode's draws are those of a policy that has drawn nothing before,
        # and not the first episode's again.
        second = holding()
        again = offsets(jittered, second, 6)
        assert again == offsets(subgoal_policy(env, 2, jitter_seed=5), second, 6)
        assert again != offsets(subgoal_policy(env, 2, jitter_seed=6), second, 6)
        assert again != first[:6]
    with pytest.raises(ValueError, match="place_jitter_px must be >= 0, got -1"):
        subgoal_policy(env, -1)


def test_both_runs_of_an_episode_place_alike_with_jitter_and_yaw_noise() -> None:
    # A classifier that reads every state right repeats the privileged run action for
    # action; without jitter the same episodes act otherwise.
    goals = [GRAPH.index(n) for n in ("c_c,_b_", "_b_,c_c")]
    classifier = RightClassifier(None)  # type: ignore[arg-type]
    runs: list[list] = []

    def make_env(i: int) -> BlockEnv:
        classifier.env = BlockEnv(GRAPH, seed=11 + i, reset_yaw_noise=0.05)
        return classifier.env  # the learned run's env is made last

    def run(envs, simulators, score, jitter: int = 2):
        runs.append([])
        return evaluate(
            envs,
            GRAPH,
            goals,
            3,
            subgoal_policy(*simulators, place_jitter_px=jitter, jitter_seed=4),
            acting_rule("ours"),
            on_episode=lambda o: runs[-1].append(o.episode.actions.tolist()),
            heightmap_max_m=0.1,
            score=score,
        )

    comparison = compare_abstractions(make_env, 1, classifier, run)
    privileged, learned = runs
    assert len(privileged) == 6 and privileged == learned
    assert [r.successes for r in comparison.learned] == [r.successes for r in comparison.privileged]
    doc = comparison_json(comparison, GRAPH, "learned:right", {})
    assert doc["drop"] == {"success": 0.0, "progress": 0.0, "success_se": 0.0}
    with BlockEnv(GRAPH, seed=11, reset_yaw_noise=0.05) as env:
        run([env], [env], None, jitter=0)
    assert runs[-1] != privileged


@pytest.mark.parametrize(
    ("subgoal", "built", "target"),
    [
        ("c_c", "", ("cube", "left", 0)),  # a pair starts on the left
        ("c_c", "c__", ("cube", "right", 0)),
        ("c_c", "__c", ("cube", "left", 0)),  # a lone right cube lacks its left one
        ("_b_,c_c", "_b_,__c", ("cube", "left", 1)),
        ("c_c,_b_", "c_c", ("brick", "centre", 1)),
        ("c_c,_r_", "", ("cube", "left", 0)),  # the first layer that differs decides
        ("c_c,_b_", "_b_", ("brick", "centre", 1)),  # not on the way: the last block
    ],
)
def test_the_next_block_is_what_the_built_structure_lacks(
    subgoal: str, built: str, target: tuple[str, str, int]
) -> None:
    chosen = next_target(GRAPH, GRAPH.index(subgoal), GRAPH.index(built) if built else GRAPH.root)
    assert isinstance(chosen, Target) and (chosen.kind, chosen.side, chosen.layer) == target


def test_an_always_right_classifier_scores_as_the_privileged_abstraction() -> None:
    with BlockEnv(GRAPH, seed=7) as env:
        privileged = evaluate(
            [env], GRAPH, GOALS, 2, subgoal_policy(env), acting_rule("ours"), heightmap_max_m=HM_MAX
        )
    learned, env, outcomes = _run(RightClassifier)
    assert [(r.successes, r.progress_sum) for r in learned] == [
        (r.successes, r.progress_sum) for r in privileged
    ]
    assert sum(r.successes for r in learned) == 4  # the scripted policy builds both goals
    stats = env.stats
    assert stats.agreed == stats.readings > 0 and stats.claimed == stats.scored == 4
    assert all(o.success for o in outcomes)
    assert sum(env.read_pairs.values()) == stats.readings
    assert all(truth == read for truth, read in env.read_pairs)


def test_the_classifier_reads_side_views_rendered_as_its_data_were() -> None:
    with BlockEnv(GRAPH, seed=7) as env:
        env.reset(GOALS[0])
        bot = Oracle(env)
        env.step(*bot.pick_pixel("cube"))
        env.step(*g.world_to_pixel(g.PLATFORM_CENTER[0], g.PLATFORM_CENTER[1] + 0.0011))
        views = {k: env.side_view(k) for k in (1, 4)}
        assert not np.allclose(views[1], views[4])  # the cube's faces fall inside pixels
        for k, view in views.items():
            classifier = RightClassifier(env, supersample=k)
            LearnedAbstractionEnv(env, classifier).abstract_state()
            assert np.array_equal(classifier.images[0][0], view)


def test_a_wrong_classifier_fails_by_the_privileged_abstraction() -> None:
    # It claims the goal at once, so each episode ends after its first place: that builds
    # the brick but only one of the two cubes of c_c.
    learned, env, outcomes = _run(ClaimingClassifier, 1)
    stats = env.stats
    c_c, brick = learned
    assert stats.claimed == 2 and stats.scored == 1 and stats.agreed < stats.readings
    assert (c_c.successes, brick.successes) == (0, 1)
    assert [o.steps for o in outcomes] == [2, 2]
    assert [o.success for o in outcomes] == [False, True]
    assert outcomes[0].progress == c_c.mean_progress < 1
    # A flagged reading at reset has no plan: every trial fails before its first action.
    learned, env, outcomes = _run(lambda env: FixedClassifier(AbstractState(0, True)))
    assert env.stats.refused_starts == 4 and outcomes == [None] * 4
    assert all(r.successes == 0 and r.trials == 2 for r in learned)


def test_the_comparison_reports_what_the_misreadings_cost() -> None:
    classifier = ClaimingClassifier(None)

    def make_env(i: int) -> BlockEnv:
        classifier.env = BlockEnv(GRAPH, seed=7 + i)  # the learned run's env is made last
        return classifier.env

    def run(envs, simulators, score):
        policy = subgoal_policy(*simulators)
        return evaluate(
            envs, GRAPH, GOALS, 1, policy, acting_rule("ours"), heightmap_max_m=HM_MAX, score=score
        )

    comparison = compare_abstractions(make_env, 1, classifier, run)
    doc = comparison_json(comparison, GRAPH, "learned:claiming", {"trials": 1})
    assert doc["privileged"]["summary"]["success"] == 1.0
    assert doc["learned"]["summary"]["success"] == 0.5 and doc["drop"]["success"] == 0.5
    # Per goal the drops are 0 (the brick) and 1 (c_c): a standard error of 0.5 over goals.
    assert doc["drop"]["success_se"] == 0.5 and paired_standard_error([0.25]) is None
    assert "(drop 50.0 ± 50.0 points of success)" in comparison_markdown(doc)
    assert doc["success_by_height"] == {"1": {"goals": 2, "privileged": 1.0, "learned": 0.5}}
    acting = doc["learned"]["acting"]
    assert (acting["readings"], acting["agreed"], acting["claimed"], acting["scored"]) == (
        6,
        1,
        2,
        1,
    )
    # Both resets and the steps before the first place read the empty platform as the goal;
    # the left cube it then places (what the empty platform lacks of c_c) is read as c_c.
    assert doc["agreement_by_height"] == {
        "0": {"readings": 4, "agreement": 0.0},
        "1": {"readings": 2, "agreement": 0.5},
    }
    assert doc["misread_total"] == 5
    assert doc["misread"] == [
        {"count": 2, "true": "___", "read": "c_c"},
        {"count": 2, "true": "___", "read": "_b_"},
        {"count": 1, "true": "c__", "read": "c_c"},
    ]
    assert comparison.agreement == 1 / 6 and doc["trials"] == 1


def test_cli_act_compares_both_abstractions_with_the_oracle(tmp_path: Path) -> None:
    torch.manual_seed(0)
    ckpt, out = tmp_path / "c.pt", tmp_path / "act.json"
    save_classifier(ckpt, SideViewNet(len(GRAPH), width=4), {"side_supersample": 1})
    runner = CliRunner()
    args = ["abstraction", "act", "--ckpt", str(ckpt), "--goals", "c_c;_b_", "--trials", "2"]
    result = runner.invoke(app, [*args, "--device", "cpu", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output.strip().splitlines()[-1])
    assert doc == {**json.loads(out.read_text()), "seconds": doc["seconds"]}
    assert doc["policy"] == "oracle" and doc["classifier"] == str(ckpt)
    assert doc["privileged"]["summary"]["success"] == 1.0  # the oracle builds both
    acting = doc["learned"]["acting"]
    assert (
        acting["episodes"] == 4
        and acting["readings"] >= acting["episodes"] - acting["refused_starts"]
    )
    assert doc["drop"]["success"] == 1.0 - doc["learned"]["summary"]["success"]
    assert doc["misread_total"] == acting["readings"] - acting["agreed"]
    assert sum(m["count"] for m in doc["misread"]) <= doc["misread_total"]
    assert (doc["goal_set"], doc["max_height"], doc["objects"]) == ("c_c;_b_", None, "")
    assert doc["success_by_height"]["1"]["goals"] == 2
    assert sum(r["readings"] for r in doc["agreement_by_height"].values()) == acting["readings"]
    noisy = [*args, "--trials", "1", "--device", "cpu", "--json"]
    jittered = runner.invoke(app, [*noisy, "--place-jitter-px", "1", "--yaw-noise", "0.05"])
    assert jittered.exit_code == 0, jittered.output
    doc = json.loads(jittered.output.strip().splitlines()[-1])
    assert (doc["place_jitter_px"], doc["yaw_noise_rad"]) == (1, 0.05)
    assert doc["learned"]["acting"]["episodes"] == 2
    negative = runner.invoke(app, [*noisy, "--place-jitter-px", "-1"])
    assert negative.exit_code == 2 and "--place-jitter-px" in negative.output
    text = runner.invoke(app, [*args, "--trials", "1", "--device", "cpu"])
    assert text.exit_code == 0 and "privileged abstraction: success 100.0%" in text.output
    both = runner.invoke(app, [*args, "--max-height", "1"])
    assert both.exit_code == 2 and "exactly one of --max-height H or --goals SET" in both.output
    none = runner.invoke(app, ["abstraction", "act", "--ckpt", str(ckpt), "--goals", "novel2"])
    assert none.exit_code == 2 and "the goal set 'novel2' has no goals" in none.output
    missing = runner.invoke(
        app, ["abstraction", "act", "--ckpt", str(tmp_path / "no.pt"), "--max-height", "1"]
    )
    assert missing.exit_code == 2 and "no.pt" in missing.output
    save_classifier(ckpt, SideViewNet(len(GRAPH), width=4), {"objects": ["t"]})
    bad = runner.invoke(app, ["abstraction", "act", "--ckpt", str(ckpt), "--max-height", "1"])
    assert bad.exit_code == 2 and "objects must be a string of letters" in bad.output
    save_classifier(ckpt, SideViewNet(len(GRAPH) + 1, width=4), {})
    wrong = runner.invoke(app, ["abstraction", "act", "--ckpt", str(ckpt), "--max-height", "1"])
    assert wrong.exit_code == 2 and f"{len(GRAPH) + 1} structures" in wrong.output
