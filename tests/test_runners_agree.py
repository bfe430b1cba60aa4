"""The cluster's parts start where `gspl train` starts (issue #9's root causes): the same
initial network for the same seed, actors that hold at most one episode per simulator
unconfirmed, and a weights period short enough that actors act on recent weights."""

from __future__ import annotations

import torch
from prometheus_client import CollectorRegistry

from common.config import load_config
from common.goal_graph import default_graph
from common.metrics import LearnerMetrics
from common.run_dir import RunDir
from common.run_secret import RunKeys
from services.actor.service import ActorService
from services.learner.service import LearnerService
from services.local.trainer import LocalTrainer

SETS = ["run.seed=11", "run.name=agree", "model.width=0.125"]


def _key() -> RunKeys:
    return RunKeys.generate("agree")


def test_the_learner_service_starts_from_the_trainers_network(tmp_path):
    cfg = load_config("smoke", overrides=SETS)
    service = LearnerService(
        cfg,
        RunDir("agree", tmp_path / "cluster"),
        default_graph(),
        LearnerMetrics(CollectorRegistry()),
        torch.device("cpu"),
        key=_key(),
    )
    trainer = LocalTrainer(cfg, RunDir("agree", tmp_path / "local"))
    try:
        ours, theirs = service.learner.online.state_dict(), trainer.learner.online.state_dict()
        assert ours.keys() == theirs.keys()
        for name in ours:
            assert torch.equal(ours[name], theirs[name]), name
    finally:
        trainer.close()


def test_an_actor_holds_one_unconfirmed_episode_per_simulator():
    """With 64 buffered episodes per actor, actors ran hundreds of env steps past the
    samples-per-insert limiter on stale weights; now the outbox is one round deep."""
    cfg = load_config("cpu", overrides=["run.name=agree"])
    actor = ActorService(cfg, 0, _key())
    assert actor.outbox.capacity == cfg.env.num_envs == 2


def test_cpu_preset_actors_act_within_25_env_steps_of_the_learner():
    cfg = load_config("cpu")
    lag_steps = cfg.learner.publish_every_updates / cfg.learner.updates_per_env_step
    assert lag_steps <= 25
