"""LiveSource over loopback: two vehicles + garbage, staleness, reboot segments, mission download,
TCP reconnect. Every socket and thread is closed at the end of its test."""
from __future__ import annotations

import math
import threading
import time

import pytest

from powersvc.adapters.live import LiveOptions, LiveSource, MissionItemRecord
from powersvc.adapters.mavlink_decode import mavlink, mavutil, new_mavlink
from support.network import tcp_listener


def _sender(port: int):
    return mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                      dialect="ardupilotmega")


def _send_as(conn, sysid: int, msg) -> None:
    conn.mav.srcSystem = sysid
    conn.mav.srcComponent = 1
    conn.mav.send(msg)


def _poll_until(src: LiveSource, pred, timeout_s: float = 5.0) -> list:
    got = []
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and not pred(got):
        got += src.poll(0.05)
    return got


def test_two_vehicles_garbage_stale_and_reboot(free_udp_port):
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}", LiveOptions(stale_after_s=2.0))
    tx = _sender(free_udp_port)
    try:
        for k in range(5):
            for sysid in (1, 7):
                _send_as(tx, sysid, tx.mav.local_position_ned_encode(10_000 + 100 * k, k, 0, -sysid, 0, 0, 0))
                _send_as(tx, sysid, tx.mav.battery_status_encode(
                    0, 0, 0, 2500, [3900 * sysid] + [65535] * 9, -1, -1, -1, -1, 0))
            tx.write(b"\xfd\x09garbage-not-mavlink\x00\xff" * 3)  # junk datagram
        got = _poll_until(src, lambda g: {"1", "7"} <= {s.vehicle for s in g} and len(g) >= 20)
        by = {v: [s for s in got if s.vehicle == v] for v in ("1", "7")}
        assert len(by["1"]) >= 5 and len(by["7"]) >= 5
        assert by["7"][-1].voltage_v == pytest.approx(27.3)  # 7 * 3.9 V: routed per system id
        assert math.isnan(by["7"][-1].current_a)  # -1 sentinel
        assert by["1"][-1].pos_ned_m[2] == -1.0 and by["7"][-1].pos_ned_m[2] == -7.0
        assert src.n_bad_data > 0  # garbage counted, not fatal
        # Staleness: fresh now, stale after the silence limit (clock passed in: no sleeping).
        t_last = src.last_seen(1)
        assert not src.stale(1, now=t_last + 0.5)
        assert src.stale(1, now=t_last + 2.5)
        assert src.stale(42)  # never seen
        # Vehicle 7 reboots: its clock goes back from ~10.4 s to 0.5 s -> new segment; 1 unaffected.
        assert src.segment(7) == 0
        _send_as(tx, 7, tx.mav.local_position_ned_encode(500, 0, 0, 0, 0, 0, 0))
        after = _poll_until(src, lambda g: any(s.vehicle == "7" for s in g))
        assert src.segment(7) == 1 and src.segment(1) == 0
        s7 = [s for s in after if s.vehicle == "7"][-1]
        assert s7.t_s == pytest.approx(0.5)
        assert math.isnan(s7.voltage_v)  # state reset at the reboot: old battery values not carried over
    finally:
        tx.close()
        src.close()


def test_a_sender_of_out_of_range_telemetry_only_is_never_heard_from(free_udp_port):
    """Frames that parse but fail the decoder's range checks (issue 12: rollspeed 1e38, vx 1e38) do not
    count as telemetry: the vehicle stays unseen and stale, as a silent one would."""
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}", LiveOptions(stale_after_s=2.0))
    tx = _sender(free_udp_port)
    try:
        for k in range(5):
            _send_as(tx, 3, tx.mav.local_position_ned_encode(1000 + 100 * k, 0, 0, 0, 1e38, 0, 0))
            _send_as(tx, 3, tx.mav.attitude_encode(1000 + 100 * k, 0, 0, 0, 1e38, 0, 0))
            _send_as(tx, 4, tx.mav.local_position_ned_encode(1000 + 100 * k, 0, 0, 0, 1.0, 0, 0))
        got = _poll_until(src, lambda g: len([s for s in g if s.vehicle == "4"]) >= 5)
        assert not [s for s in got if s.vehicle == "3"]
        assert src.decoder.drops.total >= 10                     # all of vehicle 3's frames were refused
        assert math.isnan(src.last_seen(3)) and src.stale(3)     # ... and it was never heard from
        assert not src.stale(4)                                  # the good one was
    finally:
        tx.close()
        src.close()


class _MissionResponder(threading.Thread):
    """A tiny vehicle: answers the mission download protocol; drops the first request for item 1."""

    def __init__(self, port: int, items: list[tuple]):
        super().__init__(daemon=True)
        self.conn = _sender(port)
        self.items = items
        self.stop = threading.Event()
        self.acked = threading.Event()
        self.dropped = False

    def run(self) -> None:
        m = self.conn.mav
        while not self.stop.is_set():
            m.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3)
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            t = msg.get_type()
            if t == "MISSION_REQUEST_LIST":
                m.mission_count_send(255, 190, len(self.items))
            elif t == "MISSION_REQUEST_INT":
                if msg.seq == 1 and not self.dropped:
                    self.dropped = True  # lost packet: the downloader must ask again
                    continue
                lat, lon, alt, cmd = self.items[msg.seq]
                m.mission_item_int_send(255, 190, msg.seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd,
                                        0, 1, 0.0, 2.0, 0.0, math.nan, int(lat * 1e7), int(lon * 1e7), alt)
            elif t == "MISSION_ACK":
                self.acked.set()


def test_mission_download(free_udp_port):
    items = [(47.3977420, 8.5455940, 10.0, 22), (47.3980000, 8.5460000, 20.0, 16), (47.3985, 8.5462, 15.0, 21)]
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}")
    resp = _MissionResponder(free_udp_port, items)
    resp.start()
    try:
        _poll_until(src, lambda g: not src.stale(1), 5.0)  # heard the vehicle: replies can reach it
        got = src.download_mission(1, timeout_s=10.0)
        assert [r.seq for r in got] == [0, 1, 2]
        assert all(isinstance(r, MissionItemRecord) for r in got)
        assert [r.command for r in got] == [22, 16, 21]
        assert got[1].lat_deg == pytest.approx(47.398, abs=1e-7) and got[1].alt_m == 20.0
        assert got[0].params[1] == 2.0 and math.isnan(got[0].params[3])
        assert resp.dropped and resp.acked.wait(2.0)
    finally:
        resp.stop.set()
        resp.join(2.0)
        resp.conn.close()
        src.close()


def test_tcp_reconnect_after_link_loss(free_tcp_port):
    srv = tcp_listener(free_tcp_port)
    mav = new_mavlink()
    mav.srcSystem, mav.srcComponent = 3, 1

    def pos(ms):
        return mav.local_position_ned_encode(ms, 0, 0, 0, 0, 0, 0).pack(mav)

    src = LiveSource(f"tcp:127.0.0.1:{free_tcp_port}", LiveOptions(reconnect=True))
    try:
        c1, _ = srv.accept()
        # Stream garbage without MAVLink magic bytes (a fake header would swallow the next packet).
        c1.sendall(pos(1000) + b"\x00garbage\x01\x02" + pos(1100))
        first = _poll_until(src, lambda g: len(g) >= 2)
        assert [s.t_s for s in first][:2] == pytest.approx([1.0, 1.1])
        c1.close()  # link lost
        _poll_until(src, lambda g: src.n_reconnects >= 1, 5.0)  # dials again after its backoff
        assert src.n_reconnects >= 1
        c2, _ = srv.accept()
        c2.sendall(pos(1200))
        again = _poll_until(src, lambda g: len(g) >= 1)
        assert again and again[-1].t_s == pytest.approx(1.2)
        assert src.n_reconnects >= 1
        c2.close()
    finally:
        src.close()
        srv.close()


# ------------------------------------------------------------------ mission download state machine
def _from_vehicle(msg, sysid: int = 1, compid: int = 1):
    """``msg`` as received from (sysid, compid): packed and parsed, so get_srcSystem() is set."""
    tx = new_mavlink()
    tx.srcSystem, tx.srcComponent = sysid, compid
    rx = new_mavlink()
    return rx.parse_char(msg.pack(tx))


def _download(timeout_s: float = 2.0):
    from powersvc.adapters.live import MissionDownload, MissionRequest

    sent = []
    dl = MissionDownload(sent.append, new_mavlink(), MissionRequest(1, 1, mavlink.MAV_MISSION_TYPE_MISSION, timeout_s),
                         now=0.0)
    return dl, sent


def test_mission_download_state_machine_happy_path_and_retries():
    from powersvc.adapters.live import MISSION_RETRY_S

    dl, sent = _download()
    enc = new_mavlink()
    assert [m.get_type() for m in sent] == ["MISSION_REQUEST_LIST"]
    dl.tick(MISSION_RETRY_S / 2)
    assert len(sent) == 1                                   # not yet due again
    dl.tick(MISSION_RETRY_S)
    assert [m.get_type() for m in sent] == ["MISSION_REQUEST_LIST"] * 2   # unanswered: re-sent
    dl.on_message(_from_vehicle(enc.mission_count_encode(255, 190, 2, 0)), 0.6)
    assert sent[-1].get_type() == "MISSION_REQUEST_INT" and sent[-1].seq == 0
    item = enc.mission_item_int_encode(255, 190, 0, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 22, 0, 1,
                                       0, 0, 0, 0, 473977420, 85455940, 10.0, 0)
    dl.on_message(_from_vehicle(item, sysid=2), 0.7)       # another vehicle's item: ignored
    dl.on_message(_from_vehicle(item, compid=191), 0.7)    # another component's: ignored
    assert sent[-1].seq == 0 and not dl.finished
    dl.on_message(_from_vehicle(item), 0.7)
    assert sent[-1].get_type() == "MISSION_REQUEST_INT" and sent[-1].seq == 1
    dl.on_message(_from_vehicle(item), 0.75)               # a duplicate of item 0: not item 1
    assert not dl.finished
    with pytest.raises(Exception, match="in progress"):
        dl.result()
    item1 = enc.mission_item_int_encode(255, 190, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 0, 1,
                                        0, 0, 0, 0, 473980000, 85460000, 20.0, 0)
    dl.on_message(_from_vehicle(item1), 0.8)
    assert dl.finished and sent[-1].get_type() == "MISSION_ACK"
    assert [(r.seq, r.command) for r in dl.result()] == [(0, 22), (1, 16)]


def test_mission_download_state_machine_failures():
    from powersvc.adapters.live import MissionDownloadError

    dl, sent = _download(timeout_s=2.0)
    for k in range(1, 9):
        dl.tick(0.25 * k)
    assert dl.finished
    with pytest.raises(MissionDownloadError, match="no MISSION_COUNT within 2.0 s"):
        dl.result()
    assert all(m.get_type() == "MISSION_REQUEST_LIST" for m in sent)
    # the vehicle aborts while items are being requested
    dl, sent = _download()
    enc = new_mavlink()
    dl.on_message(_from_vehicle(enc.mission_count_encode(255, 190, 3, 0)), 0.1)
    dl.on_message(_from_vehicle(enc.mission_ack_encode(255, 190, mavlink.MAV_MISSION_ERROR, 0)), 0.2)
    with pytest.raises(MissionDownloadError, match="aborted by MISSION_ACK"):
        dl.result()
    # no mission on the vehicle: an empty list, acknowledged
    dl, sent = _download()
    dl.on_message(_from_vehicle(enc.mission_count_encode(255, 190, 0, 0)), 0.1)
    assert dl.finished and dl.result() == [] and sent[-1].get_type() == "MISSION_ACK"
    # the link is down when a request is due: no crash; the timeout decides
    def down(_msg):
        raise ConnectionError("link down")

    from powersvc.adapters.live import MissionDownload, MissionRequest

    dl = MissionDownload(down, new_mavlink(), MissionRequest(1, 1, mavlink.MAV_MISSION_TYPE_MISSION, 1.0), now=0.0)
    dl.tick(0.6)
    dl.tick(1.1)
    with pytest.raises(MissionDownloadError):
        dl.result()
