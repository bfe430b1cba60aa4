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
from common.goal_graph import default_graph
from services.abstraction.agent_collect import AgentCollectOptions, collect_from_agent
from services.abstraction.dataset import IMAGE_MAX_M, load_pairs
from services.abstraction.train import fingerprint, trained_on
from services.actor.episode_loop import PolicyInput
from services.actor.evaluate import evaluate
from services.blocks.env import BlockEnv
from services.blocks.oracle import Oracle, build_plan
from services.cli.main import app
from services.methods import acting_rule
from tests.tiny_run import train_tiny

GRAPH = default_graph()
HM_MAX = 0.04  # heightmap range of Λ1


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


class _SeenEnv(BlockEnv):
    """A simulator that notes which env returned each observation, so the oracle below can
    act for several envs stepped in turn."""

    owner: dict[int, BlockEnv] = {}

    def reset(self, goal: int):
        obs = super().reset(goal)
        self.owner[id(obs)] = self
        return obs

    def step(self, px: int, py: int):
        obs = super().step(px, py)
        self.owner[id(obs)] = self
        return obs


def _oracle_round(envs, goals) -> None:
    """One episode per goal, the scripted oracle acting as the agent in every env."""

    def choose(inputs: list[PolicyInput]) -> list[tuple[int, int]]:
        pixels = []
        for p in inputs:
            bot = Oracle(_SeenEnv.owner[id(p.observation)])
            target = build_plan(GRAPH, p.goal)[-1]
            held = p.observation.holding
            pixels.append(bot.place_pixel(target) if held else bot.pick_pixel(target.kind))
        return pixels

    evaluate(envs, GRAPH, goals, 1, choose, acting_rule("ours"), heightmap_max_m=HM_MAX)


FRAMES = {"c__": 3, "c_c": 5, "_b_": 3, "_r_": 3}  # of an oracle episode: reset + actions


def _collect(out: Path, pairs: int, num_envs: int):
    options = AgentCollectOptions(
        "oracle", max_height=1, seed=3, num_envs=num_envs, side_supersample=1
    )
    rounds: list[list[str]] = []

    def run_round(envs, goals) -> None:
        rounds.append([GRAPH.name(g) for g in goals])
        _oracle_round(envs, goals)

    def make_env(i: int) -> BlockEnv:
        return _SeenEnv(GRAPH, seed=i, reset_yaw_noise=options.yaw_noise_rad)

    manifest = collect_from_agent(out, GRAPH, pairs, options, make_env, run_round, 8)
    pairs_back, stored, _ = load_pairs(out)
    return manifest, stored, pairs_back, rounds


def test_every_episode_is_a_scene_recorded_at_reset_and_after_every_action(tmp_path) -> None:
    manifest, stored, pairs, rounds = _collect(tmp_path / "d", 20, num_envs=1)
    # 14 frames a round: the second round stops at the 20th pair, inside its second episode.
    assert sorted(rounds[0]) == sorted(FRAMES) and len(rounds) == 2
    assert rounds[0] != rounds[1]  # each round in its own seeded order
    assert len(pairs) == manifest["pairs"] == 20 and stored["chunks"][-1]["pairs"] == 4
    lengths = [FRAMES[name] for round_ in rounds for name in round_][:6]
    assert np.bincount(pairs.scenes).tolist() == [*lengths[:5], 20 - sum(lengths[:5])]
    assert manifest["source"] == "agent" and manifest["checkpoint"] == "oracle"
    assert manifest["scenes"] == 6 and manifest["goals"] == 4
    starts = np.flatnonzero(np.diff(pairs.scenes, prepend=-1))
    assert (pairs.structures[starts] == GRAPH.root).all() and not pairs.flags.any()
    c_c = [GRAPH.name(int(s)) for s in pairs.structures[pairs.scenes == rounds[0].index("c_c")]]
    assert c_c == ["___", "___", "c__", "c__", "c_c"]
    assert not np.isnan(pairs.margins).any()  # recorded (inf where no test ran)
    with BlockEnv(GRAPH, seed=0, reset_yaw_noise=0.05) as env:
        env.reset(GRAPH.index(rounds[0][0]))  # the first scene's reset, rendered again
        assert np.array_equal(pairs.images[0], quantize(env.side_view(1), IMAGE_MAX_M))


def test_scenes_of_envs_stepped_in_turn_stay_apart(tmp_path) -> None:
    manifest, _, pairs, rounds = _collect(tmp_path / "d", 28, num_envs=3)  # two whole rounds
    assert len(rounds) == 2 and manifest["scenes"] == 8 == len(np.unique(pairs.scenes))
    # Each scene is one whole oracle build in the order of its states, whichever env ran it.
    builds = sorted(
        tuple(GRAPH.name(int(s)) for s in pairs.structures[pairs.scenes == k]) for k in range(8)
    )
    whole = [
        ("___", "___", "_b_"),
        ("___", "___", "_r_"),
        ("___", "___", "c__"),
        ("___", "___", "c__", "c__", "c_c"),
    ]
    assert builds == sorted(whole * 2)


def test_bad_agent_options_are_refused() -> None:
    with pytest.raises(ValueError, match=r"policy must be one of greedy\|final, got"):
        AgentCollectOptions("c.pt", policy="argmax")
    with pytest.raises(ValueError, match="num_envs must be in 1..64"):
        AgentCollectOptions("c.pt", num_envs=0)
    with pytest.raises(ValueError, match="max_height must be in 1..5"):
        AgentCollectOptions("c.pt", max_height=0)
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
        (["--agent-policy", "argmax"], "policy must be one of greedy|final"),
        (["--envs", "65"], "num_envs must be in 1..64"),
    ],
)
def test_the_cli_refuses_an_agent_it_cannot_use_before_any_work(
    agent: Path, tmp_path: Path, extra: list[str], message: str
) -> None:
    data = tmp_path / "d"
    args = ["abstraction", "collect", "--out", str(data), "--pairs", "5", "--agent", str(agent)]
    result = CliRunner().invoke(app, [*args, "--device", "cpu", *extra])
    assert result.exit_code == 2 and message in result.output, result.output
    assert not data.exists()


def test_the_cli_names_a_missing_agent_and_agent_options_without_one(tmp_path: Path) -> None:
    args = ["abstraction", "collect", "--out", str(tmp_path / "d"), "--pairs", "5"]
    result = CliRunner().invoke(app, [*args, "--agent", str(tmp_path / "none.pt")])
    assert result.exit_code == 2 and "none.pt" in result.output
    result = CliRunner().invoke(app, [*args, "--agent-policy", "greedy"])
    assert result.exit_code == 2 and "are for collecting from an --agent" in result.output
    assert not (tmp_path / "d").exists()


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
    assert doc["success_by_height"]["1"]["goals"] == 3
    assert sum(r["readings"] for r in doc["agreement_by_height"].values()) == acting["readings"]
    assert doc["misread_total"] == acting["readings"] - acting["agreed"]
    result = runner.invoke(app, [*args, *more, "--abstraction", f"learnt:{classifier}"])
    assert result.exit_code == 2 and "must be privileged or learned:CKPT" in result.output


def test_a_data_set_is_told_apart_by_its_source() -> None:
    base = {"graph": "paper", "seed": 1, "pairs": 10, "scenes": 3, "max_height": 1}
    agent = {**base, "source": "agent", "checkpoint": "a.pt", "policy": "final"}
    assert fingerprint(base) == {**base}  # a manifest from before sources: as recorded then
    assert fingerprint(agent) != fingerprint({**base, "source": "scripted"})
    assert fingerprint(agent) != fingerprint({**agent, "policy": "greedy"})
    assert trained_on(fingerprint(agent), agent) and not trained_on(fingerprint(agent), base)
    assert trained_on(base, {**base, "source": "scripted"})  # recorded before sources
    assert not trained_on(base, {**base, "seed": 2}) and not trained_on({"seed": 1}, base)
