"""The cluster supervisor, cluster files and dashboard figures, with stand-in child processes.

The children are a small shell script in place of the Python interpreter: it prints a
ready line like a service and waits; on SIGTERM it appends its role to a file and exits.
The role named in ``FAIL_ROLE`` instead prints a refusal and exits 1 at once.
"""

from __future__ import annotations

import io
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from pathlib import Path

import cluster_testing as ct
import pytest
from rich.console import Console
from typer.testing import CliRunner

from services.cli import cluster_cmd
from services.cli.main import app
from services.cluster import processes
from services.cluster.cluster_file import (
    ClusterState,
    ProcessRecord,
    read_cluster,
    read_scale,
    write_cluster,
    write_scale,
)
from services.cluster.dashboard import build_snapshot, labelled, render, summary_line
from services.cluster.processes import LaunchSpec, next_free_port
from services.cluster.supervisor import Supervisor, restart_delay

FAKE = """#!/bin/bash
# argv: -m services.cli.main ROLE --run NAME ... --metrics-port PORT
role="$3"
port="${@: -1}"
if [ "$role" = "$FAIL_ROLE" ]; then
    echo "gspl $role: refusing the config: bad value"
    exit 1
fi
trap 'echo "$role" >> "$ORDER_FILE"; exit 0' TERM
echo "gspl $role ready: role=$role pid=$$ metrics=http://127.0.0.1:$port/metrics zenoh=x"
sleep 60 &
wait $!
"""


def _until(what: str, check: Callable[[], bool], sup: Supervisor, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sup.tick()
        if check():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}: {read_cluster(sup.run_path)}")


@pytest.fixture
def fake_python(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    script = tmp_path / "fake-python"
    script.write_text(FAKE)
    script.chmod(script.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("ORDER_FILE", str(tmp_path / "order"))
    return script


def _supervisor(script: Path, tmp_path: Path, **limits: float) -> Supervisor:
    spec = LaunchSpec(run="t", preset="smoke", overrides=("cluster.actors=2",), python=str(script))
    run_path = tmp_path / "runs" / "t"
    run_path.mkdir(parents=True)
    port = next_free_port(20000, set())
    return Supervisor(spec, run_path, 2, port, "tcp/127.0.0.1:1", tmp_path, **limits)


@pytest.fixture
def supervisor(fake_python: Path, tmp_path: Path):
    sup = _supervisor(fake_python, tmp_path)
    yield sup
    for child in sup.children + sup.retiring:
        child.signal(signal.SIGKILL)


def _running(sup: Supervisor) -> list[ProcessRecord]:
    return [p for p in read_cluster(sup.run_path).processes if p.state == "running"]


def test_launch_restart_scale_and_ordered_stop(supervisor: Supervisor, tmp_path: Path) -> None:
    sup = supervisor
    write_scale(sup.run_path, 5)  # left by a killed run: must not be followed
    sup.start()
    _until("all running", lambda: len(_running(sup)) == 4, sup)
    state = read_cluster(sup.run_path)
    assert state.supervisor_pid == os.getpid() and state.actors_target == 2
    assert [(p.role, p.id) for p in state.processes] == [
        ("replay", 0),
        ("learner", 0),
        ("actor", 0),
        ("actor", 1),
    ]
    ports = [int(p.metrics_url.rsplit(":", 1)[1].split("/")[0]) for p in state.processes]
    assert len(set(ports)) == 4
    assert all(p.zenoh == "tcp/127.0.0.1:1" and p.restarts == 0 for p in state.processes)
    replay_args = sup.spec.argv("replay", 0, 1)
    assert replay_args[-2:] == ["--metrics-port", "1"] and "--id" not in replay_args
    assert sup.spec.argv("actor", 3, 1)[3:7] == ["actor", "--run", "t", "--id"]

    victim = next(p for p in state.processes if p.role == "actor" and p.id == 1)
    os.kill(victim.pid, signal.SIGKILL)

    def restarted() -> bool:
        record = next(p for p in _running(sup) if (p.role, p.id) == ("actor", 1))
        return record.restarts == 1 and record.pid != victim.pid

    _until("actor 1 restarted", lambda: _safe(restarted), sup)
    assert sup.restarts == 1

    write_scale(sup.run_path, 3)
    _until("three actors", lambda: len([p for p in _running(sup) if p.role == "actor"]) == 3, sup)
    assert sorted(c.ident for c in sup.actors()) == [0, 1, 2]
    write_scale(sup.run_path, 1)
    _until(
        "one actor left",
        lambda: [p.id for p in read_cluster(sup.run_path).processes if p.role == "actor"] == [0],
        sup,
    )
    assert read_cluster(sup.run_path).actors_target == 1
    assert (tmp_path / "order").read_text().split() == ["actor", "actor"]

    pids = [p.pid for p in read_cluster(sup.run_path).processes]
    sup.stop()
    assert (tmp_path / "order").read_text().split() == ["actor"] * 3 + ["learner", "replay"]
    assert not (sup.run_path / "cluster.json").exists()
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_up_stops_the_run_when_a_process_keeps_exiting(
    fake_python: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A learner that always exits 1 is restarted cluster.max_restarts times, then `gspl up`
    names it, shows its exit code and last log lines, stops the others as on Ctrl-C and
    exits 3."""
    monkeypatch.setenv("FAIL_ROLE", "learner")
    monkeypatch.setattr(processes, "LaunchSpec", partial(LaunchSpec, python=str(fake_python)))
    monkeypatch.setattr(cluster_cmd, "_supervisor_stop_event", threading.Event)
    root = tmp_path / "runs"
    args = ["up", "--run", "t", "--actors", "2", "--preset", "smoke", "--no-tui"]
    args += ["--root", str(root), "--set", f"cluster.metrics_port={next_free_port(20000, set())}"]
    limits = ["cluster.max_restarts=2", "cluster.restart_window_s=60"]
    result = CliRunner().invoke(app, [*args, *(a for kv in limits for a in ("--set", kv))])
    assert result.exit_code == cluster_cmd.GAVE_UP_EXIT == 3, result.output
    assert "learner-0 exited 3 times within 60 s (last exit code 1)" in result.stderr
    assert f"last lines of {root / 't' / 'logs' / 'learner-0.log'}:" in result.stderr
    assert "  gspl learner: refusing the config: bad value" in result.stderr
    assert (tmp_path / "order").read_text().split() == ["actor", "actor", "replay"]
    assert not (root / "t" / "cluster.json").exists()


def test_a_process_exiting_less_often_than_the_limit_is_restarted(
    fake_python: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Exits at least 1 s apart (the backoff) never make 2 within a 0.5 s window, so a
    limit of 1 restart per 0.5 s never stops an actor restarted twice."""
    monkeypatch.setenv("FAIL_ROLE", "actor")
    sup = _supervisor(fake_python, tmp_path, max_restarts=1, restart_window_s=0.5)
    try:
        sup.start()
        _until(
            "two restarts of each actor", lambda: min(c.restarts for c in sup.actors()) >= 2, sup
        )
        assert sup.gave_up is None
    finally:
        sup.stop()


def test_a_process_exiting_too_often_is_given_up_on(
    fake_python: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("FAIL_ROLE", "actor")
    sup = _supervisor(fake_python, tmp_path, max_restarts=0)
    try:
        sup.start()
        _until("giving up", lambda: sup.gave_up is not None, sup)
        assert sup.gave_up is not None and sup.gave_up.name in ("actor-0", "actor-1")
        assert (sup.gave_up.exit_code, sup.gave_up.exits) == (1, 1)
        assert sup.gave_up.log_tail == ("gspl actor: refusing the config: bad value",)
        assert sup.restarts == 0
    finally:
        sup.stop()
    with pytest.raises(ValueError, match="max_restarts >= 0"):
        _supervisor(fake_python, tmp_path / "bad", max_restarts=-1)


def _safe(check: Callable[[], bool]) -> bool:
    """``check()``, False while the record it looks for is missing (between restarts)."""
    try:
        return check()
    except StopIteration:
        return False


def test_restart_delay_doubles_up_to_the_cap() -> None:
    assert [restart_delay(n) for n in (1, 2, 3, 4, 5, 6, 7)] == [1, 2, 4, 8, 16, 30, 30]
    with pytest.raises(ValueError, match="crash streak"):
        restart_delay(0)


def test_cluster_and_scale_files_round_trip(tmp_path: Path) -> None:
    record = ProcessRecord("actor", 3, 42, "http://x/metrics", "tcp/a:1", 2, "running", "l.log")
    state = ClusterState("r", 7, "tcp/a:1", 4, 1.5, 2.5, [record])
    write_cluster(tmp_path, state)
    assert read_cluster(tmp_path) == state
    (tmp_path / "cluster.json").write_text("{")
    with pytest.raises(ValueError, match="cluster.json is not a valid cluster file"):
        read_cluster(tmp_path)
    with pytest.raises(FileNotFoundError, match="no running cluster"):
        read_cluster(tmp_path / "missing")
    assert read_scale(tmp_path) is None
    write_scale(tmp_path, 5)
    assert read_scale(tmp_path) == 5
    for bad in ('{"actors": -1}', '{"actors": true}', '{"actors": "2"}', "[]", "{"):
        (tmp_path / "scale.json").write_text(bad)
        assert read_scale(tmp_path) is None, bad
    with pytest.raises(ValueError, match="actor count"):
        write_scale(tmp_path, -1)


def test_launch_spec_command_lines() -> None:
    spec = LaunchSpec("r", "cpu", Path("/c.toml"), ("a.b=1",), Path("/runs"), python="py")
    assert spec.argv("learner", 0, 9101) == [
        *("py", "-m", "services.cli.main", "learner", "--run", "r", "--preset", "cpu"),
        *("--config", "/c.toml", "--set", "a.b=1", "--root", "/runs", "--metrics-port", "9101"),
    ]
    assert spec.argv("actor", 2, 9102) == [
        *("py", "-m", "services.cli.main", "actor", "--run", "r", "--id", "2"),
        *("--preset", "cpu", "--config", "/c.toml", "--set", "a.b=1", "--root", "/runs"),
        *("--metrics-port", "9102"),
    ]
    with pytest.raises(ValueError, match="unknown role 'planer'"):
        spec.argv("planer", 0, 1)


def _goal_gauges(counts: dict[tuple[str, str], tuple[int, int]]) -> dict[str, float]:
    page = {}
    for (goal, kind), (attempts, successes) in counts.items():
        labels = f'{{goal="{goal}",kind="{kind}"}}'
        page[f"gspl_replay_run_goal_attempts{labels}"] = float(attempts)
        page[f"gspl_replay_run_goal_successes{labels}"] = float(successes)
    return page


def test_snapshot_reads_run_totals_from_replay_and_rates_from_actors() -> None:
    """The run's steps, episodes and per-goal tallies come from replay, so they never fall
    when an actor leaves (they fell from 15,970 to 8,076 steps when summed over the actors
    alive, issue #9); steps/s and policy lag come from the actors alive."""
    actor = {"gspl_actor_env_steps_total": 100.0, "gspl_actor_episodes_total": 25.0}
    counts = {("c_c", "end_goal"): (10, 5), ("_b_", "end_goal"): (2, 0), ("c__", "subgoal"): (4, 3)}
    pages = {
        "actor": [
            {**actor, "gspl_actor_env_steps_per_s": 10.0, "gspl_actor_policy_lag": 1.0},
            {**actor, "gspl_actor_env_steps_per_s": 5.5, "gspl_actor_policy_lag": 3.0},
        ],
        "replay": [
            {
                "gspl_replay_episodes": 250.0,
                "gspl_replay_steps": 1000.0,
                "gspl_replay_run_env_steps": 15_970.0,
                "gspl_replay_run_episodes": 4000.0,
                **_goal_gauges(counts),
            },
        ],
        "learner": [
            {
                "gspl_learner_updates_total": 40.0,
                "gspl_learner_updates_per_s": 2.5,
                "gspl_learner_loss": 0.125,
                "gspl_learner_weights_version": 8.0,
                "gspl_eval_env_steps": 15_000.0,
                'gspl_eval_success{goal="all"}': 0.9,
                'gspl_eval_success{goal="c_c"}': 0.7,
                'gspl_learner_precision{precision="bf16",source="measured"}': 1.0,
                'gspl_learner_precision_updates_per_s{precision="fp32"}': 2.75,
                'gspl_learner_precision_updates_per_s{precision="bf16"}': 5.25,
                "gspl_learner_threads": 1.0,
            }
        ],
    }
    s = build_snapshot(pages, actors_target=3, restarts=2, replay_capacity=1000)
    assert (s.actors_alive, s.actors_target, s.restarts) == (2, 3, 2)
    assert (s.env_steps, s.env_steps_per_s, s.episodes) == (15_970.0, 15.5, 4000.0)
    assert (s.replay_episodes, s.replay_fill, s.replay_steps) == (250.0, 0.25, 1000.0)
    assert (s.updates, s.updates_per_s, s.loss, s.weights_version) == (40.0, 2.5, 0.125, 8.0)
    assert s.policy_lag == 3.0 and s.samples_per_insert is None
    assert s.eval_success == {"all": 0.9, "c_c": 0.7} and s.eval_env_steps == 15_000.0
    rates = {(g.goal, g.kind): (g.attempts, g.successes, g.rate) for g in s.goals}
    assert rates == {
        ("c_c", "end_goal"): (10.0, 5.0, 0.5),
        ("_b_", "end_goal"): (2.0, 0.0, 0.0),
        ("c__", "subgoal"): (4.0, 3.0, 0.75),
    }
    assert s.success_rate("end_goal") == pytest.approx(5 / 12)
    line = summary_line(s, 12.0)
    assert "actors 2/3" in line and "15.5/s" in line and "v8" in line and "end 41.7%" in line
    assert "eval 90.0% at 15,000" in line
    assert s.precision == "bf16" and s.learner_threads == 1.0
    assert "bf16 (bf16 5.25/s, fp32 2.75/s) x1" in line
    warned = summary_line(replace(s, load_warning="the 1-minute load average is 5.0"), 12.0)
    assert warned.endswith("| warning: the 1-minute load average is 5.0")
    one_left = build_snapshot({**pages, "actor": pages["actor"][:1]}, 3, 2, 1000)
    assert (one_left.env_steps, one_left.episodes) == (15_970.0, 4000.0)
    out = io.StringIO()
    Console(file=out, width=120).print(render(s, "demo", 12.0))
    text = out.getvalue()
    assert "c_c" in text and "50.0%" in text and "75.0%" in text and "'demo'" in text
    assert "greedy" in text and "15,000" in text and "70.0%" in text
    assert "precision" in text and "bf16 (bf16 5.25/s, fp32 2.75/s)" in text
    empty = build_snapshot({}, 1, 0, 10)
    assert empty.actors_alive == 0 and empty.replay_fill is None
    assert empty.success_rate("end_goal") is None and "replay - ep" in summary_line(empty, 0)


def test_labelled_parses_label_sets() -> None:
    page = {
        'gspl_actor_goal_attempts_total{goal="c_c,_b_",kind="end_goal"}': 3.0,
        "gspl_actor_goal_attempts_total": 9.0,
        'gspl_other{goal="x"}': 1.0,
    }
    assert list(labelled(page, "gspl_actor_goal_attempts_total")) == [
        ({"goal": "c_c,_b_", "kind": "end_goal"}, 3.0),
        ({}, 9.0),
    ]
    assert list(labelled(page, "missing")) == []


def test_guard_stops_the_child_when_its_parent_dies() -> None:
    code = (
        "import os, subprocess, sys, time\n"
        "guard = [sys.executable, '-m', 'services.cluster.guard', str(os.getpid())]\n"
        "child = subprocess.Popen([*guard, '/bin/sleep', '60'])\n"
        "print(child.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        ct.wait_for(
            "the guard to exec the command",
            lambda: Path(f"/proc/{child}/cmdline").read_bytes().startswith(b"/bin/sleep"),
            10.0,
        )
        parent.kill()
        parent.wait()
        ct.wait_for("the orphaned child to stop", lambda: not ct.running(child), 10.0)
    finally:
        parent.kill()
        parent.wait()


def test_guard_refuses_bad_arguments_and_a_dead_parent() -> None:
    usage = subprocess.run(
        [sys.executable, "-m", "services.cluster.guard", "x", "/bin/true"],
        capture_output=True,
        text=True,
    )
    assert usage.returncode != 0 and "usage:" in usage.stderr
    orphan = subprocess.run(
        [sys.executable, "-m", "services.cluster.guard", "1", "/bin/echo", "ran"],
        capture_output=True,
        text=True,
    )
    assert orphan.returncode != 0 and "has already exited" in orphan.stderr
    assert "ran" not in orphan.stdout
