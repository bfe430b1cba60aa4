"""Learner benchmark: update rate, action latency and the cost of feeding the learner.

For each width, the full update (sample from a filled ReplayStore of synthetic episodes,
``batch_to_tensors``, ``DDQNLearner.update``) is timed against a bare update of the
same learner on one pre-made batch, and against the bare update of a batch augmented as
``learner.heightmap_augment`` does; the three are interleaved so machine load hits them
alike. The rate ratios say whether replay and conversion cost anything (target >= 0.9)
and what the augmentation costs.
Each width is measured at both learner precisions (fp32, bf16 autocast); the action
latency (the policy's fp32 forward pass) once per width. The update options
(``UpdateOptions``) are timed on a pre-made batch, interleaved: the plain update, each
option alone on top of it, all default options together and, with ``compile``, those
plus ``torch.compile``. With ``profile`` (CPU only) the plain update of each width and
precision is also profiled (``update_profile``): the convolutions' share of its time and
the bound that share puts on any change that leaves them as they are.
Each row also has the update's FLOPs (``update_flops``), the GFLOP/s the full update
reaches and its fraction of this machine's matrix-product rate at that precision (and of
a nominal peak, when one is given); ``auto`` is the precision ``learner.precision = auto``
takes at each width: the faster of the two full-update rates.

It sits in the runner layer, not in services/learner, because it wires the replay store,
the actor's policy and the learner together (tests/test_layers.py).
"""

from __future__ import annotations

import copy
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any, NamedTuple

import numpy as np
import torch

from common.augment import batch_augmenter
from common.batch import TensorBatch, batch_to_tensors
from common.config import LearnerConfig
from common.episode import HEIGHTMAP_SIZE, IN_HAND_SIZE, Observation, reference_heightmap_max_m
from common.goal_graph import AbstractState, GoalGraph, default_graph
from common.model import QNetwork, parameter_count
from common.precision import PRECISIONS, checked_precisions
from services.actor.policy import Policy
from services.bench.update_flops import gemm_gflops, update_flops
from services.bench.update_profile import op_self_ms, update_profile
from services.learner.ddqn import PLAIN, DDQNLearner, UpdateOptions
from services.learner.precision_choice import faster
from services.replay.store import ReplayStore
from services.replay.synthetic import synthetic_episode

PAPER_WIDTH = 1.0
CPU_WIDTH = 0.25
STORE_EPISODES = 200
BENCH_HEIGHTMAP_MAX_M = reference_heightmap_max_m(5)  # the paper's full task; speed ignores it
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def _timed(fn: Callable[[], object], device: torch.device) -> float:
    start = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start


def _action_latency_ms(model: QNetwork, device: torch.device, repeats: int) -> float:
    """Median latency of one epsilon-greedy action for a single observation."""
    graph = default_graph()
    policy = Policy.of_network(model, graph, device)
    rng = np.random.default_rng(0)
    obs = [
        Observation(
            heightmap=rng.uniform(0, 0.1, (HEIGHTMAP_SIZE, HEIGHTMAP_SIZE)).astype(np.float32),
            in_hand=np.zeros((IN_HAND_SIZE, IN_HAND_SIZE), dtype=np.float32),
            holding=False,
        )
    ]
    state, goal = [AbstractState(graph.root)], [graph.end_goals()[0]]

    def act() -> None:
        policy.act(obs, state, goal, 0.5, rng)

    act()
    return 1000.0 * statistics.median(_timed(act, device) for _ in range(repeats))


def _filled_store(graph: GoalGraph, seed: int) -> ReplayStore:
    """A replay store of synthetic episodes, after seeding torch (the network comes next)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    store = ReplayStore(STORE_EPISODES, graph, seed=seed)
    for _ in range(STORE_EPISODES):
        store.add(synthetic_episode(rng, graph, int(rng.integers(1, 26))))
    return store


def _sampled_batch(store: ReplayStore, batch_size: int, device: torch.device) -> TensorBatch:
    return batch_to_tensors(store.sample(batch_size), device, BENCH_HEIGHTMAP_MAX_M)


class _Setup(NamedTuple):
    store: ReplayStore
    premade: TensorBatch
    network: QNetwork
    config: LearnerConfig


def bench_setup(
    width: float, device: torch.device, precision: str, batch_size: int, seed: int
) -> _Setup:
    """The seeded replay store, one batch from it, a network and a learner config."""
    graph = default_graph()
    store = _filled_store(graph, seed)
    premade = _sampled_batch(store, batch_size, device)
    network = QNetwork(graph.state_size, width, BENCH_HEIGHTMAP_MAX_M)
    return _Setup(store, premade, network, LearnerConfig(gamma=1.0, precision=precision))


def bench_width(
    width: float,
    updates: int,
    device: torch.device,
    batch_size: int = 32,
    seed: int = 0,
    precision: str = "fp32",
) -> dict[str, Any]:
    """Update figures for one network width at one learner precision."""
    store, premade, network, config = bench_setup(width, device, precision, batch_size, seed)
    learner = DDQNLearner(network, config, device)

    def bare() -> None:
        learner.update(premade)

    def full() -> None:
        learner.update(_sampled_batch(store, batch_size, device))

    augment = batch_augmenter(True, BENCH_HEIGHTMAP_MAX_M, seed)

    def augmented() -> None:
        learner.update(augment(premade, learner.updates))

    bare()
    full()
    augmented()
    bare_s = full_s = augmented_s = 0.0
    for _ in range(updates):
        bare_s += _timed(bare, device)
        full_s += _timed(full, device)
        augmented_s += _timed(augmented, device)
    return {
        "width": width,
        "precision": precision,
        "parameters": parameter_count(learner.online),
        "updates_per_s": updates / full_s,
        "bare_updates_per_s": updates / bare_s,
        "full_to_bare_ratio": bare_s / full_s,
        "augmented_updates_per_s": updates / augmented_s,
        "augmented_to_bare_ratio": bare_s / augmented_s,
    }


def option_variants(compile_too: bool) -> dict[str, UpdateOptions]:
    """The update variants the benchmark times, by name."""
    variants = {
        "plain": PLAIN,
        "inference_targets": replace(PLAIN, inference_targets=True),
        "foreach_clamp": replace(PLAIN, foreach_clamp=True),
        "fused_adam": replace(PLAIN, fused_adam=True),
        "default": UpdateOptions(),
    }
    if compile_too:
        variants["default+compile"] = replace(UpdateOptions(), compile=True)
    return variants


def bench_options(
    width: float,
    updates: int,
    device: torch.device,
    precision: str,
    compile_too: bool = False,
    batch_size: int = 32,
    seed: int = 0,
) -> dict[str, Any]:
    """Updates/s of each option variant (same weights, same batch), and each one's
    speed-up over the plain update."""
    _, premade, network, config = bench_setup(width, device, precision, batch_size, seed)
    learners = {
        name: DDQNLearner(copy.deepcopy(network), config, device, options)
        for name, options in option_variants(compile_too).items()
    }
    for learner in learners.values():
        learner.update(premade)  # warm-up (and compilation)
    seconds = dict.fromkeys(learners, 0.0)
    for _ in range(updates):
        for name, learner in learners.items():
            seconds[name] += _timed(lambda learner=learner: learner.update(premade), device)
    rates = {name: updates / s for name, s in seconds.items()}
    return {
        "width": width,
        "precision": precision,
        "updates_per_s": rates,
        "speedup_over_plain": {name: r / rates["plain"] for name, r in rates.items()},
    }


def profile_plain_update(
    width: float, device: torch.device, precision: str, batch_size: int = 32, seed: int = 0
) -> dict[str, Any]:
    """``update_profile`` of the plain update at one width and precision."""
    _, premade, network, config = bench_setup(width, device, precision, batch_size, seed)
    learner = DDQNLearner(network, config, device, PLAIN)
    return {
        "width": width,
        "precision": precision,
        **update_profile(*op_self_ms(learner, premade)),
    }


def fastest_over_plain(options: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per width: the plain fp32 update, the fastest variant at any precision and its
    speed-up, the fastest at fp32 alone, and bf16's best rate over fp32's."""
    summary = []
    for width in dict.fromkeys(o["width"] for o in options):
        rates = {
            (o["precision"], name): rate
            for o in options
            if o["width"] == width
            for name, rate in o["updates_per_s"].items()
        }
        if ("fp32", "plain") not in rates:
            continue
        plain = rates[("fp32", "plain")]
        best = max(rates, key=rates.__getitem__)
        best_fp32 = max((k for k in rates if k[0] == "fp32"), key=rates.__getitem__)
        bf16 = [r for (precision, _), r in rates.items() if precision == "bf16"]
        fp32_best = rates[best_fp32]
        summary.append(
            {
                "width": width,
                "plain_fp32_updates_per_s": plain,
                "fastest": {"precision": best[0], "variant": best[1], "updates_per_s": rates[best]},
                "fastest_over_plain": rates[best] / plain,
                "fastest_fp32": {"variant": best_fp32[1], "updates_per_s": fp32_best},
                "fastest_fp32_over_plain": fp32_best / plain,
                "bf16_over_fp32": max(bf16) / fp32_best if bf16 else None,
            }
        )
    return summary


def flops_of_update(width: float, device: torch.device, batch_size: int, seed: int = 0) -> int:
    """The FLOPs of one update at ``width`` (the same at either precision)."""
    _, premade, network, config = bench_setup(width, device, "fp32", batch_size, seed)
    return update_flops(DDQNLearner(network, config, device), premade)


def efficiency(
    updates_per_s: float, flops: int, gemm: float, nominal: float | None
) -> dict[str, Any]:
    """A row's FLOPs, its GFLOP/s and their fractions of the GEMM rate and nominal peak."""
    achieved = updates_per_s * flops / 1e9
    figures: dict[str, Any] = {
        "gflop_per_update": round(flops / 1e9, 3),
        "gflops": round(achieved, 2),
        "fraction_of_gemm": round(achieved / gemm, 4),
    }
    if nominal:
        figures["fraction_of_nominal_peak"] = round(achieved / nominal, 4)
    return figures


def auto_choices(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per width measured at both precisions: the full-update rates and the faster of
    them, which is what ``learner.precision = auto`` measures for and chooses."""
    choices = []
    for width in dict.fromkeys(r["width"] for r in rows):
        rates = {r["precision"]: r["updates_per_s"] for r in rows if r["width"] == width}
        if set(rates) == set(PRECISIONS):
            choices.append({"width": width, "updates_per_s": rates, "precision": faster(rates)})
    return choices


def run_learner_bench(
    updates: int = 5,
    threads: int = 0,
    device: torch.device | None = None,
    widths: Sequence[float] = (PAPER_WIDTH, CPU_WIDTH),
    batch_size: int = 32,
    precisions: Sequence[str] = PRECISIONS,
    compile_too: bool = False,
    profile: bool = False,
    nominal_peak_gflops: dict[str, float] | None = None,
) -> dict[str, Any]:
    """The whole benchmark as one JSON-ready dict."""
    if updates < 1:
        raise ValueError(f"updates must be >= 1, got {updates}")
    if threads < 0:
        raise ValueError(f"threads must be >= 0, got {threads}")
    precisions = checked_precisions(precisions)
    dev = device or torch.device("cpu")
    if profile and dev.type != "cpu":
        raise ValueError(f"--profile is CPU only, the device is {dev}")
    if threads:
        torch.set_num_threads(threads)
    graph = default_graph()
    gemm = {p: gemm_gflops(DTYPES[p], dev) for p in precisions}
    nominal = nominal_peak_gflops or {}
    rows, options, profiles = [], [], []
    for w in widths:
        latency = _action_latency_ms(
            QNetwork(graph.state_size, w, BENCH_HEIGHTMAP_MAX_M), dev, max(5, 2 * updates)
        )
        flops = flops_of_update(w, dev, batch_size)
        for p in precisions:
            row = bench_width(w, updates, dev, batch_size, precision=p)
            rows.append(
                {
                    **row,
                    **efficiency(row["updates_per_s"], flops, gemm[p], nominal.get(p)),
                    "action_latency_ms": latency,
                }
            )
            options.append(bench_options(w, updates, dev, p, compile_too, batch_size))
            if profile:
                profiles.append(profile_plain_update(w, dev, p, batch_size))
    return {
        "bench": "learner",
        "device": str(dev),
        "threads": torch.get_num_threads(),
        "batch_size": batch_size,
        "updates": updates,
        "gemm_gflops": {p: round(r, 1) for p, r in gemm.items()},
        **({"nominal_peak_gflops": nominal} if nominal else {}),
        "widths": rows,
        "auto": auto_choices(rows),
        "options": options,
        "summary": fastest_over_plain(options),
        **({"profiles": profiles} if profile else {}),
    }
