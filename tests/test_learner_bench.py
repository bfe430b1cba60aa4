"""`gspl bench learner`: one row per width and precision, bad precisions named."""

from __future__ import annotations

import pytest

from services.local.learner_bench import run_learner_bench


def test_bench_reports_every_width_at_every_precision() -> None:
    result = run_learner_bench(updates=1, widths=(0.125,), batch_size=4)
    rows = {(r["width"], r["precision"]): r for r in result["widths"]}
    assert set(rows) == {(0.125, "fp32"), (0.125, "bf16")}
    for row in rows.values():
        assert row["updates_per_s"] > 0 and row["bare_updates_per_s"] > 0
        assert row["full_to_bare_ratio"] > 0 and row["augmented_to_bare_ratio"] > 0
        assert row["parameters"] == rows[(0.125, "fp32")]["parameters"]
    # One fp32 policy latency per width, whatever the learner's precision.
    assert rows[(0.125, "bf16")]["action_latency_ms"] == rows[(0.125, "fp32")]["action_latency_ms"]
    assert rows[(0.125, "fp32")]["action_latency_ms"] > 0
    options = {(o["width"], o["precision"]): o for o in result["options"]}
    assert set(options) == set(rows)
    for study in options.values():
        assert set(study["updates_per_s"]) == {
            "plain",
            "inference_targets",
            "foreach_clamp",
            "fused_adam",
            "default",
        }
        assert study["speedup_over_plain"]["plain"] == 1.0


def test_bench_names_an_unknown_precision() -> None:
    with pytest.raises(ValueError, match="fp16"):
        run_learner_bench(updates=1, widths=(0.125,), precisions=("fp16",))
