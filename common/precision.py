"""Training precisions shared by the learner and the side-view classifier: ``fp32``, or
``bf16``, which runs forward passes (and so their backward) under bfloat16 autocast while
weights, optimiser state, targets and losses stay float32. Torch is imported only by
``forward_precision``, so the config layer can name the choices without loading it."""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    import torch

Precision = Literal["fp32", "bf16"]
PRECISIONS: tuple[Precision, ...] = ("fp32", "bf16")


def forward_precision(
    precision: Precision, device: torch.device
) -> contextlib.AbstractContextManager[None]:
    """The context a forward pass at ``precision`` runs in on ``device``."""
    if precision == "fp32":
        return contextlib.nullcontext()
    import torch

    return torch.autocast(device.type, dtype=torch.bfloat16)
