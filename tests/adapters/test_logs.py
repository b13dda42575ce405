"""Log sources: real ULog / DataFlash logs, synthetic .tlog, sentinels, damaged files."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters.logs import DataFlashSource, LogError, TlogSource, ULogSource, open_log
from powersvc.adapters.mavlink_decode import mavlink

T0_US = 1_700_000_000_000_000  # 2023-11-14, a plausible tlog wall-clock origin


def _mav(sysid: int = 1, compid: int = 1):
    m = md.new_mavlink()
    m.srcSystem, m.srcComponent = sysid, compid
    return m


def _record(mav, msg, t_us: int) -> bytes:
    return struct.pack(">Q", t_us) + msg.pack(mav)


def _write_tlog(path, n_ticks: int = 200, *, sysid: int = 1, reboot_at: int | None = None) -> None:
    """10 Hz ticks: ATTITUDE, LOCAL_POSITION_NED, BATTERY_STATUS every 2nd tick, HEARTBEAT every 10th."""
    m = _mav(sysid)
    with open(path, "wb") as f:
        for k in range(n_ticks):
            boot_ms = 5000 + 100 * k if reboot_at is None or k < reboot_at else 200 + 100 * (k - reboot_at)
            t = T0_US + 100_000 * k
            if k % 10 == 0:
                f.write(_record(m, m.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                      mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4), t))
            f.write(_record(m, m.attitude_encode(boot_ms, 0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.1), t))
            f.write(_record(m, m.local_position_ned_encode(boot_ms, 1.0 * k, 0.0, -5.0, 1.0, 0.0, 0.0), t))
            if k % 2 == 0:
                f.write(_record(m, m.battery_status_encode(
                    0, 0, 0, 2500, [4000, 4000, 4000, 4000] + [65535] * 6, 1500, 100 + k, 50 + k, 80, 0), t))
            f.write(_record(m, m.mission_item_int_encode(1, 1, 0, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                         16, 0, 1, 0, 0, 0, 0, 473977420, 85455940, 20.0), t)
                    if k == 3 else b"")


# ---------------------------------------------------------------------------- real logs
def test_ulog_real_flight(ulog_path):
    src = open_log(ulog_path)
    assert isinstance(src, ULogSource)
    s = list(src)
    assert len(s) > 400  # battery_status at 5 Hz over ~92 s
    V = np.array([x.voltage_v for x in s])
    I = np.array([x.current_a for x in s])
    # README of flightdata: 28.5-31.0 V, 0-22.4 A, 92.5 s flight.
    assert 28.4 <= np.nanmin(V) and np.nanmax(V) <= 31.05
    assert np.nanmin(I) >= 0.0 and 20.0 < np.nanmax(I) <= 22.5
    assert src.duration_s == pytest.approx(92.5, abs=1.5)
    t = np.array([x.t_s for x in s])
    assert np.all(np.diff(t) >= 0)
    caps = src.capabilities
    assert {"voltage_v", "current_a", "q_wxyz", "motor_outputs", "in_air"} <= caps.has
    # No GPS fix in this log: position is unknown, not 0, and the reason is given.
    assert "lat_deg" in caps.lacks and all(math.isnan(x.lat_deg) for x in s)
    q = np.array([x.q_wxyz for x in s[50:]])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-3)
    # It flew: some samples in the air, with 4 motor outputs in 0..1.
    assert any(x.in_air for x in s) and any(x.in_air is False for x in s)
    mo = np.array([x.motor_outputs for x in s if x.in_air])
    assert mo.shape[1] == 4 and np.nanmin(mo) >= 0 and np.nanmax(mo) <= 1


def test_ulog_energy_matches_its_own_counter(ulog_path):
    """Integral of V*I dt vs the autopilot's discharged_mah x mean voltage: two independent paths
    (our sample times + V, I vs PX4's coulomb counter) must agree within a few percent."""
    s = list(open_log(ulog_path))
    t = np.array([x.t_s for x in s])
    V = np.array([x.voltage_v for x in s])
    I = np.array([x.current_a for x in s])
    ah = np.array([x.consumed_ah for x in s])
    ok = np.isfinite(V) & np.isfinite(I)
    e_vi_wh = np.trapezoid(V[ok] * I[ok], t[ok]) / 3600.0
    charge_ah = np.trapezoid(I[ok], t[ok]) / 3600.0
    e_counter_wh = (np.nanmax(ah) - np.nanmin(ah)) * np.mean(V[ok])
    assert e_vi_wh > 5.0  # 92 s at ~500 W
    assert e_vi_wh == pytest.approx(e_counter_wh, rel=0.05)
    assert charge_ah == pytest.approx(np.nanmax(ah) - np.nanmin(ah), rel=0.05)


def test_dataflash_real_flight(dataflash_path):
    src = open_log(dataflash_path)
    assert isinstance(src, DataFlashSource)
    s = list(src)
    V = np.array([x.voltage_v for x in s])
    # README: voltage 12.2 .. 11.0 V (under load it sags a little below 11.0), 362 s.
    assert np.nanmax(V) == pytest.approx(12.2, abs=0.05)
    assert 10.7 < np.nanmin(V) < 11.1
    assert src.duration_s == pytest.approx(362, abs=2)
    caps = src.capabilities
    for k in ("lat_deg", "lon_deg", "alt_amsl_m"):
        assert "GPS" in caps.lacks[k]
    # Each sample is a battery record: its measurement time is known (not listed as lacking).
    assert "battery_t_s" in caps.has and all(x.battery_t_s == x.t_s for x in s)
    # The current channel is uncalibrated: flagged, reason given with figures, values unknown.
    assert "implausibly low" in caps.lacks["current_a"] and " A at " in caps.lacks["current_a"]
    assert all(math.isnan(x.current_a) for x in s)
    assert all(math.isnan(x.power_w) for x in s)
    assert {"voltage_v", "q_wxyz", "motor_outputs", "vel_ned_m_s", "armed", "in_air"} <= caps.has
    assert any(x.in_air for x in s)
    # RCOU Ch1..4 drive the quad's motors (Ch5.. are 0 = unused).
    assert {len(x.motor_outputs) for x in s} == {4}
    assert isinstance(src.mission_items(), list)


def test_ulog_current_not_flagged_without_capacity(ulog_path):
    caps = open_log(ulog_path).capabilities
    assert "current_a" in caps.has
    assert any("not checkable" in n for n in caps.notes)


# ---------------------------------------------------------------------------- tlog + sentinels
def test_tlog_roundtrip(tmp_path):
    p = tmp_path / "a.tlog"
    _write_tlog(p)
    src = open_log(p)
    assert isinstance(src, TlogSource)
    s = list(src)
    # Emit rule: one per LOCAL_POSITION_NED (200) and one per BATTERY_STATUS (100).
    assert len(s) == 300
    last = s[-1]
    assert last.voltage_v == pytest.approx(16.0)  # 4 x 4000 mV, UINT16_MAX cells ignored
    assert last.current_a == pytest.approx(15.0)  # 1500 cA
    assert last.consumed_ah == pytest.approx((100 + 198) / 1000)
    assert last.consumed_wh == pytest.approx((50 + 198) * 100 / 3600)
    assert last.autopilot_remaining == pytest.approx(0.8)
    assert math.isnan(last.autopilot_time_remaining_s)  # 0 = unknown
    assert last.armed is True
    assert last.t_s == pytest.approx(5.0 + 19.9)  # vehicle boot clock, not the wall clock
    w, x, y, z = last.q_wxyz  # yaw 90 deg
    assert (w, z) == pytest.approx((math.cos(math.pi / 4), math.sin(math.pi / 4)))
    assert src.duration_s == pytest.approx(19.9)
    items = src.mission_items()
    assert len(items) == 1 and items[0].lat_deg == pytest.approx(47.397742) and items[0].command == 16
    assert "voltage_v" in src.capabilities.has and "lat_deg" in src.capabilities.lacks
    n_hb = sum(1 for _t, m in src.iter_messages({mavlink.MAVLINK_MSG_ID_HEARTBEAT}))
    assert n_hb == 20 and sum(1 for _ in src.iter_messages()) == src.n_messages


def test_battery_status_sentinels_become_nan():
    mav = _mav()
    msg = mav.battery_status_encode(0, 0, 0, 32767, [65535] * 10, -1, -1, -1, -1, 0,
                                    voltages_ext=[0, 0, 0, 0])
    dec = md.MavlinkDecoder()
    decoded = md.new_mavlink().decode(bytearray(msg.pack(mav)))
    s = dec.decode(decoded, 100.0)
    assert s is not None
    for k in ("voltage_v", "current_a", "consumed_ah", "consumed_wh", "autopilot_remaining",
              "autopilot_time_remaining_s"):
        assert math.isnan(getattr(s, k)), k
    # Real zeros stay zeros: 0 cA current is a measurement, not unknown.
    msg = mav.battery_status_encode(0, 0, 0, 2500, [12000] + [65535] * 9, 0, 0, 0, 0, 600,
                                    voltages_ext=[1000, 0, 0, 0])
    s = dec.decode(md.new_mavlink().decode(bytearray(msg.pack(mav))), 101.0)
    assert s.current_a == 0.0 and s.consumed_ah == 0.0 and s.autopilot_remaining == 0.0
    assert s.voltage_v == pytest.approx(13.0)  # cell 0 total + an ext cell
    assert s.autopilot_time_remaining_s == 600.0


def test_sys_status_is_fallback_only():
    mav = _mav()
    dec = md.MavlinkDecoder()
    rx = md.new_mavlink()
    ss = mav.sys_status_encode(0, 0, 0, 500, 11100, 720, 55, 0, 0, 0, 0, 0, 0)
    s = dec.decode(rx.decode(bytearray(ss.pack(mav))), 1.0)
    assert s.voltage_v == pytest.approx(11.1) and s.current_a == pytest.approx(7.2)
    bs = mav.battery_status_encode(0, 0, 0, 2500, [16000] + [65535] * 9, 900, 1, 1, 50, 0)
    assert dec.decode(rx.decode(bytearray(bs.pack(mav))), 2.0).voltage_v == pytest.approx(16.0)
    # After a BATTERY_STATUS, SYS_STATUS neither emits nor overwrites.
    assert dec.decode(rx.decode(bytearray(ss.pack(mav))), 3.0) is None
    unknown = mav.sys_status_encode(0, 0, 0, 500, 65535, -1, -1, 0, 0, 0, 0, 0, 0)
    s = md.MavlinkDecoder().decode(rx.decode(bytearray(unknown.pack(mav))), 1.0)
    assert math.isnan(s.voltage_v) and math.isnan(s.current_a) and math.isnan(s.autopilot_remaining)


def test_battery_measurement_time_is_carried_by_later_samples():
    """A LOCAL_POSITION_NED sample repeats the last battery values: battery_t_s says they are old."""
    mav = _mav()
    dec = md.MavlinkDecoder()
    rx = md.new_mavlink()
    bs = mav.battery_status_encode(0, 0, 0, 2500, [16000] + [65535] * 9, 900, 1, 1, 50, 0)
    s1 = dec.decode(rx.decode(bytearray(bs.pack(mav))), 2.0)
    lpn = mav.local_position_ned_encode(2100, 0.0, 0.0, -5.0, 1.0, 0.0, 0.0)
    s2 = dec.decode(rx.decode(bytearray(lpn.pack(mav))), 2.1)
    assert s1.battery_t_s == s1.t_s == pytest.approx(2.0)
    assert s2.t_s == pytest.approx(2.1) and s2.battery_t_s == s1.battery_t_s and s2.voltage_v == s1.voltage_v


def test_time_base_switches_from_log_clock_to_boot_clock():
    mav = _mav()
    rx = md.new_mavlink()
    dec = md.MavlinkDecoder()
    ss = mav.sys_status_encode(0, 0, 0, 500, 11100, 720, 55, 0, 0, 0, 0, 0, 0)
    s0 = dec.decode(rx.decode(bytearray(ss.pack(mav))), 1.7e9)  # no vehicle time yet: log clock
    assert s0.t_s == 1.7e9
    lp = mav.local_position_ned_encode(12_000, 0, 0, 0, 0, 0, 0)
    s1 = dec.decode(rx.decode(bytearray(lp.pack(mav))), 1.7e9 + 0.5)
    assert s1.t_s == pytest.approx(12.0)  # boot clock from now on, not clamped to the log clock
    s2 = dec.decode(rx.decode(bytearray(ss.pack(mav))), 1.7e9 + 0.7)
    assert s2.t_s == pytest.approx(12.2)  # untimed message: log time + (boot - log) offset


def test_companion_and_gcs_ignored():
    dec = md.MavlinkDecoder()
    rx = md.new_mavlink()
    comp = _mav(1, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
    bs = comp.battery_status_encode(0, 0, 0, 2500, [1000] + [65535] * 9, 100, 1, 1, 50, 0)
    assert dec.decode(rx.decode(bytearray(bs.pack(comp))), 1.0) is None
    ap = _mav(1, 1)
    gcs_hb = ap.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 128, 0, 0)
    dec.decode(rx.decode(bytearray(gcs_hb.pack(ap))), 1.0)
    assert dec.assembler(1).latest["armed"] is None


def test_tlog_reboot_starts_new_segment(tmp_path, caplog):
    p = tmp_path / "reboot.tlog"
    _write_tlog(p, 100, reboot_at=60)
    src = open_log(p)
    s = list(src)
    assert "segments_started" in str(src.capabilities.notes)
    t = np.array([x.t_s for x in s])
    back = np.flatnonzero(np.diff(t) < -1.0)
    assert len(back) == 1  # exactly one step back, at the reboot
    assert any("reboot" in r.message for r in caplog.records)


def test_esc_servo_imu_units():
    mav = _mav()
    rx = md.new_mavlink()
    dec = md.MavlinkDecoder()
    feed = [
        mav.esc_telemetry_1_to_4_encode([30] * 4, [1610, 1600, 0, 1600], [425, 0, 10, 10], [1] * 4,
                                        [9000, 9100, 9200, 9300], [1] * 4),
        mav.servo_output_raw_encode(1_000_000, 0, 1000, 1500, 2000, 2200, 0, 0, 0, 0),
        mav.scaled_imu_encode(1000, 0, 0, -1000, 0, 0, 0, 0, 0, 0),
        mav.global_position_int_encode(1000, 473977420, 85455940, 488000, 12500, 150, -250, 30, 0),
        mav.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_IN_AIR),
        mav.local_position_ned_encode(1000, 0, 0, 0, 0, 0, 0),
    ]
    out = [dec.decode(rx.decode(bytearray(m.pack(mav))), 1.0) for m in feed]
    s = out[-1]
    assert s.esc_rpm == (9000.0, 9100.0, 9200.0, 9300.0)
    assert s.esc_voltage_v[0] == pytest.approx(16.1) and math.isnan(s.esc_voltage_v[2])
    assert s.esc_current_a == pytest.approx((4.25, 0.0, 0.1, 0.1))
    assert s.motor_outputs == pytest.approx((0.0, 0.5, 1.0, 1.0))
    assert s.accel_frd_m_s2[2] == pytest.approx(-9.80665)
    assert s.height_agl_m == pytest.approx(12.5) and s.alt_amsl_m == pytest.approx(488.0)
    assert s.in_air is True


def test_tlog_skips_decoding_what_the_consumer_does_not_read(tmp_path):
    """skip_fields: messages feeding only those fields are not decoded (values unknown), the rest is
    the same sample for sample, and the capabilities still say the log has them."""
    mav = _mav()
    p = tmp_path / "s.tlog"
    with open(p, "wb") as f:
        for k in range(50):
            t, ms = T0_US + 100_000 * k, 1000 + 100 * k
            f.write(_record(mav, mav.servo_output_raw_encode(ms * 1000, 0, 1500, 1500, 1500, 1500, 0, 0, 0, 0), t))
            f.write(_record(mav, mav.scaled_imu_encode(ms, 0, 0, -1000, 0, 0, 0, 0, 0, 0), t))
            f.write(_record(mav, mav.vfr_hud_encode(7.5, 7.0, 90, 50, 0.0, 0.0), t))
            f.write(_record(mav, mav.local_position_ned_encode(ms, 0.1 * k, 0, -5, 1.0, 0, 0), t))
            f.write(_record(mav, mav.battery_status_encode(0, 0, 0, 2500, [16000] + [65535] * 9, 900, 1, 1, 50, 0), t))
    skip = {"motor_outputs", "accel_frd_m_s2", "airspeed_m_s"}
    full, part = list(open_log(p)), open_log(p, skip_fields=skip)
    got = list(part)
    assert len(got) == len(full) == 100
    for a, b in zip(full, got):
        assert math.isnan(b.airspeed_m_s) and b.motor_outputs == () and all(math.isnan(x) for x in b.accel_frd_m_s2)
        assert (a.t_s, a.voltage_v, a.current_a, a.pos_ned_m, a.vel_ned_m_s) == (b.t_s, b.voltage_v, b.current_a,
                                                                                 b.pos_ned_m, b.vel_ned_m_s)
    assert full[-1].airspeed_m_s == pytest.approx(7.5)
    caps = part.capabilities
    assert skip <= caps.has and not (skip & set(caps.lacks))
    assert any("not decoded" in n for n in caps.notes)


# ---------------------------------------------------------------------------- damaged files
def test_empty_and_random_files_raise(tmp_path):
    rng = np.random.default_rng(1234)
    junk = rng.integers(0, 256, 200_000, dtype=np.uint8).tobytes()
    for name, data in [("e.ulg", b""), ("e.bin", b""), ("e.tlog", b""),
                       ("r.tlog", junk), ("r.bin", junk), ("r.ulg", junk), ("r.xyz", junk)]:
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(LogError):
            open_log(p)


def _same_prefix(a, b, n):
    assert len(b) >= n
    for x, y in zip(a[:n], b[:n]):
        assert x.t_s == y.t_s and (x.voltage_v == y.voltage_v or math.isnan(x.voltage_v))


@pytest.mark.parametrize("frac", [0.3, 0.61, 0.97])
def test_truncated_real_logs(tmp_path, ulog_path, dataflash_path, frac):
    for src_path in (ulog_path, dataflash_path):
        data = src_path.read_bytes()
        full = list(open_log(src_path))
        p = tmp_path / f"cut{src_path.suffix}"
        p.write_bytes(data[: int(len(data) * frac)])
        src = open_log(p)
        s = list(src)
        assert 0 < len(s) <= len(full)
        # The part before the cut survives unchanged (times and voltages).
        _same_prefix(full, s, int(len(s) * 0.8))
        # Where reading stopped is reported, inside the kept bytes.
        assert src.errors, src_path.name
        assert any(e.offset is not None and 0 < e.offset <= len(data) * frac and "truncated" in e.reason
                   for e in src.errors)


def test_truncated_tlog_reports_where(tmp_path):
    p = tmp_path / "a.tlog"
    _write_tlog(p)
    data = p.read_bytes()
    full = list(open_log(p))
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: len(data) // 2 + 7])  # mid-record
    src = open_log(cut)
    s = list(src)
    assert src.errors and src.errors[-1].offset is not None and "truncated" in src.errors[-1].reason
    _same_prefix(full, s, len(s))
    assert len(s) >= len(full) // 2 - 2


def test_flipped_bytes_no_crash(tmp_path, ulog_path, dataflash_path):
    rng = np.random.default_rng(20240613)
    p = tmp_path / "a.tlog"
    _write_tlog(p)
    for src_path in (ulog_path, dataflash_path, p):
        data = bytearray(src_path.read_bytes())
        full = list(open_log(src_path))
        # Damage only the second half, so the first half must come through intact.
        pos = rng.integers(len(data) // 2, len(data), 40)
        for q in pos:
            data[q] ^= int(rng.integers(1, 256))
        bad = tmp_path / f"flip{src_path.suffix}"
        bad.write_bytes(bytes(data))
        src = open_log(bad)
        s = list(src)  # must not raise
        assert len(s) > 0
        _same_prefix(full, s, min(len(s), len(full)) // 3)
        if src_path == p:
            assert src.errors  # CRC failures / resyncs are reported


def test_ulog_corrupt_definitions_reported(tmp_path, ulog_path, capsys):
    data = bytearray(ulog_path.read_bytes())
    rng = np.random.default_rng(3)
    for q in rng.integers(16, 60_000, 10):  # the format/subscription section at the start
        data[q] ^= int(rng.integers(1, 256))
    p = tmp_path / "defs.ulg"
    p.write_bytes(bytes(data))
    src = open_log(p)
    assert len(list(src)) > 0 and src.errors
    assert "corruption" not in capsys.readouterr().out  # pyulog's prints go to the log, not stdout
    assert all(e.reason for e in src.errors)


def test_garbage_inside_tlog_resyncs(tmp_path):
    p = tmp_path / "a.tlog"
    _write_tlog(p)
    data = p.read_bytes()
    rng = np.random.default_rng(7)
    mid = len(data) // 2
    # Insert garbage at a record boundary search-free position: anywhere; the reader must resync.
    bad = data[:mid] + rng.integers(0, 256, 3000, dtype=np.uint8).tobytes() + data[mid:]
    q = tmp_path / "g.tlog"
    q.write_bytes(bad)
    src = open_log(q)
    s = list(src)
    assert len(s) >= 0.9 * len(list(open_log(p)))
    assert any("unframed" in e.reason or "bad packet" in e.reason for e in src.errors)
