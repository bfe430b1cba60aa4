"""How a run divides the cores, the OpenMP defaults every process starts with, and the
machine facts both rest on (CPU identity, load, device kind)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from cluster_testing import wait_for

from common import hardware
from common.hardware import competing_load, cpu_identity, device_type, other_work, usable_cores
from common.thread_plan import (
    OPENMP_DEFAULTS,
    THREADS_ENV,
    apply_openmp_defaults,
    cluster_plan,
    service_threads,
    single_process_threads,
)
from services.bench.threads import run_thread_bench
from services.cluster.processes import LaunchSpec, next_free_port
from services.cluster.supervisor import Supervisor

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("cores", "actors", "asked", "learner"),
    [(2, 2, 0, 1), (2, 1, 0, 1), (4, 1, 0, 2), (16, 4, 0, 11), (2, 2, 2, 2), (1, 8, 0, 1)],
)
def test_the_learner_gets_what_actors_and_evaluation_leave(cores, actors, asked, learner):
    plan = cluster_plan(cores, actors, asked)
    assert (plan.learner, plan.actor, plan.replay, plan.cores) == (learner, 1, 1, cores)
    assert plan.busy() == actors + 1 + learner and plan.busy(0) == 1 + learner


def test_the_single_process_trainer_takes_every_core_unless_told() -> None:
    assert single_process_threads(2, 0) == 2
    assert single_process_threads(16, 3) == 3


def test_openmp_defaults_are_set_only_where_the_user_has_not() -> None:
    env: dict[str, str] = {}
    assert apply_openmp_defaults(env) == OPENMP_DEFAULTS == {"OMP_WAIT_POLICY": "PASSIVE"}
    mine = {"OMP_WAIT_POLICY": "ACTIVE"}
    assert apply_openmp_defaults(mine) == {} and mine == {"OMP_WAIT_POLICY": "ACTIVE"}
    spin = {"GOMP_SPINCOUNT": "10000"}  # a spin count of the user's own: no policy over it
    assert apply_openmp_defaults(spin) == {} and "OMP_WAIT_POLICY" not in spin


FAKE_CHILD = """#!/bin/bash
role="$3"
port="${@: -1}"
echo "env omp=${OMP_WAIT_POLICY:-unset} threads=${GSPL_TORCH_THREADS:-unset}"
echo "gspl $role ready: role=$role pid=$$ metrics=http://127.0.0.1:$port/metrics zenoh=x"
sleep 60 &
wait $!
"""


def test_cluster_children_start_with_the_defaults_and_their_planned_threads(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    script = tmp_path / "fake-python"
    script.write_text(FAKE_CHILD)
    script.chmod(0o755)
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    spec = LaunchSpec("t", "smoke", python=str(script), threads=cluster_plan(5, 1, 0))
    run_path = tmp_path / "runs" / "t"
    run_path.mkdir(parents=True)
    sup = Supervisor(spec, run_path, 1, next_free_port(21000, set()), "tcp/127.0.0.1:1", tmp_path)
    logs = {role: run_path / "logs" / f"{role}-0.log" for role in ("replay", "learner", "actor")}

    def lines() -> dict[str, str]:
        found = {}
        for role, log in logs.items():
            text = log.read_text() if log.exists() else ""
            for line in text.splitlines():
                if line.startswith("env "):
                    found[role] = line
        return found

    sup.start()
    try:
        wait_for("every child's environment line", lambda: len(lines()) == 3 or None, 30.0)
    finally:
        sup.stop()
    assert lines() == {
        "replay": "env omp=PASSIVE threads=1",
        "learner": "env omp=PASSIVE threads=3",
        "actor": "env omp=PASSIVE threads=unset",
    }


def test_gspl_train_plans_around_other_work() -> None:
    assert single_process_threads(2, 0, other_load=0.5) == 2  # quiet: every core
    assert single_process_threads(2, 0, other_load=1.0) == 1  # one busy core left alone
    assert single_process_threads(2, 0, other_load=3.0) == 1
    assert single_process_threads(16, 0, other_load=4.2) == 12
    assert single_process_threads(2, 2, other_load=3.0) == 2  # asked for: as asked


def test_light_commands_leave_openmp_alone() -> None:
    probe = (
        "import os, sys; from services.cli.main import app; "
        "print(os.environ.get('OMP_WAIT_POLICY'), 'torch' in sys.modules)"
    )
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    argv = [sys.executable, "-c", probe]
    out = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["None", "False"], out.stderr


def test_a_cluster_spec_gives_learner_and_replay_their_planned_threads() -> None:
    spec = LaunchSpec("r", "cpu", overrides=("run.torch_threads=0",), threads=cluster_plan(6, 2, 0))
    assert spec.environment("learner") == {THREADS_ENV: "3"}
    assert spec.environment("replay") == {THREADS_ENV: "1"}
    assert spec.environment("actor") == {}
    # the command line keeps the run's own settings, so config.toml records them as asked
    assert [a for a in spec.argv("learner", 0, 9100) if "torch_threads" in a] == [
        "run.torch_threads=0"
    ]
    assert LaunchSpec("r", "cpu").environment("learner") == {}


def test_a_service_takes_its_setting_then_the_plan_then_plans_for_itself() -> None:
    assert service_threads(8, 3, learner=True, environ={THREADS_ENV: "5"}) == 3
    assert service_threads(8, 0, learner=True, environ={THREADS_ENV: "5"}) == 5
    assert service_threads(8, 0, learner=True, environ={}) == 7
    assert service_threads(8, 0, learner=False, environ={}) == 1
    assert service_threads(8, 4, learner=False, environ={THREADS_ENV: "1"}) == 1  # replay
    with pytest.raises(ValueError, match="GSPL_TORCH_THREADS must be a whole number >= 1"):
        service_threads(8, 0, learner=True, environ={THREADS_ENV: "two"})


def test_usable_cores_counts_smt_siblings_once(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    for cpu, core in enumerate([0, 1, 0, 1]):  # cpu2 and cpu3 are siblings of cpu0, cpu1
        folder = tmp_path / f"cpu{cpu}" / "topology"
        folder.mkdir(parents=True)
        (folder / "physical_package_id").write_text("0\n")
        (folder / "core_id").write_text(f"{core}\n")
    assert usable_cores(tmp_path) == 2
    assert usable_cores(tmp_path / "none") == 4  # no topology: every CPU counts


def test_cpu_identity_reads_model_family_and_the_bf16_flags() -> None:
    text = (
        "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n"
        "model name\t: AMD EPYC 7B13\nflags\t\t: fpu avx avx2 fma\n\nprocessor\t: 1\n"
        "model name\t: other\n"
    )
    cpu = cpu_identity(text)
    assert (cpu.model_name, cpu.family, cpu.model) == ("AMD EPYC 7B13", "25", "1")
    assert cpu.flags == ("avx2",)
    assert cpu.describe() == "AMD EPYC 7B13 (no native bf16)"
    native = cpu_identity("model name : X\nflags : avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n")
    assert native.flags == ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
    assert native.describe() == "X (avx512_bf16, amx_bf16)"


def test_load_beyond_the_runs_own_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "getloadavg", lambda: (2.5, 1.0, 1.0))
    assert "the load is 2.5 on 2 cores" in (competing_load(2, planned=4) or "")
    assert competing_load(2, own_busy=2.0, planned=4) is None  # only the run's own
    assert competing_load(64, planned=8) is None  # other work, but cores to spare
    monkeypatch.setattr(os, "getloadavg", lambda: (0.6, 0.1, 0.1))
    assert competing_load(2, planned=4) is None  # a finished install's tail


def test_other_work_leaves_out_what_has_stopped(monkeypatch, tmp_path: Path) -> None:
    loadavg = tmp_path / "loadavg"
    monkeypatch.setattr(os, "getloadavg", lambda: (1.2, 0.5, 0.2))
    loadavg.write_text("1.20 0.50 0.20 1/300 4242\n")  # an install just ended: only us
    assert other_work(loadavg) == 0.0
    loadavg.write_text("1.20 0.50 0.20 3/300 4242\n")  # two others runnable now
    assert other_work(loadavg) == 1.2
    assert other_work(tmp_path / "absent") == 1.2
    assert competing_load(2, planned=2, load=0.0) is None
    assert "the load is 1.2 on 2 cores" in (competing_load(2, planned=2, load=1.2) or "")


def test_device_type_asks_torch_only_where_a_driver_runs(monkeypatch, tmp_path) -> None:
    monkeypatch.setattr(hardware, "NVIDIA_CONTROL", tmp_path / "absent")
    assert [device_type(n) for n in ("auto", "cpu", "cuda", "cuda:1")] == [
        "cpu",
        "cpu",
        "cuda",
        "cuda",
    ]


@pytest.mark.slow
def test_the_thread_bench_times_every_case_in_its_own_process() -> None:
    result = run_thread_bench(0.0625, 2, "fp32", threads=(1,), competitors=(0, 1), seconds=0.3)
    cases = {(c["threads"], c["wait_policy"], c["competitors"]) for c in result["cases"]}
    assert cases == {(1, p, c) for p in ("default", "PASSIVE") for c in (0, 1)}
    assert all(c["updates_per_s"] > 0 for c in result["cases"])
    for busy, best in result["fastest_by_competitors"].items():
        rates = [c["updates_per_s"] for c in result["cases"] if c["competitors"] == int(busy)]
        assert best["updates_per_s"] == max(rates)
