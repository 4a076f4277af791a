"""A local Zenoh router, for tests and for machines without Docker.

    python -m common.router [--listen tcp/127.0.0.1:7447] [--config FILE]

Runs a Zenoh session in router mode until Ctrl-C or SIGTERM. Multicast
scouting is off; services connect to the listen endpoint explicitly.

The files a config names (the login dictionary, TLS certificates and keys)
are found the same way with Docker and without: compose mounts them under
``/etc/zenoh/`` in the router container, and here such a path, or a relative
one, means the file of that name next to the config file. A missing file
stops the router with one line naming the config entry.
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path, PurePosixPath

import zenoh

from common.argtypes import endpoints
from common.session import open_session, setup_logging
from common.signals import stop_on_signals

log = logging.getLogger("router")

# Where compose mounts the files of zenoh/ inside the router container.
CONTAINER_CONFIG_DIR = PurePosixPath("/etc/zenoh")
# Config entries that name a file, resolved by local_path().
FILE_KEYS = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key",
)


def local_path(value: str, config_dir: Path) -> Path:
    """Where a file named in a config lies on this machine.

    ``/etc/zenoh/a/b`` (its place in the container) and a relative ``a/b``
    both mean ``config_dir/a/b``; any other absolute path is kept.
    """
    path = PurePosixPath(value)
    if path.is_relative_to(CONTAINER_CONFIG_DIR):
        return config_dir / path.relative_to(CONTAINER_CONFIG_DIR)
    return Path(value) if path.is_absolute() else config_dir / value


def _resolve_files(conf: zenoh.Config, config_file: str) -> None:
    """Point every file entry of ``conf`` at its local path; raise FileNotFoundError naming a missing one."""
    config_dir = Path(config_file).resolve().parent
    for key in FILE_KEYS:
        value = json.loads(conf.get_json(key))
        if not value:
            continue
        path = local_path(value, config_dir)
        if not path.is_file():
            raise FileNotFoundError(f"{config_file}: {key} {value!r}: no such file {str(path)!r}")
        conf.insert_json5(key, json.dumps(str(path)))


def router_config(listen: list[str], config_file: str | None = None) -> zenoh.Config:
    """Router mode on ``listen``, multicast off, on top of ``config_file`` (its file paths made local)."""
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if config_file:
        _resolve_files(conf, config_file)
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def main(listen: list[str], config_file: str | None = None) -> None:
    stop = stop_on_signals()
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
    except FileNotFoundError as e:
        raise SystemExit(f"router: {e}")
    except zenoh.ZError as e:
        raise SystemExit(f"router: cannot listen on {', '.join(a.listen)}: {str(e).splitlines()[0]}")
