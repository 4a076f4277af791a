"""compose.mesh.yaml and the mesh routers' configs are right (issue 18 §1), and the compose
features they use work: profiles, ``extends`` with compose's merge rules, ``!override``/``!reset``.

- each profile of compose.mesh.yaml runs one router and the services of its
  host, each exactly compose.yaml's service but for the router it reaches;
- the router of host A also listens on its config's TLS port, the one router B dials;
- zenoh/mesh/router_*.json5 are what ``python -m common.mesh`` makes from
  zenoh/router.json5 now (a stale file fails here), keep every rule of it,
  and add only the peer router's policy, bound to the peer's certificate name;
- a mesh login is in the dictionary, with the password router B uses.
"""
from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest
import zenoh

from common import mesh
from common.compose import ComposeError, build_specs, load_compose

ROOT = Path(__file__).resolve().parents[2]
MESH = ROOT / "compose.mesh.yaml"
HOSTS = {"host-a": ["router_a", "sim", "fusion", "controller"], "host-b": ["router_b", "far_expert", "near_expert"]}


@pytest.mark.parametrize("profile", sorted(HOSTS))
def test_each_profile_runs_one_router_and_its_hosts_services_as_compose_yaml_does(profile):
    specs, _ = build_specs(load_compose(MESH), ROOT, port=5100, profile=profile)
    assert [s.name for s in specs] == HOSTS[profile] and specs[0].router
    single = {s.name: s for s in build_specs(load_compose(ROOT / "compose.yaml"), ROOT, port=5100)[0]}
    for spec in specs[1:]:
        assert spec.argv == single[spec.name].argv
        assert spec.env == single[spec.name].env  # only the router's name differed, and both are rewritten
        assert spec.restart == single[spec.name].restart
    assert load_compose(MESH)["services"]["sim"]["depends_on"] == ["router_a"]  # !override, not appended


def test_router_a_keeps_its_tls_port_for_router_b_and_router_b_only_its_local_one():
    doc = load_compose(MESH)
    a = build_specs(doc, ROOT, port=5100, profile="host-a")[0][0].argv
    b = build_specs(doc, ROOT, port=5100, profile="host-b")[0][0].argv
    assert a[a.index("--listen") + 1] == f"tcp/127.0.0.1:5100,tls/[::]:{mesh.MESH_PORT}"
    assert b[b.index("--listen") + 1] == "tcp/127.0.0.1:5100"
    assert a[a.index("--config") + 1].endswith("zenoh/mesh/router_a.json5")


def test_without_a_profile_the_two_routers_are_refused_with_a_hint():
    with pytest.raises(ComposeError, match="choose one host with --profile"):
        build_specs(load_compose(MESH), ROOT)
    with pytest.raises(ComposeError, match="unknown profile 'host-c'"):
        build_specs(load_compose(MESH), ROOT, profile="host-c")


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


BASE = """
services:
  router: {image: eclipse/zenoh:1.10.2}
  svc:
    command: ["python", "-m", "a"]
    depends_on: [router]
    restart: unless-stopped
    environment: {A: "1", B: "2"}
    healthcheck: {test: ["CMD", "x"], interval: 10s}
"""


def _child(tmp_path: Path, own: str) -> Path:
    """A compose file whose ``svc`` extends base.yaml's and says ``own`` (YAML lines of the service) itself."""
    _write(tmp_path, "base.yaml", BASE)
    body = "".join(f"    {line}\n" for line in textwrap.dedent(own).strip().splitlines())
    return _write(tmp_path, "child.yaml", "services:\n  router: {image: eclipse/zenoh:1.10.2}\n  svc:\n"
                  "    extends: {file: base.yaml, service: svc}\n" + body)


def test_extends_merges_as_compose_does(tmp_path):
    path = _child(tmp_path, """
        command: ["python", "-m", "b"]
        environment: {B: "3", C: "4"}
        healthcheck: {test: ["CMD", "y"]}
        restart: !reset null
        """)
    svc = load_compose(path)["services"]["svc"]
    assert svc["command"] == ["python", "-m", "b"]  # replaced
    assert svc["environment"] == {"A": "1", "B": "3", "C": "4"}  # merged, own keys win
    assert svc["healthcheck"] == {"test": ["CMD", "y"], "interval": "10s"}  # map merged, test replaced
    assert "restart" not in svc and svc["depends_on"] == ["router"]


def test_lists_compose_would_append_are_refused_unless_overridden(tmp_path):
    path = _child(tmp_path, "depends_on: [router]")
    with pytest.raises(ComposeError, match=r"service 'svc': key 'depends_on' would be appended.*!override"):
        load_compose(path)
    assert load_compose(_child(tmp_path, "depends_on: !override [router]"))["services"]["svc"]["depends_on"] == ["router"]


@pytest.mark.parametrize("extends, message", [
    ("{file: base.yaml, service: nope}", "extends unknown service 'nope'"),
    ("{service: svc, other: 1}", "'extends' must be"),
    ("{service: svc}", "nested deeper than"),  # a service extending itself
])
def test_bad_extends_are_refused_in_one_line(tmp_path, extends, message):
    _write(tmp_path, "base.yaml", BASE)
    path = _write(tmp_path, "child.yaml", f"""
        services:
          router: {{image: eclipse/zenoh:1.10.2}}
          svc:
            extends: {extends}
        """)
    with pytest.raises(ComposeError, match=message) as e:
        load_compose(path)
    assert "\n" not in str(e.value)


def test_the_mesh_router_configs_are_up_to_date():
    assert mesh.stale() == [], "run python -m common.mesh"


def _acl(path: Path) -> dict:
    return json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))


@pytest.mark.parametrize("role, peer", [("a", mesh.ROUTER_B_CN), ("b", mesh.ROUTER_A_CN)])
def test_mesh_routers_keep_every_rule_and_trust_only_the_peers_certificate(role, peer):
    base, ours = _acl(ROOT / "zenoh" / "router.json5"), _acl(mesh.config_path(role))
    for part in ("rules", "subjects", "policies"):
        assert ours[part][:len(base[part])] == base[part]
        assert len(ours[part]) == len(base[part]) + 1
    assert ours["default_permission"] == "deny"
    assert ours["subjects"][-1]["cert_common_names"] == [peer] and not ours["subjects"][-1]["usernames"]
    conf = zenoh.Config.from_file(str(mesh.config_path(role)))
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True


def test_router_b_logs_in_to_router_a_with_a_login_of_the_dictionary():
    conf = zenoh.Config.from_file(str(mesh.config_path("b")))
    user = json.loads(conf.get_json("transport/auth/usrpwd/user"))
    password = json.loads(conf.get_json("transport/auth/usrpwd/password"))
    lines = (ROOT / "zenoh" / "users.txt").read_text().split("\n")
    assert f"{user}:{password}" in lines
    assert json.loads(conf.get_json("connect/endpoints")) == [f"tls/{mesh.HOST_A}:{mesh.MESH_PORT}"]
