"""common.compose reads only what the launcher runs and refuses the rest in one line.

Both compose files of the project parse; anchors and merge keys resolve as
Docker Compose resolves them; a key the launcher would not honour
(``depends_on`` conditions, ``networks``, ``ports`` on a service, an unknown
top-level key, a bad ``restart``) is a :class:`ComposeError` naming the file,
the service and the key.
"""
from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from common.compose import ComposeError, build_specs, compose_env, load_compose

ROOT = Path(__file__).resolve().parents[2]
ROUTER = """
services:
  router:
    image: eclipse/zenoh:1.10.2
    ports: ["7447:7447"]
    volumes: ["./router.json5:/etc/zenoh/router.json5:ro"]
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "compose.yaml"
    path.write_text(textwrap.dedent(text))
    return path


def refusal(tmp_path: Path, text: str) -> str:
    with pytest.raises(ComposeError) as e:
        load_compose(write(tmp_path, text))
    message = str(e.value)
    assert "\n" not in message and str(tmp_path / "compose.yaml") in message
    return message


@pytest.mark.parametrize("name", ["compose.yaml", "compose.vehicle.yaml"])
def test_the_project_compose_files_parse_and_build(name):
    doc = load_compose(ROOT / name)
    specs, port = build_specs(doc, ROOT, port=5000)
    assert port == 5000 and specs[0].router and specs[0].name == "router"
    for spec in specs[1:]:
        svc = doc["services"][spec.name]
        assert spec.argv[1:] == svc["command"][1:] and spec.restart.mode == "unless-stopped"
        assert spec.env["ZENOH_CONNECT"] == "tcp/127.0.0.1:5000"  # the merged x-session-env, rewritten
        assert spec.env["ZENOH_USER"] == spec.name and spec.env["AAV_NAMESPACE"] == "aav/0"
        assert svc["depends_on"] == ["router"] and svc["init"] is True  # from the x-service merge


def test_anchors_and_merge_keys_resolve_with_own_keys_winning(tmp_path):
    # An anchor is defined before its use: the x-* fields come first, as in compose.yaml.
    doc = load_compose(write(tmp_path, """
x-service: &svc
  restart: on-failure:3
  depends_on: [router]
x-env: &env
  A: "1"
  B: base
  FLAG: yes
""" + ROUTER + """
  app:
    <<: *svc
    command: ["python", "-c", "pass"]
    environment:
      <<: *env
      B: own
"""))
    app = doc["services"]["app"]
    assert app["restart"] == "on-failure:3" and app["depends_on"] == ["router"]
    assert compose_env(app) == {"A": "1", "B": "own", "FLAG": "true"}


def test_environment_as_a_list(tmp_path):
    doc = load_compose(write(tmp_path, ROUTER + """
  app:
    command: python -c pass
    environment: ["A=1", "B=x=y", "FROM_HOST"]
"""))
    assert compose_env(doc["services"]["app"]) == {"A": "1", "B": "x=y"}


def test_healthcheck_devices_init_build_are_accepted(tmp_path):
    load_compose(write(tmp_path, ROUTER + """
  app:
    build: .
    init: true
    command: ["python", "-c", "pass"]
    devices: ["/dev/video0:/dev/video0"]
    healthcheck: {test: ["CMD", "true"], interval: 10s}
"""))


def test_depends_on_with_conditions_is_refused(tmp_path):
    message = refusal(tmp_path, ROUTER + """
  app:
    command: ["python", "-c", "pass"]
    depends_on:
      router: {condition: service_healthy}
""")
    assert "'app'" in message and "'depends_on'" in message and "conditions" in message


def test_depends_on_an_unknown_service_is_refused(tmp_path):
    message = refusal(tmp_path, ROUTER + """
  app:
    command: ["python", "-c", "pass"]
    depends_on: [db]
""")
    assert "'app'" in message and "'db'" in message


@pytest.mark.parametrize("key, value", [("networks", "[front]"), ("env_file", ".env"), ("user", "1000"),
                                        ("ports", '["80:80"]'), ("volumes", '["./data:/data"]')])
def test_unknown_or_misplaced_service_keys_are_refused(tmp_path, key, value):
    message = refusal(tmp_path, ROUTER + f"""
  app:
    command: ["python", "-c", "pass"]
    {key}: {value}
""")
    assert "service 'app'" in message and f"key {key!r}" in message
    if key in ("ports", "volumes"):
        assert "only on the router" in message


@pytest.mark.parametrize("key", ["networks", "version", "secrets"])
def test_unknown_top_level_keys_are_refused(tmp_path, key):
    message = refusal(tmp_path, ROUTER + f"{key}: {{}}\n")
    assert f"top-level key {key!r}" in message


def test_a_bad_restart_policy_names_file_service_and_key(tmp_path):
    message = refusal(tmp_path, ROUTER + """
  app:
    command: ["python", "-c", "pass"]
    restart: sometimes
""")
    assert "service 'app'" in message and "'restart'" in message and "sometimes" in message


def test_a_file_without_services_is_refused(tmp_path):
    assert "no 'services:' mapping" in refusal(tmp_path, "x-only: 1\n")
