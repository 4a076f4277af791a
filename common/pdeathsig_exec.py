"""Exec a command that gets SIGTERM when the process that started it dies.

    python -I -S common/pdeathsig_exec.py PARENT_PID READY_FD COMMAND [ARG ...]

:mod:`common.supervisor` starts every child through this file instead of
setting the parent-death signal in ``preexec_fn``: code run between fork and
exec in a threaded parent can deadlock (Python warns about it), and loading
``ctypes`` there is such code. This process is fresh and single-threaded, so
it may: it asks Linux for SIGTERM on its parent's death
(``prctl(PR_SET_PDEATHSIG)``, kept across exec), then becomes COMMAND with
the same pid, environment, session and descriptors.

Run by path with ``-I -S`` (no site, no project imports): only the standard
library is used, so it starts fast and in any working directory. Once the
signal is armed it writes one byte to READY_FD and closes it: the parent
waits for that, because the signal follows the parent *thread* that forked,
and a thread that ended before the prctl would never send it. If the parent
has already died before the signal was armed, the command is not run.
Elsewhere than Linux it only execs.
"""
import os
import signal
import sys

PR_SET_PDEATHSIG = 1
DEATH_SIGNAL = signal.SIGTERM
# Python ignores these at start-up; exec keeps an ignored signal ignored, so
# put back what subprocess's restore_signals gives a child.
RESTORED = ("SIGPIPE", "SIGXFZ", "SIGXFSZ")


def arm(parent: int) -> bool:
    """Set the parent-death signal; False if ``parent`` is already gone."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(DEATH_SIGNAL), 0, 0, 0) != 0:
            return True  # not supported here: run the command without it
    except (OSError, AttributeError):
        return True
    # The parent may have died between our fork and the prctl: then nobody signals us.
    return os.getppid() == parent


def main(argv: list[str]) -> None:
    if len(argv) < 3 or not (argv[0].isdigit() and argv[1].lstrip("-").isdigit()):
        sys.stderr.write("usage: pdeathsig_exec.py PARENT_PID READY_FD COMMAND [ARG ...]\n")
        sys.exit(2)
    parent, ready_fd, command = int(argv[0]), int(argv[1]), argv[2:]
    if not arm(parent):
        sys.exit(128 + int(DEATH_SIGNAL))  # as if the signal had come
    if ready_fd >= 0:
        os.write(ready_fd, b"1")
        os.close(ready_fd)
    for name in RESTORED:
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_DFL)
    os.execvp(command[0], command)


if __name__ == "__main__":
    main(sys.argv[1:])
