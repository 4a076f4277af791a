"""bench.physics: the physics + autopilot real-time factor."""
from __future__ import annotations

from bench.physics import bench_physics


def test_bench_physics_is_far_faster_than_real_time():
    # 100x is the target on a free core; the floor here leaves room for a busy machine.
    assert bench_physics(seconds=5.0, repeats=1) > 50.0
