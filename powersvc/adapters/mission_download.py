"""The MAVLink mission download protocol, advanced without blocking by the source's poll loop:
MISSION_REQUEST_LIST -> MISSION_COUNT -> (MISSION_REQUEST_INT -> MISSION_ITEM_INT)* -> MISSION_ACK,
and the mission item record it yields (also read from logs: ``logs.tlog``, ``logs.dataflash``)."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters.mavlink_decode import mavlink
from powersvc.core import units

__all__ = [
    "MISSION_RETRY_S",
    "MavlinkAddress",
    "MissionDownload",
    "MissionDownloadError",
    "MissionItemRecord",
    "MissionRequest",
]

log = logging.getLogger(__name__)

#: Mission protocol: resend a request after this long without an answer (MAVLink mission
#: protocol default timeout is 1.5 s for items; shorter here since we retry).
MISSION_RETRY_S = 0.5
#: Frames whose x/y are latitude/longitude (MAV_FRAME, common.xml).
_GLOBAL_FRAMES = frozenset(getattr(mavlink, n) for n in (
    "MAV_FRAME_GLOBAL", "MAV_FRAME_GLOBAL_RELATIVE_ALT", "MAV_FRAME_GLOBAL_INT",
    "MAV_FRAME_GLOBAL_RELATIVE_ALT_INT", "MAV_FRAME_GLOBAL_TERRAIN_ALT", "MAV_FRAME_GLOBAL_TERRAIN_ALT_INT")
    if hasattr(mavlink, n))


class MissionDownloadError(RuntimeError):
    """The vehicle did not complete the mission download in time (or refused it)."""


@dataclass(frozen=True, slots=True)
class MissionItemRecord:
    """One mission item. lat/lon NaN for non-global frames (x/y then local, see x_m/y_m)."""

    seq: int
    command: int
    frame: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    params: tuple[float, float, float, float] = (math.nan, math.nan, math.nan, math.nan)
    #: Local-frame x/y in m (MISSION_ITEM_INT: x/y * 1e-4 for local frames), NaN for global frames.
    x_m: float = math.nan
    y_m: float = math.nan

    @classmethod
    def from_message(cls, m) -> "MissionItemRecord":
        """From MISSION_ITEM_INT (x/y int: degE7 global, m*1e4 local) or MISSION_ITEM (float)."""
        is_int = type(m).id == mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT
        glob = m.frame in _GLOBAL_FRAMES
        if glob:
            lat = float(units.degE7_to_deg(m.x)) if is_int else float(m.x)
            lon = float(units.degE7_to_deg(m.y)) if is_int else float(m.y)
            x_m = y_m = math.nan
        else:
            lat = lon = math.nan
            # MISSION_ITEM_INT local frames: "x position in meters * 1e4" (common.xml).
            x_m = m.x * 1e-4 if is_int else float(m.x)
            y_m = m.y * 1e-4 if is_int else float(m.y)
        return cls(seq=int(m.seq), command=int(m.command), frame=int(m.frame), lat_deg=lat, lon_deg=lon,
                   alt_m=float(m.z), params=(float(m.param1), float(m.param2), float(m.param3), float(m.param4)),
                   x_m=x_m, y_m=y_m)


@dataclass(frozen=True, slots=True)
class MissionRequest:
    """Which mission to download from whom, and how long to wait for each answer."""

    sysid: int
    compid: int = md.AUTOPILOT_COMPONENT
    mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION
    #: The download fails when the vehicle has not answered for this long (each answer restarts it).
    timeout_s: float = 10.0


@dataclass(frozen=True, slots=True)
class MavlinkAddress:
    """A MAVLink system and component id; 0 = broadcast (as a sender's own id: not known)."""

    system: int = 0
    component: int = 0


class MissionDownload:
    """One mission download, advanced by the source's poll loop (it never blocks that loop):
    MISSION_REQUEST_LIST -> MISSION_COUNT -> (MISSION_REQUEST_INT -> MISSION_ITEM_INT)* -> MISSION_ACK.
    A request without an answer is re-sent every ``MISSION_RETRY_S``; the download fails when the
    vehicle has not answered for ``timeout_s`` (each answer restarts it, so a long mission on a slow
    radio still completes) or aborts it with a MISSION_ACK. ``finished`` tells when
    ``result()`` has the items (or raises ``MissionDownloadError``)."""

    def __init__(self, send: Callable[[object], None], mav, request: MissionRequest, now: float, *,
                 own: MavlinkAddress = MavlinkAddress()) -> None:
        """``send``: puts a pymavlink message on the link; ``mav``: the codec that encodes it;
        ``own``: our system/component on the link (answers addressed to others are not ours)."""
        self._send, self._mav = send, mav
        self.request = request
        self.sysid, self.compid, self.mission_type = request.sysid, request.compid, request.mission_type
        # Answers addressed to another ground station on the link (its own transfer) are not ours;
        # 0 = broadcast (and "not known" for own ids) is accepted.
        self._own = (own.system, own.component)
        self.timeout_s = request.timeout_s
        self._deadline = now + request.timeout_s
        self._count: int | None = None
        self._items: list[MissionItemRecord] = []
        self._error: str | None = None
        self.finished = False
        self._request(now)

    def _request(self, now: float) -> None:
        if self._count is None:
            msg = self._mav.mission_request_list_encode(self.sysid, self.compid, self.mission_type)
        else:
            msg = self._mav.mission_request_int_encode(self.sysid, self.compid, len(self._items), self.mission_type)
        self._next_send = now + MISSION_RETRY_S
        try:
            self._send(msg)
        except (ConnectionError, OSError) as exc:  # link down for now: the next retry or the timeout decides
            log.debug("vehicle %d: mission request not sent (%s)", self.sysid, exc)

    def _done(self, error: str | None = None) -> None:
        self._error, self.finished = error, True
        if error is None:
            try:
                self._send(self._mav.mission_ack_encode(self.sysid, self.compid, mavlink.MAV_MISSION_ACCEPTED,
                                                        self.mission_type))
            except (ConnectionError, OSError) as exc:  # the items are ours; the vehicle times out on its side
                log.debug("vehicle %d: mission ACK not sent (%s)", self.sysid, exc)

    def on_message(self, msg, now: float) -> None:
        if self.finished or msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != self.compid \
                or getattr(msg, "mission_type", 0) != self.mission_type:
            return
        for target, own in ((getattr(msg, "target_system", 0), self._own[0]),
                            (getattr(msg, "target_component", 0), self._own[1])):
            if target and own and target != own:
                return
        typ = msg.get_type()
        if typ == "MISSION_COUNT" and self._count is None:
            self._deadline = now + self.timeout_s
            self._count = int(msg.count)
            if self._count == 0:
                self._done()
            else:
                self._request(now)
        elif typ == "MISSION_ITEM_INT" and self._count is not None and msg.seq == len(self._items):
            self._deadline = now + self.timeout_s
            self._items.append(MissionItemRecord.from_message(msg))
            if len(self._items) == self._count:
                self._done()
            else:
                self._request(now)
        elif typ == "MISSION_ACK":  # an error answer to the list request too (e.g. MAV_MISSION_UNSUPPORTED)
            self._done(f"vehicle {self.sysid}: download aborted by MISSION_ACK type {msg.type}")

    def cancel(self, reason: str) -> None:
        """End the download now with ``reason`` as its error (no ACK is sent)."""
        if not self.finished:
            self._error, self.finished = reason, True

    def tick(self, now: float) -> None:
        if self.finished:
            return
        if now >= self._deadline:
            self._done(f"vehicle {self.sysid}: no MISSION_COUNT within {self.timeout_s} s" if self._count is None
                       else f"vehicle {self.sysid}: item {len(self._items)}/{self._count} not received within "
                            f"{self.timeout_s} s of the previous answer")
        elif now >= self._next_send:
            self._request(now)

    def result(self) -> list[MissionItemRecord]:
        if not self.finished:
            raise MissionDownloadError(f"vehicle {self.sysid}: download still in progress")
        if self._error is not None:
            raise MissionDownloadError(self._error)
        return list(self._items)
