"""Replay persistence: append, restore, torn tails, corrupt records, pruning."""

from __future__ import annotations

import numpy as np

from common.goal_graph import default_graph
from common.wire import EpisodeMessage
from services.replay.segments import ReadStats, SegmentWriter, read_segments
from services.replay.synthetic import synthetic_episode


def message(i: int) -> EpisodeMessage:
    rng = np.random.default_rng(i)
    episode = synthetic_episode(rng, default_graph(), num_steps=3)
    return EpisodeMessage(
        episode,
        actor_id=1,
        policy_version=i,
        seed=7,
        actor_env_steps=3 * i,
        episode_index=i,
        progress=0.0,
        heightmap_max_m=0.16,
    )


def test_restore_gives_back_every_episode_in_order(tmp_path):
    writer = SegmentWriter(tmp_path, segment_bytes=4000)
    for i in range(12):
        writer.append(message(i))
    writer.close()
    assert len(list(tmp_path.iterdir())) > 2
    restored = list(read_segments(tmp_path))
    assert [m.episode_index for m in restored] == list(range(12))
    assert np.array_equal(restored[5].episode.heightmaps, message(5).episode.heightmaps)


def test_torn_tail_and_corrupt_record_are_counted_and_skipped(tmp_path):
    writer = SegmentWriter(tmp_path, segment_bytes=10**9)
    sizes = [writer.append(message(i)) for i in range(4)]
    writer.close()
    path = next(tmp_path.iterdir())
    data = bytearray(path.read_bytes())
    data[sizes[0] + 20] ^= 0xFF  # flip a payload byte of record 1
    path.write_bytes(bytes(data[:-7]))  # tear the last record
    stats = ReadStats()
    restored = [m.episode_index for m in read_segments(tmp_path, stats=stats)]
    assert restored == [0, 2]
    assert stats.corrupt == 1 and stats.torn_tail and stats.records == 2


def test_a_restarted_writer_appends_to_a_new_segment_and_prunes_old_ones(tmp_path):
    first = SegmentWriter(tmp_path, segment_bytes=1)  # one record per segment
    for i in range(5):
        first.append(message(i))
    first.close()
    second = SegmentWriter(tmp_path, segment_bytes=1)
    for i in range(5, 8):
        second.append(message(i))
    deleted = second.prune(keep_episodes=4)
    second.close()
    assert len(deleted) == 4
    assert [m.episode_index for m in read_segments(tmp_path)] == [4, 5, 6, 7]
