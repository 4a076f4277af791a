"""common.signals: SIGTERM and SIGINT stop a process, however its main thread is busy with the stop flag.

The flag's handler used to call ``Event.set()`` from the signal: a process whose main thread was inside
that Event when the signal came (or that got two at once: a parent-death SIGTERM and a harness's) hung for
ever in its own handler. Measured with the old handler in this test's child: 8 of 20 hung.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from tests.conftest import ROOT

# The main thread polls the flag as fast as it can: most of its time is inside the Event's lock.
CHILD = """
from common.signals import stop_on_signals
stop = stop_on_signals()
print("ready", flush=True)
while not stop.wait(0):
    pass
print("stopped", flush=True)
"""
TRIES = 20
STOP_S = 5.0  # a stop takes milliseconds; this only bounds a hang


@pytest.mark.parametrize("sig,count", [(signal.SIGTERM, 1), (signal.SIGTERM, 3), (signal.SIGINT, 2)])
def test_the_flag_is_set_by_every_signal_burst_and_nothing_hangs(sig, count):
    hung = []
    for i in range(TRIES):
        p = subprocess.Popen([sys.executable, "-c", CHILD], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        try:
            assert p.stdout.readline().strip() == "ready", p.stderr.read()
            for _ in range(count):
                os.kill(p.pid, sig)
            out, err = p.communicate(timeout=STOP_S)
            assert p.returncode == 0 and out.strip() == "stopped", f"try {i}: rc {p.returncode}, {err}"
            assert err == "", f"try {i}: {err}"  # no 'Bad file descriptor' from the wakeup fd
        except subprocess.TimeoutExpired:
            hung.append(i)
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert not hung, f"{len(hung)} of {TRIES} tries hung after {count} x {sig.name}"
