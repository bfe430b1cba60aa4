"""``checkpoints/best.pt``: the network of a run's best greedy evaluation so far.

An evaluation whose ``eval/success`` beats the best so far (the first one always does)
writes the network it evaluated, as a network checkpoint (``save_network``) with the run's
config, state size and that evaluation's figures in ``extra``, so ``gspl eval --which
best`` loads it. A resumed run starts from the success its ``best.pt`` records.
"""

from __future__ import annotations

from torch import nn

from common.config import Config, config_to_dict
from common.run_dir import RunDir
from services.learner.checkpoint import read_checkpoint, save_network


class BestCheckpoint:
    """Keeps ``best.pt`` of one run."""

    def __init__(self, run: RunDir, cfg: Config, state_size: int) -> None:
        self.path = run.best_checkpoint
        self.extra = {"config": config_to_dict(cfg), "state_size": state_size}
        self.success = _saved_success(run)

    def offer(self, model: nn.Module, env_steps: int, success: float) -> bool:
        """Write ``model`` as ``best.pt`` if ``success`` beats the best so far; True if so."""
        if self.success is not None and success <= self.success:
            return False
        evaluation = {"env_steps": env_steps, "success": success}
        save_network(self.path, model, {**self.extra, "eval": evaluation})
        self.success = success
        return True


def _saved_success(run: RunDir) -> float | None:
    """The success ``best.pt`` records, or None when there is none (or it is unreadable)."""
    if not run.best_checkpoint.exists():
        return None
    try:
        return float(read_checkpoint(run.best_checkpoint)["extra"]["eval"]["success"])
    except (ValueError, KeyError, TypeError):
        return None
