"""The replay core without transport: the insert protocol, the env-step budget, run totals
(counted from stored episodes, kept across a restart), refusals that leave nothing on disk,
and restore with the insert checks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.config import load_config
from common.goal_graph import default_graph
from common.run_totals import RunTotals, subgoal_results
from common.wire import EpisodeMessage, InsertReply
from services.actor.actor_loop import ActorLoop
from services.replay.core import LearnerProgress, Refused, ReplayCore
from services.replay.segments import SegmentWriter
from services.replay.synthetic import synthetic_episode

GRAPH = default_graph()


def config(**sets: object):
    base = {
        "run.env_steps": 64,
        "run.max_height": 2,  # episodes of up to 10 steps
        "learner.learning_starts": 16,
        "learner.batch_size": 4,
    }
    return load_config("smoke", overrides=[f"{k}={v}" for k, v in (base | sets).items()])


def message(rng: np.random.Generator, index: int, steps: int = 8) -> EpisodeMessage:
    return EpisodeMessage(synthetic_episode(rng, GRAPH, steps), 0, 0, 0, 0, index, 0.5, 0.07)


def test_inserts_count_the_run_and_stop_at_the_budget(tmp_path):
    core = ReplayCore(config(), GRAPH, tmp_path)
    rng = np.random.default_rng(0)
    replies = []
    for i in range(20):
        replies.append(core.insert(message(rng, i)))
        while True:  # a learner keeping up: the limiter never holds the actor back
            try:
                core.sample(4)
            except Refused:
                break
    statuses = [r.status for r in replies]
    assert statuses[:8] == ["stored"] * 8 and set(statuses[8:]) == {"finished"}
    assert replies[7] == InsertReply("stored", 64, 8, 0.0)
    assert core.finished and core.totals.env_steps == 64
    with pytest.raises(Refused, match="finished"):
        core.sample(4)
    # 0.4 updates of 4 per env step beyond the first 16: 12.8 samples per insert
    assert core.limiter.sampled == pytest.approx(1.6 * 48, abs=4)
    status = core.status()
    assert (status.env_steps, status.episodes, status.finished) == (64, 8, True)
    assert status.recent_progress == 0.5
    assert sum(status.goal_attempts.values()) == 8


def test_refusals_and_duplicates(tmp_path):
    core = ReplayCore(config(**{"run.env_steps": 10_000}), GRAPH, tmp_path)
    rng = np.random.default_rng(1)
    with pytest.raises(Refused, match="not_ready"):
        core.sample(4)
    first = message(rng, 0)
    assert core.insert(first).status == "stored"
    assert core.insert(first) == InsertReply("duplicate", 8, 1, 0.0)
    stored = [core.insert(message(rng, i)).status for i in range(1, 20)]
    # no learner: 16 steps to start + 40 of insert slack (2 actors x 2 x 10) beyond it
    assert stored.count("stored") == 7 and stored[7] == "rate_limited"
    assert core.insert(message(rng, 30)).retry_after_s > 0
    core.sample(4)
    with pytest.raises(Refused, match="rate_limited"):
        for _ in range(100):
            core.sample(4)


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("actions", 90, "pixel outside"),
        ("actions", -1, "pixel outside"),
        ("structures", len(GRAPH), "structure outside"),
        ("subgoals", -3, "structure outside"),
    ],
)
def test_hostile_episodes_are_refused_and_never_stored(tmp_path, field, value, words):
    core = ReplayCore(config(), GRAPH, tmp_path)
    bad = message(np.random.default_rng(2), 0)
    getattr(bad.episode, field)[0] = value
    with pytest.raises(ValueError, match=words):
        core.insert(bad)
    core.close()
    assert len(core.store) == 0 and core.totals.episodes == 0
    restarted = ReplayCore(config(), GRAPH, tmp_path)
    assert not restarted.restore_step(100) and restarted.restored == 0


def test_restart_resumes_totals_and_restore_applies_the_insert_checks(tmp_path):
    cfg = config(**{"run.env_steps": 10_000})
    core = ReplayCore(cfg, GRAPH, tmp_path)
    rng = np.random.default_rng(3)
    for i in range(3):
        assert core.insert(message(rng, i)).status == "stored"
    before = core.status()
    core.close()
    # A broken writer left an episode with an out-of-range action on disk.
    poisoned = message(rng, 9)
    poisoned.episode.actions[0] = (500, -1)
    writer = SegmentWriter(tmp_path)
    writer.append(poisoned)
    writer.close()
    again = ReplayCore(cfg, GRAPH, tmp_path)
    while again.restore_step(2):
        pass
    assert again.restored == 3 and again.restore_stats.corrupt == 1
    after = again.status()
    assert (after.env_steps, after.episodes, after.goal_attempts) == (
        before.env_steps,
        before.episodes,
        before.goal_attempts,
    )


def test_a_bad_totals_file_is_named_and_the_totals_recounted(tmp_path):
    (tmp_path / "totals.json").write_text('{"env_steps": -4}')
    core = ReplayCore(config(), GRAPH, tmp_path)
    assert "totals.json: unreadable run totals" in core.totals_note
    assert "env_steps" in core.totals_note and core.totals.env_steps == 0


def test_subgoal_results_read_back_match_the_episode_loop():
    """Run totals count subgoals from the stored episode; on real episodes that gives the
    episode loop's own (subgoal, reached) record."""
    loop = ActorLoop(load_config("smoke", overrides=["env.num_envs=2"]), actor_id=0)
    try:
        seen = 0
        while seen < 12:
            for item in loop.step()[1]:
                assert subgoal_results(item.message) == item.outcome.subgoal_results
                seen += 1
    finally:
        loop.close()
    totals = RunTotals()
    totals.count(item.message, GRAPH.name)
    assert RunTotals.from_dict(totals.to_dict()) == totals


def test_an_episode_longer_than_the_run_allows_is_refused(tmp_path):
    core = ReplayCore(config(), GRAPH, tmp_path)
    long = message(np.random.default_rng(4), 0, steps=11)  # (m + 1) * H = 10
    with pytest.raises(ValueError, match="11 steps; an episode of this run has at most 10"):
        core.insert(long)
    assert core.totals.env_steps == 0


def test_a_budget_below_learning_starts_is_refused():
    with pytest.raises(ValueError, match="learning_starts: must be below run.env_steps"):
        load_config("smoke", overrides=["run.env_steps=30"])


def test_inserts_wait_while_an_earlier_run_is_restored(tmp_path):
    cfg = config(**{"run.env_steps": 10_000})
    core = ReplayCore(cfg, GRAPH, tmp_path)
    rng = np.random.default_rng(6)
    sent = [message(rng, i) for i in range(3)]
    for m in sent:
        core.insert(m)
    core.close()
    (tmp_path / "totals.json").unlink()  # an older replay folder: totals are recounted
    again = ReplayCore(cfg, GRAPH, tmp_path)
    assert again.insert(sent[0]).status == "busy"  # not yet known: it would be stored twice
    while again.restore_step(1):
        pass
    assert again.insert(sent[0]).status == "duplicate"
    assert (again.totals.env_steps, again.totals.episodes) == (24, 3)


def test_an_episode_stored_over_another_heightmap_range_is_refused(tmp_path):
    core = ReplayCore(config(), GRAPH, tmp_path)
    # an actor configured for another max height
    msg = replace(message(np.random.default_rng(0), 0), heightmap_max_m=0.16)
    with pytest.raises(ValueError, match=r"0\.\.0\.16 m; this run.s range is 0\.\.0\.07 m"):
        core.insert(msg)
    assert len(core.store) == 0 and core.totals.env_steps == 0


def _draw_all(core: ReplayCore, learner: LearnerProgress) -> int:
    """Batches of 4 the limiter lets ``learner`` draw now."""
    drawn = 0
    while True:
        try:
            core.sample(4, learner)
        except Refused:
            return drawn
        drawn += 1


def test_a_restarted_replay_takes_the_runs_counts_back_from_the_learner(tmp_path):
    """Restored steps and the learner's updates set the limiter again: the backlog the
    learner had not yet drawn is still there after the restart."""
    cfg = config(**{"run.env_steps": 10_000})
    core, rng = ReplayCore(cfg, GRAPH, tmp_path), np.random.default_rng(4)
    for i in range(6):
        assert core.insert(message(rng, i)).status == "stored"  # 48 steps, 32 beyond 16
    learner = LearnerProgress("a" * 32, 0)
    drawn = _draw_all(core, learner)
    assert drawn > 0
    learner = LearnerProgress("a" * 32, drawn - 3)  # it trained on all but 3 batches
    core.close()
    again = ReplayCore(cfg, GRAPH, tmp_path)
    while again.restore_step(100):
        pass
    assert again.limiter.sampled == 0
    assert _draw_all(again, learner) == 3  # the 3 untrained batches' credit, no more
    assert again.limiter.sampled == drawn * 4
    assert again.limiter.inserted == 48


def test_a_learner_restored_from_an_older_checkpoint_draws_its_lost_updates_again(tmp_path):
    core, rng = (
        ReplayCore(config(**{"run.env_steps": 10_000}), GRAPH, tmp_path),
        np.random.default_rng(5),
    )
    for i in range(6):
        assert core.insert(message(rng, i)).status == "stored"
    drawn = _draw_all(core, LearnerProgress("a" * 32, 0))
    with pytest.raises(Refused, match="rate_limited"):
        core.sample(4, LearnerProgress("a" * 32, drawn))  # the same learner, all trained
    restarted = LearnerProgress("b" * 32, drawn - 5)  # its checkpoint lacks 5 updates
    assert _draw_all(core, restarted) == 5
    assert core.limiter.sampled == drawn * 4
