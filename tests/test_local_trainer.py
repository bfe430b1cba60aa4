"""The single-process trainer end to end on the real simulator: it learns, checkpoints,
resumes where it stopped, and `gspl eval` reads its checkpoint."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from common.config import load_config
from services.cli.main import app
from services.learner.run_dir import RunDir
from services.local.trainer import LocalTrainer

TINY = [
    "run.env_steps=48",
    "learner.learning_starts=16",
    "learner.target_update_period=5",
    "learner.updates_per_env_step=0.25",
    "learner.batch_size=4",
    "model.width=0.125",
    "env.num_envs=2",
    "run.torch_threads=1",
]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    cfg = load_config("smoke", overrides=TINY)
    trainer = LocalTrainer(cfg, RunDir("t", root))
    try:
        last = trainer.train()
    finally:
        trainer.close()
    return root, cfg, last


def test_training_writes_metrics_checkpoint_and_replay(trained):
    root, cfg, last = trained
    run = RunDir("t", root)
    assert last["env_steps"] >= 48 and last["updates"] > 0
    assert last["losses/td_loss"] is not None
    records = run.read_metrics()
    assert records[-1]["env_steps"] == last["env_steps"]
    assert run.latest_checkpoint.exists() and run.config.exists()
    assert set(last["goals/attempts"]) <= {"c_c", "_b_", "_r_"}
    assert sum(last["goals/attempts"].values()) == last["episodes"]
    assert set(last["subgoals/attempts"]) <= {"c__", "c_c", "_b_", "_r_"}
    assert sum(last["subgoals/attempts"].values()) >= last["episodes"]
    for name, won in last["subgoals/successes"].items():
        assert 0 <= won <= last["subgoals/attempts"][name]


def test_resume_carries_on_counters_replay_and_updates(trained):
    root, cfg, last = trained
    resumed = load_config(None, RunDir("t", root).config, ["run.env_steps=72"])
    trainer = LocalTrainer(resumed, RunDir("t", root), resume=True)
    try:
        assert trainer.counters.env_steps == last["env_steps"]
        assert trainer.learner.updates == last["updates"]
        assert len(trainer.store) == last["episodes"]
        assert trainer.counters.goal_attempts == last["goals/attempts"]
        assert trainer.counters.subgoal_successes == last["subgoals/successes"]
        after = trainer.train()
    finally:
        trainer.close()
    assert after["env_steps"] >= 72
    assert sum(after["goals/attempts"].values()) == after["episodes"]
    assert after["updates"] > last["updates"]
    assert after["episodes"] > last["episodes"]


def test_eval_cli_reads_the_checkpoint_and_writes_reports(trained, tmp_path):
    root, _, _ = trained
    ckpt = RunDir("t", root).latest_checkpoint
    result = CliRunner().invoke(
        app,
        [
            "eval",
            "--checkpoint",
            str(ckpt),
            "--goals",
            "_b_;_r_",
            "--trials",
            "2",
            "--json",
            "--envs",
            "1",
            "--out",
            str(tmp_path),
        ],
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert [g["name"] for g in doc["per_goal"]] == ["_b_", "_r_"]
    assert all(g["trials"] == 2 for g in doc["per_goal"])
    assert (tmp_path / "eval.json").exists()
    assert "| *Success* |" in (tmp_path / "eval.md").read_text()


def test_eval_cli_rejects_bad_arguments(trained):
    root, _, _ = trained
    ckpt = str(RunDir("t", root).latest_checkpoint)
    both = CliRunner().invoke(
        app, ["eval", "--checkpoint", ckpt, "--goals", "all", "--max-height", "1"]
    )
    assert both.exit_code == 2 and "exactly one" in both.stderr
    bad = CliRunner().invoke(app, ["eval", "--checkpoint", ckpt, "--goals", "c_c,_x_"])
    assert bad.exit_code == 2 and "unknown layer" in bad.stderr


def test_prioritized_replay_trains_and_moves_priorities(tmp_path):
    cfg = load_config("smoke", overrides=[*TINY, "replay.priority_exponent=0.6"])
    trainer = LocalTrainer(cfg, RunDir("per", tmp_path))
    try:
        last = trainer.train()
        priorities = trainer.store.priorities
        assert priorities is not None and last["updates"] > 0
        assert np.isfinite(last["losses/td_loss"])
        episodes = trainer.store.episodes()  # slot order while the store is not full
        assert len(episodes) < trainer.store.capacity
        stored = [(s, t) for s, e in enumerate(episodes) for t in range(e.num_steps)]
        chances = {round(priorities.probability(s, t), 9) for s, t in stored}
        assert len(chances) > 1  # sampled steps left the shared top priority
    finally:
        trainer.close()
