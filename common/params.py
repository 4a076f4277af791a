"""One declaration per parameter: a config dataclass field says its help, unit and range once.

PX4's parameter metadata is the model: every tunable is declared where it is
defined, and everything else is built from that declaration::

    @dataclass(frozen=True)
    class FusionConfig:
        window: int = param(5, "moving-average length N", "frames", lo=1)

        def __post_init__(self):
            check(self)                       # the declared ranges, for configs built in code too

From the declaration:

- :func:`add_options` adds one argparse option per field (``--window``; the
  declaration may name another, and aliases), whose default comes from the
  environment variable ``<PREFIX>_<FIELD>`` (``FUSION_WINDOW``; or the one
  declared); a bad value from either path exits with one line naming the
  option and the variable;
- :func:`build` turns the parsed options back into the dataclass, naming
  options instead of fields in a cross-field error;
- :func:`table` renders the option table of the service's README, and
  :func:`readme_block` keeps each README's table equal to the code
  (``python -m services.options`` checks every service, tests/test_params.py
  fails when they differ, ``python -m services.options --write`` rewrites them).

A field holding another declared dataclass (:func:`nested`) contributes its
fields under a prefix (``track`` -> ``--track-gate-chi2``, ``FUSION_TRACK_GATE_CHI2``).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
from dataclasses import dataclass, field
from typing import Any, Callable, get_type_hints

PARAM, NESTED = "param", "nested"
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off", "")
_METAVAR = {int: "N", float: "X", str: "TEXT", bool: "BOOL"}


@dataclass(frozen=True)
class Spec:
    """What a declared field is: ``help`` (meaning), ``unit`` ("" = none), and its allowed values:
    ``lo <= v <= hi``, ``v > above``, or one of ``choices``. ``option``/``env`` override the derived names."""

    help: str
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    above: float | None = None
    choices: tuple[str, ...] | None = None
    option: str | None = None
    env: str | None = None
    aliases: tuple[str, ...] = ()
    validate: Callable[[Any], str | None] | None = None  # a further check: the reason a value is bad, or None
    range_note: str = ""  # the allowed values in words, when ``validate`` decides them
    dest: str | None = None  # the argparse dest, where the field name is another option's (fusion's mode: Zenoh's --mode)

    def range_text(self) -> str:
        if self.range_note:
            return self.range_note
        if self.choices is not None:
            return " \\| ".join(self.choices) if self.choices else "any"
        parts = []
        if self.above is not None:
            parts.append(f"> {self.above:g}")
        if self.lo is not None and self.hi is not None:
            parts.append(f"{self.lo:g}..{self.hi:g}")
        elif self.lo is not None:
            parts.append(f">= {self.lo:g}")
        elif self.hi is not None:
            parts.append(f"<= {self.hi:g}")
        return ", ".join(parts) or "any"


def param(default: Any, help: str, unit: str = "", **spec) -> Any:
    """A dataclass field declared as a parameter (see :class:`Spec` for ``spec``)."""
    return field(default=default, metadata={PARAM: Spec(help, unit, **spec)})


def nested(factory, prefix: str) -> Any:
    """A field holding another declared dataclass, its options prefixed by ``prefix``."""
    return field(default_factory=factory, metadata={NESTED: prefix})


@dataclass(frozen=True)
class Option:
    """One declared field as a command line sees it."""

    path: tuple[str, ...]  # field names from the top config down, e.g. ("track", "gate_chi2")
    dest: str  # argparse dest, e.g. "track_gate_chi2"
    option: str  # e.g. "--track-gate-chi2"
    env: str  # e.g. "FUSION_TRACK_GATE_CHI2"
    kind: type  # float, int, str or bool
    default: Any
    spec: Spec

    @property
    def where(self) -> str:
        return f"{self.option} (or env {self.env})"


def options(cls, env_prefix: str, _path: tuple[str, ...] = (), _names: tuple[str, ...] = ()) -> list[Option]:
    """Every declared field of ``cls`` (nested ones flattened), in declaration order."""
    hints, out = get_type_hints(cls), []
    for f in dataclasses.fields(cls):
        if NESTED in f.metadata:
            sub = f.metadata[NESTED]
            out += options(hints[f.name], env_prefix, _path + (f.name,), _names + (sub,))
            continue
        spec = f.metadata.get(PARAM)
        if spec is None:
            continue
        name = "_".join(_names + (f.name,))
        out.append(Option(_path + (f.name,), spec.dest or name, spec.option or "--" + name.replace("_", "-"),
                          spec.env or f"{env_prefix}_{name.upper()}", hints[f.name], f.default, spec))
    return out


def shown(value: Any) -> str:
    """A default as a reader should see it (an empty text is "(empty)")."""
    return "(empty)" if value == "" else text(value)


def text(value: Any) -> str:
    """A default as the environment would spell it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def convert(o: Option, raw: str) -> Any:
    """``raw`` as ``o``'s type, checked against its range; ValueError naming the option otherwise."""
    kind, spec = o.kind, o.spec
    if kind is bool:
        low = raw.strip().lower()
        if low not in _TRUE + _FALSE:
            raise ValueError(f"{o.where}: {raw!r} is not true or false")
        return low in _TRUE
    if kind is str:
        value = raw
    else:
        try:
            value = kind(raw)
        except ValueError:
            raise ValueError(f"{o.where}: {raw!r} is not {'an integer' if kind is int else 'a number'}") from None
    why = violation(spec, value)
    if why:
        raise ValueError(f"{o.where}: {why}")
    return value


def violation(spec: Spec, value: Any) -> str | None:
    """Why ``value`` is outside ``spec`` (None if it is not)."""
    if spec.validate is not None:
        why = spec.validate(value)
        if why:
            return why
    if spec.choices is not None:
        return None if value in spec.choices else f"{value!r} is not one of {', '.join(spec.choices)}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    if not math.isfinite(value):
        return f"must be finite, got {value}"
    if spec.above is not None and not value > spec.above:
        return f"must be > {spec.above:g}, got {value:g}"
    if (spec.lo is not None and value < spec.lo) or (spec.hi is not None and value > spec.hi):
        return f"{value:g} outside {spec.range_text()}"
    return None


def check(obj) -> None:
    """Raise ValueError if a declared field of ``obj`` (a config instance) is outside its range."""
    for f in dataclasses.fields(obj):
        spec = f.metadata.get(PARAM)
        if spec is not None:
            why = violation(spec, getattr(obj, f.name))
            if why:
                raise ValueError(f"{type(obj).__name__}.{f.name}: {why}")


def add_options(parser: argparse.ArgumentParser, cls, env_prefix: str, title: str) -> None:
    """One option per declared field of ``cls``, defaults from the environment, checked on both paths."""
    g = parser.add_argument_group(title)
    for o in options(cls, env_prefix):
        def parse(raw: str, o=o):
            try:
                return convert(o, raw)
            except ValueError as e:
                raise argparse.ArgumentTypeError(str(e)) from None
        meta = "{" + ",".join(o.spec.choices) + "}" if o.spec.choices else _METAVAR[o.kind]
        unit = f", {o.spec.unit}" if o.spec.unit else ""
        g.add_argument(o.option, *o.spec.aliases, dest=o.dest, type=parse, metavar=meta,
                       default=os.environ.get(o.env, text(o.default)),
                       help=f"{o.spec.help}{unit}; {o.spec.range_text()} (env {o.env}; default {shown(o.default)})"
                       .replace("%", "%%").replace("\\|", "|"))


def build(cls, args: argparse.Namespace, env_prefix: str):
    """The ``cls`` of parsed options; a ValueError's field names become option names."""
    opts = options(cls, env_prefix)
    values: dict = {}
    for o in opts:
        node = values
        for name in o.path[:-1]:
            node = node.setdefault(name, {})
        node[o.path[-1]] = getattr(args, o.dest)
    try:
        return _make(cls, values)
    except ValueError as e:
        by_name = {o.path[-1]: o.where for o in opts}
        names = "|".join(sorted(map(re.escape, by_name), key=len, reverse=True))
        raise ValueError(re.sub(rf"\b({names})\b", lambda m: by_name[m.group(1)], str(e))) from None


def _make(cls, values: dict):
    hints = get_type_hints(cls)
    kw = {k: (_make(hints[k], v) if isinstance(v, dict) else v) for k, v in values.items()}
    return cls(**kw)


def table(*decls: tuple[type, str]) -> str:
    """The README option table of ``(config class, env prefix)`` pairs."""
    rows = ["| option | environment | default | unit | range | meaning |", "|---|---|---|---|---|---|"]
    for cls, prefix in decls:
        for o in options(cls, prefix):
            names = ", ".join(f"`{n}`" for n in (o.option, *o.spec.aliases))
            rows.append(f"| {names} | `{o.env}` | {shown(o.default)} | {o.spec.unit or '-'} | "
                        f"{o.spec.range_text()} | {o.spec.help.replace('|', chr(92) + '|')} |")
    return "\n".join(rows)


# -- README tables -------------------------------------------------------------------

BEGIN = "<!-- options: generated by `python -m services.options --write`; edit the code, not this table -->"
END = "<!-- /options -->"


def readme_block(readme: str, decls) -> tuple[str, str]:
    """(the table now in ``readme``, the table the code declares); ValueError if the README has no block."""
    if BEGIN not in readme or END not in readme:
        raise ValueError("no generated options block")
    now = readme.split(BEGIN, 1)[1].split(END, 1)[0].strip()
    return now, table(*decls)


def write_block(readme: str, decls) -> str:
    """``readme`` with its generated block replaced by the table the code declares."""
    head, rest = readme.split(BEGIN, 1)
    return f"{head}{BEGIN}\n{table(*decls)}\n{END}{rest.split(END, 1)[1]}"
