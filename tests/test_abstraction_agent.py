"""Collecting classifier pairs from an agent's own episodes (the paper's data source): every
scene is one episode of the evaluation loop, recorded at reset and after every action, and
the CLI takes a trainer checkpoint as the agent, refusing one it cannot use before any work."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.episode import quantize
from common.goal_graph import AbstractState, default_graph
from services.abstraction.agent_collect import AgentCollectOptions, collect_from_agent
from services.abstraction.dataset import IMAGE_MAX_M, MANIFEST, load_pairs
from services.actor.env import BlockEnv
from services.actor.episode_loop import PolicyInput
from services.actor.evaluate import evaluate
from services.actor.oracle import Oracle, build_plan
from services.cli.main import app
from services.methods import acting_rule
from tests.tiny_run import train_tiny

GRAPH = default_graph()
HM_MAX = 0.04  # heightmap range of Λ1


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _oracle_round(envs, goals) -> None:
    """One episode per goal on the single env, the scripted oracle acting as the agent."""
    (env,) = envs
    bot = Oracle(env.env)

    def choose(inputs: list[PolicyInput]) -> list[tuple[int, int]]:
        (p,) = inputs
        target = build_plan(GRAPH, p.goal)[-1]
        if p.observation.holding:
            return [bot.place_pixel(target)]
        return [bot.pick_pixel(target.kind) or (0, 0)]

    evaluate(envs, GRAPH, goals, 1, choose, acting_rule("ours"), heightmap_max_m=HM_MAX)


def test_every_episode_is_a_scene_recorded_at_reset_and_after_every_action(tmp_path) -> None:
    options = AgentCollectOptions("oracle", max_height=1, seed=3, num_envs=1, side_supersample=1)
    rounds = []

    def run_round(envs, goals) -> None:
        rounds.append(list(goals))
        _oracle_round(envs, goals)

    def make_env(i: int) -> BlockEnv:
        return BlockEnv(GRAPH, seed=i, reset_yaw_noise=options.yaw_noise_rad)

    manifest = collect_from_agent(tmp_path / "d", GRAPH, 20, options, make_env, run_round, 8)
    pairs, stored, _ = load_pairs(tmp_path / "d")
    # Λ1's goals c__, c_c, _b_, _r_ take 2, 4, 2 and 2 actions: 14 frames a round, so the
    # second round stops after 6 more, 3 of them c_c's.
    assert [GRAPH.name(g) for g in rounds[0]] == ["c__", "c_c", "_b_", "_r_"] and len(rounds) == 2
    assert len(pairs) == manifest["pairs"] == 20 and stored["chunks"][-1]["pairs"] == 4
    assert np.bincount(pairs.scenes).tolist() == [3, 5, 3, 3, 3, 3]
    assert manifest["source"] == "agent" and manifest["checkpoint"] == "oracle"
    assert manifest["scenes"] == 6 and manifest["goals"] == 4
    starts = np.flatnonzero(np.diff(pairs.scenes, prepend=-1))
    assert (pairs.structures[starts] == GRAPH.root).all() and not pairs.flags.any()
    names = [GRAPH.name(int(s)) for s in pairs.structures[pairs.scenes == 1]]
    assert names == ["___", "___", "c__", "c__", "c_c"]
    assert not np.isnan(pairs.margins).any()  # recorded (inf where no test ran)
    with BlockEnv(GRAPH, seed=0, reset_yaw_noise=options.yaw_noise_rad) as env:
        env.reset(rounds[0][0])  # the first scene's reset, rendered again
        assert env.abstract_state() == AbstractState(GRAPH.root, False)
        assert np.array_equal(pairs.images[0], quantize(env.side_view(1), IMAGE_MAX_M))


def test_bad_agent_options_are_refused() -> None:
    with pytest.raises(ValueError, match="policy must be one of greedy, final"):
        AgentCollectOptions("c.pt", policy="argmax")
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        AgentCollectOptions("c.pt", num_envs=0)
    with pytest.raises(ValueError, match="side_supersample must be an integer in 1..16"):
        AgentCollectOptions("c.pt", side_supersample=17)


@pytest.fixture(scope="module")
def agent(tmp_path_factory) -> Path:
    return train_tiny(tmp_path_factory.mktemp("agent"))


def test_the_cli_collects_a_checkpoints_episodes(agent: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    data = tmp_path / "d"
    args = ["abstraction", "collect", "--out", str(data), "--pairs", "30", "--max-height", "1"]
    more = ["--agent", str(agent), "--envs", "2", "--device", "cpu", "--side-supersample", "1"]
    result = runner.invoke(app, [*args, *more])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output.strip().splitlines()[-1])
    assert summary["pairs"] == 30 and summary["source"] == "agent"
    assert summary["policy"] == "final" and summary["checkpoint"] == str(agent)
    pairs, _, _ = load_pairs(data)
    assert len(pairs) == 30 and summary["scenes"] == len(np.unique(pairs.scenes)) >= 2


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--max-height", "5"], "the heightmap range is 0..0.1 m"),
        (["--wrong-place-prob", "0.1"], "are for scripted builds, not --agent"),
        (["--agent-policy", "argmax"], "policy must be one of greedy, final"),
    ],
)
def test_the_cli_refuses_an_agent_it_cannot_use_before_any_work(
    agent: Path, tmp_path: Path, extra: list[str], message: str
) -> None:
    data = tmp_path / "d"
    args = ["abstraction", "collect", "--out", str(data), "--pairs", "5", "--agent", str(agent)]
    result = CliRunner().invoke(app, [*args, "--device", "cpu", *extra])
    assert result.exit_code == 2 and message in result.output, result.output
    assert not (data / MANIFEST).exists()


def test_the_cli_names_a_missing_agent(tmp_path: Path) -> None:
    args = ["abstraction", "collect", "--out", str(tmp_path / "d"), "--pairs", "5"]
    result = CliRunner().invoke(app, [*args, "--agent", str(tmp_path / "none.pt")])
    assert result.exit_code == 2 and "none.pt" in result.output


def test_the_agent_acts_with_a_classifier_of_its_own_episodes(agent: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    data, classifier, out = tmp_path / "d", tmp_path / "c.pt", tmp_path / "eval"
    args = ["abstraction", "collect", "--out", str(data), "--pairs", "40", "--max-height", "1"]
    result = runner.invoke(app, [*args, "--agent", str(agent), "--device", "cpu"])
    assert result.exit_code == 0, result.output
    args = ["abstraction", "train", "--data", str(data), "--out", str(classifier), "--epochs", "1"]
    result = runner.invoke(app, [*args, "--width", "4", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    args = ["eval", "--checkpoint", str(agent), "--max-height", "1", "--trials", "1"]
    more = ["--envs", "1", "--device", "cpu", "--out", str(out), "--json"]
    result = runner.invoke(app, [*args, *more, "--abstraction", f"learned:{classifier}"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output.strip().splitlines()[-1])
    assert doc["checkpoint"] == str(agent) and doc["trials"] == 1 and doc["classifier"]
    acting = doc["learned"]["acting"]
    assert acting["episodes"] == doc["learned"]["summary"]["goals"] == 3  # Λ1's end goals
    assert acting["readings"] >= 3 and 0 <= acting["agreed"] <= acting["readings"]
    assert json.loads((out / "comparison.json").read_text())["drop"] == doc["drop"]
    result = runner.invoke(app, [*args, *more, "--abstraction", f"learnt:{classifier}"])
    assert result.exit_code == 2 and "must be privileged or learned:CKPT" in result.output
