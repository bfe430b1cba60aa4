"""``learner.precision = "auto"``: the faster of fp32 and bf16 for this run's network, batch
size, threads and device.

- ``fp32`` or ``bf16`` is used as given (``source = "forced"``).
- On CUDA, bf16 where the device supports it, else fp32, without measuring (``"cuda"``).
- On a CPU, a few updates of each precision are timed on a copy of the run's network and
  a random batch of the run's shapes, interleaved, within ``MEASURE_BUDGET_S``
  (``"measured"``); the choice and both rates are cached per machine and setting in
  ``<cache>/precision/`` (``"cached"``), keyed by the CPU's identity
  (``common.hardware``), torch's version, width, batch size and threads. Deleting the
  folder measures again. ``gspl_cache_dir`` says where the cache is.

The bf16 path is only as fast as the CPU's support for it: with AVX-512 BF16 or AMX it
beats fp32, on AVX2 alone it can be ten times slower.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn

from common.atomic_file import atomic_write
from common.batch import TensorBatch
from common.config import Config, LearnerConfig
from common.episode import HEIGHTMAP_SIZE, IN_HAND_SIZE
from common.hardware import cpu_identity, load_average
from common.precision import PRECISIONS, Precision
from services.learner.ddqn import DDQNLearner

MEASURE_BUDGET_S = 8.0
"""The most a measurement's timed updates may take; one warm-up update of each precision
comes first and is not cut short (on AVX2 alone a bf16 update can take seconds)."""
TIMED_UPDATES = 3
"""Timed updates per precision when the budget allows them."""
CACHE_ENV = "GSPL_CACHE_DIR"
CACHE_VERSION = 1

Clock = Callable[[], float]
Source = Literal["forced", "cuda", "measured", "cached"]


def gspl_cache_dir() -> Path:
    """``$GSPL_CACHE_DIR``, else ``$XDG_CACHE_HOME/gspl``, else ``~/.cache/gspl``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "gspl"


@dataclass(frozen=True)
class PrecisionChoice:
    """The precision a learner runs at, how it was chosen, and the rates it was chosen by
    (updates/s; empty unless measured or cached)."""

    precision: Precision
    source: Source
    updates_per_s: Mapping[str, float] = field(default_factory=dict)

    def setup(self, threads: int) -> dict[str, Any]:
        """What a learner runs with, as the run log's ``precision`` event and
        ``finished.json`` record it: the choice, its rates, the torch threads and the CPU."""
        return {
            "precision": self.precision,
            "precision_source": self.source,
            "precision_rates": {k: round(v, 4) for k, v in self.updates_per_s.items()},
            "torch_threads": threads,
            "cpu": cpu_identity().describe(),
        }

    def describe(self) -> str:
        """One line: ``bf16 (measured: fp32 5.30/s, bf16 9.27/s)``."""
        if not self.updates_per_s:
            return f"{self.precision} ({self.source})"
        rates = ", ".join(f"{p} {r:.2f}/s" for p, r in self.updates_per_s.items())
        return f"{self.precision} ({self.source}: {rates})"


@dataclass(frozen=True)
class MeasureKey:
    """What a measured choice depends on."""

    device: str
    torch: str
    width: float
    batch_size: int
    threads: int

    def file_name(self) -> str:
        digest = hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()
        return f"{digest[:20]}.json"


def cpu_key(width: float, batch_size: int, threads: int | None = None) -> MeasureKey:
    """The key of a CPU measurement on this machine, at torch's current thread count."""
    cpu = cpu_identity()
    device = f"{cpu.model_name} family {cpu.family} model {cpu.model} [{' '.join(cpu.flags)}]"
    return MeasureKey(
        device=device,
        torch=torch.__version__,
        width=float(width),
        batch_size=int(batch_size),
        threads=torch.get_num_threads() if threads is None else threads,
    )


class ChoiceCache:
    """Measured choices on disk, one JSON file per key."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder

    def get(self, key: MeasureKey) -> PrecisionChoice | None:
        """The cached choice for ``key``; None when missing, unreadable or for another key."""
        path = self.folder / key.file_name()
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            if data.get("version") != CACHE_VERSION or data.get("key") != asdict(key):
                return None
            precision = data["precision"]
            rates = {str(p): float(r) for p, r in data["updates_per_s"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None
        if precision not in PRECISIONS or set(rates) != set(PRECISIONS):
            return None
        return PrecisionChoice(precision, "cached", rates)

    def put(self, key: MeasureKey, choice: PrecisionChoice) -> None:
        """Store a measured choice (atomically; a folder that cannot be written is skipped)."""
        data = {
            "version": CACHE_VERSION,
            "key": asdict(key),
            "precision": choice.precision,
            "updates_per_s": dict(choice.updates_per_s),
            "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "load_average_1m": round(load_average(), 2),  # other work can skew a choice
        }
        text = (json.dumps(data, indent=2) + "\n").encode()
        with contextlib.suppress(OSError):
            atomic_write(self.folder / key.file_name(), lambda f: f.write(text))


def measure_rates(
    updates: Mapping[str, Callable[[], object]],
    budget_s: float = MEASURE_BUDGET_S,
    timed: int = TIMED_UPDATES,
    clock: Clock = time.perf_counter,
) -> dict[str, float]:
    """Updates/s of each named update step: one warm-up each, then up to ``timed`` timed
    calls each, interleaved, while the elapsed time stays within ``budget_s``. A step
    whose warm-up alone spends the budget is rated by that warm-up."""
    started = clock()
    last: dict[str, float] = {}
    for name, step in updates.items():
        t0 = clock()
        step()
        last[name] = clock() - t0
    spent = dict.fromkeys(updates, 0.0)
    count = dict.fromkeys(updates, 0)
    progress = True
    while progress:
        progress = False
        for name, step in updates.items():
            if count[name] >= timed or clock() - started + last[name] > budget_s:
                continue
            t0 = clock()
            step()
            last[name] = clock() - t0
            spent[name] += last[name]
            count[name] += 1
            progress = True
    return {
        name: count[name] / spent[name] if count[name] else 1.0 / max(last[name], 1e-9)
        for name in updates
    }


def random_batch(
    batch_size: int, state_size: int, device: torch.device, heightmap_max_m: float
) -> TensorBatch:
    """A batch of the run's shapes with random contents (for timing only)."""
    g = torch.Generator().manual_seed(0)

    def image(size: int, top: float) -> torch.Tensor:
        return (torch.rand(batch_size, 1, size, size, generator=g) * top).to(device)

    def flags() -> torch.Tensor:
        return (torch.rand(batch_size, generator=g) < 0.5).to(device)

    def state_goal() -> torch.Tensor:
        return (torch.rand(batch_size, 2 * state_size, generator=g) < 0.1).float().to(device)

    return TensorBatch(
        heightmap=image(HEIGHTMAP_SIZE, heightmap_max_m),
        in_hand=image(IN_HAND_SIZE, 0.05),
        holding=flags(),
        state_goal=state_goal(),
        action=torch.randint(0, HEIGHTMAP_SIZE, (batch_size, 2), generator=g).to(device),
        reward=-torch.ones(batch_size, device=device),
        done=flags(),
        next_heightmap=image(HEIGHTMAP_SIZE, heightmap_max_m),
        next_in_hand=image(IN_HAND_SIZE, 0.05),
        next_holding=flags(),
        next_state_goal=state_goal(),
    )


def measure_network(
    network: nn.Module,
    config: LearnerConfig,
    device: torch.device,
    budget_s: float = MEASURE_BUDGET_S,
    clock: Clock = time.perf_counter,
) -> dict[str, float]:
    """Updates/s of fp32 and bf16 on copies of ``network`` (its weights untouched)."""
    state_size = int(network.state_size)
    heightmap_max_m = float(network.heightmap_max_m)
    batch = random_batch(config.batch_size, state_size, device, heightmap_max_m)
    learners = {
        p: DDQNLearner(copy.deepcopy(network), replace(config, precision=p), device)
        for p in PRECISIONS
    }
    steps = {p: (lambda learner=learner: learner.update(batch)) for p, learner in learners.items()}
    return measure_rates(steps, budget_s, clock=clock)


def faster(rates: Mapping[str, float]) -> Precision:
    """The precision of the higher rate (fp32 on a tie: it is the exact one)."""
    return "bf16" if rates["bf16"] > rates["fp32"] else "fp32"


def resolve_precision(
    requested: str,
    network: nn.Module,
    config: LearnerConfig,
    device: torch.device,
    width: float,
    cache: ChoiceCache | None = None,
    measure: Callable[[], Mapping[str, float]] | None = None,
) -> PrecisionChoice:
    """The precision a learner of ``network`` at ``config``'s batch size runs at on
    ``device``; see the module docstring. ``measure`` (default: ``measure_network``)
    returns the rates by precision."""
    if requested in PRECISIONS:
        return PrecisionChoice(requested, "forced")  # type: ignore[arg-type]
    if requested != "auto":
        raise ValueError(f"learner.precision must be auto, fp32 or bf16, got {requested!r}")
    if device.type == "cuda":
        return PrecisionChoice("bf16" if torch.cuda.is_bf16_supported() else "fp32", "cuda")
    cache = cache or ChoiceCache(gspl_cache_dir() / "precision")
    key = cpu_key(width, config.batch_size)
    cached = cache.get(key)
    if cached is not None:
        return cached
    rates = dict((measure or (lambda: measure_network(network, config, device)))())
    choice = PrecisionChoice(faster(rates), "measured", rates)
    cache.put(key, choice)
    return choice


def run_learner_config(
    cfg: Config, network: nn.Module, device: torch.device
) -> tuple[LearnerConfig, PrecisionChoice]:
    """The learner settings of ``cfg`` with ``learner.precision`` resolved for its network
    on ``device``, and the choice. The run's config stays as asked (``auto``), so a resume
    or an experiment compares it like with like; the choice goes into the run log."""
    choice = resolve_precision(cfg.learner.precision, network, cfg.learner, device, cfg.model.width)
    return replace(cfg.learner, precision=choice.precision), choice
