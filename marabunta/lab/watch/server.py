"""The page's server: aiohttp (asyncio HTTP and WebSockets), the page's files from the package.

Why aiohttp: a maintained asyncio server with WebSockets built in, so there is no
hand-written protocol code here, and one event loop serves every browser while the
listener runs on its own thread.  The page (``static/``: HTML, JS, CSS) is served
from the installed package: a lab network may have no internet, so nothing comes
from a CDN.

Flow: a ticker builds one snapshot of :class:`SwarmState` at ``rate`` per second,
serialises it once, and hands it to every open WebSocket as that client's *latest*
snapshot; each client's own task sends its latest and waits for the next.  A slow or
stuck browser therefore only misses snapshots (one pending at most per client, the
stale one replaced): it never holds the ticker, the other clients or the listener.
``GET /api/state`` returns the newest snapshot as JSON.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
from collections.abc import Callable
from importlib import resources
from typing import Any

from aiohttp import WSMsgType, web

log = logging.getLogger(__name__)

DEFAULT_RATE = 10.0
"""Snapshots pushed per second."""

_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}
_FILES = ("index.html", "watch.js", "watch.css")


class _Client:
    """One browser: its newest unsent snapshot and the event that wakes its sender."""

    def __init__(self, ws: web.WebSocketResponse) -> None:
        self.ws = ws
        self.latest: str | None = None
        self.wake = asyncio.Event()
        self.sent = 0
        self.dropped = 0

    def offer(self, payload: str) -> None:
        if self.latest is not None:
            self.dropped += 1  # never sent: the browser was slower than the ticker
        self.latest = payload
        self.wake.set()


class WatchServer:
    """Serve the page and the snapshots of ``snapshot()`` (called on the event loop)."""

    def __init__(self, snapshot: Callable[[], dict[str, Any]], rate: float = DEFAULT_RATE) -> None:
        self._snapshot = snapshot
        self.rate = rate
        self.latest: dict[str, Any] = {}
        self._latest_text = "{}"
        self._clients: set[_Client] = set()
        self.app = web.Application()
        self.app.add_routes(
            [
                web.get("/", self._index),
                web.get("/api/state", self._state),
                web.get("/ws", self._ws),
                web.get("/static/{name}", self._static),
            ]
        )
        self.app.on_startup.append(self._start_ticker)
        self.app.on_shutdown.append(self._close_clients)
        self._ticker: asyncio.Task[None] | None = None

    # -- the snapshots ---------------------------------------------------------------

    def tick(self) -> str:
        """Build, keep and offer one snapshot; its JSON text."""
        snap = self._snapshot()
        snap["clients"] = [{"sent": c.sent, "dropped": c.dropped} for c in self._clients]
        text = json.dumps(snap, allow_nan=False, default=_plain)
        self.latest, self._latest_text = snap, text
        for client in self._clients:
            client.offer(text)
        return text

    async def _tick_forever(self) -> None:
        loop = asyncio.get_running_loop()
        step = 1.0 / self.rate
        nxt = loop.time()
        while True:
            try:
                self.tick()
            except Exception:  # a bug in one snapshot must not end the page
                log.exception("watch: a snapshot failed")
            nxt += step
            nxt = max(nxt, loop.time())  # behind (a busy machine): skip, never burst
            await asyncio.sleep(nxt - loop.time())

    async def _start_ticker(self, app: web.Application) -> None:
        self.tick()
        self._ticker = asyncio.create_task(self._tick_forever())

    async def _close_clients(self, app: web.Application) -> None:
        if self._ticker is not None:
            self._ticker.cancel()
        for client in list(self._clients):
            await client.ws.close()

    # -- the routes ------------------------------------------------------------------

    async def _index(self, request: web.Request) -> web.Response:
        return _file("index.html")

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in _FILES:
            raise web.HTTPNotFound()
        return _file(name)

    async def _state(self, request: web.Request) -> web.Response:
        return web.Response(text=self._latest_text, content_type="application/json")

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        # no per-message deflate: a lab network has the bandwidth, and compressing a large
        # snapshot for every client would cost the CPU the listener needs
        ws = web.WebSocketResponse(heartbeat=10.0, compress=False)
        await ws.prepare(request)
        client = _Client(ws)
        client.offer(self._latest_text)
        self._clients.add(client)
        sender = asyncio.create_task(self._send_loop(client))
        try:
            async for msg in ws:  # the page sends nothing; this notices it leaving
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._clients.discard(client)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sender
        return ws

    async def _send_loop(self, client: _Client) -> None:
        while not client.ws.closed:
            await client.wake.wait()
            client.wake.clear()
            payload, client.latest = client.latest, None
            if payload is None:
                continue
            try:
                await client.ws.send_str(payload)
            except (ConnectionError, RuntimeError):
                return
            client.sent += 1


def _plain(value: Any) -> Any:
    """JSON for numpy scalars that slipped through."""
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"not JSON: {type(value).__name__}")


def _file(name: str) -> web.Response:
    data = resources.files("marabunta.lab.watch").joinpath("static").joinpath(name).read_bytes()
    suffix = name[name.rfind(".") :]
    return web.Response(body=data, content_type=_TYPES[suffix], charset="utf-8")


class Served:
    """A :class:`WatchServer` running on its own thread and event loop (``stop`` ends it)."""

    def __init__(self, server: WatchServer, host: str, port: int) -> None:
        self.server, self.host, self.port = server, host, port
        self._loop = asyncio.new_event_loop()
        self._runner = web.AppRunner(server.app, handle_signals=False, access_log=None)
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="watch-server", daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._runner.setup())
            site = web.TCPSite(self._runner, self.host, self.port)
            self._loop.run_until_complete(site.start())
        except BaseException as err:
            self._error = err
            self._loop.run_until_complete(self._runner.cleanup())
            self._loop.close()
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()
        self._loop.run_until_complete(self._runner.cleanup())
        self._loop.close()

    def start(self) -> Served:
        """Start serving; raise the bind's ``OSError`` (a port in use) here."""
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            raise self._error
        return self

    def stop(self) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"


__all__ = ["DEFAULT_RATE", "Served", "WatchServer"]
