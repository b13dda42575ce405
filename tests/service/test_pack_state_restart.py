"""Pack state across restarts through the real service: `powersvc run` subprocesses fed over loopback UDP
by the simulator (hovering, a real discharge, the capacity learned with --capacity-unknown).

One flight, four restarts in order (the learning takes most of the time, so they share it):

1. kill -9 mid-flight and restart on the same state directory: capacity and R0 within their sigma of
   before, with the learned sigma, SoC and t_s continuous;
2. a standby instance (its own, empty state directory) takes the vehicle over from the Zenoh
   ``pack_state`` of the primary after a kill -9 of the primary;
3. a new, full pack after an autopilot reboot is not taken for the old one.

A UDP relay between the simulator and the services plays the MAVLink router that switches the link
from one instance to the other. Zenoh: loopback TCP, multicast scouting off, explicit endpoints.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from powersvc.adapters import zenoh_out as zo
from powersvc.config import ZenohOptions
from powersvc.estimation.battery_ekf import CAPACITY_UNCONFIGURED_REL_SIGMA, SOC_LOADED_SIGMA
from support import network
from support.processes import stop_process
from support.schema import schemas_from_markdown, validate_json

PROFILE = "generic-1500"
#: Simulated seconds per wall second while the filter learns: a minute of hover in ~6 s. The restarts
#: run at real time: a vehicle clock ahead of the wall clock is another clock (a segment "jump").
SPEEDUP = 10.0
#: Hover starts at this SoC: on the steep part of the LiPo OCV curve the capacity is learned in minutes.
INITIAL_SOC = 0.45
WAIT_S = 60.0
#: Streams the engine does not need, off: sped up, the rest stays below the live link's per-vehicle
#: quota (powersvc.adapters.live.VEHICLE_MAX_DATAGRAMS_S), as a real vehicle's stream does.
QUIET_STREAMS = {name: 0.0 for name in ("ATTITUDE_QUATERNION", "HIGHRES_IMU", "ESC_TELEMETRY_1_TO_4",
                                         "ESC_TELEMETRY_5_TO_8", "ESC_TELEMETRY_9_TO_12", "SERVO_OUTPUT_RAW",
                                         "GPS_RAW_INT", "VFR_HUD")}
DOCS = Path(__file__).resolve().parents[2] / "docs" / "schema.md"


#: A well-formed record of vehicle 1 from another profile (f450), battery serial X1: to be ignored.
OTHER_PROFILE_RECORD = json.dumps({
    "schema": "powersvc/pack_state/v1", "vehicle": "1", "profile": "f450", "cells_series": 4, "chemistry": "lipo",
    "nominal_capacity_ah": 5.0, "battery_serial": "X1", "saved_unix_s": 0.0, "t_s": 100.0, "vehicle_t_s": 100.0,
    "consumed_ah": 1.0, "last_current_a": 10.0, "loaded_s": 90.0,
    "state_names": ["soc", "v_rc_v", "r0_ohm", "capacity_ah", "k_p"], "x": [0.5, 0.0, 0.03, 5.0, 1.0],
    "sigma": [0.1, 0.1, 0.01, 0.5, 0.1],
    "covariance": [[0.01, 0, 0, 0, 0], [0, 0.01, 0, 0, 0], [0, 0, 1e-4, 0, 0], [0, 0, 0, 0.25, 0], [0, 0, 0, 0, 0.01]]})


class Relay:
    """UDP relay simulator <-> one service at a time (the MAVLink router that fails over, at whatever
    message comes next: a timed one, or an untimed BATTERY_STATUS whose sample is on the receive clock)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.target: tuple[str, int] | None = None
        self.sim_addr = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="relay", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            try:
                if addr == self.target:
                    if self.sim_addr is not None:
                        self.sock.sendto(data, self.sim_addr)
                else:
                    self.sim_addr = addr
                    if self.target is not None:
                        self.sock.sendto(data, self.target)
            except OSError:
                pass  # the service is down (ICMP port unreachable): the router drops it

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


class Records:
    """Every Zenoh record the services publish, as (wall time, key, record)."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.got: list[tuple[float, str, dict]] = []
        self.sub = zo.subscribe(session, "powersvc/**", self._on)

    def _on(self, r: zo.Received) -> None:
        if isinstance(r.record, dict):
            with self.lock:
                self.got.append((time.monotonic(), r.key, r.record))

    def of(self, topic: str, since: float = 0.0) -> list[dict]:
        with self.lock:
            return [rec for t, k, rec in self.got if k == f"powersvc/1/{topic}" and t >= since]


def start_service(tmp: Path, name: str, udp: int, connect: list[str], listen: str, state_dir: Path):
    cmd = [sys.executable, "-m", "powersvc", "run", "--mavlink", f"udpin:127.0.0.1:{udp}", "--profile", PROFILE,
           "--capacity-unknown", "--state-dir", str(state_dir), "--rate", "4", "--no-mavlink-out",
           "--no-multicast-scouting", "-l", listen]
    for ep in connect:
        cmd += ["-e", ep]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(tmp / f"{name}.err", "w"),
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def kill9(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)


def wait_for(cond, timeout_s: float = WAIT_S) -> bool:
    return network.wait_for(cond, timeout_s, 0.05)


def ep_port() -> str:
    return f"tcp/127.0.0.1:{network.free_port(socket.SOCK_STREAM)}"


def udp_port() -> int:
    return network.free_port(socket.SOCK_DGRAM)


def with_battery(preds: list[dict]) -> list[dict]:
    """The records from the first battery voltage on (before it the filter, and a restore, wait)."""
    return [r for r in preds if r["soc"] is not None]


def learned(rec: dict) -> bool:
    """A pack_state record whose capacity sigma is far below the unconfigured prior's (learned)."""
    i = rec["state_names"].index("capacity_ah")
    return rec["sigma"][i] < 0.3 * CAPACITY_UNCONFIGURED_REL_SIGMA * rec["x"][i]


class PacedSim:
    """The simulator (a hovering vehicle, its MAVLink face) ticked in a thread at a speed-up that can
    change while it runs (``speed``; the pacing is re-anchored, the simulated clock goes on)."""

    def __init__(self, relay_port: int, *, initial_soc: float, seed: int, speed: float) -> None:
        from sim.mavlink_face import MavlinkFace, TelemetryConfig
        from sim.runner import Runner
        from sim.vehicle import SimVehicle

        veh = SimVehicle(PROFILE, sysid=1, seed=seed, initial_soc=initial_soc)
        self.face = MavlinkFace(veh, [f"udpout:127.0.0.1:{relay_port}"], sysid=1,
                                telemetry=TelemetryConfig(rates_hz=QUIET_STREAMS))
        veh.arm()
        veh.takeoff(10.0)
        self.runner = Runner([veh], [self.face])
        self.speed = speed
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="paced-sim", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        r = self.runner
        speed, w0, s0 = self.speed, time.monotonic(), r.t_s
        while not self._stop.is_set():
            if self.speed != speed:
                speed, w0, s0 = self.speed, time.monotonic(), r.t_s
            r.tick()
            ahead = w0 + (r.t_s - s0) / speed - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.face.close()


def test_kill_mid_flight_restart_standby_takeover_and_new_pack(tmp_path):
    schemas = schemas_from_markdown(DOCS.read_text(encoding="utf-8"))
    test_ep = ep_port()
    session = zo.open_session(ZenohOptions(mode="peer", listen=(test_ep,), multicast_scouting=False))
    records = Records(session)
    relay = Relay()
    procs: list[subprocess.Popen] = []
    sim = None
    state_a, state_b = tmp_path / "state-a", tmp_path / "state-b"
    err = lambda name: (tmp_path / f"{name}.err").read_text()[-3000:]  # noqa: E731
    peers = lambda: len(list(session.info.peers_zid()))  # noqa: E731
    try:
        # what the state directory holds before: a torn file and a record of another profile
        state_a.mkdir()
        (state_a / "pack-1.json").write_text('{"schema": "powersvc/pack_state/v1", "vehicle": "1", "x": [0.5,')
        other = dict(json.loads(OTHER_PROFILE_RECORD), saved_unix_s=time.time() - 5.0)
        (state_a / "pack-1-sn-X1.json").write_text(json.dumps(other))
        sim = PacedSim(relay.port, initial_soc=INITIAL_SOC, seed=3, speed=SPEEDUP)
        # ---- primary (learns the pack, saves it on disk and Zenoh) and a standby (no telemetry yet) --------
        udp_a, ep_a, udp_b, ep_b = udp_port(), ep_port(), udp_port(), ep_port()
        procs.append(primary := start_service(tmp_path, "primary", udp_a, [test_ep], ep_a, state_a))
        relay.target = ("127.0.0.1", udp_a)
        procs.append(standby := start_service(tmp_path, "standby", udp_b, [test_ep, ep_a], ep_b, state_b))
        assert wait_for(lambda: peers() >= 2), err("standby")
        assert wait_for(lambda: any(learned(r) for r in records.of("pack_state"))), err("primary")
        assert wait_for(lambda: (state_a / "pack-1.json").exists())
        for rec in records.of("pack_state"):
            assert validate_json(rec, schemas["powersvc/pack_state/v2"]) == []
        # the torn file and the other profile's record were ignored with a warning, the service ran on
        log_primary = (tmp_path / "primary.err").read_text()
        assert "pack state" in log_primary and "ignored" in log_primary and "profile 'f450'" in log_primary
        assert not any("restored" in f for r in records.of("prediction") for f in r["flags"])
        # real time from here on; the kill comes after a save made at real time
        sim.speed = 1.0
        t_real = time.monotonic()
        assert wait_for(lambda: len(records.of("pack_state", t_real + 0.5)) >= 1), err("primary")
        time.sleep(1.0)
        before = records.of("prediction")[-1]
        saved = json.loads((state_a / "pack-1.json").read_text())
        kill9(primary)

        # ---- 1. restart on the same state directory (kill -9: no shutdown save) ------------------------
        t_kill = time.monotonic()
        udp_a2 = udp_port()
        procs.append(restarted := start_service(tmp_path, "restarted", udp_a2, [test_ep, ep_b], ep_port(), state_a))
        relay.target = ("127.0.0.1", udp_a2)
        assert wait_for(lambda: len(with_battery(records.of("prediction", t_kill))) >= 3), err("restarted")
        after = with_battery(records.of("prediction", t_kill))[0]
        bb, ab = before["battery"], after["battery"]
        i_q, i_r = saved["state_names"].index("capacity_ah"), saved["state_names"].index("r0_ohm")
        assert "pack_state_restored" in after["flags"], (after["flags"], err("restarted"))
        # capacity and R0 within their sigma of the last record before the kill, and of the saved state
        assert abs(ab["capacity_ah"] - bb["capacity_ah"]) < bb["capacity_sigma_ah"]
        assert abs(ab["capacity_ah"] - saved["x"][i_q]) < saved["sigma"][i_q]
        assert abs(ab["r0_ohm"] - bb["r0_ohm"]) < saved["sigma"][i_r]
        assert abs(ab["r0_ohm"] - saved["x"][i_r]) < saved["sigma"][i_r]
        # the learned sigma goes on, not the prior's (the issue: 3.39 -> 4.07 Ah with the prior's sigma)
        assert ab["capacity_sigma_ah"] < 1.5 * bb["capacity_sigma_ah"]
        # t_s goes on (same boot); SoC continuous: the filter's own sigma, not a fresh loaded-voltage one,
        # and on the discharge line of the last 20 s (real time) before the kill
        assert after["t_s"] > before["t_s"]
        assert after["soc_sigma"] < SOC_LOADED_SIGMA
        ref = next(r for r in records.of("prediction") if r["soc"] is not None and r["t_s"] >= before["t_s"] - 20.0)
        rate = (before["soc"] - ref["soc"]) / (before["t_s"] - ref["t_s"])
        expect = before["soc"] + rate * (after["t_s"] - before["t_s"])
        assert abs(after["soc"] - expect) < 0.03, (after["soc"], expect)
        assert records.of("state", t_kill)[-1]["pack_state"]["restored"] == "full"

        # ---- 2. the standby takes over from the Zenoh pack_state it received --------------------------
        time.sleep(1.0)
        last_primary = records.of("prediction")[-1]
        assert not any(state_b.glob("pack-*.json"))  # the standby never had this vehicle: nothing on its disk
        kill9(restarted)
        t_over = time.monotonic()
        relay.target = ("127.0.0.1", udp_b)
        assert wait_for(lambda: len(with_battery(records.of("prediction", t_over))) >= 3), err("standby")
        taken = with_battery(records.of("prediction", t_over))[0]
        assert "pack_state_restored" in taken["flags"], (taken["flags"], err("standby"))
        lb, tb = last_primary["battery"], taken["battery"]
        assert abs(tb["capacity_ah"] - lb["capacity_ah"]) < lb["capacity_sigma_ah"]
        assert tb["capacity_sigma_ah"] < 1.5 * lb["capacity_sigma_ah"]
        assert abs(taken["soc"] - last_primary["soc"]) < 0.03
        assert stop_process(standby) == 0, err("standby")  # SIGTERM: saved on shutdown
        assert (state_b / "pack-1.json").exists()

        # ---- 3. a new, full pack after a reboot (new boot: the clock restarts) ------------------------
        sim.close()
        sim = None
        old_soc = json.loads((state_a / "pack-1.json").read_text())["x"][0]
        sim = PacedSim(relay.port, initial_soc=1.0, seed=4, speed=1.0)
        udp_a3 = udp_port()
        t_new = time.monotonic()
        procs.append(start_service(tmp_path, "newpack", udp_a3, [test_ep], ep_port(), state_a))
        relay.target = ("127.0.0.1", udp_a3)
        assert wait_for(lambda: with_battery(records.of("prediction", t_new))), err("newpack")
        first = with_battery(records.of("prediction", t_new))[0]
        assert first["soc"] > 0.9 > old_soc + 0.2, (first["soc"], old_soc)   # the OCV of the new pack
        assert "pack_state_restored" not in first["flags"] and "pack_prior_restored" in first["flags"]
        assert first["t_s"] < 30.0                                          # a new engine clock
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                kill9(p)
        if sim is not None:
            sim.close()
        relay.close()
        records.sub.undeclare()
        session.close()
