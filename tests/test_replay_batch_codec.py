"""SampleBatch arrays <-> Batch: exact round-trip through the wire, forged batches refused."""

from __future__ import annotations

import numpy as np
import pytest

from common.batch import BATCH_FIELDS, batch_from_arrays, batch_to_arrays
from common.goal_graph import default_graph
from common.wire import SampleBatch, decode, encode
from services.replay.store import ReplayStore
from services.replay.synthetic import synthetic_episode

GRAPH = default_graph()


def sampled_arrays(n: int = 5) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    store = ReplayStore(10, GRAPH, seed=1)
    for _ in range(3):
        store.add(synthetic_episode(rng, GRAPH, 6))
    return batch_to_arrays(store.sample(n))


def test_round_trip_through_the_wire_is_exact():
    arrays = sampled_arrays()
    message = decode(encode(SampleBatch(7, arrays)), expect=SampleBatch)
    batch = batch_from_arrays(message.arrays, GRAPH.state_size)
    assert message.request_id == 7
    for name in BATCH_FIELDS:
        got = getattr(batch, name)
        assert got.dtype == arrays[name].dtype
        np.testing.assert_array_equal(got, arrays[name])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: a.pop("reward"), "lacks array 'reward'"),
        (lambda a: a.update(extra=np.zeros(5)), "unknown array 'extra'"),
        (lambda a: a.update(action=a["action"].astype(np.int16)), "'action' has dtype int16"),
        (lambda a: a.update(heightmap=a["heightmap"][:4]), r"'heightmap' has shape \(4, 90, 90\)"),
        (lambda a: a.update(reward=np.zeros((5, 1), np.float32)), "'reward' must have shape"),
        (lambda a: a["action"].__setitem__((0, 0), 90), "'action' holds a pixel outside"),
        (lambda a: a["reward"].__setitem__(0, np.nan), "'reward' holds values outside"),
        (lambda a: a["reward"].__setitem__(0, 1e6), "'reward' holds values outside"),
        (lambda a: a.update(done=a["done"].astype(np.uint8)), "'done' has dtype uint8"),
        (lambda a: a["state_goal"].__setitem__((0, 0), np.nan), "'state_goal' holds non-finite"),
    ],
)
def test_forged_batches_are_refused_naming_the_field(change, message):
    arrays = sampled_arrays()
    change(arrays)
    with pytest.raises(ValueError, match=message):
        batch_from_arrays(arrays, GRAPH.state_size)


def test_state_size_must_match():
    with pytest.raises(ValueError, match="'state_goal' has shape"):
        batch_from_arrays(sampled_arrays(), GRAPH.state_size + 1)
