"""A local Zenoh router, for tests and for machines without Docker.

    python -m common.router [--listen tcp/127.0.0.1:7447] [--config FILE]

Runs a Zenoh session in router mode until Ctrl-C or SIGTERM. Multicast
scouting is off; services connect to the listen endpoint explicitly.
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import threading

import zenoh

from common.session import endpoints, open_session, setup_logging

log = logging.getLogger("router")


def router_config(listen: list[str], config_file: str | None = None) -> zenoh.Config:
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def main(listen: list[str], config_file: str | None = None) -> None:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with open_session(router_config(listen, config_file), max_wait_s=0) as session:
        log.info("router %s listening on %s", session.zid(), ", ".join(listen))
        stop.wait()
    log.info("router stopped")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m common.router", description=__doc__.splitlines()[0])
    p.add_argument("--listen", type=lambda s: endpoints(s, "--listen"), default=["tcp/127.0.0.1:7447"],
                   help="endpoint(s) to listen on, comma-separated (default tcp/127.0.0.1:7447)")
    p.add_argument("--config", default=None, help="a Zenoh JSON5 config file (e.g. access control); --listen overrides its endpoints")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p.parse_args(argv)


if __name__ == "__main__":
    a = parse_args()
    setup_logging(a.log_level, "router")
    try:
        main(a.listen, a.config)
    except zenoh.ZError as e:
        raise SystemExit(f"router: cannot listen on {', '.join(a.listen)}: {str(e).splitlines()[0]}")
