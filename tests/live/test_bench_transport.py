"""bench.transport, the link's floor: a real router, publisher and subscriber in
three processes carry raw 448x448 frames, every one arrives, and each arrival
time is measured from its own send stamp."""
from __future__ import annotations

import glob
import os
import tempfile

import pytest

from bench.transport import FRAME_BYTES, measure


@pytest.mark.parametrize("link", ["tcp", "unix"])
def test_every_frame_arrives_and_is_timed_from_its_send_stamp(link, monkeypatch, tmp_path):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the run's socket folder goes here
    arrivals, lost = measure(frames=10, hz=50.0, link=link, variant="default")
    assert not glob.glob(os.path.join(tmp_path, "bench-transport-*")), "the socket folder was left behind"
    assert FRAME_BYTES == 448 * 448 * 3
    assert lost == 0 and len(arrivals) == 10
    # A stamp read from the wrong bytes would give nonsense (negative or years); a
    # 602 kB frame on loopback takes well under a second even on a loaded machine.
    assert all(0.0 < ms < 1000.0 for ms in arrivals), arrivals


def test_bench_latency_measures_the_link_floor_in_the_same_run(capsys):
    from bench.latency import link_floor_p99

    p99 = link_floor_p99(frames=10, hz=50.0)
    assert 0.0 < p99 < 1000.0
    assert "link floor (bench.transport, tcp, 50 Hz): 10 frames, 0 lost" in capsys.readouterr().out
    assert link_floor_p99(frames=0, hz=20.0) != link_floor_p99(frames=0, hz=20.0)  # NaN: left out
