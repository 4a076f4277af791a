"""Command-line value parsers shared by the experiment tools.

Each parser raises ``argparse.ArgumentTypeError`` with the option's name, so
a bad value is one clear line before anything starts.
"""
from __future__ import annotations

import argparse
import math

from common.argtypes import number
from common.keys import validate_namespace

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


def interval(name: str):
    """A parser of ``A,B`` with A <= B."""
    pair = floats(2, name)

    def parse(text: str) -> list[float]:
        a, b = pair(text)
        if a > b:
            raise argparse.ArgumentTypeError(f"{name}: range {text!r} has min > max")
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
