"""common.trial_gate: the one rule for following trials, the reset handshake, ended trials and stale seqs."""
from __future__ import annotations

import logging

from common.trial_gate import ENDED_TRIALS, TrialGate

log = logging.getLogger("test")


def test_an_input_of_a_new_trial_starts_it_and_its_reset_event_does_not_start_it_again():
    g = TrialGate(log)
    assert g.follow("A") and g.trial == "A" and g.started_by == "input"
    assert not g.follow("A")
    g.accept(5)
    assert not g.on_reset_event("A")  # the handshake: A's inputs came first
    assert g.last_seq == 5 and g.started_by == "event"
    assert g.on_reset_event("A")  # a second reset of A after its own event: a restart
    assert g.last_seq is None


def test_a_reset_event_first_then_inputs_of_that_trial_do_not_restart_it():
    g = TrialGate(log)
    assert g.on_reset_event("A") and g.started_by == "event"
    assert not g.follow("A")


def test_ended_trials_are_refused_until_started_explicitly():
    g = TrialGate(log)
    g.follow("A")
    g.follow("B")
    assert g.is_ended("A") and not g.is_ended("B") and not g.is_ended("C")
    g.start("A")  # an explicit reset may start an old id again
    assert g.trial == "A" and not g.is_ended("A") and g.is_ended("B")


def test_only_the_newest_ended_trials_are_remembered():
    g = TrialGate(log)
    for k in range(ENDED_TRIALS + 2):
        g.follow(f"t{k}")
    assert not g.is_ended("t0") and g.is_ended("t2")


def test_an_expert_style_gate_forgets_ended_trials():
    g = TrialGate(log, remember_ended=False)
    g.follow("A")
    g.follow("B")
    assert not g.is_ended("A") and g.follow("A")


def test_seqs_not_newer_than_the_last_accepted_are_duplicates_or_out_of_order():
    g = TrialGate(log)
    g.follow("A")
    assert g.seq_fault("A", 0) is None
    g.accept(3)
    assert (g.seq_fault("A", 3), g.seq_fault("A", 1), g.seq_fault("A", 4)) == ("duplicate", "out_of_order", None)
    assert g.seq_fault("B", 0) is None  # another trial is never stale here: it is new or ended
    floor = TrialGate(log, seq_floor=-1)
    assert floor.seq_fault("", -1) == "duplicate" and floor.seq_fault("", 0) is None


def test_ignored_inputs_are_counted_in_the_owners_counter_and_warned_once(caplog):
    from collections import Counter
    counts = Counter()
    g = TrialGate(log, counts)
    with caplog.at_level(logging.DEBUG, logger="test"):
        for _ in range(3):
            g.ignore("duplicate", "seq 1 ignored")
    assert counts["duplicate"] == 3
    levels = [r.levelno for r in caplog.records]
    assert levels == [logging.WARNING, logging.DEBUG, logging.DEBUG]
