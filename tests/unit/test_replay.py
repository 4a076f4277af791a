"""The in-process loop's experts are the stack's: compose.yaml's backend, the services' thresholds."""
from __future__ import annotations

import pytest

from common.launch import compose_env, load_compose
from experiments.landing.replay import compose_backend, load_experts, parse_args
from services.expert.node import ExpertConfig
from tests.conftest import ROOT


def test_the_default_backend_is_the_one_compose_gives_both_experts():
    services = load_compose(ROOT / "compose.yaml")["services"]
    backends = {name: compose_env(services[name]).get("EXPERT_BACKEND", "torch") for name in ("far_expert",
                                                                                              "near_expert")}
    assert set(backends.values()) == {compose_backend()}, f"compose's experts differ: {backends}"


@pytest.mark.parametrize("backend", [None, "torch"])
def test_load_experts_builds_both_on_the_backend_asked(backend):
    cores = load_experts("dual", backend=backend)
    assert list(cores) == ["far", "near"]
    assert {n: c.detector.input_size for n, c in cores.items()} == {"far": 832, "near": 512}
    assert {c.detector.backend for c in cores.values()} == {backend or compose_backend()}
    assert cores["near"].detector.conf_threshold == ExpertConfig().conf


def test_backend_option_is_checked(capsys):
    assert parse_args(["--start", "0,0,30"]).backend is None  # compose's, resolved when the experts load
    with pytest.raises(SystemExit):
        parse_args(["--start", "0,0,30", "--backend", "tensorrt"])
    assert "--backend" in capsys.readouterr().err


def test_the_oracle_replay_flies_the_loop_to_touchdown(capsys):
    """--oracle (the true pad box for both experts) through the experts' real core: it takes the same
    detect(img, with_sigma=..., window=...) call as a trained expert and the loop lands."""
    from experiments.landing.replay import main

    assert main(parse_args(["--oracle", "--start", "-78,73,45"])) == 0
    assert capsys.readouterr().out.startswith("touchdown after ")
