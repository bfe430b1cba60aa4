"""A tiny trained run of the smoke preset, for tests that need a real trainer checkpoint."""

from __future__ import annotations

from pathlib import Path

from common.config import load_config
from common.run_dir import RunDir
from services.local.trainer import LocalTrainer

TINY = [
    "run.env_steps=48",
    "learner.learning_starts=16",
    "learner.batch_size=4",
    "learner.updates_per_env_step=0.25",
    "learner.target_update_period=5",
    "env.num_envs=2",
    "run.torch_threads=1",
    "eval.trials=1",
    "model.heightmap_max_m=0.1",
]
"""Overrides of the smoke preset: 48 env steps, a few updates, heightmaps over 0..0.1 m."""


def train_tiny(root: Path, name: str = "base") -> Path:
    """Train the tiny run ``name`` under ``root``; the path of its latest checkpoint."""
    trainer = LocalTrainer(load_config("smoke", overrides=TINY), RunDir(name, root))
    try:
        trainer.train()
    finally:
        trainer.close()
    return root / name / "checkpoints" / "latest.pt"
