"""Where one DDQN update's CPU time goes, and what that bounds.

After a warm-up, one update is timed without the profiler (its wall time) and one runs
under ``torch.profiler``. Operator self times (nothing counted twice) give the
convolutions' time, forward and backward, on either of torch's CPU paths (oneDNN, or
the slow fallback that small 1x1 convolutions and CPUs without bf16 support take). Their
share is taken of the unprofiled wall time, which also holds Python, autograd and the
optimizer. By Amdahl's law an update that keeps the same convolutions, whatever else it
fuses, skips or removes, is at most 1 / (convolution share) times faster:
``bound_without_faster_convolutions``. CPU only; a CUDA profile would need device
times and kernel names instead.
"""

from __future__ import annotations

import time
from typing import Any

from torch.profiler import ProfilerActivity, profile

from common.batch import TensorBatch
from services.learner.ddqn import DDQNLearner

CONVOLUTION_FORWARD = ("aten::mkldnn_convolution", "aten::_slow_conv2d_forward")
CONVOLUTION_BACKWARD = ("aten::convolution_backward", "aten::_slow_conv2d_backward")
TOP_OPS = 8


def op_self_ms(learner: DDQNLearner, batch: TensorBatch) -> tuple[dict[str, float], float]:
    """(self CPU milliseconds by operator name over one profiled ``learner.update(batch)``,
    the wall milliseconds of one unprofiled update)."""
    if learner.device.type != "cpu":
        raise ValueError(f"the update profile is CPU only, the learner is on {learner.device}")
    learner.update(batch)  # warm-up: first-call allocations and kernel selection
    start = time.perf_counter()
    learner.update(batch)
    wall_ms = 1000.0 * (time.perf_counter() - start)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        learner.update(batch)
    return {e.key: e.self_cpu_time_total / 1000.0 for e in prof.key_averages()}, wall_ms


def update_profile(self_ms: dict[str, float], wall_ms: float) -> dict[str, Any]:
    """Convolution shares of ``wall_ms``, the Amdahl bound and the largest operators."""
    if wall_ms <= 0 or not self_ms:
        raise ValueError("the profile recorded no time")
    forward = sum(self_ms.get(op, 0.0) for op in CONVOLUTION_FORWARD) / wall_ms
    backward = sum(self_ms.get(op, 0.0) for op in CONVOLUTION_BACKWARD) / wall_ms
    top = sorted(self_ms.items(), key=lambda item: item[1], reverse=True)[:TOP_OPS]
    return {
        "wall_ms": round(wall_ms, 1),
        "profiled_self_ms": round(sum(self_ms.values()), 1),
        "convolution_share": round(forward + backward, 4),
        "convolution_forward_share": round(forward, 4),
        "convolution_backward_share": round(backward, 4),
        "bound_without_faster_convolutions": (
            round(1.0 / (forward + backward), 3) if forward + backward > 0 else None
        ),
        "top_ops": [{"op": name, "share": round(ms / wall_ms, 4)} for name, ms in top],
    }
