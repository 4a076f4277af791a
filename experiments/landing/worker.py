"""Trials on remote workers: a complete stack that answers trial requests over the Zenoh network.

    python -m experiments.worker --connect ENDPOINT --namespace NS [--log DIR]

A worker opens a session to the network's router at ``ENDPOINT``, holds the
liveliness token ``{NS}/alive/worker`` and serves the queryable
``{NS}/worker/trial``: a trial spec in (JSON: the ``experiments.trials``
options, the model, the start), the trial's row out (JSON: the row, its
track and its diagnosis). It flies each trial on a stack of its own (a
router and the compose services on this host, one stack per model, kept for
the next trial), exactly as ``experiments.trials`` flies it locally, so in
lock-step its rows are the local ones.

``experiments.trials --workers auto --connect ENDPOINT`` finds every worker by
its token (:func:`discover`) and hands each one trial at a time
(:func:`ask`); a worker that dies mid-trial ends its query without a reply
(its session is gone), and the trial goes back to the queue for another:
nothing is lost, and a row is written only once, when a reply arrives.
Workers that appear during a run join it.
"""
from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from pathlib import Path

import zenoh

from common.argtypes import namespace
from common.keys import WORKERS_ALIVE, Keys
from common.session import harness_login, make_config, open_session
from common.signals import stop_on_signals

log = logging.getLogger("worker")

ASK_TIMEOUT_S = 1800.0  # a trial's query waits this long for its row, s (lock-step landings take minutes)
POLL_S = 0.05
SPEC_VERSION = 1


# -- the coordinator's side -----------------------------------------------------------------------


def discover(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """Namespaces of the workers alive on the network now (sorted)."""
    found = set()
    for reply in session.liveliness().get(WORKERS_ALIVE, timeout=timeout_s):
        if reply.ok is not None:
            found.add(str(reply.ok.key_expr).removesuffix("/alive/worker"))
    return sorted(found)


def spec(argv: list[str], model, start: dict) -> bytes:
    """A trial request: the trials options (rebuilt by the worker), the model, the start."""
    return json.dumps({"v": SPEC_VERSION, "argv": list(argv), "start": start,
                       "model": {"name": model.name, "mode": model.mode, "gate": model.gate,
                                 "smoothing": model.smoothing}}).encode()


def ask(session: zenoh.Session, worker_ns: str, payload: bytes, stop: threading.Event,
        timeout_s: float = ASK_TIMEOUT_S) -> dict | None:
    """One trial on worker ``worker_ns``: its answer ``{"row", "track", "diagnosis"}``, or None when the worker
    ended the query without one (it died, or refused: logged) or ``stop`` was set."""
    replies = session.get(Keys(worker_ns).worker_trial, payload=payload, timeout=timeout_s)
    while not stop.is_set():
        try:
            reply = replies.try_recv()
        except zenoh.ZError:  # the query ended with no reply: the worker is gone
            log.warning("worker %s ended a trial without an answer (gone?): the trial goes back to the queue",
                        worker_ns)
            return None
        if reply is None:
            time.sleep(POLL_S)
            continue
        if reply.ok is None:
            log.warning("worker %s refused a trial: %s", worker_ns, reply.err.payload.to_string())
            return None
        return json.loads(reply.ok.payload.to_bytes())
    return None


# -- the worker's side ------------------------------------------------------------------------------


class Worker:
    """Flies the trials it is asked for, one stack per model (kept)."""

    def __init__(self, log_dir: Path | None = None):
        self.log_dir = log_dir
        self.runners: dict[str, object] = {}
        self.flown = 0

    def answer(self, payload: bytes) -> dict:
        """The answer to one trial spec (raises ValueError naming what is wrong with a bad one)."""
        from experiments.landing import trials

        try:
            d = json.loads(payload)
            if d.get("v") != SPEC_VERSION:
                raise ValueError(f"spec version {d.get('v')!r}, expected {SPEC_VERSION}")
            argv, start, m = list(d["argv"]), dict(d["start"]), dict(d["model"])
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise ValueError(f"not a trial spec: {e}") from None
        try:
            a = trials.parse_args(argv)
        except SystemExit:
            raise ValueError(f"trial options refused: {argv}") from None
        model = trials.ModelConfig(m["name"], m["mode"], m["gate"], m["smoothing"])
        runner = self._runner(model, a)
        log.info("flying trial %s (%s)", start.get("trial"), model.name)
        row, track, diagnosis = trials.fly_trial(a, runner, model, start)
        self.flown += 1
        return {"row": row, "track": track, "diagnosis": diagnosis}

    def _runner(self, model, a):
        from experiments.landing.trials import LandingRunner, schedule_env, schedule_service_env, slug

        if model.name not in self.runners:
            log_path = self.log_dir / "services.log" if self.log_dir else None
            self.runners[model.name] = LandingRunner(model, namespace=f"worker/{slug(model.name)}",
                                                     log_path=log_path, extra_env=schedule_env(a),
                                                     service_env=schedule_service_env(a))
        return self.runners[model.name]

    def close(self) -> None:
        for r in self.runners.values():
            r.close()


def serve(session: zenoh.Session, keys: Keys, stop: threading.Event, worker: Worker) -> None:
    """Answer trial queries on ``keys.worker_trial`` until ``stop`` is set, one at a time."""
    queryable = session.declare_queryable(keys.worker_trial)
    token = session.liveliness().declare_token(keys.alive("worker"))
    log.info("worker ready on %s", keys.worker_trial)
    try:
        while not stop.is_set():
            query = queryable.try_recv()
            if query is None:
                time.sleep(POLL_S)
                continue
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                answer = worker.answer(payload)
            except ValueError as e:
                log.warning("trial refused: %s", e)
                query.reply_err(str(e).encode())
                continue
            query.reply(keys.worker_trial, json.dumps(answer).encode())
            log.info("trial %s (%s) answered: %s", answer["row"]["trial"], answer["row"]["model"],
                     answer["row"]["outcome"])
    finally:
        token.undeclare()
        queryable.undeclare()


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.worker", description=__doc__.splitlines()[0])
    p.add_argument("--connect", required=True, metavar="ENDPOINT", help="the network's router, e.g. tcp/HOST:7447")
    p.add_argument("--namespace", type=namespace("--namespace"), required=True,
                   help="this worker's namespace (its token is NS/alive/worker)")
    p.add_argument("--log", type=Path, default=None, metavar="DIR", help="write the stacks' services.log here")
    return p.parse_args(argv)


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    a = parse_args(argv)
    stop = stop_on_signals()
    worker = Worker(a.log)
    try:
        with open_session(make_config("client", connect=[a.connect], **harness_login()), stop) as session:
            serve(session, Keys(a.namespace), stop, worker)
    finally:
        worker.close()
    log.info("worker stopped after %d trials", worker.flown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
