"""common.params: one declaration per parameter, and every service's README table generated from it."""
from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass

import pytest

from common import params
from common.params import check, nested, param
from services import options
from services.controller.core import ControllerConfig
from services.fusion.core import FusionConfig


@dataclass(frozen=True)
class Inner:
    gain: float = param(2.0, "a gain", "m/s", above=0.0)

    def __post_init__(self):
        check(self)


@dataclass(frozen=True)
class Demo:
    rate_hz: float = param(10.0, "a rate", "Hz", lo=1.0, hi=100.0)
    count: int = param(3, "a count", "frames", lo=1)
    mode: str = param("a", "a mode", choices=("a", "b"), option="--demo-mode", env="DEMO_MODE_X")
    loud: bool = param(False, "a switch")
    low: float = param(1.0, "must stay below rate_hz", "Hz", above=0.0)
    inner: Inner = nested(Inner, "inner")
    hidden: int = 7  # not declared: not an option

    def __post_init__(self):
        check(self)
        if self.low >= self.rate_hz:
            raise ValueError("Demo: low must be below rate_hz")


def parse(argv, monkeypatch=None, **env):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    p = argparse.ArgumentParser()
    params.add_options(p, Demo, "DEMO", "demo")
    return p, p.parse_args(argv)


def test_every_declared_field_is_an_option_with_its_environment_variable(monkeypatch):
    _, a = parse(["--rate-hz", "20", "--inner-gain", "3.5", "--loud", "yes"], monkeypatch, DEMO_COUNT="4",
                 DEMO_MODE_X="b")
    d = params.build(Demo, a, "DEMO")
    assert d == Demo(rate_hz=20.0, count=4, mode="b", loud=True, inner=Inner(3.5))
    assert [o.option for o in params.options(Demo, "DEMO")] == ["--rate-hz", "--count", "--demo-mode", "--loud",
                                                                 "--low", "--inner-gain"]
    assert [o.env for o in params.options(Demo, "DEMO")][-1] == "DEMO_INNER_GAIN"


@pytest.mark.parametrize("argv, env, says", [
    (["--rate-hz", "0.5"], {}, "--rate-hz (or env DEMO_RATE_HZ): 0.5 outside 1..100"),
    (["--rate-hz", "nan"], {}, "must be finite"),
    (["--count", "2.5"], {}, "is not an integer"),
    ([], {"DEMO_COUNT": "0"}, "--count (or env DEMO_COUNT): 0 outside >= 1"),
    (["--demo-mode", "c"], {}, "'c' is not one of a, b"),
    (["--loud", "maybe"], {}, "is not true or false"),
    ([], {"DEMO_INNER_GAIN": "0"}, "must be > 0"),
])
def test_a_bad_value_from_the_option_or_the_environment_is_one_line_naming_both(capsys, monkeypatch, argv, env, says):
    with pytest.raises(SystemExit) as e:
        parse(argv, monkeypatch, **env)
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and says in err, err


def test_the_declared_range_holds_for_a_config_built_in_code_too():
    with pytest.raises(ValueError, match=r"Demo.count: 0 outside >= 1"):
        Demo(count=0)
    with pytest.raises(ValueError, match=r"FusionConfig.window"):
        FusionConfig(window=0)
    with pytest.raises(ValueError, match=r"ControllerConfig.align_floor_frac"):
        ControllerConfig(align_floor_frac=1.5)


def test_a_cross_field_error_names_the_options_not_the_fields(monkeypatch):
    _, a = parse(["--low", "50", "--rate-hz", "20"], monkeypatch)
    with pytest.raises(ValueError) as e:
        params.build(Demo, a, "DEMO")
    assert str(e.value) == "Demo: --low (or env DEMO_LOW) must be below --rate-hz (or env DEMO_RATE_HZ)"


def test_the_table_has_one_row_per_declared_field_with_unit_and_range():
    rows = params.table((Demo, "DEMO")).splitlines()
    assert len(rows) == 2 + 6
    assert rows[2] == "| `--rate-hz` | `DEMO_RATE_HZ` | 10.0 | Hz | 1..100 | a rate |"
    n = len(dataclasses.fields(ControllerConfig))
    assert len(params.table((ControllerConfig, "CONTROLLER")).splitlines()) == 2 + n  # every field, not nine


def test_every_service_readme_table_is_what_the_code_declares():
    """Fails when a README's options table differs from the code: `python -m services.options --write` fixes it."""
    assert options.stale() == []


def test_a_readme_that_differs_is_caught_and_rewritten(tmp_path):
    readme = f"# x\n\n{params.BEGIN}\n| old | table |\n{params.END}\n\nafter\n"
    now, want = params.readme_block(readme, [(Demo, "DEMO")])
    assert now != want
    fixed = params.write_block(readme, [(Demo, "DEMO")])
    assert params.readme_block(fixed, [(Demo, "DEMO")])[0] == want and fixed.endswith("\n\nafter\n")


def _service_parsers():
    from services.controller.__main__ import build_parser as controller
    from services.expert.node import build_parser as expert
    from services.fusion.__main__ import build_parser as fusion
    from services.sim.__main__ import build_parser as sim
    return {"controller": controller(), "fusion": fusion(), "expert": expert("far"), "sim": sim()}


@pytest.mark.parametrize("name", ["controller", "fusion", "expert", "sim"])
def test_no_two_options_of_a_service_share_a_destination(name):
    """A declared field named like a Zenoh option (fusion's mode vs --mode) must not overwrite it."""
    dests = [a.dest for a in _service_parsers()[name]._actions if a.dest != "help"]
    assert len(dests) == len(set(dests)), sorted(d for d in dests if dests.count(d) > 1)
