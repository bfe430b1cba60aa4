"""Central inference (``cluster.inference = "central"``): through a real Zenoh session, the
inference role answers with the pixels the actor's own network would choose (same weights,
same seeds: the same actions, exploring or not), batches requests with a bounded wait,
refuses and counts malformed ones, and seals its replies for each request's nonce; the
actor refuses any other reply, waits out a missing role and follows a restarted learner."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import lz4.block
import msgpack
import numpy as np
import pytest
import torch
import zenoh
from prometheus_client import CollectorRegistry

from common.bus import Keys, open_session
from common.config import ClusterConfig, Config, ConfigError, PolicyConfig, load_config
from common.episode import Observation
from common.goal_graph import AbstractState
from common.metrics import ActorMetrics, InferenceMetrics
from common.model import load_weights
from common.network import build_network
from common.run_graph import run_graph
from common.run_secret import RunKeys
from common.signed_replies import new_nonce, open_reply, seal_reply
from common.signed_weights import new_incarnation
from common.signing import Signer
from common.wire import ActReply, ActRequest, Refusal, WeightsMessage, decode, encode
from services.actor.act_request import act_request
from services.actor.actor_loop import ActorLoop
from services.actor.episode_loop import PolicyInput
from services.actor.inference_client import CentralActions, Stopped
from services.actor.policy import Draw, Policy
from services.inference.batching import gather
from services.inference.service import InferenceService
from services.router.acl import role_grants
from tests.cluster_testing import free_port

pytestmark = pytest.mark.timeout(120)

RUN = "central"
KEYS = RunKeys.generate(RUN)
ROGUE = Signer.generate(RUN)
CFG = load_config("smoke", overrides=[f"run.name={RUN}", "cluster.inference=central"])
GRAPH = run_graph(CFG)


def weights(version: int, seed: int = 1) -> WeightsMessage:
    """A network's weights (a fixed torch seed), as the learner publishes them."""
    torch.manual_seed(seed)
    return WeightsMessage.from_state_dict(build_network(GRAPH, CFG).state_dict(), version, 0)


def inputs(rng: np.random.Generator, n: int) -> list[PolicyInput]:
    """``n`` observations in range, with random states and goals of the graph."""
    return [
        PolicyInput(
            Observation(
                rng.uniform(0, 0.1, (90, 90)).astype(np.float32),
                rng.uniform(0, 0.03, (24, 24)).astype(np.float32),
                bool(rng.integers(2)),
            ),
            AbstractState(int(rng.integers(len(GRAPH))), bool(rng.integers(2))),
            int(rng.integers(len(GRAPH))),
        )
        for _ in range(n)
    ]


def wait_for(condition: Callable[[], bool], timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.02)


@pytest.fixture(scope="module")
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(the learner's process, an actor) on loopback; the first listens on the seed."""
    cluster = ClusterConfig(zenoh_listen=f"tcp/127.0.0.1:{free_port()}")
    server = open_session(cluster, {"replay", "learner"})
    client = open_session(cluster, {"actor"})
    yield server, client
    client.close()
    server.close()


@contextmanager
def role(
    session: zenoh.Session,
    published: WeightsMessage | None,
    cfg: Config = CFG,
    incarnation: bytes | None = None,
) -> Iterator[CollectorRegistry]:
    """An inference role on ``session`` told of the ``published`` weights; its metrics."""
    registry = CollectorRegistry()
    signer, metrics = KEYS.signer("learner"), InferenceMetrics(registry)
    incarnation = incarnation or new_incarnation()
    service = InferenceService(cfg, GRAPH, signer, metrics, torch.device("cpu"), incarnation)
    if published is not None:
        service.offer(published)
    service.start(session)
    try:
        yield registry
    finally:
        service.close()


REGISTRIES: dict[int, CollectorRegistry] = {}
"""The metrics registry of each CentralActions made here, by id."""


def central(session: zenoh.Session, stop: threading.Event | None = None) -> CentralActions:
    """An actor's inference client on ``session``."""
    registry = CollectorRegistry()
    metrics = ActorMetrics(registry)
    actions = CentralActions(
        session, Keys(RUN), KEYS.learner_public, metrics, stop or threading.Event()
    )
    REGISTRIES[id(actions)] = registry
    return actions


def value(registry: CollectorRegistry, name: str, **labels: str) -> float:
    found = registry.get_sample_value(name, labels)
    assert found is not None, name
    return found


def retries(actions: CentralActions, reason: str) -> float:
    return value(REGISTRIES[id(actions)], "gspl_actor_act_retries_total", reason=reason)


class Asker(threading.Thread):
    """Asks ``actions`` for pixels in a thread: the pixels, or Stopped."""

    def __init__(self, actions: CentralActions, given: list[PolicyInput], draws: list[Draw]):
        super().__init__(daemon=True)
        self.actions, self.given, self.draws = actions, given, draws
        self.pixels: list[tuple[int, int]] | None = None
        self.stopped = False
        self.start()

    def run(self) -> None:
        try:
            self.pixels = self.actions.pixels(self.given, self.draws)
        except Stopped:
            self.stopped = True


def local_policy(published: WeightsMessage, config: PolicyConfig) -> Policy:
    network = build_network(GRAPH, CFG)
    load_weights(network, published.tensors)
    return Policy.of_network(network, GRAPH, config=config)


# -- same weights, same seeds, same actions ---------------------------------------------------


@pytest.mark.parametrize("eps", [None, 0.0, 0.5, 1.0, "per-observation"])
def test_central_actions_equal_local_ones(sessions, eps) -> None:
    server, client = sessions
    published = weights(7)
    config = PolicyConfig(random_pixel_prob=0.3)  # some draws take a random pixel
    local = local_policy(published, config)
    with role(server, published):
        remote = Policy(central(client), config)
        for batch in range(6):
            given = inputs(np.random.default_rng(batch), 1 + batch % 4)
            rate: Any = eps
            if eps == "per-observation":
                rate = [None, 0.0, 1.0, 0.4][: len(given)]
            ours, theirs = np.random.default_rng([5, batch]), np.random.default_rng([5, batch])
            expected = local.choose(given, rate, ours)
            assert remote.choose(given, rate, theirs) == expected
            assert ours.bit_generator.state == theirs.bit_generator.state
        assert remote.actions.version == 7
    if eps == 1.0:  # exploration shows: the noise moves pixels off the plain argmax
        given = inputs(np.random.default_rng(0), 8)
        greedy = local.choose(given, None, np.random.default_rng(0))
        assert local.choose(given, 1.0, np.random.default_rng(0)) != greedy


@pytest.mark.parametrize(
    "overrides",
    [[], ["policy.eps_start=0", "policy.noise_std_end=0"]],
    ids=["exploring", "not-exploring"],
)
def test_an_actor_acts_alike_with_local_and_central_inference(sessions, overrides) -> None:
    server, client = sessions
    cfg = load_config("smoke", overrides=[f"run.name={RUN}", "env.num_envs=2", *overrides])
    published = weights(3)
    local = ActorLoop(cfg, 5)
    local.load(published)
    with role(server, published, cfg):
        remote = ActorLoop(cfg, 5, actions=central(client))
        try:
            episodes = 0
            for _ in range(25):
                (steps, mine), (their_steps, theirs) = local.step(), remote.step()
                assert steps == their_steps and len(mine) == len(theirs)
                for a, b in zip(mine, theirs, strict=True):
                    ea, eb = a.message.episode, b.message.episode
                    assert np.array_equal(ea.actions, eb.actions)
                    assert np.array_equal(ea.structures, eb.structures)
                    assert a.message.policy_version == b.message.policy_version == 3
                episodes += len(mine)
            assert episodes >= 2
        finally:
            remote.close()
            local.close()
    assert remote.network is None


# -- batching ----------------------------------------------------------------------------------


def test_gather_fills_a_batch_and_carries_what_overflows() -> None:
    source: queue.Queue[int] = queue.Queue()
    for size in (2, 4, 3):
        source.put(size)
    assert gather(source, 1, lambda s: s, 6, 0.0) == ([1, 2], 4)
    assert gather(source, 4, lambda s: s, 6, 0.0) == ([4], 3)
    assert gather(source, 3, lambda s: s, 6, 0.0) == ([3], None)  # nothing queued: no wait


def test_requests_of_several_actors_share_one_forward_pass(sessions) -> None:
    server, client = sessions
    overrides = [f"run.name={RUN}", "env.num_envs=2", "cluster.inference_max_batch=6"]
    cfg = load_config("smoke", overrides=[*overrides, "cluster.inference_wait_ms=60000"])
    published = weights(2)
    local = local_policy(published, cfg.policy)
    given = [inputs(np.random.default_rng(10 + i), 2) for i in range(3)]
    draws = [[Draw(noise_std=0.3, noise_seed=i), Draw()] for i in range(3)]
    with role(server, published, cfg) as registry:
        askers = [Asker(central(client), given[i], draws[i]) for i in range(3)]
        for asker in askers:
            asker.join(60)
        batch = "gspl_inference_batch_observations"
        passes, observations = value(registry, f"{batch}_count"), value(registry, f"{batch}_sum")
    assert (passes, observations) == (1, 6)  # the batch closed when full, not at the 60 s bound
    for i, asker in enumerate(askers):
        assert asker.pixels == local.actions.pixels(given[i], draws[i])


# -- faults: no role, a restarted learner, stopping ---------------------------------------------


def test_the_actor_waits_for_a_missing_role_and_follows_a_restarted_learner(sessions) -> None:
    server, client = sessions
    actions = central(client)
    given = inputs(np.random.default_rng(3), 2)
    draws = [Draw(noise_std=0.2, noise_seed=11), Draw()]
    asker = Asker(actions, given, draws)
    wait_for(lambda: retries(actions, "unanswered") >= 2)  # nobody serves keys.act yet
    assert asker.is_alive()
    first, second = new_incarnation(), new_incarnation()
    with role(server, weights(4), incarnation=first):
        asker.join(30)
        assert asker.pixels is not None and len(asker.pixels) == 2
        assert (actions.version, actions.incarnation) == (4, first.hex())
    # the learner restarts: a new incarnation goes on from the version it last published
    with role(server, weights(5), incarnation=second):
        assert actions.pixels(given, draws) == asker.pixels  # the same weights
        assert (actions.version, actions.incarnation) == (5, second.hex())


def test_stopping_ends_the_wait_for_an_unanswering_role(sessions) -> None:
    _, client = sessions
    stop = threading.Event()
    actions = central(client, stop)
    asker = Asker(actions, inputs(np.random.default_rng(0), 1), [Draw()])
    wait_for(lambda: retries(actions, "unanswered") >= 1)
    stop.set()
    asker.join(10)
    assert not asker.is_alive() and asker.stopped and asker.pixels is None


def test_a_role_without_weights_refuses_not_ready(sessions) -> None:
    server, client = sessions
    stop = threading.Event()
    actions = central(client, stop)
    with role(server, None) as registry:
        asker = Asker(actions, inputs(np.random.default_rng(0), 1), [Draw()])
        wait_for(lambda: retries(actions, "refused") >= 1)
        stop.set()
        asker.join(10)
        outcome = "gspl_inference_requests_total"
        assert value(registry, outcome, outcome="not_ready") >= 1
        assert value(registry, outcome, outcome="answered") == 0
    assert asker.stopped


# -- trust: only the learner's key, for this request's nonce --------------------------------------

FORGERIES = {
    "rogue_key": "bad_signature",
    "unsigned": "unsigned",
    "recorded": "wrong_nonce",
    "replay_label": "bad_signature",
}
"""How a rogue peer forges its reply, and the reason the actor refuses it for."""


def forge(how: str, nonce: bytes, body: bytes) -> bytes:
    if how == "rogue_key":
        return seal_reply(ROGUE, nonce, ActReply, body, "inference")
    if how == "recorded":  # the learner's signature, for another request
        return seal_reply(KEYS.signer("learner"), new_nonce(), ActReply, body, "inference")
    if how == "replay_label":  # the learner's key, signed as another service's reply
        return seal_reply(KEYS.signer("learner"), nonce, Refusal, body)
    return body


@pytest.mark.parametrize("how", list(FORGERIES))
def test_a_rogue_peers_actions_are_refused_and_counted(sessions, how) -> None:
    server, client = sessions
    keys = Keys(RUN)

    def answer(query: zenoh.Query) -> None:
        nonce = query.attachment.to_bytes() if query.attachment is not None else b""
        request = decode(query.payload.to_bytes(), expect=ActRequest)
        pixels = np.zeros((request.size, 2), np.int16)  # every action at one corner
        body = encode(ActReply(request.request_id, 10**6, new_incarnation().hex(), pixels))
        with query:
            query.reply(keys.act, forge(how, nonce, body))

    rogue = server.declare_queryable(keys.act, answer)
    stop = threading.Event()
    actions = central(client, stop)
    registry, reason = REGISTRIES[id(actions)], FORGERIES[how]
    rejected = "gspl_actor_replies_rejected_total"
    try:
        asker = Asker(actions, inputs(np.random.default_rng(1), 2), [Draw(), Draw()])
        wait_for(lambda: value(registry, rejected, kind="act", reason=reason) >= 2)
        stop.set()
        asker.join(10)
    finally:
        rogue.undeclare()
    assert asker.stopped and actions.version == -1  # nothing taken from the rogue
    assert retries(actions, "unanswered") >= 2


# -- malformed requests -------------------------------------------------------------------------


def ask_raw(session: zenoh.Session, payload: bytes | None, attach: bool = True) -> Refusal:
    """The one reply to a raw query, which must be a refusal: checked with the learner's key
    when a nonce was attached, read unsigned otherwise."""
    nonce = new_nonce()
    replies = list(
        session.get(
            Keys(RUN).act, payload=payload, attachment=nonce if attach else None, timeout=5.0
        )
    )
    assert len(replies) == 1 and replies[0].err is not None
    body = replies[0].err.payload.to_bytes()
    if attach:
        body = bytes(open_reply(KEYS.learner_public, nonce, Refusal, body, 4096, "inference"))
    return decode(body, expect=Refusal)


def empty_request(n: int) -> ActRequest:
    """A request of ``n`` empty scenes."""
    blank = PolicyInput(
        Observation(np.zeros((90, 90), np.float32), np.zeros((24, 24), np.float32), False),
        AbstractState(0),
        0,
    )
    return act_request(0, [blank] * n, [Draw()] * n)


def with_array(request: ActRequest, name: str, array: np.ndarray) -> bytes:
    """``request`` encoded with one array swapped for ``array`` (no validation on the way)."""
    body = msgpack.unpackb(encode(request), raw=False)
    data = lz4.block.compress(np.ascontiguousarray(array).tobytes(), store_size=False)
    body[name] = {"dtype": str(array.dtype), "shape": list(array.shape), "data": data}
    return msgpack.packb(body, use_bin_type=True)


def test_malformed_requests_are_refused_with_a_reason_and_counted(sessions) -> None:
    server, client = sessions
    cfg = load_config("smoke", overrides=[f"run.name={RUN}", "cluster.inference_max_batch=4"])
    good = act_request(0, inputs(np.random.default_rng(2), 2), [Draw(), Draw()])
    nan = good.heightmaps.copy()
    nan[0, 3, 4] = np.nan
    cases = {
        "no nonce": (encode(good), False, "nonce"),
        "no payload": (None, True, "malformed act request"),
        "not msgpack": (b"\x00garbage", True, "not a valid msgpack"),
        "another kind": (encode(Refusal.of("busy")), True, "expected kind"),
        "NaN pixel": (with_array(good, "heightmaps", nan), True, "heightmaps must be finite"),
        "in-hand out of range": (
            with_array(good, "in_hands", np.full((2, 24, 24), 0.5, np.float32)),
            True,
            "in_hands must be finite and in",
        ),
        "float64 images": (
            with_array(good, "heightmaps", good.heightmaps.astype(np.float64)),
            True,
            "dtype float64",
        ),
        "holding of another length": (
            with_array(good, "holding", np.zeros(3, np.bool_)),
            True,
            "holding has shape",
        ),
        "structure outside the graph": (
            with_array(good, "structures", np.array([0, len(GRAPH)], np.int16)),
            True,
            "structures index",
        ),
        "batch too large": (encode(empty_request(5)), True, "byte bound"),  # compresses well
        "too many bytes": (b"\x00" * (1 << 21), True, "of 4 observations"),
    }
    with role(server, weights(1), cfg) as registry:
        # a valid request is answered (once the peers have met: the client retries)
        assert central(client).pixels(inputs(np.random.default_rng(2), 2), [Draw(), Draw()])
        for name, (payload, attach, fragment) in cases.items():
            refusal = ask_raw(client, payload, attach)
            assert refusal.reason == "malformed", name
            assert fragment in refusal.detail and "\n" not in refusal.detail, (name, refusal)
        assert value(registry, "gspl_inference_malformed_messages_total") == len(cases)
        assert value(registry, "gspl_inference_requests_total", outcome="answered") == 1


# -- configuration and access control -----------------------------------------------------------


def test_the_inference_settings_are_checked() -> None:
    with pytest.raises(
        ConfigError, match=r"cluster.inference: must be one of local\|central, got 'gpu'"
    ):
        load_config("smoke", overrides=["cluster.inference=gpu"])
    with pytest.raises(ConfigError, match="run.method 'hdqn' chooses subgoals"):
        load_config("smoke", overrides=["cluster.inference=central", "run.method=hdqn"])
    with pytest.raises(ConfigError, match=r"inference_max_batch: must be >= env.num_envs \(2\)"):
        load_config(
            "smoke",
            overrides=[
                "cluster.inference=central",
                "env.num_envs=2",
                "cluster.inference_max_batch=1",
            ],
        )
    assert load_config("smoke").cluster.inference == "local"


def test_actors_may_ask_for_actions_and_the_learner_serves_them() -> None:
    grants, act = role_grants(RUN), Keys(RUN).act
    assert ("query", "ingress", act) in grants["actor"]
    assert ("declare_queryable", "ingress", act) in grants["learner"]
    assert all(act not in (key for _, _, key in grants[r]) for r in ("replay", "planner"))
