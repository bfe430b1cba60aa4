"""Wire format: round-trips, fuzzing, and the errors for malformed messages."""

from __future__ import annotations

import dataclasses
import random
import tracemalloc
from typing import Any

import lz4.block
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common.episode import MAX_META_ENTRIES, Episode, max_episode_steps
from common.wire import (
    DEFAULT_MAX_BYTES,
    DTYPES,
    MAX_MAP_ENTRIES,
    MAX_NDIM,
    MAX_STR_LEN,
    MESSAGE_TYPES,
    WIRE_VERSION,
    EpisodeMessage,
    InsertReply,
    Refusal,
    RunStatus,
    SampleBatch,
    SampleRequest,
    StatsMessage,
    WeightsMessage,
    WireError,
    decode,
    encode,
    episode_message_bytes,
)

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
INT64 = st.integers(-(2**63), 2**63 - 1)
COUNT = st.integers(0, 2**63 - 1)
NAMES = st.text(max_size=12)
SHAPES = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=6)


def assert_same(a: Any, b: Any, path: str = "") -> None:
    """Deep equality: arrays by dtype, shape and bytes; dataclasses field by field."""
    assert type(a) is type(b), path
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype, path
        assert a.shape == b.shape, path
        assert a.tobytes() == b.tobytes(), path
    elif dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            assert_same(a[key], b[key], f"{path}[{key!r}]")
    else:
        assert a == b, path


def make_episode(steps: int, seed: int = 0, meta: dict[str, int] | None = None) -> Episode:
    """A valid episode of ``steps`` steps with random contents."""
    rng = np.random.default_rng(seed)
    n = steps + 1
    return Episode(
        end_goal=int(rng.integers(0, 156)),
        heightmaps=rng.integers(0, 256, (n, 90, 90), dtype=np.uint8),
        in_hands=rng.integers(0, 256, (n, 24, 24), dtype=np.uint8),
        holding=rng.random(n) < 0.5,
        structures=rng.integers(0, 156, n).astype(np.int16),
        flags=rng.random(n) < 0.2,
        left_workspace=rng.random(n) < 0.1,
        actions=rng.integers(0, 90, (steps, 2)).astype(np.int16),
        subgoals=rng.integers(0, 156, steps).astype(np.int16),
        meta=meta if meta is not None else {"chunk": 0},
    )


def episode_message(steps: int = 2, seed: int = 0) -> EpisodeMessage:
    return EpisodeMessage(
        episode=make_episode(steps, seed),
        actor_id=3,
        policy_version=7,
        seed=-5,
        actor_env_steps=1234,
        episode_index=9,
        progress=0.5,
        heightmap_max_m=0.04,
    )


def samples() -> list[Any]:
    """One valid message of every kind."""
    return [
        episode_message(),
        WeightsMessage(
            version=2,
            updates=2000,
            tensors={
                "conv.weight": np.arange(24, dtype=np.float32).reshape(2, 3, 4),
                "head.bias": np.array([0.5, -1.0], dtype=np.float16),
            },
        ),
        StatsMessage(
            actor_id=1,
            policy_version=4,
            env_steps=500,
            episodes=50,
            steps_per_s=9.5,
            wall_time=1700000000.25,
            goal_attempts={"c_c": 10, "c_c,_r_": 4},
            goal_successes={"c_c": 7},
        ),
        SampleRequest(request_id=11, batch_size=32),
        SampleBatch(
            request_id=11,
            arrays={"obs": np.zeros((2, 3), np.uint8), "reward": np.array([1.0, 0.0])},
        ),
        InsertReply(status="rate_limited", env_steps=1200, episodes=300, retry_after_s=0.1),
        RunStatus(
            env_steps=1200,
            episodes=300,
            stored_episodes=290,
            stored_steps=1160,
            sampled=11_000,
            finished=False,
            recent_success=0.25,
            recent_progress=-1.0,
            goal_attempts={"c_c": 100},
            goal_successes={"c_c": 25},
            subgoal_attempts={"c__": 100, "c_c": 60},
            subgoal_successes={"c__": 60, "c_c": 25},
        ),
        Refusal(reason="not_ready", detail="fewer than learning_starts steps"),
    ]


def unpacked(msg: Any) -> dict[str, Any]:
    return msgpack.unpackb(encode(msg), raw=False)


def repack(body: Any) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def raises(data: Any, *fragments: str, **kwargs: Any) -> str:
    """Decode ``data``, expecting WireError whose text contains every fragment."""
    with pytest.raises(WireError) as info:
        decode(data, **kwargs)
    text = str(info.value)
    for fragment in fragments:
        assert fragment in text, text
    return text


def raw_array(dtype: str, shape: list[Any], data: bytes) -> dict[str, Any]:
    return {"dtype": dtype, "shape": shape, "data": data}


def batch_with(array: Any, max_bytes: int = DEFAULT_MAX_BYTES) -> None:
    body = unpacked(SampleBatch(request_id=0, arrays={}))
    body["arrays"] = {"x": array}
    decode(repack(body), max_bytes=max_bytes)


# ---------------------------------------------------------------- round trips


@st.composite
def episode_messages(draw: st.DrawFn) -> EpisodeMessage:
    steps = draw(st.integers(1, 25))
    meta = draw(st.dictionaries(NAMES, INT64, max_size=4))
    return EpisodeMessage(
        episode=make_episode(steps, draw(st.integers(0, 2**32 - 1)), meta),
        actor_id=draw(COUNT),
        policy_version=draw(COUNT),
        seed=draw(INT64),
        actor_env_steps=draw(COUNT),
        episode_index=draw(COUNT),
        progress=draw(st.floats(0.0, 1.0)),
        heightmap_max_m=draw(st.floats(0.001, 1.0)),
    )


@FAST
@given(episode_messages())
def test_episode_round_trip(msg: EpisodeMessage) -> None:
    out = decode(encode(msg), expect=EpisodeMessage)
    assert_same(out, msg)
    assert out.episode.num_steps == msg.episode.num_steps


weights_arrays = hnp.arrays(st.sampled_from([np.float32, np.float16]), SHAPES)


@FAST
@given(COUNT, COUNT, st.dictionaries(NAMES, weights_arrays, max_size=5))
def test_weights_round_trip(version: int, updates: int, tensors: dict[str, np.ndarray]) -> None:
    msg = WeightsMessage(version=version, updates=updates, tensors=tensors)
    assert_same(decode(encode(msg), expect=WeightsMessage), msg)


goal_counts = st.dictionaries(NAMES, COUNT, max_size=6)


@FAST
@given(
    COUNT,
    COUNT,
    COUNT,
    COUNT,
    st.floats(0, 1e12),
    st.floats(allow_nan=False, allow_infinity=False),
    goal_counts,
    goal_counts,
)
def test_stats_round_trip(
    actor_id: int,
    version: int,
    env_steps: int,
    episodes: int,
    rate: float,
    wall: float,
    attempts: dict[str, int],
    successes: dict[str, int],
) -> None:
    msg = StatsMessage(actor_id, version, env_steps, episodes, rate, wall, attempts, successes)
    assert decode(encode(msg), expect=StatsMessage) == msg


@FAST
@given(COUNT, st.integers(1, 2**63 - 1))
def test_sample_request_round_trip(request_id: int, batch_size: int) -> None:
    msg = SampleRequest(request_id=request_id, batch_size=batch_size)
    assert decode(encode(msg), expect=SampleRequest) == msg


any_arrays = hnp.arrays(st.sampled_from(sorted(DTYPES)).map(np.dtype), SHAPES)


@FAST
@given(COUNT, st.dictionaries(NAMES, any_arrays, max_size=5))
def test_sample_batch_round_trip(request_id: int, arrays: dict[str, np.ndarray]) -> None:
    msg = SampleBatch(request_id=request_id, arrays=arrays)
    assert_same(decode(encode(msg), expect=SampleBatch), msg)


def test_non_contiguous_and_big_endian_arrays_round_trip_by_value() -> None:
    base = np.arange(24, dtype=">i4").reshape(4, 6)
    msg = SampleBatch(request_id=0, arrays={"t": base.T, "s": base[::2, 1::3]})
    out = decode(encode(msg))
    assert out.arrays["t"].dtype == np.int32
    np.testing.assert_array_equal(out.arrays["t"], base.T)
    np.testing.assert_array_equal(out.arrays["s"], base[::2, 1::3])


def test_numpy_scalars_encode_as_plain_numbers() -> None:
    msg = SampleRequest(request_id=np.int64(4), batch_size=np.int16(32))
    out = decode(encode(msg))
    assert out == SampleRequest(4, 32) and type(out.batch_size) is int


def test_decode_accepts_bytearray_and_memoryview() -> None:
    data = encode(SampleRequest(1, 2))
    assert decode(bytearray(data)) == decode(memoryview(data)) == SampleRequest(1, 2)


def test_weights_torch_state_dict_round_trip() -> None:
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Conv2d(2, 3, 3, bias=False), torch.nn.Linear(4, 2))
    msg = WeightsMessage.from_state_dict(net.state_dict(), version=5, updates=5000)
    assert {a.dtype for a in msg.tensors.values()} == {np.dtype(np.float32)}
    out = decode(encode(msg), expect=WeightsMessage)
    fresh = torch.nn.Sequential(torch.nn.Conv2d(2, 3, 3, bias=False), torch.nn.Linear(4, 2))
    fresh.load_state_dict(out.to_state_dict())
    for name, tensor in net.state_dict().items():
        assert torch.equal(fresh.state_dict()[name], tensor), name
    half = WeightsMessage.from_state_dict(net.state_dict(), version=5, updates=5000, half=True)
    restored = decode(encode(half)).to_state_dict()
    assert restored["1.weight"].dtype == torch.float16
    assert torch.allclose(restored["1.weight"].float(), net[1].weight, atol=1e-3)


def test_weights_from_state_dict_copies_and_rejects_integer_tensors() -> None:
    torch = pytest.importorskip("torch")
    param = torch.ones(3)
    msg = WeightsMessage.from_state_dict({"w": param}, version=0, updates=0)
    param.add_(1.0)
    assert msg.tensors["w"].tolist() == [1.0, 1.0, 1.0]
    with pytest.raises(WireError, match="steps"):
        WeightsMessage.from_state_dict({"steps": torch.tensor(3)}, version=0, updates=0)


# ---------------------------------------------------------------- fuzzing


def _decode_or_wire_error(data: bytes, **kwargs: Any) -> bool:
    """True if ``data`` was rejected with WireError, False if it decoded."""
    try:
        decode(data, **kwargs)
    except WireError:
        return True
    return False


@settings(max_examples=3000, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_give_only_wire_errors(data: bytes) -> None:
    _decode_or_wire_error(data)


def _mutate(rng: random.Random, blob: bytes) -> bytes:
    data = bytearray(blob)
    op = rng.randrange(4)
    if op == 0:  # truncate
        return bytes(data[: rng.randrange(len(data))])
    if op == 1:  # flip bits
        for _ in range(rng.randint(1, 4)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif op == 2:  # insert bytes
        pos = rng.randrange(len(data) + 1)
        data[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
    else:  # overwrite a byte with a msgpack type marker
        data[rng.randrange(len(data))] = rng.choice([0xC0, 0xC1, 0xC4, 0xD9, 0xDC, 0xDE, 0xFF])
    return bytes(data)


def test_mutated_messages_give_only_wire_errors() -> None:
    rng = random.Random(1234)
    blobs = [encode(m) for m in samples()]
    rejected = 0
    for _ in range(4000):
        rejected += _decode_or_wire_error(_mutate(rng, rng.choice(blobs)), max_bytes=1 << 20)
    assert rejected > 2000  # most mutations break the message; none may raise anything else


def test_every_truncation_is_rejected() -> None:
    for blob in (encode(m) for m in samples()):
        for cut in range(len(blob)):
            raises(blob[:cut])


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)


@settings(max_examples=1500, deadline=None)
@given(st.integers(0, 4), st.data())
def test_fields_replaced_by_arbitrary_values_give_only_wire_errors(which: int, data: Any) -> None:
    body = unpacked(samples()[which])
    target = body
    if "episode" in body and data.draw(st.booleans()):
        target = body["episode"]
    key = data.draw(st.sampled_from(sorted(target) + ["extra"]))
    target[key] = data.draw(msgpack_values)
    _decode_or_wire_error(repack(body))


# ---------------------------------------------------------------- specific errors


def test_not_bytes() -> None:
    raises("hello", "bytes")
    raises(None, "bytes")


def test_oversized_before_parsing() -> None:
    raises(b"\xc1" * 101, "exceeds max_bytes=100", max_bytes=100)


def test_bad_msgpack_and_not_a_map() -> None:
    raises(b"\xc1", "msgpack")
    raises(encode(SampleRequest(1, 2)) + b"\x00", "msgpack")  # trailing data
    raises(repack([1, 2]), "map")
    raises(repack({1: 2}), "msgpack")  # non-str key is refused by strict_map_key
    raises(repack(msgpack.ExtType(1, b"abc")), "msgpack")


@pytest.mark.parametrize(
    ("v", "fragment"),
    [(None, "missing field 'v'"), (1, "version"), ("2", "version"), (True, "version")],
)
def test_wrong_or_missing_version(v: Any, fragment: str) -> None:
    body = unpacked(SampleRequest(1, 2))
    if v is None:
        del body["v"]
    else:
        body["v"] = v
    raises(repack(body), fragment)


def test_unknown_or_missing_kind_and_unexpected_kind() -> None:
    body = unpacked(SampleRequest(1, 2))
    raises(repack({**body, "kind": "nope"}), "unknown message kind 'nope'")
    raises(repack({**body, "kind": 3}), "unknown message kind 3")
    del body["kind"]
    raises(repack(body), "missing field 'kind'")
    raises(encode(SampleRequest(1, 2)), "expected kind 'sample_batch'", expect=SampleBatch)
    with pytest.raises(TypeError, match="expect"):
        decode(encode(SampleRequest(1, 2)), expect=dict)


FIELDS = [(i, f.name) for i, msg in enumerate(samples()) for f in dataclasses.fields(type(msg))]


@pytest.mark.parametrize(("which", "name"), FIELDS)
def test_missing_field_is_named(which: int, name: str) -> None:
    body = unpacked(samples()[which])
    del body[name]
    raises(repack(body), f"missing field '{name}'")


@pytest.mark.parametrize(("which", "name"), FIELDS)
def test_wrong_field_type_is_named(which: int, name: str) -> None:
    body = unpacked(samples()[which])
    body[name] = 3 if isinstance(body[name], str) else "x"
    raises(repack(body), name)


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(Episode)])
def test_episode_fields_missing_or_wrong_type_are_named(name: str) -> None:
    body = unpacked(episode_message())
    body["episode"][name] = [1.5]
    raises(repack(body), f"episode.{name}")
    del body["episode"][name]
    raises(repack(body), f"missing field 'episode.{name}'")


def test_extra_fields_are_named() -> None:
    body = unpacked(SampleRequest(1, 2))
    raises(repack({**body, "bogus": 1}), "unexpected field 'bogus'")
    body = unpacked(episode_message())
    body["episode"]["bogus"] = 1
    raises(repack(body), "unexpected field 'bogus' in episode")
    body = unpacked(episode_message())
    body["episode"]["heightmaps"]["order"] = "F"
    raises(repack(body), "episode.heightmaps")


def test_scalar_field_types_are_strict() -> None:
    body = unpacked(SampleRequest(1, 2))
    raises(repack({**body, "batch_size": True}), "batch_size")
    raises(repack({**body, "batch_size": 2.0}), "batch_size")
    raises(repack({**body, "batch_size": 2**64 - 1}), "batch_size")
    stats = unpacked(samples()[2])
    raises(repack({**stats, "steps_per_s": 9}), "steps_per_s")
    raises(repack({**stats, "goal_attempts": {"c_c": "3"}}), "goal_attempts['c_c']")
    raises(repack({**stats, "goal_attempts": [["c_c", 3]]}), "goal_attempts")
    raises(repack({**stats, "goal_attempts": {b"c_c": 3}}), "goal_attempts")


@pytest.mark.parametrize("dtype", ["object", "complex64", "<U1", "uint16", "float", "", None, 4])
def test_dtypes_outside_the_whitelist(dtype: Any) -> None:
    with pytest.raises(WireError, match="arrays.*dtype"):
        batch_with(raw_array(dtype, [1], lz4.block.compress(b"\x00" * 8, store_size=False)))


def test_encode_rejects_object_and_other_dtypes() -> None:
    for arr in (np.array([None]), np.array(["a"]), np.zeros(2, np.uint16), np.zeros(2, complex)):
        with pytest.raises(WireError, match=r"arrays\['x'\]: dtype"):
            encode(SampleBatch(request_id=0, arrays={"x": arr}))


@pytest.mark.parametrize(
    "shape",
    [
        [-1],
        [2, -3],
        [1] * (MAX_NDIM + 1),
        [2.0],
        [True],
        ["2"],
        "2",
        None,
        [2**40, 2**40],
        [2**64 - 1],
        [2**25] * MAX_NDIM,
        [0, DEFAULT_MAX_BYTES + 1],
    ],
)
def test_bad_shapes(shape: Any) -> None:
    with pytest.raises(WireError, match="arrays\\['x'\\]"):
        batch_with(raw_array("uint8", shape, lz4.block.compress(b"\x00" * 4, store_size=False)))


def test_shape_and_data_size_mismatch() -> None:
    data = lz4.block.compress(bytes(range(10)), store_size=False)
    with pytest.raises(WireError, match="holds 10 bytes"):
        batch_with(raw_array("uint8", [12], data))
    with pytest.raises(WireError, match="lz4"):
        batch_with(raw_array("uint8", [8], data))
    with pytest.raises(WireError, match="holds 10 bytes"):
        batch_with(raw_array("int32", [3], data))
    with pytest.raises(WireError, match="data must be bin"):
        batch_with(raw_array("uint8", [10], "0123456789"))


def test_lz4_garbage_is_rejected() -> None:
    for garbage in (b"", b"\xff" * 9, b"\xf0\x00"):
        with pytest.raises(WireError, match="lz4|holds"):
            batch_with(raw_array("uint8", [16], garbage))


def test_bool_array_with_non_boolean_bytes_is_rejected() -> None:
    with pytest.raises(WireError, match="bool"):
        batch_with(raw_array("bool", [3], lz4.block.compress(b"\x00\x01\x02", store_size=False)))


def test_compressed_bomb_is_rejected_without_allocating() -> None:
    claimed = [4096, 4096, 16]  # 256 MiB, 4x the default bound, every dimension small
    assert np.prod(claimed) == 4 * DEFAULT_MAX_BYTES
    data = lz4.block.compress(b"\x00" * 1_000_000, store_size=False)  # tiny, expands a lot
    body = unpacked(SampleBatch(request_id=0, arrays={}))
    body["arrays"] = {"x": raw_array("uint8", claimed, data)}
    blob = repack(body)
    assert len(blob) < 10_000
    tracemalloc.start()
    try:
        raises(blob, "arrays['x']", "bound")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000


def test_total_decompressed_size_is_bounded_across_arrays() -> None:
    arrays = {"a": np.zeros(600, np.uint8), "b": np.zeros(600, np.uint8)}
    blob = encode(SampleBatch(request_id=0, arrays=arrays))
    assert len(blob) < 1000
    raises(blob, "arrays['b']", "1000-byte bound", max_bytes=1000)
    assert decode(blob, max_bytes=1200).arrays["b"].shape == (600,)


def test_episode_validation_failure_is_a_wire_error() -> None:
    body = unpacked(episode_message(steps=2))
    short = np.zeros((2, 90, 90), np.uint8)  # T observations instead of T+1
    body["episode"]["heightmaps"] = raw_array(
        "uint8", [2, 90, 90], lz4.block.compress(short.data, store_size=False)
    )
    raises(repack(body), "heightmaps", "shape")
    body = unpacked(episode_message(steps=2))
    body["episode"]["structures"] = unpacked(SampleBatch(0, {"s": np.zeros(3, np.int32)}))[
        "arrays"
    ]["s"]
    raises(repack(body), "structures", "dtype")


def test_semantic_validation() -> None:
    weights = unpacked(samples()[1])
    weights["tensors"]["bad"] = unpacked(SampleBatch(0, {"s": np.zeros(3, np.int32)}))["arrays"][
        "s"
    ]
    raises(repack(weights), "tensors['bad']", "float32")
    stats = unpacked(samples()[2])
    raises(repack({**stats, "env_steps": -1}), "env_steps")
    raises(repack({**stats, "steps_per_s": float("nan")}), "steps_per_s")
    raises(repack({**stats, "goal_successes": {"c_c": -2}}), "goal_successes['c_c']")


def test_encode_rejects_bad_messages_by_field() -> None:
    with pytest.raises(WireError, match="not a message type"):
        encode(make_episode(1))
    with pytest.raises(WireError, match="batch_size"):
        encode(SampleRequest(request_id=1, batch_size=True))
    with pytest.raises(WireError, match="request_id"):
        encode(SampleRequest(request_id=2**63, batch_size=1))
    with pytest.raises(WireError, match="batch_size must be >= 1"):
        encode(SampleRequest(request_id=1, batch_size=0))
    with pytest.raises(WireError, match="goal_attempts"):
        encode(dataclasses.replace(samples()[2], goal_attempts={1: 2}))
    with pytest.raises(WireError, match="tensors"):
        encode(WeightsMessage(version=0, updates=0, tensors={"w": np.zeros(2, np.int64)}))
    bad = episode_message()
    bad.episode.actions = bad.episode.actions[:1]
    with pytest.raises(WireError, match="invalid episode message: episode field 'heightmaps'"):
        encode(bad)


def test_wire_layout_is_a_flat_versioned_map() -> None:
    body = unpacked(samples()[0])
    assert body["v"] == WIRE_VERSION and body["kind"] == "episode"
    assert set(body) == {"v", "kind", *(f.name for f in dataclasses.fields(EpisodeMessage))}
    hm = body["episode"]["heightmaps"]
    assert set(hm) == {"dtype", "shape", "data"} and hm["dtype"] == "uint8"
    assert hm["shape"] == [3, 90, 90]
    raw = lz4.block.decompress(hm["data"], uncompressed_size=3 * 90 * 90)
    assert raw == samples()[0].episode.heightmaps.tobytes()
    assert set(MESSAGE_TYPES) == {
        "episode",
        "weights",
        "stats",
        "sample_request",
        "sample_batch",
        "insert_reply",
        "run_status",
        "refusal",
        "act_request",
        "act_reply",
    }


def test_bools_and_strs_are_typed_and_bounded() -> None:
    body = unpacked(samples()[5])
    body["status"] = 3
    raises(repack(body), "status", "str")
    body["status"] = "x" * 300
    raises(repack(body), "status", "256")
    body = unpacked(samples()[6])
    body["finished"] = 1
    raises(repack(body), "finished", "bool")
    with pytest.raises(WireError, match="status must be one of"):
        decode(encode(InsertReply("lost", 0, 0, 0.0)))


def test_maps_are_bounded_in_entries_and_key_length() -> None:
    body = unpacked(samples()[2])
    body["goal_attempts"] = {f"g{i}": 1 for i in range(MAX_MAP_ENTRIES + 1)}
    raises(repack(body), "goal_attempts", f"at most {MAX_MAP_ENTRIES}")
    body["goal_attempts"] = {"k" * (MAX_STR_LEN + 1): 1}
    raises(repack(body), "goal_attempts", f"at most {MAX_STR_LEN}")
    too_many = dataclasses.replace(samples()[2], goal_successes={f"g{i}": 0 for i in range(5000)})
    with pytest.raises(WireError, match="goal_successes"):
        encode(too_many)


def test_episode_meta_is_bounded() -> None:
    many = {f"m{i}": i for i in range(MAX_META_ENTRIES + 1)}
    with pytest.raises(WireError, match="meta holds 9 entries"):
        encode(dataclasses.replace(episode_message(), episode=make_episode(2, meta=many)))
    body = unpacked(episode_message())
    body["episode"]["meta"] = many
    raises(repack(body), "meta holds 9 entries")
    body["episode"]["meta"] = {"k" * 40: 1}
    raises(repack(body), "meta key of 40 characters")


def test_episode_message_bytes_bounds_the_longest_episode_and_no_longer() -> None:
    longest = max_episode_steps(4, 5)
    limit = episode_message_bytes(longest)
    data = encode(dataclasses.replace(episode_message(), episode=make_episode(longest)))
    assert len(data) <= limit  # random images: lz4's worst case
    assert decode(data, max_bytes=limit, expect=EpisodeMessage).episode.num_steps == longest
    longer = encode(dataclasses.replace(episode_message(), episode=make_episode(longest + 1)))
    raises(longer, "exceeds max_bytes", max_bytes=limit)
