"""Admission, eviction, allowlist and fairness of the live service, through its UDP socket.

The real ``Service`` with its own ``LiveSource`` (as ``powersvc run`` builds it) on a loopback port;
fake vehicles and floods write MAVLink 2 datagrams to it (tests/support/mavlink_feed.py); the records go to
a recording output. One test uses a real Zenoh session to see the gone record and the liveliness.
"""
from __future__ import annotations

import math
import socket
import time
from pathlib import Path

from powersvc import service as svc_mod
from powersvc.adapters.live import (LANE_MAX_DATAGRAMS, PARSE_BUDGET, VEHICLE_BURST_FRAMES, VEHICLE_MAX_FRAMES_S,
                                    LiveSource, header_sysid)
from support.mavlink_feed import Flood, UdpVehicle, packer
from support.udp_service import Outputs, run_vehicles, udp_service
from support.schema import schemas_from_markdown, validate_json

REPO = Path(__file__).resolve().parents[2]


def test_header_sysid_reads_v1_and_v2_headers():
    # MAVLink serialization: v2 = 0xFD len incompat compat seq SYSID ...; v1 = 0xFE len seq SYSID ...
    m = packer(42, 7)
    v2 = m.heartbeat_encode(2, 12, 0, 0, 4).pack(m)
    assert v2[0] == 0xFD and header_sysid(v2) == 42
    v1 = bytes([0xFE, 9, 0, 42, 7, 0]) + bytes(9) + b"\x00\x00"
    assert header_sysid(v1) == 42
    assert header_sysid(b"hello world") is None and header_sysid(b"\xfd\x01") is None and header_sysid(b"") is None


def test_flood_from_another_id_does_not_stop_the_good_vehicle(free_udp_port):
    outs = Outputs()
    svc = udp_service(free_udp_port, outs)
    good = UdpVehicle(free_udp_port, 1)
    # Well above one vehicle's quota: most of it must be refused cheaply, the rest parsed in turn.
    flood = Flood(free_udp_port, 2, rate_hz=4 * VEHICLE_MAX_FRAMES_S)
    try:
        run_vehicles(svc, [good], 1.0)  # the good vehicle is known before the flood starts
        before = len(outs.records.get("1", []))
        t_before = outs.records["1"][-1].t_s
        flood.start()
        run_vehicles(svc, [good], 3.0)
        flood.stop()
        during = outs.records["1"][before:]
        drops = svc.source.drops.counts
    finally:
        flood.stop()
        good.close()
        svc.close()
    assert flood.n_sent > 3 * 2 * VEHICLE_MAX_FRAMES_S  # the flood did run, beyond its quota
    assert drops.get("over_quota", 0) > 0  # counted, by reason
    # Records kept coming for the good vehicle, on its newest telemetry (t_s moved on with it).
    assert len(during) >= 3
    assert during[-1].t_s > t_before + 1.5
    assert all(not r.stale for r in during[1:])
    assert math.isfinite(during[-1].power_measured_w)


def test_frames_forged_with_the_good_id_from_elsewhere_do_not_spend_its_quota(free_udp_port):
    """Refused frames claiming the good vehicle's id from another sender (bad CRC here; unsigned or
    wrongly signed ones on a signed link fail the same parse) wait in the shared lane with their own
    quota: the vehicle's own datagrams keep their lane and quota."""
    outs = Outputs()
    svc = udp_service(free_udp_port, outs)
    good = UdpVehicle(free_udp_port, 1)
    m = packer(1)
    frame = bytearray(m.local_position_ned_encode(10_000, 0.0, 0.0, -10.0, 0, 0, 0).pack(m))
    frame[-1] ^= 0xFF  # CRC broken: refused by the parser
    flood = Flood(free_udp_port, 1, rate_hz=4 * VEHICLE_MAX_FRAMES_S, payload=bytes(frame))
    try:
        run_vehicles(svc, [good], 1.0)
        before = len(outs.records["1"])
        t_before = outs.records["1"][-1].t_s
        bad0 = svc.source.n_bad_data
        flood.start()
        run_vehicles(svc, [good], 3.0)
        flood.stop()
        during = outs.records["1"][before:]
        src = svc.source
    finally:
        flood.stop()
        good.close()
        svc.close()
    assert src.n_bad_data - bad0 > VEHICLE_MAX_FRAMES_S  # the forged frames were parsed (and refused) ...
    assert src.drops.counts.get("over_quota", 0) > 0  # ... up to their own quota
    assert len(during) >= 3 and during[-1].t_s > t_before + 1.5 and not during[-1].stale


def test_allowlist_drops_other_ids_before_parsing(free_udp_port):
    outs = Outputs()
    svc = udp_service(free_udp_port, outs, allow_sysids=(1,))
    good, other = UdpVehicle(free_udp_port, 1), UdpVehicle(free_udp_port, 9)
    try:
        run_vehicles(svc, [good, other], 1.5)
        src = svc.source
        n_parsed = src.n_messages
        drops = dict(src.drops.counts)
    finally:
        good.close()
        other.close()
        svc.close()
    assert set(outs.records) == {"1"} and "9" not in svc.vehicles
    assert src.admitted == [1] and 9 not in src.decoder.assemblers
    # Every datagram of id 9 was refused by the allowlist before the parser saw it: each burst is
    # 4 or 5 datagrams, about 15 bursts went out, and none of them became a parsed message.
    assert drops.get("allowlist", 0) >= 4 * 10
    assert n_parsed <= 5 * (good.k + 1)


def test_new_ids_beyond_max_vehicles_are_refused_until_one_is_evicted(free_udp_port, monkeypatch):
    monkeypatch.setattr(svc_mod, "EVICT_CHECK_S", 0.1)
    outs = Outputs()
    svc = udp_service(free_udp_port, outs, max_vehicles=2, evict_after_s=1.0)
    v1, v2, v3 = (UdpVehicle(free_udp_port, i) for i in (1, 2, 3))
    try:
        run_vehicles(svc, [v1, v2], 0.5)
        run_vehicles(svc, [v1, v2, v3], 1.0)
        assert set(svc.vehicles) == {"1", "2"} and svc.source.admitted == [1, 2]
        assert svc.source.drops.counts.get("max_vehicles", 0) > 0
        assert "3" not in outs.records
        # 2 falls silent: after evict_after_s it is evicted and 3 takes its place.
        run_vehicles(svc, [v1, v3], 4.0, until=lambda: "3" in svc.vehicles)
        assert set(svc.vehicles) == {"1", "3"} and svc.source.admitted == [1, 3]
        assert [g[0] for g in outs.gone] == ["2"]
    finally:
        for v in (v1, v2, v3):
            v.close()
        svc.close()


def test_silent_vehicle_is_evicted_once_as_gone_and_forgotten(free_udp_port, monkeypatch):
    monkeypatch.setattr(svc_mod, "EVICT_CHECK_S", 0.1)
    outs = Outputs()
    svc = udp_service(free_udp_port, outs, evict_after_s=1.0)
    v1, v5 = UdpVehicle(free_udp_port, 1), UdpVehicle(free_udp_port, 5)
    try:
        run_vehicles(svc, [v1, v5], 1.0)
        assert {"1", "5"} <= set(svc.vehicles)
        engine5 = svc.vehicles["5"].engine
        last_t5 = engine5.t_s
        run_vehicles(svc, [v1], 4.0, until=lambda: "5" not in svc.vehicles)
        assert "5" not in svc.vehicles and "1" in svc.vehicles
        run_vehicles(svc, [v1], 1.5)  # more silence: still one gone record, not one per check
        assert [(g[0], g[1]) for g in outs.gone] == [("5", last_t5)] and "1 s" in outs.gone[0][2]
        assert outs.dropped == ["5"]
        src = svc.source
        assert 5 not in src.admitted and 5 not in src.decoder.assemblers and math.isnan(src.last_seen(5))
        n5 = len(outs.records["5"])
        # It comes back: a new vehicle (new engine), published again.
        run_vehicles(svc, [v1, v5], 1.0)
        assert "5" in svc.vehicles and svc.vehicles["5"].engine is not engine5
        assert len(outs.records["5"]) > n5
        assert svc.n_evicted == 1
    finally:
        v1.close()
        v5.close()
        svc.close()


def test_garbage_does_not_take_a_vehicle_slot(free_udp_port):
    outs = Outputs()
    svc = udp_service(free_udp_port, outs, max_vehicles=1)
    good = UdpVehicle(free_udp_port, 1)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for k in range(50):  # frames that claim system ids 2..51 but never parse (bad CRC), and non-MAVLink
            junk.sendto(bytes([0xFD, 9, 0, 0, 0, 2 + k, 1]) + bytes(20), ("127.0.0.1", free_udp_port))
            junk.sendto(b"not mavlink at all", ("127.0.0.1", free_udp_port))
        run_vehicles(svc, [good], 1.0)
        src = svc.source
        assert src.admitted == [1] and set(svc.vehicles) == {"1"}
        assert src.drops.counts.get("not_mavlink", 0) == 50 and src.n_bad_data >= 100
    finally:
        junk.close()
        good.close()
        svc.close()


def test_backlog_is_bounded_per_vehicle(free_udp_port):
    """A burst larger than the parse budget waits in its lane; beyond the lane it is dropped, counted."""
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}")
    v = UdpVehicle(free_udp_port, 3)
    try:
        v.burst()
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end and src.admitted != [3]:
            src.poll(0.02)
        m = v.mav
        frame = m.attitude_encode(20_000, 0.0, 0.0, 0.0, 0, 0, 0).pack(m)
        for _ in range(LANE_MAX_DATAGRAMS + 100):
            v.sock.sendto(frame, v.addr)
        time.sleep(0.2)
        src._read_datagrams()  # one read phase, no parse: the lane fills and overflows
        assert src.backlog() == LANE_MAX_DATAGRAMS
        assert src.drops.counts.get("backlog", 0) == 100
        n0, polls = src.n_messages, 0
        while src.backlog():
            src.poll(0.0)
            polls += 1
        assert src.n_messages - n0 == LANE_MAX_DATAGRAMS  # every queued datagram parsed, none lost
        assert polls >= LANE_MAX_DATAGRAMS // PARSE_BUDGET  # at most PARSE_BUDGET per poll
    finally:
        v.close()
        src.close()


class FrozenClock:
    """The link's clock, moved by hand: the quota's refill happens only when the test says so."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_quota_counts_the_frames_a_datagram_held(free_udp_port):
    clock = FrozenClock()
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}", clock=clock)
    v = UdpVehicle(free_udp_port, 3)
    try:
        m = v.mav
        frames = [m.local_position_ned_encode(10_000 + k, 0.0, 0.0, -1.0, 0, 0, 0).pack(m) for k in range(600)]
        v.sock.sendto(b"".join(frames), v.addr)  # one datagram, 600 frames (25 kB): more than the burst
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end and src.n_messages < 600:
            src.poll(0.02)
        assert src.n_messages == 600 and src.admitted == [3]  # accepted whole: parsed as one datagram
        v.sock.sendto(frames[0], v.addr)
        time.sleep(0.1)
        src.poll(0.0)
        assert src.drops.counts.get("over_quota", 0) == 1 and src.n_messages == 600  # 3 paid for 600 frames
        clock.now += (600 - VEHICLE_BURST_FRAMES + 2) / VEHICLE_MAX_FRAMES_S  # refilled past zero: a token
        v.sock.sendto(frames[1], v.addr)
        time.sleep(0.1)
        src.poll(0.0)
        assert src.n_messages == 601
    finally:
        v.close()
        src.close()


def test_gone_record_and_liveliness_on_zenoh(free_udp_port, free_tcp_port, monkeypatch):
    from powersvc.adapters import zenoh_out as zo
    from powersvc.config import ZenohOptions

    monkeypatch.setattr(svc_mod, "EVICT_CHECK_S", 0.1)
    ep = f"tcp/127.0.0.1:{free_tcp_port}"
    out = zo.ZenohOutput(ZenohOptions(mode="peer", listen=(ep,), multicast_scouting=False))
    sub_sess = zo.open_session(ZenohOptions(mode="peer", connect=(ep,), multicast_scouting=False))
    records, alive = [], []
    subs = [zo.subscribe(sub_sess, "powersvc/4/prediction", lambda r: records.append(r.record), history=False),
            zo.watch_liveliness(sub_sess, "powersvc/4/alive", lambda k, a: alive.append(a))]
    svc = udp_service(free_udp_port, out, evict_after_s=1.0)
    v4 = UdpVehicle(free_udp_port, 4)
    try:
        run_vehicles(svc, [v4], 1.0)
        assert "4" in svc.vehicles
        run_vehicles(svc, [], 5.0, until=lambda: "4" not in svc.vehicles)
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end and not (alive and alive[-1] is False and any("gone" in r["flags"] for r in records)):
            time.sleep(0.05)
    finally:
        v4.close()
        svc.close()
        for s in subs:
            s.undeclare()
        sub_sess.close()
        out.close()
    gone = [r for r in records if "gone" in r["flags"]]
    assert len(gone) == 1 and gone[0] is records[-1]
    g = gone[0]
    assert g["stale"] is True and g["soc"] is None and g["time_remaining_s"]["current"]["p50"] is None
    assert g["power_w"]["measured"] is None and "gone" in g["reasons"]
    schema = schemas_from_markdown((REPO / "docs" / "schema.md").read_text(encoding="utf-8"))
    assert validate_json(g, schema["powersvc/prediction/v1"]) == []
    assert alive[0] is True and alive[-1] is False
    assert "4" not in out.vehicles


def test_drop_reasons_are_documented():
    doc = (REPO / "docs" / "service.md").read_text(encoding="utf-8")
    for reason in ("not_mavlink", "allowlist", "max_vehicles", "over_quota", "backlog"):
        assert f"`{reason}`" in doc
