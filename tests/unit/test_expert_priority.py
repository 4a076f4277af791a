"""The expert lowers the priority of the threads that run its network (services.expert.node.lower_inference_thread):
its scheduling policy and niceness; Zenoh's threads, which take its frames off the link, keep the process's
(issue 14 §3's transport tail). Each test lowers a thread of its own, which takes its priority with it."""
from __future__ import annotations

import os
import threading

import pytest

from services.expert.node import lower_inference_thread


def _niceness() -> int:
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


def test_only_the_calling_thread_is_lowered_and_a_thread_it_did_not_start_keeps_its_niceness():
    before, seen, intake_up, lowered = _niceness(), {}, threading.Event(), threading.Event()

    def intake():  # started before the lowering, as Zenoh's threads are
        intake_up.set()
        lowered.wait(10)
        seen["intake"] = _niceness()

    def inference():
        intake_up.wait(10)
        lower_inference_thread(3)
        seen["inference"] = _niceness()
        lowered.set()

    threads = [threading.Thread(target=intake), threading.Thread(target=inference)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert seen == {"inference": min(19, before + 3), "intake": before}
    assert _niceness() == before  # this (the main) thread, and so the process's own number, untouched


def test_nice_zero_changes_nothing_and_the_ceiling_is_19():
    seen = {}

    def run():
        base = _niceness()
        lower_inference_thread(0)
        seen["zero"] = _niceness() - base
        lower_inference_thread(40)
        seen["ceiling"] = _niceness()

    t = threading.Thread(target=run)
    t.start()
    t.join(10)
    assert seen == {"zero": 0, "ceiling": 19}


@pytest.mark.parametrize("policy,want", [("idle", "SCHED_IDLE"), ("batch", "SCHED_BATCH"), ("other", "SCHED_OTHER")])
def test_the_policy_is_the_inference_threads_alone(policy, want):
    seen = {}

    def inference():
        lower_inference_thread(0, policy)
        seen["inference"] = os.sched_getscheduler(threading.get_native_id())

    t = threading.Thread(target=inference)
    t.start()
    t.join(10)
    assert seen["inference"] == getattr(os, want)
    assert os.sched_getscheduler(threading.get_native_id()) == os.SCHED_OTHER


def test_given_threads_are_lowered_and_one_started_after_the_snapshot_keeps_its_niceness():
    """main lowers every thread up after the warm-up (the runtime's intra-op pool beside the calling thread),
    none that Zenoh starts later."""
    from services.expert.node import process_threads

    seen, pool_up, snapshot_taken, lowered = {}, threading.Event(), threading.Event(), threading.Event()

    def waiter(name, up=None):  # a thread that reports its niceness once the lowering is done
        if up:
            up.set()
        lowered.wait(10)
        seen[name] = _niceness()

    def owner():  # owns the lowering, as main's thread does; its own niceness goes with it
        pool = threading.Thread(target=waiter, args=("pool", pool_up))
        pool.start()
        pool_up.wait(10)
        tids = process_threads()
        snapshot_taken.set()
        later = threading.Thread(target=waiter, args=("later",))
        later.start()
        assert pool.native_id in tids and later.native_id not in tids
        lower_inference_thread(4, tids={pool.native_id, threading.get_native_id()})
        seen["owner"] = _niceness()
        lowered.set()
        pool.join(10)
        later.join(10)

    before = _niceness()
    t = threading.Thread(target=owner)
    t.start()
    t.join(20)
    assert seen == {"owner": min(19, before + 4), "pool": min(19, before + 4), "later": before}
    assert _niceness() == before
