"""How close an update comes to what the machine can do: the FLOPs of one DDQN update,
counted by torch (``FlopCounterMode``: 2 per multiply-add of every convolution and matrix
product, forward and backward), against the rate of a large matrix product at the same
precision and threads, the most this machine's BLAS attains. A nominal peak (cores x
clock x FLOPs per cycle) can be given instead."""

from __future__ import annotations

import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from common.batch import TensorBatch
from services.learner.ddqn import DDQNLearner

GEMM_SIZE = 1536
GEMM_SECONDS = 0.6


def update_flops(learner: DDQNLearner, batch: TensorBatch) -> int:
    """The FLOPs of one ``learner.update(batch)`` (the update is made)."""
    with FlopCounterMode(display=False) as counter:
        learner.update(batch)
    return int(counter.get_total_flops())


def gemm_gflops(
    dtype: torch.dtype, device: torch.device, size: int = GEMM_SIZE, seconds: float = GEMM_SECONDS
) -> float:
    """GFLOP/s of ``size`` x ``size`` matrix products in ``dtype`` on ``device``, at torch's
    current threads, timed for about ``seconds`` after one warm-up."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(size, size, generator=g).to(device=device, dtype=dtype)
    b = torch.randn(size, size, generator=g).to(device=device, dtype=dtype)

    def product() -> None:
        torch.mm(a, b)
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    product()
    count, start = 0, time.perf_counter()
    while True:
        product()
        count += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return 2.0 * size**3 * count / elapsed / 1e9
