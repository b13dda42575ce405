"""The non-blocking mission download (MissionDownload, LiveSource.start_mission_download).

Loopback only;
every socket is closed at the end of its test.
"""
from __future__ import annotations

import select
import socket
import time

import pytest

from powersvc.adapters.live import (LiveOptions, LiveSource, MavlinkAddress, MissionDownload, MissionDownloadError,
                                    MissionRequest)
from powersvc.adapters.mavlink_decode import mavlink, new_mavlink
from support.network import tcp_listener

OUR_SYSID = 255


def _from_vehicle(msg, sysid: int = 1, compid: int = 1):
    tx = new_mavlink()
    tx.srcSystem, tx.srcComponent = sysid, compid
    return new_mavlink().parse_char(msg.pack(tx))


def _download(timeout_s: float = 5.0):
    sent: list = []
    dl = MissionDownload(sent.append, new_mavlink(), MissionRequest(1, 1, mavlink.MAV_MISSION_TYPE_MISSION, timeout_s),
                         now=0.0, own=MavlinkAddress(OUR_SYSID, 190))
    return dl, sent


def test_ack_error_to_request_list_ends_the_download():
    dl, _ = _download(timeout_s=5.0)
    enc = new_mavlink()
    dl.on_message(_from_vehicle(enc.mission_ack_encode(OUR_SYSID, 190, mavlink.MAV_MISSION_UNSUPPORTED, 0)), 0.1)
    dl.tick(0.2)
    assert dl.finished


def test_ack_addressed_to_another_gcs_does_not_abort_ours():
    dl, _ = _download()
    enc = new_mavlink()
    dl.on_message(_from_vehicle(enc.mission_count_encode(OUR_SYSID, 190, 2, 0)), 0.1)
    # QGroundControl (system 254 here) finished an upload: the vehicle acknowledges it to QGC
    dl.on_message(_from_vehicle(enc.mission_ack_encode(254, 190, mavlink.MAV_MISSION_ACCEPTED, 0)), 0.2)
    assert not dl.finished


def test_stale_answers_and_other_mission_types_are_ignored():
    """Duplicates from a re-sent request, and answers of another mission type (fence, rally), do not
    advance or break the download."""
    dl, sent = _download()
    enc = new_mavlink()
    fence = mavlink.MAV_MISSION_TYPE_FENCE
    dl.on_message(_from_vehicle(enc.mission_count_encode(OUR_SYSID, 190, 9, fence)), 0.05)
    assert sent[-1].get_type() == "MISSION_REQUEST_LIST"        # a fence count is not ours
    dl.on_message(_from_vehicle(enc.mission_count_encode(OUR_SYSID, 190, 1, 0)), 0.1)
    dl.on_message(_from_vehicle(enc.mission_count_encode(OUR_SYSID, 190, 1, 0)), 0.12)  # reply to a re-send
    assert sent[-1].get_type() == "MISSION_REQUEST_INT" and sent[-1].seq == 0
    n = len(sent)
    dl.on_message(_from_vehicle(enc.mission_ack_encode(OUR_SYSID, 190, mavlink.MAV_MISSION_ERROR, fence)), 0.15)
    assert not dl.finished and len(sent) == n                   # a fence ACK is not ours either
    item = enc.mission_item_int_encode(OUR_SYSID, 190, 0, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 0, 1,
                                       0, 0, 0, 0, 473977420, 85455940, 10.0, 0)
    dl.on_message(_from_vehicle(item), 0.2)
    assert dl.finished and [r.seq for r in dl.result()] == [0]
    assert sent[-1].get_type() == "MISSION_ACK" and sent[-1].type == mavlink.MAV_MISSION_ACCEPTED


def test_timeout_counts_from_the_last_answer():
    """Each answer restarts the timeout: a vehicle answering every request within the retry time
    completes a mission longer than the timeout (a slow radio); one that stops answering fails."""
    dl, _ = _download(timeout_s=1.0)
    enc = new_mavlink()
    dl.on_message(_from_vehicle(enc.mission_count_encode(OUR_SYSID, 190, 50, 0)), 0.1)
    t = 0.1
    for seq in range(50):                                          # one item every 0.05 s: 2.5 s in all
        t += 0.05
        item = enc.mission_item_int_encode(OUR_SYSID, 190, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 0, 1,
                                           0, 0, 0, 0, 473977420, 85455940, 10.0, 0)
        dl.tick(t)
        dl.on_message(_from_vehicle(item), t)
    assert dl.finished and len(dl.result()) == 50
    dl, _ = _download(timeout_s=1.0)
    dl.on_message(_from_vehicle(enc.mission_count_encode(OUR_SYSID, 190, 50, 0)), 0.5)
    dl.tick(1.4)
    assert not dl.finished                                         # 0.9 s since the count
    dl.tick(1.5)
    with pytest.raises(MissionDownloadError, match="item 0/50 not received within 1.0 s of the previous answer"):
        dl.result()


def test_replaced_download_finishes(free_udp_port):
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}")
    try:
        first = src.start_mission_download(1, timeout_s=0.3)
        second = src.start_mission_download(1, timeout_s=0.3)
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end and not second.finished:
            src.poll(0.05)
        assert second.finished
        assert first.finished
    finally:
        src.close()


def _read_msgs(conn: socket.socket, mav, timeout_s: float) -> list:
    r, _, _ = select.select([conn], [], [], timeout_s)
    if not r:
        return []
    data = conn.recv(4096)
    return [m for m in (mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]


def test_download_survives_a_tcp_reconnect(free_tcp_port):
    """The link drops after MISSION_REQUEST_LIST; the download re-sends on the new connection and
    completes there (its retries and timeout span the reconnect)."""
    srv = tcp_listener(free_tcp_port)
    veh = new_mavlink()
    veh.srcSystem, veh.srcComponent = 1, 1
    src = LiveSource(f"tcp:127.0.0.1:{free_tcp_port}", LiveOptions(reconnect=True))
    conns = []
    try:
        c1, _ = srv.accept()
        conns.append(c1)
        dl = src.start_mission_download(1, timeout_s=8.0)
        rx1 = new_mavlink()
        got = _read_msgs(c1, rx1, 2.0)
        assert any(m.get_type() == "MISSION_REQUEST_LIST" for m in got)
        c1.close()                                               # link lost before the answer
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end and src.n_reconnects < 1:
            src.poll(0.05)
        assert src.n_reconnects >= 1 and not dl.finished
        c2, _ = srv.accept()
        conns.append(c2)
        rx2 = new_mavlink()
        types: list[str] = []
        t_end = time.monotonic() + 6.0
        while time.monotonic() < t_end and not dl.finished:
            src.poll(0.02)
            for m in _read_msgs(c2, rx2, 0.0):
                types.append(m.get_type())
                if m.get_type() == "MISSION_REQUEST_LIST":
                    c2.sendall(veh.mission_count_encode(OUR_SYSID, 190, 1, 0).pack(veh))
                elif m.get_type() == "MISSION_REQUEST_INT":
                    c2.sendall(veh.mission_item_int_encode(OUR_SYSID, 190, m.seq, 6, 16, 0, 1, 0, 0, 0, 0,
                                                           473977420, 85455940, 10.0, 0).pack(veh))
        assert dl.finished, types
        assert [r.seq for r in dl.result()] == [0]
        assert types[0] == "MISSION_REQUEST_LIST" and "MISSION_REQUEST_INT" in types
        # the final ACK goes out on the new link too
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end and "MISSION_ACK" not in types:
            types += [m.get_type() for m in _read_msgs(c2, rx2, 0.1)]
        assert "MISSION_ACK" in types
    finally:
        for c in conns:
            c.close()
        src.close()
        srv.close()
