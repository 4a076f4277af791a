"""The viewer's web server: the page over HTTP and its live feed over a WebSocket, on one port.

``GET /`` is the page (static/index.html), ``/ws`` the feed: on connect a
snapshot (:meth:`ViewerCore.snapshot`), then every update as one JSON text
message. Updates come from other threads (Zenoh callbacks, the recording
player) through :meth:`FeedServer.publish`. A browser that cannot keep up
is skipped for a message rather than slowing the others (websockets'
``broadcast``).
"""
from __future__ import annotations

import asyncio
import json
import logging
import threading
from pathlib import Path
from typing import Callable

from websockets.asyncio.server import ServerConnection, broadcast, serve
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

log = logging.getLogger("viewer")

PAGE = Path(__file__).with_name("static") / "index.html"
FEED_PATH = "/ws"
MAX_INCOMING = 1 << 16  # the page sends nothing but small messages, bytes


class FeedServer:
    """Runs an asyncio loop in its own thread; ``publish`` is safe from any thread."""

    def __init__(self, host: str, port: int, snapshot: Callable[[], list[dict]]):
        self.host, self.port, self._snapshot = host, port, snapshot
        self._clients: set[ServerConnection] = set()
        self.first_client = threading.Event()  # set when a page has connected (and had its snapshot)
        self._page = PAGE.read_bytes()
        self._loop = asyncio.new_event_loop()
        self._started = threading.Event()
        self._stopping: asyncio.Future | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="viewer-http", daemon=True)
        self._thread.start()
        self._started.wait()
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self._serve())

    async def _serve(self) -> None:
        self._stopping = self._loop.create_future()
        try:
            server = await serve(self._handler, self.host, self.port, process_request=self._http, compression=None,
                                 max_size=MAX_INCOMING)
        except OSError as e:
            self._error = e
            self._started.set()
            return
        self.port = server.sockets[0].getsockname()[1]  # the real one when 0 was asked for
        self._started.set()
        async with server:
            await self._stopping

    def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == FEED_PATH:
            return None  # the WebSocket handshake goes on
        if request.path in ("/", "/index.html"):
            return Response(200, "OK", Headers({"Content-Type": "text/html; charset=utf-8",
                                                "Cache-Control": "no-store"}), self._page)
        return connection.respond(404, "not found\n")

    async def _handler(self, ws: ServerConnection) -> None:
        self._clients.add(ws)
        log.info("browser connected (%d now)", len(self._clients))
        try:
            for update in self._snapshot():
                await ws.send(json.dumps(update))
            self.first_client.set()
            async for _ in ws:  # the page sends nothing that matters; wait for it to go
                pass
        except Exception as e:  # noqa: BLE001 - one browser's broken connection must not stop the others
            log.debug("browser connection ended: %s", e)
        finally:
            self._clients.discard(ws)

    def publish(self, updates: list[dict]) -> None:
        if updates and self._clients:
            texts = [json.dumps(u) for u in updates]
            self._loop.call_soon_threadsafe(self._broadcast, texts)

    def _broadcast(self, texts: list[str]) -> None:
        for text in texts:
            broadcast(self._clients, text)

    @property
    def clients(self) -> int:
        return len(self._clients)

    def close(self) -> None:
        if self._stopping is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(lambda: self._stopping.done() or self._stopping.set_result(None))
        self._thread.join(timeout=5)
