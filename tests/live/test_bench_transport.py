"""bench.transport, the link's floor: a real router, publisher and subscriber in
three processes carry raw 448x448 frames, every one arrives, and each arrival
time is measured from its own send stamp."""
from __future__ import annotations

import pytest

from bench.transport import FRAME_BYTES, measure


@pytest.mark.parametrize("link", ["tcp", "unix"])
def test_every_frame_arrives_and_is_timed_from_its_send_stamp(link):
    arrivals, lost = measure(frames=10, hz=50.0, link=link, variant="default")
    assert FRAME_BYTES == 448 * 448 * 3
    assert lost == 0 and len(arrivals) == 10
    # A stamp read from the wrong bytes would give nonsense (negative or years); a
    # 602 kB frame on loopback takes well under a second even on a loaded machine.
    assert all(0.0 < ms < 1000.0 for ms in arrivals), arrivals
