"""Predictor: bands against a truth computed by stepping the truth battery to the cutoff."""
from __future__ import annotations

import math

import numpy as np
import pytest

from powersvc.core import battery
from powersvc.core.profile import load_profile
from powersvc.engine import EngineConfig, VehicleEngine
from powersvc.prediction import predictor as pred
from powersvc.prediction.record import SCENARIOS
from support.synthetic import synth_flight

PREDICT_EVERY = 50  # samples (5 s at 10 Hz)


def fly(flight, engine, every=PREDICT_EVERY):
    out = []
    for k, s in enumerate(flight.samples):
        engine.update(s)
        if k % every == 0 and s.in_air:
            engine.refresh()
            out.append((k, engine.prediction()))
    return out


@pytest.fixture(scope="module")
def hover_run():
    # Constant power: hover at 1.1x the model, aged pack (capacity -10 % of the configured 1.5 Ah
    # (inside the 10 % prior), R0 +50 %).
    f = synth_flight(pattern="hover", kp_truth=1.1, capacity_ah=1.35, r0_ohm=0.045, seed=7)
    assert math.isfinite(f.t_cutoff_s)
    eng = VehicleEngine(load_profile("f450"), vehicle="1", capacity_configured=True)
    return f, fly(f, eng)


def test_truth_is_the_battery_model_cutoff(hover_run):
    f, _ = hover_run
    # Independent check of the truth: the ideal energy bound at the same power is an upper bound
    # and the first-sample rest voltage maps to the start SoC.
    p = f.power_w[f.power_w > 0].mean()
    t_flight = f.t_cutoff_s - 5.0
    assert t_flight < 0.95 * 1.35 * f.truth_battery.nominal_voltage_v * 3600.0 / p
    assert np.all(battery.cutoff_reached(f.truth_battery, f.voltage_v[:-1]) == False)  # noqa: E712


def test_hover_p50_within_5_percent_after_60_s(hover_run):
    f, preds = hover_run
    errs = []
    for k, p in preds:
        if f.t_s[k] >= 60.0 and f.t_cutoff_s - f.t_s[k] > 30.0:
            truth = f.t_cutoff_s - f.t_s[k]
            errs.append(abs(p.time_remaining_s["hover"].p50 - truth) / truth)
    assert len(errs) > 20
    assert max(errs) < 0.05


def test_band_ordered_and_covers_truth(hover_run):
    f, preds = hover_run
    covered = []
    for k, p in preds:
        b = p.time_remaining_s["hover"]
        assert b.p05 < b.p50 < b.p95
        truth = f.t_cutoff_s - f.t_s[k]
        covered.append(b.p05 <= truth <= b.p95)
    assert np.mean(covered) >= 0.8


def test_not_converged_at_start_then_converged(hover_run):
    _, preds = hover_run
    assert preds[0][1].converged is False
    assert "not_converged" in preds[0][1].flags
    assert preds[-1][1].converged is True


def test_power_correction_learned_through_noisy_kinematics(hover_run):
    _, preds = hover_run
    # The truth draws 1.1x the model; the engine sees it through filtered noisy velocity/attitude.
    assert preds[-1][1].k_p == pytest.approx(1.1, abs=0.03)
    assert preds[-1][1].power_model_corrected_w == pytest.approx(preds[-1][1].k_p * preds[-1][1].power_model_w)


def test_return_margin_decreases_and_goes_negative(hover_run):
    f, preds = hover_run
    m = np.array([p.return_margin_s for _, p in preds])
    wh = np.array([p.return_margin_wh for _, p in preds])
    assert np.all(np.isfinite(m[1:]))
    assert m[-1] < m[1]
    assert np.polyfit(np.arange(len(m) - 1), m[1:], 1)[0] < 0
    assert wh[-1] < wh[1]
    # Descending 20 m at 0.7 m/s takes 28.6 s: with less than that left the margin is negative.
    late = [p for k, p in preds if f.t_cutoff_s - f.t_s[k] < 20.0]
    assert late and all(p.return_margin_s < 0 for p in late)


def test_leg_times_from_geometry():
    plan = pred.MissionPlan(
        (pred.Waypoint((100.0, 0.0, -20.0)), pred.Waypoint((100.0, 0.0, -50.0), hold_s=10.0)),
        cruise_speed_m_s=5.0, climb_speed_m_s=3.0, land_speed_m_s=1.0,
    )
    legs = pred.mission_legs(plan, (0.0, 0.0, -20.0))
    # 100 m at 5 m/s; 30 m climb limited to 3 m/s; 10 s hold; 50 m landing at 1 m/s.
    np.testing.assert_allclose(legs.duration_s, [20.0, 10.0, 10.0, 50.0])
    np.testing.assert_allclose(legs.climb_m_s, [0.0, 3.0, 0.0, -1.0])
    assert legs.total_s == pytest.approx(90.0)
    # Items already reached are skipped.
    assert pred.mission_legs(plan, (100.0, 0.0, -20.0), seq=1).total_s == pytest.approx(10.0 + 10.0 + 50.0)
    ret = pred.return_legs((30.0, 40.0, -10.0), cruise_m_s=5.0, land_m_s=0.5, return_alt_m=30.0, climb_m_s=2.0)
    # Climb 20 m at 2 m/s, 50 m home at 5 m/s, descend 30 m at 0.5 m/s.
    np.testing.assert_allclose(ret.duration_s, [10.0, 10.0, 60.0])


def test_band_from_runs_linear_is_normal_quantile():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 5))
    P = A @ A.T + np.eye(5)
    g = rng.normal(size=5)
    offs = pred.sigma_offsets(P)
    b = pred.band_from_runs(3.0 + offs @ g)
    sd = math.sqrt(g @ P @ g)
    assert b.p50 == pytest.approx(3.0)
    assert b.p95 == pytest.approx(3.0 + 1.6448536 * sd, rel=1e-6)
    assert b.p05 == pytest.approx(3.0 - 1.6448536 * sd, rel=1e-6)


def test_predict_scenarios_constant_power_matches_direct_simulation():
    prof = load_profile("f450")
    b = prof.battery
    x = np.array([0.8, 0.1, 0.03, 1.5, 1.0])
    P = np.diag([1e-4, 1e-4, 1e-6, 1e-3, 1e-3])
    scen = [pred.Scenario("hover", np.zeros(0), np.zeros(0), 150.0),
            pred.Scenario("double", np.zeros(0), np.zeros(0), 300.0)]
    res, dt = pred.predict_scenarios(b, x, P, scen)
    st = battery.BatteryState(0.8, 0.1, 0.0, 0.0)
    from powersvc.core import endurance
    # The reference: the step-by-step zero-order hold at 0.1 s (converged to well under 0.1 s);
    # the predictor's second-order steps of ~TARGET_STEPS per run agree to 0.05 %.
    direct = endurance.simulate_to_cutoff(b, 150.0, 0.1, state=st, record_trace=False).time_s
    assert dt > 10.0
    assert res["hover"].time_to_cutoff.p50 == pytest.approx(direct, rel=5e-4)
    assert res["double"].time_to_cutoff.p50 < 0.5 * res["hover"].time_to_cutoff.p50  # more sag at higher power
    assert res["hover"].reason == "cutoff_voltage"


def test_beyond_the_horizon_is_unknown_not_the_horizon():
    """A pack that outlasts the simulated horizon (ground idle) must not report the horizon as its time."""
    prof = load_profile("f450")
    x = np.array([0.8, 0.1, 0.03, 1.5, 1.0])
    P = np.diag([1e-4, 1e-4, 1e-6, 1e-3, 1e-3])
    idle = [pred.Scenario("current", np.zeros(0), np.zeros(0), 0.5)]  # 0.5 W: ~30 h on 17 Wh
    res, _ = pred.predict_scenarios(prof.battery, x, P, idle, options=pred.RunOptions(dt_s=10.0, max_s=3600.0))
    band = res["current"].time_to_cutoff
    assert res["current"].reason == "max_time"
    assert not band.known and math.isnan(band.p95) and math.isnan(band.p05)
    # Only the optimistic side beyond the horizon: p50 known, p95 unknown.
    edge = [pred.Scenario("current", np.zeros(0), np.zeros(0), 18.0)]  # ~3500 s mean, members either side of 1 h
    res, _ = pred.predict_scenarios(prof.battery, x, np.diag([4e-3, 1e-4, 1e-6, 1e-2, 1e-3]), edge,
                                    options=pred.RunOptions(dt_s=5.0, max_s=3600.0))
    b = res["current"].time_to_cutoff
    assert b.known and b.p50 < 3600.0 and math.isnan(b.p95)


def test_mission_and_return_scenarios_in_engine():
    f = synth_flight(pattern="mixed", duration_s=400.0, kp_truth=1.0, seed=9)
    eng = VehicleEngine(load_profile("f450"), config=EngineConfig(rate_hz=2.0))
    plan = pred.MissionPlan((pred.Waypoint((200.0, 0.0, -20.0)), pred.Waypoint((200.0, 200.0, -20.0), hold_s=5.0),
                             pred.Waypoint((0.0, 0.0, -20.0))), cruise_speed_m_s=8.0)
    eng.set_mission(plan)
    preds = fly(f, eng, every=200)
    p = preds[3][1]
    assert p.mission_end_s > 0 and math.isfinite(p.mission_energy_left_wh)
    # The remaining mission from the first waypoint: legs at 8 m/s + hold + 20 m landing at 0.7 m/s.
    assert p.mission_end_s == pytest.approx(pred.mission_legs(plan, f.samples[preds[3][0]].pos_ned_m).total_s)
    mis = p.time_remaining_s["mission"]
    assert mis.p05 < mis.p50 < mis.p95
    # Feasible early on: the time to cutoff exceeds the mission, and the after-end time is their difference.
    if p.mission_after_end_s > 0:
        assert mis.p50 == pytest.approx(p.mission_end_s + p.mission_after_end_s, rel=1e-9)
    j = p.to_json()
    assert set(j["time_remaining_s"]) == set(SCENARIOS)
    assert j["mission"]["end_s"] == pytest.approx(p.mission_end_s)


def test_unknown_position_gives_nan_with_reason():
    f = synth_flight(pattern="hover", duration_s=30.0, seed=2)
    eng = VehicleEngine(load_profile("f450"))
    eng.set_mission(pred.MissionPlan((pred.Waypoint((10.0, 0.0, -20.0)),)))
    import dataclasses
    for s in f.samples:
        eng.update(dataclasses.replace(s, pos_ned_m=(math.nan, math.nan, math.nan)))
    eng.refresh()
    p = eng.prediction()
    assert not p.time_remaining_s.get("return", pred.Band()).known
    assert math.isnan(p.return_margin_s)
    assert "position" in p.reasons["return"] and "position" in p.reasons["mission"]
    assert p.to_json()["return"]["margin_s"] is None
    assert p.time_remaining_s["hover"].known


def test_peak_floor_brings_the_cutoff_forward_only_through_the_voltage():
    prof = load_profile("generic-1500")
    x = np.array([0.8, 0.05, 0.025, 4.0, 1.0])
    P = np.diag([1e-4, 1e-4, 1e-6, 1e-3, 1e-3])
    steady = pred.Scenario("current", np.zeros(0), np.zeros(0), 160.0)
    peaky = pred.Scenario("current", np.zeros(0), np.zeros(0), 160.0, peak_floor_w=450.0)
    below = pred.Scenario("current", np.zeros(0), np.zeros(0), 160.0, peak_floor_w=100.0)  # a "peak" under the mean
    (a, _), (b, _), (c, _) = (pred.predict_scenarios(prof.battery, x, P, [s], options=pred.RunOptions(dt_s=1.0))
                              for s in (steady, peaky, below))
    assert b["current"].time_to_cutoff.p50 < 0.95 * a["current"].time_to_cutoff.p50
    assert c["current"].time_to_cutoff.p50 == pytest.approx(a["current"].time_to_cutoff.p50)


def test_power_window_sustained_peak_ignores_single_spikes():
    w = pred.PowerWindow(120.0)
    for k in range(600):  # 60 s at 10 Hz: 150 W with one 0.1 s spike to 900 W and a 5 s climb at 260 W
        t = 0.1 * k
        p = 900.0 if k == 100 else 260.0 if 300 <= k < 350 else 150.0
        w.add(t, p)
    peak = w.sustained_peak_w(smooth_s=1.0, percentile=95.0)
    assert 240.0 < peak <= 260.0


def test_leg_power_cache_is_the_model_at_quantised_legs():
    prof = load_profile("generic-1500")
    legs = pred.Legs(np.array([10.0, 5.0, 3.0]), np.array([7.996, 0.0, 0.0]), np.array([0.0, 2.5, -0.7]),
                     np.array([0.7, 0.0, 0.0]))
    cache = pred.LegPowerCache(prof)
    got = cache.power_w(legs, 488.4)
    direct = pred.legs_model_power_w(prof, legs, 488.4)
    np.testing.assert_allclose(got, direct, rtol=1e-3)  # quantisation: 0.004 m/s, 0.3 deg, 0.4 m
    q = pred.Legs(legs.duration_s, np.array([8.0, 0.0, 0.0]), legs.climb_m_s, np.array([math.radians(40.0), 0.0, 0.0]))
    np.testing.assert_allclose(got, pred.legs_model_power_w(prof, q, 488.0), rtol=1e-12)
    # Remembered: the same legs again (and a cleared cache) give the same values.
    np.testing.assert_array_equal(cache.power_w(legs, 488.4), got)
    np.testing.assert_array_equal(pred.LegPowerCache(prof, size=1).power_w(legs, 488.4), got)
    assert cache.power_w(pred.Legs.empty()).shape == (0,)
    # A full cache starts again without losing the legs of the call that fills it.
    small = pred.LegPowerCache(prof, size=3)
    small.power_w(legs, 488.4)
    more = pred.Legs(np.array([1.0, 1.0]), np.array([8.0, 3.0]), np.zeros(2), np.zeros(2))
    mixed = pred.Legs(np.concatenate([legs.duration_s, more.duration_s]), np.concatenate([legs.speed_h_m_s, more.speed_h_m_s]),
                      np.concatenate([legs.climb_m_s, more.climb_m_s]), np.concatenate([legs.yaw_rad, more.yaw_rad]))
    np.testing.assert_array_equal(small.power_w(mixed, 488.4)[:3], got)


def test_power_window_peak_with_gaps_uses_the_sample_spacing():
    """NaN samples are not stored: a window with gaps smooths over the same 1 s of samples as one
    without (median spacing), so a gap does not raise the sustained peak."""
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 120.0, 0.1)
    p = 200.0 + 50.0 * rng.standard_normal(t.size)
    full, gappy = pred.PowerWindow(120.0), pred.PowerWindow(120.0)
    for k, (tt, pp) in enumerate(zip(t, p)):
        full.add(tt, pp)
        gappy.add(tt, math.nan if (k // 100) % 2 else pp)  # every other 10 s without power
    ref = full.sustained_peak_w()
    got = gappy.sustained_peak_w()
    # Same smoothing (10 samples) over half the data: the same distribution, within sampling error.
    assert got == pytest.approx(ref, rel=0.03)
    assert len(gappy) == len(full) // 2


@pytest.mark.parametrize("n", [1, 2, 3, 10, 241])
def test_quantile_linear_equals_numpy_percentile(n):
    """The window's quantile (two order statistics by partial sort) is numpy's default 'linear' percentile."""
    a = np.random.default_rng(n).normal(300.0, 40.0, n)
    for q in (0.0, 5.0, 37.3, 50.0, 95.0, 100.0):
        assert pred.quantile_linear(a, q) == pytest.approx(float(np.percentile(a, q)), rel=1e-13, abs=0.0)
    assert math.isnan(pred.quantile_linear(np.zeros(0), 50.0))


def test_predictor_nan_state_is_unknown_not_a_confident_cutoff():
    """A NaN in the battery state (here V_rc) gives no voltage: the mission band stays unknown instead
    of a cutoff placed at a leg break (review finding on the block solver's break check)."""
    b = load_profile("f450").battery
    x = np.array([0.8, np.nan, 0.03, 1.5, 1.0])
    P = np.diag([1e-4, 1e-4, 1e-6, 1e-3, 1e-3])
    sc = [pred.Scenario("mission", np.array([125.0, 60.0]), np.array([200.0, 150.0]), 150.0)]
    res, _ = pred.predict_scenarios(b, x, P, sc, options=pred.RunOptions(dt_s=10.0))
    assert res["mission"].reason != "cutoff_voltage"
    assert not res["mission"].time_to_cutoff.known


def test_non_finite_filter_state_gives_no_time_remaining_with_a_reason():
    """A filter that failed numerically (NaN in the state) publishes unknown times with the reason,
    and predictions return once the state is finite again."""
    f = synth_flight(pattern="hover", duration_s=30.0, seed=2)
    eng = VehicleEngine(load_profile("f450"))
    for s in f.samples:
        eng.update(s)
    eng.refresh()
    assert eng.prediction().time_remaining_s["hover"].known
    good = eng.ekf.kf.x.copy()
    eng.ekf.kf.x[1, 0] = math.nan
    eng.refresh()
    p = eng.prediction()
    assert p.time_remaining_s == {} and "not finite" in p.reasons["time_remaining_s"]
    assert "filter_not_finite" in p.flags and p.flags.count("not_converged") == 1
    j = p.to_json()
    assert all(j["time_remaining_s"][k]["p50"] is None for k in SCENARIOS)
    eng.ekf.kf.x[:] = good
    eng.refresh()
    assert eng.prediction().time_remaining_s["hover"].known
