"""Transfer runs (issue #13, part 2): a run's graph and goals from its config, a network
started from a smaller graph's checkpoint with the new inputs at zero (the same Q-maps at
step 0), exploration on novel subgoals only, and the transfer experiment at smoke scale."""

from __future__ import annotations

import io
import json
import threading
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from prometheus_client import CollectorRegistry
from typer.testing import CliRunner

from common.config import ConfigError, dump_toml, load_config
from common.episode import Observation
from common.goal_graph import AbstractState, default_graph, novel_graph
from common.goal_sets import TRANSFER_GOALS
from common.metrics import LearnerMetrics
from common.model import QNetwork
from common.run_dir import RunDir
from common.run_graph import evaluation_goals, run_graph
from common.run_secret import RunKeys
from services.actor.actor_loop import ActorLoop
from services.actor.episode_loop import PolicyInput
from services.actor.policy import Policy, novelty_exploration
from services.cli.main import app
from services.evaluation.greedy import RunEvaluator
from services.experiment.grid import load_experiment, parse_experiment
from services.experiment.progress import PlainProgress
from services.experiment.runner import plan, run_grid
from services.learner.checkpoint import read_checkpoint
from services.learner.service import LearnerService
from services.learner.transfer import (
    STATE_GOAL_INPUTS,
    init_from_checkpoint,
    input_columns,
    widen_state_goal,
)
from services.local.trainer import LocalTrainer
from services.methods import training_goals
from tests.tiny_run import TINY, train_tiny

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "experiments" / "transfer_smoke.toml"
SMOKE_BASE = "runs/transfer-smoke-base/checkpoints/latest.pt"
BASE, NOVEL = default_graph(), novel_graph("t,y")
TRANSFER = ["run.objects=t,y", "run.goal_set=transfer", "run.max_height=3"]


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    """A tiny trained run on the paper's graph; the path of its checkpoint."""
    return train_tiny(tmp_path_factory.mktemp("base"))


def _inputs(graph, n: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """``n`` random heightmaps, in-hand images and state-goal pairs over ``graph``'s
    structures (flags included), as (heightmap, in_hand, pairs)."""
    rng = np.random.default_rng(seed)
    pairs = [
        (
            AbstractState(int(rng.integers(len(graph))), bool(rng.integers(2))),
            AbstractState(int(rng.integers(len(graph))), bool(rng.integers(2))),
        )
        for _ in range(n)
    ]
    heightmap = torch.from_numpy(rng.uniform(0, 0.1, (n, 1, 90, 90)).astype(np.float32))
    in_hand = torch.from_numpy(rng.uniform(0, 0.03, (n, 1, 24, 24)).astype(np.float32))
    return heightmap, in_hand, pairs


def _encode(graph, pairs) -> torch.Tensor:
    return torch.from_numpy(np.stack([graph.encode_pair(s, g) for s, g in pairs]))


# --- the run's graph and goals -----------------------------------------------------------------


def test_objects_and_goal_set_are_validated_normalised_and_recorded() -> None:
    cfg = load_config("smoke", overrides=["run.objects=y,t", *TRANSFER[1:]])
    assert (cfg.run.objects, cfg.run.goal_set) == ("t,y", "transfer")
    assert 'objects = "t,y"' in dump_toml(cfg) and 'goal_set = "transfer"' in dump_toml(cfg)
    assert (cfg.run.init_from, cfg.policy.novelty_eps) == ("", False)
    assert run_graph(cfg) is NOVEL and run_graph(load_config("smoke")) is BASE
    with pytest.raises(ConfigError, match=r"run\.objects: unknown novel object 'x'"):
        load_config("smoke", overrides=["run.objects=t,x"])
    with pytest.raises(ConfigError, match=r"run\.goal_set: .*needs the novel object 't'"):
        load_config("smoke", overrides=["run.goal_set=transfer", "run.max_height=3"])
    with pytest.raises(ConfigError, match=r"run\.goal_set: .*more than run\.max_height \(1\)"):
        load_config("smoke", overrides=TRANSFER[:2])


def test_a_goal_set_is_what_the_run_trains_and_is_evaluated_on(tmp_path) -> None:
    cfg = load_config("smoke", overrides=TRANSFER)
    wanted = [NOVEL.index(name) for name in TRANSFER_GOALS]
    assert training_goals(NOVEL, cfg) == evaluation_goals(NOVEL, cfg) == wanted
    all_goals = replace(cfg, run=replace(cfg.run, train_goals="all_goals"))
    assert training_goals(NOVEL, all_goals) == wanted
    plain = load_config("smoke", overrides=["run.max_height=3"])
    assert training_goals(BASE, plain) == evaluation_goals(BASE, plain) == BASE.end_goals(3)
    evaluator = RunEvaluator(cfg, NOVEL, RunDir("e", tmp_path), torch.device("cpu"))
    assert evaluator.goals == wanted
    actor = ActorLoop(cfg, 0)
    try:
        assert actor.graph is NOVEL and actor.goals.goals == wanted
    finally:
        actor.close()


# --- widening ------------------------------------------------------------------------------------


def test_old_columns_land_where_the_extended_encoding_puts_them() -> None:
    columns = input_columns(BASE, NOVEL)
    assert len(columns) == 2 * BASE.state_size and len(set(columns)) == len(columns)
    _, _, pairs = _inputs(BASE, 50)
    old, new = _encode(BASE, pairs).numpy(), _encode(NOVEL, pairs).numpy()
    assert np.array_equal(new[:, columns], old)
    rest = np.setdiff1d(np.arange(2 * NOVEL.state_size), columns)
    assert not new[:, rest].any()  # an old-graph input is zero on every new column
    assert np.array_equal(input_columns(BASE, BASE), np.arange(2 * BASE.state_size))
    with pytest.raises(ValueError, match="does not extend"):
        input_columns(novel_graph("y"), NOVEL)  # y alone takes the indices t takes in t,y
    with pytest.raises(ValueError, match="does not extend"):
        input_columns(NOVEL, BASE)


def test_only_the_state_goal_inputs_depend_on_the_graph() -> None:
    small, big = QNetwork(BASE.state_size, 0.125, 0.1), QNetwork(NOVEL.state_size, 0.125, 0.1)
    a, b = small.state_dict(), big.state_dict()
    assert a.keys() == b.keys()
    assert {n for n in a if a[n].shape != b[n].shape} == set(STATE_GOAL_INPUTS)


def test_the_widened_network_has_zero_new_columns_and_the_old_q_maps() -> None:
    torch.manual_seed(0)
    old = QNetwork(BASE.state_size, 0.125, 0.1)
    # First layers on a 2^-12 grid: any order of summing a few of them is exact, so the
    # comparison below is bitwise whatever blocking the matrix product uses for its width.
    with torch.no_grad():
        for name, p in old.named_parameters():
            if name.split(".")[0] in ("goal_mlp", "hand_goal_mlp") and name.split(".")[1] == "0":
                p.copy_(torch.round(p * 4096) / 4096)
    new = QNetwork(NOVEL.state_size, 0.125, 0.1)
    new.load_state_dict(widen_state_goal(old.state_dict(), BASE, NOVEL))
    rest = np.setdiff1d(np.arange(2 * NOVEL.state_size), input_columns(BASE, NOVEL))
    for name in STATE_GOAL_INPUTS:
        wide = new.state_dict()[name]
        assert not wide[:, rest].any()
        assert torch.equal(wide[:, input_columns(BASE, NOVEL)], old.state_dict()[name])
    heightmap, in_hand, pairs = _inputs(BASE, 16)
    with torch.no_grad():
        before = old.q_maps(heightmap, in_hand, _encode(BASE, pairs))
        after = new.q_maps(heightmap, in_hand, _encode(NOVEL, pairs))
    assert torch.equal(before, after)


def test_with_any_weights_the_widened_q_maps_differ_by_rounding_only() -> None:
    torch.manual_seed(1)
    old = QNetwork(BASE.state_size, 0.125, 0.1)
    new = QNetwork(NOVEL.state_size, 0.125, 0.1)
    new.load_state_dict(widen_state_goal(old.state_dict(), BASE, NOVEL))
    heightmap, in_hand, pairs = _inputs(BASE, 8, seed=1)
    with torch.no_grad():
        before = old.q_maps(heightmap, in_hand, _encode(BASE, pairs))
        after = new.q_maps(heightmap, in_hand, _encode(NOVEL, pairs))
    torch.testing.assert_close(after, before, rtol=0, atol=1e-5)


# --- init_from ---------------------------------------------------------------------------------


def _transfer_cfg(path: Path, *more: str):
    return load_config("smoke", overrides=[*TINY, *TRANSFER, f"run.init_from={path}", *more])


def test_a_transfer_run_starts_from_the_checkpoint_and_records_it(base_run, tmp_path) -> None:
    payload = read_checkpoint(base_run)
    cfg = _transfer_cfg(base_run)
    trainer = LocalTrainer(cfg, RunDir("t", tmp_path))
    try:
        online = trainer.learner.online.state_dict()
        widened = widen_state_goal(payload["learner"]["online"], BASE, NOVEL)
        assert online.keys() == widened.keys()
        for name in online:
            assert torch.equal(online[name], widened[name]), name
        target = trainer.learner.target.state_dict()
        assert all(torch.equal(target[n], online[n]) for n in online)  # the target: a copy
        assert trainer.learner.optimizer.state_dict()["state"] == {}  # Adam starts fresh
        assert trainer.learner.updates == 0
        acting = trainer.actor.network.model.state_dict()
        assert all(torch.equal(acting[n], online[n]) for n in online)  # actor 0 acts with it
    finally:
        trainer.close()
    events = [r for r in RunDir("t", tmp_path).read_metrics() if r.get("event") == "init_from"]
    assert len(events) == 1
    event = events[0]
    assert event["path"] == str(base_run) and event["objects"] == ""
    assert event["weights_version"] == payload["extra"]["weights_version"] >= 0
    assert event["updates"] == payload["learner"]["updates"] > 0
    assert event["state_size"] == [BASE.state_size, NOVEL.state_size]
    saved = load_config(None, RunDir("t", tmp_path).config)
    assert (saved.run.objects, saved.run.init_from) == ("t,y", str(base_run))


def test_the_learner_service_starts_where_the_trainer_starts(base_run, tmp_path) -> None:
    cfg = _transfer_cfg(base_run, "run.name=svc")
    service = LearnerService(
        cfg,
        RunDir("svc", tmp_path / "cluster"),
        NOVEL,
        LearnerMetrics(CollectorRegistry()),
        torch.device("cpu"),
        key=RunKeys.generate("svc"),
    )
    trainer = LocalTrainer(cfg, RunDir("svc", tmp_path / "local"))
    try:
        ours, theirs = service.learner.online.state_dict(), trainer.learner.online.state_dict()
        assert all(torch.equal(ours[n], theirs[n]) for n in ours)
    finally:
        trainer.close()
    cluster, local = (RunDir("svc", tmp_path / r).read_metrics() for r in ("cluster", "local"))
    assert [e["event"] for e in cluster] == ["precision", "init_from"]
    assert [e["event"] for e in local] == ["precision", "init_from"]


@pytest.mark.parametrize(
    ("sets", "message"),
    [
        (["model.width=0.25"], "checkpoint model.width 0.125 does not match this run's 0.25"),
        (["model.heightmap_max_m=0.16"], "model.heightmap_max_m 0.1 does not match"),
    ],
)
def test_a_checkpoint_of_another_network_is_refused(base_run, sets, message) -> None:
    cfg = load_config("smoke", overrides=[*TINY, *TRANSFER, *sets])
    network = QNetwork.from_config(NOVEL.state_size, cfg.model)
    with pytest.raises(ValueError, match=message):
        init_from_checkpoint(network, base_run, cfg, NOVEL)


def _rewrite(base_run: Path, name: str, objects: str, state_size: int, online=None) -> Path:
    """The base checkpoint claiming the graph with ``objects`` and ``state_size``."""
    payload = read_checkpoint(base_run)
    if online is not None:
        payload["learner"]["online"] = online
    payload["extra"]["config"]["run"]["objects"] = objects
    payload["extra"]["state_size"] = state_size
    path = base_run.with_name(name)
    torch.save(payload, path)
    return path


def test_a_checkpoint_of_another_layout_is_refused(base_run) -> None:
    cfg = _transfer_cfg(base_run)
    network = QNetwork.from_config(NOVEL.state_size, cfg.model)
    only_y = novel_graph("y")  # its new structures take the indices t's take in t,y
    online = widen_state_goal(read_checkpoint(base_run)["learner"]["online"], BASE, only_y)
    path = _rewrite(base_run, "y.pt", "y", only_y.state_size, online)
    with pytest.raises(ValueError, match="graph does not fit this run: .*does not extend"):
        init_from_checkpoint(network, path, cfg, NOVEL)
    path = _rewrite(base_run, "lies.pt", "", NOVEL.state_size)
    with pytest.raises(ValueError, match="state size 1333 is not its graph's 157"):
        init_from_checkpoint(network, path, cfg, NOVEL)
    bigger = QNetwork.from_config(NOVEL.state_size, cfg.model).state_dict()
    path = _rewrite(base_run, "t,y.pt", "t,y", NOVEL.state_size, bigger)
    base_cfg = load_config("smoke", overrides=TINY)
    small = QNetwork.from_config(BASE.state_size, base_cfg.model)
    with pytest.raises(ValueError, match="does not extend"):
        init_from_checkpoint(small, path, base_cfg, BASE)  # no narrowing


def test_the_cli_refuses_a_bad_init_from(base_run, tmp_path) -> None:
    runner = CliRunner()
    both = ["train", "--run", "x", "--root", str(tmp_path), "--resume", "--init-from", "a.pt"]
    result = runner.invoke(app, both)
    assert result.exit_code == 2 and "starts a fresh run" in result.stderr
    missing = tmp_path / "none.pt"
    args = ["--root", str(tmp_path), "--preset", "smoke", "--init-from", str(missing)]
    for cmd in (["train", "--run", "x"], ["up", "--run", "y", "--no-tui"]):
        result = runner.invoke(app, [*cmd, *args, "--set", "model.heightmap_max_m=0.1"])
        assert result.exit_code == 2, result.stderr
        assert f"no gspl checkpoint at {missing}" in result.stderr
    assert not (tmp_path / "y" / "cluster.json").exists()  # nothing was started
    wide = ["up", "--run", "z", *args[:-1], str(base_run), "--set", "model.width=0.25"]
    result = runner.invoke(app, [*wide, "--set", "model.heightmap_max_m=0.1"])
    assert result.exit_code == 2 and "model.width" in result.stderr


# --- exploration on novel subgoals -----------------------------------------------------------


def _policy_inputs(goals: list[int]) -> list[PolicyInput]:
    obs = Observation(np.zeros((90, 90), np.float32), np.zeros((24, 24), np.float32), False)
    return [PolicyInput(obs, AbstractState(NOVEL.root), g) for g in goals]


def test_novelty_eps_explores_on_novel_subgoals_and_is_greedy_elsewhere() -> None:
    plain, novel = NOVEL.index("c__"), NOVEL.index("t__")
    assert novelty_exploration(NOVEL, _policy_inputs([plain, novel, plain]), 0.7) == [
        None,
        0.7,
        None,
    ]
    torch.manual_seed(0)
    policy = Policy.of_network(QNetwork(NOVEL.state_size, 0.125, 0.1), NOVEL)
    inputs = _policy_inputs([plain] * 30 + [novel] * 30)
    maps = policy.actions.q_maps(
        [p.observation for p in inputs], [p.state for p in inputs], [p.goal for p in inputs]
    )
    argmax = [np.unravel_index(int(np.argmax(q)), q.shape) for q in maps]
    pixels = policy.choose(
        inputs, novelty_exploration(NOVEL, inputs, 1.0), np.random.default_rng(0)
    )
    assert all(pixels[i] == argmax[i] for i in range(30))  # greedy: the argmax
    assert sum(pixels[i] != argmax[i] for i in range(30, 60)) >= 25  # eps 1: noise 0.5
    with pytest.raises(ValueError, match="one eps per observation"):
        policy.choose(inputs, [1.0], np.random.default_rng(0))


@pytest.mark.parametrize("novelty", [False, True])
def test_the_actor_loop_applies_novelty_eps(novelty, monkeypatch) -> None:
    sets = [*TINY, *TRANSFER, f"policy.novelty_eps={novelty}"]
    actor = ActorLoop(load_config("smoke", overrides=sets), 0)
    try:
        seen = []
        monkeypatch.setattr(actor.policy, "choose", lambda inputs, eps, rng: seen.append(eps))
        inputs = _policy_inputs([NOVEL.index("c_c"), NOVEL.index("c_c,_b_,t__")])
        actor._choose(inputs)
        eps = actor.epsilon()
        assert seen == [[None, eps] if novelty else eps]
    finally:
        actor.close()


# --- the experiment at smoke scale ---------------------------------------------------------------


def test_the_transfer_experiment_runs_at_smoke_scale(base_run, tmp_path) -> None:
    text = SMOKE.read_text()
    assert text.count(SMOKE_BASE) == 2
    doc = tomllib.loads(text.replace(SMOKE_BASE, str(base_run)))
    exp = parse_experiment(doc, SMOKE)
    names = ["ours-h3-s0-scratch", "ours-h3-s0-pretrained", "ours-h3-s0-pretrained-novelty-eps"]
    assert [c.name for c in exp.cells] == names
    full = tomllib.loads((ROOT / "experiments" / "transfer.toml").read_text())
    assert (full["preset"], full["seeds"], full["env_steps"]) == ("paper", [0, 1, 2, 3], 50_000)
    assert {"run.objects=t,y", "run.goal_set=transfer"} <= set(full["overrides"])
    root = tmp_path / "runs"
    outcomes = run_grid(
        exp, root, plan(exp, root), PlainProgress("t", 3, 144, io.StringIO()), threading.Event()
    )
    assert [o.status for o in outcomes] == ["ran"] * 3
    for outcome in outcomes:
        folder = root / "transfer_smoke" / outcome.cell
        assert outcome.summary["env_steps"] >= 48
        assert set(outcome.summary["eval/per_goal"]) == set(TRANSFER_GOALS)
        records = [json.loads(line) for line in (folder / "metrics.jsonl").open()]
        inits = [r for r in records if r.get("event") == "init_from"]
        assert len(inits) == (0 if outcome.cell.endswith("scratch") else 1)
        saved = load_config(None, folder / "config.toml")
        assert saved.policy.novelty_eps == outcome.cell.endswith("novelty-eps")


def test_the_lambda1_transfer_experiment_starts_its_pretrained_cell_from_the_h1_run() -> None:
    exp = load_experiment(ROOT / "experiments" / "transfer_lambda1.toml")
    assert [c.name for c in exp.cells] == ["ours-h1-s0-pretrained", "ours-h1-s0-scratch"]
    for cell in exp.cells:
        graph = run_graph(cell.cfg)
        goals = {graph.name(g) for g in evaluation_goals(graph, cell.cfg)}
        assert goals == {"t_t", "y_y"} and cell.cfg.model.heightmap_max_m == 0.04
        pretrained = not cell.name.endswith("scratch")
        assert cell.cfg.run.init_from == ("runs/h1-s0/checkpoints/latest.pt" if pretrained else "")
        assert not cell.cfg.policy.novelty_eps


def test_the_novelty_experiment_starts_both_cells_from_the_lambda2_run() -> None:
    exp = load_experiment(ROOT / "experiments" / "transfer_novelty_lambda2.toml")
    names = [f"ours-h2-s{s}-{v}" for s in range(4) for v in ("novelty_eps", "eps_everywhere")]
    assert [c.name for c in exp.cells] == names
    for cell in exp.cells:
        graph = run_graph(cell.cfg)
        goals = [graph.name(g) for g in evaluation_goals(graph, cell.cfg)]
        assert sorted(goals) == ["_b_,t_t", "_b_,y_y"]
        assert cell.cfg.model.heightmap_max_m == pytest.approx(0.07)
        assert cell.cfg.run.init_from == "runs/l2-ours-s0/checkpoints/latest.pt"
        assert cell.cfg.policy.novelty_eps == cell.name.endswith("novelty_eps")
        # the brick base is known: novelty_eps explores on the novel layers only
        assert [graph.is_novel(graph.index(n)) for n in ("_b_", "_b_,t__", "_b_,y_y")] == [
            False,
            True,
            True,
        ]
