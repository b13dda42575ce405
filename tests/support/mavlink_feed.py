"""Test senders of MAVLink 2 telemetry over loopback UDP: one vehicle's 10 Hz stream, and a flood.

Frames are packed with pymavlink and written with a plain socket (no pymavlink connection on the
sending side: a flood thread must cost little of the interpreter the service under test runs in).
"""
from __future__ import annotations

import socket
import threading
import time

from powersvc.adapters.mavlink_decode import mavlink, new_mavlink

#: Telemetry interval of the fake vehicle (s): a 10 Hz stream group, as an autopilot sends.
TELEMETRY_DT_S = 0.1
#: The vehicle's clock at its first burst (ms since boot): a vehicle some time after power-on.
BOOT_MS0 = 10_000


def packer(sysid: int, compid: int = 1):
    mav = new_mavlink()
    mav.srcSystem, mav.srcComponent = sysid, compid
    return mav


class UdpVehicle:
    """A quadrotor hovering at 10 m on system id ``sysid``: ``burst()`` sends one stream group
    (HEARTBEAT once a second, ATTITUDE, EXTENDED_SYS_STATE, LOCAL_POSITION_NED, BATTERY_STATUS)."""

    def __init__(self, port: int, sysid: int, *, compid: int = 1) -> None:
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mav = packer(sysid, compid)
        self.k = 0

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def burst(self) -> None:
        m, k = self.mav, self.k
        t_ms = BOOT_MS0 + int(k * TELEMETRY_DT_S * 1000)
        if k % 10 == 0:
            self.send(m.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                         mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, mavlink.MAV_STATE_ACTIVE))
        self.send(m.attitude_encode(t_ms, 0.01, 0.02, 0.0, 0.0, 0.0, 0.0))
        self.send(m.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_IN_AIR))
        self.send(m.local_position_ned_encode(t_ms, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0))
        # 4S at 3.9 V/cell, 20 A (BATTERY_STATUS: mV per cell, UINT16_MAX = no cell; cA)
        self.send(m.battery_status_encode(0, 0, 1, 2500, [3900] * 4 + [65535] * 6, 2000, -1, -1, 80))
        self.k += 1

    def close(self) -> None:
        self.sock.close()


class Flood(threading.Thread):
    """``rate_hz`` datagrams/s (valid ATTITUDE frames of system id ``sysid``, or ``payload``) to
    ``port`` until ``stop()``; ``n_sent`` counts them."""

    def __init__(self, port: int, sysid: int, rate_hz: float, *, payload: bytes | None = None) -> None:
        super().__init__(daemon=True, name=f"flood-{sysid}")
        m = packer(sysid)
        self.payload = payload if payload is not None else m.attitude_encode(1000, 0.0, 0.0, 0.0, 0, 0, 0).pack(m)
        self.addr = ("127.0.0.1", port)
        self.rate_hz = rate_hz
        self.n_sent = 0
        self._stop_evt = threading.Event()

    def run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t0 = time.monotonic()
        try:
            while not self._stop_evt.is_set():
                due = int((time.monotonic() - t0) * self.rate_hz)
                for _ in range(max(0, due - self.n_sent)):
                    sock.sendto(self.payload, self.addr)
                    self.n_sent += 1
                time.sleep(0.002)
        finally:
            sock.close()

    def stop(self) -> None:
        self._stop_evt.set()
        self.join(5.0)
