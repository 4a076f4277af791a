"""Health check: is a service's liveliness token alive on the Zenoh network?

    python -m common.health SERVICE [--timeout S] [--connect ...] [--namespace NS]

Connects to the router (the shared session options and their environment
variables apply, so inside a compose container it finds ``tcp/router:7447``
and the container's namespace by itself), asks for the liveliness token
``{ns}/alive/SERVICE`` and exits 0 if it is there, 1 if it is not or the
router cannot be reached. It logs exactly one line saying which.

This is the ``healthcheck`` of every service in ``compose.yaml``; it runs in
the service's container, so it logs in with the service's own ZENOH_USER /
ZENOH_PASSWORD, and the router's access control lets every user query
liveliness.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time

import zenoh

from common.argtypes import key_chunk, number
from common.keys import Keys
from common.session import add_args, config_from_args, open_failure, open_session

log = logging.getLogger("health")

DEFAULT_TIMEOUT_S = 3.0  # whole check, s; well under compose's healthcheck timeout


def token_alive(session: zenoh.Session, key: str, timeout_s: float) -> bool:
    """True if some liveliness token matching ``key`` answers within ``timeout_s``."""
    replies = session.liveliness().get(key, timeout=timeout_s)
    return any(reply.ok is not None for reply in replies)


def check(conf: zenoh.Config, key: str, timeout_s: float = DEFAULT_TIMEOUT_S) -> tuple[bool, str]:
    """Check the token ``key`` through a session opened with ``conf``.

    Returns (alive, one-line message). Never raises for an unreachable
    router: that is an unhealthy answer, not an error.
    """
    t0 = time.monotonic()
    try:
        session = open_session(conf, retry_s=0.2, max_wait_s=timeout_s)
    except zenoh.ZError as e:
        return False, f"{key}: {open_failure(conf, e)}"
    with session:
        left = max(0.5, timeout_s - (time.monotonic() - t0))
        if token_alive(session, key, left):
            return True, f"{key}: alive"
        return False, f"{key}: no liveliness token"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m common.health", description=__doc__.splitlines()[0])
    p.add_argument("service", type=key_chunk("service"), help="service name, e.g. sim, far_expert, fusion")
    p.add_argument("--timeout", type=number("--timeout", above=0), default=DEFAULT_TIMEOUT_S,
                   help="seconds to wait for the router and the token (default %(default)s)")
    add_args(p)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level, format="health: %(message)s", stream=sys.stdout)
    # open_session's retry warning would be a second line; the result says it all.
    logging.getLogger("session").setLevel(logging.ERROR)
    ok, message = check(config_from_args(args), Keys(args.namespace).alive(args.service), args.timeout)
    (log.info if ok else log.error)(message)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
