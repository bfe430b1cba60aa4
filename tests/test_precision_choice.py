"""``learner.precision = "auto"``: the measurement (with a fake clock), the per-machine
cache (a hit, a miss, a changed key), the forced values, and what both runners record."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from common.config import ConfigError, LearnerConfig, load_config
from common.goal_graph import default_graph
from common.model import QNetwork
from services.learner import precision_choice as pc
from services.learner.precision_choice import (
    ChoiceCache,
    PrecisionChoice,
    measure_network,
    measure_rates,
    resolve_precision,
)

CPU = torch.device("cpu")
LEARNER = LearnerConfig(gamma=1.0)


class FakeClock:
    """A clock that only moves when a fake update runs."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def step(self, seconds: float, calls: list[str], name: str):
        def run() -> None:
            calls.append(name)
            self.now += seconds

        return run


def tiny_network() -> QNetwork:
    return QNetwork(default_graph().state_size, 0.0625, 0.04)


def test_measure_rates_times_each_step_after_a_warm_up_and_interleaves_them() -> None:
    clock, calls = FakeClock(), []
    steps = {"fp32": clock.step(0.5, calls, "fp32"), "bf16": clock.step(0.25, calls, "bf16")}
    rates = measure_rates(steps, budget_s=100.0, timed=3, clock=clock)
    assert rates == {"fp32": pytest.approx(2.0), "bf16": pytest.approx(4.0)}
    assert calls == ["fp32", "bf16"] + ["fp32", "bf16"] * 3


def test_measure_rates_stops_at_the_budget_and_rates_a_slow_step_by_its_warm_up() -> None:
    clock, calls = FakeClock(), []
    steps = {"fp32": clock.step(0.5, calls, "fp32"), "bf16": clock.step(12.0, calls, "bf16")}
    rates = measure_rates(steps, budget_s=10.0, timed=3, clock=clock)
    # the bf16 warm-up alone is over the budget: no timed bf16 update is started
    assert calls.count("bf16") == 1
    assert rates["bf16"] == pytest.approx(1 / 12.0)
    assert rates["fp32"] == pytest.approx(2.0)
    assert clock.now <= 10.0 + 12.0


def test_measure_network_times_both_precisions_and_leaves_the_weights_alone() -> None:
    net = tiny_network()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    rates = measure_network(net, replace(LEARNER, batch_size=2), CPU, budget_s=5.0)
    assert set(rates) == {"fp32", "bf16"} and all(r > 0 for r in rates.values())
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())


def test_forced_precisions_are_used_without_measuring(tmp_path: Path) -> None:
    def measure() -> dict[str, float]:
        raise AssertionError("a forced precision is not measured")

    for forced in ("fp32", "bf16"):
        choice = resolve_precision(
            forced, tiny_network(), LEARNER, CPU, 0.0625, ChoiceCache(tmp_path), measure
        )
        assert choice == PrecisionChoice(forced, "forced")
    assert not list(tmp_path.iterdir())


def test_auto_measures_on_a_miss_then_uses_the_cache(tmp_path: Path) -> None:
    cache, measured = ChoiceCache(tmp_path), []

    def measure() -> dict[str, float]:
        measured.append(1)
        return {"fp32": 1.5, "bf16": 0.125}

    first = resolve_precision("auto", tiny_network(), LEARNER, CPU, 0.25, cache, measure)
    assert first == PrecisionChoice("fp32", "measured", {"fp32": 1.5, "bf16": 0.125})
    second = resolve_precision("auto", tiny_network(), LEARNER, CPU, 0.25, cache, measure)
    assert second == PrecisionChoice("fp32", "cached", {"fp32": 1.5, "bf16": 0.125})
    assert measured == [1]
    (file,) = tmp_path.iterdir()
    saved = json.loads(file.read_text())
    assert saved["key"]["width"] == 0.25 and saved["key"]["batch_size"] == 32
    assert saved["key"]["threads"] == torch.get_num_threads()


def test_a_changed_key_measures_again(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cache = ChoiceCache(tmp_path)
    rates = iter(
        [{"fp32": 1.0, "bf16": 2.0}, {"fp32": 3.0, "bf16": 2.0}, {"fp32": 1.0, "bf16": 5.0}]
    )

    def resolve(width: float, batch: int) -> PrecisionChoice:
        config = replace(LEARNER, batch_size=batch)
        return resolve_precision("auto", tiny_network(), config, CPU, width, cache, rates.__next__)

    assert resolve(0.25, 32) == PrecisionChoice("bf16", "measured", {"fp32": 1.0, "bf16": 2.0})
    assert resolve(0.5, 32).source == "measured"  # another width
    original = pc.cpu_key
    monkeypatch.setattr(pc, "cpu_key", lambda *a, **k: replace(original(*a, **k), torch="9.9"))
    assert resolve(0.25, 32).source == "measured"  # another torch
    monkeypatch.undo()
    assert resolve(0.25, 32).source == "cached"
    assert len(list(tmp_path.iterdir())) == 3


def test_a_damaged_cache_file_is_a_miss(tmp_path: Path) -> None:
    cache = ChoiceCache(tmp_path)
    key = pc.cpu_key(0.25, 32)
    (tmp_path / key.file_name()).write_text("{not json")
    assert cache.get(key) is None
    (tmp_path / key.file_name()).write_text(
        json.dumps({"version": 1, "key": {}, "precision": "bf16", "updates_per_s": {}})
    )
    assert cache.get(key) is None


def test_auto_is_every_presets_default_and_other_values_are_refused() -> None:
    for preset in ("paper", "cpu", "smoke"):
        assert load_config(preset).learner.precision == "auto"
    with pytest.raises(ConfigError, match="learner.precision: must be one of auto|fp32|bf16"):
        load_config("smoke", overrides=["learner.precision=fp16"])
