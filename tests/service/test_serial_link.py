"""The serial link: MAVLink through a pseudo-terminal pair into the real Service, a device that
disappears, and a device missing at start-up (through the CLI: one line, exit code 2)."""
from __future__ import annotations

import os
import select
import subprocess
import sys
import threading
import time
import tty

import pytest

from powersvc import service as svc_mod
from powersvc.adapters.live import RECONNECT_BACKOFF_MIN_S
from powersvc.adapters.mavlink_decode import mavlink
from powersvc.config import ServiceConfig
from support.mavlink_feed import TELEMETRY_DT_S, packer
from support.udp_service import Outputs

PROFILE = "generic-1500"
#: A common telemetry-radio baud rate (SiK radios' default, 57600).
BAUD = 57600


class PtyVehicle(threading.Thread):
    """A fake autopilot on the master side of a pty: 10 Hz telemetry from system id 1; reads (and
    discards) what the service writes back, so that the pty buffer never fills."""

    def __init__(self, master_fd: int) -> None:
        super().__init__(daemon=True, name="pty-vehicle")
        self.fd = master_fd
        self.mav = packer(1)
        self.stop_evt = threading.Event()
        self.n_bursts = 0
        self.n_read = 0

    def run(self) -> None:
        m = self.mav
        next_t = time.monotonic()
        while not self.stop_evt.is_set():
            r, _, _ = select.select([self.fd], [], [], max(0.0, next_t - time.monotonic()))
            if r:
                try:
                    self.n_read += len(os.read(self.fd, 4096))
                except OSError:
                    return
                continue
            t_ms = 10_000 + int(self.n_bursts * TELEMETRY_DT_S * 1000)
            frames = [m.attitude_encode(t_ms, 0.01, 0.02, 0.0, 0.0, 0.0, 0.0),
                      m.local_position_ned_encode(t_ms, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0),
                      m.battery_status_encode(0, 0, 1, 2500, [3900] * 4 + [65535] * 6, 2000, -1, -1, 80)]
            if self.n_bursts % 10 == 0:
                frames.insert(0, m.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                    mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, mavlink.MAV_STATE_ACTIVE))
            try:
                os.write(self.fd, b"".join(f.pack(m) for f in frames))
            except OSError:
                return
            self.n_bursts += 1
            next_t += TELEMETRY_DT_S


def test_service_reads_mavlink_from_a_serial_device_and_survives_its_loss():
    master, slave = os.openpty()
    tty.setraw(slave)  # no line discipline between the two ends (pyserial sets raw mode too)
    device = os.ttyname(slave)
    outs = Outputs()
    svc = svc_mod.Service(ServiceConfig(mavlink=f"{device},{BAUD}", profile=PROFILE, zenoh_enabled=False,
                                        mavlink_out=False), zenoh_output=outs)
    veh = PtyVehicle(master)
    try:
        assert type(svc.source.conn).__name__ == "mavserial"  # pymavlink's serial link, through pyserial
        veh.start()
        t_end = time.monotonic() + 10.0
        while time.monotonic() < t_end and len(outs.records.get("1", [])) < 3:
            svc.step(min(0.05, svc.poll_timeout_s()))
        recs = outs.records.get("1", [])
        assert len(recs) >= 3
        assert recs[-1].power_measured_w == pytest.approx(4 * 3.9 * 20.0)  # 15.6 V x 20 A from the frames
        assert recs[-1].t_s > recs[0].t_s
        assert veh.n_read > 0  # the service wrote back (its mission request) on the same device
        # The device goes away (the fake autopilot's end closes, as an unplugged USB adapter): the
        # link is dropped and retried with backoff; the loop goes on.
        veh.stop_evt.set()
        veh.join(2.0)
        os.close(master)
        master = -1
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end and svc.source.connected:
            svc.step(0.05)
        assert not svc.source.connected
        n_before = len(outs.records["1"])
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end and (svc.source._backoff_s <= RECONNECT_BACKOFF_MIN_S
                                            or len(outs.records["1"]) <= n_before):
            svc.step(min(0.05, svc.poll_timeout_s()))
        assert svc.source._backoff_s > RECONNECT_BACKOFF_MIN_S  # a reconnect was tried, failed, backs off
        assert len(outs.records["1"]) > n_before  # the vehicle's records go on meanwhile (from its last state)
    finally:
        veh.stop_evt.set()
        svc.close()
        if master >= 0:
            os.close(master)
        os.close(slave)


def test_missing_serial_device_is_one_line_exit_2(tmp_path):
    missing = tmp_path / "ttyUSB-not-there"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    r = subprocess.run([sys.executable, "-m", "powersvc", "run", "--mavlink", f"{missing},{BAUD}",
                        "--profile", PROFILE, "--no-zenoh", "--duration", "5"],
                       capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr and len(err) == 1, r.stderr
    assert str(missing) in err[0]
