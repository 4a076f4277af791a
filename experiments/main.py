"""``make run``: the paper's experiment, 10 randomised landings x dual / near / far.

Equivalent to::

    python -m experiments.trials --models dual,near,far --trials 10 --seed 0 --out runs/paper --resume --video 0

``--resume`` makes a second ``make run`` continue (or just re-report) the
same run instead of starting over. Extra arguments are passed on, e.g.
``python -m experiments.main --trials 100 --out runs/paper100``.
"""
from __future__ import annotations

import logging
import sys

from experiments import trials

DEFAULTS = ["--models", "dual,near,far", "--trials", "10", "--seed", "0", "--out", "runs/paper", "--resume",
            "--video", "0"]


def main(argv: list[str]) -> None:
    trials.main(trials.parse_args(DEFAULTS + argv))


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    main(sys.argv[1:])
