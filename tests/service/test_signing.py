"""MAVLink 2 signing in `powersvc run` (--signing-key-file): what is refused, what is accepted, what we send.

Through the real entry points: loopback UDP/TCP into LiveSource and Service, the simulator's MAVLink face with
signing on for the mission download, pymavlink receivers holding the key for our own frames. Every socket,
thread and runner is closed at the end of its test.
"""
from __future__ import annotations

import datetime as dt
import socket
import struct
import subprocess
import sys
import time

import pytest

from powersvc.adapters import mavlink_signing as msig
from powersvc.adapters.live import VEHICLE_BURST_FRAMES, LiveOptions, LiveSource
from powersvc.adapters.mavlink_decode import mavlink, mavutil, new_mavlink
from powersvc.config import ServiceConfig
from powersvc.service import Service
from support import network

KEY = bytes(range(32))
WRONG_KEY = bytes(32)
#: The issue's reproducer: a fake pack of 13.2 V at 80 A (BATTERY_STATUS: mV per cell, cA).
FAKE_MV, FAKE_CA = 13_200, 8_000
#: message_signing.html: a receiver accepts a new stream at most one minute behind its own timestamp.
NEW_STREAM_WINDOW_S = 60.0
WAIT_S = 10.0


def _sender(port: int, key: bytes | None = None, *, sysid: int = 1, url: str | None = None):
    conn = mavutil.mavlink_connection(url or f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1,
                                      dialect="ardupilotmega")
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True)
    return conn


def _feed(conn, k: int) -> int:
    """One round of telemetry (heartbeat, position, the fake pack); returns the number of frames sent."""
    conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_ACTIVE)
    conn.mav.local_position_ned_send(10_000 + 100 * k, 0, 0, -5, 0, 0, 0)
    conn.mav.battery_status_send(0, 0, 0, 2500, [FAKE_MV] + [65535] * 9, FAKE_CA, -1, -1, -1, 0)
    return 3


def _poll_until(src: LiveSource, pred, timeout_s: float = WAIT_S) -> list:
    got: list = []
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and not pred(got):
        got += src.poll(0.05)
    return got


def _signature_ts(buf: bytes) -> int:
    """The 48-bit signing timestamp of a signed frame (message_signing.html: link id, 6-byte timestamp, 6-byte
    signature at the end of the frame)."""
    lo, hi = struct.unpack("<IH", bytes(buf[-12:-6]))
    return lo | hi << 32


def _key_file(tmp_path, key: bytes = KEY):
    f = tmp_path / "mavlink.key"
    f.write_text(key.hex() + "\n")
    return f


# ---------------------------------------------------------------------------------------------- refused
@pytest.mark.parametrize("sender_key, reason", [(None, "unsigned"), (WRONG_KEY, "bad signature")])
def test_unsigned_or_wrongly_signed_feed_never_reaches_an_engine(tmp_path, sender_key, reason):
    """The issue's reproducer (a fake 13.2 V / 80 A pack) against `powersvc run` with a key: no engine for
    the fake vehicle, every frame counted as refused, by reason."""
    udp = network.free_port(socket.SOCK_DGRAM)
    svc = Service(ServiceConfig(mavlink=f"udpin:127.0.0.1:{udp}", profile="generic-1500", zenoh_enabled=False,
                                signing_key_file=str(_key_file(tmp_path))))
    tx = _sender(udp, sender_key)
    try:
        sent = sum(_feed(tx, k) for k in range(20))
        assert network.wait_for(lambda: (svc.step(0.05), svc.source.n_rejected_signature >= sent)[1], WAIT_S,
                                step_s=0.0)
        svc.step(0.05)
        assert svc.vehicles == {} and svc.n_samples == 0
        assert svc.source.n_rejected_signature == sent
        assert svc.source.signature_drops.counts == {reason: sent}
    finally:
        tx.close()
        svc.close()


def test_replayed_signed_frame_and_unknown_message_id_are_refused(free_udp_port):
    """A captured signed frame sent again (same timestamp) is refused; so is a frame flagged signed with a
    message id unknown to the dialect, which pymavlink returns without checking its signature."""
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}", LiveOptions(signing_key=KEY))
    tx = _sender(free_udp_port)
    enc = new_mavlink()
    enc.srcSystem, enc.srcComponent = 1, 1
    enc.signing.secret_key, enc.signing.sign_outgoing = KEY, True
    enc.signing.timestamp = msig.signing_timestamp(time.time())
    frame = enc.local_position_ned_encode(1000, 0, 0, -5, 0, 0, 0).pack(enc)
    # MAVLink 2 header flagged signed (incompat 0x01), message id 0xFFFF00 (in no dialect), 1-byte payload,
    # any CRC, 13 bytes of made-up signature block (serialization.html, message_signing.html).
    unknown = bytes([0xFD, 1, 0x01, 0, 0, 1, 1, 0x00, 0xFF, 0xFF, 0x2A, 0, 0]) + bytes(13)
    try:
        tx.write(frame)
        got = _poll_until(src, lambda g: len(g) >= 1)
        assert [s.t_s for s in got] == [pytest.approx(1.0)]
        tx.write(frame)                                           # replay
        tx.write(unknown)
        _poll_until(src, lambda g: src.n_rejected_signature >= 2)
        assert src.signature_drops.counts == {"bad signature": 1, "unknown message id": 1}
        assert src.vehicles == ["1"] and not src.poll(0.05)
    finally:
        tx.close()
        src.close()


def test_unsigned_flood_under_the_vehicle_id_costs_it_nothing(free_udp_port):
    """Unsigned datagrams claiming the real vehicle's system id are refused before its parse quota; neither
    their sender nor a wrongly signing one becomes a udpin client (nothing of ours is sent to them); the
    signed vehicle still gets in."""
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}", LiveOptions(signing_key=KEY))
    fake, forger, real = _sender(free_udp_port), _sender(free_udp_port, WRONG_KEY), _sender(free_udp_port, KEY)
    n_fake = 2 * int(VEHICLE_BURST_FRAMES)             # twice the burst of one vehicle's quota
    try:
        for k in range(n_fake):
            fake.mav.local_position_ned_send(k, 0, 0, -5, 0, 0, 0)
        forger.mav.local_position_ned_send(1, 0, 0, -5, 0, 0, 0)
        for k in range(5):
            real.mav.local_position_ned_send(20_000 + 100 * k, 0, 0, -5, 0, 0, 0)
        got = _poll_until(src, lambda g: len(g) >= 5)
        assert [s.t_s for s in got] == pytest.approx([20.0, 20.1, 20.2, 20.3, 20.4])
        assert src.n_rejected_signature == n_fake + 1
        assert src.signature_drops.counts == {"unsigned": n_fake, "bad signature": 1}
        assert "over_quota" not in src.drops.counts
        assert src.conn.clients == {("127.0.0.1", real.port.getsockname()[1])}
    finally:
        for c in (fake, forger, real):
            c.close()
        src.close()


# ---------------------------------------------------------------------------------------------- accepted
def test_signed_feed_is_accepted(tmp_path):
    udp = network.free_port(socket.SOCK_DGRAM)
    svc = Service(ServiceConfig(mavlink=f"udpin:127.0.0.1:{udp}", profile="generic-1500", zenoh_enabled=False,
                                mavlink_out=False, signing_key_file=str(_key_file(tmp_path))))
    tx = _sender(udp, KEY)
    try:
        sent = sum(_feed(tx, k) for k in range(20))
        assert network.wait_for(lambda: (svc.step(0.05), svc.source.n_messages >= sent)[1], WAIT_S, step_s=0.0)
        assert svc.source.n_rejected_signature == 0 and svc.n_samples > 0
        assert list(svc.vehicles) == ["1"]
    finally:
        tx.close()
        svc.close()


def test_without_a_key_unsigned_is_decoded_as_before(free_udp_port):
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}")
    tx = _sender(free_udp_port)
    try:
        for k in range(3):
            _feed(tx, k)
        got = _poll_until(src, lambda g: any(s.voltage_v == pytest.approx(13.2) for s in g))
        assert any(s.voltage_v == pytest.approx(13.2) and s.current_a == pytest.approx(80.0) for s in got)
        assert src.signing is None and src.n_rejected_signature == 0
    finally:
        tx.close()
        src.close()


def test_signing_is_kept_across_a_tcp_reconnect(free_tcp_port):
    """After a reconnect the new connection refuses unsigned frames too, with the same signing state."""
    from support.network import tcp_listener

    srv = tcp_listener(free_tcp_port)
    good, bad = new_mavlink(), new_mavlink()
    for m in (good, bad):
        m.srcSystem, m.srcComponent = 3, 1
    good.signing.secret_key, good.signing.sign_outgoing = KEY, True
    good.signing.timestamp = msig.signing_timestamp(time.time())

    def pos(mav, ms):
        return mav.local_position_ned_encode(ms, 0, 0, 0, 0, 0, 0).pack(mav)

    src = LiveSource(f"tcp:127.0.0.1:{free_tcp_port}", LiveOptions(reconnect=True, signing_key=KEY))
    state = src.signing
    try:
        c1, _ = srv.accept()
        c1.sendall(pos(bad, 900) + pos(good, 1000))
        first = _poll_until(src, lambda g: len(g) >= 1)
        assert [s.t_s for s in first] == [pytest.approx(1.0)] and src.n_rejected_signature == 1
        c1.close()
        _poll_until(src, lambda g: src.n_reconnects >= 1)
        c2, _ = srv.accept()
        c2.sendall(pos(bad, 1100) + pos(good, 1200))
        again = _poll_until(src, lambda g: len(g) >= 1)
        assert [s.t_s for s in again] == [pytest.approx(1.2)] and src.n_rejected_signature == 2
        assert src.signing is state and src.conn.mav.signing is state
        c2.close()
    finally:
        src.close()
        srv.close()


# ---------------------------------------------------------------------------------------------- what we send
def test_our_frames_are_signed_with_one_increasing_timestamp_following_the_clock(tmp_path):
    """Companion HEARTBEAT/NAMED_VALUE_FLOAT and the mission request are signed with the key: a vehicle holding
    it accepts them, one holding another key refuses them; the timestamps strictly increase over all our
    streams and are within the new-stream window of the clock."""
    udp = network.free_port(socket.SOCK_DGRAM)
    svc = Service(ServiceConfig(mavlink=f"udpin:127.0.0.1:{udp}", profile="generic-1500", zenoh_enabled=False,
                                rate_hz=10.0, signing_key_file=str(_key_file(tmp_path))))
    veh = _sender(udp, KEY)
    veh.mav.signing.allow_unsigned_callback = msig.refuse_unsigned
    stranger = mavlink.MAVLink(None)
    stranger.robust_parsing = True
    stranger.signing.secret_key, stranger.signing.allow_unsigned_callback = WRONG_KEY, msig.refuse_unsigned
    got: list = []
    try:
        def exchange():
            _feed(veh, len(got))
            svc.step(0.05)
            while (m := veh.recv_msg()) is not None:
                got.append(m)
            types = {m.get_type() for m in got}
            return {"HEARTBEAT", "NAMED_VALUE_FLOAT", "MISSION_REQUEST_LIST"} <= types

        assert network.wait_for(exchange, WAIT_S, step_s=0.0), {m.get_type() for m in got}
        ours = [m for m in got if m.get_srcSystem() in (1, 255)]
        assert {(m.get_srcSystem(), m.get_srcComponent()) for m in ours} >= {(1, 191), (255, 190)}
        assert all(m.get_type() != "BAD_DATA" and m.get_signed() for m in ours)
        assert veh.mav.signing.badsig_count == 0 and veh.mav.signing.reject_count == 0
        refused = [stranger.parse_char(bytes(m.get_msgbuf())) for m in ours]
        assert all(r.get_type() == "BAD_DATA" and "signature" in r.reason.lower() for r in refused)
        stamps = [_signature_ts(m.get_msgbuf()) for m in ours]
        assert all(b > a for a, b in zip(stamps, stamps[1:]))
        epoch = dt.datetime(2015, 1, 1, tzinfo=dt.timezone.utc).timestamp()
        now_ticks = (time.time() - epoch) * 1e5                       # 10 us units
        assert abs(stamps[-1] - now_ticks) < NEW_STREAM_WINDOW_S * 1e5
    finally:
        veh.close()
        svc.close()


def test_refresh_timestamp_follows_the_clock_and_never_goes_back():
    epoch = dt.datetime(2015, 1, 1, tzinfo=dt.timezone.utc).timestamp()
    mav = mavlink.MAVLink(None)
    mav.signing.secret_key, mav.signing.sign_outgoing = KEY, True
    mav.signing.timestamp = 7
    msig.refresh_timestamp(mav.signing, clock=lambda: epoch + 3600.0)
    assert mav.signing.timestamp == 3600 * 100_000                    # 10 us units since 2015-01-01 UTC
    msig.refresh_timestamp(mav.signing, clock=lambda: epoch + 10.0)  # the wall clock stepped back
    assert mav.signing.timestamp == 3600 * 100_000
    unsigned = mavlink.MAVLink(None)
    msig.refresh_timestamp(unsigned.signing, clock=lambda: epoch + 3600.0)
    assert unsigned.signing.timestamp == 0                            # no key: untouched


# ---------------------------------------------------------------------------------------------- mission download
def _sim_with_mission(udp: int, key: bytes | None):
    from powersvc.cli_service import demo_mission
    from sim.mavlink_face import MavlinkFace
    from sim.runner import Pacing, Runner
    from sim.vehicle import SimVehicle

    veh = SimVehicle("generic-1500", sysid=1, seed=1)
    items = demo_mission(alt_m=20.0, legs=2, leg_m=100.0, spacing_m=30.0)
    veh.set_mission(items)
    face = MavlinkFace(veh, [f"udpout:127.0.0.1:{udp}"], sysid=1, signing_key=key)
    runner = Runner([veh], [face], pacing=Pacing("speedup", 1.0), duration_s=120.0)
    return items, face, runner


@pytest.mark.parametrize("service_signs", [True, False])
def test_mission_download_from_a_signing_vehicle(tmp_path, caplog, service_signs):
    """The simulator's MAVLink face with signing on: the signed service downloads the mission into the engine
    and the vehicle refuses none of its requests; an unsigned service's requests are refused (the issue's
    "mission download fails forever"), and it says once why."""
    udp = network.free_port(socket.SOCK_DGRAM)
    items, face, runner = _sim_with_mission(udp, KEY)
    svc = Service(ServiceConfig(mavlink=f"udpin:127.0.0.1:{udp}", profile="generic-1500", zenoh_enabled=False,
                                mavlink_out=False,
                                signing_key_file=str(_key_file(tmp_path)) if service_signs else None))
    runner.start()
    try:
        def stepping_until(cond):
            return network.wait_for(lambda: (svc.step(0.05), cond())[1], 30.0, step_s=0.0)

        if service_signs:
            assert stepping_until(lambda: "1" in svc.vehicles and svc.vehicles["1"].engine.plan is not None)
            n_waypoints = sum(1 for it in items if it.command == mavlink.MAV_CMD_NAV_WAYPOINT)
            assert len(svc.vehicles["1"].engine.plan.waypoints) >= n_waypoints
            assert face.rejected_signature_count == 0 and svc.source.n_rejected_signature == 0
        else:
            assert stepping_until(lambda: face.rejected_signature_count >= 2)
            assert svc.vehicles["1"].engine.plan is None
        hints = [r for r in caplog.records if "signs its MAVLink frames" in r.getMessage()]
        assert len(hints) == (0 if service_signs else 1)
    finally:
        runner.stop()
        runner.join(5)
        svc.close()
        face.close()


# ---------------------------------------------------------------------------------------------- key file
def test_key_file_formats_and_a_bad_key_is_one_clear_error(tmp_path):
    raw, hexf, bad = tmp_path / "raw.key", tmp_path / "hex.key", tmp_path / "bad.key"
    raw.write_bytes(KEY)
    hexf.write_text(f"  {KEY.hex().upper()}\n")
    bad.write_text("not a key\n")
    assert msig.read_signing_key(raw) == KEY == msig.read_signing_key(hexf)
    proc = subprocess.run([sys.executable, "-m", "powersvc", "run", "--mavlink", "udpin:127.0.0.1:0", "--profile",
                           "generic-1500", "--no-zenoh", "--no-state", "--signing-key-file", str(bad)],
                          capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "signing key" in lines[0] and str(bad) in lines[0]
