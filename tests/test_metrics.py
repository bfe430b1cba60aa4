"""Metric definitions: per-process registries, the next free port, scraping by name."""

from __future__ import annotations

import socket
from dataclasses import replace

import pytest
from prometheus_client import CollectorRegistry

from common.metrics import (
    ActorMetrics,
    LearnerMetrics,
    PlannerMetrics,
    ReplayMetrics,
    scrape,
    start_metrics_server,
)


def test_all_services_share_one_registry_and_one_page():
    registry = CollectorRegistry()
    actor, replay = ActorMetrics(registry), ReplayMetrics(registry)
    learner, planner = LearnerMetrics(registry), PlannerMetrics(registry)
    actor.env_steps.inc(7)
    actor.goal_attempt("c__", "subgoal", success=True)
    actor.goal_attempt("c_c", "end_goal", success=False)
    replay.rate_limited.labels(side="insert").inc()
    learner.sample_latency.observe(0.02)
    planner.malformed.inc(2)
    _, url = start_metrics_server(0, registry)
    values = scrape(url)
    assert values["gspl_actor_env_steps_total"] == 7
    assert values['gspl_actor_goal_attempts_total{goal="c__",kind="subgoal"}'] == 1
    assert values['gspl_actor_goal_successes_total{goal="c__",kind="subgoal"}'] == 1
    assert values['gspl_actor_goal_attempts_total{goal="c_c",kind="end_goal"}'] == 1
    assert values['gspl_actor_goal_successes_total{goal="c_c",kind="end_goal"}'] == 0
    assert values['gspl_replay_rate_limited_total{side="insert"}'] == 1
    assert values['gspl_replay_rate_limited_total{side="sample"}'] == 0
    assert values["gspl_learner_sample_latency_seconds_count"] == 1
    assert values["gspl_planner_malformed_messages_total"] == 2
    assert not any(name.endswith("_created") for name in values)


def test_a_busy_port_moves_the_server_to_the_next_one():
    with socket.socket() as blocker:
        blocker.bind(("0.0.0.0", 0))
        blocker.listen()
        busy = blocker.getsockname()[1]
        port, url = start_metrics_server(busy, CollectorRegistry())
    assert port > busy
    assert url == f"http://127.0.0.1:{port}/metrics"


def test_goal_kind_must_be_subgoal_or_end_goal():
    with pytest.raises(ValueError, match="goal kind must be one of"):
        ActorMetrics(CollectorRegistry()).goal_attempt("c__", "final", success=True)


def test_every_jsonl_name_maps_to_a_defined_prometheus_series(tmp_path):
    """The table of ``common.metrics`` covers every name a run record writes, and every
    series it names exists in the services' registries."""
    import re

    from common.config import load_config
    from common.metrics import (
        JSONL_TO_PROMETHEUS,
        ActorMetrics,
        LearnerMetrics,
        ReplayMetrics,
    )
    from common.model import QNetwork
    from common.run_dir import RunDir
    from common.wire import RunStatus
    from services.learner.ddqn import DDQNLearner
    from services.learner.run_record import RunRecorder

    cfg = load_config("smoke")
    run = RunDir("table", tmp_path)
    recorder = RunRecorder(
        cfg,
        run,
        lambda model, steps: {
            "eval/success": 0.5,
            "eval/progress": 0.5,
            "eval/worst_goal": "c_c",
            "eval/per_goal": {"c_c": 0.5},
        },
    )
    status = RunStatus(300, 75, 75, 300, 100, False, 0.5, 0.5, {}, {}, {}, {})
    learner = DDQNLearner(QNetwork(10, 0.03, 0.04), replace(cfg.learner, precision="fp32"))
    record = recorder.log(status, learner)
    recorder.start_eval(learner.online, 300)
    evals = [r for r in run.read_metrics() if r.get("event") == "eval"]
    names = set(record) | {f"eval/{k}" if k == "env_steps" else k for k in evals[0]}
    names -= {"time", "event"}
    assert names == set(JSONL_TO_PROMETHEUS)
    registry = CollectorRegistry()
    for metrics in (ReplayMetrics, LearnerMetrics, ActorMetrics):
        metrics(registry)
    defined = set()
    for family in registry.collect():
        defined |= {s.name for s in family.samples} | {family.name}
    for jsonl, series in JSONL_TO_PROMETHEUS.items():
        base = re.match(r"[a-z_]+", series).group(0)
        assert base in defined, f"{jsonl} -> {series}: no such series"
