"""The overlay's web server (aiohttp): one page, its static assets, and a WebSocket of view updates.

Routes: ``/`` the page (static/index.html), ``/static/...`` its CSS, JS and the vendored uPlot, ``/ws``
the WebSocket, ``/api/fleet`` the same snapshot as JSON (for scripts and a quick ``curl``).

WebSocket messages (JSON text), server to page:

* ``{"type": "snapshot", "vehicles": [view, ...], "history": {vehicle: [point, ...]}}`` at connect;
* ``{"type": "update", "vehicles": [view, ...], "points": {vehicle: [point, ...]}, "reset": [vehicle, ...],
  "order": [vehicle, ...], "sent_unix_ms": ...}`` after records (the changed vehicles, coalesced within one loop turn) and once a
  second for all vehicles (their age, and the overlay's own stale state, move without records).

A view is :class:`powersvc.overlay.view.VehicleView` as JSON (``dataclasses.asdict``), a point a
:class:`~powersvc.overlay.view.HistoryPoint`. The server runs its own asyncio loop in a thread, so the
Zenoh side (callbacks on Zenoh's threads) and ``powersvc demo`` (its own loop) only call :meth:`notify`.
"""
from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from powersvc.overlay.fleet import Fleet, Ingested

__all__ = ["STATIC_DIR", "TICK_S", "OverlayServer", "OverlayServerError", "fleet_snapshot", "view_json"]

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"
#: Period of the all-vehicles update (ages, the overlay's own staleness), s.
TICK_S = 1.0
#: Time the server thread is given to bind its port before start() gives up, s.
_START_TIMEOUT_S = 10.0


class OverlayServerError(RuntimeError):
    """The server could not start (port in use, address not available)."""


def view_json(view: Any) -> Any:
    """A view (or a history point) as JSON types: dataclasses to objects, tuples to lists. Levels are str enums,
    which ``json`` writes as their value. (``dataclasses.asdict`` does the same with a deep copy, 5x slower.)"""
    if dataclasses.is_dataclass(view):
        return {name: view_json(getattr(view, name)) for name in view.__dataclass_fields__}
    if isinstance(view, (tuple, list)):
        return [view_json(x) for x in view]
    return view


def fleet_snapshot(fleet: Fleet) -> dict[str, Any]:
    views = fleet.views()
    return {"type": "snapshot", "vehicles": [view_json(v) for v in views],
            "history": {v.vehicle: [view_json(p) for p in fleet.history(v.vehicle)] for v in views}}


class OverlayServer:
    """Serves the page for ``fleet`` on ``host:port`` (0: a free port) from a thread of its own."""

    def __init__(self, fleet: Fleet, host: str = "127.0.0.1", port: int = 8080, *, tick_s: float = TICK_S) -> None:
        self.fleet = fleet
        self.host = host
        self.port = port
        self.tick_s = tick_s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner: web.AppRunner | None = None
        self._sockets: set[web.WebSocketResponse] = set()
        self._pending: dict[str, Ingested | None] = {}
        self._points: dict[str, list[dict]] = {}
        self._resets: set[str] = set()
        self._flush_scheduled = False
        self._json_cache: dict[str, tuple[Any, dict[str, Any]]] = {}
        self._stopped = asyncio.Event()
        self._started = threading.Event()
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    # --- app ---------------------------------------------------------------------------------------
    def _app(self) -> web.Application:
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/api/fleet", self._api_fleet)
        app.router.add_static("/static/", STATIC_DIR, show_index=False)
        return app

    async def _index(self, request: web.Request) -> web.FileResponse:
        return web.FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    async def _api_fleet(self, request: web.Request) -> web.Response:
        return web.json_response(fleet_snapshot(self.fleet))

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=20.0)
        await ws.prepare(request)
        await ws.send_str(json.dumps(fleet_snapshot(self.fleet)))
        self._sockets.add(ws)
        try:
            async for msg in ws:  # the page sends nothing; reading keeps the close handshake working
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._sockets.discard(ws)
        return ws

    # --- pushing -------------------------------------------------------------------------------------
    def notify(self, ingested: Ingested) -> None:
        """A record changed a vehicle (any thread)."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(self._queue, ingested)
            except RuntimeError:  # the loop closed between the check and the call: shutting down
                pass

    def _queue(self, ingested: Ingested) -> None:
        self._pending[ingested.vehicle] = ingested
        if ingested.reset:
            self._resets.add(ingested.vehicle)
            self._points[ingested.vehicle] = []
        if ingested.point is not None:
            self._points.setdefault(ingested.vehicle, []).append(view_json(ingested.point))
        if not self._flush_scheduled:
            self._flush_scheduled = True
            self._loop.call_soon(lambda: asyncio.ensure_future(self._flush()))

    async def _flush(self, all_vehicles: bool = False) -> None:
        self._flush_scheduled = False
        changed, points, resets = set(self._pending), self._points, self._resets
        self._pending, self._points, self._resets = {}, {}, set()
        views = self.fleet.views(fresh=all_vehicles)
        msg = {"type": "update", "vehicles": [self._json(v) for v in views if all_vehicles or v.vehicle in changed],
               "points": points, "reset": sorted(resets), "order": [v.vehicle for v in views],
               "sent_unix_ms": time.time() * 1000.0}
        await self._broadcast(json.dumps(msg))

    def _json(self, view) -> dict[str, Any]:
        """A view as JSON, converted once per view object (a view is immutable)."""
        cached = self._json_cache.get(view.vehicle)
        if cached is None or cached[0] is not view:
            cached = self._json_cache[view.vehicle] = (view, view_json(view))
        return cached[1]

    async def _broadcast(self, text: str) -> None:
        for ws in list(self._sockets):
            try:
                await ws.send_str(text)
            except (ConnectionError, RuntimeError) as exc:  # the page went away mid-send
                log.debug("websocket send failed: %s", exc)
                self._sockets.discard(ws)

    async def _ticker(self) -> None:
        while not self._stopped.is_set():
            try:
                await asyncio.wait_for(self._stopped.wait(), self.tick_s)
            except asyncio.TimeoutError:
                if self._sockets:
                    await self._flush(all_vehicles=True)

    # --- lifecycle ---------------------------------------------------------------------------------
    async def _serve(self) -> None:
        self._stopped = asyncio.Event()
        self._runner = web.AppRunner(self._app(), access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        try:
            await site.start()
        except OSError as exc:
            await self._runner.cleanup()
            raise OverlayServerError(f"cannot serve on {self.host}:{self.port}: {exc.strerror or exc}") from exc
        self.port = self._runner.addresses[0][1]
        self._started.set()
        try:
            await self._ticker()
        finally:
            for ws in list(self._sockets):
                await ws.close()
            await self._runner.cleanup()

    def _thread_main(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except BaseException as exc:  # noqa: BLE001 - handed to start() in the caller's thread
            self._error = exc
        finally:
            self._started.set()
            self._loop = None
            loop.close()

    def start(self) -> str:
        """Bind and serve in a background thread; the page's URL. OverlayServerError when it cannot bind."""
        self._thread = threading.Thread(target=self._thread_main, name="powersvc-overlay-http", daemon=True)
        self._thread.start()
        if not self._started.wait(_START_TIMEOUT_S):
            raise OverlayServerError(f"the web server did not start within {_START_TIMEOUT_S:g} s")
        if self._error is not None:
            err = self._error
            self._thread.join(1.0)
            if isinstance(err, OverlayServerError):
                raise err
            raise OverlayServerError(f"the web server failed: {err}") from err
        log.info("overlay: serving %s", self.url)
        return self.url

    def close(self) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(self._stopped.set)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(5.0)
