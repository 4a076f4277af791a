"""common.supervisor: children in their own group that never outlive their parent.

- a child runs in its own process group with the caller's environment plus
  PYTHONUNBUFFERED, output to a sink (prefixed lines) or a log file, and
  keeps its pid through the parent-death wrapper;
- stop: SIGTERM, then SIGKILL of the whole group after the grace; a missing
  command fails in the parent as Popen fails;
- the restart policy: on-failure:N, no, always, and the cap per window;
- parent death: ``kill -9`` of a parent leaves none of its children, whether
  started from its main thread or a Supervisor's monitor thread; a child
  whose parent died before the signal was armed does not run;
- no ``preexec_fn`` at all, and the wrapper gives the command the signal
  dispositions a plain Popen child gets.
"""
from __future__ import annotations

import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from common import supervisor
from common.supervisor import Child, ProcessSpec, RestartPolicy, Supervisor, start_child, wait_for_tcp
from tests.conftest import ROOT, Lines

GONE_S = 10.0  # parent-death signal to an exited child, on two busy cores
PY = sys.executable


def py(code: str) -> list[str]:
    return [PY, "-c", textwrap.dedent(code)]


def alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def wait_gone(pids, timeout_s: float = GONE_S) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if alive(p)]


def finish(child: Child, timeout_s: float = 15.0) -> int | None:
    """The exit code of a child that ends by itself (then reaped, its group cleared)."""
    deadline = time.monotonic() + timeout_s
    while child.running() and time.monotonic() < deadline:
        time.sleep(0.02)
    child.join_reader()
    return child.returncode


# ----------------------------------------------------------------- one child


def test_child_has_its_own_group_its_pid_and_the_environment(tmp_path):
    log = tmp_path / "child.log"
    child = start_child(py("""
        import os
        print(os.getpid(), os.getpgid(0), os.environ["PYTHONUNBUFFERED"], os.environ["MINE"], os.environ["HOME"] != "")
    """), name="probe", cwd=tmp_path, env={"MINE": "x"}, log_path=log)
    assert finish(child) == 0
    pid, pgid, unbuffered, mine, home = log.read_text().split()
    assert int(pid) == child.pid == int(pgid), "the command must keep the pid (the group id) through the wrapper"
    assert (unbuffered, mine, home) == ("1", "x", "True")


def test_sink_gets_each_line_under_the_childs_name(tmp_path):
    lines = Lines()
    child = start_child(py("print('a'); print('b', flush=True)"), name="svc", cwd=tmp_path, sink=lines)
    assert finish(child) == 0
    assert lines.lines == [("svc", "a"), ("svc", "b")]


def test_a_missing_command_fails_in_the_parent_as_popen_does(tmp_path):
    with pytest.raises(FileNotFoundError) as e:
        start_child(["no-such-command-here"], cwd=tmp_path)
    assert str(e.value) == "[Errno 2] No such file or directory: 'no-such-command-here'"
    with pytest.raises(FileNotFoundError):
        start_child(["./missing.sh"], cwd=tmp_path)


def test_stop_sigterm_then_sigkill_of_the_whole_group_after_the_grace(tmp_path):
    lines = Lines()
    child = start_child(py("""
        import signal, subprocess, sys, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        print("ready", g.pid, flush=True)
        time.sleep(60)
    """), name="stubborn", cwd=tmp_path, sink=lines)
    deadline = time.monotonic() + 15
    while not lines.lines and time.monotonic() < deadline:
        time.sleep(0.02)
    grandchild = int(lines.lines[0][1].split()[1])
    t0 = time.monotonic()
    assert child.stop(grace_s=0.5) == -signal.SIGKILL
    assert 0.5 <= time.monotonic() - t0 < 5.0
    assert wait_gone([child.pid, grandchild]) == []


def test_stop_of_a_child_that_honours_sigterm_is_prompt(tmp_path):
    child = start_child(py("import time; print('up', flush=True); time.sleep(60)"), cwd=tmp_path,
                        log_path=tmp_path / "log")
    time.sleep(0.3)
    t0 = time.monotonic()
    assert child.stop(grace_s=10) == -signal.SIGTERM
    assert time.monotonic() - t0 < 5.0


def test_no_preexec_fn_is_given_to_popen(tmp_path, monkeypatch):
    seen = []
    real = subprocess.Popen

    def spy(*args, **kwargs):
        seen.append(kwargs.get("preexec_fn"))
        return real(*args, **kwargs)

    monkeypatch.setattr(supervisor.subprocess, "Popen", spy)
    start_child(py("pass"), cwd=tmp_path).stop()
    assert seen == [None]


def test_the_wrapper_leaves_signal_dispositions_as_popen_does(tmp_path):
    """Python ignores SIGPIPE; exec keeps ignored signals: the wrapper must restore them."""
    command = ["sh", "-c", "grep SigIgn /proc/self/status"]
    plain = subprocess.run(command, capture_output=True, text=True, check=True).stdout
    log = tmp_path / "log"
    assert finish(start_child(command, cwd=tmp_path, log_path=log)) == 0
    assert log.read_text() == plain


def test_a_child_whose_parent_is_already_gone_does_not_run(tmp_path):
    marker = tmp_path / "ran"
    out = subprocess.run([PY, "-I", "-S", str(supervisor.PDEATHSIG_EXEC), "1", "-1", "touch", str(marker)],
                         capture_output=True, timeout=30)
    assert out.returncode == 128 + signal.SIGTERM and not marker.exists()
    out = subprocess.run(supervisor.wrapped(["touch", str(marker)]), capture_output=True, timeout=30)
    assert out.returncode == 0 and marker.exists()


# ----------------------------------------------------------------- parent death


PARENT = """
import sys, threading, time
sys.path.insert(0, {root!r})
from common.supervisor import ProcessSpec, RestartPolicy, Supervisor, start_child
SLEEP = [sys.executable, "-c", "import time; time.sleep(120)"]
direct = start_child(SLEEP, name="direct", cwd={tmp!r})
sup = Supervisor([ProcessSpec("a", SLEEP, {{}}, RestartPolicy("always")), ProcessSpec("b", SLEEP, {{}})],
                 cwd={tmp!r}, sink=lambda name, line: None).start()
print(direct.pid, *sup.pids().values(), flush=True)
time.sleep(120)
"""


def test_kill_9_of_a_parent_leaves_no_child(tmp_path):
    parent = subprocess.Popen([PY, "-c", PARENT.format(root=str(ROOT), tmp=str(tmp_path))], stdout=subprocess.PIPE,
                              text=True, start_new_session=True)
    try:
        watchdog = threading.Timer(30, parent.kill)
        watchdog.start()
        pids = [int(p) for p in parent.stdout.readline().split()]
        watchdog.cancel()
        assert len(pids) == 3 and all(alive(p) for p in pids), pids
        parent.kill()
        parent.wait()
        assert wait_gone(pids) == [], "children outlived a kill -9 of their parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_a_child_dies_with_the_thread_that_started_it(tmp_path):
    """Why the Supervisor forks from its monitor thread: the signal follows the forking thread."""
    started = []
    t = threading.Thread(target=lambda: started.append(start_child(py("import time; time.sleep(60)"), cwd=tmp_path)))
    t.start()
    t.join()
    assert finish(started[0], GONE_S) == -signal.SIGTERM


# ----------------------------------------------------------------- restart policy


@pytest.fixture
def fast(monkeypatch):
    monkeypatch.setattr(supervisor, "BACKOFF_S", 0.05)
    monkeypatch.setattr(supervisor, "BACKOFF_MAX_S", 0.1)
    monkeypatch.setattr(supervisor, "POLL_S", 0.02)


def run_until(sup: Supervisor, done, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        time.sleep(0.05)


def test_restart_policies(tmp_path, fast, caplog):
    lines = Lines()
    specs = [ProcessSpec("fails", py("print('run', flush=True); raise SystemExit(3)"), {}, RestartPolicy.parse("on-failure:2")),
             ProcessSpec("once", py("print('run', flush=True)"), {}, RestartPolicy.parse("no")),
             ProcessSpec("clean", py("print('run', flush=True)"), {}, RestartPolicy.parse("on-failure"))]
    sup = Supervisor(specs, cwd=tmp_path, sink=lines).start()
    try:
        run_until(sup, sup.finished)
        assert sup.finished()
        runs = {n: sum(1 for name, _ in lines.lines if name == n) for n in ("fails", "once", "clean")}
        assert runs == {"fails": 3, "once": 1, "clean": 1}
        assert "fails exited with code 3; restart policy 'on-failure': leaving it down" in caplog.text
        assert sorted(sup.down()) == ["clean", "fails", "once"]  # each left down for good
    finally:
        sup.stop()
    assert sup.down() == []  # stopped by hand: not "down"


def test_always_restarts_up_to_the_cap_per_window(tmp_path, fast, monkeypatch, caplog):
    monkeypatch.setattr(supervisor, "MAX_RESTARTS", 3)
    lines = Lines()
    sup = Supervisor([ProcessSpec("loop", py("print('run', flush=True)"), {}, RestartPolicy.parse("always"))],
                     cwd=tmp_path, sink=lines).start()
    try:
        run_until(sup, sup.finished)
        assert len(lines.lines) == 4  # the first run and three restarts
        assert "restarted 3 times in 60 s already, leaving it down" in caplog.text
        assert sup.down() == ["loop"]
    finally:
        sup.stop()


def test_kill_is_a_crash_and_restart_is_graceful(tmp_path, fast):
    sleep = py("import time; print('up', flush=True); time.sleep(60)")
    lines = Lines()
    sup = Supervisor([ProcessSpec("svc", sleep, {}, RestartPolicy.parse("on-failure"))],
                     cwd=tmp_path, sink=lines).start()
    try:
        first = sup.pids()["svc"]
        sup.kill("svc")
        assert sup.alive() == {"svc": False}
        run_until(sup, lambda: sup.alive()["svc"])
        second = sup.pids()["svc"]
        assert second not in (None, first)
        sup.restart("svc")
        run_until(sup, lambda: sup.alive()["svc"] and sup.pids()["svc"] != second)
        assert sup.alive() == {"svc": True}
        with pytest.raises(KeyError):
            sup.kill("nope")
    finally:
        sup.stop()
    assert sup.alive() == {"svc": False} and sup.finished()
    with pytest.raises(RuntimeError):
        sup.kill("svc")


def test_the_server_starts_first_and_a_dead_one_fails_start(tmp_path):
    port = supervisor.free_port()
    server = ProcessSpec("server", py(f"""
        import socket, time
        time.sleep(0.5)
        s = socket.socket(); s.bind(("127.0.0.1", {port})); s.listen()
        print("listening", flush=True)
        time.sleep(60)
    """), {})
    client = ProcessSpec("client", py(f"""
        import socket
        socket.create_connection(("127.0.0.1", {port})).close()
        print("connected", flush=True)
    """), {})
    lines = Lines()
    with_server = Supervisor([server, client], cwd=tmp_path, sink=lines, ready_port=port)
    with_server.start()
    try:
        lines.wait_for("connected")
    finally:
        with_server.stop()

    dead = Supervisor([ProcessSpec("server", py("raise SystemExit(4)"), {})], cwd=tmp_path, sink=lines,
                      ready_port=supervisor.free_port())
    with pytest.raises(RuntimeError, match="server exited with code 4 before listening on port"):
        dead.start()


# ----------------------------------------------------------------- waiting


def test_wait_for_tcp(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        wait_for_tcp(s.getsockname()[1], None, 5.0)
    with pytest.raises(TimeoutError, match="did not listen on port"):
        wait_for_tcp(supervisor.free_port(), None, 0.3)
    child = Child(subprocess.Popen([PY, "-c", "raise SystemExit(1)"], start_new_session=True), "quitter")
    with pytest.raises(RuntimeError, match=r"quitter exited with code 1 before listening on port \d+:\nits log"):
        wait_for_tcp(supervisor.free_port(), child, 10.0, detail=lambda: "its log")
