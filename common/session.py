"""Zenoh session set-up shared by every service: options, config, connect.

Options (each also read from the environment, the option wins):

| option          | environment      | default              | meaning |
|-----------------|------------------|----------------------|---------|
| ``--connect``   | ``ZENOH_CONNECT``| ``tcp/127.0.0.1:7447`` | router endpoint(s), comma-separated |
| ``--listen``    | ``ZENOH_LISTEN`` | none                 | endpoint(s) to listen on, comma-separated |
| ``--mode``      | ``ZENOH_MODE``   | ``client``           | ``client`` (through the router; what access control needs) or ``peer`` |
| ``--namespace`` | ``AAV_NAMESPACE``| ``aav/0``            | key prefix of this vehicle |
| ``--log-level`` | ``LOG_LEVEL``    | ``INFO``             | Python logging level |

Multicast scouting is off: every link is explicit. Opening a session retries
until the router answers, so start-up order never matters.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import threading
import time

import zenoh

from common.keys import DEFAULT_NAMESPACE, Keys, validate_namespace

log = logging.getLogger("session")

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
MODES = ("client", "peer")
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/\S+$")


def endpoints(text: str, option: str) -> list[str]:
    """Split a comma-separated endpoint list, rejecting malformed ones."""
    out = [e.strip() for e in text.split(",") if e.strip()]
    for e in out:
        if not _ENDPOINT.match(e):
            raise argparse.ArgumentTypeError(f"{option}: {e!r} is not an endpoint like tcp/127.0.0.1:7447")
    return out


def _namespace(text: str) -> str:
    try:
        return validate_namespace(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the Zenoh and logging options every service shares."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--connect", type=lambda s: endpoints(s, "--connect"),
                   default=endpoints(os.environ.get("ZENOH_CONNECT", DEFAULT_CONNECT), "ZENOH_CONNECT"),
                   help="router endpoint(s), comma-separated (env ZENOH_CONNECT; default %(default)s)")
    g.add_argument("--listen", type=lambda s: endpoints(s, "--listen"),
                   default=endpoints(os.environ.get("ZENOH_LISTEN", ""), "ZENOH_LISTEN"),
                   help="endpoint(s) to listen on (env ZENOH_LISTEN; default none)")
    g.add_argument("--mode", choices=MODES, default=os.environ.get("ZENOH_MODE", "client"),
                   help="zenoh mode (env ZENOH_MODE; default %(default)s)")
    g.add_argument("--namespace", type=_namespace, default=os.environ.get("AAV_NAMESPACE", DEFAULT_NAMESPACE),
                   help="key prefix of this vehicle (env AAV_NAMESPACE; default %(default)s)")
    parser.add_argument("--log-level", default=os.environ.get("LOG_LEVEL", "INFO"),
                        choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="logging level (env LOG_LEVEL)")
    return parser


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


def make_config(mode: str = "client", connect: list[str] | None = None, listen: list[str] | None = None) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and multicast scouting off."""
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
    return conf


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    return make_config(args.mode, args.connect, args.listen)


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
                log.warning("router not reachable yet (%s); retrying every %.1f s", str(e).splitlines()[0], retry_s)
                warned = True
            if (stop is not None and stop.is_set()) or (max_wait_s is not None and time.monotonic() - t0 > max_wait_s):
                raise
            time.sleep(retry_s)


def keys_from_args(args: argparse.Namespace) -> Keys:
    return Keys(args.namespace)
