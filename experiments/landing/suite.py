"""Benchmark suites: a YAML file of scenarios, each a set of ``experiments.trials`` options.

    trials: 10          # per scenario and model
    seed: 0
    models: [dual, dual:tracked, dual:confidence]
    scenarios:
      nominal: {models: [dual, near, far]}
      wind8: {wind: 8, gust: 2}

A scenario's keys (besides ``models`` and ``trials``) are ``experiments.trials``
long options with ``_`` for ``-``, valued as on the command line (a number,
``true`` for a flag, or the same text, e.g. ``z0: "120,150"``). Without
``scene_seed`` or ``scene_seeds`` a scenario draws each trial's city from
0..9999 (cities no expert trained on). A model is
written as ``MODE[:GATE[:SMOOTHING]]``; its string is its name in the results.

Everything is checked before anything flies: unknown keys, keys the trials
harness does not have, and values its parser refuses are errors naming the
scenario and the key (:class:`SuiteError`, one line).
"""
from __future__ import annotations

import contextlib
import io
import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

# The scenario keys of the benchmark, in the order they are passed on.
SCENARIO_KEYS = ("scene_seeds", "scene_seed", "x0", "y0", "z0", "helipad", "wind", "gust", "weather", "frame_drop",
                 "camera_latency_ms", "twin_pad", "occlusion", "pad_style", "pad_prior_sigma_m", "clock", "camera_hz",
                 "time_limit_s", "schedule", "schedule_rule",
                 "schedule_ambiguous_both", "schedule_window")
TOP_KEYS = ("trials", "seed", "models", "scenarios", "defaults")
DEFAULT_CITIES = "0,9999"  # a scenario without scene_seed(s) draws each trial's city from these (never trained on)
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")  # a scenario name is a folder name


class SuiteError(ValueError):
    """A suite file that cannot be flown: one line naming the scenario and key."""


@dataclass(frozen=True)
class Scenario:
    """One scenario: its settings (suite keys -> values as written), models and trials."""

    name: str
    settings: dict
    models: tuple[str, ...]
    trials: int
    seed: int

    def model_arg(self) -> str:
        """``--models`` for the trials harness: each model named by its own string (``dual:tracked=dual:tracked``)."""
        return ",".join(m if ":" not in m else f"{m}={m}" for m in self.models)

    def argv(self) -> list[str]:
        """The ``experiments.trials`` options of this scenario (without ``--out``)."""
        out = ["--models", self.model_arg(), "--trials", str(self.trials), "--seed", str(self.seed)]
        for key in SCENARIO_KEYS:
            if key not in self.settings:
                continue
            value, option = self.settings[key], "--" + key.replace("_", "-")
            if value is True:
                out.append(option)
            elif value is not False:
                out += [option, _text(value)]
        return out


@dataclass(frozen=True)
class Suite:
    trials: int
    seed: int
    scenarios: dict[str, Scenario] = field(default_factory=dict)

    def models(self) -> list[str]:
        """Every model of the suite, in the order first named."""
        seen: dict[str, None] = {}
        for sc in self.scenarios.values():
            seen.update(dict.fromkeys(sc.models))
        return list(seen)


def _text(value) -> str:
    if isinstance(value, (list, tuple)):
        return ",".join(_text(v) for v in value)
    if isinstance(value, float) and value.is_integer():
        return str(int(value)) if abs(value) < 1e15 else repr(value)
    return str(value)


def _models(where: str, value) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",")]
    if not isinstance(value, list) or not value or not all(isinstance(m, str) and m for m in value):
        raise SuiteError(f"{where}: models must be a non-empty list of model strings, got {value!r}")
    if len(set(value)) != len(value):
        raise SuiteError(f"{where}: models named twice in {value}")
    return tuple(value)


def _positive_int(where: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SuiteError(f"{where}: expected a positive integer, got {value!r}")
    return value


def parse_suite(data, source: str = "suite", check=None) -> Suite:
    """A suite from its parsed YAML; ``check(scenario)`` (default: the trials parser) validates each one."""
    if not isinstance(data, dict):
        raise SuiteError(f"{source}: expected a mapping with 'scenarios', got {type(data).__name__}")
    unknown = sorted(set(data) - set(TOP_KEYS))
    if unknown:
        raise SuiteError(f"{source}: unknown top-level key(s) {unknown}; expected {list(TOP_KEYS)}")
    trials = _positive_int(f"{source}: trials", data.get("trials", 10))
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SuiteError(f"{source}: seed: expected a non-negative integer, got {seed!r}")
    models = _models(f"{source}: models", data.get("models", ["dual"]))
    defaults = data.get("defaults") or {}
    scenarios = data.get("scenarios")
    if not isinstance(scenarios, dict) or not scenarios:
        raise SuiteError(f"{source}: 'scenarios' must be a non-empty mapping of name -> settings")
    out = {}
    for name, settings in scenarios.items():
        where = f"{source}: scenario {name!r}"
        if not isinstance(name, str) or not NAME.match(name):
            raise SuiteError(f"{where}: a name is letters, digits, '_', '-' or '.' (it names a folder)")
        settings = {**defaults, **(settings or {})}
        if not isinstance(settings, dict):
            raise SuiteError(f"{where}: settings must be a mapping, got {type(settings).__name__}")
        bad = sorted(set(settings) - set(SCENARIO_KEYS) - {"models", "trials"})
        if bad:
            raise SuiteError(f"{where}: unknown key(s) {bad}; a scenario takes models, trials and {list(SCENARIO_KEYS)}")
        if "scene_seed" not in settings and "scene_seeds" not in settings:
            settings["scene_seeds"] = DEFAULT_CITIES
        sc = Scenario(name, {k: v for k, v in settings.items() if k not in ("models", "trials")},
                      _models(f"{where}: models", settings.get("models", list(models))),
                      _positive_int(f"{where}: trials", settings.get("trials", trials)), seed)
        (check or check_with_trials)(sc, where)
        out[name] = sc
    return Suite(trials, seed, out)


def check_with_trials(sc: Scenario, where: str) -> None:
    """Refuse what ``experiments.trials`` would refuse, naming the scenario and the option's key."""
    from experiments.landing import trials

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            trials.parse_args([*sc.argv(), "--out", "runs/suite-check"])
        return
    except SystemExit:
        pass
    message = err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else "refused"
    message = message.split("error: ", 1)[-1]
    key = next((k for k in sc.settings if f"--{k.replace('_', '-')}" in message), None)
    if "unrecognized arguments" in message and key:
        message = f"experiments.trials has no option --{key.replace('_', '-')} (not built yet)"
    raise SuiteError(f"{where}" + (f", key {key!r}" if key else "") + f": {message}")


def load_suite(path: str | Path, check=None) -> Suite:
    """Read and check a suite file (see the module docstring)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as e:
        raise SuiteError(f"{path}: cannot read ({e.strerror})") from None
    except yaml.YAMLError as e:
        raise SuiteError(f"{path}: not YAML ({str(e).splitlines()[0]})") from None
    return parse_suite(data, str(path), check)
