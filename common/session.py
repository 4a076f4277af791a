"""Zenoh session set-up shared by every service: options, config, connect.

Options (each also read from the environment, the option wins):

| option          | environment      | default              | meaning |
|-----------------|------------------|----------------------|---------|
| ``--connect``   | ``ZENOH_CONNECT``| ``tcp/127.0.0.1:7447`` | router endpoint(s), comma-separated |
| ``--listen``    | ``ZENOH_LISTEN`` | none                 | endpoint(s) to listen on, comma-separated |
| ``--mode``      | ``ZENOH_MODE``   | ``client``           | ``client`` (through the router; what access control needs) or ``peer`` |
| ``--namespace`` | ``AAV_NAMESPACE``| ``aav/0``            | key prefix of this vehicle |
| ``--log-level`` | ``LOG_LEVEL``    | ``INFO``             | Python logging level |
| ``--user``      | ``ZENOH_USER``   | none                 | login at the router; its access control grants keys by user |
| ``--password``  | ``ZENOH_PASSWORD``| none                | that user's password (prefer the environment: ``ps`` shows options) |
| ``--tls-root-ca`` | ``ZENOH_TLS_ROOT_CA`` | none          | CA (PEM) that signed the router's certificate, for ``tls/`` |
| ``--tls-cert``  | ``ZENOH_TLS_CERT``| none                | this process's certificate (PEM), for mutual TLS |
| ``--tls-key``   | ``ZENOH_TLS_KEY``| none                 | the private key (PEM) of ``--tls-cert`` |

Multicast scouting is off: every link is explicit. Opening a session retries
until the router answers, so start-up order never matters; a router that is
up but refuses the session (a wrong login, an untrusted certificate) is named
as such in the retry warning. See docs/security.md for the logins, the access
rules and TLS.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import socket
import threading
import time

import zenoh

from common.argtypes import endpoints, existing_file, namespace, one_of
from common.keys import DEFAULT_NAMESPACE, Keys

log = logging.getLogger("session")

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
MODES = ("client", "peer")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")

# The trials harness and the tests that only observe (subscribe everywhere,
# query the sim's reset, liveliness) log in as this user. Demo credentials,
# the same as in zenoh/users.txt: a deployment replaces both (docs/security.md)
# and gives the harness its own through ZENOH_USER / ZENOH_PASSWORD.
HARNESS_USER = "harness"
DEMO_HARNESS_PASSWORD = "demo-harness-change-me"
PROBE_TIMEOUT_S = 0.5  # TCP probe of a router that did not open a session, s


def add_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the Zenoh and logging options every service shares."""
    g = parser.add_argument_group("zenoh")
    env = os.environ.get
    # String defaults from the environment go through `type`, so a bad ZENOH_* value
    # is refused like a bad option (argparse checks `choices` only on the command line).
    g.add_argument("--connect", type=lambda s: endpoints(s, "--connect (env ZENOH_CONNECT)"),
                   default=env("ZENOH_CONNECT", DEFAULT_CONNECT),
                   help="router endpoint(s), comma-separated (env ZENOH_CONNECT; default %(default)s)")
    g.add_argument("--listen", type=lambda s: endpoints(s, "--listen (env ZENOH_LISTEN)"),
                   default=env("ZENOH_LISTEN", ""), help="endpoint(s) to listen on (env ZENOH_LISTEN; default none)")
    g.add_argument("--mode", type=one_of(MODES, "--mode (env ZENOH_MODE)"), default=env("ZENOH_MODE", "client"),
                   metavar="{" + ",".join(MODES) + "}", help="zenoh mode (env ZENOH_MODE; default %(default)s)")
    g.add_argument("--namespace", type=namespace("--namespace (env AAV_NAMESPACE)"), default=env("AAV_NAMESPACE", DEFAULT_NAMESPACE),
                   help="key prefix of this vehicle (env AAV_NAMESPACE; default %(default)s)")
    parser.add_argument("--log-level", type=one_of(LOG_LEVELS, "--log-level (env LOG_LEVEL)"),
                        default=env("LOG_LEVEL", "INFO"), metavar="{" + ",".join(LOG_LEVELS) + "}",
                        help="logging level (env LOG_LEVEL)")
    _add_security_args(parser)
    return parser


def _add_security_args(parser: argparse.ArgumentParser) -> None:
    """The login and TLS options (see the module table and docs/security.md)."""
    g = parser.add_argument_group("zenoh login and TLS")
    env = os.environ.get
    g.add_argument("--user", default=env("ZENOH_USER") or None,
                   help="login at the router, whose access control grants keys by user (env ZENOH_USER; default none)")
    g.add_argument("--password", default=env("ZENOH_PASSWORD") or None,
                   help="password of --user (env ZENOH_PASSWORD, preferred: a command line is visible to local users)")
    # A string default goes through `type` too, so a bad path from the environment is caught here.
    g.add_argument("--tls-root-ca", type=existing_file("--tls-root-ca (env ZENOH_TLS_ROOT_CA)"),
                   default=env("ZENOH_TLS_ROOT_CA") or None,
                   help="CA certificate (PEM) that signed the router's, for tls/ endpoints (env ZENOH_TLS_ROOT_CA)")
    g.add_argument("--tls-cert", type=existing_file("--tls-cert (env ZENOH_TLS_CERT)"),
                   default=env("ZENOH_TLS_CERT") or None,
                   help="this process's certificate (PEM) for mutual TLS (env ZENOH_TLS_CERT)")
    g.add_argument("--tls-key", type=existing_file("--tls-key (env ZENOH_TLS_KEY)"),
                   default=env("ZENOH_TLS_KEY") or None,
                   help="private key (PEM) of --tls-cert (env ZENOH_TLS_KEY)")


def parse_checked(parser: argparse.ArgumentParser, build_config, argv=None) -> argparse.Namespace:
    """Parse ``argv`` and build the service's config from it once, so a
    cross-field error (a ``ValueError`` of the config) exits like argparse's."""
    args = parser.parse_args(argv)
    try:
        build_config(args)
    except ValueError as e:
        parser.error(str(e))
    return args


def setup_logging(level: str, name: str) -> None:
    logging.basicConfig(level=level, format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s")


def make_config(mode: str = "client", connect: list[str] | None = None, listen: list[str] | None = None, *,
                user: str | None = None, password: str | None = None, tls_root_ca: str | None = None,
                tls_cert: str | None = None, tls_key: str | None = None) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and multicast scouting off.

    Args:
        user, password: login at a router with user/password authentication
            (both or neither); None = no login (a router without it).
        tls_root_ca: CA certificate file (PEM) that signed the router's
            certificate, for ``tls/`` endpoints; None = the system's roots.
        tls_cert, tls_key: this process's certificate and key files (PEM),
            both or neither, for a router that requires mutual TLS.

    Raises ValueError naming the option for half a login, half a key pair
    or a missing file.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if mode == "peer":
        # Peers would otherwise learn of each other and bypass the router.
        conf.insert_json5("scouting/gossip/enabled", "false")
    _insert_login(conf, user, password)
    _insert_tls(conf, tls_root_ca, tls_cert, tls_key)
    return conf


def _insert_login(conf: zenoh.Config, user: str | None, password: str | None) -> None:
    if bool(user) != bool(password):
        raise ValueError("zenoh login: --user (ZENOH_USER) and --password (ZENOH_PASSWORD) go together; got only "
                         + ("the user" if user else "the password"))
    if user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))


def _insert_tls(conf: zenoh.Config, root_ca: str | None, cert: str | None, key: str | None) -> None:
    if bool(cert) != bool(key):
        raise ValueError("zenoh TLS: --tls-cert (ZENOH_TLS_CERT) and --tls-key (ZENOH_TLS_KEY) go together")
    for option, path in (("--tls-root-ca", root_ca), ("--tls-cert", cert), ("--tls-key", key)):
        if path and not os.path.isfile(path):
            raise ValueError(f"zenoh TLS: {option}: no such file {path!r}")
    if root_ca:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(os.path.abspath(root_ca)))
    if cert:
        # The connecting side presents its certificate only with mTLS enabled.
        conf.insert_json5("transport/link/tls/enable_mtls", "true")
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(os.path.abspath(cert)))
        conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(os.path.abspath(key)))


def harness_login() -> dict[str, str]:
    """``user``/``password`` for :func:`make_config` of a harness session that
    only observes and resets: ZENOH_USER / ZENOH_PASSWORD when both are set,
    else the demo ``harness`` login of zenoh/users.txt."""
    user, password = os.environ.get("ZENOH_USER"), os.environ.get("ZENOH_PASSWORD")
    if user and password:
        return {"user": user, "password": password}
    return {"user": HARNESS_USER, "password": DEMO_HARNESS_PASSWORD}


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The session config of a service's options; exits with one line on a bad login/TLS combination."""
    try:
        return make_config(args.mode, args.connect, args.listen, user=args.user, password=args.password,
                           tls_root_ca=args.tls_root_ca, tls_cert=args.tls_cert, tls_key=args.tls_key)
    except ValueError as e:
        raise SystemExit(str(e)) from None


def open_session(conf: zenoh.Config, stop: threading.Event | None = None,
                 retry_s: float = 0.5, max_wait_s: float | None = None) -> zenoh.Session:
    """Open a session, retrying until the router answers (or ``stop`` is set).

    A service started before its router waits for it instead of failing.
    """
    t0 = time.monotonic()
    warned = False
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as e:
            if not warned:
                log.warning("%s; retrying every %.1f s", open_failure(conf, e), retry_s)
                warned = True
            if (stop is not None and stop.is_set()) or (max_wait_s is not None and time.monotonic() - t0 > max_wait_s):
                raise
            time.sleep(retry_s)


def open_failure(conf: zenoh.Config, error: zenoh.ZError) -> str:
    """One line on why ``zenoh.open(conf)`` failed: no router answers, or one
    answers on TCP but refused the session (Zenoh reports both alike)."""
    first = str(error).splitlines()[0]
    up = [e for e in _config_json(conf, "connect/endpoints", []) if isinstance(e, str) and _accepts_tcp(e)]
    if not up:
        return f"router not reachable ({first})"
    user = _config_json(conf, "transport/auth/usrpwd/user", None)
    login = f"user {user!r}" if user else "no login"
    why = f"router at {up[0]} is up but refused the session: check the login ({login}; ZENOH_USER/ZENOH_PASSWORD)"
    if up[0].startswith("tls/"):
        ca = _config_json(conf, "transport/link/tls/root_ca_certificate", None)
        why += f" and that the router's certificate is signed by the root CA ({ca or 'none given'}; ZENOH_TLS_ROOT_CA)"
    return why


def _config_json(conf: zenoh.Config, key: str, default):
    try:
        value = json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError):
        return default
    return default if value is None else value


def _accepts_tcp(endpoint: str) -> bool:
    """Whether the host:port of a tcp/ or tls/ endpoint accepts a TCP connection."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "tls"):
        return False
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=PROBE_TIMEOUT_S):
            return True
    except (OSError, ValueError):
        return False


def keys_from_args(args: argparse.Namespace) -> Keys:
    return Keys(args.namespace)
