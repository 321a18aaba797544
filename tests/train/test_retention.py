"""Which step checkpoints a run keeps (`mpi_data.train.retention`), as a rule over step numbers."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from mpi_data.train.retention import Retention, best_step, checkpoint_name, saved_steps, stale


def test_the_default_keeps_every_checkpoint():
    assert stale([20, 40, 60], 60, {}, Retention()) == []


def test_keep_last_keeps_the_newest_k():
    assert stale([20, 40, 60, 80], 80, {}, Retention(keep_last=2)) == [20, 40]
    assert stale([20], 20, {}, Retention(keep_last=3)) == []


def test_keep_every_keeps_multiples_for_good():
    rule = Retention(keep_last=1, keep_every=100)
    assert stale([50, 100, 150, 200, 250], 250, {}, rule) == [50, 150]


def test_keep_best_keeps_the_lowest_validation_loss():
    rule = Retention(keep_last=1, keep_best=True)
    val = {20: 0.9, 40: 0.5, 60: 0.7, 80: 0.6}
    assert stale([20, 40, 60, 80], 80, val, rule) == [20, 60]
    # no validation loss at any step: only the newest
    assert stale([20, 40], 40, {}, rule) == [20]
    assert best_step([20, 40], {20: 0.5, 40: 0.5}) == 20  # the earliest of equals


def test_the_official_default_strategy_in_steps():
    """(k, m, s) = (1, 50, 1500) with 3000 steps per epoch: every 1500 steps, the newest, every 50th epoch."""
    spe = 3000
    rule = Retention(keep_last=1, keep_every=50 * spe)
    steps = list(range(1500, 160 * spe + 1, 1500))
    kept = sorted(set(steps) - set(stale(steps, steps[-1], {}, rule)))
    assert kept == [50 * spe, 100 * spe, 150 * spe, 160 * spe]


def test_steps_past_the_newest_are_a_discarded_future():
    """After a resume at step 40, a ckpt-0060 written before the kill is not a checkpoint of this run."""
    assert stale([20, 40, 60], 40, {}, Retention()) == [60]


@given(st.lists(st.integers(1, 500), min_size=1, max_size=30, unique=True), st.integers(1, 5),
       st.one_of(st.none(), st.integers(1, 100)))
def test_the_newest_is_always_kept_and_at_most_k_others_plus_the_kept_for_good(steps, k, every):
    newest = max(steps)
    gone = set(stale(steps, newest, {}, Retention(keep_last=k, keep_every=every)))
    kept = set(steps) - gone
    assert newest in kept
    assert len([s for s in kept if every is None or s % every]) <= k
    if every is not None:
        assert not any(s % every == 0 for s in gone)


def test_saved_steps_reads_only_our_names(tmp_path):
    for name in (checkpoint_name(20), checkpoint_name(1_000_000), "last.pt", "ckpt-20.pt", ".ckpt-0000040.pt.tmp",
                 "ckpt-0000060.pt.tmp"):
        (tmp_path / name).write_bytes(b"")
    assert saved_steps(tmp_path) == [20, 1_000_000]


def test_a_rule_is_checked():
    with pytest.raises(ValidationError):
        Retention(keep_last=0)
