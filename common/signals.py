"""A stop flag for SIGTERM and SIGINT that is safe to set from a signal.

A Python signal handler runs in the main thread between two bytecodes, wherever
that thread is. A handler that calls ``Event.set()`` deadlocks when the main
thread is itself inside that Event (``wait()`` holds its lock while it wakes) or
when a second signal lands inside the first handler's ``set()``. Seen: a
controller orphaned by a killed worker got the parent-death SIGTERM and the
harness's SIGTERM at once and hung for ever in its own handler.

So the handler does nothing in Python: the interpreter's C-level handler writes
the signal's number to a socket (``signal.set_wakeup_fd``, async-signal-safe),
and a small thread reading that socket sets the Event. Standard library only:
the router and the launcher use it too.
"""
from __future__ import annotations

import signal
import socket
import threading

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def _ignore(signum, frame) -> None:  # the work is done by the wakeup fd's reader
    pass


def stop_on_signals(signals=STOP_SIGNALS) -> threading.Event:
    """An Event set once any of ``signals`` arrives. Call from the main thread
    (Python's rule for signal handlers); it takes the process's wakeup fd."""
    stop = threading.Event()
    reader, writer = socket.socketpair()
    writer.setblocking(False)  # set_wakeup_fd requires it; a full buffer only drops repeats
    signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    wanted = {int(s) for s in signals}
    for s in signals:
        signal.signal(s, _ignore)

    def watch(reader=reader, writer=writer) -> None:  # holds both sockets: the fds stay open
        while True:  # for the process's life: a later signal must find the fd open
            got = reader.recv(64)
            if not got:
                return
            if wanted.intersection(got):
                stop.set()

    threading.Thread(target=watch, name="stop-signals", daemon=True).start()
    return stop


def interrupt_on_signals(signals=STOP_SIGNALS) -> None:
    """Make each of ``signals`` raise KeyboardInterrupt in the main thread, as SIGINT does by default, for a
    command that stops by unwinding (its stacks stop in their ``with`` blocks and atexit). Python leaves
    SIGINT ignored when the process starts with it ignored, as a job started with ``&`` by a non-interactive
    shell does: ``kill -INT`` would then do nothing, and SIGTERM would end it without any unwinding. Call
    from the main thread."""
    for s in signals:
        signal.signal(s, _interrupt)


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)
