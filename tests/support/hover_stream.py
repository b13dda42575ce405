"""A plausible 10 Hz MAVLink telemetry stream of a hovering 4S quadrotor (generic-1500), message by
message, for the validation and clock tests: the good vehicle beside forged or random frames.

Hover at 5 m on 11 A (the profile's hover power, ~170 W, at ~15.4 V) from its 4S 4 Ah pack.
"""
from __future__ import annotations

import math
import struct

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters.mavlink_decode import mavlink

TICK_S = 0.1
HOVER_CURRENT_A = 11.0
CELLS = 4
#: Cell voltage under the hover load at the start, V (a 4S pack ~75 % charged, sagging ~0.1 V/cell).
CELL_V0 = 3.85
#: Cell voltage slope under constant load, V/s (a 4 Ah pack at 11 A: ~0.3 V/cell over 20 min).
CELL_V_SLOPE = -0.3 / 1200.0
T0_US = 1_700_000_000_000_000  # a plausible tlog wall-clock origin (2023-11-14)


def new_mav(sysid: int = 1, compid: int = 1):
    m = md.new_mavlink()
    m.srcSystem, m.srcComponent = sysid, compid
    return m


def tick(mav, k: int, *, boot_ms: int | None = None) -> list:
    """The messages of tick ``k`` (boot time 10 s + k ticks unless ``boot_ms``)."""
    ms = 10_000 + int(round(k * TICK_S * 1000)) if boot_ms is None else boot_ms
    out = []
    if k % 10 == 0:
        out.append(mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                        mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4))
        out.append(mav.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_IN_AIR))
    out.append(mav.attitude_encode(ms, 0.01, -0.01, 0.2, 0.0, 0.0, 0.0))
    out.append(mav.local_position_ned_encode(ms, 0.0, 0.0, -5.0, 0.0, 0.0, 0.0))
    if k % 2 == 0:
        cell_mv = int(round(1000.0 * (CELL_V0 + CELL_V_SLOPE * k * TICK_S)))
        out.append(mav.battery_status_encode(0, 0, 0, 2500, [cell_mv] * CELLS + [65535] * 6,
                                             int(HOVER_CURRENT_A * 100), -1, -1, 75, 0))
    return out


def packed(mav, msgs) -> list[bytes]:
    return [m.pack(mav) for m in msgs]


def tlog_record(buf: bytes, t_us: int) -> bytes:
    """One .tlog record: big-endian uint64 UNIX time in us, then the MAVLink packet."""
    return struct.pack(">Q", t_us) + buf


def write_tlog(path, n_ticks: int, *, inject=None) -> None:
    """A .tlog of ``n_ticks`` ticks; ``inject(mav, k)`` may return extra messages for tick k
    (written after the tick's own)."""
    mav = new_mav()
    with open(path, "wb") as f:
        for k in range(n_ticks):
            t_us = T0_US + int(k * TICK_S * 1e6)
            extra = inject(mav, k) if inject is not None else []
            for m in tick(mav, k) + list(extra or []):
                f.write(tlog_record(m.pack(mav), t_us))


def forged_local_position(mav, boot_ms: int = 2**32 - 2):
    """The issue's reproducer: one LOCAL_POSITION_NED with time_boot_ms = 2**32 - 2."""
    return mav.local_position_ned_encode(boot_ms, 0.0, 0.0, -5.0, 0.0, 0.0, 0.0)


def inf_roll_attitude(mav, boot_ms: int = 1000):
    """The issue's reproducer: attitude_encode(1000, inf, 0, 0, 0, 0, 0)."""
    return mav.attitude_encode(boot_ms, math.inf, 0.0, 0.0, 0.0, 0.0, 0.0)
