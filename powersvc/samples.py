"""Typed telemetry samples: what every source (live MAVLink, .tlog, DataFlash, ULog, the
simulator) is translated into before the core sees it.

Pure data, no I/O. Every physical field carries its unit and frame in its name. A value the
source did not provide (or provided as a sentinel) is NaN, never 0; which fields a source can
never provide is reported separately by the source (``SourceCapabilities``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

NAN = math.nan


def _nan3() -> tuple[float, float, float]:
    return (NAN, NAN, NAN)


@dataclass(frozen=True, slots=True)
class TelemetrySample:
    """One time-stamped snapshot of a vehicle, merged from the latest messages of each kind.

    Frames: NED world (north, east, down), FRD body (forward, right, down), as PX4.
    """

    #: Vehicle clock, seconds (monotonic within one boot; source-specific origin).
    t_s: float
    #: Vehicle id: MAVLink system id, or a name for a log.
    vehicle: str = "1"
    # --- battery -------------------------------------------------------------------------
    voltage_v: float = NAN
    current_a: float = NAN
    #: Charge drawn since boot as the autopilot counts it (mAh -> Ah), NaN if not reported.
    consumed_ah: float = NAN
    consumed_wh: float = NAN
    #: Vehicle time of the battery measurement (voltage, current) this sample carries. A sample
    #: emitted by another message repeats the last one: a filter must not fuse it twice. NaN: the
    #: source does not say (every sample is then a new measurement).
    battery_t_s: float = NAN
    #: Autopilot's own remaining fraction 0..1 (NaN if not reported / -1 sentinel).
    autopilot_remaining: float = NAN
    #: Autopilot's own time-remaining estimate in s (NaN when 0 = unknown).
    autopilot_time_remaining_s: float = NAN
    # --- kinematics ----------------------------------------------------------------------
    pos_ned_m: tuple[float, float, float] = field(default_factory=_nan3)
    vel_ned_m_s: tuple[float, float, float] = field(default_factory=_nan3)
    #: Kinematic acceleration in NED (not specific force), if the source has it.
    acc_ned_m_s2: tuple[float, float, float] = field(default_factory=_nan3)
    #: Attitude quaternion body->NED, (w, x, y, z).
    q_wxyz: tuple[float, float, float, float] = (NAN, NAN, NAN, NAN)
    rates_frd_rad_s: tuple[float, float, float] = field(default_factory=_nan3)
    #: Accelerometer specific force in body FRD (m/s^2), as an IMU reports it.
    accel_frd_m_s2: tuple[float, float, float] = field(default_factory=_nan3)
    #: Height above ground (rangefinder or home altitude), m.
    height_agl_m: float = NAN
    #: Altitude above mean sea level, m.
    alt_amsl_m: float = NAN
    lat_deg: float = NAN
    lon_deg: float = NAN
    airspeed_m_s: float = NAN
    # --- vehicle status ------------------------------------------------------------------
    armed: bool | None = None
    in_air: bool | None = None
    #: Per-motor ESC telemetry where reported (empty tuple when not).
    esc_rpm: tuple[float, ...] = ()
    esc_voltage_v: tuple[float, ...] = ()
    esc_current_a: tuple[float, ...] = ()
    #: Normalised motor outputs 0..1 (SERVO_OUTPUT_RAW / actuator_motors), where reported.
    motor_outputs: tuple[float, ...] = ()
    #: Index of the mission item the vehicle is flying to (MISSION_CURRENT), -1 unknown.
    mission_seq: int = -1

    @property
    def power_w(self) -> float:
        """Measured electrical power V*I (NaN when either is unknown)."""
        return self.voltage_v * self.current_a


@dataclass
class SourceCapabilities:
    """What a source provides and what it lacks (reported, never invented)."""

    name: str
    has: set[str] = field(default_factory=set)
    lacks: dict[str, str] = field(default_factory=dict)  # field -> reason
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        parts = [f"{self.name}: has {', '.join(sorted(self.has)) or 'nothing'}"]
        if self.lacks:
            parts.append("lacks " + "; ".join(f"{k} ({v})" for k, v in sorted(self.lacks.items())))
        return ". ".join(parts)
