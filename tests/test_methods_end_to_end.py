"""Every method end to end at the smoke budget, in both runners: `gspl train`'s trainer in
process and `gspl up`'s cluster (one actor). Each run must finish at its budget with
updates at the configured ratio, a final evaluation and no crash, and replay must reward
its transitions by the method's rule (shaped: path indices with gamma 0.9; the others:
-1 per step, 0 and terminal on reaching the label)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import cluster_testing as ct
import numpy as np
import pytest

from common.config import METHOD_DEFAULTS, load_config
from common.run_dir import RunDir
from services.local.trainer import LocalTrainer
from services.methods import method_class

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "run.env_steps=48",
    "learner.learning_starts=16",
    "learner.target_update_period=5",
    "learner.updates_per_env_step=0.25",
    "learner.batch_size=8",
    "model.width=0.125",
    "env.num_envs=2",
    "run.torch_threads=1",
]
CLUSTER_STEPS = 60  # past the smoke preset's learning_starts (40)


def records(run: RunDir) -> list[dict]:
    """The run's metrics records."""
    return [json.loads(line) for line in run.metrics.read_text().splitlines() if line]


@pytest.mark.parametrize("method", list(METHOD_DEFAULTS))
def test_each_method_trains_in_process(method: str, tmp_path: Path) -> None:
    cfg = load_config("smoke", overrides=[*TINY, f"run.method={method}"])
    trainer = LocalTrainer(cfg, RunDir(method, tmp_path))
    try:
        summary = trainer.train()
        assert isinstance(trainer.replay.store.method, method_class(method))
        batch = trainer.replay.store.sample(256)
    finally:
        trainer.close()
    assert summary["env_steps"] >= 48 and summary["updates"] >= (48 - 16) * 0.25 - 1
    assert "eval/success" in summary
    assert trainer.learner.config.gamma == (0.9 if method == "shaped" else 1.0)
    if method == "shaped":
        assert set(np.unique(batch.reward)) <= {0.0, 1.0, 2.0, 3.0}
    else:
        assert set(np.unique(batch.reward)) <= {-1.0, 0.0}
        assert np.array_equal(batch.reward == 0.0, batch.done)
    assert (batch.meta is not None) == (method == "hdqn")
    if method == "hdqn":  # the meta-controller's choices come with the batch and are learned
        assert batch.meta.action.shape == (256,) and set(np.unique(batch.meta.reward)) <= {0, 1}
        assert any(r.get("losses/meta_loss") is not None for r in records(trainer.run))
    if method == "curriculum":
        goals = trainer.actor.goals  # every goal of Λ1 (not only its end goals), by blocks
        assert goals.goals == trainer.graph.goals(1) and len(goals.goals) == 4
        assert goals.level_goals()[0] == trainer.graph.index("c__")


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("method", list(METHOD_DEFAULTS))
def test_each_method_trains_through_the_cluster(method: str, tmp_path: Path) -> None:
    root = tmp_path / "runs"
    argv = ct.gspl(
        *("up", "--run", method, "--actors", "1", "--preset", "smoke", "--no-tui"),
        *("--steps", str(CLUSTER_STEPS), "--root", str(root)),
        *("--set", f"run.method={method}"),
        *("--set", f"cluster.zenoh_listen=tcp/127.0.0.1:{ct.free_port()}"),
        *("--set", f"cluster.metrics_port={ct.free_port()}"),
    )
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=220)
    assert done.returncode == 0, done.stderr[-3000:]
    run = RunDir(method, root)
    summary = json.loads(run.finished.read_text())
    assert summary["env_steps"] >= CLUSTER_STEPS and summary["updates"] > 0
    assert "eval/success" in summary
    assert load_config(None, run.config).run.method == method
    if method == "hdqn":
        assert any(r.get("losses/meta_loss") is not None for r in records(run))
    for name in ("actor-0", "learner-0", "replay-0"):
        assert "Traceback" not in (run.path / "logs" / f"{name}.log").read_text(), name
