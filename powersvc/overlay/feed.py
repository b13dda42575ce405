"""Zenoh into the overlay: ``powersvc/**`` records, ``powersvc/*/alive`` tokens and each vehicle's profile.

The session is the other commands' (``powersvc.adapters.zenoh_out.open_session`` over the same
``ZenohOptions`` from ``-m/-e/-l/-c``), so the overlay joins a router, TLS and access control exactly as
``powersvc listen`` does (deploy/README.md): it only subscribes, queries and watches liveliness, which the
ground's certificate may do.
"""
from __future__ import annotations

import logging
import threading
from typing import Callable

import zenoh

from powersvc.adapters import zenoh_out as zo
from powersvc.config import ZenohOptions
from powersvc.overlay.fleet import Fleet, Ingested

__all__ = ["KEY_EXPR", "OverlayFeed", "PROFILE_QUERY_TIMEOUT_S"]

log = logging.getLogger(__name__)

KEY_EXPR = f"{zo.KEY_ROOT}/**"
#: How long to wait for a vehicle's profile queryable (it answers at once when the service is up).
PROFILE_QUERY_TIMEOUT_S = 2.0


class OverlayFeed:
    """Subscribes on ``session`` (or one opened from ``options``) and fills ``fleet``; ``on_change`` is called
    with what each record changed (on a Zenoh thread)."""

    def __init__(self, fleet: Fleet, on_change: Callable[[Ingested], None], *, options: ZenohOptions | None = None,
                 session: zenoh.Session | None = None) -> None:
        self.fleet = fleet
        self._on_change = on_change
        self._own_session = session is None
        self.session = session if session is not None else zo.open_session(options or ZenohOptions(),
                                                                            need_timestamps=False)
        self._asked: set[str] = set()
        self._lock = threading.Lock()
        self._subs = []
        try:
            self._subs.append(zo.subscribe(self.session, KEY_EXPR, self._on_record))
            self._subs.append(zo.watch_liveliness(self.session, f"{zo.KEY_ROOT}/*/alive", self._on_alive))
        except zenoh.ZError as exc:
            self.close()
            raise zo.ZenohOutputError(f"cannot subscribe to {KEY_EXPR}: {exc}") from exc

    def _on_record(self, r: zo.Received) -> None:
        if r.kind != "put":
            return
        got = self.fleet.ingest(r.key, r.schema, r.record)
        if got is not None:
            self._ask_profile(got.vehicle)
            self._on_change(got)

    def _on_alive(self, key: str, alive: bool) -> None:
        parts = key.split("/")
        if len(parts) == 3 and self.fleet.set_alive(parts[1], alive):
            self._on_change(Ingested(parts[1]))

    def _ask_profile(self, vehicle: str) -> None:
        """Once per vehicle, in a thread of its own (a Zenoh callback must not block on a query)."""
        with self._lock:
            if vehicle in self._asked:
                return
            self._asked.add(vehicle)
        threading.Thread(target=self._query_profile, args=(vehicle,), daemon=True,
                         name=f"overlay-profile-{vehicle}").start()

    def _query_profile(self, vehicle: str) -> None:
        try:
            replies = zo.query(self.session, f"{zo.KEY_ROOT}/{zo.vehicle_chunk(vehicle)}/profile",
                               timeout_s=PROFILE_QUERY_TIMEOUT_S)
        except (zenoh.ZError, ValueError) as exc:
            log.info("overlay: no profile for vehicle %s: %s", vehicle, exc)
            return
        for r in replies:
            rotor = ((r.record or {}).get("profile") or {}).get("rotor") if isinstance(r.record, dict) else None
            speed = rotor.get("max_speed_rad_s") if isinstance(rotor, dict) else None
            if isinstance(speed, (int, float)) and speed > 0:
                self.fleet.set_max_rotor_speed(vehicle, float(speed))
                return

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except zenoh.ZError as exc:  # session already closed
                log.debug("undeclare failed: %s", exc)
        self._subs = []
        if self._own_session:
            try:
                self.session.close()
            except zenoh.ZError as exc:
                log.debug("session close failed: %s", exc)
