"""Mission plans: a QGroundControl ``.plan`` file or downloaded mission items -> the predictor's MissionPlan.

``load_qgc_plan(path)`` reads a QGC plan relative to its planned home; ``mission_plan_from_items``
converts source-neutral ``RawItem`` (MISSION_ITEM_INT or QGC SimpleItem) to local NED waypoints
around a ``GeoOrigin`` (home). Items the predictor does not model are skipped and noted.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Protocol, Sequence

from powersvc.core.geo import geodetic_to_ned, ned_to_geodetic
from powersvc.prediction import predictor as pred

__all__ = [
    "CMD_DO_CHANGE_SPEED", "CMD_LAND", "CMD_LOITER_TIME", "CMD_LOITER_TURNS", "CMD_LOITER_UNLIM", "CMD_RTL",
    "CMD_TAKEOFF", "CMD_WAYPOINT", "FRAMES_AMSL", "FRAMES_LOCAL", "FRAMES_REL_ALT", "GeoOrigin", "MissionItemLike",
    "PlanError", "RawItem", "items_from_records", "load_qgc_plan", "mission_plan_from_items",
]

#: MAV_CMD ids (common.xml) the mission conversion understands.
CMD_WAYPOINT, CMD_LOITER_UNLIM, CMD_LOITER_TURNS, CMD_LOITER_TIME = 16, 17, 18, 19
CMD_RTL, CMD_LAND, CMD_TAKEOFF, CMD_DO_CHANGE_SPEED = 20, 21, 22, 178
#: MAV_FRAME ids: relative-altitude and AMSL frames (common.xml).
FRAMES_REL_ALT = frozenset({3, 6})        # GLOBAL_RELATIVE_ALT, GLOBAL_RELATIVE_ALT_INT
FRAMES_AMSL = frozenset({0, 5})           # GLOBAL, GLOBAL_INT
FRAMES_LOCAL = frozenset({1})             # LOCAL_NED


class PlanError(ValueError):
    """A mission plan file is not a usable QGroundControl plan."""


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic position of the local NED origin (home)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float = math.nan

    def to_ned(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        north, east, _ = geodetic_to_ned(lat_deg, lon_deg, 0.0, self.lat_deg, self.lon_deg, 0.0)
        return float(north), float(east)

    @classmethod
    def from_sample(cls, s) -> "GeoOrigin | None":
        """Origin of the sample's local frame from its simultaneous local and global position."""
        lat, lon = s.lat_deg, s.lon_deg
        n, e, d = s.pos_ned_m
        if not all(math.isfinite(x) for x in (lat, lon, n, e)):
            return None
        # The origin is the point whose NED offset to (lat, lon) is (n, e): invert around the sample
        # itself (flat earth: the cosine of the sample's latitude instead of the origin's, < 1 mm apart).
        lat0, lon0, _ = ned_to_geodetic(-n, -e, 0.0, lat, lon, 0.0)
        lat0, lon0 = float(lat0), float(lon0)
        alt0 = s.alt_amsl_m + d if math.isfinite(s.alt_amsl_m) and math.isfinite(d) else math.nan
        return cls(lat0, lon0, alt0)


@dataclass(frozen=True)
class RawItem:
    """One mission item, source-neutral (a MISSION_ITEM_INT or a QGC SimpleItem)."""

    seq: int
    command: int
    frame: int
    params: tuple[float, float, float, float]
    lat_deg: float
    lon_deg: float
    alt_m: float
    x_m: float = math.nan
    y_m: float = math.nan


class MissionItemLike(Protocol):
    """A downloaded mission item (``adapters.live.MissionItemRecord``): lat/lon NaN for local frames,
    whose position is ``x_m``/``y_m``."""

    seq: int
    command: int
    frame: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    params: tuple[float, float, float, float]
    x_m: float
    y_m: float


def items_from_records(records: Iterable[MissionItemLike]) -> list[RawItem]:
    """Downloaded mission items (``MissionItemRecord``) -> RawItem."""
    out = []
    for r in records:
        out.append(RawItem(seq=int(r.seq), command=int(r.command), frame=int(r.frame),
                           params=tuple(float(p) for p in r.params), lat_deg=float(r.lat_deg),
                           lon_deg=float(r.lon_deg), alt_m=float(r.alt_m),
                           x_m=float(r.x_m), y_m=float(r.y_m)))
    return out


def mission_plan_from_items(items: Sequence[RawItem], origin: GeoOrigin | None, *,
                            cruise_speed_m_s: float = pred.DEFAULT_CRUISE_M_S) -> tuple[pred.MissionPlan | None, list[str]]:
    """Mission items -> the engine's MissionPlan (local NED, origin = home). Returns (plan, notes).

    ``None`` when nothing flyable is left (empty mission, or global items without a known origin).
    Items the predictor does not model (DO_* other than change speed, conditions) are skipped and noted.
    """
    notes: list[str] = []
    wps: list[pred.Waypoint] = []
    speed = math.nan
    land_at_end = False
    last_ne = (0.0, 0.0)
    for it in sorted(items, key=lambda i: i.seq):
        cmd = it.command
        if cmd == CMD_DO_CHANGE_SPEED:
            # param2 = speed (m/s), -1 = no change (common.xml MAV_CMD_DO_CHANGE_SPEED)
            if math.isfinite(it.params[1]) and it.params[1] > 0:
                speed = it.params[1]
            continue
        if cmd not in (CMD_WAYPOINT, CMD_LOITER_UNLIM, CMD_LOITER_TURNS, CMD_LOITER_TIME, CMD_RTL, CMD_LAND,
                       CMD_TAKEOFF):
            notes.append(f"item {it.seq}: MAV_CMD {cmd} not modelled, skipped")
            continue
        if cmd == CMD_RTL:
            wps.append(pred.Waypoint((0.0, 0.0, wps[-1].pos_ned_m[2] if wps else 0.0), speed, 0.0))
            land_at_end = True
            break
        # position: lat/lon 0/0 or NaN on takeoff/land means "here" (PX4 semantics)
        if it.frame in FRAMES_LOCAL:
            ne = (it.x_m, it.y_m)
        elif math.isfinite(it.lat_deg) and math.isfinite(it.lon_deg) and not (it.lat_deg == 0 and it.lon_deg == 0):
            if origin is None:
                return None, notes + ["global mission items but the home position is unknown"]
            ne = origin.to_ned(it.lat_deg, it.lon_deg)
        elif cmd in (CMD_TAKEOFF, CMD_LAND):
            ne = last_ne
        else:
            notes.append(f"item {it.seq}: no position, skipped")
            continue
        if it.frame in FRAMES_AMSL:
            if origin is None or not math.isfinite(origin.alt_amsl_m):
                notes.append(f"item {it.seq}: AMSL altitude without a home altitude; taken as relative")
                down = -it.alt_m
            else:
                down = -(it.alt_m - origin.alt_amsl_m)
        elif it.frame in FRAMES_LOCAL:
            down = it.alt_m  # LOCAL_NED z is down
        else:
            down = -it.alt_m
        if cmd == CMD_LAND:
            wps.append(pred.Waypoint((ne[0], ne[1], wps[-1].pos_ned_m[2] if wps else down), speed, 0.0))
            land_at_end = True
            break
        hold = it.params[0] if cmd in (CMD_WAYPOINT, CMD_LOITER_TIME) and math.isfinite(it.params[0]) else 0.0
        wps.append(pred.Waypoint((float(ne[0]), float(ne[1]), float(down)), speed, max(0.0, hold)))
        last_ne = ne
        if cmd == CMD_LOITER_UNLIM:
            notes.append(f"item {it.seq}: loiter unlimited; the plan ends there")
            break
    if not wps:
        return None, notes + ["no flyable items"]
    return pred.MissionPlan(waypoints=tuple(wps), cruise_speed_m_s=cruise_speed_m_s, land_at_end=land_at_end), notes


def _flatten_qgc_items(items: list) -> Iterable[dict]:
    for it in items:
        if not isinstance(it, dict):
            continue
        if it.get("type") == "SimpleItem":
            yield it
            continue
        # ComplexItem (survey, corridor, structure scan): their generated SimpleItems are nested.
        for k, v in it.items():
            if isinstance(v, dict) and isinstance(v.get("Items"), list):
                yield from _flatten_qgc_items(v["Items"])
            elif k == "Items" and isinstance(v, list):
                yield from _flatten_qgc_items(v)


def load_qgc_plan(path: str | Path) -> tuple[pred.MissionPlan | None, list[str]]:
    """A QGroundControl ``.plan`` file (JSON, fileType "Plan") -> MissionPlan relative to its planned home."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PlanError(f"{p}: not a readable JSON plan ({exc})") from exc
    if not isinstance(data, dict) or data.get("fileType") != "Plan" or not isinstance(data.get("mission"), dict):
        raise PlanError(f"{p}: not a QGroundControl plan (fileType 'Plan' with a 'mission')")
    m = data["mission"]
    home = m.get("plannedHomePosition")
    origin = None
    if isinstance(home, list) and len(home) >= 2 and all(isinstance(x, (int, float)) for x in home[:3]):
        origin = GeoOrigin(float(home[0]), float(home[1]), float(home[2]) if len(home) > 2 else math.nan)
    raw: list[RawItem] = []
    for i, it in enumerate(_flatten_qgc_items(m.get("items", []))):
        params = it.get("params", [])
        if not isinstance(params, list) or len(params) != 7:
            raise PlanError(f"{p}: item {i} has no 7 params")
        par = [math.nan if v is None else float(v) for v in params]
        raw.append(RawItem(seq=i, command=int(it.get("command", -1)), frame=int(it.get("frame", 3)),
                           params=(par[0], par[1], par[2], par[3]), lat_deg=par[4], lon_deg=par[5], alt_m=par[6]))
    cruise = m.get("hoverSpeed") or pred.DEFAULT_CRUISE_M_S  # multirotor: QGC's hoverSpeed is the cruise
    return mission_plan_from_items(raw, origin, cruise_speed_m_s=float(cruise))
