"""Resent episodes are recognised by the digest of their encoding, in a bounded window."""

from __future__ import annotations

import numpy as np
import pytest

from common.episode_digest import episode_digest
from common.goal_graph import default_graph
from common.wire import EpisodeMessage, decode, encode
from services.replay.dedup import RecentEpisodes
from services.replay.synthetic import synthetic_episode

GRAPH = default_graph()


def message(seed: int, index: int = 0) -> EpisodeMessage:
    episode = synthetic_episode(np.random.default_rng(seed), GRAPH, 4)
    return EpisodeMessage(episode, 1, 0, 7, 4 * (index + 1), index, 0.0, 0.16)


def test_a_resend_has_the_digest_of_the_original_and_other_episodes_do_not():
    original = message(0)
    resent = decode(encode(original))
    assert episode_digest(resent) == episode_digest(original)
    assert episode_digest(message(1)) != episode_digest(original)
    assert episode_digest(message(0, index=1)) != episode_digest(original)


def test_window_forgets_the_oldest_digest_first():
    recent = RecentEpisodes(2)
    a, b, c = (episode_digest(message(s)) for s in range(3))
    recent.remember(a)
    recent.remember(b)
    recent.remember(a)  # seen again: now the newest
    recent.remember(c)
    assert a in recent and c in recent and b not in recent
    assert len(recent) == 2
    with pytest.raises(ValueError, match="dedup window"):
        RecentEpisodes(0)
