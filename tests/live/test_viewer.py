"""The live viewer as a process: its page in headless Chromium, fuzz, a router restart.

- a recording played back (``--recording``) reaches a connected page, every frame;
- live on a router: random bytes and mutated messages on every key it reads
  are dropped and counted exactly, and a page connected all along still gets
  the valid frames sent after them;
- the router restarted under it: it reconnects and the page gets what
  follows.

The live landing with the viewer in real headless Chromium (Debian's
``chromium``, installed by :func:`chromium_path` if missing; skipped, saying
why, only where it cannot be) is in test_recorder_landing.
:class:`Browser` drives Chromium over the DevTools protocol (a WebSocket):
navigate, evaluate, screenshot, and collect console errors and exceptions.
"""
from __future__ import annotations

import base64
import itertools
import json
import re
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from common.keys import Keys
from common.launch import free_port
from common.session import make_config, open_session
from tests.conftest import spawn, stop_process
from tests.live.test_recorder import (dropped_by_key, flood, fuzz_loads, publish, router_process, wait_idle,
                                      write_recording)

READY_S = 20.0
BROWSER_READY_S = 30.0
INSTALL_S = 600.0  # apt-get install chromium on a fresh machine


def chromium_path() -> str:
    """Chromium's binary, installed from Debian's packages if missing (skip, saying why, if that fails)."""
    path = shutil.which("chromium")
    if path:
        return path
    if shutil.which("apt-get") is None:
        pytest.skip("no chromium and no apt-get to install it")
    try:
        for cmd in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", "chromium"]):
            subprocess.run(cmd, check=True, capture_output=True, timeout=INSTALL_S,
                           env={"DEBIAN_FRONTEND": "noninteractive", "PATH": "/usr/sbin:/usr/bin:/sbin:/bin"})
    except (subprocess.SubprocessError, OSError) as e:
        pytest.skip(f"chromium is not installed and apt-get could not install it: {e}")
    path = shutil.which("chromium")
    if not path:
        pytest.skip("apt-get installed chromium but there is no chromium binary on PATH")
    return path


class Browser:
    """Headless Chromium, driven over the DevTools protocol."""

    def __init__(self, tmp: Path, width: int = 1280, height: int = 780):
        port = free_port()
        self.log = tmp / "chromium.log"
        self.proc = subprocess.Popen(
            [chromium_path(), "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
             "--disable-extensions", f"--remote-debugging-port={port}", f"--user-data-dir={tmp / 'profile'}",
             f"--window-size={width},{height}", "about:blank"],
            stdout=open(self.log, "wb"), stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + BROWSER_READY_S
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=1) as r:
                    pages = [p for p in json.load(r) if p.get("type") == "page"]
                if pages:
                    break
            except OSError:
                pass
            assert self.proc.poll() is None and time.monotonic() < deadline, self.log.read_text()[-2000:]
            time.sleep(0.2)
        self._cdp = connect(pages[0]["webSocketDebuggerUrl"], max_size=64 << 20, open_timeout=10)
        self.ws = self._cdp.__enter__()
        self._ids = itertools.count(1)
        self.errors: list[str] = []
        for method in ("Runtime.enable", "Log.enable", "Page.enable"):
            self.call(method)
        # The page's own size, whatever the window's decorations take.
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    def call(self, method: str, **params) -> dict:
        i = next(self._ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=30))
            if msg.get("id") == i:
                assert "error" not in msg, f"{method}: {msg['error']}"
                return msg.get("result", {})
            self._event(msg)

    def _event(self, msg: dict) -> None:
        method, p = msg.get("method"), msg.get("params", {})
        if method == "Runtime.exceptionThrown":
            self.errors.append(f"exception: {p['exceptionDetails'].get('text')} "
                               f"{p['exceptionDetails'].get('exception', {}).get('description', '')}")
        elif method == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            self.errors.append("console.error: " + " ".join(str(a.get("value", a.get("description")))
                                                            for a in p.get("args", [])))
        elif method == "Log.entryAdded" and p["entry"].get("level") == "error":
            self.errors.append(f"log: {p['entry'].get('text')} {p['entry'].get('url', '')}")

    def open(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")

    def wait_for(self, expression: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.evaluate(expression):
            assert time.monotonic() < deadline, f"{expression} still false; stats {self.evaluate('viewerStats')}"
            time.sleep(0.2)

    def screenshot(self, path: Path) -> np.ndarray:
        import cv2

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        path.write_bytes(png)
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)

    def element_box(self, element_id: str) -> tuple[int, int, int, int]:
        r = self.evaluate(f"JSON.stringify(document.getElementById('{element_id}').getBoundingClientRect())")
        r = json.loads(r)
        return int(r["x"]), int(r["y"]), int(r["width"]), int(r["height"])

    def close(self) -> None:
        try:
            self._cdp.__exit__(None, None, None)
        finally:
            stop_process(self.proc)


def camera_shows_a_picture(shot: np.ndarray, box: tuple[int, int, int, int]) -> dict:
    """Numbers that tell a rendered scene from a blank panel: spread and distinct colours of its pixels."""
    x, y, w, h = box
    crop = shot[y:y + h, x:x + w]
    colours = len(np.unique(crop.reshape(-1, 3) // 8, axis=0))
    return {"std": float(crop.std()), "colours": colours, "size": crop.shape[:2]}


def start_viewer(argv: list[str], log: Path, env: dict | None = None):
    """``python -m services.viewer --port 0 ...``; returns (process, page URL)."""
    proc = spawn(["-m", "services.viewer", "--port", "0", *argv], log, env=env)
    deadline = time.monotonic() + READY_S
    while not (m := re.search(r"viewer at (http://\S+/)", log.read_text(errors="replace"))):
        assert proc.poll() is None, f"viewer exited with {proc.returncode}:\n{log.read_text()[-3000:]}"
        assert time.monotonic() < deadline, f"viewer not serving after {READY_S} s:\n{log.read_text()[-3000:]}"
        time.sleep(0.05)
    return proc, m.group(1)


def stop_viewer(proc, log: Path) -> str:
    stop_process(proc, grace_s=10.0)
    text = log.read_text(errors="replace")
    assert proc.returncode == 0 and "Traceback" not in text, text[-3000:]
    return [ln for ln in text.splitlines() if "viewer stopped" in ln][-1]


@pytest.fixture
def browser(tmp_path):
    b = Browser(tmp_path)
    yield b
    b.close()


def test_a_recording_plays_back_to_a_page(tmp_path):
    mcap = write_recording(tmp_path / "loop.mcap", Keys("viewer/recorded"), 30)
    proc, url = start_viewer(["--recording", str(mcap), "--scene-seed", "3", "--speed", "3", "--max-fps", "1000"],
                             tmp_path / "viewer.log")
    try:
        with feed_client(url) as ws:
            got = frames_received(ws, set(range(30)))
    finally:
        line = stop_viewer(proc, tmp_path / "viewer.log")
    assert got == set(range(30)) and "dropped_bad=0" in line, (sorted(got), line)


def feed_client(url: str):
    return connect(url.replace("http://", "ws://") + "ws", max_size=16 << 20, open_timeout=10)


def frames_received(ws, seqs: set[int], timeout_s: float = 20.0) -> set[int]:
    got, deadline = set(), time.monotonic() + timeout_s
    while not seqs <= got and time.monotonic() < deadline:
        try:
            m = json.loads(ws.recv(timeout=max(0.01, deadline - time.monotonic())))
        except TimeoutError:
            break
        if m["type"] == "frame":
            got.add(m["seq"])
    return got


def wait_viewer_alive(session, keys: Keys, proc, log: Path) -> None:
    deadline = time.monotonic() + READY_S
    while not any(r.ok is not None for r in session.liveliness().get(keys.alive("viewer"), timeout=1.0)):
        assert proc.poll() is None, log.read_text()[-3000:]
        assert time.monotonic() < deadline, f"viewer not on the router:\n{log.read_text()[-3000:]}"


def test_fuzz_on_every_key_is_dropped_and_counted_and_the_page_still_gets_frames(router, client, tmp_path):
    keys, log = Keys("viewer/fuzz"), tmp_path / "viewer.log"
    loads = fuzz_loads(keys, 41)
    proc, url = start_viewer(["--connect", router, "--namespace", keys.ns, "--max-fps", "1000"], log)
    try:
        wait_viewer_alive(client, keys, proc, log)
        with feed_client(url) as ws:
            expected = flood(client, loads)
            time.sleep(0.5)
            publish(client, keys, range(3))
            got = frames_received(ws, {0, 1, 2})
            wait_idle(proc.pid)  # every payload of the flood worked through before the count is read
    finally:
        line = stop_viewer(proc, log)
    assert {0, 1, 2} <= got, (got, line)
    assert dropped_by_key(line) == {k: n for k, n in expected.items() if n}, line


def test_router_restart_the_viewer_reconnects_and_shows_what_follows(tmp_path):
    port, keys = free_port(), Keys("viewer/restart")
    endpoint = f"tcp/127.0.0.1:{port}"
    router = router_process(port, tmp_path / "router1.log")
    proc = None
    try:
        proc, url = start_viewer(["--connect", endpoint, "--namespace", keys.ns, "--max-fps", "1000"],
                                 tmp_path / "viewer.log")
        with feed_client(url) as ws:
            stop_process(router)
            time.sleep(1.0)
            router = router_process(port, tmp_path / "router2.log")
            with open_session(make_config("client", [endpoint]), max_wait_s=10) as s:
                wait_viewer_alive(s, keys, proc, tmp_path / "viewer.log")
                publish(s, keys, range(0, 2))
                got = frames_received(ws, {0, 1})
        stop_viewer(proc, tmp_path / "viewer.log")
        proc = None
    finally:
        if proc is not None:
            stop_process(proc)
        stop_process(router)
    assert {0, 1} <= got
