"""``make run``: the paper's experiment, 10 randomised landings x dual / near / far.

Equivalent to::

    python -m experiments.trials --models dual,near,far --trials 10 --seed 0 --out runs/paper --resume --video 0 \
        --time-limit-s 90 --parallel 2

``--resume`` makes a second ``make run`` continue (or just re-report) the
same run instead of starting over. The time limit is 90 s of flight instead
of the protocol's 300 s so that the run fits in about 20 minutes on two
cores: every landing that succeeds here takes under 60 s, and a far-only
flight that hunts up and down over the pad would otherwise cost 3.5 minutes
of wall time for each 300 s of failure. Pass ``--time-limit-s 300`` for the
full protocol. Two vehicles fly at once (``--parallel 2``, each its own
stack on one router): on two cores the experts of one vehicle leave a core
half idle, and lock-step results do not depend on it. Extra arguments are passed on, e.g.
``python -m experiments.main --trials 100 --out runs/paper100``.
"""
from __future__ import annotations

import logging
import sys

from experiments.landing import trials

DEFAULTS = ["--models", "dual,near,far", "--trials", "10", "--seed", "0", "--out", "runs/paper", "--resume",
            "--video", "0", "--time-limit-s", "90", "--parallel", "2"]


def main(argv: list[str]) -> None:
    trials.main(trials.parse_args(DEFAULTS + argv))


if __name__ == "__main__":
    from common.signals import interrupt_on_signals

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    interrupt_on_signals()  # also when started with & (SIGINT ignored) and for SIGTERM: the stacks stop
    try:
        main(sys.argv[1:])
    except KeyboardInterrupt:
        raise SystemExit("interrupted: pass --resume to continue (finished trials are kept)") from None
