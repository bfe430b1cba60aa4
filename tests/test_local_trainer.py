"""The single-process trainer end to end on the real simulator: it learns at the configured
ratio, checkpoints, evaluates, resumes where it stopped, is actor 0 of the cluster, and
`gspl eval` reads its checkpoint."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.config import load_config
from common.run_dir import RunDir
from common.wire import WeightsMessage
from services.actor.actor_loop import ActorLoop
from services.cli.main import app
from services.learner.checkpoint import read_checkpoint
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
        summary = trainer.train()
    finally:
        trainer.close()
    return root, cfg, summary


def _last_record(run: RunDir) -> dict:
    return [r for r in run.read_metrics() if "event" not in r][-1]


def test_training_writes_metrics_checkpoint_eval_and_summary(trained):
    root, cfg, summary = trained
    run = RunDir("t", root)
    last = _last_record(run)
    assert summary["env_steps"] == last["env_steps"] >= 48
    assert summary["updates"] == last["updates"] > 0
    assert last["losses/td_loss"] is not None
    assert run.latest_checkpoint.exists() and run.config.exists()
    assert json.loads(run.finished.read_text()) == summary
    assert set(summary["eval/per_goal"]) == {"c_c", "_b_", "_r_"}
    assert (run.path / "eval" / "eval.json").exists()
    assert set(last["goals/attempts"]) <= {"c_c", "_b_", "_r_"}
    assert sum(last["goals/attempts"].values()) == last["episodes"]
    assert set(last["subgoals/attempts"]) <= {"c__", "c_c", "_b_", "_r_"}
    assert sum(last["subgoals/attempts"].values()) >= last["episodes"]
    for name, won in last["subgoals/successes"].items():
        assert 0 <= won <= last["subgoals/attempts"][name]


def test_the_update_ratio_is_the_configured_one(trained):
    """0.25 updates per env step beyond learning_starts, to within one batch."""
    _, cfg, summary = trained
    beyond = summary["env_steps"] - cfg.learner.learning_starts
    assert abs(summary["updates"] - 0.25 * beyond) <= 1


def test_resume_carries_on_totals_replay_and_updates(trained):
    root, cfg, summary = trained
    resumed = load_config(None, RunDir("t", root).config, ["run.env_steps=72"])
    trainer = LocalTrainer(resumed, RunDir("t", root), resume=True)
    try:
        assert trainer.status().env_steps == summary["env_steps"]
        assert trainer.status().episodes == summary["episodes"]
        assert trainer.learner.updates == summary["updates"]
        assert len(trainer.replay.store) == summary["episodes"]
        assert trainer.actor.run_steps() == summary["env_steps"]
        after = trainer.train()
    finally:
        trainer.close()
    last = _last_record(RunDir("t", root))
    assert after["env_steps"] >= 72
    assert sum(last["goals/attempts"].values()) == after["episodes"]
    assert after["updates"] > summary["updates"]
    assert after["episodes"] > summary["episodes"]


def test_actor_zero_draws_the_same_goals_and_resets_in_both_runners(tmp_path):
    """``gspl train`` is actor 0 of the cluster: the same end goals and spawn layouts (and,
    with the same weights, the same episodes) as ``gspl actor --id 0`` of the same seed."""
    cfg = load_config("smoke", overrides=[*TINY, "run.seed=5"])
    trainer = LocalTrainer(cfg, RunDir("same", tmp_path))
    actor = ActorLoop(cfg, actor_id=0)
    try:
        actor.load(WeightsMessage.from_state_dict(trainer.learner.online.state_dict(), 0, 0))
        ours = [f.message.episode for _ in range(6) for f in trainer.actor.step()[1]]
        theirs = [f.message.episode for _ in range(6) for f in actor.step()[1]]
    finally:
        trainer.close()
        actor.close()
    assert len(ours) == len(theirs) > 0
    for a, b in zip(ours, theirs, strict=True):
        assert a.end_goal == b.end_goal
        assert np.array_equal(a.heightmaps, b.heightmaps)
        assert np.array_equal(a.actions, b.actions)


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


def test_eval_cli_takes_the_evaluation_policy(trained, tmp_path):
    root, _, _ = trained
    ckpt = str(RunDir("t", root).latest_checkpoint)
    args = ["eval", "--checkpoint", ckpt, "--goals", "_b_", "--trials", "1", "--envs", "1"]
    final = CliRunner().invoke(app, [*args, "--json", "--policy", "final", "--out", str(tmp_path)])
    assert final.exit_code == 0, final.output
    assert json.loads(final.stdout)["policy"] == "final"
    bad = CliRunner().invoke(app, [*args, "--policy", "noisy", "--out", str(tmp_path)])
    assert bad.exit_code == 2 and "--policy must be one of greedy|final" in bad.stderr


def test_the_checkpoint_records_the_heightmap_range(trained):
    root, cfg, _ = trained
    extra = read_checkpoint(RunDir("t", root).latest_checkpoint)["extra"]
    assert cfg.run.max_height == 1
    assert extra["config"]["model"]["heightmap_max_m"] == pytest.approx(0.04)


def test_eval_refuses_goals_taller_than_the_heightmap_range(trained):
    root, _, _ = trained
    ckpt = str(RunDir("t", root).latest_checkpoint)
    result = CliRunner().invoke(app, ["eval", "--checkpoint", ckpt, "--goals", "c_c,_b_"])
    assert result.exit_code == 2
    assert "heightmap range is 0..0.04 m" in result.stderr and "need 0..0.07 m" in result.stderr


def test_eval_refuses_a_checkpoint_without_a_recorded_range(trained, tmp_path):
    root, _, _ = trained
    payload = read_checkpoint(RunDir("t", root).latest_checkpoint)
    del payload["extra"]["config"]["model"]["heightmap_max_m"]
    old = tmp_path / "old.pt"
    torch.save(payload, old)
    result = CliRunner().invoke(app, ["eval", "--checkpoint", str(old), "--max-height", "1"])
    assert result.exit_code == 2 and "records no model.heightmap_max_m" in result.stderr


def test_resume_refuses_another_heightmap_range(trained, tmp_path):
    root, cfg, _ = trained
    shutil.copytree(root / "t", tmp_path / "t")
    other = replace(cfg, model=replace(cfg.model, heightmap_max_m=0.05))
    with pytest.raises(ValueError, match="heightmap_max_m 0.04 does not match"):
        LocalTrainer(other, RunDir("t", tmp_path), resume=True)


def test_train_prints_a_plain_progress_line_when_stderr_is_not_a_terminal(tmp_path, monkeypatch):
    from services.cli import train_progress

    monkeypatch.setattr(train_progress, "PLAIN_EVERY_S", 0.0)  # a line every round
    sets = [arg for override in TINY for arg in ("--set", override)]
    result = CliRunner().invoke(
        app, ["train", "--preset", "smoke", "--run", "p", "--root", str(tmp_path), *sets]
    )
    assert result.exit_code == 0, result.stderr
    lines = result.stderr.splitlines()
    assert any(line.startswith("gspl train p: precision ") for line in lines)
    steps = [int(line.split(" env ")[1].split("/")[0]) for line in lines if "/48 steps," in line]
    assert len(steps) >= 10 and steps == sorted(steps) and steps[-1] >= 40
