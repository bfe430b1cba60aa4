"""Prometheus metric definitions shared by the services, and the /metrics HTTP server.

Each process builds its metrics on its own CollectorRegistry (never the global one), one
class per service, so that several roles in one process (``gspl serve``) share a registry
and one HTTP port without clashing. Names follow ``gspl_<service>_<what>``; counters get
Prometheus' ``_total`` suffix when exposed.
"""

from __future__ import annotations

import urllib.request
from collections.abc import Callable, Iterable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server
from prometheus_client.parser import text_string_to_metric_families

PORT_TRIES = 100
"""How many consecutive ports start_metrics_server tries before giving up."""

GOAL_KINDS = ("subgoal", "end_goal")
"""Values of the ``kind`` label of the per-goal actor counters."""
WEIGHTS_REJECT_REASONS = (
    "malformed",
    "unauthenticated",
    "unknown_nonce",
    "stale_incarnation",
    "stale_version",
    "shape",
    "non_finite",
)
"""Values of the ``reason`` label of gspl_actor_weights_rejected (``weights_inbox``)."""
ACT_RETRIES = ("unanswered", "refused", "bad_reply")
"""Values of the ``reason`` label of gspl_actor_act_retries: no valid reply in time, a
signed refusal, a signed reply that does not answer the request."""
INFERENCE_OUTCOMES = ("answered", "not_ready", "busy", "internal")
"""Values of the ``outcome`` label of gspl_inference_requests (a malformed request counts in
gspl_inference_malformed_messages instead)."""
REPLY_REJECT_REASONS = ("too_large", "unsigned", "bad_signature", "wrong_nonce")
"""Values of the ``reason`` label of the replies-rejected counters (``signed_replies``)."""


def _replies_rejected(role: str, kinds: tuple[str, ...], registry: CollectorRegistry) -> Counter:
    """The counter of signed replies a role refused (replay's; the inference role's for
    kind ``act``), by query kind and reason, every series at 0 from the start."""
    counter = Counter(
        f"gspl_{role}_replies_rejected",
        f"Signed replies refused unread, by query kind {'|'.join(kinds)} and reason "
        + "|".join(REPLY_REJECT_REASONS),
        ["kind", "reason"],
        registry=registry,
    )
    for kind in kinds:
        for reason in REPLY_REJECT_REASONS:
            counter.labels(kind=kind, reason=reason)
    return counter


class ReplayMetrics:
    """Metrics of the replay service."""

    def __init__(self, registry: CollectorRegistry) -> None:
        r = registry
        self.episodes = Gauge("gspl_replay_episodes", "Episodes stored", registry=r)
        self.steps = Gauge("gspl_replay_steps", "Transitions (steps) stored", registry=r)
        self.inserts = Counter(
            "gspl_replay_inserts", "Episodes accepted by the insert protocol", registry=r
        )
        self.inserted_steps = Counter(
            "gspl_replay_inserted_steps", "Transitions accepted by the insert protocol", registry=r
        )
        self.samples = Counter("gspl_replay_samples", "Transitions sampled", registry=r)
        self.samples_per_insert = Gauge(
            "gspl_replay_samples_per_insert",
            "Sampled transitions per inserted transition beyond the minimum size",
            registry=r,
        )
        self.rate_limited = Counter(
            "gspl_replay_rate_limited",
            "Requests refused by the samples-per-insert limiter",
            ["side"],
            registry=r,
        )
        self.malformed = Counter(
            "gspl_replay_malformed_messages", "Messages that failed to decode", registry=r
        )
        self.duplicates = Counter(
            "gspl_replay_duplicate_episodes",
            "Resent episodes recognised and not stored twice",
            registry=r,
        )
        self.status_queries = Counter(
            "gspl_replay_status_queries",
            "Status queries by outcome: answered, or refused busy (queue full)",
            ["outcome"],
            registry=r,
        )
        self.status_snapshots = Counter(
            "gspl_replay_status_snapshots",
            "Run statuses taken under the core's lock to answer queued status queries",
            registry=r,
        )
        self.restored_episodes = Gauge(
            "gspl_replay_restored_episodes", "Episodes restored from segments", registry=r
        )
        self.restoring = Gauge(
            "gspl_replay_restoring", "1 while segments are being restored", registry=r
        )
        self.run_env_steps = Gauge(
            "gspl_replay_run_env_steps",
            "Env steps of the whole run (every stored episode, restarts included)",
            registry=r,
        )
        self.run_episodes = Gauge(
            "gspl_replay_run_episodes", "Episodes of the whole run stored so far", registry=r
        )
        self.recent_success = Gauge(
            "gspl_replay_recent_success",
            "End-goal success over the last 100 stored episodes",
            registry=r,
        )
        self.recent_progress = Gauge(
            "gspl_replay_recent_progress",
            "End-goal progress over the last 100 stored episodes",
            registry=r,
        )
        self.run_goal_attempts = Gauge(
            "gspl_replay_run_goal_attempts",
            "Attempts at a goal over the whole run, by kind subgoal|end_goal",
            ["goal", "kind"],
            registry=r,
        )
        self.run_goal_successes = Gauge(
            "gspl_replay_run_goal_successes",
            "Goals reached over the whole run, by kind subgoal|end_goal",
            ["goal", "kind"],
            registry=r,
        )
        for side in ("insert", "sample"):
            self.rate_limited.labels(side=side)


class LearnerMetrics:
    """Metrics of the learner service."""

    def __init__(self, registry: CollectorRegistry) -> None:
        r = registry
        self.updates = Counter("gspl_learner_updates", "Optimizer updates", registry=r)
        self.updates_per_s = Gauge(
            "gspl_learner_updates_per_s", "Recent optimizer updates per second", registry=r
        )
        self.loss = Gauge("gspl_learner_loss", "TD loss of the last update", registry=r)
        self.target_syncs = Counter(
            "gspl_learner_target_syncs", "Hard copies into the target network", registry=r
        )
        self.weights_version = Gauge(
            "gspl_learner_weights_version", "Version of the last published weights", registry=r
        )
        self.checkpoints = Counter("gspl_learner_checkpoints", "Checkpoints written", registry=r)
        self.sample_latency = Histogram(
            "gspl_learner_sample_latency_seconds",
            "Time from a sample request to its batch",
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0),
            registry=r,
        )
        self.sample_refused = Counter(
            "gspl_learner_sample_refused",
            "Sample requests answered not_ready, rate_limited or not at all",
            ["reason"],
            registry=r,
        )
        self.malformed = Counter(
            "gspl_learner_malformed_messages", "Messages that failed to decode", registry=r
        )
        self.replies_rejected = _replies_rejected("learner", ("sample", "status"), r)
        self.eval_success = Gauge(
            "gspl_eval_success",
            "Greedy success of the latest evaluation, by end goal (all: the mean)",
            ["goal"],
            registry=r,
        )
        self.eval_progress = Gauge(
            "gspl_eval_progress", "Mean greedy progress of the latest evaluation", registry=r
        )
        self.eval_env_steps = Gauge(
            "gspl_eval_env_steps", "Run env steps at the latest evaluation", registry=r
        )
        self.run_env_steps = Gauge(
            "gspl_learner_run_env_steps", "Run env steps as replay last reported them", registry=r
        )
        self.run_env_steps_per_s = Gauge(
            "gspl_learner_run_env_steps_per_s",
            "Run env steps per second since the learner started",
            registry=r,
        )
        self.updates_per_env_step = Gauge(
            "gspl_learner_updates_per_env_step",
            "Optimizer updates per run env step beyond learning_starts (the measured ratio)",
            registry=r,
        )
        self.epsilon = Gauge(
            "gspl_learner_epsilon", "Exploration rate at the run's env steps", registry=r
        )
        self.precision = Gauge(
            "gspl_learner_precision",
            "1 for the precision the learner runs at, and how it was chosen",
            ["precision", "source"],
            registry=r,
        )
        self.precision_rate = Gauge(
            "gspl_learner_precision_updates_per_s",
            "Updates/s of each precision as measured when the precision was chosen",
            ["precision"],
            registry=r,
        )
        self.threads = Gauge("gspl_learner_threads", "Torch threads of the learner", registry=r)


class ActorMetrics:
    """Metrics of one actor process."""

    def __init__(self, registry: CollectorRegistry) -> None:
        r = registry
        self.env_steps = Counter("gspl_actor_env_steps", "Environment steps", registry=r)
        self.env_steps_per_s = Gauge(
            "gspl_actor_env_steps_per_s", "Recent environment steps per second", registry=r
        )
        self.episodes = Counter("gspl_actor_episodes", "Episodes finished", registry=r)
        self.confirmed = Counter(
            "gspl_actor_episodes_confirmed",
            "Episodes replay confirmed it holds (stored now or a duplicate of a stored one)",
            registry=r,
        )
        self.goal_attempts = Counter(
            "gspl_actor_goal_attempts",
            "Attempts at a goal (structure name), by kind subgoal|end_goal",
            ["goal", "kind"],
            registry=r,
        )
        self.goal_successes = Counter(
            "gspl_actor_goal_successes",
            "Goals reached (structure name), by kind subgoal|end_goal",
            ["goal", "kind"],
            registry=r,
        )
        self.policy_version = Gauge(
            "gspl_actor_policy_version", "Weights version the actor acts with", registry=r
        )
        self.policy_lag = Gauge(
            "gspl_actor_policy_lag",
            "Newest accepted (authenticated, valid) weights version minus the version acted with",
            registry=r,
        )
        self.buffered_episodes = Gauge(
            "gspl_actor_buffered_episodes", "Episodes waiting for replay to confirm", registry=r
        )
        self.malformed = Counter(
            "gspl_actor_malformed_messages", "Messages that failed to decode", registry=r
        )
        self.replies_rejected = _replies_rejected("actor", ("insert", "status", "act"), r)
        self.act_retries = Counter(
            "gspl_actor_act_retries",
            "Action requests to the inference role retried, by reason: " + "|".join(ACT_RETRIES),
            ["reason"],
            registry=r,
        )
        for reason in ACT_RETRIES:
            self.act_retries.labels(reason=reason)
        self.weights_rejected = Counter(
            "gspl_actor_weights_rejected",
            "Weights payloads dropped, by reason: " + "|".join(WEIGHTS_REJECT_REASONS),
            ["reason"],
            registry=r,
        )
        for reason in WEIGHTS_REJECT_REASONS:
            self.weights_rejected.labels(reason=reason)

    def goal_attempt(self, goal: str, kind: str, success: bool) -> None:
        """Count one attempt at ``goal`` (kind "subgoal" or "end_goal") and its outcome; the
        successes series exists (at 0) from the first attempt, so rates can be computed."""
        if kind not in GOAL_KINDS:
            raise ValueError(f"goal kind must be one of {GOAL_KINDS}, got {kind!r}")
        self.goal_attempts.labels(goal=goal, kind=kind).inc()
        self.goal_successes.labels(goal=goal, kind=kind).inc(int(success))


JSONL_TO_PROMETHEUS: dict[str, str] = {
    "env_steps": "gspl_replay_run_env_steps",
    "episodes": "gspl_replay_run_episodes",
    "updates": "gspl_learner_updates_total",
    "target_syncs": "gspl_learner_target_syncs_total",
    "replay_episodes": "gspl_replay_episodes",
    "charts/epsilon": "gspl_learner_epsilon",
    "charts/SPS": "gspl_learner_run_env_steps_per_s",
    "charts/updates_per_env_step": "gspl_learner_updates_per_env_step",
    "charts/success_rate": "gspl_replay_recent_success",
    "charts/progress": "gspl_replay_recent_progress",
    "losses/td_loss": "gspl_learner_loss",
    "goals/attempts": 'gspl_replay_run_goal_attempts{kind="end_goal"}',
    "goals/successes": 'gspl_replay_run_goal_successes{kind="end_goal"}',
    "subgoals/attempts": 'gspl_replay_run_goal_attempts{kind="subgoal"}',
    "subgoals/successes": 'gspl_replay_run_goal_successes{kind="subgoal"}',
    "eval/success": 'gspl_eval_success{goal="all"}',
    "eval/progress": "gspl_eval_progress",
    "eval/worst_goal": "gspl_eval_success (the goal label of the lowest value)",
    "eval/per_goal": "gspl_eval_success",
    "eval/env_steps": "gspl_eval_env_steps",
}
"""Each name of a run's ``metrics.jsonl`` record and the Prometheus series that shows the
same figure live (``losses/td_loss`` is a mean over the record's updates, the gauge the
last update's loss; ``eval/env_steps`` is the ``env_steps`` of an ``eval`` record)."""


class InferenceMetrics:
    """Metrics of the inference role (central inference, in the learner's process)."""

    def __init__(self, registry: CollectorRegistry) -> None:
        r = registry
        self.requests = Counter(
            "gspl_inference_requests",
            "Valid action requests, by outcome " + "|".join(INFERENCE_OUTCOMES),
            ["outcome"],
            registry=r,
        )
        for outcome in INFERENCE_OUTCOMES:
            self.requests.labels(outcome=outcome)
        self.malformed = Counter(
            "gspl_inference_malformed_messages",
            "Action requests refused as malformed (size, nonce, decoding, values)",
            registry=r,
        )
        self.observations = Counter(
            "gspl_inference_observations", "Observations answered", registry=r
        )
        self.batch_size = Histogram(
            "gspl_inference_batch_observations",
            "Observations per forward pass",
            buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256),
            registry=r,
        )
        self.policy_version = Gauge(
            "gspl_inference_policy_version",
            "Weights version the inference role acts with",
            registry=r,
        )


class PlannerMetrics:
    """Metrics of the planner service."""

    def __init__(self, registry: CollectorRegistry) -> None:
        r = registry
        self.queries = Counter(
            "gspl_planner_queries", "Plan queries answered, by outcome", ["outcome"], registry=r
        )
        self.malformed = Counter(
            "gspl_planner_malformed_messages", "Queries that were not a valid request", registry=r
        )
        for outcome in ("plan", "error"):
            self.queries.labels(outcome=outcome)


class RouterMetrics:
    """Metrics of the run's Zenoh router, read from its session at each scrape."""

    def __init__(self, registry: CollectorRegistry, clients: Callable[[], int]) -> None:
        self.clients = Gauge(
            "gspl_router_clients", "Client sessions connected to the router", registry=registry
        )
        self.clients.set_function(clients)


def start_metrics_server(
    first_port: int, registry: CollectorRegistry, host: str = "0.0.0.0"
) -> tuple[int, str]:
    """Serve ``registry`` on /metrics at the first free port from ``first_port``.

    ``first_port`` 0 takes any free port. Returns (port, url); the server runs on a
    daemon thread for the life of the process. Raises OSError naming the range tried.
    """
    ports: Iterable[int] = (
        [0] if first_port == 0 else range(first_port, min(first_port + PORT_TRIES, 65536))
    )
    last: OSError | None = None
    for port in ports:
        try:
            server, _ = start_http_server(port, addr=host, registry=registry)
        except OSError as e:
            last = e
            continue
        actual = server.server_port
        return actual, f"http://127.0.0.1:{actual}/metrics"
    raise OSError(f"no free metrics port in {first_port}..{first_port + PORT_TRIES - 1}: {last}")


def scrape(url: str, timeout: float = 2.0) -> dict[str, float]:
    """Fetch a /metrics page: {sample: value}, a sample written ``name{k="v",...}``.

    Labels appear sorted by name, e.g. ``gspl_replay_rate_limited_total{side="insert"}``;
    the ``*_created`` timestamps are left out.
    """
    with urllib.request.urlopen(url, timeout=timeout) as response:
        text = response.read().decode("utf-8")
    values: dict[str, float] = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            if s.name.endswith("_created"):
                continue
            labels = ",".join(f'{k}="{v}"' for k, v in sorted(s.labels.items()))
            values[f"{s.name}{{{labels}}}" if labels else s.name] = s.value
    return values
