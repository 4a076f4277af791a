"""Which trial a service is in, and whether an input still belongs to it: one rule for every service.

Every message carries its trial id and frame ``seq``. A service that keeps
state per trial (the experts, fusion, the controller) must

1. follow a new trial: an input of a trial it has not seen starts that trial
   (the sim's ``reset`` Event may arrive after the first frame's messages);
2. not start a trial twice: a ``reset`` Event of the trial its inputs
   already started does not clear it again (the *handshake*);
3. not restart a trial left behind: late inputs of an ended trial are ignored
   (``ended_kind``), unless the gate is told to forget ended trials;
4. not answer an input twice: a ``seq`` not newer than the last one accepted
   in the trial is a ``duplicate`` (equal) or ``out_of_order`` (older);
5. count what it ignored by kind and log the first of each kind at WARNING,
   later ones at DEBUG, so a flood cannot flood the log.

:class:`TrialGate` holds that state; the service keeps its own per-trial
state and clears it when :meth:`start`, :meth:`follow` or
:meth:`on_reset_event` say a trial started.
"""
from __future__ import annotations

import logging
from collections import Counter, deque

ENDED_TRIALS = 32  # trial ids remembered as ended, so their late inputs cannot restart them


class TrialGate:
    """The current trial, the trials left behind, the last ``seq`` accepted, and the ignored-input counts.

    Args:
        log: where the first ignored input of each kind is reported.
        counts: the owner's counter to count ignored inputs in (a new one by default).
        remember_ended: False: an input of any other trial starts it (an expert, which keeps no
            per-trial state worth protecting, processes a late frame of an old trial).
        ended_kind: the count name of an input of an ended trial.
        seq_floor: ``seq`` values up to this are not newer even before anything is accepted
            (fusion decides seqs from 0; None: anything is newer).
    """

    def __init__(self, log: logging.Logger, counts: Counter | None = None, *, remember_ended: bool = True,
                 ended_kind: str = "ended_trial", seq_floor: int | None = None):
        self.log = log
        self.counts: Counter[str] = Counter() if counts is None else counts
        self.remember_ended, self.ended_kind, self.seq_floor = remember_ended, ended_kind, seq_floor
        self.trial = ""
        self.started_by = "call"  # "call", "input" or "event": what started the current trial
        self.last_seq: int | None = None
        self._ended: deque[str] = deque(maxlen=ENDED_TRIALS)
        self._warned: set[str] = set()

    # -- starting trials ------------------------------------------------------------

    def start(self, trial: str) -> None:
        """Start ``trial`` now (an explicit reset may start an old trial id again)."""
        if self.remember_ended:
            if trial != self.trial and self.trial not in self._ended:
                self._ended.append(self.trial)
            if trial in self._ended:
                self._ended.remove(trial)
        self.trial, self.started_by, self.last_seq = trial, "call", None

    def follow(self, trial: str) -> bool:
        """An input of ``trial`` (already admitted): start it if it is new. True when it started."""
        if trial == self.trial:
            return False
        self.start(trial)
        self.started_by = "input"
        return True

    def on_reset_event(self, trial: str) -> bool:
        """The sim's reset Event of ``trial``: True when the owner must clear its state (not if the
        trial's own inputs already started it)."""
        cleared = not (trial == self.trial and self.started_by == "input")
        if cleared:
            self.start(trial)
        self.started_by = "event"
        return cleared

    # -- admitting inputs ------------------------------------------------------------

    def is_ended(self, trial: str) -> bool:
        """True for a trial left behind (its late inputs must not restart it)."""
        return self.remember_ended and trial != self.trial and trial in self._ended

    def seq_fault(self, trial: str, seq: int) -> str | None:
        """``duplicate`` / ``out_of_order`` for a seq of the current trial not newer than the last
        accepted (or the floor), else None. Inputs of another trial are never faulted here."""
        if trial != self.trial:
            return None
        last = self.last_seq if self.last_seq is not None else self.seq_floor
        if last is None or seq > last:
            return None
        return "duplicate" if seq == last else "out_of_order"

    def accept(self, seq: int) -> None:
        """``seq`` of the current trial was taken: older and equal ones are faulted from now on."""
        self.last_seq = seq

    def ignore(self, kind: str, msg: str) -> None:
        """Count an ignored input; log the first of each kind at WARNING, later ones at DEBUG."""
        self.counts[kind] += 1
        level = logging.DEBUG if kind in self._warned else logging.WARNING
        self._warned.add(kind)
        self.log.log(level, "%s (%s so far: %d)", msg, kind, self.counts[kind])
