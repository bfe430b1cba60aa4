"""The torch device a command runs on, with its thread count set."""

from __future__ import annotations

import torch

from common.model import torch_device
from services.abstraction.command_error import CommandError


def command_device(name: str, threads: int) -> torch.device:
    """The device ``name`` (auto | cpu | cuda) after setting ``threads`` torch threads (0:
    torch's default); CommandError for an unknown or absent device."""
    if threads > 0:
        torch.set_num_threads(threads)
    try:
        return torch_device(name)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
