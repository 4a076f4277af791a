"""Read the subset of a compose file that the local launcher runs.

Only what ``compose.yaml`` and ``compose.vehicle.yaml`` use is accepted, so
that nothing written in a compose file is silently not done:

- top level: ``services`` and ``x-*`` extension fields (the YAML anchors;
  ``<<`` merge keys are resolved by the YAML loader);
- a service: ``image`` (the router's: ``eclipse/zenoh``), ``build``,
  ``command``, ``environment`` (map or list), ``restart``, ``depends_on`` as a
  plain list of services, ``init`` (Docker's PID 1; the launcher reaps and
  forwards signals itself), ``profiles`` (a list of names: such a service runs
  only when one of them is chosen, ``--profile``; compose.mesh.yaml has one
  profile per host), and only on the router ``ports`` (its published port) and
  ``volumes`` (its JSON5 config);
- ``healthcheck`` is accepted and NOT run locally: the launcher restarts a
  process that exits, not one that is unhealthy (``python -m common.health``
  checks a token by hand);
- ``devices`` is accepted and ignored locally: a process sees the host's
  devices anyway;
- ``extends: {file: F, service: S}`` (or ``{service: S}`` in the same file):
  the service starts as S of F and what it says itself is merged over it as
  compose merges: mappings key by key (``environment`` included), ``command``
  and a healthcheck's ``test`` replaced, a value tagged ``!override``
  replaced and ``!reset`` removed. Two lists compose would append (e.g.
  ``depends_on``) are refused: write ``!override`` to say which one wins.

Anything else (``depends_on`` with conditions, ``networks``, ``env_file``,
an unknown key) raises :class:`ComposeError`, one line naming the file, the
service and the key. :func:`build_specs` turns the document into processes:
the router becomes ``python -m common.router`` and the endpoint
``tcp/router:7447`` becomes ``tcp/127.0.0.1:PORT``.
"""
from __future__ import annotations

import os
import re
import shlex
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import yaml

from common.keys import validate_namespace
from common.supervisor import LOCALHOST, ProcessSpec, RestartPolicy

ROUTER_IMAGE = "eclipse/zenoh"
DEFAULT_ROUTER_PORT = 7447
PYTHONS = ("python", "python3")

SERVICE_KEYS = frozenset({"image", "build", "command", "environment", "restart", "depends_on", "init",
                          "healthcheck", "devices", "profiles"})
ROUTER_ONLY_KEYS = frozenset({"ports", "volumes"})


class ComposeError(ValueError):
    """compose.yaml says something this launcher cannot run."""


@dataclass
class ServiceSpec(ProcessSpec):
    """One process to run: what compose says, turned into a local command."""

    router: bool = False


# ----------------------------------------------------------------- reading and refusing


class _Override:
    """A value tagged ``!override``: it replaces what ``extends`` brought."""

    def __init__(self, value):
        self.value = value


_RESET = object()  # a value tagged ``!reset``: the key is removed
REPLACED_LISTS = frozenset({"command", "entrypoint", "test"})  # lists compose replaces rather than appends
MAX_EXTENDS_DEPTH = 8


class _Loader(yaml.SafeLoader):
    """safe_load plus compose's ``!override`` and ``!reset`` tags."""


def _tagged(loader: yaml.SafeLoader, node):
    if isinstance(node, yaml.MappingNode):
        return loader.construct_mapping(node, deep=True)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)


_Loader.add_constructor("!override", lambda loader, node: _Override(_tagged(loader, node)))
_Loader.add_constructor("!reset", lambda loader, node: _RESET)


def _read(path: Path) -> dict:
    with open(path, encoding="utf-8") as f:
        doc = yaml.load(f, Loader=_Loader)  # a SafeLoader with two extra tags
    if not isinstance(doc, dict) or not isinstance(doc.get("services"), dict) or not doc["services"]:
        raise ComposeError(f"{path}: no 'services:' mapping")
    return doc


def load_compose(path: str | os.PathLike) -> dict:
    """Read a compose file; raise ComposeError for anything the launcher would not do."""
    path = Path(path)
    doc = _read(path)
    doc["services"] = {name: _resolve(path, doc, name, 0) for name in doc["services"]}
    check_compose(doc, path)
    return doc


def _resolve(path: Path, doc: Mapping, name: str, depth: int) -> dict:
    """Service ``name`` of ``doc`` (read from ``path``) with its ``extends`` merged in and the tags applied."""
    svc = doc["services"].get(name)
    if not isinstance(svc, Mapping):
        return svc
    svc = dict(svc)
    ext = svc.pop("extends", None)
    if ext is None:
        return _merge({}, svc, path, name)
    if depth >= MAX_EXTENDS_DEPTH:
        raise ComposeError(f"{path}: service {name!r}: 'extends' nested deeper than {MAX_EXTENDS_DEPTH}")
    if not isinstance(ext, Mapping) or not isinstance(ext.get("service"), str) or set(ext) - {"file", "service"}:
        raise ComposeError(f"{path}: service {name!r}: 'extends' must be {{service: S}} or {{file: F, service: S}}")
    base_path = (path.parent / ext["file"]).resolve() if ext.get("file") else path
    base_doc = _read(base_path) if base_path != path else doc
    if ext["service"] not in base_doc["services"]:
        raise ComposeError(f"{path}: service {name!r}: extends unknown service {ext['service']!r} of {base_path.name}")
    base = _resolve(base_path, base_doc, ext["service"], depth + 1)
    return _merge(dict(base), svc, path, name)


def _merge(base: dict, child: Mapping, path: Path, name: str) -> dict:
    for key, value in child.items():
        if value is _RESET:
            base.pop(key, None)
        elif isinstance(value, _Override):
            base[key] = value.value
        elif key == "environment":
            base[key] = {**_env_map(base.get(key)), **_env_map(value)}
        elif isinstance(value, Mapping) and isinstance(base.get(key), Mapping):
            base[key] = _merge(dict(base[key]), value, path, name)
        elif isinstance(value, list) and isinstance(base.get(key), list) and key not in REPLACED_LISTS:
            raise ComposeError(f"{path}: service {name!r}: key {key!r} would be appended to the extended one's; "
                               "tag it !override (or !reset) to say which wins")
        else:
            base[key] = value
    return base


def check_compose(doc: Mapping, path: str | os.PathLike = "compose file") -> None:
    """Refuse top-level and service keys outside what the launcher runs (see the module docstring)."""
    for key in doc:
        if key != "services" and not str(key).startswith("x-"):
            raise ComposeError(f"{path}: top-level key {key!r} is not supported by the local launcher "
                               "(only 'services' and x-* extension fields)")
    for name, svc in doc["services"].items():
        if not isinstance(svc, Mapping):
            raise ComposeError(f"{path}: service {name!r}: expected a mapping, got {type(svc).__name__}")
        allowed = SERVICE_KEYS | (ROUTER_ONLY_KEYS if is_router(svc) else frozenset())
        for key in svc:
            if key not in allowed:
                where = "only on the router" if key in ROUTER_ONLY_KEYS else "not supported by the local launcher"
                raise ComposeError(f"{path}: service {name!r}: key {key!r} is {where}")
        _check_depends_on(path, name, svc.get("depends_on"), doc["services"])
        profiles = svc.get("profiles", [])
        if not isinstance(profiles, list) or not all(isinstance(v, str) and v for v in profiles):
            raise ComposeError(f"{path}: service {name!r}: key 'profiles' must be a list of names")
        try:
            RestartPolicy.parse(svc.get("restart"))
        except ValueError as e:
            raise ComposeError(f"{path}: service {name!r}: key 'restart': {e}") from None


def _check_depends_on(path, name: str, value, services: Mapping) -> None:
    if value is None:
        return
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ComposeError(f"{path}: service {name!r}: key 'depends_on' must be a plain list of services "
                           "(conditions are not supported by the local launcher)")
    unknown = [v for v in value if v not in services]
    if unknown:
        raise ComposeError(f"{path}: service {name!r}: key 'depends_on' names unknown service(s) {unknown}")


# ----------------------------------------------------------------- the router


def is_router(service: Mapping) -> bool:
    """A service is the router if it runs the official Zenoh image."""
    image = str(service.get("image", "")).split("@")[0].rsplit(":", 1)[0]
    return image == ROUTER_IMAGE or image.endswith("/" + ROUTER_IMAGE)


def find_router(services: Mapping[str, Mapping]) -> str:
    names = [name for name, svc in services.items() if is_router(svc)]
    if len(names) != 1:
        hint = "; choose one host with --profile" if len(names) > 1 and profiles_of(services) else ""
        raise ComposeError(f"expected exactly one service with image {ROUTER_IMAGE}, found {names or 'none'}{hint}")
    return names[0]


def profiles_of(services: Mapping[str, Mapping]) -> list[str]:
    """Every profile named in the file, in order of first use."""
    return list(dict.fromkeys(p for svc in services.values() for p in svc.get("profiles") or []))


def in_profile(services: Mapping[str, Mapping], profile: str | None) -> dict[str, Mapping]:
    """The services compose runs with ``--profile profile``: those without
    profiles and those that list it (all of them when ``profile`` is None)."""
    if profile is None:
        return dict(services)
    known = profiles_of(services)
    if profile not in known:
        raise ComposeError(f"--profile: unknown profile {profile!r}; the file has {known or 'none'}")
    return {n: s for n, s in services.items() if not s.get("profiles") or profile in s["profiles"]}


def router_ports(service: Mapping) -> tuple[int, int]:
    """(published, target) of the router's first port mapping; 7447 by default.

    Accepts the short syntax ``"7447"``, ``"7447:7447"``, ``"7447:7447/tcp"``,
    ``"127.0.0.1:7447:7447"`` and the long one (``target``/``published``).
    """
    ports = service.get("ports") or []
    if not ports:
        return DEFAULT_ROUTER_PORT, DEFAULT_ROUTER_PORT
    first = ports[0]
    if isinstance(first, Mapping):
        target = int(first["target"])
        return int(first.get("published", target)), target
    parts = str(first).split("/")[0].split(":")
    try:
        target = int(parts[-1])
        published = int(parts[-2]) if len(parts) > 1 else target
    except ValueError:
        raise ComposeError(f"router port {first!r}: expected e.g. \"7447:7447\"") from None
    return published, target


def router_config_file(service: Mapping, base_dir: Path) -> Path | None:
    """The host path of the JSON5 config compose mounts into the router.

    The file is the volume mounted where the router's ``-c``/``--config``
    points; failing that, the first mounted ``*.json5``.
    """
    argv = _split(service.get("command") or [])
    wanted = next((argv[i + 1] for i, a in enumerate(argv[:-1]) if a in ("-c", "--config")), None)
    mounts = [_volume(v) for v in service.get("volumes") or []]
    source = next((src for src, dst in mounts if wanted and dst == wanted), None)
    if source is None:
        source = next((src for src, _ in mounts if src.endswith(".json5")), None)
    if source is None:
        return None
    path = (base_dir / source).resolve()
    if not path.is_file():
        raise ComposeError(f"router config {source!r} ({path}) does not exist")
    return path


def _volume(v) -> tuple[str, str]:
    if isinstance(v, Mapping):
        return str(v.get("source", "")), str(v.get("target", ""))
    parts = str(v).split(":")
    return parts[0], (parts[1] if len(parts) > 1 else "")


def rewrite_router_endpoint(value: str, router: str, target_port: int, port: int) -> str:
    """``tcp/router:7447`` -> ``tcp/127.0.0.1:PORT``; nothing else changes."""
    pattern = rf"(?<=/){re.escape(router)}:{target_port}(?![0-9])"
    return re.sub(pattern, f"{LOCALHOST}:{port}", value)


# ----------------------------------------------------------------- a service


def compose_env(service: Mapping) -> dict[str, str]:
    """The ``environment:`` of a service as str -> str (map or list form).

    A name with no value means "take it from the host" in compose; here the
    inherited environment already does that, so it is left out.
    """
    return {str(k): _env_value(v) for k, v in _env_map(service.get("environment")).items() if v is not None}


def _env_map(raw) -> dict:
    """An ``environment:`` in map form (a list ``KEY=VAL``/``KEY`` becomes ``{KEY: VAL/None}``)."""
    if isinstance(raw, list):
        pairs = (item.partition("=") for item in map(str, raw))
        return {k: (v if sep else None) for k, sep, v in pairs}
    return dict(raw or {})


def _env_value(v) -> str:
    if isinstance(v, bool):  # compose would reject these; YAML made them from yes/no/true
        return "true" if v else "false"
    return str(v)


def _split(command) -> list[str]:
    return shlex.split(command) if isinstance(command, str) else [str(a) for a in command]


def command_argv(command) -> list[str]:
    """A compose ``command`` as argv, with ``python`` as this interpreter."""
    if not command:
        raise ComposeError("service has no command")
    argv = _split(command)
    if argv[0] in PYTHONS:
        argv[0] = sys.executable  # the venv that runs the launcher has the deps
    return argv


def _restart(svc: Mapping) -> RestartPolicy:
    try:
        return RestartPolicy.parse(svc.get("restart"))
    except ValueError as e:
        raise ComposeError(str(e)) from None


# ----------------------------------------------------------------- specs


def build_specs(compose: Mapping, base_dir: Path, *, port: int | None = None,
                env: Mapping[str, str] | None = None, only: Iterable[str] | None = None,
                namespace: str | None = None,
                service_env: Mapping[str, Mapping[str, str]] | None = None,
                profile: str | None = None) -> tuple[list[ServiceSpec], int]:
    """Turn a compose document into local process specs, the router first.

    ``env`` overrides every service's environment, ``service_env[name]`` one
    service's (applied last); ``profile`` picks the services of one profile
    (:func:`in_profile`). Returns (specs, router port).
    """
    services = in_profile(compose["services"], profile)
    router = find_router(services)
    published, target = router_ports(services[router])
    port = published if port is None else int(port)
    chosen = _select(services, router, only)
    overrides = {str(k): str(v) for k, v in (env or {}).items()}
    if namespace is not None:
        overrides["AAV_NAMESPACE"] = validate_namespace(namespace)

    specs = [_router_spec(router, services[router], base_dir, port, target)]
    for name in chosen:
        svc = services[name]
        own = {str(k): str(v) for k, v in ((service_env or {}).get(name) or {}).items()}
        merged = {**compose_env(svc), **overrides, **own}
        merged = {k: rewrite_router_endpoint(v, router, target, port) for k, v in merged.items()}
        specs.append(ServiceSpec(name, command_argv(svc.get("command")), merged, _restart(svc)))
    return specs, port


def _select(services: Mapping, router: str, only: Iterable[str] | None) -> list[str]:
    """The non-router services to run, in compose order."""
    others = [n for n in services if n != router]
    if only is None:
        return others
    items = only.split(",") if isinstance(only, str) else only
    wanted = {n.strip() for n in items if n.strip()}
    unknown = wanted - set(services)
    if unknown:
        raise ComposeError(f"--only: unknown service(s) {sorted(unknown)}; compose has {list(services)}")
    return [n for n in others if n in wanted]


def _router_spec(name: str, svc: Mapping, base_dir: Path, port: int, target_port: int) -> ServiceSpec:
    """The router on 127.0.0.1:``port`` for the services, plus every endpoint of its
    config on another port than ``target_port`` (router A's TLS port for router B)."""
    config = router_config_file(svc, base_dir)
    listen = [f"tcp/{LOCALHOST}:{port}"] + [e for e in config_listen(config) if _port_of(e) != target_port]
    argv = [sys.executable, "-m", "common.router", "--listen", ",".join(listen)]
    if config is not None:
        argv += ["--config", str(config)]
    return ServiceSpec(name, argv, compose_env(svc), _restart(svc), router=True)


def config_listen(config: Path | None) -> list[str]:
    """The listen endpoints a router's JSON5 config names (none without a config)."""
    if config is None:
        return []
    import json

    import zenoh  # here: reading a compose file needs no Zenoh otherwise

    try:
        value = json.loads(zenoh.Config.from_file(str(config)).get_json("listen/endpoints"))
    except zenoh.ZError as e:
        raise ComposeError(f"router config {config}: {str(e).splitlines()[0]}") from None
    if isinstance(value, dict):  # per-mode endpoints: {router: [...], peer: [...]}
        value = value.get("router", [])
    return [str(e) for e in value or []]


def _port_of(endpoint: str) -> int | None:
    address = re.split(r"[?#]", endpoint.partition("/")[2], maxsplit=1)[0]
    try:
        return int(address.rpartition(":")[2])
    except ValueError:
        return None
