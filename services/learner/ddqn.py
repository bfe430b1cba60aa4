"""Double DQN on the Q-network: TD targets, the update step, hard target copies.

Replay gives each step its method's reward r and terminal flag d (the paper's: r = -1
per step and 0 on reaching the labelled goal, which ends the episode for that goal:
r = R - 1, d = R), so ``target = r + gamma * Q_target(s', a*) * (1 - d)`` with
``a* = argmax_a Q_online(s', a)`` over the head the next holding flag selects.
The loss is the mean squared TD error; every gradient element is clamped to
``+-grad_clamp`` before the Adam step; the target network is a hard copy of the online
one after every ``target_update_period`` optimizer steps.

A batch that carries a meta-controller's transitions (h-DQN, ``TensorBatch.meta``) also
trains the network's ``meta`` MLP by double DQN over its subgoal values, with discount
``meta_gamma``, in float32: its mean squared TD error is added to the loss, so one
backward pass, one clamp and one Adam step cover both, and the hard target copy includes
it.

``precision = "bf16"`` runs the three forward passes (and so the backward) under
bfloat16 autocast; weights, Adam state, the TD target and the loss stay float32. On
CPUs with AMX or AVX-512 BF16 this roughly halves the cost of an update.

``UpdateOptions`` are ways of computing the same update faster (``PLAIN`` turns them
all off, for ``gspl bench learner`` and the equivalence tests): the target passes under
``torch.inference_mode``, one fused clamp over all gradients, Adam's fused kernel and
``torch.compile`` of the network (off by default: see docs/results.md).
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from common.batch import MetaTensors, TensorBatch
from common.config import LearnerConfig
from common.precision import checked_precision, forward_precision


def td_target(
    reward: torch.Tensor,
    done: torch.Tensor,
    next_q_online: torch.Tensor,
    next_q_target: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """Double-DQN targets (B,) from rewards (B,), terminal flags (B,) and next-state Q-maps
    (B, H, W): the action is the online map's argmax, its value is read from the target
    map, and a terminal step does not bootstrap."""
    b = reward.shape[0]
    best = next_q_online.reshape(b, -1).argmax(dim=1, keepdim=True)
    value = next_q_target.reshape(b, -1).gather(1, best).squeeze(1)
    return reward + gamma * value * (1.0 - done.float())


@dataclass(frozen=True)
class UpdateOptions:
    """Faster ways to the same update; each can be switched off to measure it."""

    inference_targets: bool = True  # target passes under inference_mode, not no_grad
    foreach_clamp: bool = True  # one fused clamp over every gradient
    fused_adam: bool = True  # Adam's fused kernel (CPU and CUDA)
    compile: bool = False  # torch.compile the online and target networks


PLAIN = UpdateOptions(inference_targets=False, foreach_clamp=False, fused_adam=False)
"""The straightforward update: the reference the options are measured and tested against."""


class DDQNLearner:
    """Online and target Q-networks with their Adam optimizer and update counters."""

    def __init__(
        self,
        model: nn.Module | Callable[[], nn.Module],
        config: LearnerConfig,
        device: torch.device | None = None,
        options: UpdateOptions = UpdateOptions(),
    ) -> None:
        if config.target_update_period < 1:
            raise ValueError(
                f"target_update_period must be >= 1, got {config.target_update_period}"
            )
        if not 0 < config.gamma <= 1:
            raise ValueError(
                f"gamma must be in (0, 1], got {config.gamma} (learner.gamma 0 stands for the "
                "method's discount: resolve the config first)"
            )
        if not 0 <= config.meta_gamma <= 1:
            raise ValueError(f"meta_gamma must be in [0, 1], got {config.meta_gamma}")
        if config.grad_clamp <= 0:
            raise ValueError(f"grad_clamp must be > 0, got {config.grad_clamp}")
        if config.precision == "auto":
            raise ValueError(
                "learner.precision 'auto' must be resolved before the learner is built "
                "(services.learner.precision_choice.resolve_precision)"
            )
        self.precision = checked_precision(config.precision, "learner.precision")
        self.config, self.options = config, options
        self.device = device or torch.device("cpu")
        online = model if isinstance(model, nn.Module) else model()
        self.online = online.to(self.device).train()
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.optimizer = torch.optim.Adam(
            self.online.parameters(), lr=config.lr, fused=options.fused_adam or None
        )
        self._online_fn: Callable[..., torch.Tensor] = self.online
        self._target_fn: Callable[..., torch.Tensor] = self.target
        if options.compile:
            self._online_fn = torch.compile(self.online)
            self._target_fn = torch.compile(self.target)
        self.updates = 0
        self.target_syncs = 0

    def _autocast(self) -> contextlib.AbstractContextManager[None]:
        return forward_precision(self.precision, self.device)

    def targets(self, batch: TensorBatch) -> torch.Tensor:
        """TD targets (B,) of a batch, without gradients (float32 at any precision)."""
        no_grad = torch.inference_mode if self.options.inference_targets else torch.no_grad
        with no_grad():
            args = (batch.next_heightmap, batch.next_in_hand, batch.next_state_goal)
            with self._autocast():
                next_online = self._online_fn(*args, batch.next_holding)
                next_target = self._target_fn(*args, batch.next_holding)
            target = td_target(
                batch.reward,
                batch.done,
                next_online.float(),
                next_target.float(),
                self.config.gamma,
            )
        return target.clone() if self.options.inference_targets else target

    def update(self, batch: TensorBatch) -> dict[str, float | int]:
        """One optimizer step on a batch; returns loss, mean Q(s, a) and target_syncs (and
        meta_loss, the meta-controller's, when the batch carries its choices)."""
        target = self.targets(batch)
        with self._autocast():
            q = self._online_fn(batch.heightmap, batch.in_hand, batch.state_goal, batch.holding)
        rows = torch.arange(q.shape[0], device=q.device)
        q_taken = q[rows, batch.action[:, 0], batch.action[:, 1]].float()
        loss = F.mse_loss(q_taken, target)
        figures: dict[str, float | int] = {"loss": float(loss.detach())}
        if batch.meta is not None:
            meta_loss = self._meta_loss(batch.meta)
            figures["meta_loss"] = float(meta_loss.detach())
            loss = loss + meta_loss
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        clamp = self.config.grad_clamp
        if self.options.foreach_clamp:
            nn.utils.clip_grad_value_(self.online.parameters(), clamp, foreach=True)
        else:
            for p in self.online.parameters():
                if p.grad is not None:
                    p.grad.clamp_(-clamp, clamp)
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.config.target_update_period == 0:
            self.sync_target()
        return {
            **figures,
            "q_mean": float(q_taken.detach().mean()),
            "target_syncs": self.target_syncs,
        }

    def _meta_loss(self, meta: MetaTensors) -> torch.Tensor:
        """The meta-controller's mean squared double-DQN error."""
        with torch.no_grad():
            target = td_target(
                meta.reward,
                meta.done,
                self.online.meta_q(meta.next_state_goal),
                self.target.meta_q(meta.next_state_goal),
                self.config.meta_gamma,
            )
        q = self.online.meta_q(meta.state_goal)
        taken = q.gather(1, meta.action[:, None]).squeeze(1)
        return F.mse_loss(taken, target)

    def sync_target(self) -> None:
        """Hard copy of the online weights into the target network."""
        self.target.load_state_dict(self.online.state_dict())
        self.target_syncs += 1

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimizer and counters (tensors and plain values only)."""
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "target_syncs": self.target_syncs,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what ``state_dict`` returned; raises ValueError naming a missing part."""
        for key in ("online", "target", "optimizer", "updates", "target_syncs"):
            if key not in state:
                raise ValueError(f"learner state lacks {key!r}")
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
        self.target_syncs = int(state["target_syncs"])
