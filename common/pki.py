"""A private CA and the certificates of the router mesh, made with the ``openssl`` binary.

    python -m common.pki --out zenoh/mesh/tls [--host-a host-a.example] [--days 365]

Writes ``ca.pem``/``ca.key`` (the mesh's CA; keep ``ca.key`` off both hosts
once the certificates are made), ``router-a.pem``/``.key`` (router A's: it
listens on TLS, so it names the host router B connects to, ``--host-a``,
a DNS name or an IP address) and ``router-b.pem``/``.key`` (router B's client
certificate for mutual TLS). The routers' access control recognises each
other by these common names (:mod:`common.mesh`). Keys are P-256 EC, the
certificates X.509 v3 signed by the CA. docs/security.md says where each
file goes.
"""
from __future__ import annotations

import argparse
import ipaddress
import logging
import shutil
import subprocess
from pathlib import Path

from common.argtypes import positive_int

log = logging.getLogger("pki")

CURVE = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
OPENSSL_TIMEOUT_S = 60.0
DEFAULT_DAYS = 365  # certificate lifetime, days


class PkiError(RuntimeError):
    """openssl is missing or failed; the message names the step."""


def _openssl(args: list[str], cwd: Path) -> None:
    if shutil.which("openssl") is None:
        raise PkiError("the openssl binary is not on PATH (Debian: apt install openssl)")
    out = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=OPENSSL_TIMEOUT_S)
    if out.returncode != 0:
        last = (out.stderr.strip().splitlines() or ["no output"])[-1]
        raise PkiError(f"openssl {args[0]} {args[-1]}: {last}")


def make_ca(out: Path, name: str = "ca", days: int = DEFAULT_DAYS) -> None:
    """A self-signed CA: ``out/name.pem`` and ``out/name.key``, common name ``name``."""
    _openssl(["req", "-x509", *CURVE, "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", str(days),
              "-subj", f"/CN={name}"], out)


def san(names: list[str]) -> str:
    """A subjectAltName value: ``IP:`` for addresses, ``DNS:`` for names."""
    def one(n: str) -> str:
        try:
            ipaddress.ip_address(n)
            return f"IP:{n}"
        except ValueError:
            return f"DNS:{n}"
    return ",".join(one(n) for n in names)


def make_signed(out: Path, name: str, *, ca: str = "ca", server_names: list[str] | None = None,
                client: bool = False, days: int = DEFAULT_DAYS) -> None:
    """``out/name.pem`` and ``.key``, common name ``name``, signed by ``out/ca``.

    ``server_names``: the names a TLS client may reach it by (serverAuth);
    ``client``: usable as a client certificate (clientAuth).
    """
    usages = (["serverAuth"] if server_names else []) + (["clientAuth"] if client else [])
    if not usages:
        raise ValueError(f"certificate {name!r}: neither server names nor client use")
    ext = ["basicConstraints=CA:FALSE", "keyUsage=digitalSignature", f"extendedKeyUsage={','.join(usages)}"]
    if server_names:
        ext.insert(0, f"subjectAltName={san(server_names)}")
    _openssl(["req", *CURVE, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}"], out)
    (out / f"{name}.ext").write_text("\n".join(ext) + "\n")
    _openssl(["x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
              "-out", f"{name}.pem", "-days", str(days), "-extfile", f"{name}.ext"], out)
    for scratch in (f"{name}.csr", f"{name}.ext"):
        (out / scratch).unlink()


def make_mesh_pki(out: Path, host_a: list[str], days: int = DEFAULT_DAYS) -> Path:
    """The CA and both routers' certificates in ``out`` (see the module docstring)."""
    from common.mesh import ROUTER_A_CN, ROUTER_B_CN  # the names the access rules trust

    out.mkdir(parents=True, exist_ok=True)
    make_ca(out, days=days)
    make_signed(out, ROUTER_A_CN, server_names=host_a, client=True, days=days)
    make_signed(out, ROUTER_B_CN, client=True, days=days)
    return out


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m common.pki", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="directory for the PEM files (created)")
    p.add_argument("--host-a", default="host-a.example",
                   help="name(s) or address(es) router B reaches router A by, comma-separated (default %(default)s)")
    p.add_argument("--days", type=positive_int("--days"), default=DEFAULT_DAYS,
                   help="certificate lifetime, days (default %(default)s)")
    return p.parse_args(argv)


if __name__ == "__main__":
    logging.basicConfig(level="INFO", format="%(message)s")
    a = parse_args()
    try:
        out = make_mesh_pki(a.out, [n.strip() for n in a.host_a.split(",") if n.strip()], a.days)
    except PkiError as e:
        raise SystemExit(f"pki: {e}")
    log.info("wrote %s", ", ".join(sorted(p.name for p in out.iterdir())))
