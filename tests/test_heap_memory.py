"""Kept freed memory: a large tensor freed and allocated again stops page-faulting once a
CPU learner is built (in a fresh process: the setting is process-wide)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

SCRIPT = """
import json, resource, torch
from common.config import LearnerConfig
from common.goal_graph import default_graph
from common.model import QNetwork
from services.learner.ddqn import DDQNLearner

def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        torch.empty(10 * 2**20).fill_(1.0)  # 40 MiB: above any mmap threshold of glibc's
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

graph = default_graph()
given_back = faults()
config = LearnerConfig(gamma=1.0, keep_freed_memory={keep})
DDQNLearner(QNetwork(graph.state_size, 0.125, 0.04), config)
faults()  # the heap grows once
print(json.dumps({{"given_back": given_back, "kept": faults()}}))
"""


def run(keep: bool) -> dict[str, int]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MALLOC_", "GLIBC_TUNABLES"))}
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT.format(keep=keep)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_cpu_learner_keeps_freed_memory_and_the_setting_can_be_left_off() -> None:
    # glibc maps each tensor afresh: a fault per page (or per 2 MiB with huge pages).
    kept = run(keep=True)
    assert kept["given_back"] >= 10
    assert kept["kept"] < kept["given_back"] / 50
    off = run(keep=False)
    assert off["kept"] > off["given_back"] / 2
