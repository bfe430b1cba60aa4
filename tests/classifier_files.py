"""Test helper: a side-view classifier saved and loaded back, checked to read as before."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from services.abstraction.classifier import SideViewNet, load_classifier, save_classifier


def round_trip(model: SideViewNet, path: Path) -> tuple[SideViewNet, dict[str, Any]]:
    """``model`` saved to ``path`` and loaded back, asserted to give the same outputs on
    random images, with the payload as saved."""
    save_classifier(path, model, {})
    back, _ = load_classifier(path, torch.device("cpu"), model.num_structures)
    x = torch.rand(3, 1, 72, 72)
    assert all(torch.equal(p, q) for p, q in zip(model.eval()(x), back(x), strict=True))
    return back, torch.load(path, weights_only=True)
