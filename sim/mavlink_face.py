"""MAVLink face of the built-in simulator: makes a :class:`sim.api.VehicleLike` look like a PX4 quadrotor to
MAVSDK, QGroundControl and pymavlink (MAVLink 2, ``ardupilotmega`` dialect).

The runner owns the clock: after each physics step it calls ``face.service(t_sim_s)``, which drains and answers
incoming messages on every output, forwards vehicle events and sends the telemetry streams that are due.
Stream rates and every timestamp sent (time_boot_ms, time_usec, .tlog records) are SIMULATION time; only
protocol retries/timeouts (mission transfer, a stale time-remaining prediction) use the injected wall ``clock``.

Everything reported is the vehicle's true state plus configurable sensor noise and bias (:class:`NoiseConfig`,
drawn from the injected seeded Generator). Unknown values go out as the MAVLink sentinels, never as 0
(except where the protocol defines 0 as "unknown", e.g. BATTERY_STATUS.time_remaining).

This module also holds the ONE local-NED <-> geodetic conversion of the simulator
(:func:`ned_to_geodetic` / :func:`geodetic_to_ned`).
"""
from __future__ import annotations

import logging
import math
import os
import select
import struct
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

# pymavlink picks the wire protocol from this variable when a connection sets its dialect (mavutil.set_dialect);
# MAVSDK and QGC speak MAVLink 2 and signing needs it.
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from powersvc.core import units  # noqa: E402
from sim.api import CommandResult, FlightMode, LandedState, VehicleLike, VehicleSnapshot  # noqa: E402
from sim.mission_protocol import MissionServer  # noqa: E402
from sim.params import PX4_PARAMS, ParamServer  # noqa: E402

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------------------------
# Geodesy: the one flat-earth conversion
# ---------------------------------------------------------------------------------------------------------------
#: PX4 SITL default home (PX4_HOME_LAT / PX4_HOME_LON / PX4_HOME_ALT in Tools/simulation).
DEFAULT_HOME_LAT_DEG = 47.397742
DEFAULT_HOME_LON_DEG = 8.545594
DEFAULT_HOME_ALT_AMSL_M = 488.0

# The flat-earth conversion lives in the core (one copy); re-exported for the face and its tests.
from powersvc.core.geo import EARTH_RADIUS_M, geodetic_to_ned, ned_to_geodetic  # noqa: E402,F401


# ---------------------------------------------------------------------------------------------------------------
# Unit factors for MAVLink fields. Inverses of powersvc.core.units helpers (taken from there so the factor lives
# in one place).
# ---------------------------------------------------------------------------------------------------------------
_MV_PER_V = 1.0 / float(units.mv_to_v(1.0))
_CA_PER_A = 1.0 / float(units.ca_to_a(1.0))
_DEGE7_PER_DEG = 1.0 / float(units.degE7_to_deg(1.0))
_CDEG_PER_DEG = 1.0 / float(units.cdeg_to_deg(1.0))
_MAH_PER_AH = float(units.ah_to_mah(1.0))
_MM_PER_M = float(units.m_to_mm(1.0))
_CM_PER_M = float(units.m_s_to_cm_s(1.0))
_CV_PER_V = float(units.v_to_cv(1.0))  # ESC_TELEMETRY voltage in cV
_US_PER_S = 1e6
_MS_PER_S = 1e3
_NS_PER_S = 1e9

UINT16_MAX = 65535
INT16_MAX = 32767
INT16_MIN = -32768
UINT32_MASK = 0xFFFFFFFF
#: BATTERY_STATUS.voltages: a cell above UINT16_MAX-1 mV carries UINT16_MAX-1 and the rest goes to the next
#: cell (common.xml BATTERY_STATUS.voltages).
_CELL_MAX_MV = UINT16_MAX - 1
_N_CELL_FIELDS = 10

# ---------------------------------------------------------------------------------------------------------------
# PX4 custom modes (PX4 src/modules/commander/px4_custom_mode.h)
# ---------------------------------------------------------------------------------------------------------------
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED, PX4_MAIN_RATTITUDE = 5, 6, 7, 8
PX4_SUB_AUTO_READY, PX4_SUB_AUTO_TAKEOFF, PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_MISSION = 1, 2, 3, 4
PX4_SUB_AUTO_RTL, PX4_SUB_AUTO_LAND, PX4_SUB_AUTO_FOLLOW_TARGET, PX4_SUB_AUTO_PRECLAND = 5, 6, 8, 9
_PX4_UNSIMULATED_MAIN = frozenset({PX4_MAIN_ALTCTL, PX4_MAIN_ACRO, PX4_MAIN_STABILIZED, PX4_MAIN_RATTITUDE})
_PX4_UNSIMULATED_AUTO = frozenset({PX4_SUB_AUTO_READY, 7, PX4_SUB_AUTO_FOLLOW_TARGET, PX4_SUB_AUTO_PRECLAND})

MODE_TO_PX4: dict[FlightMode, tuple[int, int]] = {
    FlightMode.MANUAL: (PX4_MAIN_MANUAL, 0),
    FlightMode.POSCTL: (PX4_MAIN_POSCTL, 0),
    FlightMode.OFFBOARD: (PX4_MAIN_OFFBOARD, 0),
    FlightMode.TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF),
    FlightMode.HOLD: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
    FlightMode.MISSION: (PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION),
    FlightMode.RTL: (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
    FlightMode.LAND: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
}
_PX4_TO_MODE = {v: k for k, v in MODE_TO_PX4.items()}


def encode_custom_mode(mode: FlightMode) -> int:
    """FlightMode -> HEARTBEAT.custom_mode as PX4 packs it (main << 16 | sub << 24)."""
    main, sub = MODE_TO_PX4[mode]
    return (main << 16) | (sub << 24)


def decode_custom_mode(custom_mode: int) -> FlightMode | None:
    """HEARTBEAT.custom_mode -> FlightMode, None for a PX4 mode the simulator does not have."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main != PX4_MAIN_AUTO:
        sub = 0
    return _PX4_TO_MODE.get((main, sub))


# ---------------------------------------------------------------------------------------------------------------
# Noise
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NoiseConfig:
    """Sensor noise (1-sigma, white, per reported sample) and fixed biases added to what the face reports.

    Defaults are small, realistic figures for a PX4 quadrotor with a 4S pack and a power module (INA-class
    power monitor, u-blox M8/M9 GNSS fused by EKF2, MEMS IMU)."""

    voltage_sigma_v: float = 0.01
    voltage_bias_v: float = 0.0
    current_sigma_a: float = 0.05
    current_bias_a: float = 0.0
    position_sigma_m: float = 0.05
    velocity_sigma_m_s: float = 0.03
    attitude_sigma_deg: float = 0.2
    gyro_sigma_rad_s: float = 0.005
    accel_sigma_m_s2: float = 0.05
    rpm_sigma_rpm: float = 5.0
    esc_current_sigma_a: float = 0.05

    @classmethod
    def zero(cls) -> "NoiseConfig":
        """No noise and no bias: the face reports the true values (for tests and truth comparisons)."""
        return cls(**{name: 0.0 for name in cls.__dataclass_fields__})


# ---------------------------------------------------------------------------------------------------------------
# Streams
# ---------------------------------------------------------------------------------------------------------------
#: Default rates (Hz, simulation time), close to PX4 SITL's "normal"/"onboard" MAVLink modes
#: (PX4 src/modules/mavlink/mavlink_main.cpp configure_streams_to_default).
DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 20.0,
    "ATTITUDE_QUATERNION": 20.0,
    "LOCAL_POSITION_NED": 10.0,
    "GLOBAL_POSITION_INT": 10.0,
    "GPS_RAW_INT": 5.0,
    "BATTERY_STATUS": 5.0,
    "SYS_STATUS": 2.0,
    "EXTENDED_SYS_STATE": 2.0,
    "HOME_POSITION": 0.5,
    "HIGHRES_IMU": 20.0,
    "ESC_TELEMETRY_1_TO_4": 5.0,
    "ESC_TELEMETRY_5_TO_8": 5.0,
    "ESC_TELEMETRY_9_TO_12": 5.0,
    "SERVO_OUTPUT_RAW": 10.0,
    "VFR_HUD": 4.0,
    "MISSION_CURRENT": 1.0,
}
#: Messages that exist only on request (REQUEST_MESSAGE / SET_MESSAGE_INTERVAL) — rate 0 by default.
_ON_REQUEST = ("AUTOPILOT_VERSION",)

DEFAULT_OUTPUTS = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540", "udpout:127.0.0.1:14580")

#: MAV_CMD_COMPONENT_ARM_DISARM param2 magic that forces a disarm (common.xml).
ARM_FORCE_MAGIC = 21196
#: PX4 battery warning thresholds BAT_LOW_THR / BAT_CRIT_THR / BAT_EMERGEN_THR defaults (fraction remaining).
BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR = 0.15, 0.07, 0.05
#: A time-remaining prediction older than this (wall clock) is reported as unknown.
TIME_REMAINING_STALE_S = 5.0
#: PX4 COM_OF_LOSS_T default: offboard setpoints older than this are "lost".
DEFAULT_OFFBOARD_LOSS_S = float(PX4_PARAMS["COM_OF_LOSS_T"].default)
#: STATUSTEXT.text is char[50] (common.xml).
STATUSTEXT_LEN = 50
#: Bound on messages handled per link per service() so a flood cannot stall the simulation.
MAX_MSGS_PER_LINK = 500
#: Earth magnetic field at the PX4 SITL home (Zurich), NED gauss (NOAA WMM2020: H 21.6 uT, Z 42.6 uT,
#: declination +2.6 deg). Only used to give HIGHRES_IMU a plausible magnetometer.
MAG_FIELD_NED_GAUSS = np.array([0.2158, 0.0098, 0.4260])
#: ISA troposphere (ICAO Doc 7488): p = P0 (1 - L h / T0)^(g M / (R L)).
ISA_P0_HPA, ISA_T0_K, ISA_LAPSE_K_M, ISA_EXP = 1013.25, 288.15, 0.0065, 5.25588
KELVIN_OFFSET = 273.15
#: HIGHRES_IMU.fields_updated: acc, gyro, mag, abs_pressure, pressure_alt, temperature (no diff_pressure).
HIGHRES_FIELDS = 0x1BFF
#: PX4 v1.15.0 release as AUTOPILOT_VERSION.flight_sw_version (major<<24 | minor<<16 | patch<<8 | FIRMWARE_VERSION_TYPE_OFFICIAL).
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | mavlink2.FIRMWARE_VERSION_TYPE_OFFICIAL
CAPABILITIES = (mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
_SENSORS = (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY)
#: SET_POSITION_TARGET_LOCAL_NED.type_mask bits (common.xml POSITION_TARGET_TYPEMASK).
_TM_POS = 0b111
_TM_VEL = 0b111000
_TM_YAW = 1 << 10
#: Fixed GNSS quality figures reported in GPS_RAW_INT (a good u-blox M8 fix).
GPS_EPH, GPS_EPV, GPS_SATELLITES = 70, 100, 12


def _clip_int(v: float, lo: int, hi: int, unknown: int) -> int:
    if not math.isfinite(v):
        return unknown
    return int(min(max(round(v), lo), hi))


def _quat_to_euler(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return (roll, pitch, yaw)


def _euler_to_quat(e) -> tuple[float, float, float, float]:
    cr, sr = math.cos(e[0] / 2), math.sin(e[0] / 2)
    cp, sp = math.cos(e[1] / 2), math.sin(e[1] / 2)
    cy, sy = math.cos(e[2] / 2), math.sin(e[2] / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _dcm_body_to_ned_rows(q) -> tuple:
    """Rotation matrix body FRD -> NED of a unit quaternion (w, x, y, z) as nine floats, row-major."""
    w, x, y, z = q
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


_MAG_FIELD_NED_TUPLE = tuple(float(x) for x in MAG_FIELD_NED_GAUSS)


def battery_cell_fields(voltage_v: float) -> list[int]:
    """Total pack voltage -> BATTERY_STATUS.voltages[10] (mV): total in cell 0 (cells are not measured),
    overflow above UINT16_MAX-1 mV carried into the next cells, unused cells UINT16_MAX; all UINT16_MAX
    when the voltage is unknown."""
    cells = [UINT16_MAX] * _N_CELL_FIELDS
    if not math.isfinite(voltage_v) or voltage_v < 0:
        return cells
    remaining = int(round(voltage_v * _MV_PER_V))
    for i in range(_N_CELL_FIELDS):
        cells[i] = min(remaining, _CELL_MAX_MV)
        remaining -= cells[i]
        if remaining <= 0:
            break
    return cells


@dataclass
class _Link:
    url: str
    conn: object


@dataclass
class _Estimate:
    """The noisy "estimated" state of one service tick, shared by every message sent in that tick."""

    pos: tuple[float, float, float]
    vel: tuple[float, float, float]
    euler: tuple[float, float, float]
    q: tuple[float, float, float, float]
    rates: tuple[float, float, float]
    accel: tuple[float, float, float]
    voltage_v: float
    current_a: float
    rpm: list[float]
    esc_current_a: list[float]
    #: (lat_deg, lon_deg, alt_amsl_m) of pos, filled on first use.
    geodetic: tuple[float, float, float] | None = None


class MavlinkFace:
    """PX4-like MAVLink endpoint for one simulated vehicle (see module docstring and docs/sim_mavlink.md).

    Optional vehicle methods discovered with ``getattr`` (not in sim.api.VehicleLike):
    ``set_mode(mode: FlightMode) -> CommandResult`` (POSCTL / MANUAL requests; without it POSCTL maps to
    ``hold()`` and MANUAL is UNSUPPORTED) and ``set_speed(speed_m_s: float) -> CommandResult``
    (MAV_CMD_DO_CHANGE_SPEED; UNSUPPORTED without it).
    """

    def __init__(self, vehicle: VehicleLike, outputs: Sequence[str] | None = None, *, sysid: int | None = None,
                 compid: int = mavlink2.MAV_COMP_ID_AUTOPILOT1, rates_hz: dict[str, float] | None = None,
                 signing_key: bytes | None = None, tlog_path: str | None = None,
                 tlog_epoch_s: float | None = None,
                 rng: np.random.Generator | None = None, noise: NoiseConfig | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.vehicle = vehicle
        self.sysid = int(sysid if sysid is not None else vehicle.sysid)
        self.compid = int(compid)
        if not (1 <= self.sysid <= 255 and 0 <= self.compid <= 255):
            raise ValueError(f"invalid sysid/compid {self.sysid}/{self.compid}")
        self.noise = noise if noise is not None else NoiseConfig()
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._clock = clock
        self._mav = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self._default_rates = dict(DEFAULT_RATES_HZ)
        self._default_rates.update({name: 0.0 for name in _ON_REQUEST})
        for name, hz in (rates_hz or {}).items():
            if name not in self._default_rates:
                raise ValueError(f"unknown stream {name!r}; known: {sorted(self._default_rates)}")
            if not (math.isfinite(hz) and hz >= 0):
                raise ValueError(f"rate for {name} must be finite and >= 0, got {hz!r}")
            self._default_rates[name] = float(hz)
        self._rates = dict(self._default_rates)
        self._next_due: dict[str, float] = {}
        #: Smallest next-due time over the streams (-inf: rescan; reset whenever a rate or the clock changes).
        self._earliest_due = -math.inf
        self._id_to_name = {cls.id: cls.msgname for cls in mavlink2.mavlink_map.values()}
        self._name_to_id = {v: k for k, v in self._id_to_name.items()}

        self._signing_key = signing_key
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("MAVLink 2 signing key must be 32 bytes")
        self._links: list[_Link] = []
        for url in (DEFAULT_OUTPUTS if outputs is None else outputs):
            conn = mavutil.mavlink_connection(url, source_system=self.sysid, source_component=self.compid,
                                              dialect="ardupilotmega")
            if signing_key is not None:
                conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=lambda *a: False)
            self._links.append(_Link(url, conn))
        self._tlog = open(tlog_path, "wb") if tlog_path else None
        # .tlog records carry UNIX time (mavutil's convention; readers reject anything else):
        # simulation time offset by the wall clock at start, unless a fixed epoch is given.
        self._tlog_epoch_us = int(round((time.time() if tlog_epoch_s is None else tlog_epoch_s) * _US_PER_S))

        self.params = ParamServer(vehicle, self._mav, self._send)
        self.mission = MissionServer(vehicle, self._mav, self._send, clock, geodetic_to_ned, ned_to_geodetic,
                                     self._home)
        self._now = 0.0
        self._last_service_s: float | None = None
        self._snap: VehicleSnapshot | None = None
        self._est: _Estimate | None = None
        self._esc_mah: list[float] = []
        self._sigma: dict[int, np.ndarray] = {}
        self._esc_count = 0
        self._last_setpoint_s = -math.inf
        self._offboard_lost_reported = False
        self._last_mission_current: int | None = None
        self._time_remaining: tuple[float, float] | None = None  # (value_s, wall time set)
        self._statustext_id = 0
        #: Counters for tests and diagnostics.
        self.stats = {"rx": 0, "tx": 0, "rejected_signature": 0, "bad_data": 0, "handler_errors": 0,
                      "commands": 0}

    # ---- public ---------------------------------------------------------------------------------------------
    @property
    def rejected_signature_count(self) -> int:
        """Incoming packets dropped because signing is on and they were unsigned or wrongly signed."""
        return self.stats["rejected_signature"]

    def set_time_remaining_s(self, value_s: float) -> None:
        """Prediction to put in BATTERY_STATUS.time_remaining (NaN = unknown). Thread-safe (one assignment).
        A value not refreshed for TIME_REMAINING_STALE_S (wall) is dropped back to the vehicle's own."""
        self._time_remaining = (float(value_s), self._clock())

    def set_rate_hz(self, name: str, hz: float | None) -> None:
        """Change a stream rate: None restores the default, 0 disables."""
        if name not in self._default_rates:
            raise ValueError(f"unknown stream {name!r}")
        self._rates[name] = self._default_rates[name] if hz is None else float(hz)
        self._next_due.pop(name, None)
        self._earliest_due = -math.inf

    def rate_hz(self, name: str) -> float:
        return self._rates.get(name, 0.0)

    def service(self, now_sim_s: float) -> None:
        """Handle incoming messages, vehicle events and due streams at simulation time ``now_sim_s``."""
        now = float(now_sim_s)
        if not math.isfinite(now):
            log.warning("service() called with non-finite time %r: ignored", now_sim_s)
            return
        if self._last_service_s is not None and now < self._last_service_s:
            # Time went backwards (a runner reset): restart the stream schedule instead of going silent.
            log.warning("simulation time went backwards (%.3f -> %.3f s): stream schedule reset",
                        self._last_service_s, now)
            self._next_due.clear()
            self._earliest_due = -math.inf
            self._last_setpoint_s = min(self._last_setpoint_s, now)
        dt = 0.0 if self._last_service_s is None else max(0.0, now - self._last_service_s)
        self._now = now
        self._snap = None
        self._est = None
        self._receive_all()
        self._snap = None
        snap = self._snapshot()
        self._integrate_esc(snap, dt)
        self._forward_events(snap)
        self._offboard_watchdog(snap)
        self.mission.poll()
        self._send_due_streams(snap)
        self._last_service_s = now

    def close(self) -> None:
        for link in self._links:
            try:
                link.conn.close()
            except OSError as exc:
                log.debug("closing %s: %s", link.url, exc)
        self._links = []
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- sending --------------------------------------------------------------------------------------------
    def _log_tlog(self, buf: bytes) -> None:
        if self._tlog is not None:
            usec = self._tlog_epoch_us + max(0, int(round(self._now * _US_PER_S)))
            self._tlog.write(struct.pack(">Q", usec) + bytes(buf))

    def _send(self, link: _Link | None, msg) -> None:
        """Send on one link (a reply) or on every link (link None: streams, events)."""
        # The tlog gets one copy packed by the face's own encoder (its own sequence numbers, unsigned);
        # without a tlog that packing would be thrown away, so it is skipped (the sequence still advances).
        if self._tlog is not None:
            self._log_tlog(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        for lk in (self._links if link is None else (link,)):
            try:
                lk.conn.mav.send(msg)
                self.stats["tx"] += 1
            except OSError as exc:
                log.debug("send on %s failed: %s", lk.url, exc)

    # ---- receiving ------------------------------------------------------------------------------------------
    def _receive_all(self) -> None:
        for link in self._links:
            conn = link.conn
            # Nothing buffered and nothing readable on a UDP link: skip the parser (a poll is ~1 us, an empty
            # recv_msg ~15 us, at the runner's tick rate). A pending socket error also reads as "readable".
            if isinstance(conn, mavutil.mavudp) and conn.mav.buf_len() == 0:
                try:
                    readable = bool(select.select((conn.port,), (), (), 0.0)[0])
                except (OSError, ValueError):
                    readable = True  # closed or odd socket: let recv_msg report it as before
                if not readable:
                    continue
            for _ in range(MAX_MSGS_PER_LINK):
                try:
                    msg = link.conn.recv_msg()
                except OSError as exc:
                    log.debug("receive on %s: %s", link.url, exc)
                    break
                if msg is None:
                    break
                self._dispatch(link, msg)
            self._drop_partial_datagram(link)

    def _drop_partial_datagram(self, link: _Link) -> None:
        """On UDP a MAVLink packet never spans datagrams: bytes left in the parser once the socket is empty are a
        truncated packet, and keeping them would swallow the start of the next datagram."""
        mav = link.conn.mav
        if isinstance(link.conn, mavutil.mavudp) and mav.buf_len() > 0:
            self.stats["bad_data"] += 1
            log.debug("dropped %d bytes of a truncated packet on %s", mav.buf_len(), link.url)
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _dispatch(self, link: _Link, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason.lower():
                self.stats["rejected_signature"] += 1
                log.debug("dropped a packet on %s: %s", link.url, reason)
            else:
                self.stats["bad_data"] += 1
            return
        self.stats["rx"] += 1
        self._log_tlog(msg.get_msgbuf())
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid:
            return  # our own packet echoed back
        ts = getattr(msg, "target_system", None)
        if ts is not None and ts not in (0, self.sysid):
            return
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, self.compid):
            return
        try:
            if mtype in ("COMMAND_LONG", "COMMAND_INT"):
                self._on_command(link, msg)
            elif mtype == "SET_MODE":
                self._on_set_mode(msg)
            elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
                self._on_setpoint(msg)
            elif mtype == "TIMESYNC":
                if msg.tc1 == 0:
                    self._send(link, self._mav.timesync_encode(int(self._now * _NS_PER_S), msg.ts1))
            elif mtype.startswith("PARAM_"):
                self.params.handle(link, msg)
            elif mtype.startswith("MISSION_"):
                self.mission.handle(link, msg, self._snapshot)
        except Exception:  # noqa: BLE001 - a hostile or odd packet must never stop the simulation
            self.stats["handler_errors"] += 1
            log.exception("error handling %s from %d/%d", mtype, msg.get_srcSystem(), msg.get_srcComponent())

    # ---- commands -------------------------------------------------------------------------------------------
    def _on_command(self, link: _Link, msg) -> None:
        self.stats["commands"] += 1
        cmd = int(msg.command)
        is_int = msg.get_type() == "COMMAND_INT"
        p = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)]
        if is_int:
            p += [float(msg.x), float(msg.y), float(msg.z)]
        else:
            p += [float(msg.param5), float(msg.param6), float(msg.param7)]
        frame = int(msg.frame) if is_int else None
        extra: list = []
        handler = self._COMMANDS.get(cmd)
        if handler is None:
            result = CommandResult.UNSUPPORTED
        else:
            try:
                result, extra = handler(self, p, frame)
                result = CommandResult(int(result))
            except Exception:  # noqa: BLE001 - a vehicle or decoding error answers FAILED, never escapes
                self.stats["handler_errors"] += 1
                log.exception("command %d failed", cmd)
                result, extra = CommandResult.FAILED, []
        self._send(link, self._mav.command_ack_encode(cmd, int(result), 0, 0, msg.get_srcSystem(),
                                                      msg.get_srcComponent()))
        for m in extra:
            self._send(link, m)

    @staticmethod
    def _is_int_like(v: float) -> bool:
        return math.isfinite(v) and float(v).is_integer()

    def _cmd_arm(self, p, frame):
        if p[0] == 1.0:
            return self.vehicle.arm(), []
        if p[0] == 0.0:
            return self.vehicle.disarm(force=(p[1] == ARM_FORCE_MAGIC)), []
        return CommandResult.DENIED, []

    def _takeoff_default_alt(self) -> float:
        alt = self.vehicle.params().get("MIS_TAKEOFF_ALT", PX4_PARAMS["MIS_TAKEOFF_ALT"].default)
        return float(alt)

    def _cmd_takeoff(self, p, frame):
        z = p[6]
        if not math.isfinite(z):
            alt_rel = self._takeoff_default_alt()
        elif frame in (mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt_rel = z
        else:  # COMMAND_LONG NAV_TAKEOFF param7 and global frames are AMSL
            alt_rel = z - self._snapshot().home_alt_amsl_m
        if not (math.isfinite(alt_rel) and alt_rel > 0):
            return CommandResult.DENIED, []
        return self.vehicle.takeoff(alt_rel), []

    def _cmd_set_mode(self, p, frame):
        base, main, sub = p[0], p[1], p[2] if math.isfinite(p[2]) else 0.0
        if not (self._is_int_like(base) and self._is_int_like(main) and self._is_int_like(sub)):
            return CommandResult.DENIED, []
        if not int(base) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return CommandResult.DENIED, []  # only PX4 custom modes are understood
        return self._set_px4_mode(int(main), int(sub)), []

    def _set_px4_mode(self, main: int, sub: int) -> CommandResult:
        v = self.vehicle
        if main == PX4_MAIN_AUTO:
            actions = {PX4_SUB_AUTO_TAKEOFF: lambda: v.takeoff(self._takeoff_default_alt()),
                       PX4_SUB_AUTO_LOITER: v.hold, PX4_SUB_AUTO_MISSION: lambda: v.start_mission(None),
                       PX4_SUB_AUTO_RTL: v.return_to_launch, PX4_SUB_AUTO_LAND: v.land}
            if sub in actions:
                return actions[sub]()
            return CommandResult.UNSUPPORTED if sub in _PX4_UNSIMULATED_AUTO else CommandResult.DENIED
        if main == PX4_MAIN_OFFBOARD:
            loss_s = float(v.params().get("COM_OF_LOSS_T", DEFAULT_OFFBOARD_LOSS_S))
            if self._now - self._last_setpoint_s > loss_s:
                # PX4 refuses OFFBOARD without a recent setpoint stream.
                return CommandResult.DENIED
            self._offboard_lost_reported = False
            return v.set_offboard(True)
        set_mode = getattr(v, "set_mode", None)
        if main == PX4_MAIN_POSCTL:
            return set_mode(FlightMode.POSCTL) if set_mode else v.hold()
        if main == PX4_MAIN_MANUAL:
            return set_mode(FlightMode.MANUAL) if set_mode else CommandResult.UNSUPPORTED
        return CommandResult.UNSUPPORTED if main in _PX4_UNSIMULATED_MAIN else CommandResult.DENIED

    def _on_set_mode(self, msg) -> None:
        if not msg.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            log.warning("SET_MODE without CUSTOM_MODE_ENABLED ignored")
            return
        main, sub = (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF
        result = self._set_px4_mode(main, sub)
        if result != CommandResult.ACCEPTED:
            log.info("SET_MODE main %d sub %d: %s", main, sub, result.name)

    def _cmd_mission_start(self, p, frame):
        if not math.isfinite(p[0]):
            return self.vehicle.start_mission(None), []
        if not self._is_int_like(p[0]) or p[0] < 0:
            return CommandResult.DENIED, []
        return self.vehicle.start_mission(int(p[0])), []

    def _cmd_set_current(self, p, frame):
        if not self._is_int_like(p[0]) or p[0] < 0:
            return CommandResult.DENIED, []
        return self.vehicle.set_current_mission_item(int(p[0])), []

    def _cmd_request_message(self, p, frame):
        if not self._is_int_like(p[0]):
            return CommandResult.DENIED, []
        name = self._id_to_name.get(int(p[0]))
        if name not in self._default_rates:
            return CommandResult.UNSUPPORTED, []
        return CommandResult.ACCEPTED, self._build(name, self._snapshot())

    def _cmd_set_interval(self, p, frame):
        if not self._is_int_like(p[0]) or not math.isfinite(p[1]):
            return CommandResult.DENIED, []
        name = self._id_to_name.get(int(p[0]))
        if name not in self._default_rates:
            return CommandResult.UNSUPPORTED, []
        interval_us = p[1]
        if interval_us == -1:
            self.set_rate_hz(name, 0.0)
        elif interval_us == 0:
            self.set_rate_hz(name, None)
        elif interval_us > 0:
            self.set_rate_hz(name, _US_PER_S / interval_us)
        else:
            return CommandResult.DENIED, []
        return CommandResult.ACCEPTED, []

    def _cmd_get_interval(self, p, frame):
        if not self._is_int_like(p[0]):
            return CommandResult.DENIED, []
        msg_id = int(p[0])
        hz = self._rates.get(self._id_to_name.get(msg_id, ""), None)
        # MESSAGE_INTERVAL: -1 = not sent, 0 = not available (common.xml).
        interval = 0 if hz is None else (-1 if hz <= 0 else int(round(_US_PER_S / hz)))
        return CommandResult.ACCEPTED, [self._mav.message_interval_encode(msg_id, interval)]

    def _cmd_capabilities(self, p, frame):
        return CommandResult.ACCEPTED, self._build("AUTOPILOT_VERSION", self._snapshot())

    def _cmd_home(self, p, frame):
        return CommandResult.ACCEPTED, self._build("HOME_POSITION", self._snapshot())

    def _cmd_change_speed(self, p, frame):
        speed = p[1]
        if not math.isfinite(speed):
            return CommandResult.DENIED, []
        if speed in (-1.0, -2.0):
            return CommandResult.ACCEPTED, []  # "no change" / "return to default" markers
        if speed <= 0:
            return CommandResult.DENIED, []
        set_speed = getattr(self.vehicle, "set_speed", None)
        if set_speed is None:
            return CommandResult.UNSUPPORTED, []
        return set_speed(speed), []

    _COMMANDS: dict[int, Callable] = {
        mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
        mavlink2.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        mavlink2.MAV_CMD_NAV_LAND: lambda self, p, f: (self.vehicle.land(), []),
        mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda self, p, f: (self.vehicle.return_to_launch(), []),
        mavlink2.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        mavlink2.MAV_CMD_MISSION_START: _cmd_mission_start,
        mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_current,
        mavlink2.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_interval,
        mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_interval,
        mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_capabilities,
        mavlink2.MAV_CMD_GET_HOME_POSITION: _cmd_home,
        mavlink2.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
    }

    # ---- offboard -------------------------------------------------------------------------------------------
    def _on_setpoint(self, msg) -> None:
        if msg.coordinate_frame != mavlink2.MAV_FRAME_LOCAL_NED:
            log.warning("SET_POSITION_TARGET_LOCAL_NED frame %d unsupported (only LOCAL_NED)", msg.coordinate_frame)
            return
        mask = int(msg.type_mask)
        pos = vel = yaw = None
        if mask & _TM_POS != _TM_POS:
            pos = (float(msg.x), float(msg.y), float(msg.z))
        if mask & _TM_VEL != _TM_VEL:
            vel = (float(msg.vx), float(msg.vy), float(msg.vz))
        if not mask & _TM_YAW and math.isfinite(msg.yaw):
            yaw = float(msg.yaw)
        if pos is not None and not all(map(math.isfinite, pos)):
            pos = None
        if vel is not None and not all(map(math.isfinite, vel)):
            vel = None
        if pos is None and vel is None:
            log.warning("offboard setpoint without a usable position or velocity ignored (mask 0x%x)", mask)
            return
        self.vehicle.offboard_setpoint(pos_ned_m=pos, vel_ned_m_s=vel, yaw_rad=yaw)
        self._last_setpoint_s = self._now

    def _offboard_watchdog(self, snap: VehicleSnapshot) -> None:
        if snap.mode != FlightMode.OFFBOARD or self._offboard_lost_reported:
            return
        loss_s = float(self.vehicle.params().get("COM_OF_LOSS_T", DEFAULT_OFFBOARD_LOSS_S))
        if self._now - self._last_setpoint_s > loss_s:
            # PX4 failsafe on offboard loss (COM_OBL_RC_ACT default without RC: hold position).
            self._offboard_lost_reported = True
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, "Failsafe: offboard signal lost, holding")
            self.vehicle.hold()
            self._snap = None

    # ---- events ---------------------------------------------------------------------------------------------
    def _statustext(self, severity: int, text: str) -> None:
        raw = text.encode("utf-8", errors="replace")
        chunks = [raw[i:i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)] or [b""]
        # Multi-chunk texts share a non-zero id (common.xml STATUSTEXT.id); single ones use 0.
        msg_id = 0
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 0xFFFF + 1
            msg_id = self._statustext_id
        for i, c in enumerate(chunks):
            self._send(None, self._mav.statustext_encode(max(0, min(int(severity), 7)), c, msg_id, i))

    def _forward_events(self, snap: VehicleSnapshot) -> None:
        for severity, text in self.vehicle.pop_events():
            if severity == -1:
                try:
                    seq = int(text)
                except ValueError:
                    log.warning("mission-reached event with a non-integer seq %r", text)
                    continue
                self.mission.last_reached_seq = seq
                self._send(None, self._mav.mission_item_reached_encode(max(0, min(seq, 0xFFFF))))
                self._last_mission_current = None  # make MISSION_CURRENT go out now
            else:
                self._statustext(severity, str(text))
        if snap.mission_count > 0 and snap.mission_current != self._last_mission_current:
            self._last_mission_current = snap.mission_current
            self._send(None, self.mission.mission_current_msg(snap))

    def _integrate_esc(self, snap: VehicleSnapshot, dt: float) -> None:
        # Plain floats (a handful of motors, every tick); unknown current (NaN) adds nothing (np.nan_to_num).
        cur = [c if math.isfinite(c) else float(np.nan_to_num(c, nan=0.0)) for c in map(float, snap.motor_current_a)]
        if len(self._esc_mah) != len(cur):
            self._esc_mah = [0.0] * len(cur)
        self._esc_mah = [m + c * dt * _MAH_PER_AH / units.S_PER_H for m, c in zip(self._esc_mah, cur)]

    # ---- state / estimate -----------------------------------------------------------------------------------
    def _snapshot(self) -> VehicleSnapshot:
        if self._snap is None:
            self._snap = self.vehicle.snapshot()
        return self._snap

    def _home(self) -> tuple[float, float, float]:
        s = self._snapshot()
        return (s.home_lat_deg, s.home_lon_deg, s.home_alt_amsl_m)

    def _estimate(self, snap: VehicleSnapshot) -> _Estimate:
        if self._est is not None:
            return self._est
        n = self.noise
        n_motors = len(snap.rotor_speed_rad_s)
        sig = self._sigma.get(n_motors)
        if sig is None:  # the noise vector's layout depends only on the motor count
            sig = self._sigma[n_motors] = np.concatenate([
                np.full(3, n.position_sigma_m), np.full(3, n.velocity_sigma_m_s),
                np.full(3, float(units.deg_to_rad(n.attitude_sigma_deg))), np.full(3, n.gyro_sigma_rad_s),
                np.full(3, n.accel_sigma_m_s2), [n.voltage_sigma_v, n.current_sigma_a],
                np.full(n_motors, n.rpm_sigma_rpm), np.full(n_motors, n.esc_current_sigma_a)])
        e = (sig * self._rng.standard_normal(sig.size)).tolist()
        # Plain floats from here (a few dozen numbers per tick; the same sums numpy would form).
        roll, pitch, yaw = _quat_to_euler(snap.q_wxyz)
        euler = (roll + e[6], pitch + e[7], (yaw + e[8] + math.pi) % (2 * math.pi) - math.pi)
        k = 17
        rpm = units.rad_s_to_rpm(np.asarray(snap.rotor_speed_rad_s, dtype=float)).tolist()
        p, v, w, a = snap.pos_ned_m, snap.vel_ned_m_s, snap.rates_frd_rad_s, snap.specific_force_frd_m_s2
        self._est = _Estimate(
            pos=(p[0] + e[0], p[1] + e[1], p[2] + e[2]),
            vel=(v[0] + e[3], v[1] + e[4], v[2] + e[5]),
            euler=euler, q=_euler_to_quat(euler),
            rates=(w[0] + e[9], w[1] + e[10], w[2] + e[11]),
            accel=(a[0] + e[12], a[1] + e[13], a[2] + e[14]),
            voltage_v=snap.battery.voltage_v + n.voltage_bias_v + e[15],
            current_a=snap.battery.current_a + n.current_bias_a + e[16],
            rpm=[a + b for a, b in zip(rpm, e[k:k + n_motors])],
            esc_current_a=[float(a) + b for a, b in zip(snap.motor_current_a, e[k + n_motors:k + 2 * n_motors])])
        return self._est

    def _time_remaining_s(self, snap: VehicleSnapshot) -> float:
        tr = self._time_remaining
        if tr is not None and self._clock() - tr[1] <= TIME_REMAINING_STALE_S:
            return tr[0]
        return snap.battery.time_remaining_s

    # ---- streams --------------------------------------------------------------------------------------------
    def _send_due_streams(self, snap: VehicleSnapshot) -> None:
        now = self._now
        if now < self._earliest_due:
            return  # no stream is due (the scan below is ~10 us at the runner's tick rate)
        earliest = math.inf
        for name, hz in self._rates.items():
            if hz <= 0:
                continue
            due = self._next_due.get(name)
            if due is not None and now < due:
                earliest = min(earliest, due)
                continue
            period = 1.0 / hz
            # Keep the grid (no drift) but never burst to catch up after a long gap.
            nxt = now + period if due is None else due + period
            nxt = self._next_due[name] = nxt if nxt > now else now + period
            earliest = min(earliest, nxt)
            for m in self._build(name, snap):
                self._send(None, m)
        self._earliest_due = earliest

    def _build(self, name: str, snap: VehicleSnapshot) -> list:
        builder = getattr(self, "_msg_" + name.lower(), None)
        if builder is None and name.startswith("ESC_TELEMETRY_"):
            return self._msg_esc(name, snap)
        return builder(snap)

    def _t_ms(self) -> int:
        return int(max(0.0, self._now) * _MS_PER_S) & UINT32_MASK

    def _t_us(self) -> int:
        return int(max(0.0, self._now) * _US_PER_S)

    def _msg_heartbeat(self, snap):
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if snap.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        if snap.battery.cutoff_reached:
            status = mavlink2.MAV_STATE_CRITICAL
        else:
            status = mavlink2.MAV_STATE_ACTIVE if snap.armed else mavlink2.MAV_STATE_STANDBY
        n = len(snap.rotor_speed_rad_s)
        mav_type = {6: mavlink2.MAV_TYPE_HEXAROTOR, 8: mavlink2.MAV_TYPE_OCTOROTOR}.get(
            n, mavlink2.MAV_TYPE_QUADROTOR)
        return [self._mav.heartbeat_encode(mav_type, mavlink2.MAV_AUTOPILOT_PX4, base,
                                           encode_custom_mode(snap.mode), status)]

    def _msg_attitude(self, snap):
        e = self._estimate(snap)
        return [self._mav.attitude_encode(self._t_ms(), *map(float, e.euler), *map(float, e.rates))]

    def _msg_attitude_quaternion(self, snap):
        e = self._estimate(snap)
        return [self._mav.attitude_quaternion_encode(self._t_ms(), *map(float, e.q), *map(float, e.rates),
                                                     [0.0, 0.0, 0.0, 0.0])]

    def _msg_local_position_ned(self, snap):
        e = self._estimate(snap)
        return [self._mav.local_position_ned_encode(self._t_ms(), *map(float, e.pos), *map(float, e.vel))]

    def _geodetic(self, e: _Estimate, snap):
        # Once per estimate (several streams of one tick share it).
        if e.geodetic is None:
            lat, lon, alt = ned_to_geodetic(e.pos[0], e.pos[1], e.pos[2], snap.home_lat_deg, snap.home_lon_deg,
                                            snap.home_alt_amsl_m)
            e.geodetic = (float(lat), float(lon), float(alt))
        return e.geodetic

    def _msg_global_position_int(self, snap):
        e = self._estimate(snap)
        lat, lon, alt = self._geodetic(e, snap)
        hdg = float(units.rad_to_deg(e.euler[2])) % 360.0
        v = [c * _CM_PER_M for c in e.vel]
        return [self._mav.global_position_int_encode(
            self._t_ms(), int(round(lat * _DEGE7_PER_DEG)), int(round(lon * _DEGE7_PER_DEG)),
            int(round(alt * _MM_PER_M)), int(round(-e.pos[2] * _MM_PER_M)),
            *(_clip_int(c, INT16_MIN, INT16_MAX, 0) for c in v),
            _clip_int(hdg * _CDEG_PER_DEG, 0, 35999, UINT16_MAX))]

    def _msg_gps_raw_int(self, snap):
        e = self._estimate(snap)
        lat, lon, alt = self._geodetic(e, snap)
        ground = math.hypot(e.vel[0], e.vel[1])
        cog = float(units.rad_to_deg(math.atan2(e.vel[1], e.vel[0]))) % 360.0
        acc_mm = max(1, int(round(self.noise.position_sigma_m * _MM_PER_M)))
        vacc = max(1, int(round(self.noise.velocity_sigma_m_s * _MM_PER_M)))
        return [self._mav.gps_raw_int_encode(
            self._t_us(), mavlink2.GPS_FIX_TYPE_3D_FIX, int(round(lat * _DEGE7_PER_DEG)),
            int(round(lon * _DEGE7_PER_DEG)), int(round(alt * _MM_PER_M)), GPS_EPH, GPS_EPV,
            _clip_int(ground * _CM_PER_M, 0, UINT16_MAX - 1, UINT16_MAX),
            _clip_int(cog * _CDEG_PER_DEG, 0, 35999, UINT16_MAX) if ground > 0.1 else UINT16_MAX,
            GPS_SATELLITES,
            # No geoid model: the ellipsoid altitude is the AMSL one (documented in docs/sim_mavlink.md).
            int(round(alt * _MM_PER_M)), acc_mm, acc_mm, vacc, 0, 0)]

    def _battery_numbers(self, snap):
        e = self._estimate(snap)
        b = snap.battery
        current_ca = _clip_int(e.current_a * _CA_PER_A, INT16_MIN, INT16_MAX, -1)
        remaining = _clip_int(b.remaining * 100.0, 0, 100, -1)
        return e, b, current_ca, remaining

    def _msg_battery_status(self, snap):
        e, b, current_ca, remaining = self._battery_numbers(snap)
        consumed_mah = _clip_int(b.consumed_ah * _MAH_PER_AH, 0, 2**31 - 1, -1)
        energy_hj = _clip_int(float(units.wh_to_hj(b.consumed_wh)), 0, 2**31 - 1, -1)
        tr = self._time_remaining_s(snap)
        # time_remaining 0 means "unknown" (common.xml): a real estimate below 1 s is sent as 1 s.
        time_remaining = 0 if not math.isfinite(tr) else max(1, min(int(round(tr)), 2**31 - 1))
        if b.cutoff_reached or (math.isfinite(b.remaining) and b.remaining <= BAT_EMERGEN_THR):
            charge = mavlink2.MAV_BATTERY_CHARGE_STATE_EMERGENCY
        elif not math.isfinite(b.remaining):
            charge = mavlink2.MAV_BATTERY_CHARGE_STATE_UNDEFINED
        elif b.remaining <= BAT_CRIT_THR:
            charge = mavlink2.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif b.remaining <= BAT_LOW_THR:
            charge = mavlink2.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            charge = mavlink2.MAV_BATTERY_CHARGE_STATE_OK
        return [self._mav.battery_status_encode(
            0, mavlink2.MAV_BATTERY_FUNCTION_ALL, mavlink2.MAV_BATTERY_TYPE_LIPO, INT16_MAX,
            battery_cell_fields(e.voltage_v), current_ca, consumed_mah, energy_hj, remaining, time_remaining,
            charge, [0, 0, 0, 0], mavlink2.MAV_BATTERY_MODE_UNKNOWN, 0)]

    def _msg_sys_status(self, snap):
        e, b, current_ca, remaining = self._battery_numbers(snap)
        health = _SENSORS
        if b.cutoff_reached or not math.isfinite(b.voltage_v):
            health &= ~mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
        voltage_mv = _clip_int(e.voltage_v * _MV_PER_V, 0, UINT16_MAX - 1, UINT16_MAX)
        # load: no scheduler is simulated, so 0 (the field has no "unknown" value).
        return [self._mav.sys_status_encode(_SENSORS, _SENSORS, health, 0, voltage_mv, current_ca, remaining,
                                            0, 0, 0, 0, 0, 0)]

    def _msg_extended_sys_state(self, snap):
        return [self._mav.extended_sys_state_encode(mavlink2.MAV_VTOL_STATE_UNDEFINED, int(snap.landed_state))]

    def _msg_home_position(self, snap):
        return [self._mav.home_position_encode(
            int(round(snap.home_lat_deg * _DEGE7_PER_DEG)), int(round(snap.home_lon_deg * _DEGE7_PER_DEG)),
            int(round(snap.home_alt_amsl_m * _MM_PER_M)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            self._t_us())]

    def _msg_highres_imu(self, snap):
        e = self._estimate(snap)
        _, _, alt = self._geodetic(e, snap)
        # R^T m with R = _dcm_body_to_ned_rows(q), on floats (three numbers at 20 Hz).
        r = _dcm_body_to_ned_rows(snap.q_wxyz)
        mx, my, mz = _MAG_FIELD_NED_TUPLE
        mag_body = (r[0] * mx + r[3] * my + r[6] * mz, r[1] * mx + r[4] * my + r[7] * mz,
                    r[2] * mx + r[5] * my + r[8] * mz)
        temp_k = ISA_T0_K - ISA_LAPSE_K_M * alt
        p_hpa = ISA_P0_HPA * (temp_k / ISA_T0_K) ** ISA_EXP
        return [self._mav.highres_imu_encode(self._t_us(), *map(float, e.accel), *map(float, e.rates),
                                             *map(float, mag_body), p_hpa, 0.0, alt, temp_k - KELVIN_OFFSET,
                                             HIGHRES_FIELDS, 0)]

    def _msg_esc(self, name: str, snap) -> list:
        first = int(name[len("ESC_TELEMETRY_"):].split("_TO_")[0]) - 1
        n = len(snap.rotor_speed_rad_s)
        if first >= n:
            return []
        e = self._estimate(snap)
        idx = range(first, first + 4)
        self._esc_count = (self._esc_count + 1) & 0xFFFF
        # ESC telemetry voltage is the ESC's supply (bus) voltage, as BLHeli_32 / AM32 ESCs report it.
        bus_cv = _clip_int(e.voltage_v * _CV_PER_V, 0, UINT16_MAX, 0)
        volt = [bus_cv if i < n else 0 for i in idx]
        cur = [_clip_int(e.esc_current_a[i] * _CA_PER_A, 0, UINT16_MAX, 0) if i < n else 0 for i in idx]
        mah = [_clip_int(self._esc_mah[i], 0, UINT16_MAX, 0) if i < len(self._esc_mah) else 0 for i in idx]
        rpm = [_clip_int(abs(e.rpm[i]), 0, UINT16_MAX, 0) if i < n else 0 for i in idx]
        count = [self._esc_count if i < n else 0 for i in idx]
        # temperature: not simulated; the uint8 degC field has no "unknown" value, 0 is sent.
        encode = getattr(self._mav, name.lower() + "_encode")
        return [encode([0, 0, 0, 0], volt, cur, mah, rpm, count)]

    def _msg_servo_output_raw(self, snap):
        # Output clipped to 0..1, unknown (NaN) as 0 (plain floats: a handful of motors).
        out = [min(max(o, 0.0), 1.0) if o == o else 0.0 for o in map(float, snap.motor_output)]
        # PWM 1000..2000 us for output 0..1 (PX4 PWM_MAIN_MIN/MAX defaults); unused channels 0.
        pwm = [int(round(1000 + 1000 * o)) for o in out[:16]] + [0] * max(0, 16 - len(out))
        return [self._mav.servo_output_raw_encode(self._t_us() & UINT32_MASK, 0, *pwm)]

    def _msg_vfr_hud(self, snap):
        e = self._estimate(snap)
        _, _, alt = self._geodetic(e, snap)
        ground = math.hypot(e.vel[0], e.vel[1])
        hdg = int(float(units.rad_to_deg(e.euler[2])) % 360.0) % 360
        known = [o for o in map(float, snap.motor_output) if o == o]
        # Mean of the known outputs (np.nanmean); none known: unknown (0 after _clip_int).
        throttle = _clip_int(sum(known) / len(known) * 100.0 if known else math.nan, 0, 100, 0)
        # No wind is reported by the face: airspeed = ground speed.
        return [self._mav.vfr_hud_encode(ground, ground, hdg, throttle, alt, float(-e.vel[2]))]

    def _msg_mission_current(self, snap):
        if snap.mission_count <= 0:
            return []
        return [self.mission.mission_current_msg(snap)]

    def _msg_autopilot_version(self, snap):
        uid = (0x5053494D << 32) | self.sysid  # "PSIM" + sysid: stable and unique per simulated vehicle
        return [self._mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
                                                   [0] * 8, 0, 0, uid, [0] * 18)]


__all__ = [
    "MavlinkFace", "NoiseConfig", "ned_to_geodetic", "geodetic_to_ned", "encode_custom_mode",
    "decode_custom_mode", "battery_cell_fields", "DEFAULT_RATES_HZ", "DEFAULT_OUTPUTS", "MODE_TO_PX4",
    "DEFAULT_HOME_LAT_DEG", "DEFAULT_HOME_LON_DEG", "DEFAULT_HOME_ALT_AMSL_M", "LandedState",
]
