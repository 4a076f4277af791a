"""Pieces every service shell shares: dropping bad input, the newest-only
slot, liveliness, and a stop flag wired to SIGINT/SIGTERM.

A service is a pure core (``update(inputs) -> outputs``, no Zenoh inside)
wrapped by a thin shell; these are the shell's helpers.
"""
from __future__ import annotations

import logging
import re
import threading
from collections import Counter
from typing import Generic, TypeVar

from common.messages import Message, MessageError
from common.signals import stop_on_signals  # noqa: F401 (the shells import it from here)

T = TypeVar("T")
_DIGITS = re.compile(r"[-+]?\d[\d.e+-]*")
M = TypeVar("M", bound=Message)


class Inbox:
    """Decodes payloads, drops bad ones with a log line, and counts them.

    The first drop for each (key, kind of reason: the reason with its numbers
    masked) is logged at WARNING, later ones at DEBUG, so a flood of garbage
    cannot flood the log.
    """

    def __init__(self, log: logging.Logger):
        self.log = log
        self.dropped = 0
        self.by_key: Counter[str] = Counter()
        self._seen: set[tuple[str, str]] = set()
        self._lock = threading.Lock()

    def decode(self, cls: type[M], payload, key: str) -> M | None:
        try:
            return cls.decode(payload, key)
        except MessageError as e:
            self.drop(key, e.reason)
            return None

    def drop(self, key: str, reason: str) -> None:
        with self._lock:
            self.dropped += 1
            self.by_key[key] += 1
            kind = _DIGITS.sub("N", reason)  # one warning per kind of fault, whatever its numbers
            first = (key, kind) not in self._seen
            self._seen.add((key, kind))
        level = logging.WARNING if first else logging.DEBUG
        self.log.log(level, "dropped message on %s: %s (dropped so far: %d)", key, reason, self.dropped)


class Latest(Generic[T]):
    """A ring channel of one: keeps only the newest item.

    A slow consumer (a detector) never works on a stale frame; ``overwritten``
    counts the items it never saw.
    """

    def __init__(self):
        self._item: T | None = None
        self._cond = threading.Condition()
        self.overwritten = 0

    def put(self, item: T) -> None:
        with self._cond:
            if self._item is not None:
                self.overwritten += 1
            self._item = item
            self._cond.notify()

    def take(self, timeout: float | None = None) -> T | None:
        """Wait up to ``timeout`` s for an item and remove it (None if none)."""
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item


def payload_bytes(sample) -> bytes:
    return sample.payload.to_bytes()

