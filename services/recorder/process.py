"""The recorder as a child process of a harness (experiments.runner, bench.latency).

:class:`RecorderProcess` starts ``python -m services.recorder`` on a running
stack's router, waits until it records (its subscription reached the
router), and stops it with SIGTERM so that the file is finished.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable

from common.launch import _die_with_parent
from common.session import DEFAULT_CONNECT

ROOT = Path(__file__).resolve().parents[2]
# The recorder's login at a router with access control: DEMO credentials, the
# same as zenoh/users.txt, which a deployment replaces (docs/security.md).
LOGIN = {"ZENOH_USER": "recorder", "ZENOH_PASSWORD": "demo-recorder-change-me"}
READY_S = 30.0  # start-up: imports, the session, one round trip, s
GRACE_S = 20.0  # SIGTERM -> SIGKILL: time to write the summary of a long recording, s


class RecorderProcess:
    """One recording: ``with RecorderProcess(out, ns, endpoint): fly()``.

    ``scene_seed`` and ``helipad`` (x, y) put the pad in the file; ``log_sink``
    gets each output line (default: dropped).
    """

    def __init__(self, out: Path, namespace: str, endpoint: str = DEFAULT_CONNECT, *, scene_seed: int | None = None,
                 helipad: tuple[float, float] = (-80.0, 75.0), log_sink: Callable[[str], None] | None = None,
                 extra_args: tuple[str, ...] = ()):
        self.out = Path(out)
        argv = [sys.executable, "-m", "services.recorder", "--out", str(self.out), "--namespace", namespace,
                "--connect", endpoint, f"--helipad={helipad[0]},{helipad[1]}", *extra_args]
        if scene_seed is not None:
            argv += ["--scene-seed", str(scene_seed)]
        self._sink = log_sink or (lambda line: None)
        self._ready = threading.Event()
        self._tail: deque[str] = deque(maxlen=5)  # the last lines, for the error of a failed start
        self.proc = subprocess.Popen(argv, cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1", **LOGIN},
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     start_new_session=True,
                                     preexec_fn=_die_with_parent)  # a killed harness leaves no recorder behind
        self._reader = threading.Thread(target=self._pump, name="recorder-log", daemon=True)
        self._reader.start()
        deadline = time.monotonic() + READY_S
        while not self._ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"recorder for {self.out} not recording (exit code {self.proc.returncode}): "
                                   + " | ".join(self._tail))

    def _pump(self) -> None:
        with self.proc.stdout as stream:
            for raw in iter(stream.readline, b""):
                line = raw.decode("utf-8", "replace").rstrip()
                if " recording " in line:
                    self._ready.set()
                self._tail.append(line)
                self._sink(line)

    def stop(self) -> int:
        """SIGTERM (the file is finished), SIGKILL after :data:`GRACE_S`; returns the exit code."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=GRACE_S)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._reader.join(timeout=5)
        return self.proc.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
