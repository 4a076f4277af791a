"""The pipeline's steps run side by side (``python -m experiments.pipeline --parallel N``).

The graph is the sequential pipeline's: a step depends on every earlier step that
writes one of its inputs (or a folder holding it), so the far and near experts'
chains, and the datasets, run beside each other. Each step runs in its own
process (``python -m experiments.pipeline --only STEP``), so a step is stamped,
resumed and hashed exactly as in a sequential run; the parent only decides what
may start. A step's cost is the torch threads it asks for (``--threads``, one
otherwise): steps start while the running costs fit in ``--parallel`` cores, so a
2-thread fine-tune runs alone on a 2-core machine and two 1-thread steps share it.
Each child's output goes to ``OUT/.pipeline/<step>.log`` (their progress bars
would interleave), the parent's to its own log: one line as a step starts and
one as it ends. A failed step stops new starts; the steps in flight finish, and
the run fails naming it and the error it logged. A killed parent terminates
its children (each resumes on the next run).
"""
from __future__ import annotations

import logging
import signal
import subprocess
import sys
import time
from pathlib import Path, PurePosixPath

log = logging.getLogger("pipeline")

STAMPS = ".pipeline"  # under the output folder: each step's stamp, its start marker and (run here) its output
ROOT = Path(__file__).resolve().parents[2]  # the children run from the repository (``python -m experiments...``)


def _under(path: str, folder: str) -> bool:
    p, f = PurePosixPath(path), PurePosixPath(folder)
    return p == f or f in p.parents


def dependencies(steps) -> dict[str, set[str]]:
    """{step: the earlier steps among ``steps`` that write something it reads (the file, a folder holding it, or
    something inside a folder it reads)}."""
    deps: dict[str, set[str]] = {}
    for i, step in enumerate(steps):
        deps[step.name] = {e.name for e in steps[:i] if any(_under(src, dst) or _under(dst, src)
                                                             for src in step.inputs for dst in e.outputs)}
    return deps


TRAIN_WEIGHT = 10  # a training step against any other: 10-70 min against 3-8 (docs/model_card_preamble.md)


def priorities(steps, deps) -> dict[str, int]:
    """{step: the work on the longest chain from it to the end, a training step counting ``TRAIN_WEIGHT``}: among
    the steps that may start, the one that most work waits on goes first (the base trainings before the datasets
    only the fine-tunes read)."""
    rank: dict[str, int] = {}
    for step in reversed(steps):
        own = TRAIN_WEIGHT if step.tool == "train_expert" else 1
        rank[step.name] = own + max((rank[s.name] for s in steps if step.name in deps[s.name]), default=0)
    return rank


def cost(step, cores: int) -> int:
    """Cores a step keeps busy: its ``--threads`` (1 when it names none), at most ``cores``."""
    args = step.args
    threads = int(args[args.index("--threads") + 1]) if "--threads" in args else 1
    return max(1, min(threads, cores))


def ready(steps, deps, finished: set[str], running: dict[str, int], cores: int, rank=None) -> list:
    """The steps that may start now, most waited-on first (``rank``; the graph's order otherwise): their
    dependencies finished and their cost fitting beside the running steps' (a step that fits no other way
    starts when nothing runs)."""
    busy, started = sum(running.values()), []
    order = sorted(steps, key=lambda s: -rank[s.name]) if rank else steps
    for step in order:
        if step.name in finished or step.name in running or not deps[step.name] <= finished:
            continue
        c = cost(step, cores)
        if busy + c <= cores or busy == 0:
            started.append(step)
            busy += c
    return started


def child_log(out: Path, name: str) -> Path:
    """Where a step run by a parallel pipeline writes its output (its progress bars would interleave otherwise)."""
    return out / STAMPS / f"{name}.log"


def _child(step, out: Path, quick: bool, force: bool, remake: bool) -> subprocess.Popen:
    """A step's own process; the parent has planned what is re-made (``--remake``: this step, or none)."""
    argv = [sys.executable, "-m", "experiments.pipeline", "--out", str(out), "--only", step.name,
            "--remake", step.name if remake else ""]
    argv += (["--quick"] if quick else []) + (["--force", step.name] if force else [])
    with child_log(out, step.name).open("ab") as sink:  # appended: a resumed step keeps its first try's lines
        return subprocess.Popen(argv, cwd=ROOT, stdout=sink, stderr=subprocess.STDOUT)


def _lines(path: Path) -> list[str]:
    """A step's output lines, the end of it (a progress bar's states, after carriage returns, count as lines)."""
    try:
        text = path.read_bytes()[-50000:].decode(errors="replace")
    except OSError:
        return []
    return [ln.strip() for ln in text.replace("\r", "\n").splitlines() if ln.strip()]


def last_line(path: Path) -> str:
    """The last line a step wrote (where a running one is)."""
    return (_lines(path) or ["(no output)"])[-1]


def cause(path: Path) -> str:
    """Why a step failed, from its output: the last line it logged at ERROR, else its last line (a traceback's)."""
    lines = _lines(path)
    return ([ln for ln in lines if " ERROR " in ln] or lines or ["(no output)"])[-1]


def run(steps, out: Path, cores: int, quick: bool, is_up_to_date, force: set[str] = frozenset(),
        remake: set[str] = frozenset()) -> dict:
    """Run ``steps`` (not up to date) up to ``cores`` cores at a time; returns {step: "ran" | "up to date"}.
    ``is_up_to_date(step)`` is asked once a step's dependencies have finished (its inputs are final then);
    ``remake``: finished steps run again to re-make their absent outputs."""
    deps = dependencies(steps)
    rank = priorities(steps, deps)
    done: dict[str, str] = {}
    running: dict[str, tuple[subprocess.Popen, float, int]] = {}
    failed: dict[str, int] = {}  # the first step that failed: its exit status
    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a kill reaches the finally below
    try:
        while len(done) < len(steps) and not (failed and not running):
            costs = {n: r[2] for n, r in running.items()}
            for step in [] if failed else ready(steps, deps, set(done), costs, cores, rank):
                if step.name not in force and is_up_to_date(step):
                    log.info("[%d/%d] %s: up to date", len(done) + 1, len(steps), step.name)
                    done[step.name] = "up to date"
                    break  # its dependants may be ready now: look again
                proc = _child(step, out, quick, step.name in force, step.name in remake)
                running[step.name] = (proc, time.monotonic(), cost(step, cores))
                log.info("started %s (pid %d, output in %s); running: %s", step.name, proc.pid,
                         child_log(out, step.name), ", ".join(running))
            else:
                _reap(running, done, failed, len(steps), out)
    finally:
        signal.signal(signal.SIGTERM, previous)
        for proc, _, _ in running.values():
            proc.terminate()
            proc.wait()
    if failed:
        (name, status), = failed.items()
        raise RuntimeError(f"pipeline step {name} failed (exit {status}: {cause(child_log(out, name))}); its stamp "
                           "is not written, run the same command again to go on")
    return done


def _reap(running, done, failed, total, out: Path) -> None:
    """Wait for one running step to end; record it as ran or failed."""
    if not running:
        return
    while True:
        for name, (proc, t0, _) in list(running.items()):
            if proc.poll() is not None:
                del running[name]
                if proc.returncode == 0:
                    done[name] = "ran"
                    log.info("[%d/%d] %s: done in %.1f min", len(done), total, name, (time.monotonic() - t0) / 60)
                elif not failed:
                    failed[name] = proc.returncode
                    log.error("%s failed (exit %d, see %s); waiting for the steps in flight: %s", name,
                              proc.returncode, child_log(out, name), ", ".join(running) or "none")
                return
        time.sleep(0.5)
