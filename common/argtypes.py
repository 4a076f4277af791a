"""argparse value types and checks shared by every command line (the one module for them).

Each type checks a value wherever it comes from: argparse runs ``type`` on a
string default too (so a bad environment default is refused like a bad
option), but checks ``choices`` only on the command line. Each error names
where the value came from (``name``, e.g. ``"--conf (or env EXPERT_CONF)"``)
in one line.
"""
from __future__ import annotations

import argparse
import math
import os
import re

from common.keys import validate_namespace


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


# Options whose values are comma-separated numbers that may start with '-'.
VECTOR_OPTIONS = ("--start", "--helipad", "--x0", "--y0")


def join_negative_values(argv: list[str]) -> list[str]:
    """``--start -70,65,40`` -> ``--start=-70,65,40``: argparse would read the
    value as an unknown option because it starts with '-'."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a in VECTOR_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-") and "," in argv[i + 1]:
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def floats(n: int, name: str):
    """A parser of exactly ``n`` finite comma-separated numbers."""
    def parse(text: str) -> list[float]:
        try:
            vals = [float(v) for v in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: {text!r} is not {n} comma-separated numbers") from None
        if len(vals) != n or not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"{name}: expected {n} finite comma-separated numbers, got {text!r}")
        return vals
    return parse


def altitudes(name: str):
    """A parser of one or more comma-separated finite altitudes above the ground, m."""
    def parse(text: str) -> list[float]:
        vals = floats(len(text.split(",")), name)(text)
        if any(z <= 0 for z in vals):
            raise argparse.ArgumentTypeError(f"{name}: altitudes must be above ground, got {vals}")
        return vals
    return parse


def interval(name: str):
    """A parser of ``A,B`` with A <= B."""
    pair = floats(2, name)

    def parse(text: str) -> list[float]:
        a, b = pair(text)
        if a > b:
            raise argparse.ArgumentTypeError(f"{name}: range {text!r} has min > max")
        return [a, b]
    return parse


def int_range(name: str, lo: int, hi: int):
    """A parser of ``A,B``: integers with ``lo <= A <= B <= hi`` (a range of seeds, both ends included)."""
    def parse(text: str) -> list[int]:
        parts = text.split(",")
        try:
            a, b = (int(v) for v in parts) if len(parts) == 2 else (None, None)
        except ValueError:
            a = b = None
        if a is None:
            raise argparse.ArgumentTypeError(f"{name}: expected two comma-separated integers A,B, got {text!r}")
        if not lo <= a <= b <= hi:
            raise argparse.ArgumentTypeError(f"{name}: {text!r} must have {lo} <= A <= B <= {hi}")
        return [a, b]
    return parse


def non_negative(name: str):
    """A finite number >= 0."""
    return number(name, float, 0.0)


def positive_int(name: str):
    """An integer >= 1."""
    return number(name, int, 1)


def positive_float(name: str):
    """A finite number > 0."""
    return number(name, float, above=0.0)


def finite(name: str):
    """Any finite number."""
    return number(name, float)


def non_negative_int(name: str):
    """An integer >= 0."""
    return number(name, int, 0)


def unit_interval(name: str, closed_high: bool = True):
    """A number in [0, 1] (or [0, 1) with ``closed_high=False``)."""
    unit = number(name, float, 0.0, 1.0)

    def parse(text: str) -> float:
        v = unit(text)
        if not closed_high and v == 1.0:
            raise argparse.ArgumentTypeError(f"{name}: must be in [0, 1), got {text}")
        return v
    return parse


def namespace(name: str):
    """A parser of a key namespace (chunks of letters, digits, '_', '-', '.' separated by '/')."""
    def parse(text: str) -> str:
        try:
            return validate_namespace(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"{name}: {e}") from None
    return parse


def check_start(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The checks ``--start X,Y,Z`` and ``--scene-seed`` need together with the
    rest of a one-landing command line: Z above ground, a 32-bit seed."""
    if args.start[2] <= 0:
        parser.error(f"--start: Z must be above ground, got {args.start[2]}")
    if not 0 <= args.scene_seed < 2**32:
        parser.error(f"--scene-seed: {args.scene_seed} outside 0..2^32-1")


_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/\S+$")


def endpoints(text: str, option: str) -> list[str]:
    """Split a comma-separated Zenoh endpoint list, rejecting malformed ones."""
    out = [e.strip() for e in text.split(",") if e.strip()]
    for e in out:
        if not _ENDPOINT.match(e):
            raise argparse.ArgumentTypeError(f"{option}: {e!r} is not an endpoint like tcp/127.0.0.1:7447")
    return out


def existing_file(option: str):
    """A path that must name an existing file (a PEM certificate or key, a calibration, ...)."""
    def check(text: str) -> str:
        if not os.path.isfile(text):
            raise argparse.ArgumentTypeError(f"{option}: no such file {text!r}")
        return text
    return check


def key_chunk(name: str):
    """A single key chunk, e.g. a service name (``fusion``): the rule of a namespace chunk, no '/'."""
    ns = namespace(name)

    def parse(text: str) -> str:
        ns(text)
        if "/" in text:
            raise argparse.ArgumentTypeError(f"{name} {text!r}: must be a single name, e.g. fusion")
        return text
    return parse
