"""The ``recent`` scenario: the flight's recent mix of maneuvers (MixWindow), its spread in the band,
the engine's records (unknown before there is a mix, measured power without kinematics, no swing
when a dash interrupts the mix) and the record's schema."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from powersvc.core.profile import load_profile
from powersvc.engine import VehicleEngine
from powersvc.estimation.battery_ekf import KP_PRIOR_SIGMA
from powersvc.prediction import predictor as pred
from powersvc.prediction.job import RECENT_MEASURED_FLAG
from powersvc.samples import TelemetrySample
from support.schema import schemas_from_markdown, validate_json
from support.synthetic import Dash, synth_flight

DOCS = Path(__file__).resolve().parents[2] / "docs" / "schema.md"
#: Flight time of the dash (s after takeoff): the middle of the flight, the mix window full.
DASH_START_S = 250.0
#: The dash lasts 20 s at 20 m/s: ~1.7x the mix's power on the f450.
DASH_S = 20.0


def feed(w: pred.MixWindow, t0: float, duration_s: float, dt_s: float, power_w: float, airborne: bool = True) -> float:
    """``power_w`` every ``dt_s`` for ``duration_s`` from ``t0``; returns the end time."""
    n = int(round(duration_s / dt_s))
    for k in range(1, n + 1):
        w.add(t0 + k * dt_s, power_w, airborne)
    return t0 + n * dt_s


# ------------------------------------------------------------------ the mix window
def test_mix_window_is_time_weighted_over_air_time_without_ground_and_takeoff():
    w = pred.MixWindow(skip_s=10.0)
    t = feed(w, 0.0, 30.0, 0.1, 5.0, airborne=False)       # on the ground: not in the mix
    t = feed(w, t, 10.0, 0.1, 1000.0)                       # the takeoff transient: left out
    assert w.span_s == 0.0 and math.isnan(w.stats().mean_w)
    t = feed(w, t, 60.0, 0.1, 100.0)                        # 60 s at 100 W at 10 Hz
    t = feed(w, t, 60.0, 2.0, 200.0)                        # 60 s at 200 W at 0.5 Hz
    st = w.stats()
    # Time-weighted: 150 W (a mean over samples would give (600 x 100 + 30 x 200) / 630 = 105 W).
    assert st.mean_w == pytest.approx(150.0, rel=1e-3) and st.span_s == pytest.approx(120.0, abs=0.2)
    t = feed(w, t, 120.0, 0.1, 0.0, airborne=False)         # landed for 2 min: the window does not age
    assert w.stats().mean_w == pytest.approx(150.0, rel=1e-3)
    t = feed(w, t, 10.0, 0.1, 1000.0)                       # the second takeoff's transient: left out too
    assert w.stats().mean_w == pytest.approx(150.0, rel=1e-3)


def test_mix_window_holds_the_last_window_of_air_time():
    w = pred.MixWindow(window_s=240.0, block_s=15.0, skip_s=0.0)
    t = feed(w, 0.0, 400.0, 0.1, 100.0)
    t = feed(w, t, 120.0, 0.1, 200.0)
    # Half the window at each power (the oldest block counts with its part inside the window).
    assert w.stats().mean_w == pytest.approx(150.0, rel=0.01)
    assert w.span_s == pytest.approx(240.0)
    feed(w, t, 240.0, 0.1, 200.0)
    assert w.stats().mean_w == pytest.approx(200.0, rel=1e-6)


def test_mix_window_gap_in_telemetry_counts_at_most_the_hold():
    w = pred.MixWindow(skip_s=0.0, max_hold_s=20.0)
    t = feed(w, 0.0, 60.0, 0.1, 100.0)
    w.add(t + 300.0, 400.0, True)   # 300 s without telemetry: the sample stands for 20 s only
    assert w.stats().mean_w == pytest.approx((60.0 * 100.0 + 20.0 * 400.0) / 80.0, rel=1e-3)


def test_mix_spread_is_the_batch_means_spread():
    w = pred.MixWindow(window_s=240.0, block_s=15.0, skip_s=0.0)
    w.add(0.0, 100.0, True)   # the first sample stands for no time: the blocks start here
    t = 0.0
    for k in range(16):   # blocks alternating 100 W and 200 W: block means 100/200, sigma 50 sqrt(16/15)
        t = feed(w, t, 15.0, 0.5, 100.0 if k % 2 == 0 else 200.0)
    st = w.stats()
    assert st.mean_w == pytest.approx(150.0, rel=0.01)
    assert st.block_sigma_w == pytest.approx(50.0 * math.sqrt(16.0 / 15.0), rel=0.05)
    assert st.block_corr == 0.0     # alternating blocks are anti-correlated: no inflation
    sp = st.spread()
    assert sp.block_rel_sigma == pytest.approx(st.block_sigma_w / 150.0, rel=0.01)
    assert sp.rel_sigma == pytest.approx(sp.block_rel_sigma * math.sqrt(15.0 / 240.0), rel=0.01)
    # The mean over the next 60 s: 4 blocks; over a horizon shorter than a block: one block's spread.
    assert sp.future_rel_sigma(60.0) == pytest.approx(sp.block_rel_sigma / 2.0)
    assert sp.future_rel_sigma(5.0) == pytest.approx(sp.block_rel_sigma)


def test_mix_spread_of_correlated_blocks_is_inflated():
    w = pred.MixWindow(window_s=240.0, block_s=15.0, skip_s=0.0)
    t = feed(w, 0.0, 120.0, 0.5, 100.0)   # two long legs: consecutive blocks alike
    feed(w, t, 120.0, 0.5, 200.0)
    st = w.stats()
    assert st.block_corr > 0.5
    r = st.block_corr
    assert st.spread().block_rel_sigma == pytest.approx(st.block_sigma_w / st.mean_w * math.sqrt((1 + r) / (1 - r)))


# ------------------------------------------------------------------ the band
def _pack_state():
    params = load_profile("f450").battery
    x = np.array([0.8, 0.0, params.r0_ohm, params.capacity_ah, 1.0])
    P = np.diag([0.02 ** 2, 0.01 ** 2, (0.2 * params.r0_ohm) ** 2, (0.05 * params.capacity_ah) ** 2, 0.25 ** 2])
    return params, x, P


def test_measured_power_scenario_does_not_carry_the_k_p_uncertainty():
    params, x, P = _pack_state()
    sc = [pred.Scenario("model", np.zeros(0), np.zeros(0), 150.0),
          pred.Scenario("measured", np.zeros(0), np.zeros(0), 150.0, spread=pred.PowerSpread(measured=True))]
    res, _ = pred.predict_scenarios(params, x, P, sc)
    a, b = res["model"].time_to_cutoff, res["measured"].time_to_cutoff
    assert b.p50 == pytest.approx(a.p50)
    # k_p sigma 0.25 alone spreads the time by ~+-40 %; without it only SoC, R0 and Q are left (a few %).
    assert (a.p95 - a.p05) > 0.6 * a.p50
    assert (b.p95 - b.p05) < 0.25 * b.p50


def test_future_spread_widens_the_band_in_quadrature():
    params, x, P = _pack_state()
    P[4, 4] = 1e-8   # k_p known: the band is the state's and the mix's
    spread = pred.PowerSpread(block_rel_sigma=0.2, block_s=15.0, measured=False)
    sc = [pred.Scenario("plain", np.zeros(0), np.zeros(0), 150.0),
          pred.Scenario("mix", np.zeros(0), np.zeros(0), 150.0, spread=spread)]
    res, _ = pred.predict_scenarios(params, x, P, sc)
    a, b = res["plain"].time_to_cutoff, res["mix"].time_to_cutoff
    t0 = a.p50
    extra = pred.Z_05_95 * spread.future_rel_sigma(t0) * t0   # time ~ energy / power: elasticity ~1
    assert b.p50 == pytest.approx(t0)
    assert b.p95 - t0 == pytest.approx(math.hypot(a.p95 - t0, extra), rel=0.15)
    assert t0 - b.p05 == pytest.approx(math.hypot(t0 - a.p05, extra), rel=0.15)


def test_mix_peak_is_a_level_the_mix_holds_not_a_single_dash():
    w = pred.MixWindow(window_s=240.0, block_s=15.0, skip_s=0.0)
    t = feed(w, 0.0, 220.0, 0.1, 100.0)
    t = feed(w, t, 20.0, 0.1, 300.0)                        # one 20 s dash: 1/12 of the window
    st = w.stats()
    assert st.peak_w == pytest.approx(100.0)                # less than RECENT_PEAK_HOLD_S: not the mix's peak
    assert st.mean_w == pytest.approx((220.0 * 100.0 + 20.0 * 300.0) / 240.0, rel=1e-3)
    t = feed(w, t, 200.0, 0.1, 100.0)
    t = feed(w, t, 40.0, 0.1, 300.0)                        # a dash held longer than two blocks: the mix's peak
    assert w.stats().peak_w == pytest.approx(300.0)
    # Ground time is not in it, and the levels age with the window's air time.
    t = feed(w, t, 60.0, 0.1, 1000.0, airborne=False)
    t = feed(w, t, 240.0, 0.1, 150.0)
    assert w.stats().peak_w == pytest.approx(150.0)


def test_weighted_percentile_weighs_each_value_by_its_time():
    v, wt = np.array([3.0, 1.0, 2.0]), np.array([1.0, 8.0, 1.0])
    assert pred.weighted_percentile(v, wt, 50.0) == 1.0     # 80 % of the time at 1
    assert pred.weighted_percentile(v, wt, 85.0) == 2.0
    assert pred.weighted_percentile(v, wt, 95.0) == 3.0
    assert math.isnan(pred.weighted_percentile(v, np.zeros(3), 50.0))
    assert pred.RECENT_PEAK_PERCENTILE == pytest.approx(87.5)


# ------------------------------------------------------------------ the engine
@pytest.fixture(scope="module")
def dash_flight():
    return synth_flight(pattern="mixed", duration_s=1000.0, kp_truth=1.1, seed=4, dash=Dash(DASH_START_S, DASH_S, 20.0))


@pytest.fixture(scope="module")
def dash_records(dash_flight):
    """(flight time, record) once a second through the flight."""
    e = VehicleEngine(load_profile("f450"), vehicle="1")
    out = []
    for k, s in enumerate(dash_flight.samples):
        e.update(s)
        if k % 10 == 0:
            e.refresh()
            out.append((float(dash_flight.t_s[k]) - 5.0, e.prediction()))
    return out


def test_recent_unknown_with_a_reason_before_there_is_a_mix(dash_records):
    early = [p for ft, p in dash_records if ft < 10.0]
    assert early and all(math.isnan(p.time_remaining_s.get("recent", pred.Band()).p50) for p in early)
    assert all("needed" in p.reasons["recent"] for p in early)
    j = early[-1].to_json()
    assert j["time_remaining_s"]["recent"] == {"p05": None, "p50": None, "p95": None}
    # Known from takeoff + settling (5 s) + transient + the minimum mix.
    later = [p for ft, p in dash_records if ft > 5.0 + pred.RECENT_CLIMB_SKIP_S + pred.RECENT_MIN_S + 2.0]
    assert all(p.time_remaining_s["recent"].known and "recent" not in p.reasons for p in later[:50])


def _end_shift(records, name: str) -> tuple[float, float]:
    """Largest move of the predicted end (flight time + p50) during the dash and the two minutes after it
    (``current``'s peak window, which holds the dash that long), and the time left before it."""
    before = [(ft, p) for ft, p in records if DASH_START_S - 5.0 <= ft < DASH_START_S]
    during = [(ft, p) for ft, p in records if DASH_START_S <= ft <= DASH_START_S + DASH_S + pred.PEAK_WINDOW_S]
    ft0, p0 = before[-1]
    end0 = ft0 + p0.time_remaining_s[name].p50
    shift = max(abs(ft + p.time_remaining_s[name].p50 - end0) for ft, p in during)
    return shift, p0.time_remaining_s[name].p50


def test_recent_does_not_swing_when_a_dash_interrupts_the_mix(dash_flight, dash_records):
    # The dash at 20 m/s draws ~1.7x the mix's mean power. A 15 s window follows it (current). The 4 min mix
    # moves by (20 / 240) x 0.7 ~ 6 %, and the energy the dash really spends (20 s x 0.7 of the mix's power,
    # ~6 % of the time left) moves the end as much: ~12 % in all, a little more with the sag. The dash is not
    # the mix's peak (it is held for less than RECENT_PEAK_HOLD_S), so the cutoff check does not add to it.
    ft = dash_flight.t_s - 5.0
    mix_w = float(np.mean(dash_flight.power_w[(ft > DASH_START_S - pred.RECENT_WINDOW_S) & (ft < DASH_START_S)]))
    dash_w = float(np.mean(dash_flight.power_w[(ft > DASH_START_S + 4.0) & (ft < DASH_START_S + DASH_S - 4.0)]))
    assert 1.5 < dash_w / mix_w < 2.0
    rec_shift, rec_left = _end_shift(dash_records, "recent")
    cur_shift, cur_left = _end_shift(dash_records, "current")
    assert cur_shift > 0.2 * cur_left            # current swings: the failure the scenario is for
    assert rec_shift < 0.14 * rec_left           # with current's peak in its cutoff check it moved by 16 %
    assert rec_shift < 0.5 * cur_shift


def test_recent_before_the_dash_covers_the_flight_end(dash_flight, dash_records):
    # The truth flies the same mix to its cutoff (the dash included): the band holds the truth end.
    truth_end = dash_flight.t_cutoff_s - 5.0
    ft, p = [(ft, p) for ft, p in dash_records if ft < DASH_START_S][-1]
    b = p.time_remaining_s["recent"]
    assert b.p05 <= truth_end - ft <= b.p95


def test_battery_telemetry_only_gives_recent_from_measured_power():
    fl = synth_flight(pattern="mixed", duration_s=400.0, seed=3)
    e = VehicleEngine(load_profile("f450"), vehicle="2")
    # BATTERY_STATUS every ~12 s: voltage and current only, no kinematics, no landed state.
    for k in range(0, len(fl.samples), 120):
        s = fl.samples[k]
        e.update(TelemetrySample(t_s=s.t_s, vehicle="2", voltage_v=s.voltage_v, current_a=s.current_a))
    e.refresh()
    p = e.prediction()
    b = p.time_remaining_s["recent"]
    assert b.known and RECENT_MEASURED_FLAG in p.flags and "recent" not in p.reasons
    # A measured power's band carries the mix's spread and the pack's (its SoC, and the curve's uncertainty at the
    # end), not k_p's (that of a hover stand-in here): k_p's prior alone would make it 2 x 1.645 x KP_PRIOR_SIGMA
    # of p50 wide, on top of the pack's.
    assert b.p95 - b.p05 < 2.0 * 1.645 * KP_PRIOR_SIGMA * b.p50
    # The power it assumes is the measured mix's: the time is the pack's energy left at that power.
    meas = e.measured_mix.stats().mean_w
    assert meas == pytest.approx(float(np.mean(fl.power_w[fl.t_s > 5.0 + 10.0 + 5.0])), rel=0.1)


# ------------------------------------------------------------------ the record
def test_recent_in_the_prediction_schema(dash_records):
    schema = schemas_from_markdown(DOCS.read_text(encoding="utf-8"))["powersvc/prediction/v1"]
    assert "recent" in schema["properties"]["time_remaining_s"]["properties"]
    ft, p = dash_records[-1]
    j = p.to_json()
    assert j["time_remaining_s"]["recent"]["p50"] is not None
    assert validate_json(j, schema) == []
    bad = dict(j, time_remaining_s=dict(j["time_remaining_s"], recent={"p05": 1.0, "p50": "soon", "p95": 3.0}))
    assert validate_json(bad, schema) != []
    missing = dict(j, time_remaining_s=dict(j["time_remaining_s"], recent={"p50": 2.0}))
    assert validate_json(missing, schema) != []
