"""Vehicle-clock segments: one detector (samples.SegmentClock) with one set of constants, the
decision made once (by the MAVLink decoder; by the engine only for sources without segments).

A forward jump beyond CLOCK_JUMP_S of the receive clock is a new segment, never an integration (issue
12, point 2: one LOCAL_POSITION_NED with time_boot_ms = 2**32 - 2 froze the service while the battery
filter integrated 49 days, then said 0 s); the vehicle's next real message, back in time, is a
reboot-like segment in which the battery filter is kept (the voltage is continuous).
"""
from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import pytest

from powersvc import engine as engine_mod
from powersvc import samples
from powersvc.adapters import mavlink_decode as md
from powersvc.core.profile import load_profile
from powersvc.estimation import battery_ekf
from powersvc.samples import CLOCK_JUMP_S, CLOCK_RATE_MAX, REBOOT_BACKSTEP_S, SegmentClock
from support import hover_stream as hs

PROFILE = "generic-1500"
#: Guard against a hang only (the replay of 60 s of telemetry takes a few seconds); not a timing test.
REPLAY_TIMEOUT_S = 120


# ---------------------------------------------------------------------------- the detector
def test_one_detector_and_one_constant():
    assert md.REBOOT_BACKSTEP_S is samples.REBOOT_BACKSTEP_S
    assert not hasattr(engine_mod, "REBOOT_BACKSTEP_S")   # the engine has no second copy


def test_reboot_is_a_step_back_beyond_the_bound_and_jitter_is_not():
    c = SegmentClock()
    assert c.observe(100.0, 5.0) is None
    assert c.observe(100.0 - 0.5 * REBOOT_BACKSTEP_S, 5.1) is None      # a late message
    assert c.observe(100.2, 5.2) is None
    assert c.observe(3.0, 5.3) == "reboot" and c.segment == 1
    assert c.observe(3.1, 5.4) is None and c.segment == 1


def test_forward_jump_is_measured_against_the_receive_clock():
    c = SegmentClock()
    c.observe(100.0, 0.0)
    # a real outage: both clocks advance 120 s -> the same segment (its gap is real, integrated)
    assert c.observe(220.0, 120.0) is None
    # the forged time: 49 days ahead on the vehicle clock, 0.1 s on the receive clock
    assert c.observe((2**32 - 2) / 1000.0, 120.1) == "jump" and c.segment == 1


def test_a_sped_up_simulator_clock_stays_one_segment():
    """powersim at 10x (the demo) and at its ~58x maximum (docs/sim.md): the vehicle clock runs N
    times the receive clock, for minutes, without a segment; a forged step on top is still one."""
    for speedup in (10.0, 58.0):
        c = SegmentClock()
        rx = 0.0
        for _ in range(3000):               # 5 minutes of wall clock at 10 Hz
            rx += 0.1
            assert c.observe(100.0 + speedup * rx, rx) is None
        assert c.segment == 0
        assert c.observe((2**32 - 2) / 1000.0, rx + 0.1) == "jump" and c.segment == 1


def test_a_step_is_a_jump_beyond_the_bound_plus_the_rate_times_the_receive_interval():
    c = SegmentClock()
    c.observe(100.0, 0.0)
    dt_rx = 0.1
    allowed_s = CLOCK_JUMP_S + CLOCK_RATE_MAX * dt_rx
    assert c.observe(100.0 + 0.99 * allowed_s, dt_rx) is None
    assert c.observe(100.0 + 0.99 * allowed_s + 1.01 * allowed_s, 2 * dt_rx) == "jump"


def test_without_a_receive_clock_a_forward_step_is_no_segment():
    """A log with vehicle time only holds real gaps (logging paused while disarmed)."""
    c = SegmentClock()
    c.observe(100.0)
    assert c.observe(100.0 + 10 * CLOCK_JUMP_S) is None and c.segment == 0


# ---------------------------------------------------------------------------- decoder + engine
def _decode_stream(n_ticks: int, inject=None):
    """The hover stream through bytes and the decoder at a receive clock of 10 Hz; samples out."""
    mav, rx, dec = hs.new_mav(), md.new_mavlink(), md.MavlinkDecoder()
    out = []
    for k in range(n_ticks):
        msgs = hs.tick(mav, k) + list((inject(mav, k) if inject else None) or [])
        for m in msgs:
            s = dec.decode(rx.decode(bytearray(m.pack(mav))), 1000.0 + k * hs.TICK_S)
            if s is not None:
                out.append(s)
    return out, dec


class CountingEKF(battery_ekf.BatteryEKF):
    n_predict = 0

    def predict(self, dt_s, current_a):
        CountingEKF.n_predict += 1
        super().predict(dt_s, current_a)


@pytest.fixture
def counting_engine(monkeypatch):
    monkeypatch.setattr(engine_mod, "BatteryEKF", CountingEKF)
    CountingEKF.n_predict = 0
    return engine_mod.VehicleEngine(load_profile(PROFILE))


def test_forged_time_is_a_segment_and_the_battery_filter_survives_it(counting_engine):
    n, k_forged = 300, 150
    forged, dec = _decode_stream(n, lambda mav, k: [hs.forged_local_position(mav)] if k == k_forged else [])
    clean, _ = _decode_stream(n)
    assert [s.segment for s in forged][-1] == 2        # the forged jump, then the real clock "back"
    assert max(s.t_s for s in forged) == pytest.approx((2**32 - 2) / 1000.0)

    e = counting_engine
    t_engine = []
    for s in forged:
        e.update(s)
        t_engine.append(e.t_s)
    assert e.counters["clock_jumps"] == 1 and e.counters["reboots"] == 1 and e.counters["battery_reinit"] == 0
    # the engine clock is monotonic and ends at the stream's real length (the forged gap is not in it)
    assert all(b >= a for a, b in zip(t_engine, t_engine[1:]))
    assert t_engine[-1] == pytest.approx((n - 1) * hs.TICK_S, abs=0.5)
    # no long integration: one predict per battery sample at most (49 days in 5 s steps: 850 000)
    assert CountingEKF.n_predict <= len(forged)

    ref = engine_mod.VehicleEngine(load_profile(PROFILE))
    ref.update_many(clean)
    e.refresh()
    ref.refresh()
    p, q = e.prediction(), ref.prediction()
    assert p.soc == pytest.approx(q.soc, abs=0.01)     # the good vehicle's SoC is not lost
    hover, hover_ref = p.time_remaining_s["hover"].p50, q.time_remaining_s["hover"].p50
    assert hover > 300.0 and hover == pytest.approx(hover_ref, rel=0.05)


def test_a_real_outage_stays_one_segment_and_is_integrated():
    """Both clocks advance 120 s: the battery filter integrates the gap (the pack was in use)."""
    mav, rx, dec = hs.new_mav(), md.new_mavlink(), md.MavlinkDecoder()
    e = engine_mod.VehicleEngine(load_profile(PROFILE))
    for k in list(range(100)) + list(range(1300, 1400)):          # ticks 100..1299 lost (120 s)
        for m in hs.tick(mav, k):
            s = dec.decode(rx.decode(bytearray(m.pack(mav))), 1000.0 + k * hs.TICK_S)
            if s is not None:
                e.update(s)
    assert dec.segments_started == 0 and e.counters["clock_jumps"] == 0
    assert e.t_s == pytest.approx(139.9, abs=0.2)


def test_segment_less_source_gap_beyond_the_bound_is_not_integrated(counting_engine):
    """A source without segments (a log reader): the battery filter refuses to integrate a gap longer
    than MAX_GAP_S, in any number of steps."""
    samples_, _ = _decode_stream(100)
    plain = [dataclasses.replace(s, segment=None) for s in samples_]
    later = [dataclasses.replace(s, t_s=s.t_s + 49 * 86400.0, battery_t_s=s.battery_t_s + 49 * 86400.0)
             for s in plain[-20:]]
    e = counting_engine
    e.update_many(plain)
    soc = e.ekf.soc
    n0 = CountingEKF.n_predict
    e.update_many(later)
    assert e.ekf.stats.gaps_not_integrated == 1
    assert CountingEKF.n_predict - n0 <= len(later)
    assert e.ekf.soc == pytest.approx(soc, abs=0.02) and math.isfinite(e.t_s)


# ---------------------------------------------------------------------------- replay
def _replay(path) -> dict:
    r = subprocess.run([sys.executable, "-m", "powersvc", "replay", str(path), "--profile", PROFILE, "--json",
                        "--no-progress", "-j", "1"], capture_output=True, text=True, timeout=REPLAY_TIMEOUT_S)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    return json.loads(r.stdout)


def test_replay_of_a_tlog_with_the_reproducers_ends_with_sane_figures(tmp_path):
    n = 600  # 60 s
    clean, bad = tmp_path / "clean.tlog", tmp_path / "bad.tlog"
    hs.write_tlog(clean, n)
    hs.write_tlog(bad, n, inject=lambda mav, k: ([hs.inf_roll_attitude(mav, 10_000 + 100 * k)] if k == 200 else [])
                  + ([hs.forged_local_position(mav)] if k == 300 else []))
    ref, got = _replay(clean), _replay(bad)
    f_ref, f_got = ref["final"]["1"], got["final"]["1"]
    assert f_got["t_s"] == pytest.approx(f_ref["t_s"], abs=1.0)            # not 49 days
    assert 0.0 <= f_got["soc"] <= 1.0 and f_got["soc"] == pytest.approx(f_ref["soc"], abs=0.01)
    hover = f_got["time_remaining_s"]["hover"]["p50"]
    assert hover > 300.0 and hover == pytest.approx(f_ref["time_remaining_s"]["hover"]["p50"], rel=0.05)
    # the records keep coming after the forged time (2 Hz over the whole log, not frozen at 49 days)
    assert got["n_predictions"] >= ref["n_predictions"] - 3


def test_samples_before_the_first_vehicle_time_end_their_segment():
    """A battery message before any timed one goes out on the receive clock (seconds of host uptime);
    the first vehicle time changes the time base: a new segment, so the engine does not hold its
    clock at the receive clock's value (it continues from where it was)."""
    mav, rx, dec = hs.new_mav(), md.new_mavlink(), md.MavlinkDecoder()
    e = engine_mod.VehicleEngine(load_profile(PROFILE))
    first = None
    for k in range(100):
        msgs = hs.tick(mav, k)
        if k == 0:  # the battery message first
            msgs = [m for m in msgs if m.get_type() == "BATTERY_STATUS"] + \
                   [m for m in msgs if m.get_type() != "BATTERY_STATUS"]
        for m in msgs:
            s = dec.decode(rx.decode(bytearray(m.pack(mav))), 5000.0 + k * hs.TICK_S)
            if s is not None:
                first = first or s
                e.update(s)
    assert first.t_s == pytest.approx(5000.0) and first.segment == 0
    assert dec.assemblers[1].segment == 1
    assert e.t_s == pytest.approx(99 * hs.TICK_S, abs=0.3)        # advances with the vehicle clock


def test_a_sender_repeating_clock_steps_does_not_flood_the_log(caplog):
    """A sender stepping its clock back and forth (the flood benchmark's foreign vehicle does) makes a
    segment per step; the warnings are one per interval, not one per step."""
    dec = md.MavlinkDecoder()
    tx = md.new_mavlink()
    tx.srcSystem, tx.srcComponent = 2, 1
    rx = md.new_mavlink()
    with caplog.at_level("WARNING"):
        for k in range(200):
            boot_ms = 12_000 if k % 2 == 0 else 10_000      # 2 s back, then forward, ...
            msg = rx.decode(bytearray(tx.local_position_ned_encode(boot_ms, 0, 0, 0, 0, 0, 0).pack(tx)))
            dec.decode(msg, 100.0 + 0.01 * k)
    assert dec.assemblers[2].segment >= 99
    assert len([r for r in caplog.records if "segment" in r.getMessage()]) <= 2
