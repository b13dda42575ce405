"""The engine's power forecast (``VehicleEngine.power_forecast_w``, prediction/power_forecast.py): the
measured power of the vehicle carrying its weight at short horizons (over the longest window without a level
change), the recent mix's at long ones, the hover power in the takeoff transient."""
from __future__ import annotations

import math

import numpy as np
import pytest

from powersvc.core.profile import load_profile
from powersvc.engine import VehicleEngine
from powersvc.prediction import predictor as pred
from powersvc.prediction.power_forecast import TAKEOFF_TRANSIENT_S, PresentPower
from powersvc.samples import TelemetrySample
from support.synthetic import synth_flight


def test_mean_reverting_power_limits_and_value():
    f = pred.mean_reverting_power_w
    assert f(300.0, 200.0, 1e-9, 15.0) == pytest.approx(300.0)
    assert f(300.0, 200.0, 0.0, 15.0) == 300.0
    assert f(300.0, 200.0, 1e9, 15.0) == pytest.approx(200.0, abs=1e-3)
    # Mean of mix + (level - mix) exp(-s / tau) over [0, tau]: (1 - 1/e) of the excess.
    assert f(300.0, 200.0, 15.0, 15.0) == pytest.approx(200.0 + 100.0 * (1.0 - math.exp(-1.0)))
    assert f(300.0, math.nan, 60.0, 15.0) == 300.0   # no mix yet: the present power


@pytest.fixture(scope="module")
def biased_flight():
    # The pack draws 1.3x the model's power: k_p starts at 1.0 and learns it over minutes.
    return synth_flight(pattern="mixed", duration_s=400.0, kp_truth=1.3, seed=6)


def _engine_through(samples) -> VehicleEngine:
    e = VehicleEngine(load_profile("f450"), vehicle="3")
    for s in samples:
        e.update(s)
    return e


def test_short_horizon_forecast_is_the_measured_power_not_k_p_times_model(biased_flight):
    fl = biased_flight
    e = _engine_through(fl.samples[:int(np.searchsorted(fl.t_s, 5.0 + 80.0))])   # the recent mix known
    fast = e.power_forecast_w(1e-6)
    # The present power: the measured power of the vehicle carrying its weight (PresentPower's level).
    assert fast == pytest.approx(e.present_power.level_w(), rel=1e-6)
    long = e.power_forecast_w(1e7)
    # k_p (the long horizon's correction) says nothing at short horizons: a k_p twice as large leaves
    # the short forecast as it was and doubles the long one.
    kp = e.ekf.k_p
    e.ekf.apply_prior(k_p=(2.0 * kp, 1e-3))
    assert e.power_forecast_w(1e-6) == pytest.approx(fast, rel=1e-6)
    assert e.power_forecast_w(1e7) == pytest.approx(2.0 * long, rel=1e-3)


def test_short_horizon_forecast_follows_a_maneuver_change_at_once(biased_flight):
    # Seconds after a cruise leg starts or ends (the 50 s cycles), the 15 s measured mean still holds
    # the maneuver before; the model now, corrected to the measured power, has the new one.
    fl = biased_flight
    phase = np.mod(fl.t_s - 5.0, 50.0)
    e = VehicleEngine(load_profile("f450"), vehicle="6")
    ours, pers = [], []
    for k, s in enumerate(fl.samples):
        e.update(s)
        after_change = (6.0 <= phase[k] < 10.0) or (32.0 <= phase[k] < 36.0)
        if fl.t_s[k] > 60.0 and after_change and k % 5 == 0:
            truth = float(np.mean(fl.power_w[k:k + 10]))   # the next second
            ours.append(abs(e.power_forecast_w(1.0) - truth) / truth)
            pers.append(abs(e.measured_window.mean_w - truth) / truth)
    assert len(ours) > 20
    assert np.median(ours) < 0.5 * np.median(pers)


def test_forecast_without_model_power_is_the_measured_mean_of_its_steady_window():
    # Battery telemetry only, 10 Hz, carrying its weight (in_air unknown, hover-like power): 150 W with white
    # sensor noise, then a step to 200 W. Steady, the present power is the mean of the whole current window
    # (the noise averaged); 4 s after the step, the mean since the step (the level before it is gone).
    rng = np.random.default_rng(14)
    e = VehicleEngine(load_profile("f450"), vehicle="4")
    noise = rng.normal(0.0, 10.0, 600)

    def feed(k0, k1, level_w):
        for k in range(k0, k1):
            e.update(TelemetrySample(t_s=k * 0.1, voltage_v=15.0, current_a=(level_w + noise[k]) / 15.0))
    feed(0, 300, 150.0)
    window = 150.0 + noise[150:300]                # the samples of the last 15 s (t >= 15 s)
    assert e.power_forecast_w(0.01) == pytest.approx(np.mean(window), rel=1e-9)
    assert e.power_forecast_w(10.0) == pytest.approx(np.mean(window), rel=1e-9)   # no mix yet: it persists
    feed(300, 340, 200.0)
    since_step = 200.0 + noise[300:340]
    assert e.power_forecast_w(0.01) == pytest.approx(np.mean(since_step), abs=2.0 * 10.0 / math.sqrt(20))


def test_present_power_takes_the_longest_window_without_a_level_change():
    pp = PresentPower(window_s=15.0, recent_s=2.0)
    for k in range(151):
        pp.add(0.1 * k, 100.0 + (1.0 if k % 2 else -1.0), True)
    assert pp.level_w() == pytest.approx(100.0, abs=0.01)      # 15 s of one level, +-1 W noise
    for k in range(151, 181):                                   # 3 s at 130 W
        pp.add(0.1 * k, 130.0 + (1.0 if k % 2 else -1.0), True)
    assert pp.level_w() == pytest.approx(130.0, abs=0.1)       # from the change on: 3 s, not 15
    pp.add(18.1, 130.0, False)                                  # landed: cleared
    assert not pp.known and math.isnan(pp.level_w())


def test_takeoff_transient_forecast_is_the_hover_power_and_k_p_waits_for_hover_power():
    # The land detector says airborne while the vehicle still spools up (the real PX4 log): 20 W for 10 s, then
    # the hover power. Until it draws hover-like power it does not carry its weight: k_p learns nothing from
    # the spool-up, and the forecast over a minute is close to the model's hover power, not the 20 W.
    prof = load_profile("f450")
    e = VehicleEngine(prof, vehicle="7")
    hover_w = e._hover_model_w(math.nan)
    for k in range(150):
        e.update(TelemetrySample(t_s=0.1 * k, voltage_v=15.0, current_a=20.0 / 15.0, in_air=k >= 50,
                                 vel_ned_m_s=(0.0, 0.0, 0.0), q_wxyz=(1.0, 0.0, 0.0, 0.0),
                                 rates_frd_rad_s=(0.0, 0.0, 0.0)))
    assert not e.present_power.known                            # 10 s airborne at 20 W: not carrying
    assert e.ekf.k_p == pytest.approx(1.0)                      # nothing learned from the spool-up
    f60 = e.power_forecast_w(60.0)
    relax = pred.mean_reverting_power_w(20.0, hover_w, 60.0, TAKEOFF_TRANSIENT_S)
    assert f60 == pytest.approx(relax, rel=1e-9) and f60 > 0.85 * hover_w
    for k in range(150, 200):                                   # hover power drawn: it carries its weight
        e.update(TelemetrySample(t_s=0.1 * k, voltage_v=15.0, current_a=hover_w / 15.0, in_air=True,
                                 vel_ned_m_s=(0.0, 0.0, 0.0), q_wxyz=(1.0, 0.0, 0.0, 0.0),
                                 rates_frd_rad_s=(0.0, 0.0, 0.0)))
    assert e.present_power.known and e.power_forecast_w(1e-6) == pytest.approx(hover_w, rel=1e-6)


def test_long_horizon_forecast_is_the_recent_mix(biased_flight):
    e = _engine_through(biased_flight.samples)
    mix = e.recent_power_w()
    assert math.isfinite(mix)
    assert e.power_forecast_w(1e7) == pytest.approx(mix, rel=1e-4)
    p = e.prediction()
    assert mix == pytest.approx(p.k_p * e.model_mix.stats().mean_w, rel=1e-9)


def test_sixty_second_forecast_beats_persistence_on_a_repeating_mix(biased_flight):
    # 50 s cycles of cruise and hover: the last 15 s say little of the next minute, the mix does.
    fl = biased_flight
    t = fl.t_s
    e_cum = np.concatenate([[0.0], np.cumsum(0.5 * (fl.power_w[1:] + fl.power_w[:-1]) * np.diff(t))])
    e = VehicleEngine(load_profile("f450"), vehicle="5")
    ours, pers = [], []
    for k, s in enumerate(fl.samples):
        e.update(s)
        if k % 20 or t[k] < 120.0 or t[k] + 60.0 > t[-1]:
            continue
        truth = (np.interp(t[k] + 60.0, t, e_cum) - e_cum[k]) / 60.0
        ours.append(abs(e.power_forecast_w(60.0) - truth) / truth)
        pers.append(abs(e.measured_window.mean_w - truth) / truth)
    assert len(ours) > 50
    assert np.median(ours) < 0.5 * np.median(pers)
