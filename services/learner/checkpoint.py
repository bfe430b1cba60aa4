"""Learner checkpoints: everything needed to resume so the next update is bit-identical.

A checkpoint holds the learner's state (online and target weights, optimizer state,
counters), the RNG states of Python's ``random``, numpy's global generator and torch
(CPU and, when present, CUDA), the states of named numpy Generators the caller owns
(e.g. the replay sampler's), and a caller's ``extra`` dict. Everything is tensors or
plain Python values, so it loads with ``torch.load(..., weights_only=True)``; the file
is written to a temporary name beside the target and renamed into place.

A network checkpoint (``save_network``, the run's ``best.pt``) has the same layout with
only the online weights as the learner's state and no RNG or Generator states: it loads in
``gspl eval`` and as ``run.init_from``, not as a resume.
"""

from __future__ import annotations

import os
import random
import shutil
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from common.atomic_file import atomic_write
from common.config import ModelConfig
from common.torch_file import load_plain
from services.learner.ddqn import DDQNLearner

FORMAT_VERSION = 1
_PLAIN = (str, int, float, bool, type(None), torch.Tensor)


def _check_plain(value: Any, where: str) -> None:
    """Raise TypeError naming the first value weights-only loading could not restore."""
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str | int):
                raise TypeError(f"{where}: key {key!r} is not a str or int")
            _check_plain(item, f"{where}.{key}")
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]")
    elif not isinstance(value, _PLAIN):
        raise TypeError(f"{where}: {type(value).__name__} cannot be checkpointed")


def _rng_state() -> dict[str, Any]:
    legacy = np.random.get_state(legacy=False)
    numpy_state = {**legacy, "state": {**legacy["state"], "key": legacy["state"]["key"].tolist()}}
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": numpy_state,
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["torch_cuda"] = torch.cuda.get_rng_state_all()
    return state


def _restore_rng(state: dict[str, Any]) -> None:
    py_version, py_internal, py_gauss = state["python"]
    random.setstate((py_version, tuple(py_internal), py_gauss))
    numpy_state = state["numpy"]
    key = np.asarray(numpy_state["state"]["key"], dtype=np.uint32)
    np.random.set_state({**numpy_state, "state": {**numpy_state["state"], "key": key}})
    torch.set_rng_state(state["torch"])
    if "torch_cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["torch_cuda"])


def save_checkpoint(
    path: str | Path,
    learner: DDQNLearner,
    extra: dict[str, Any] | None = None,
    generators: Mapping[str, np.random.Generator] | None = None,
) -> None:
    """Write learner, RNG and Generator states and ``extra`` (plain values) atomically."""
    extra = {} if extra is None else extra
    _check_plain(extra, "extra")
    states = {name: g.bit_generator.state for name, g in (generators or {}).items()}
    _check_plain(states, "generators")
    payload = {
        "format": FORMAT_VERSION,
        "learner": learner.state_dict(),
        "rng": _rng_state(),
        "generators": states,
        "extra": extra,
    }
    atomic_write(path, lambda f: torch.save(payload, f))


def save_network(path: str | Path, network: nn.Module, extra: dict[str, Any]) -> None:
    """Write ``network``'s weights as a checkpoint's online network, with ``extra``
    (plain values), atomically."""
    _check_plain(extra, "extra")
    payload = {
        "format": FORMAT_VERSION,
        "learner": {"online": network.state_dict()},
        "rng": {},
        "generators": {},
        "extra": extra,
    }
    atomic_write(path, lambda f: torch.save(payload, f))


def link_checkpoint(source: str | Path, target: str | Path) -> None:
    """Make ``target`` the file ``source`` is (a hard link; a copy where the file system
    has none), replacing what ``target`` was atomically."""
    target = Path(target)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.{threading.get_ident()}.link")
    tmp.unlink(missing_ok=True)
    try:
        os.link(source, tmp)
    except OSError:
        with open(source, "rb") as src:
            atomic_write(target, lambda f: shutil.copyfileobj(src, f))
        return
    os.replace(tmp, target)


PARTS = ("format", "learner", "rng", "generators", "extra")


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The contents of a gspl checkpoint (tensors and plain values only). Raises
    FileNotFoundError for a missing file and ValueError naming the file for anything that
    is not a gspl checkpoint of this format (corrupt, truncated, another format)."""
    payload = load_plain(path, "gspl checkpoint")
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_VERSION:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"{path}: not a gspl checkpoint of format {FORMAT_VERSION} ({found!r})")
    missing = [part for part in PARTS if part not in payload]
    if missing:
        raise ValueError(f"{path}: not a gspl checkpoint (no {missing[0]!r})")
    return payload


def check_same_model(
    path: str | Path, extra: Mapping[str, Any], state_size: int, model: ModelConfig
) -> None:
    """Raise ValueError naming the first of state size, ``model.width`` and
    ``model.heightmap_max_m`` in which checkpoint ``extra`` differs from this run."""
    saved = extra.get("config", {}).get("model", {})
    pairs = (
        ("state_size", extra.get("state_size"), state_size),
        ("model.width", saved.get("width"), model.width),
        ("model.heightmap_max_m", saved.get("heightmap_max_m"), model.heightmap_max_m),
    )
    for name, theirs, ours in pairs:
        if theirs != ours:
            raise ValueError(
                f"{path}: checkpoint {name} {theirs!r} does not match {name} {ours!r} of this run"
            )


def restore_checkpoint(
    path: str | Path,
    payload: Mapping[str, Any],
    learner: DDQNLearner,
    generators: Mapping[str, np.random.Generator] | None = None,
) -> dict[str, Any]:
    """Restore a read checkpoint (``read_checkpoint``) into ``learner``, the global RNGs
    and those of ``generators`` it holds a state for; returns ``extra``."""
    try:
        learner.load_state_dict(payload["learner"])
    except (KeyError, RuntimeError, TypeError) as exc:
        raise ValueError(f"{path}: the checkpoint's networks do not fit this run: {exc}") from None
    _restore_rng(payload["rng"])
    saved = payload["generators"]
    for name, g in (generators or {}).items():
        if name in saved:
            g.bit_generator.state = saved[name]
    return payload["extra"]
