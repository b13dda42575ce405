"""MAVLink mission protocol (vehicle side) of the simulator's MAVLink face.

Implements the parts of https://mavlink.io/en/services/mission.html that MAVSDK, QGroundControl and
pymavlink use against PX4: upload (MISSION_COUNT -> MISSION_REQUEST_INT* -> MISSION_ITEM_INT* -> MISSION_ACK),
download (MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT* -> MISSION_ITEM_INT* -> peer MISSION_ACK),
MISSION_CLEAR_ALL, MISSION_SET_CURRENT and MISSION_CURRENT. Only MAV_MISSION_TYPE_MISSION is stored; fence and
rally plans are answered as empty so clients do not wait for a timeout.

Items are converted to :class:`sim.api.MissionItem` in the vehicle's local frame with the one flat-earth
conversion (:mod:`powersvc.core.geo`).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from powersvc.core.geo import geodetic_to_ned, ned_to_geodetic
from sim.api import FlightMode, MissionItem, VehicleSnapshot

log = logging.getLogger(__name__)

#: PX4 mavlink_mission.h: MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT = 250 ms between re-requests.
RETRY_TIMEOUT_S = 0.25
#: PX4 mavlink_mission.h: MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT = 5 s until a transfer is abandoned.
PROTOCOL_TIMEOUT_S = 5.0
#: MISSION_ITEM_INT carries latitude/longitude in 1e-7 degrees (common.xml).
DEG_E7 = 1e7
#: Most items one mission may hold (a bound so a hostile MISSION_COUNT cannot make us allocate gigabytes).
MAX_ITEMS = 2000
#: Default acceptance radius when a waypoint gives none (sim.api.MissionItem default).
DEFAULT_ACCEPTANCE_RADIUS_M = 1.0

FRAMES_AMSL = frozenset({mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT})
FRAMES_REL = frozenset({mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
FRAME_MISSION = mavlink2.MAV_FRAME_MISSION
#: Commands where latitude = longitude = 0 means "here" (PX4 semantics for these items).
_POSITION_OPTIONAL = frozenset({mavlink2.MAV_CMD_NAV_TAKEOFF, mavlink2.MAV_CMD_NAV_LAND,
                                mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH})

def _f(v: float) -> float:
    return float(v)


def item_from_mavlink(msg, home: tuple[float, float, float]) -> MissionItem | int:
    """MISSION_ITEM_INT (or legacy MISSION_ITEM) -> MissionItem, or a MAV_MISSION_RESULT error code."""
    is_int = msg.get_type() == "MISSION_ITEM_INT"
    frame = int(msg.frame)
    command = int(msg.command)
    params = (_f(msg.param1), _f(msg.param2), _f(msg.param3), _f(msg.param4))
    north = east = alt_rel = math.nan
    if frame in FRAMES_AMSL or frame in FRAMES_REL:
        lat = msg.x / DEG_E7 if is_int else _f(msg.x)
        lon = msg.y / DEG_E7 if is_int else _f(msg.y)
        if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
            return mavlink2.MAV_MISSION_INVALID_PARAM5_X
        if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
            return mavlink2.MAV_MISSION_INVALID_PARAM6_Y
        z = _f(msg.z)
        if command in _POSITION_OPTIONAL and lat == 0.0 and lon == 0.0:
            pass  # "at the current position": NaN north/east, the vehicle decides
        else:
            n, e, _ = geodetic_to_ned(lat, lon, home[2], *home)
            north, east = float(n), float(e)
        if command == mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            north = east = math.nan
        elif math.isfinite(z):
            alt_rel = z if frame in FRAMES_REL else z - home[2]
    elif frame != FRAME_MISSION:
        return mavlink2.MAV_MISSION_UNSUPPORTED_FRAME
    hold_s = 0.0
    if command in (mavlink2.MAV_CMD_NAV_WAYPOINT, mavlink2.MAV_CMD_NAV_LOITER_TIME):
        hold_s = params[0] if math.isfinite(params[0]) and params[0] > 0 else 0.0
    acc = DEFAULT_ACCEPTANCE_RADIUS_M
    if command == mavlink2.MAV_CMD_NAV_WAYPOINT and math.isfinite(params[1]) and params[1] > 0:
        acc = params[1]
    speed = math.nan
    if command == mavlink2.MAV_CMD_DO_CHANGE_SPEED and math.isfinite(params[1]) and params[1] > 0:
        speed = params[1]
    return MissionItem(seq=int(msg.seq), command=command, north_m=north, east_m=east, alt_rel_m=alt_rel,
                       hold_s=hold_s, acceptance_radius_m=acc, speed_m_s=speed, params=params, frame=frame,
                       autocontinue=bool(msg.autocontinue))


def _default_params(item: MissionItem) -> tuple[float, float, float, float]:
    """Params for an item built without them (e.g. by a scenario), from its typed fields."""
    if any(p != 0.0 for p in item.params):
        return item.params
    if item.command == mavlink2.MAV_CMD_NAV_WAYPOINT:
        return (item.hold_s, item.acceptance_radius_m, 0.0, math.nan)
    if item.command == mavlink2.MAV_CMD_NAV_LOITER_TIME:
        return (item.hold_s, 0.0, 0.0, math.nan)
    if item.command == mavlink2.MAV_CMD_DO_CHANGE_SPEED:
        return (1.0, item.speed_m_s if math.isfinite(item.speed_m_s) else -1.0, -1.0, 0.0)
    return item.params


def _key(item: MissionItem) -> str:
    # repr() compares NaN fields equal, where == on the dataclass would not.
    return repr(item)


@dataclass
class _Upload:
    link: object
    peer: tuple[int, int]
    count: int
    mission_type: int
    started_s: float
    last_request_s: float
    items: list = field(default_factory=list)


class MissionServer:
    """Vehicle side of the mission protocol for one vehicle.

    ``send(link, msg)`` sends on the link a request came from; ``clock()`` is a monotonic wall clock used
    for retries and timeouts (the peer's timeouts are wall-clock too, whatever the simulation speed).
    """

    def __init__(self, vehicle, mav: mavlink2.MAVLink, send: Callable[[object, object], None],
                 clock: Callable[[], float], home: Callable[[], tuple[float, float, float]]):
        self._vehicle = vehicle
        self._mav = mav
        self._send = send
        self._clock = clock
        self._home = home
        self._upload: _Upload | None = None
        #: Raw (x, y, z) of uploaded items by item, so a download returns exactly what was uploaded.
        self._raw: dict[str, tuple[int, int, float]] = {}
        self.last_reached_seq = -1
        self.uploads_accepted = 0

    # ---- helpers -------------------------------------------------------------------------------
    def _ack(self, link, peer, result: int, mission_type: int) -> None:
        self._send(link, self._mav.mission_ack_encode(peer[0], peer[1], result, mission_type))

    def _request(self, up: _Upload) -> None:
        seq = len(up.items)
        self._send(up.link, self._mav.mission_request_int_encode(up.peer[0], up.peer[1], seq, up.mission_type))
        up.last_request_s = self._clock()

    def mission_current_msg(self, snap: VehicleSnapshot):
        count = snap.mission_count
        if count <= 0:
            state = mavlink2.MISSION_STATE_NO_MISSION
        elif snap.mode == FlightMode.MISSION:
            state = mavlink2.MISSION_STATE_ACTIVE
        elif self.last_reached_seq >= count - 1:
            state = mavlink2.MISSION_STATE_COMPLETE
        elif snap.mission_current > 0 or self.last_reached_seq >= 0:
            state = mavlink2.MISSION_STATE_PAUSED
        else:
            state = mavlink2.MISSION_STATE_NOT_STARTED
        # mission_mode: 1 = in mission mode, 2 = not (common.xml MISSION_CURRENT).
        mode = 1 if snap.mode == FlightMode.MISSION else 2
        return self._mav.mission_current_encode(max(0, min(snap.mission_current, 0xFFFF)),
                                                max(0, min(count, 0xFFFF)), state, mode)

    def item_to_mavlink(self, item: MissionItem, seq: int, current: int, peer: tuple[int, int]):
        raw = self._raw.get(_key(item))
        frame = item.frame
        if raw is not None:
            x, y, z = raw
        elif frame in FRAMES_AMSL or frame in FRAMES_REL:
            home = self._home()
            if math.isfinite(item.north_m) and math.isfinite(item.east_m):
                lat, lon, _ = ned_to_geodetic(item.north_m, item.east_m, 0.0, *home)
                x, y = int(round(float(lat) * DEG_E7)), int(round(float(lon) * DEG_E7))
            else:
                x = y = 0
            z = item.alt_rel_m if frame in FRAMES_REL else item.alt_rel_m + home[2]
        else:
            x, y, z = 0, 0, 0.0
        p = _default_params(item)
        return self._mav.mission_item_int_encode(peer[0], peer[1], seq, frame, item.command, current,
                                                 int(item.autocontinue), p[0], p[1], p[2], p[3], x, y, z,
                                                 mavlink2.MAV_MISSION_TYPE_MISSION)

    # ---- message handling ----------------------------------------------------------------------
    def handle(self, link, msg, snap_fn: Callable[[], VehicleSnapshot]) -> bool:
        """Handle a mission message; False when it is not one."""
        mtype = msg.get_type()
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = int(getattr(msg, "mission_type", 0))
        if mtype == "MISSION_COUNT":
            self._on_count(link, peer, int(msg.count), mission_type)
        elif mtype in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._on_item(link, peer, msg)
        elif mtype == "MISSION_REQUEST_LIST":
            count = len(self._vehicle.mission()) if mission_type == mavlink2.MAV_MISSION_TYPE_MISSION else 0
            self._send(link, self._mav.mission_count_encode(peer[0], peer[1], count, mission_type))
        elif mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._on_request(link, peer, int(msg.seq), mission_type, snap_fn)
        elif mtype == "MISSION_ACK":
            log.debug("mission ACK %d from %s (type %d)", msg.type, peer, mission_type)
        elif mtype == "MISSION_CLEAR_ALL":
            if mission_type in (mavlink2.MAV_MISSION_TYPE_MISSION, mavlink2.MAV_MISSION_TYPE_ALL):
                self._store([])
            self._ack(link, peer, mavlink2.MAV_MISSION_ACCEPTED, mission_type)
        elif mtype == "MISSION_SET_CURRENT":
            result = self._vehicle.set_current_mission_item(int(msg.seq))
            if int(result) != 0:
                log.warning("MISSION_SET_CURRENT %d rejected: %s", msg.seq, result)
            self._send(link, self.mission_current_msg(snap_fn()))
        else:
            return False
        return True

    def _store(self, items: Sequence[MissionItem], raw: dict | None = None) -> None:
        self._vehicle.set_mission(list(items))
        self._raw = raw or {}
        self.last_reached_seq = -1

    def _on_count(self, link, peer, count: int, mission_type: int) -> None:
        if self._upload is not None:
            log.info("mission upload restarted by a new MISSION_COUNT from %s", peer)
            self._upload = None
        if mission_type != mavlink2.MAV_MISSION_TYPE_MISSION:
            # Fence / rally are not simulated: an empty plan is fine, anything else is refused at once.
            result = mavlink2.MAV_MISSION_ACCEPTED if count == 0 else mavlink2.MAV_MISSION_UNSUPPORTED
            self._ack(link, peer, result, mission_type)
            return
        if count == 0:
            self._store([])
            self.uploads_accepted += 1
            self._ack(link, peer, mavlink2.MAV_MISSION_ACCEPTED, mission_type)
            return
        if count < 0 or count > MAX_ITEMS:
            self._ack(link, peer, mavlink2.MAV_MISSION_NO_SPACE, mission_type)
            return
        now = self._clock()
        self._upload = _Upload(link=link, peer=peer, count=count, mission_type=mission_type,
                               started_s=now, last_request_s=now)
        self._request(self._upload)

    def _on_item(self, link, peer, msg) -> None:
        up = self._upload
        if up is None or peer != up.peer:
            log.debug("mission item %d outside an upload from %s: ignored", msg.seq, peer)
            return
        expected = len(up.items)
        if int(msg.seq) != expected:
            # A duplicate or out-of-order item: ask again for the one we need (PX4 does the same).
            self._request(up)
            return
        up.items.append(msg)
        up.started_s = self._clock()  # the protocol timeout runs from the last progress
        if len(up.items) < up.count:
            self._request(up)
            return
        self._upload = None
        home = self._home()
        items, raw = [], {}
        for m in up.items:
            item = item_from_mavlink(m, home)
            if isinstance(item, int):
                log.warning("mission item %d refused: MAV_MISSION_RESULT %d", m.seq, item)
                self._ack(up.link, up.peer, item, up.mission_type)
                return
            items.append(item)
            if m.get_type() == "MISSION_ITEM_INT":
                raw[_key(item)] = (int(m.x), int(m.y), float(m.z))
        self._store(items, raw)
        self.uploads_accepted += 1
        self._ack(up.link, up.peer, mavlink2.MAV_MISSION_ACCEPTED, up.mission_type)

    def _on_request(self, link, peer, seq: int, mission_type: int, snap_fn) -> None:
        if mission_type != mavlink2.MAV_MISSION_TYPE_MISSION:
            self._ack(link, peer, mavlink2.MAV_MISSION_INVALID_SEQUENCE, mission_type)
            return
        items = self._vehicle.mission()
        if not 0 <= seq < len(items):
            self._ack(link, peer, mavlink2.MAV_MISSION_INVALID_SEQUENCE, mission_type)
            return
        current = 1 if seq == snap_fn().mission_current else 0
        self._send(link, self.item_to_mavlink(items[seq], seq, current, peer))

    def poll(self) -> None:
        """Re-request a missing item after RETRY_TIMEOUT_S; give up after PROTOCOL_TIMEOUT_S without progress."""
        up = self._upload
        if up is None:
            return
        now = self._clock()
        if now - up.started_s > PROTOCOL_TIMEOUT_S:
            log.warning("mission upload from %s timed out at item %d of %d", up.peer, len(up.items), up.count)
            self._ack(up.link, up.peer, mavlink2.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
            self._upload = None
        elif now - up.last_request_s > RETRY_TIMEOUT_S:
            self._request(up)

    @property
    def upload_in_progress(self) -> bool:
        return self._upload is not None


__all__ = [
    "RETRY_TIMEOUT_S", "PROTOCOL_TIMEOUT_S", "DEG_E7", "MAX_ITEMS", "DEFAULT_ACCEPTANCE_RADIUS_M", "FRAMES_AMSL",
    "FRAMES_REL", "FRAME_MISSION", "item_from_mavlink", "MissionServer"
]
