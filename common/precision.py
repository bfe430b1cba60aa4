"""Training precisions shared by the learner and the side-view classifier: ``fp32``, or
``bf16``, which runs forward passes (and so their backward) under bfloat16 autocast while
weights, optimiser state, targets and losses stay float32. Torch is imported only by
``forward_precision``, so the config layer can name the choices without loading it."""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    import torch

Precision = Literal["fp32", "bf16"]
PRECISIONS: tuple[Precision, ...] = ("fp32", "bf16")
PRECISION_CHOICES = ("auto", *PRECISIONS)
"""``learner.precision``: ``auto`` is resolved to one of ``PRECISIONS`` when a learner starts
(``services.learner.precision_choice``)."""


def checked_precision(value: object, what: str = "precision") -> Precision:
    """``value`` when it is one of ``PRECISIONS``, else ValueError naming ``what``."""
    if value not in PRECISIONS:
        raise ValueError(f"{what} must be one of {', '.join(PRECISIONS)}, got {value!r}")
    return value  # type: ignore[return-value]


def checked_precisions(values: Sequence[str]) -> list[Precision]:
    """A benchmark's list of precisions: one or more of ``PRECISIONS``, else ValueError."""
    if not values or any(v not in PRECISIONS for v in values):
        raise ValueError(f"precisions must be among {PRECISIONS}, got {list(values)}")
    return [checked_precision(v) for v in values]


def forward_precision(
    precision: Precision, device: torch.device
) -> contextlib.AbstractContextManager[None]:
    """The context a forward pass at ``precision`` runs in on ``device``; ValueError for
    an unknown precision."""
    if checked_precision(precision) == "fp32":
        return contextlib.nullcontext()
    import torch

    return torch.autocast(device.type, dtype=torch.bfloat16)
