"""The online service and the log replay: sources -> one engine per vehicle -> publishers.

``Service(config)`` owns the MAVLink source (``LiveSource``), one ``VehicleEngine`` per vehicle id
(several vehicles on one link, by system id), and the outputs (Zenoh, MAVLink companion). Its loop::

    while running:
        samples = source.poll(timeout)            # reconnecting is the source's job
        engine[vehicle].update_many(its samples)  # per vehicle, in order (rotor model vectorised)
        for each vehicle whose record is due (every 1/rate_hz s of wall clock):
            right after its next message:         # the record reflects it and goes out at once
                prediction = engine.prediction_from_run()
                publisher.publish(prediction)     # Zenoh, MAVLink; power and state too
        if the link is idle: engine.refresh()     # the forward model, for the record due next

Latency: the forward model (sigma points through the battery model, milliseconds) runs in idle
time shortly before a record is due (``REFRESH_LEAD_INTERVALS`` telemetry intervals ahead), so a
due record costs only the cheap part after its message. Its time figures then come from the state
one or two messages earlier (``predicted_from_t_s`` in the record). When no idle run happened since
the previous record (irregular telemetry, a saturated loop), the record runs the model itself first.

Stale: a vehicle whose telemetry stopped for ``stale_after_s`` keeps being published with
``stale = true`` (the last numbers, flagged), so a display can show "no data" instead of freezing.
Shutdown: SIGINT/SIGTERM set a flag; the loop exits, saves the pack states, undeclares the
liveliness tokens and closes the Zenoh session and the link.

Pack state (docs/service.md "Pack state across restarts"): each vehicle's learned battery state is
saved every ``PACK_STATE_SAVE_INTERVAL_S`` (state directory and Zenoh ``pack_state``), on eviction
and at shutdown, and offered to the engine of a vehicle when it first appears (newest of disk and
Zenoh); the engine decides with the telemetry what it restores.

Mission: from ``--plan FILE`` (QGroundControl ``.plan``) for every vehicle, or downloaded from each
vehicle over the MAVLink mission protocol when it first appears and whenever its MISSION_CURRENT
``total`` (the item count) changes.

``replay_log(...)`` drives the same engine from a flight log, faster than real time.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from powersvc.config import ServiceConfig
from powersvc.core import units
from powersvc.core.geo import geodetic_to_ned, ned_to_geodetic
from powersvc.core.limits import DropCounter
from powersvc.prediction import predictor as pred
from powersvc.prediction.record import Prediction

log = logging.getLogger(__name__)

#: MAV_CMD ids (common.xml) the mission conversion understands.
CMD_WAYPOINT, CMD_LOITER_UNLIM, CMD_LOITER_TURNS, CMD_LOITER_TIME = 16, 17, 18, 19
CMD_RTL, CMD_LAND, CMD_TAKEOFF, CMD_DO_CHANGE_SPEED = 20, 21, 22, 178
#: MAV_FRAME ids: relative-altitude and AMSL frames (common.xml).
FRAMES_REL_ALT = frozenset({3, 6})        # GLOBAL_RELATIVE_ALT, GLOBAL_RELATIVE_ALT_INT
FRAMES_AMSL = frozenset({0, 5})           # GLOBAL, GLOBAL_INT
FRAMES_LOCAL = frozenset({1})             # LOCAL_NED
#: Mission download: how long one attempt may take, and the wait before retrying a failed one (s).
MISSION_TIMEOUT_S = 5.0
MISSION_RETRY_S = 10.0
#: Largest gap between two samples the replay energy integral bridges (s); longer gaps are reported.
ENERGY_MAX_GAP_S = 2.0
#: A due record waits at most this long (s, wall clock; and at most half the publish period) for the
#: vehicle's next message, so that it reflects that message and goes out right after it. Telemetry
#: quieter than that (a gap, a stale vehicle) gets its record anyway, from the last state.
PUBLISH_WAIT_MAX_S = 0.25
#: The forward model of a vehicle runs when the link is idle within this many telemetry intervals
#: before its record is due: two, so that jitter of the arrival times still leaves one message in
#: the window, and the figures come from the state one or two messages before the record's.
REFRESH_LEAD_INTERVALS = 2.0
#: Arrivals closer than this (s) belong to one telemetry burst (an autopilot sends a stream group
#: back to back, within about a millisecond) and do not count as a telemetry interval.
BURST_S = 0.005
#: Smoothing factor of the per-vehicle telemetry interval estimate (exponential moving average).
INTERVAL_EWMA_ALPHA = 0.1
#: Wall-clock interval between two saves of a vehicle's pack state (disk and Zenoh ``pack_state``), s.
#: What a crash loses is bridged on restart (the autopilot's charge counter covers the SoC); the learned
#: capacity and R0 move by far less than their sigma in 15 s (battery_ekf random walks). ~2 KB per
#: save: 4 per minute is no load on an SD card or a radio link.
PACK_STATE_SAVE_INTERVAL_S = 15.0
#: Longest single wait for input in the loop (s): bounds how late the stop flag, heartbeats and
#: mission-download timers are looked at.
POLL_MAX_S = 0.05
#: How often the loop looks for vehicles silent for ``evict_after_s`` (s): eviction is late by at
#: most this, against a silence of a minute by default.
EVICT_CHECK_S = 1.0


class ServiceError(RuntimeError):
    """The service cannot start (link or Zenoh cannot be opened, profile or plan invalid)."""


class PlanError(ValueError):
    """A mission plan file is not a usable QGroundControl plan."""


# ================================================================================================
# Mission conversion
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


def items_from_records(records: Iterable[Any]) -> list[RawItem]:
    """LiveSource/LogSource MissionItemRecord -> RawItem."""
    out = []
    for r in records:
        out.append(RawItem(seq=int(r.seq), command=int(r.command), frame=int(r.frame),
                           params=tuple(float(p) for p in r.params), lat_deg=float(r.lat_deg),
                           lon_deg=float(r.lon_deg), alt_m=float(r.alt_m),
                           x_m=float(getattr(r, "x_m", math.nan)), y_m=float(getattr(r, "y_m", math.nan))))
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


# ================================================================================================
# Outputs
class JsonlWriter:
    """Prediction records, one JSON object per line (the replay ``--out`` file)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._f = open(self.path, "w", encoding="utf-8")
        self.n_written = 0

    def publish(self, prediction: Prediction) -> None:
        self._f.write(json.dumps(prediction.to_json(), separators=(",", ":"), allow_nan=False) + "\n")
        self.n_written += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


@dataclass
class _Vehicle:
    vehicle: str
    engine: Any
    outputs: list = field(default_factory=list)     # objects with .publish(prediction)
    zenoh: Any = None                               # VehiclePublisher (also power/state)
    mission_total: int | None = None                # MISSION_CURRENT.total the last download answers
    mission_loaded_total: int | None = None
    next_mission_try: float = 0.0
    mission_download: Any = None                    # a live MissionDownload in progress
    mission_failures: int = 0                       # failed downloads in a row
    origin: GeoOrigin | None = None
    n_published: int = 0
    next_publish: float = 0.0                       # wall clock the next record is due at
    published_gen: int = -1                         # engine state generation of the last record
    last_rx: float = math.nan                       # wall clock of the last poll that brought samples
    interval_s: float = math.nan                    # telemetry interval (EWMA, bursts merged)
    n_idle_runs: int = 0                            # forward-model runs in idle time ...
    n_inline_runs: int = 0                          # ... and on the publish path (none idle since the last)
    next_pack_save: float = 0.0                     # wall clock the pack state is saved next at

    def note_arrival(self, now: float) -> None:
        if math.isfinite(self.last_rx):
            gap = now - self.last_rx
            if gap >= BURST_S:
                self.interval_s = gap if not math.isfinite(self.interval_s) else \
                    self.interval_s + INTERVAL_EWMA_ALPHA * (gap - self.interval_s)
        self.last_rx = now

    def run_is_current(self) -> bool:
        """A forward-model run made since the last record, or on the newest state."""
        e = self.engine
        g = e.run_gen
        return g >= 0 and (g == e.state_gen or (g > self.published_gen and e.run_t_s < e.t_s))


class Service:
    """The online service (see module docstring). ``run()`` blocks until ``stop()`` or a signal."""

    def __init__(self, config: ServiceConfig, *, source: Any = None, zenoh_output: Any = None,
                 profile: Any = None, engine_factory: Callable[..., Any] | None = None,
                 clock: Callable[[], float] = time.monotonic, quota_scale: float = 1.0) -> None:
        """``quota_scale``: the link's per-source quota times this (``LiveSource``): the demo's
        simulator, sped up N times, sends N times a vehicle's telemetry."""
        from powersvc.core.profile import load_profile

        if config.profile is None and profile is None:
            raise ServiceError("no profile: give --profile NAME (or 'profile' in the --service-config file)")
        self.config = config
        self.profile = profile if profile is not None else load_profile(config.profile)
        self._clock = clock
        self._stop = threading.Event()
        self.vehicles: dict[str, _Vehicle] = {}
        self.plan: pred.MissionPlan | None = None
        if config.plan:
            plan, notes = load_qgc_plan(config.plan)
            for n in notes:
                log.info("plan %s: %s", config.plan, n)
            if plan is None:
                raise ServiceError(f"plan {config.plan}: nothing flyable ({'; '.join(notes)})")
            self.plan = plan
        if engine_factory is None:
            from powersvc.engine import VehicleEngine

            engine_factory = VehicleEngine
        self._engine_factory = engine_factory
        self._own_source = source is None
        if source is None:
            from powersvc.adapters.live import LiveSource
            from powersvc.adapters.mavlink_signing import read_signing_key

            try:
                key = read_signing_key(config.signing_key_file) if config.signing_key_file else None
            except (OSError, ValueError) as exc:
                raise ServiceError(f"signing key: {exc}") from exc
            try:
                source = LiveSource(config.mavlink, source_system=config.source_system, dialect=config.dialect,
                                    stale_after_s=config.stale_after_s, reconnect=True,
                                    max_vehicles=config.max_vehicles, evict_after_s=config.evict_after_s,
                                    allow_sysids=config.allow_sysids, signing_key=key, quota_scale=quota_scale)
            except (OSError, ValueError) as exc:
                # pyserial's SerialException is an OSError: a missing device is one line too
                raise ServiceError(f"cannot open MAVLink link {config.mavlink!r}: {exc}") from exc
        self.source = source
        self._own_zenoh = zenoh_output is None and config.zenoh_enabled
        if zenoh_output is None and config.zenoh_enabled:
            from powersvc.adapters.zenoh_out import ZenohOutput, ZenohOutputError

            try:
                zenoh_output = ZenohOutput(config.zenoh)
            except ZenohOutputError as exc:
                self._close_source()
                raise ServiceError(str(exc)) from exc
        self.zenoh = zenoh_output
        self.companion = None
        if config.mavlink_out and hasattr(source, "conn"):
            from powersvc.adapters.mavlink_out import CompanionOutputs

            self.companion = CompanionOutputs(self._write_link, clock=clock, signing=getattr(source, "signing", None))
        self._hooked_conn = None
        self._mission_totals: dict[str, int] = {}
        self._unix_clock: Callable[[], float] = time.time  # stamps and ages of saved pack states
        self.state_store, self.pack_feed = self._open_pack_state(config)
        self.n_samples = 0
        self.n_ticks = 0
        #: Vehicles evicted after a silence of ``evict_after_s`` (each published once as gone).
        self.n_evicted = 0
        self._next_evict_check = self._clock() + EVICT_CHECK_S
        #: Samples of vehicles beyond ``max_vehicles`` (a source that does not bound them itself).
        self.drops = DropCounter("service")

    # ------------------------------------------------------------------ link helpers
    def _write_link(self, buf: bytes) -> None:
        conn = getattr(self.source, "conn", None)
        if conn is None:
            raise ConnectionError("link down")
        conn.write(buf)

    def _install_mission_hook(self) -> None:
        """Watch MISSION_CURRENT.total on the live connection (re-installed after a reconnect)."""
        conn = getattr(self.source, "conn", None)
        if conn is None or conn is self._hooked_conn or not hasattr(conn, "message_hooks"):
            return

        def hook(_conn, msg) -> None:
            if msg.get_type() == "MISSION_CURRENT" and msg.get_srcComponent() == 1:
                total = getattr(msg, "total", None)
                # common.xml: 0 = not supported (also a message without the extension), UINT16_MAX = no
                # mission. Only its changes matter: ArduPilot leaves home out of it, PX4 does not.
                if total:
                    self._mission_totals[str(msg.get_srcSystem())] = int(total)

        conn.message_hooks.append(hook)
        self._hooked_conn = conn

    def _close_source(self) -> None:
        if self._own_source and hasattr(self.source, "close"):
            self.source.close()

    # ------------------------------------------------------------------ vehicles
    def vehicle(self, vehicle: str) -> _Vehicle:
        v = self.vehicles.get(vehicle)
        if v is None:
            eng = self._engine_factory(self.profile, vehicle=vehicle,
                                       capacity_configured=self.config.capacity_configured, config=self.config)
            if self.plan is not None:
                eng.set_mission(self.plan)
            v = self.vehicles[vehicle] = _Vehicle(vehicle, eng, next_publish=self._clock())  # first record at once
            if self.zenoh is not None:
                v.zenoh = self.zenoh.for_vehicle(vehicle, profile=self.profile)
                v.outputs.append(v.zenoh)
            if self.companion is not None:
                comp = self.companion.for_vehicle(vehicle)
                if comp is not None:
                    v.outputs.append(comp)
            log.info("vehicle %s: engine started (profile %s)", vehicle, self.profile.name)
            self._offer_pack_state(v)
        return v

    # ------------------------------------------------------------------ pack state across restarts
    def _open_pack_state(self, config: ServiceConfig) -> tuple[Any, Any]:
        """The state store (``--state-dir``) and, with Zenoh, the feed of other instances' pack states.
        Without a state directory neither (``--no-state``); the pack state is still published on Zenoh."""
        if config.state_dir is None:
            return None, None
        from powersvc.adapters.state_store import StateStore, StateStoreError

        try:
            store = StateStore(config.state_dir)
        except StateStoreError as exc:
            log.warning("pack state not kept on disk: %s", exc)
            store = None
        feed = self.zenoh.pack_state_feed() if hasattr(self.zenoh, "pack_state_feed") else None
        return store, feed

    def _offer_pack_state(self, v: _Vehicle) -> None:
        """Give a new vehicle's engine the newest saved pack state (disk or another instance on Zenoh);
        the engine decides with the telemetry what it restores."""
        v.next_pack_save = self._clock() + PACK_STATE_SAVE_INTERVAL_S
        if not hasattr(v.engine, "offer_pack_state") or (self.state_store is None and self.pack_feed is None):
            return
        from powersvc.estimation.pack_state import PackState, PackStateError, newest

        states = self.state_store.load(v.vehicle) if self.state_store is not None else []
        rec = self.pack_feed.latest(v.vehicle) if self.pack_feed is not None else None
        if rec is not None:
            try:
                states.append(PackState.from_json(rec))
            except PackStateError as exc:
                log.warning("vehicle %s: pack state from Zenoh ignored: %s", v.vehicle, exc)
        best = newest(states)
        if best is not None:
            v.engine.offer_pack_state(best, age_s=self._unix_clock() - best.saved_unix_s)

    def save_pack_state(self, v: _Vehicle) -> None:
        """Save the vehicle's pack state now: to disk (background write) and on Zenoh. Called every
        ``PACK_STATE_SAVE_INTERVAL_S`` and at ``close()``; a vehicle that is dropped (evicted) must be
        saved with it first, so that it is restored when it comes back."""
        export = getattr(v.engine, "export_pack_state", None)
        state = export(unix_s=self._unix_clock()) if export is not None else None
        if state is None:
            return
        if self.state_store is not None:
            self.state_store.save_later(state)
        publish = getattr(v.zenoh, "publish_pack_state", None)  # (a test's stand-in publisher may lack it)
        if publish is not None:
            publish(state.to_json())

    def _save_pack_states_due(self, now: float) -> None:
        for v in self.vehicles.values():
            if now >= v.next_pack_save:
                v.next_pack_save = now + PACK_STATE_SAVE_INTERVAL_S
                self.save_pack_state(v)

    def _maybe_download_mission(self, v: _Vehicle, now: float) -> None:
        """Start, or collect, the vehicle's mission download (it runs inside the source's poll: the
        loop never waits for the vehicle)."""
        if self.plan is not None or not hasattr(self.source, "start_mission_download"):
            return
        from powersvc.adapters.live import MissionDownloadError

        dl = v.mission_download
        if dl is not None:
            if not dl.finished:
                return
            v.mission_download = None
            try:
                records = dl.result()
            except MissionDownloadError as exc:
                v.mission_failures += 1
                # said once; a vehicle without the mission protocol would otherwise log it every 15 s
                (log.warning if v.mission_failures == 1 else log.debug)(
                    "vehicle %s: mission download failed (%s); retrying every %.0f s", v.vehicle, exc, MISSION_RETRY_S)
                v.next_mission_try = now + MISSION_RETRY_S
                return
            v.mission_failures = 0
            self._set_downloaded_mission(v, records, now)
            return
        total = self._mission_totals.get(v.vehicle)
        first = v.mission_loaded_total is None
        if v.mission_total is None and not first:
            v.mission_total = total  # the first total seen after a download that started without one
        changed = total is not None and total != v.mission_total
        if not (first or changed) or now < v.next_mission_try:
            return
        try:
            sysid = int(v.vehicle)
        except ValueError:
            return
        try:
            v.mission_download = self.source.start_mission_download(sysid, timeout_s=MISSION_TIMEOUT_S)
            v.mission_total = total  # the total this download answers: a later change starts another
        except (ConnectionError, OSError) as exc:
            log.warning("vehicle %s: mission download not started (%s); retry in %.0f s", v.vehicle, exc,
                        MISSION_RETRY_S)
            v.next_mission_try = now + MISSION_RETRY_S

    def _set_downloaded_mission(self, v: _Vehicle, records: list, now: float) -> None:
        plan, notes = mission_plan_from_items(items_from_records(records), v.origin,
                                              cruise_speed_m_s=self.config_cruise())
        if plan is None and records and v.origin is None:
            # global items before the first position fix: try again once the origin is known
            v.next_mission_try = now + 1.0
            return
        v.mission_loaded_total = len(records)
        v.engine.set_mission(plan)
        log.info("vehicle %s: mission of %d items downloaded -> %s%s", v.vehicle, len(records),
                 f"{len(plan.waypoints)} waypoints" if plan else "no plan",
                 f" ({'; '.join(notes)})" if notes else "")

    def config_cruise(self) -> float:
        return pred.DEFAULT_CRUISE_M_S

    # ------------------------------------------------------------------ loop
    def step(self, timeout_s: float = 0.05) -> int:
        """One loop iteration: poll, update engines, publish what is due, then (link idle) run the
        forward model of the vehicle whose record is due next. Returns samples consumed."""
        self._install_mission_hook()
        samples = self.source.poll(timeout_s)
        now = self._clock()
        by_vehicle: dict[str, list] = {}
        for s in samples:
            by_vehicle.setdefault(s.vehicle, []).append(s)
        for vid, block in by_vehicle.items():
            if vid not in self.vehicles and len(self.vehicles) >= self.config.max_vehicles:
                self.drops.drop("max_vehicles", f"vehicle {vid}: {self.config.max_vehicles} served already")
                continue
            v = self.vehicle(vid)
            if v.origin is None:
                v.origin = GeoOrigin.from_sample(block[0])
            v.engine.update_many(block)  # one vectorised model call for what arrived since the last poll
            v.note_arrival(now)
        self.n_samples += len(samples)
        period = self.config.period_s
        wait = min(PUBLISH_WAIT_MAX_S, 0.5 * period)
        stale = getattr(self.source, "stale", None)
        published = False
        for v in list(self.vehicles.values()):
            if now < v.next_publish:
                continue
            # Due: right after a message of this vehicle, at the end of the wait, or at once when no message
            # can come within the wait (the next one is expected later, or the vehicle is stale).
            if (v.vehicle in by_vehicle or now >= v.next_publish + wait
                    or (math.isfinite(v.interval_s) and v.last_rx + v.interval_s > v.next_publish + wait)
                    or (stale is not None and stale(v.vehicle))):
                # Scheduled from the previous deadline (no drift); after a long stall restart from now.
                v.next_publish = max(v.next_publish + period, now)
                self.publish(v)
                published = True
        if published:
            self.n_ticks += 1
        elif self.companion is not None:
            self.companion.tick()
        now = self._clock()
        self._save_pack_states_due(now)
        for v in list(self.vehicles.values()):
            self._maybe_download_mission(v, now)
        self._evict_silent(now)
        self._refresh_when_idle(now)
        return len(samples)

    # ------------------------------------------------------------------ eviction
    def _evict_silent(self, now: float) -> None:
        """Evict the vehicles silent for ``evict_after_s`` (looked at every ``EVICT_CHECK_S``). The
        live source decides what is silent (any accepted message of the system id counts, and it
        frees the id's slot); another source: no samples for that long."""
        if now < self._next_evict_check:
            return
        self._next_evict_check = now + EVICT_CHECK_S
        expire = getattr(self.source, "expire", None)
        if expire is not None:
            silent = [str(sysid) for sysid in expire()]
        else:
            silent = [vid for vid, v in self.vehicles.items()
                      if math.isfinite(v.last_rx) and now - v.last_rx > self.config.evict_after_s]
        for vid in silent:
            v = self.vehicles.get(vid)
            if v is not None:
                self._evict(v, f"no telemetry for {self.config.evict_after_s:g} s")

    def _evict(self, v: _Vehicle, reason: str) -> None:
        """The one place a vehicle leaves the running service: published once as gone (a record with
        the flag ``gone`` and every figure null), its liveliness token undeclared, its engine, outputs
        and mission state dropped. A later message of the same id starts a new vehicle."""
        self.save_pack_state(v)  # first, while its publisher is there: restored if it comes back
        self.vehicles.pop(v.vehicle, None)
        self._mission_totals.pop(v.vehicle, None)
        if v.mission_download is not None:
            v.mission_download.cancel(f"vehicle {v.vehicle}: evicted")
        if v.zenoh is not None:
            v.zenoh.publish_gone(getattr(v.engine, "t_s", math.nan), reason)
            drop = getattr(self.zenoh, "drop_vehicle", None)
            if drop is not None:
                drop(v.vehicle)
            else:
                v.zenoh.close()
        if self.companion is not None:
            self.companion.vehicles.pop(v.vehicle, None)  # its companion HEARTBEAT stops too
        forget = getattr(self.source, "forget", None)
        if forget is not None:
            try:
                forget(int(v.vehicle))
            except ValueError:
                pass  # not a system id: nothing kept for it by the link
        self.n_evicted += 1
        log.info("vehicle %s: evicted (%s), %d records published", v.vehicle, reason, v.n_published)

    def poll_timeout_s(self) -> float:
        """How long the next poll may wait: at most ``POLL_MAX_S``, and no later than the next moment a
        record could be due without a message (its deadline, or the end of its wait)."""
        now = self._clock()
        wait = min(PUBLISH_WAIT_MAX_S, 0.5 * self.config.period_s)
        t = POLL_MAX_S
        for v in self.vehicles.values():
            at = v.next_publish if now < v.next_publish else v.next_publish + wait
            t = min(t, at - now)
        return max(0.0, t)

    def _refresh_when_idle(self, now: float) -> None:
        """Run one vehicle's forward model, if the link is idle and a record is due soon."""
        pending = getattr(self.source, "pending", None)
        if pending is not None and pending():
            return
        period = self.config.period_s
        due = []
        for v in self.vehicles.values():
            lead = min(REFRESH_LEAD_INTERVALS * v.interval_s, 0.5 * period) if math.isfinite(v.interval_s) else 0.0
            if now >= v.next_publish - lead and not v.run_is_current():
                due.append(v)
        if due:
            v = min(due, key=lambda x: x.next_publish)
            if now < v.next_publish and any(now >= w.next_publish for w in self.vehicles.values()):
                # Another vehicle's record is due and waits for its message: a run now would hold that
                # message up. This one's record is not due yet: its run can come after.
                return
            v.engine.refresh()
            v.n_idle_runs += 1

    def publish(self, v: _Vehicle) -> None:
        """Publish one record of vehicle ``v`` (and its power and state) now."""
        if not v.run_is_current():
            v.engine.refresh()
            v.n_inline_runs += 1
        p = v.engine.prediction_from_run()
        if not p.stale and hasattr(self.source, "stale") and self.source.stale(v.vehicle):
            p = dataclasses.replace(p, stale=True)  # the record adds the "stale" flag (Prediction.__post_init__)
        for out in v.outputs:
            out.publish(p)
        if v.zenoh is not None:
            v.zenoh.publish_power(v.engine.power())
            v.zenoh.publish_state(self._state_record(v))
        v.published_gen = v.engine.state_gen
        v.n_published += 1

    def _state_record(self, v: _Vehicle) -> dict:
        """The engine's state record, its ``drops`` completed with what the MAVLink decoder refused
        from this vehicle (by message and reason) before any sample was made."""
        st = v.engine.state()
        dec = getattr(self.source, "decoder", None)
        a = dec.assemblers.get(int(v.vehicle)) if dec is not None and v.vehicle.isdigit() else None
        if a is not None and a.drop_counts and isinstance(st.get("drops"), dict):
            st["drops"] = {**a.drop_counts, **st["drops"]}
        return st

    def publish_all(self) -> None:
        """Publish a record of every vehicle now (whatever is due)."""
        self.n_ticks += 1
        for v in self.vehicles.values():
            self.publish(v)

    def run(self, *, install_signals: bool = True, max_s: float | None = None) -> int:
        """Run until stop(), SIGINT/SIGTERM, or ``max_s`` seconds. Returns 0."""
        old = {}
        if install_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda *_: self.stop())
        t_end = None if max_s is None else self._clock() + max_s
        freeze_startup_heap()
        log.info("service running: link %s, %.3g Hz, zenoh %s", self.config.mavlink, self.config.rate_hz,
                 "on" if self.zenoh is not None else "off")
        try:
            while not self._stop.is_set():
                self.step(self.poll_timeout_s())
                if t_end is not None and self._clock() >= t_end:
                    break
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)
            self.close()
        return 0

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        """Save the pack states, undeclare liveliness tokens and publishers, close Zenoh (if ours) and the link."""
        for v in self.vehicles.values():
            self.save_pack_state(v)
        if self.state_store is not None:
            self.state_store.close()
        if self.pack_feed is not None:
            self.pack_feed.close()
            self.pack_feed = None
        if self.zenoh is not None:
            if self._own_zenoh:
                self.zenoh.close()
            else:
                for v in self.vehicles.values():
                    if v.zenoh is not None:
                        v.zenoh.close()
        self._close_source()
        log.info("service stopped: %d samples, %d publish ticks", self.n_samples, self.n_ticks)


# ================================================================================================
# Replay
@dataclass
class ReplaySummary:
    path: str
    fmt: str
    n_samples: int = 0
    n_predictions: int = 0
    vehicles: list[str] = field(default_factory=list)
    duration_s: float = math.nan
    #: Energy drawn according to the log's own voltage x current (trapezoid), Wh; NaN when unusable.
    energy_used_wh: float = math.nan
    energy_note: str = ""
    #: The autopilot's own charge counter at the end, Ah (NaN if the log has none).
    consumed_ah_log: float = math.nan
    final: dict[str, Any] = field(default_factory=dict)    # vehicle -> last prediction record
    lacks: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    n_errors: int = 0
    #: The first read errors (where reading skipped or stopped, and why), at most MAX_LISTED_ERRORS.
    errors: list[str] = field(default_factory=list)
    #: Bytes the reader skipped to resynchronise past corruption.
    skipped_bytes: int = 0
    #: Values and rows refused by the reader's range and time checks, by reason.
    dropped: dict[str, int] = field(default_factory=dict)
    wall_s: float = math.nan
    #: Processes used: 1, or 1 + the prediction workers (``--jobs``).
    jobs: int = 1

    @property
    def usable(self) -> bool:
        return self.n_samples > 0 and self.n_predictions > 0

    def lines(self) -> list[str]:
        def f(x, fmt="{:.1f}"):
            return "unknown" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)

        out = [f"log: {self.path} ({self.fmt}), {self.n_samples} samples, {self.n_errors} read errors",
               f"duration: {f(self.duration_s)} s (replayed in {f(self.wall_s)} s wall, {self.jobs} process"
               f"{'es' if self.jobs > 1 else ''})",
               f"energy used (log V*I): {f(self.energy_used_wh, '{:.2f}')} Wh"
               + (f"  [{self.energy_note}]" if self.energy_note else "")]
        if math.isfinite(self.consumed_ah_log):
            out.append(f"charge used (autopilot counter): {self.consumed_ah_log * 1000.0:.0f} mAh")
        out.append(f"predictions: {self.n_predictions}")
        for veh, rec in self.final.items():
            tr = rec.get("time_remaining_s", {})

            def band(k):
                b = tr.get(k, {})
                return f"{f(b.get('p50'), '{:.0f}')} s [{f(b.get('p05'), '{:.0f}')}, {f(b.get('p95'), '{:.0f}')}]"

            out.append(f"final {veh}: t={f(rec.get('t_s'))} s soc={f(rec.get('soc'), '{:.3f}')} "
                       f"hover {band('hover')} current {band('current')} mission {band('mission')}"
                       f"{' flags: ' + ', '.join(rec.get('flags', [])) if rec.get('flags') else ''}")
        if self.lacks:
            out.append("the log lacked:")
            out += [f"  {k}: {v}" for k, v in sorted(self.lacks.items())]
        out += [f"note: {n}" for n in self.notes]
        if self.skipped_bytes:
            out.append(f"skipped {self.skipped_bytes} bad bytes (resynchronised past corruption)")
        if self.dropped:
            out.append("dropped by the range and time checks: "
                       + ", ".join(f"{k} x{v}" for k, v in sorted(self.dropped.items())))
        out += [f"read error: {e}" for e in self.errors]
        if self.n_errors > len(self.errors):
            out.append(f"read error: ... {self.n_errors - len(self.errors)} more")
        return out

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["usable"] = self.usable
        from powersvc.adapters.zenoh_out import to_jsonable

        return to_jsonable(d)


def energy_integral_wh(t_s: np.ndarray, power_w: np.ndarray, *, max_gap_s: float = ENERGY_MAX_GAP_S
                       ) -> tuple[float, float]:
    """Trapezoid integral of power over time, Wh, over finite samples; gaps > max_gap_s are not bridged.

    Returns (energy_wh, seconds of gaps skipped)."""
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(power_w, dtype=float)
    ok = np.isfinite(t) & np.isfinite(p)
    t, p = t[ok], p[ok]
    if t.size < 2:
        return math.nan, 0.0
    order = np.argsort(t, kind="stable")
    t, p = t[order], p[order]
    dt = np.diff(t)
    bridge = dt <= max_gap_s
    e_j = float(np.sum(0.5 * (p[1:] + p[:-1]) * dt * bridge))
    return float(units.j_to_wh(e_j)), float(np.sum(dt[~bridge]))


def replay_log(path: str | Path, profile: Any, *, rate_hz: float = 2.0, outputs: Sequence[Any] = (),
               zenoh_output: Any = None, speed: float | None = None, capacity_configured: bool = True,
               plan: pred.MissionPlan | None = None, progress: bool = False,
               sleep: Callable[[float], None] = time.sleep, jobs: int | None = 1) -> ReplaySummary:
    """Replay a log through one engine per vehicle; predictions at ``rate_hz`` of log time.

    ``speed`` None = as fast as possible, N = N x real time. ``outputs``: objects with
    ``publish(prediction)`` (e.g. JsonlWriter). Raises ``LogError`` when the file cannot be read at all.
    ``jobs`` > 1 (as fast as possible only): the battery forward model of the records runs in
    ``jobs - 1`` worker processes while this one reads the log and updates the engines; records
    come out in the same order with the same content. ``jobs=None``: automatic, 2 for a log of at
    least ``AUTO_JOBS_MIN_LOG_S`` on a machine with 2 or more cores, else 1 (starting a worker costs
    ~1 s); if the worker cannot start or dies, the records are computed here (with a warning). The
    workers import the caller's ``__main__`` module (multiprocessing's rule): a script calling this
    with ``jobs`` != 1 needs the ``if __name__ == "__main__":`` guard; the ``powersvc`` command has it.
    """
    from powersvc.adapters.logs import open_log
    from powersvc.engine import VehicleEngine

    wall0 = time.monotonic()
    # Fields neither the engine nor the records read (ESC telemetry: the Zenoh power record does).
    skip = REPLAY_UNREAD_FIELDS | (ESC_FIELDS if zenoh_output is None else frozenset())
    src = open_log(str(path), skip_fields=skip)
    summary = ReplaySummary(path=str(path), fmt=type(src).__name__)
    period = 1.0 / rate_hz
    engines: dict[str, Any] = {}
    zpubs: dict[str, Any] = {}
    next_pub: dict[str, float] = {}
    last_t: dict[str, float] = {}
    segment_of: dict[str, int | None] = {}
    pending: dict[str, list] = {}
    t_list: list[float] = []
    p_list: list[float] = []
    consumed = math.nan
    t_first = math.nan
    bar = None
    if progress:
        from tqdm import tqdm

        total = len(src) if hasattr(src, "__len__") else None
        bar = tqdm(total=total, unit="sample", desc=Path(path).name, leave=False, dynamic_ncols=True)
    cfg = dataclasses.replace(_EngineCfg(), rate_hz=rate_hz)

    def emit(vehicle: str, p: Prediction, extras) -> None:
        for out in outputs:
            out.publish(p)
        if extras is not None:
            zpubs[vehicle].publish(p)
            zpubs[vehicle].publish_power(extras[0])
            zpubs[vehicle].publish_state(extras[1])
        summary.n_predictions += 1  # (summary.final: the forced last record of each vehicle, below)

    # Records in file order: the oldest job is finished and emitted first.
    inflight: deque = deque()
    auto = jobs is None
    if auto:
        jobs = 2 if (os.cpu_count() or 1) >= 2 and src.duration_s >= AUTO_JOBS_MIN_LOG_S else 1
    pool = _PredictionWorkers(jobs - 1, fallback=auto) if jobs > 1 and speed is None else None
    summary.jobs = jobs if pool is not None else 1

    def drain(*, block_until: bool, everything: bool = False) -> None:
        while inflight and (everything or block_until or inflight[0][3] is None or pool.ready(inflight[0][3])):
            vehicle, job, extras, k = inflight.popleft()
            emit(vehicle, job if k is None else pool.result(k, job), extras)
            block_until = False

    try:
        for s in src:
            summary.n_samples += 1
            if bar is not None:
                bar.update(1)
            eng = engines.get(s.vehicle)
            if eng is None:
                eng = engines[s.vehicle] = VehicleEngine(profile, vehicle=s.vehicle,
                                                         capacity_configured=capacity_configured, config=cfg)
                if plan is not None:
                    eng.set_mission(plan)
                if zenoh_output is not None:
                    zpubs[s.vehicle] = zenoh_output.for_vehicle(s.vehicle, profile=profile)
                summary.vehicles.append(s.vehicle)
            if math.isfinite(s.t_s) and segment_of.setdefault(s.vehicle, s.segment) != s.segment:
                # A new clock segment (reboot, forged or corrupted time): the vehicle's schedule and the
                # pacing restart on its clock (a forged far-future time must not hold both forever).
                segment_of[s.vehicle] = s.segment
                next_pub.pop(s.vehicle, None)
                if speed is not None and math.isfinite(t_first):
                    t_first = s.t_s - (time.monotonic() - wall0) * speed  # paced on from now
            if speed is not None and math.isfinite(s.t_s):
                if not math.isfinite(t_first):
                    t_first = s.t_s
                ahead = wall0 + (s.t_s - t_first) / speed - time.monotonic()
                if ahead > 0:
                    sleep(ahead)
            # Samples wait until the vehicle's next record is due, then go through the engine as one
            # block (same result as one by one, the rotor model vectorised over the block).
            block = pending.setdefault(s.vehicle, [])
            block.append(s)
            if speed is not None:
                eng.update_many(block)
                block.clear()
            if math.isfinite(s.voltage_v) and math.isfinite(s.current_a) and math.isfinite(s.t_s):
                t_list.append(s.t_s)
                p_list.append(s.voltage_v * s.current_a)
            if math.isfinite(s.consumed_ah):
                consumed = s.consumed_ah
            if math.isfinite(s.t_s):
                last_t[s.vehicle] = s.t_s
                due = next_pub.get(s.vehicle, s.t_s)
                if s.t_s >= due:
                    next_pub[s.vehicle] = due + period if s.t_s - due < period else s.t_s + period
                    eng.update_many(block)
                    block.clear()
                    extras = (eng.power(), eng.state()) if s.vehicle in zpubs else None
                    if pool is None:
                        # Computed at its instant (force): the engine's own rate limit counts engine time,
                        # which jitters against the due instants and would repeat the previous record.
                        emit(s.vehicle, eng.prediction(force=True), extras)
                    else:
                        job = eng.prediction_job()
                        if len(inflight) >= DRAIN_EVERY_JOBS:  # collect in batches: a pipe poll per record costs
                            drain(block_until=len(inflight) >= MAX_JOBS_IN_FLIGHT)
                        inflight.append((s.vehicle, job, extras, None if isinstance(job, Prediction) else pool.submit(job)))
        drain(block_until=True, everything=True)
    finally:
        if bar is not None:
            bar.close()
        if pool is not None:
            pool.close()
    # the last state of the log gets a final record (the summary's "final predictions")
    for veh, eng in engines.items():
        eng.update_many(pending.get(veh, ()))
        p = eng.prediction(force=True)
        summary.final[veh] = p.to_json()
    caps = src.capabilities
    summary.lacks = dict(caps.lacks)
    summary.notes = list(caps.notes)
    summary.n_errors = len(src.errors)
    summary.errors = [e.reason for e in src.errors[:MAX_LISTED_ERRORS]]
    summary.skipped_bytes = int(getattr(src, "skipped_bytes", 0))
    drops = getattr(src, "drops", None)
    summary.dropped = dict(drops.counts) if drops is not None else {}
    for eng in engines.values():  # what the engine's own checks refused after the reader's
        for k, v in getattr(getattr(eng, "drops", None), "counts", {}).items():
            summary.dropped[f"engine: {k}"] = summary.dropped.get(f"engine: {k}", 0) + v
    duration = float(src.duration_s)
    # A span is never negative; one that is not known is said so, not made up.
    summary.duration_s = duration if math.isfinite(duration) and duration >= 0.0 else math.nan
    if not math.isfinite(summary.duration_s):
        summary.notes.append("duration unknown: no record time in the log passed the time checks")
    summary.consumed_ah_log = consumed
    if "current_a" in caps.lacks:
        summary.energy_note = f"current unusable: {caps.lacks['current_a']}"
    elif "voltage_v" in caps.lacks:
        summary.energy_note = f"voltage unusable: {caps.lacks['voltage_v']}"
    else:
        e_wh, gaps = energy_integral_wh(np.array(t_list), np.array(p_list))
        summary.energy_used_wh = e_wh
        if not math.isfinite(e_wh):
            summary.energy_note = "fewer than two samples with both voltage and current"
        elif gaps > 0:
            summary.energy_note = f"{gaps:.1f} s of gaps > {ENERGY_MAX_GAP_S:g} s without V*I not integrated"
    summary.wall_s = time.monotonic() - wall0
    if hasattr(src, "close"):
        src.close()
    return summary


#: Read errors listed one by one in the replay summary (the rest are counted).
MAX_LISTED_ERRORS = 5
#: Sample fields the replay's engine and prediction records never read: a .tlog replay leaves the
#: messages that carry only these undecoded (IMU specific force, servo outputs, airspeed).
REPLAY_UNREAD_FIELDS = frozenset({"accel_frd_m_s2", "motor_outputs", "airspeed_m_s"})
ESC_FIELDS = frozenset({"esc_rpm", "esc_voltage_v", "esc_current_a"})
#: Automatic --jobs: a worker process for logs at least this long (on 2+ cores). Starting it costs
#: ~1 s (the server imports numpy, scipy, filterpy); a 10 min log has 1200 records (~2.4 s of
#: forward model at ~2 ms each), so from there the worker gains more than it costs.
AUTO_JOBS_MIN_LOG_S = 600.0
#: Records waiting for their worker in a parallel replay (memory bound: ~2 KB each). While the
#: workers start (~1 s: the server imports numpy, scipy, filterpy) the reader goes on and queues.
MAX_JOBS_IN_FLIGHT = 4096
#: Finished records are collected when this many are waiting (a pipe poll per record would cost
#: ~0.1 ms each; the order and content do not depend on it).
DRAIN_EVERY_JOBS = 8
#: Jobs sent to the workers and not yet answered. Bounded so that neither pipe can fill (a job is
#: ~2 KB, a finished record ~1 KB; a pipe holds 64 KB): the reader and a worker never both wait on a
#: full pipe.
MAX_JOBS_UNANSWERED = 24


def freeze_startup_heap() -> None:
    """Before a latency-sensitive loop: collect once, then move every object alive now (modules,
    numpy/scipy/filterpy/zenoh internals, profiles) out of the garbage collector's view
    (``gc.freeze``), so the collections during flight walk only what the loop allocates: a full
    collection of the service's startup heap (~87 000 objects) takes ~25 ms here, after the freeze
    ~0 ms; without it, each full collection the loop triggers is a latency spike of that size."""
    import gc

    gc.collect()
    gc.freeze()


class PredictionWorkerError(RuntimeError):
    """A replay's prediction worker could not start or failed on a job."""


def _prediction_worker(requests, results) -> None:
    """Worker process: PredictionJobs in, finished Predictions out, in order (one warm start per vehicle)."""
    warm: dict[str, pred.WarmStart] = {}
    while True:
        try:
            job = requests.recv()
        except EOFError:
            return
        if job is None:
            return
        try:
            w = warm.get(job.vehicle)
            if w is None:
                w = warm[job.vehicle] = pred.WarmStart()
            out = (True, job.finish(job.run(w)))
        except Exception as exc:  # reported to the reader, which raises it: the worker must not die silently
            out = (False, f"{type(exc).__name__}: {exc}")
        results.send(out)


class _PredictionWorkers:
    """Worker processes for the records' battery forward model, fed over pipes; results come back in
    submission order. forkserver, not fork: the replay may hold threads (Zenoh, the progress bar)
    that a forked child must not inherit; the server preloads the engine (numpy, scipy, filterpy),
    and the processes start from a thread while this process reads the log."""

    def __init__(self, n: int, *, fallback: bool = False) -> None:
        import multiprocessing

        #: When the workers cannot start: compute the jobs here instead of failing (auto --jobs).
        self._fallback = fallback
        self._local_warm: dict[str, pred.WarmStart] = {}

        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["powersvc.engine", "powersvc.service"])
        self._req, self._res, self._procs = [], [], []
        for _ in range(n):
            req_r, req_w = ctx.Pipe(duplex=False)
            res_r, res_w = ctx.Pipe(duplex=False)
            self._req.append(req_w)
            self._res.append(res_r)
            self._procs.append(ctx.Process(target=_prediction_worker, args=(req_r, res_w), daemon=True,
                                           name="powersvc-prediction"))
        self._started = threading.Event()
        self._start_error: BaseException | None = None
        threading.Thread(target=self._start, name="prediction-workers-start", daemon=True).start()
        self._next = 0
        self._backlog: deque = deque()  # (worker, job) not sent yet, oldest first
        self._unanswered = 0

    def _start(self) -> None:
        try:
            for p in self._procs:
                p.start()
        except (OSError, RuntimeError) as exc:  # reported by the next submit/result, not lost in this thread
            self._start_error = exc
            if self._fallback:
                log.warning("replay: prediction workers did not start (%s); predicting in this process", exc)
        finally:
            self._started.set()

    def _check_started(self) -> None:
        if self._start_error is not None and not self._fallback:
            raise PredictionWorkerError(f"prediction workers did not start: {self._start_error}") from self._start_error

    @property
    def _local(self) -> bool:
        """Workers failed to start and the jobs run in this process (fallback)."""
        return self._start_error is not None and self._fallback

    def submit(self, job) -> int:
        """Queue a job (sent when a worker can take it); returns the index of the worker whose
        result pipe will carry its result. Results must be collected in submission order."""
        k = self._next % len(self._req)
        self._next += 1
        self._backlog.append((k, job))
        self._flush()
        return k

    def _flush(self) -> None:
        if not self._started.is_set():
            return
        self._check_started()
        if self._local:
            return
        while self._backlog and self._unanswered < MAX_JOBS_UNANSWERED:
            k, job = self._backlog[0]
            try:
                self._req[k].send(job)
            except OSError as exc:  # the worker is gone (broken pipe)
                if not self._fallback:
                    raise PredictionWorkerError(f"a prediction worker process is gone: {exc}") from exc
                log.warning("replay: a prediction worker is gone (%s); predicting in this process", exc)
                self._start_error = exc
                return
            self._backlog.popleft()
            self._unanswered += 1

    def ready(self, k: int) -> bool:
        """Whether the oldest uncollected job's result (on worker ``k``) can be read without waiting."""
        self._flush()
        return True if self._local else self._res[k].poll()

    def result(self, k: int, job):
        """The oldest uncollected job's result (waits for it); ``job`` is that job (computed here
        if the workers are gone and ``fallback`` is on)."""
        if self._backlog and not self._unanswered:
            self._started.wait()
            self._flush()
        if self._local:
            if self._backlog and self._backlog[0][1] is job:
                self._backlog.popleft()
            w = self._local_warm.setdefault(job.vehicle, pred.WarmStart())
            return job.finish(job.run(w))
        try:
            ok, value = self._res[k].recv()
        except EOFError:
            if not self._fallback:
                raise PredictionWorkerError("a prediction worker process exited") from None
            log.warning("replay: a prediction worker exited; predicting in this process")
            self._start_error = PredictionWorkerError("a prediction worker process exited")
            self._backlog.clear()  # every job still waiting is computed here from the reader's queue
            return self.result(k, job)
        self._unanswered -= 1
        if not ok:
            raise PredictionWorkerError(f"prediction worker failed: {value}")
        return value

    def close(self) -> None:
        self._started.wait()
        for c in self._req:
            try:
                c.send(None)
            except OSError:
                pass  # the worker is gone already (or never started)
        for p in self._procs:
            if p.pid is not None:
                p.join(5.0)
                if p.is_alive():
                    p.terminate()
                    p.join(1.0)
        for c in self._req + self._res:
            c.close()


def _EngineCfg():
    from powersvc.engine import EngineConfig

    return EngineConfig()
