"""`gspl bench learner`: one row per width and precision, bad precisions named, the
fastest variant against the plain update, and the update profile's Amdahl bound."""

from __future__ import annotations

import pytest
import torch

from services.bench.learner import fastest_over_plain, flops_of_update, run_learner_bench
from services.bench.update_profile import (
    CONVOLUTION_BACKWARD,
    CONVOLUTION_FORWARD,
    update_profile,
)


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
    (summary,) = result["summary"]
    assert summary["width"] == 0.125
    assert summary["plain_fp32_updates_per_s"] == options[(0.125, "fp32")]["updates_per_s"]["plain"]
    assert "profiles" not in result
    # FLOPs, their rate against the machine's matrix products, and auto's choice
    assert set(result["gemm_gflops"]) == {"fp32", "bf16"}
    for (_, precision), row in rows.items():
        assert row["gflop_per_update"] == rows[(0.125, "fp32")]["gflop_per_update"] > 0
        assert row["gflops"] == pytest.approx(
            row["updates_per_s"] * row["gflop_per_update"], rel=1e-3
        )
        assert row["fraction_of_gemm"] == pytest.approx(
            row["gflops"] / result["gemm_gflops"][precision], rel=1e-2
        )
    (auto,) = result["auto"]
    fastest = max(("fp32", "bf16"), key=lambda p: rows[(0.125, p)]["updates_per_s"])
    assert auto == {
        "width": 0.125,
        "updates_per_s": {p: rows[(0.125, p)]["updates_per_s"] for p in ("fp32", "bf16")},
        "precision": fastest,
    }


def test_an_update_s_flops_are_counted_and_grow_with_the_batch_exactly() -> None:
    four = flops_of_update(0.125, torch.device("cpu"), 4)
    assert four > 1e8
    assert flops_of_update(0.125, torch.device("cpu"), 8) == 2 * four


def test_the_summary_finds_the_fastest_variant_at_any_precision_and_at_fp32() -> None:
    options = [
        {"width": 1.0, "precision": "fp32", "updates_per_s": {"plain": 2.0, "default": 2.5}},
        {"width": 1.0, "precision": "bf16", "updates_per_s": {"plain": 6.0, "default": 5.0}},
    ]
    (summary,) = fastest_over_plain(options)
    assert summary["fastest"] == {"precision": "bf16", "variant": "plain", "updates_per_s": 6.0}
    assert summary["fastest_over_plain"] == 3.0
    assert summary["fastest_fp32"] == {"variant": "default", "updates_per_s": 2.5}
    assert summary["fastest_fp32_over_plain"] == 1.25
    assert summary["bf16_over_fp32"] == 6.0 / 2.5


def test_the_profile_bounds_what_leaving_the_convolutions_alone_can_gain() -> None:
    self_ms = {
        "aten::mkldnn_convolution": 50.0,
        "aten::convolution_backward": 30.0,
        "aten::add": 15.0,
        "aten::cat": 5.0,
    }
    profile = update_profile(self_ms, wall_ms=125.0)  # 25 ms outside any operator
    assert profile["convolution_share"] == 0.64 and profile["convolution_forward_share"] == 0.4
    assert profile["bound_without_faster_convolutions"] == 1.562
    assert [o["op"] for o in profile["top_ops"]][:3] == [
        "aten::mkldnn_convolution",
        "aten::convolution_backward",
        "aten::add",
    ]
    slow = update_profile({"aten::_slow_conv2d_forward": 30.0, "aten::add": 10.0}, 50.0)
    assert slow["convolution_share"] == 0.6  # torch's fallback path counts too
    with pytest.raises(ValueError, match="no time"):
        update_profile({}, 1.0)


def test_a_profiled_bench_measures_the_plain_update_s_convolutions() -> None:
    result = run_learner_bench(
        updates=1,
        widths=(0.25,),
        batch_size=8,
        precisions=("fp32",),
        profile=True,
    )
    (profile,) = result["profiles"]
    assert (profile["width"], profile["precision"]) == (0.25, "fp32")
    assert profile["convolution_forward_share"] > 0 and profile["convolution_backward_share"] > 0
    assert profile["top_ops"][0]["op"] in CONVOLUTION_FORWARD + CONVOLUTION_BACKWARD
    with pytest.raises(ValueError, match="CPU only"):
        run_learner_bench(updates=1, widths=(0.125,), device=torch.device("meta"), profile=True)


def test_bench_names_an_unknown_precision() -> None:
    with pytest.raises(ValueError, match="fp16"):
        run_learner_bench(updates=1, widths=(0.125,), precisions=("fp16",))
