"""Metric definitions: per-process registries, the next free port, scraping by name."""

from __future__ import annotations

import socket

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
