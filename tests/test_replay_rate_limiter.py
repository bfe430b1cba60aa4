"""The samples-per-insert limiter: exact thresholds, no deadlock, restored data, and the
measured ratio held to the configured one whichever side is the bottleneck."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.replay.rate_limiter import SampleToInsertRatio


def limiter(**kw) -> SampleToInsertRatio:
    args = {"spi": 2.0, "min_size": 10, "sample_slack": 4, "insert_slack": 3}
    return SampleToInsertRatio(**(args | kw))


def test_no_sampling_below_min_size_and_inserts_always_allowed_there():
    lim = limiter()
    lim.insert(9)
    assert lim.beyond_min == 0
    assert not lim.can_sample(1)
    assert lim.can_insert()
    lim.insert(1)
    assert lim.can_sample(4)  # the batch slack: one batch right at the minimum
    lim.sample(4)
    assert not lim.can_sample(1)


def test_sample_threshold_is_spi_times_beyond_min_plus_slack():
    lim = limiter()
    lim.insert(20)  # I = 10: S + n <= 2 * 10 + 4 = 24
    lim.sample(21)
    assert lim.can_sample(3)
    assert not lim.can_sample(4)
    lim.insert(1)  # I = 11: S + n <= 26
    assert lim.can_sample(4)
    lim.sample(5)
    assert not lim.can_sample(1)


def test_a_batch_bigger_than_the_slack_is_its_own_slack():
    lim = limiter()
    lim.insert(20)  # bound without slack: 20
    lim.sample(20)
    assert lim.can_sample(50)  # S <= 20: one batch of any size may go
    lim.sample(1)
    assert not lim.can_sample(50)


def test_insert_threshold_is_spi_times_beyond_min_minus_slack():
    lim = limiter()
    lim.insert(10 + 13)  # I = 13: inserts need S >= 2 * (13 - 3) = 20
    lim.sample(19)
    assert not lim.can_insert()
    lim.sample(1)
    assert lim.can_insert()


def test_samples_per_insert_counts_beyond_the_minimum():
    lim = limiter()
    assert lim.samples_per_insert() == 0.0
    lim.insert(14)
    lim.sample(10)
    assert lim.samples_per_insert() == 2.5
    assert lim.state().beyond_min == 4
    assert lim.state().samples_per_insert == 2.5


def test_restored_steps_fill_the_minimum_but_grant_no_credit():
    lim = limiter()
    lim.fill(500)
    assert lim.inserted == 10
    assert lim.can_sample(4)
    lim.sample(4)
    assert not lim.can_sample(1)
    lim.insert(3)
    lim.fill(100)  # already past the minimum: nothing changes
    assert lim.inserted == 13


def _run(lim: SampleToInsertRatio, insert_cost: float, sample_cost: float, steps: int) -> float:
    """Actors (5-step episodes) and a learner (batches of 32) acting on a shared clock, each
    as often as its cost allows and the limiter lets it; returns the measured S / I."""
    clock_insert = clock_sample = 0.0
    while lim.inserted < steps:
        if clock_insert <= clock_sample:
            if lim.can_insert():
                lim.insert(5)
            clock_insert += insert_cost
        else:
            if lim.can_sample(32):
                lim.sample(32)
            clock_sample += sample_cost
    return lim.samples_per_insert()


@pytest.mark.parametrize(
    ("insert_cost", "sample_cost", "bottleneck"),
    [(0.01, 1.0, "learner"), (1.0, 0.01, "actors"), (0.5, 0.6, "neither")],
)
def test_measured_ratio_is_the_configured_one(insert_cost, sample_cost, bottleneck):
    """12.8 sampled per inserted step is 0.4 updates of 32 per env step. The ratio stays
    within 10% (here 2%) of it whichever side is slower; a tolerance band relative to the
    inserted count let it settle at the band's edge (0.19 against 0.4, issue #9)."""
    lim = SampleToInsertRatio(12.8, 320, sample_slack=32, insert_slack=20)
    ratio = _run(lim, insert_cost, sample_cost, 20_000)
    assert ratio == pytest.approx(12.8, rel=0.02), bottleneck


@pytest.mark.parametrize(
    ("kw", "word"),
    [
        ({"spi": 0.0}, "samples_per_insert"),
        ({"min_size": -1}, "min_size"),
        ({"sample_slack": 0}, "sample_slack"),
        ({"insert_slack": -1}, "insert_slack"),
    ],
)
def test_bad_parameters_name_the_parameter(kw, word):
    with pytest.raises(ValueError, match=word):
        limiter(**kw)


def test_bad_counts_are_refused():
    lim = limiter()
    with pytest.raises(ValueError, match=">= 1 transition"):
        lim.can_sample(0)
    with pytest.raises(ValueError, match="inserted steps"):
        lim.insert(-1)
    with pytest.raises(ValueError, match="sampled"):
        lim.sample(-1)


@settings(max_examples=200, deadline=None)
@given(
    spi=st.floats(0.1, 50.0),
    min_size=st.integers(0, 100),
    batch=st.integers(1, 64),
    slack=st.integers(0, 100),
    ops=st.lists(st.tuples(st.booleans(), st.integers(1, 30)), max_size=200),
)
def test_one_side_can_always_go_on(spi, min_size, batch, slack, ops):
    """Whatever the history, either an episode can be inserted or a batch sampled, and the
    sampled count stays within the absolute error buffer above spi * I."""
    lim = SampleToInsertRatio(spi, min_size, batch, slack)
    for want_insert, size in ops:
        if want_insert and lim.can_insert():
            lim.insert(size)
        elif not want_insert and lim.can_sample(batch):
            lim.sample(batch)
        assert lim.can_insert() or lim.can_sample(batch)
        assert lim.sampled <= spi * lim.beyond_min + batch + 1e-9
