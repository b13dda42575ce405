"""Starting and stopping the overlay: the store, the web server, the Zenoh feed (``powersvc overlay`` and
``powersvc demo``)."""
from __future__ import annotations

import logging

from powersvc.config import ZenohOptions
from powersvc.overlay.feed import OverlayFeed
from powersvc.overlay.fleet import Fleet
from powersvc.overlay.server import OverlayServer, OverlayServerError
from powersvc.overlay.view import OVERLAY_STALE_AFTER_S

__all__ = ["DEFAULT_BIND", "DEFAULT_PORT", "Overlay", "demo_overlay", "start_overlay"]

log = logging.getLogger(__name__)

#: The page's port and address: loopback unless told otherwise (a field laptop's page is for its user).
DEFAULT_PORT = 8080
DEFAULT_BIND = "127.0.0.1"


class Overlay:
    """The running overlay: the store, the web server and the Zenoh feed; :meth:`close` stops all."""

    def __init__(self, fleet: Fleet, server: OverlayServer, feed: OverlayFeed) -> None:
        self.fleet = fleet
        self.server = server
        self.feed = feed

    @property
    def url(self) -> str:
        return self.server.url

    def close(self) -> None:
        self.feed.close()
        self.server.close()


def start_overlay(options: ZenohOptions | None, *, bind: str = DEFAULT_BIND, port: int = DEFAULT_PORT,
                  stale_after_s: float = OVERLAY_STALE_AFTER_S, session=None) -> Overlay:
    """Start the web server, then subscribe (on ``session``, or one opened from ``options``). Raises
    OverlayServerError (the port) or ZenohOutputError (the session)."""
    fleet = Fleet(stale_after_s=stale_after_s)
    server = OverlayServer(fleet, bind, port)
    server.start()
    try:
        feed = OverlayFeed(fleet, server.notify, options=options, session=session)
    except BaseException:
        server.close()
        raise
    return Overlay(fleet, server, feed)


def demo_overlay(session, port: int = DEFAULT_PORT) -> Overlay:
    """The overlay of ``powersvc demo``, on the demo's own Zenoh session: on ``port``, or on a free port when
    that one is taken (a demo must not fail because something else serves on 8080)."""
    try:
        return start_overlay(None, port=port, session=session)
    except OverlayServerError as exc:
        log.info("overlay: port %d not available (%s): serving on a free port", port, exc)
        return start_overlay(None, port=0, session=session)
