"""Protocol tests of the simulator's MAVLink face (sim/mavlink_face.py) against pymavlink and MAVSDK 4.1.0.

The pymavlink tests run in lockstep in the test thread: step the fake vehicle, call face.service(t), drain the
client socket (loopback UDP delivers synchronously, so no wall-time waits). Rates are counted in SIMULATION time.
"""
from __future__ import annotations

import asyncio
import math
import struct
import threading
import time

import numpy as np
import pytest

from sim.api import FlightMode, LandedState
from sim.mavlink_face import (DEFAULT_RATES_HZ, EARTH_RADIUS_M, MavlinkFace, NoiseConfig, TelemetryConfig, TlogOutput,
                              battery_cell_fields, decode_custom_mode, encode_custom_mode, geodetic_to_ned,
                              ned_to_geodetic)
from sim.params import decode_value, encode_value
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from support import network
from support.fake_vehicle import HOME, FakeVehicle


DT = 0.02
KEY = bytes(range(32))


class Rig:
    """A face + fake vehicle + one pymavlink client (GCS 255/190) on a loopback port chosen by the kernel."""

    def __init__(self, signing_key=None, client_key=None, tlog_path=None, rates_hz=None, clock=time.monotonic,
                 noise=None, n_motors=4, tlog_epoch_s=None):
        self.client = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190,
                                                 dialect="ardupilotmega")
        if client_key is not None:
            self.client.setup_signing(client_key, sign_outgoing=True)
        port = self.client.port.getsockname()[1]
        self.vehicle = FakeVehicle(n_motors=n_motors)
        if clock == "sim":
            def clock():  # protocol timeouts follow simulation time (lockstep tests run far faster than real time)
                return self.t
        self.face = MavlinkFace(self.vehicle, [f"udpout:127.0.0.1:{port}"], rng=np.random.default_rng(7),
                                telemetry=TelemetryConfig(rates_hz, noise if noise is not None else NoiseConfig.zero()),
                                signing_key=signing_key, clock=clock,
                                tlog=TlogOutput(tlog_path, tlog_epoch_s) if tlog_path else None)
        self.t = 0.0
        self.rx: list[tuple[float, object]] = []
        self.run(0.1)  # first heartbeat lets the udpin client learn the face's address

    def run(self, seconds: float):
        for _ in range(int(round(seconds / DT))):
            self.vehicle.step(DT)
            self.t += DT
            self.face.service(self.t)
            self.drain()

    def drain(self):
        while (m := self.client.recv_msg()) is not None:
            self.rx.append((self.t, m))

    def mark(self) -> int:
        return len(self.rx)

    def since(self, mark: int, mtype: str) -> list:
        return [m for _, m in self.rx[mark:] if m.get_type() == mtype]

    def wait(self, mtype: str, cond=lambda m: True, max_sim_s: float = 2.0, mark: int | None = None):
        start = self.mark() if mark is None else mark
        for _ in range(int(max_sim_s / DT) + 1):
            for m in self.since(start, mtype):
                if cond(m):
                    return m
            self.run(DT)
        raise AssertionError(f"no {mtype} within {max_sim_s} s sim")

    def command(self, cmd: int, *params: float, target=1):
        p = list(params) + [0.0] * (7 - len(params))
        mark = self.mark()
        self.client.mav.command_long_send(target, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, mark=mark)

    def close(self):
        self.face.close()
        self.client.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


# ---- pure functions ---------------------------------------------------------------------------------------
def test_custom_mode_encoding_matches_px4():
    # docs/reference.md §8: custom_mode = main << 16 | sub << 24; AUTO = 4 with MISSION 4, LOITER 3 ...
    assert encode_custom_mode(FlightMode.MISSION) == (4 << 16) | (4 << 24)
    assert encode_custom_mode(FlightMode.HOLD) == (4 << 16) | (3 << 24)
    assert encode_custom_mode(FlightMode.OFFBOARD) == 6 << 16
    assert encode_custom_mode(FlightMode.POSCTL) == 3 << 16
    for mode in FlightMode:
        assert decode_custom_mode(encode_custom_mode(mode)) is mode
    assert decode_custom_mode(2 << 16) is None  # ALTCTL is not simulated


def test_flat_earth_reference_and_round_trip():
    # One arc-minute of latitude on PX4's sphere (R = 6371 km) is R * pi / 10800 m.
    arcmin_m = EARTH_RADIUS_M * math.pi / 10800.0
    lat, lon, alt = ned_to_geodetic(arcmin_m, 0.0, -10.0, *HOME)
    assert lat == pytest.approx(HOME[0] + 1 / 60, abs=1e-12)
    assert lon == pytest.approx(HOME[1], abs=1e-12)
    assert alt == pytest.approx(HOME[2] + 10.0)
    n = np.array([-500.0, 0.0, 1234.5])
    e = np.array([300.0, -800.0, 5.0])
    back = geodetic_to_ned(*ned_to_geodetic(n, e, np.zeros(3), *HOME), *HOME)
    np.testing.assert_allclose(back[0], n, atol=1e-6)
    np.testing.assert_allclose(back[1], e, atol=1e-6)


def test_battery_cells_sentinels_and_overflow():
    cells = battery_cell_fields(16.8)
    assert cells[0] == 16800 and cells[1:] == [65535] * 9
    # > 65.534 V: cell 0 saturates at UINT16_MAX-1 and the rest goes to cell 1 (common.xml BATTERY_STATUS).
    cells = battery_cell_fields(100.0)
    assert cells[:2] == [65534, 100000 - 65534] and cells[2:] == [65535] * 8
    assert battery_cell_fields(float("nan")) == [65535] * 10


def test_px4_bytewise_int_encoding():
    wire = encode_value(6, mavlink2.MAV_PARAM_TYPE_INT32)
    assert struct.pack("<f", wire) == struct.pack("<i", 6)
    assert decode_value(wire, mavlink2.MAV_PARAM_TYPE_INT32) == 6
    assert encode_value(2.5, mavlink2.MAV_PARAM_TYPE_REAL32) == 2.5


# ---- heartbeat, commands ----------------------------------------------------------------------------------
def test_heartbeat_fields_and_arm(rig):
    hb = rig.wait("HEARTBEAT", max_sim_s=1.5)
    assert hb.type == mavlink2.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mavlink2.MAV_STATE_STANDBY
    assert rig.client.target_system == 1 and rig.rx[0][1].get_srcComponent() == 1
    ack = rig.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    mark = rig.mark()
    hb = rig.wait("HEARTBEAT", mark=mark, max_sim_s=1.5)
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mavlink2.MAV_STATE_ACTIVE
    assert decode_custom_mode(hb.custom_mode) is FlightMode.POSCTL


def test_takeoff_nan_uses_mis_takeoff_alt_and_amsl_param7(rig):
    rig.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack = rig.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    assert rig.vehicle.calls[-1] == "takeoff(2.5)"  # PX4 MIS_TAKEOFF_ALT default
    ack = rig.command(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, HOME[2] + 10.0)
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    assert rig.vehicle.calls[-1] == "takeoff(10.0)"
    rig.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR, max_sim_s=15)
    mark = rig.mark()
    hb = rig.wait("HEARTBEAT", mark=mark, max_sim_s=1.5)
    assert decode_custom_mode(hb.custom_mode) is FlightMode.HOLD


def test_unknown_malformed_and_foreign_commands(rig):
    assert rig.command(31000).result == mavlink2.MAV_RESULT_UNSUPPORTED  # MAV_CMD_USER_1
    assert rig.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, math.nan).result == mavlink2.MAV_RESULT_DENIED
    assert not rig.vehicle.armed
    assert rig.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 99, 0).result == mavlink2.MAV_RESULT_DENIED
    assert rig.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 4, 77).result == mavlink2.MAV_RESULT_DENIED
    assert rig.command(mavlink2.MAV_CMD_DO_SET_MODE, math.nan, 4, 4).result == mavlink2.MAV_RESULT_DENIED
    assert rig.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 2, 0).result == mavlink2.MAV_RESULT_UNSUPPORTED
    assert rig.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, math.nan).result == mavlink2.MAV_RESULT_DENIED
    assert rig.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 30, math.nan).result == mavlink2.MAV_RESULT_DENIED
    # Takeoff while disarmed: the vehicle's DENIED is passed through.
    assert rig.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)).result == mavlink2.MAV_RESULT_DENIED
    # A command for another system gets no ACK at all.
    mark = rig.mark()
    rig.client.mav.command_long_send(42, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    rig.run(0.5)
    assert not rig.since(mark, "COMMAND_ACK") and not rig.vehicle.armed
    assert rig.face.stats["handler_errors"] == 0


def test_force_disarm_in_air(rig):
    rig.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    rig.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    rig.run(1.0)
    assert rig.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mavlink2.MAV_RESULT_DENIED
    assert rig.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == mavlink2.MAV_RESULT_ACCEPTED
    assert rig.vehicle.calls[-1] == "disarm(force=True)"


def test_repeated_request_message(rig):
    for _ in range(3):
        mark = rig.mark()
        ack = rig.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        av = rig.wait("AUTOPILOT_VERSION", mark=mark, max_sim_s=0.1)
        assert av.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        assert av.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    mark = rig.mark()
    assert rig.command(mavlink2.MAV_CMD_REQUEST_MESSAGE,
                       mavlink2.MAVLINK_MSG_ID_HOME_POSITION).result == mavlink2.MAV_RESULT_ACCEPTED
    home = rig.wait("HOME_POSITION", mark=mark, max_sim_s=0.1)
    assert (home.latitude, home.longitude, home.altitude) == (473977420, 85455940, 488000)
    assert rig.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, 9999).result == mavlink2.MAV_RESULT_UNSUPPORTED


def test_set_message_interval_counts_in_sim_time(rig):
    def count(seconds):
        mark = rig.mark()
        rig.run(seconds)
        return len(rig.since(mark, "ATTITUDE"))

    assert abs(count(10.0) - 10.0 * DEFAULT_RATES_HZ["ATTITUDE"]) <= 2
    assert rig.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAVLINK_MSG_ID_ATTITUDE,
                       200000).result == mavlink2.MAV_RESULT_ACCEPTED
    assert abs(count(10.0) - 50) <= 2
    rig.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert count(3.0) == 0
    rig.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAVLINK_MSG_ID_ATTITUDE, 0)
    assert abs(count(5.0) - 100) <= 2
    mark = rig.mark()
    rig.command(mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink2.MAVLINK_MSG_ID_ATTITUDE)
    assert rig.wait("MESSAGE_INTERVAL", mark=mark, max_sim_s=0.1).interval_us == 50000


def test_time_going_backwards_keeps_streaming(rig):
    rig.run(2.0)
    rig.t = 0.5  # a runner reset
    mark = rig.mark()
    rig.run(2.0)
    assert 35 <= len(rig.since(mark, "ATTITUDE")) <= 42


# ---- parameters -------------------------------------------------------------------------------------------
def test_param_set_get_list(rig):
    mark = rig.mark()
    rig.client.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 7.5, mavlink2.MAV_PARAM_TYPE_REAL32)
    pv = rig.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", mark=mark)
    assert pv.param_value == 7.5 and rig.vehicle.params()["MIS_TAKEOFF_ALT"] == 7.5
    # int32 parameter, PX4 bytewise: the float field carries the int bits.
    mark = rig.mark()
    rig.client.mav.param_set_send(1, 1, b"BAT1_N_CELLS", encode_value(6, 6), mavlink2.MAV_PARAM_TYPE_INT32)
    pv = rig.wait("PARAM_VALUE", lambda m: m.param_id == "BAT1_N_CELLS", mark=mark)
    assert pv.param_type == mavlink2.MAV_PARAM_TYPE_INT32 and decode_value(pv.param_value, 6) == 6
    # A value the vehicle rejects is echoed with the value still in effect.
    mark = rig.mark()
    rig.client.mav.param_set_send(1, 1, b"BAT1_N_CELLS", encode_value(99, 6), mavlink2.MAV_PARAM_TYPE_INT32)
    pv = rig.wait("PARAM_VALUE", lambda m: m.param_id == "BAT1_N_CELLS", mark=mark)
    assert decode_value(pv.param_value, 6) == 6
    mark = rig.mark()
    rig.client.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    pv = rig.wait("PARAM_VALUE", mark=mark)
    assert pv.param_id == "MIS_TAKEOFF_ALT" and pv.param_value == 7.5
    index = pv.param_index
    mark = rig.mark()
    rig.client.mav.param_request_read_send(1, 1, b"", index)
    assert rig.wait("PARAM_VALUE", mark=mark).param_id == "MIS_TAKEOFF_ALT"
    mark = rig.mark()
    rig.client.mav.param_request_list_send(1, 1)
    rig.run(0.1)
    values = rig.since(mark, "PARAM_VALUE")
    n = len(rig.vehicle.params())
    assert len(values) == n and sorted(v.param_index for v in values) == list(range(n))
    assert {v.param_id for v in values} >= {"MIS_TAKEOFF_ALT", "RTL_RETURN_ALT", "MPC_XY_CRUISE", "BAT1_CAPACITY",
                                            "BAT1_V_EMPTY", "BAT1_V_CHARGED", "COM_LOW_BAT_ACT"}
    # NAV_TAKEOFF with NaN altitude now uses the new MIS_TAKEOFF_ALT.
    rig.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    rig.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    assert rig.vehicle.calls[-1] == "takeoff(7.5)"


# ---- battery ----------------------------------------------------------------------------------------------
def test_battery_status_sentinels_and_time_remaining(rig):
    bs = rig.wait("BATTERY_STATUS", max_sim_s=0.5)
    truth = rig.vehicle.snapshot().battery
    assert bs.id == 0 and bs.voltages[0] == round(truth.voltage_v * 1000)
    assert list(bs.voltages[1:]) == [65535] * 9
    assert bs.temperature == 32767  # INT16_MAX: unknown
    assert bs.time_remaining == 0  # NaN in the snapshot -> 0 = unknown, never a fake number
    assert bs.battery_remaining == 100 and bs.current_consumed == 0
    rig.face.set_time_remaining_s(612.4)
    mark = rig.mark()
    assert rig.wait("BATTERY_STATUS", mark=mark, max_sim_s=0.5).time_remaining == 612
    rig.face.set_time_remaining_s(float("nan"))
    mark = rig.mark()
    assert rig.wait("BATTERY_STATUS", mark=mark, max_sim_s=0.5).time_remaining == 0
    ss = rig.wait("SYS_STATUS", max_sim_s=1.0)
    assert ss.voltage_battery == round(truth.voltage_v * 1000)
    for bit in (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO, mavlink2.MAV_SYS_STATUS_SENSOR_GPS,
                mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY):
        assert ss.onboard_control_sensors_present & ss.onboard_control_sensors_health & bit


def test_time_remaining_goes_stale():
    now = [0.0]
    r = Rig(clock=lambda: now[0])
    try:
        r.face.set_time_remaining_s(300.0)
        mark = r.mark()
        assert r.wait("BATTERY_STATUS", mark=mark, max_sim_s=0.5).time_remaining == 300
        now[0] = 60.0  # no refresh for a minute of wall time: the prediction is no longer trusted
        mark = r.mark()
        assert r.wait("BATTERY_STATUS", mark=mark, max_sim_s=0.5).time_remaining == 0
    finally:
        r.close()


def test_esc_telemetry_and_servo_outputs_for_six_motors():
    r = Rig(n_motors=6)
    try:
        r.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        r.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
        r.run(3.0)
        mark = r.mark()
        r.run(1.0)
        e14, e58 = r.since(mark, "ESC_TELEMETRY_1_TO_4")[-1], r.since(mark, "ESC_TELEMETRY_5_TO_8")[-1]
        assert not r.since(mark, "ESC_TELEMETRY_9_TO_12")
        rpm = round(800.0 * 60 / (2 * math.pi))  # fake vehicle hover rotor speed 800 rad/s
        assert list(e14.rpm) == [rpm] * 4 and list(e58.rpm) == [rpm, rpm, 0, 0]
        assert list(e58.current) == [200, 200, 0, 0]  # 12 A / 6 motors, in cA
        servo = r.since(mark, "SERVO_OUTPUT_RAW")[-1]
        assert [servo.servo1_raw, servo.servo6_raw, servo.servo7_raw] == [1500, 1500, 0]
        assert r.since(mark, "HEARTBEAT")[-1].type == mavlink2.MAV_TYPE_HEXAROTOR
    finally:
        r.close()


def test_noise_is_seeded_and_small():
    a, b = Rig(noise=NoiseConfig()), Rig(noise=NoiseConfig())
    try:
        a.run(2.0)
        b.run(2.0)
        za = [m.z for _, m in a.rx if m.get_type() == "LOCAL_POSITION_NED"]
        zb = [m.z for _, m in b.rx if m.get_type() == "LOCAL_POSITION_NED"]
        assert za == zb and len(set(za)) > 1  # same seed, same noise; and there is noise
        assert max(abs(z) for z in za) < 0.05 * 6  # 6 sigma of the default position noise
    finally:
        a.close()
        b.close()


# ---- missions ---------------------------------------------------------------------------------------------
def _items(n: int):
    out = []
    for i in range(n):
        lat, lon, _ = ned_to_geodetic(10.0 * i, 5.0 * i, 0.0, *HOME)
        out.append(dict(seq=i, frame=mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=16, current=0,
                        autocontinue=1, param1=0.5 * i, param2=1.0, param3=0.0, param4=math.nan,
                        x=int(round(float(lat) * 1e7)), y=int(round(float(lon) * 1e7)), z=5.0 + i))
    out.append(dict(seq=n, frame=mavlink2.MAV_FRAME_MISSION, command=178, current=0, autocontinue=1, param1=1.0,
                    param2=3.0, param3=-1.0, param4=0.0, x=0, y=0, z=math.nan))
    return out


def _upload(rig, items, drop_first_request=False):
    mark = rig.mark()
    rig.client.mav.mission_count_send(1, 1, len(items), 0)
    served = handled = 0
    dropped = not drop_first_request
    for _ in range(400):
        rig.run(DT)
        requests = rig.since(mark, "MISSION_REQUEST_INT")
        new, handled = requests[handled:], len(requests)
        for m in new:
            if m.seq != served:
                continue
            if not dropped:
                dropped = True  # pretend the item got lost: the face must ask again
                continue
            it = items[m.seq]
            rig.client.mav.mission_item_int_send(1, 1, it["seq"], it["frame"], it["command"], it["current"],
                                                 it["autocontinue"], it["param1"], it["param2"], it["param3"],
                                                 it["param4"], it["x"], it["y"], it["z"], 0)
            served += 1
        acks = rig.since(mark, "MISSION_ACK")
        if acks:
            return acks[-1], rig.since(mark, "MISSION_REQUEST_INT")
    raise AssertionError("no MISSION_ACK")


def _download(rig):
    mark = rig.mark()
    rig.client.mav.mission_request_list_send(1, 1, 0)
    count = rig.wait("MISSION_COUNT", mark=mark).count
    got = []
    for seq in range(count):
        mark = rig.mark()
        rig.client.mav.mission_request_int_send(1, 1, seq, 0)
        got.append(rig.wait("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s, mark=mark))
    rig.client.mav.mission_ack_send(1, 1, 0, 0)
    return got


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def test_mission_upload_download_identical():
    rig = Rig(clock="sim")
    try:
        _check_upload_download(rig)
    finally:
        rig.close()


def _check_upload_download(rig):
    items = _items(5)
    ack, requests = _upload(rig, items, drop_first_request=True)
    assert ack.type == mavlink2.MAV_MISSION_ACCEPTED
    assert [r.seq for r in requests].count(0) >= 2  # re-requested after the simulated loss
    mission = rig.vehicle.mission()
    assert len(mission) == 6 and mission[5].command == 178 and mission[5].speed_m_s == 3.0
    assert mission[3].north_m == pytest.approx(30.0, abs=0.02) and mission[3].alt_rel_m == 8.0
    assert mission[2].hold_s == 1.0
    got = _download(rig)
    assert len(got) == len(items)
    for it, m in zip(items, got):
        for k in ("seq", "frame", "command", "autocontinue", "x", "y"):
            assert getattr(m, k) == it[k], k
        for k in ("param1", "param2", "param3", "param4", "z"):
            assert _same(getattr(m, k), float(np.float32(it[k]))), k
    assert [m.current for m in got] == [1, 0, 0, 0, 0, 0]


def test_mission_zero_items_fence_and_clear(rig):
    _upload(rig, _items(2))
    assert len(rig.vehicle.mission()) == 3
    ack, _ = _upload(rig, [])
    assert ack.type == mavlink2.MAV_MISSION_ACCEPTED and rig.vehicle.mission() == ()
    mark = rig.mark()
    rig.client.mav.mission_count_send(1, 1, 0, mavlink2.MAV_MISSION_TYPE_FENCE)
    assert rig.wait("MISSION_ACK", mark=mark).mission_type == mavlink2.MAV_MISSION_TYPE_FENCE
    mark = rig.mark()
    rig.client.mav.mission_request_list_send(1, 1, mavlink2.MAV_MISSION_TYPE_RALLY)
    assert rig.wait("MISSION_COUNT", mark=mark).count == 0
    _upload(rig, _items(1))
    mark = rig.mark()
    rig.client.mav.mission_clear_all_send(1, 1, 0)
    assert rig.wait("MISSION_ACK", mark=mark).type == mavlink2.MAV_MISSION_ACCEPTED
    assert rig.vehicle.mission() == ()


def test_mission_bad_frame_and_out_of_range_request(rig):
    items = _items(1)
    items[0]["frame"] = mavlink2.MAV_FRAME_LOCAL_NED
    ack, _ = _upload(rig, items)
    assert ack.type == mavlink2.MAV_MISSION_UNSUPPORTED_FRAME and rig.vehicle.mission() == ()
    mark = rig.mark()
    rig.client.mav.mission_request_int_send(1, 1, 7, 0)
    assert rig.wait("MISSION_ACK", mark=mark).type == mavlink2.MAV_MISSION_INVALID_SEQUENCE


def test_mission_flight_reports_progress(rig):
    _upload(rig, _items(3))
    rig.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    rig.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    rig.run(3.0)
    mark = rig.mark()
    assert rig.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 4, 4).result == mavlink2.MAV_RESULT_ACCEPTED
    rig.wait("MISSION_ITEM_REACHED", lambda m: m.seq == 3, max_sim_s=30, mark=mark)
    reached = [m.seq for m in rig.since(mark, "MISSION_ITEM_REACHED")]
    assert reached == [0, 1, 2, 3]
    cur = rig.wait("MISSION_CURRENT", max_sim_s=1.5)
    assert cur.total == 4 and cur.mission_state == mavlink2.MISSION_STATE_COMPLETE


def test_set_mode_message_and_offboard_rules(rig):
    rig.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    rig.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    rig.run(3.0)
    # No setpoints yet: PX4 refuses OFFBOARD.
    assert rig.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == mavlink2.MAV_RESULT_DENIED
    pos_only = 0b110111111000  # ignore velocity, acceleration, yaw rate; use position and yaw
    for _ in range(10):
        rig.client.mav.set_position_target_local_ned_send(0, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, pos_only,
                                                          5.0, 0.0, -4.0, 0, 0, 0, 0, 0, 0, 0.0, 0)
        rig.run(0.1)
    assert rig.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == mavlink2.MAV_RESULT_ACCEPTED
    rig.run(0.3)
    assert rig.vehicle.mode is FlightMode.OFFBOARD and rig.vehicle.target[0] == 5.0
    rig.run(1.5)  # setpoints stopped: failsafe to hold after COM_OF_LOSS_T
    assert rig.vehicle.mode is FlightMode.HOLD
    rig.client.mav.set_mode_send(1, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                 encode_custom_mode(FlightMode.LAND))
    rig.run(0.2)
    assert rig.vehicle.mode is FlightMode.LAND
    rig.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == LandedState.ON_GROUND, max_sim_s=20)


# ---- robustness, signing, tlog ----------------------------------------------------------------------------
def test_garbage_and_truncated_packets_do_not_break_the_face(rig):
    rng = np.random.default_rng(3)
    good = rig.client.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(rig.client.mav)
    for payload in (bytes(rng.integers(0, 256, 300, dtype=np.uint8)), good[:9], b"\xfd" * 40, b""):
        rig.client.write(payload)
    rig.run(0.2)
    assert not rig.vehicle.armed
    ack = rig.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # still answering afterwards
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED and rig.face.stats["handler_errors"] == 0
    assert rig.face.stats["bad_data"] >= 3


def test_signing_rejects_unsigned_arm():
    unsigned = Rig(signing_key=KEY)
    try:
        mark = unsigned.mark()
        unsigned.client.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        unsigned.run(0.5)
        assert not unsigned.since(mark, "COMMAND_ACK") and not unsigned.vehicle.armed
        assert unsigned.face.rejected_signature_count >= 1
        # The face signs what it sends (incompat_flags bit MAVLINK_IFLAG_SIGNED in the MAVLink 2 header).
        assert all(m.get_msgbuf()[2] & mavlink2.MAVLINK_IFLAG_SIGNED for _, m in unsigned.rx)
    finally:
        unsigned.close()
    wrong = Rig(signing_key=KEY, client_key=bytes(32))
    try:
        wrong.client.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        wrong.run(0.5)
        assert not wrong.vehicle.armed and wrong.face.rejected_signature_count >= 1
    finally:
        wrong.close()
    signed = Rig(signing_key=KEY, client_key=KEY)
    try:
        assert signed.command(400, 1).result == mavlink2.MAV_RESULT_ACCEPTED and signed.vehicle.armed
        assert signed.face.rejected_signature_count == 0
    finally:
        signed.close()


def test_tlog_uses_simulation_time(tmp_path):
    path = tmp_path / "sim.tlog"
    epoch_s = 1.7e9  # .tlog stamps are UNIX time: the epoch the run started at plus simulation time
    r = Rig(tlog_path=str(path), tlog_epoch_s=epoch_s)
    try:
        r.command(400, 1)
        r.run(3.0)
    finally:
        r.close()
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    stamps, types = [], set()
    while (m := log.recv_msg()) is not None:
        stamps.append(m._timestamp - epoch_s)
        types.add(m.get_type())
    assert {"HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK", "BATTERY_STATUS"} <= types  # both directions
    assert stamps == sorted(stamps) and stamps[0] == pytest.approx(DT) and stamps[-1] <= r.t + 1e-9


# ---- MAVSDK 4.1.0 -----------------------------------------------------------------------------------------
def test_mavsdk_smoke():
    import mavsdk.asyncio as mavsdk_asyncio  # a declared dependency: missing must fail, not skip
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    import socket

    # MAVSDK 4 is an in-process native library (no mavsdk_server process); it binds the port itself, so pick
    # a free one by binding to port 0 and releasing it.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    vehicle = FakeVehicle()
    face = MavlinkFace(vehicle, [f"udpout:127.0.0.1:{port}"], rng=np.random.default_rng(1))
    stop = threading.Event()
    speedup = 5.0  # MAVSDK's timeouts are wall-clock; replies are immediate, heartbeats come 5x as often

    def sim():
        t, t0 = 0.0, time.monotonic()
        while not stop.is_set():
            vehicle.step(0.01)
            t += 0.01
            face.service(t)
            lag = t / speedup - (time.monotonic() - t0)
            if lag > 0:
                time.sleep(lag)

    thread = threading.Thread(target=sim, daemon=True)
    thread.start()

    first = network.first

    async def scenario():
        cfg = mavsdk_asyncio.Configuration.create_with_component_type(mavsdk_asyncio.ComponentType.GROUND_STATION)
        async with mavsdk_asyncio.Mavsdk(cfg) as mav:
            await mav.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await mav.first_autopilot(timeout_s=10.0)
            assert system is not None
            tel, act, mis = TelemetryAsync(system), ActionAsync(system), MissionAsync(system)
            bat = await first(tel.subscribe_battery(), lambda b: math.isfinite(b.voltage_v), 10)
            assert bat.voltage_v == pytest.approx(16.8, abs=0.1)  # fake 4S pack, full
            assert math.isnan(bat.time_remaining_s) or bat.time_remaining_s == 0  # unknown, not a number
            await asyncio.wait_for(act.arm(), 10)
            await asyncio.wait_for(act.takeoff(), 10)
            await first(tel.subscribe_in_air(), bool, 10)
            items = []
            for n, e in ((10.0, 0.0), (10.0, 10.0), (0.0, 10.0)):
                lat, lon, _ = ned_to_geodetic(n, e, 0.0, *HOME)
                items.append(MissionItem(latitude_deg=float(lat), longitude_deg=float(lon), relative_altitude_m=5.0,
                                         speed_m_s=5.0, is_fly_through=True, acceptance_radius_m=1.0))
            await asyncio.wait_for(mis.upload_mission(MissionPlan(items)), 10)
            await asyncio.wait_for(mis.start_mission(), 10)
            await first(mis.subscribe_mission_progress(), lambda p: p.total == 3 and p.current == 3, 20)
            await asyncio.wait_for(act.land(), 10)
            await first(tel.subscribe_in_air(), lambda v: not v, 20)

    try:
        asyncio.run(scenario())
    finally:
        stop.set()
        thread.join(5)
        face.close()
    assert not thread.is_alive()
    assert vehicle.calls[:2] == ["arm", "takeoff(2.5)"] and "land" in vehicle.calls
    assert not vehicle.armed  # landed and auto-disarmed
