"""Starting a fresh run from another run's network (``run.init_from``), widened to this
run's goal graph.

The checkpoint may have been trained on a smaller graph, one that this run's graph
extends (the paper's graph under ``run.objects = "t,y"``, say). Its network then fits
this run's everywhere except the first Linear layer of the two state+goal MLPs
(``STATE_GOAL_INPUTS``), whose input is ``GoalGraph.encode_pair``: a one-hot over the
structures followed by the flag, for the state and then for the goal. An extension keeps
every index and appends its structures, so with ``n`` old and ``N`` new structures the
old columns land at::

    old  [0, n)   n      [n+1, 2n+1)        2n+1
    new  [0, n)   N      [N+1, N+1+n)       2N+1
         state    flag   goal               flag

and the new columns, the new structures of both halves, start at zero. Every input of
the old graph then has zeros in all of them, so the widened network computes exactly
the old Q-maps at step 0. Only the online weights are taken: the learner copies them
into its target network and starts Adam afresh.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.config import Config
from common.goal_graph import GoalGraph, novel_graph
from common.model import QNetwork
from services.learner.checkpoint import read_checkpoint

STATE_GOAL_INPUTS = ("goal_mlp.0.weight", "hand_goal_mlp.0.weight")
"""The Q-maps' only tensors whose shape depends on the graph: (hidden, 2 * state_size).
(A meta-controller's would too; ``run.init_from`` is refused for methods with one.)"""


def input_columns(old: GoalGraph, new: GoalGraph) -> np.ndarray:
    """Where each column of ``old``'s ``encode_pair`` lands in ``new``'s; raises ValueError
    when ``new`` does not keep every structure of ``old`` at its index."""
    n, size = len(old), new.state_size
    if new.structures[:n] != old.structures:
        raise ValueError(
            f"the goal graph with objects {','.join(new.objects) or 'none'!r} does not extend "
            f"the one with {','.join(old.objects) or 'none'!r} (its indices differ)"
        )
    half = np.append(np.arange(n), size - 1)  # the structures, then the flag
    return np.concatenate([half, half + size])


def widen_state_goal(
    weights: Mapping[str, torch.Tensor], old: GoalGraph, new: GoalGraph
) -> dict[str, torch.Tensor]:
    """``weights`` of a network over ``old`` as weights over ``new``: the first layers of
    the state+goal MLPs widened, their new columns zero; every other tensor as it is."""
    columns = torch.from_numpy(input_columns(old, new))
    out = dict(weights)
    for name in STATE_GOAL_INPUTS:
        w = weights.get(name)
        if w is None:
            raise ValueError(f"no tensor {name!r}")
        if w.shape[1] != 2 * old.state_size:
            raise ValueError(f"{name} has {w.shape[1]} inputs, not 2 * {old.state_size}")
        wide = torch.zeros(w.shape[0], 2 * new.state_size, dtype=w.dtype)
        wide[:, columns] = w
        out[name] = wide
    return out


def init_from_checkpoint(
    network: QNetwork, path: str | Path, cfg: Config, graph: GoalGraph
) -> dict[str, Any]:
    """Load the online weights of the checkpoint at ``path`` into ``network`` (over
    ``graph``, built from ``cfg``), widened from the checkpoint's graph; returns the
    ``init_from`` event for the run's metrics. Raises ValueError naming the file when its
    network's width, heightmap range or graph does not fit (FileNotFoundError: no file)."""
    payload = read_checkpoint(path)
    try:
        extra, online = payload["extra"], payload["learner"]["online"]
        saved = extra["config"]
        width, top = saved["model"]["width"], saved["model"]["heightmap_max_m"]
        objects = saved["run"].get("objects", "")  # a checkpoint older than run.objects: ""
        state_size = int(extra["state_size"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not a gspl run checkpoint (missing {exc})") from None
    for key, theirs, ours in (
        ("model.width", width, cfg.model.width),
        ("model.heightmap_max_m", top, cfg.model.heightmap_max_m),
    ):
        if theirs != ours:
            raise ValueError(
                f"{path}: checkpoint {key} {theirs!r} does not match this run's {ours!r}"
            )
    try:
        old = novel_graph(objects)
        if old.state_size != state_size:
            raise ValueError(f"its state size {state_size} is not its graph's {old.state_size}")
        weights = widen_state_goal(online, old, graph)
    except ValueError as exc:
        raise ValueError(f"{path}: the checkpoint's graph does not fit this run: {exc}") from None
    own = network.state_dict()
    for name, tensor in own.items():
        found = weights.get(name)
        if found is None or found.shape != tensor.shape:
            shape = None if found is None else tuple(found.shape)
            raise ValueError(
                f"{path}: the checkpoint's tensor {name!r} is {shape}, "
                f"this run's network needs {tuple(tensor.shape)}"
            )
    unknown = sorted(set(weights) - set(own))
    if unknown:
        raise ValueError(f"{path}: the checkpoint holds unknown tensor {unknown[0]!r}")
    network.load_state_dict(weights)
    return {
        "event": "init_from",
        "path": str(path),
        "weights_version": int(extra.get("weights_version", -1)),
        "updates": int(payload["learner"].get("updates", 0)),
        "objects": objects,
        "state_size": [state_size, graph.state_size],
    }
