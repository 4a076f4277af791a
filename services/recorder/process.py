"""The recorder as a child process of a harness (experiments.runner, bench.latency).

:class:`RecorderProcess` starts ``python -m services.recorder`` on a running
stack's router (through :func:`common.supervisor.start_child`: its own
process group, SIGTERM if the starting thread dies), waits until it records
(its subscription reached the router), and stops it with SIGTERM so that
the file is finished.
"""
from __future__ import annotations

import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable

from common.session import DEFAULT_CONNECT
from common.supervisor import start_child

ROOT = Path(__file__).resolve().parents[2]
# The recorder's login at a router with access control: DEMO credentials, the
# same as zenoh/users.txt, which a deployment replaces (docs/security.md).
LOGIN = {"ZENOH_USER": "recorder", "ZENOH_PASSWORD": "demo-recorder-change-me"}
READY_S = 30.0  # start-up: imports, the session, one round trip, s
GRACE_S = 20.0  # SIGTERM -> SIGKILL: time to write out the queue and the summary, s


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
        self._log = log_sink or (lambda line: None)
        self._ready = threading.Event()
        self._tail: deque[str] = deque(maxlen=5)  # the last lines, for the error of a failed start
        self.child = start_child(argv, name="recorder", cwd=ROOT, env=LOGIN,
                                 sink=self._line)
        deadline = time.monotonic() + READY_S
        while not self._ready.wait(0.1):
            if self.child.exited() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"recorder for {self.out} not recording (exit code {self.child.returncode}): "
                                   + " | ".join(self._tail))

    def _line(self, name: str, line: str) -> None:
        if " recording " in line:
            self._ready.set()
        self._tail.append(line)
        self._log(line)

    def stop(self) -> int:
        """SIGTERM (the file is finished), SIGKILL after :data:`GRACE_S`; returns the exit code."""
        code = self.child.stop(GRACE_S)
        self.child.join_reader()
        return code

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
