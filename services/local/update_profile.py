"""Where one DDQN update's CPU time goes, and what that bounds.

One update on a pre-made batch runs under ``torch.profiler`` after a warm-up. Operator
self times are summed by name (self time: nothing is counted twice), and the share of
the convolutions, forward (``aten::mkldnn_convolution``) and backward
(``aten::convolution_backward``), is split out. By Amdahl's law an update that keeps
the same convolutions, whatever else it fuses, skips or removes, is at most
1 / (convolution share) times faster: ``bound_without_faster_convolutions``.
CPU only; a CUDA profile would need device times and kernel names instead.
"""

from __future__ import annotations

from typing import Any

from torch.profiler import ProfilerActivity, profile

from common.batch import TensorBatch
from services.learner.ddqn import DDQNLearner

CONVOLUTION_FORWARD = "aten::mkldnn_convolution"
CONVOLUTION_BACKWARD = "aten::convolution_backward"
TOP_OPS = 8


def op_self_ms(learner: DDQNLearner, batch: TensorBatch) -> dict[str, float]:
    """Self CPU milliseconds by operator name over one ``learner.update(batch)``."""
    if learner.device.type != "cpu":
        raise ValueError(f"the update profile is CPU only, the learner is on {learner.device}")
    learner.update(batch)  # warm-up: first-call allocations and kernel selection
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        learner.update(batch)
    totals: dict[str, float] = {}
    for event in prof.key_averages():
        totals[event.key] = totals.get(event.key, 0.0) + event.self_cpu_time_total / 1000.0
    return totals


def update_profile(self_ms: dict[str, float]) -> dict[str, Any]:
    """Convolution shares, the Amdahl bound and the largest operators of ``op_self_ms``."""
    total = sum(self_ms.values())
    if total <= 0:
        raise ValueError("the profile recorded no CPU time")
    forward = self_ms.get(CONVOLUTION_FORWARD, 0.0) / total
    backward = self_ms.get(CONVOLUTION_BACKWARD, 0.0) / total
    top = sorted(self_ms.items(), key=lambda item: item[1], reverse=True)[:TOP_OPS]
    return {
        "self_ms": round(total, 1),
        "convolution_share": round(forward + backward, 4),
        "convolution_forward_share": round(forward, 4),
        "convolution_backward_share": round(backward, 4),
        "bound_without_faster_convolutions": (
            round(1.0 / (forward + backward), 3) if forward + backward > 0 else None
        ),
        "top_ops": [{"op": name, "share": round(ms / total, 4)} for name, ms in top],
    }
