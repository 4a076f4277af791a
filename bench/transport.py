"""The link's floor: raw camera frames through a router, nothing else running.

    python -m bench.transport [--frames 300] [--hz 20] [--link tcp|unix] [--zenoh default|nobatch|lowlatency]

Three processes, as in the loop: a router, a publisher putting a raw
448x448 RGB frame's worth of bytes (602 kB, its send time in the first 8
bytes) and a Python subscriber stamping each arrival after copying the
payload out of Zenoh, as the experts do. Reports p50/p95/p99 of send ->
arrival, the first 20 frames left out (links warming up), and frames that
never arrived (the publisher blocks rather than drop). The last line is
``transport_p99_ms=<n>``. Zenoh variants: ``nobatch`` turns off the tx
queue's batching, ``lowlatency`` Zenoh's low-latency transport (no QoS).
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import time

import numpy as np
import zenoh

from common.launch import free_port
from common.router import router_config
from common.session import make_config
from common.argtypes import positive_float, positive_int

FRAME_BYTES = 448 * 448 * 3
WARM_UP = 20  # frames left out of the statistics
KEY = "bench/transport/frame"
VARIANTS = {
    "default": {},
    "nobatch": {"transport/link/tx/queue/batching/enabled": "false"},
    "lowlatency": {"transport/unicast/lowlatency": "true", "transport/unicast/qos/enabled": "false"},
}


def _config(mode: str, endpoint: str, variant: str) -> zenoh.Config:
    """The project's own router or client config (common.router / common.session), plus the variant."""
    c = router_config([endpoint]) if mode == "router" else make_config("client", [endpoint])
    for key, value in VARIANTS[variant].items():
        c.insert_json5(key, value)
    return c


def _router(endpoint: str, variant: str, ready, stop) -> None:
    with zenoh.open(_config("router", endpoint, variant)):
        ready.set()
        stop.wait()


def _subscriber(endpoint: str, variant: str, n: int, ready, out) -> None:
    arrivals = []

    def on_frame(sample):
        payload = sample.payload.to_bytes()
        now = time.time_ns()
        arrivals.append((now - int.from_bytes(payload[:8], "little")) / 1e6)

    with zenoh.open(_config("client", endpoint, variant)) as s:
        s.declare_subscriber(KEY, on_frame)
        ready.set()
        deadline = time.monotonic() + 120.0
        while len(arrivals) < n and time.monotonic() < deadline:
            time.sleep(0.05)
    out.put(arrivals)


def measure(frames: int, hz: float, link: str, variant: str) -> tuple[list[float], int]:
    """Send -> arrival times, ms, of the frames after the warm-up, and how many never arrived."""
    with tempfile.TemporaryDirectory(prefix="bench-transport-") as tmp:  # the Unix socket's folder
        return _measure(frames, hz, link, variant, tmp)


def _measure(frames: int, hz: float, link: str, variant: str, tmp: str) -> tuple[list[float], int]:
    endpoint = f"tcp/127.0.0.1:{free_port()}" if link == "tcp" else f"unixsock-stream/{os.path.join(tmp, 'z.sock')}"
    ctx = mp.get_context("spawn")
    ready, stop, sub_ready, out = ctx.Event(), ctx.Event(), ctx.Event(), ctx.Queue()
    total = frames + WARM_UP
    router = ctx.Process(target=_router, args=(endpoint, variant, ready, stop), daemon=True)
    router.start()
    if not ready.wait(30):
        raise SystemExit("bench.transport: the router did not start within 30 s")
    sub = ctx.Process(target=_subscriber, args=(endpoint, variant, total, sub_ready, out), daemon=True)
    sub.start()
    if not sub_ready.wait(30):
        raise SystemExit("bench.transport: the subscriber did not connect within 30 s")
    payload = bytearray(FRAME_BYTES)
    try:
        with zenoh.open(_config("client", endpoint, variant)) as s:
            pub = s.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(1.0)  # routes settle
            for _ in range(total):
                payload[:8] = time.time_ns().to_bytes(8, "little")
                pub.put(bytes(payload))
                time.sleep(1.0 / hz)
            arrivals = out.get(timeout=150)
    finally:
        stop.set()
        sub.join(10)
        router.join(10)
    return arrivals[WARM_UP:], total - len(arrivals)


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.transport", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=positive_int("--frames"), default=300, help="frames measured (after 20 warm-up)")
    p.add_argument("--hz", type=positive_float("--hz"), default=20.0, help="frames per second, Hz")
    p.add_argument("--link", choices=("tcp", "unix"), default="tcp", help="TCP on loopback or a Unix socket")
    p.add_argument("--zenoh", choices=tuple(VARIANTS), default="default", help="Zenoh transport settings")
    return p.parse_args(argv)


def main(a) -> int:
    arrivals, lost = measure(a.frames, a.hz, a.link, a.zenoh)
    ms = np.asarray(arrivals)
    p50, p95, p99 = np.percentile(ms, [50, 95, 99]) if len(ms) else (float("nan"),) * 3
    print(f"{a.link} {a.zenoh}: {len(ms)} frames of {FRAME_BYTES} B at {a.hz:g} Hz, {lost} lost: "
          f"p50 {p50:.2f} ms, p95 {p95:.2f} ms, p99 {p99:.2f} ms")
    print(f"transport_p99_ms={p99:.2f}")
    return 0 if lost == 0 else 1


if __name__ == "__main__":
    sys.exit(main(parse_args()))
