"""Both runners build their learner with one builder (``services.learner.agent``) and write
one checkpoint layout: a checkpoint of either runner loads in `gspl eval` and resumes in the
other runner with its update count, weights version and weights."""

from __future__ import annotations

import torch
from prometheus_client import CollectorRegistry
from typer.testing import CliRunner

from common.config import load_config
from common.metrics import LearnerMetrics
from common.run_dir import RunDir
from common.run_graph import run_graph
from common.run_secret import RunKeys
from services.cli.main import app
from services.evaluation.greedy import policy_from_checkpoint
from services.learner.checkpoint import read_checkpoint
from services.learner.service import LearnerService
from services.local.trainer import LocalTrainer

SETS = [
    "run.name=share",
    "run.env_steps=40",
    "learner.learning_starts=16",
    "learner.updates_per_env_step=0.25",
    "learner.batch_size=4",
    "model.width=0.125",
    "env.num_envs=2",
    "run.torch_threads=1",
    "eval.every_env_steps=0",
    "learner.precision=fp32",
]
LAYOUT = {"weights_version", "config", "state_size", "goal_sampler"}


def _service(cfg, run: RunDir) -> LearnerService:
    return LearnerService(
        cfg,
        run,
        run_graph(cfg),
        LearnerMetrics(CollectorRegistry()),
        torch.device("cpu"),
        key=RunKeys.generate("share"),
    )


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    theirs = b.state_dict()
    return all(torch.equal(t, theirs[name]) for name, t in a.state_dict().items())


def test_a_trainer_checkpoint_evaluates_and_resumes_in_the_learner_service(tmp_path):
    cfg = load_config("smoke", overrides=SETS)
    run = RunDir("share", tmp_path)
    trainer = LocalTrainer(cfg, run)
    try:
        trainer.train()
        updates, version = trainer.learner.updates, trainer.agent.version
    finally:
        trainer.close()
    payload = read_checkpoint(run.latest_checkpoint)
    assert set(payload["extra"]) == LAYOUT and payload["extra"]["goal_sampler"] is not None
    assert set(payload["generators"]) == {"goals", "policy", "replay"}
    assert updates > 0 and payload["learner"]["updates"] == updates

    service = _service(cfg, run)
    assert service.learner.updates == updates and service.version == version
    assert _same_weights(service.learner.online, trainer.learner.online)
    model, _ = policy_from_checkpoint(run.latest_checkpoint, torch.device("cpu"))
    assert _same_weights(model, trainer.learner.online)
    result = CliRunner().invoke(
        app, ["eval", "--checkpoint", str(run.latest_checkpoint), "--trials", "1",
              "--max-height", "1"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output


def test_a_learner_service_checkpoint_resumes_in_the_trainer(tmp_path):
    cfg = load_config("smoke", overrides=SETS)
    run = RunDir("share", tmp_path)
    service = _service(cfg, run)
    service.publish()
    service.publish()
    service.checkpoint()
    payload = read_checkpoint(run.latest_checkpoint)
    assert set(payload["extra"]) == LAYOUT and payload["extra"]["goal_sampler"] is None
    assert payload["generators"] == {}

    trainer = LocalTrainer(cfg, run, resume=True)
    try:
        # resumed at version 1; the trainer's first publish is the next version
        assert trainer.agent.version == 2
        assert _same_weights(trainer.learner.online, service.learner.online)
        fresh = [r for r in run.read_metrics() if r.get("event") == "resume_fresh"]
        assert fresh and fresh[-1]["generators"] == ["goals", "policy", "replay"]
        summary = trainer.train()
        assert summary["updates"] > 0
    finally:
        trainer.close()
