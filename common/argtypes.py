"""argparse value types shared by every command line.

Each type checks a value wherever it comes from: argparse runs ``type`` on a
string default too (so a bad environment default is refused like a bad
option), but checks ``choices`` only on the command line. Each error names
where the value came from (``name``, e.g. ``"--conf (or env EXPERT_CONF)"``)
in one line.
"""
from __future__ import annotations

import argparse
import math


def number(name: str, kind: type = float, lo: float | None = None, hi: float | None = None, *,
           above: float | None = None):
    """A finite ``kind`` (int or float) with ``lo <= v <= hi`` and ``v > above`` where given (NaN never passes)."""
    what = "an integer" if kind is int else "a number"

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: {text!r} is not {what}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{name}: must be finite, got {text}")
        if lo is not None and v < lo or hi is not None and v > hi:
            span = f"{'-inf' if lo is None else lo}..{'inf' if hi is None else hi}"
            raise argparse.ArgumentTypeError(f"{name}: {text} outside {span}")
        if above is not None and not v > above:
            raise argparse.ArgumentTypeError(f"{name}: must be > {above}, got {text}")
        return v
    return parse


def one_of(choices, name: str):
    """A string among ``choices``."""
    def parse(text: str) -> str:
        if text not in choices:
            raise argparse.ArgumentTypeError(f"{name}: {text!r} is not one of {', '.join(choices)}")
        return text
    return parse
