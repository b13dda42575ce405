"""Test helpers for log files: a small .tlog built with pymavlink, record boundaries of the real
DataFlash / ULog files, short slices of them, and running ``powersvc replay`` in-process."""
from __future__ import annotations

import contextlib
import io
import json
import math
import struct
from dataclasses import dataclass

from powersvc import cli
from powersvc.adapters import mavlink_decode as md
from powersvc.adapters.logs import ULOG_HEADER_LEN, DataFlashScan
from powersvc.adapters.mavlink_decode import mavlink

#: A plausible tlog wall-clock origin (2023-11-14), microseconds.
T0_US = 1_700_000_000_000_000


def tlog_bytes(n_ticks: int = 100, *, sysid: int = 1, dt_us: int = 100_000, land_at_tick: int | None = None) -> bytes:
    """10 Hz ticks of HEARTBEAT, ATTITUDE, LOCAL_POSITION_NED, BATTERY_STATUS, as a GCS logs them.

    ``land_at_tick``: from that tick on the vehicle is on the ground and disarmed (EXTENDED_SYS_STATE
    landed_state ON_GROUND, HEARTBEAT without the armed flag); before it in the air and armed."""
    m = md.new_mavlink()
    m.srcSystem, m.srcComponent = sysid, 1
    out = io.BytesIO()

    def rec(msg, t_us):
        out.write(struct.pack(">Q", t_us) + msg.pack(m))

    for k in range(n_ticks):
        boot_ms, t = 5000 + 100 * k, T0_US + dt_us * k
        landed = land_at_tick is not None and k >= land_at_tick
        if k % 10 == 0 or k == land_at_tick:
            rec(m.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                   0 if landed else mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, 3 if landed else 4), t)
        if land_at_tick is not None:
            rec(m.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_ON_GROUND if landed
                                            else mavlink.MAV_LANDED_STATE_IN_AIR), t)
        rec(m.attitude_encode(boot_ms, 0.01, -0.02, 1.0, 0.0, 0.0, 0.1), t)
        rec(m.local_position_ned_encode(boot_ms, 0.5 * k, 0.0, -5.0, 5.0, 0.0, 0.0), t)
        rec(m.battery_status_encode(0, 0, 0, 2500, [3950] * 4 + [65535] * 6, 1500 + 10 * k, 100 + k, 50 + k,
                                    80, 0), t)
    return out.getvalue()


def dataflash_record_offsets(data: bytes, name: str) -> list[int]:
    """File offsets of the records named ``name`` in a binary DataFlash log."""
    scan = DataFlashScan(data)
    return [o for f, offs in scan.groups if f.name == name for o in offs]


def dataflash_boundary(data: bytes, at: int) -> int:
    """The first record boundary at or after byte ``at`` of a binary DataFlash log."""
    scan = DataFlashScan(data)
    return min(o for _, offs in scan.groups for o in offs if o >= at)


def ulog_boundary(data: bytes, at: int) -> int:
    """The first ULog message boundary at or after byte ``at`` (message framing: uint16 size, type)."""
    pos = ULOG_HEADER_LEN
    while pos < at:
        pos += 3 + (data[pos] | (data[pos + 1] << 8))
    return pos


@dataclass
class Replay:
    rc: int
    stdout: str
    stderr: str

    @property
    def summary(self) -> dict:
        return json.loads(self.stdout) if self.stdout.strip().startswith("{") else {}


def replay(path, *extra: str) -> Replay:
    """``powersvc replay PATH --json`` through the real CLI entry point, in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(["replay", str(path), "--profile", "generic-1500", "--no-progress", "--jobs", "1",
                       "--json", *extra])
    return Replay(rc, out.getvalue(), err.getvalue())


def sane_summary(s: dict) -> bool:
    """Every figure a replay summary states is unknown (None) or sane: no negative span or count."""
    d = s.get("duration_s")
    ok = d is None or (math.isfinite(d) and d >= 0.0)
    ok &= all(s.get(k, 0) >= 0 for k in ("n_samples", "n_predictions", "n_errors", "skipped_bytes"))
    ok &= all(v > 0 for v in s.get("dropped", {}).values())
    e = s.get("energy_used_wh")
    return bool(ok and (e is None or math.isfinite(e)))
