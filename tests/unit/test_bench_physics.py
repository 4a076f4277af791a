"""bench.physics: the physics + autopilot real-time factor.

Speed itself is shown by running the benchmark (README), not by a timed test:
this machine is shared. The test checks that the benchmark flies and reports.
"""
from __future__ import annotations

import math

from bench.physics import main


def test_bench_physics_flies_and_prints_its_line(capsys):
    rtf = main(["--seconds", "1", "--repeats", "1"])
    assert math.isfinite(rtf) and rtf > 0.0
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"sim_rtf={rtf:.0f}"
