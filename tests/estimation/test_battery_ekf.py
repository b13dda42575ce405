"""Battery EKF on synthetic telemetry (no simulator): a truth trajectory -> rotor model -> battery
equivalent circuit with a truth pack -> noisy samples (the generator is support/synthetic.py)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from powersvc.core import battery
from powersvc.core.profile import load_profile
from powersvc.estimation.battery_ekf import (
    CHI2_GATE_1DOF, CONVERGED_SOC_SIGMA, KP, Q, R0, SOC, BatteryEKF,
)
from support.synthetic import PROFILE, flight_profile, run_ekf, synth_flight


@pytest.fixture(scope="module")
def aged_flight():
    # Truth pack: 20 % less capacity and 50 % more resistance than the profile says; power 1.1x the model.
    return synth_flight(pattern="mixed", kp_truth=1.1, capacity_ah=1.2, r0_ohm=0.045, seed=3)


def test_ekf_recovers_state_with_configured_capacity(aged_flight):
    f = aged_flight
    assert math.isfinite(f.t_cutoff_s)  # the flight ends at the cutoff
    ekf = BatteryEKF(flight_profile().battery, capacity_configured=True)
    hist = run_ekf(f, ekf)
    t = np.array([h[0] for h in hist])
    x = np.array([h[1] for h in hist])
    after = t > 60.0
    assert np.max(np.abs(x[after, SOC] - f.soc[after])) < 0.04
    assert abs(ekf.r0_ohm - 0.045) / 0.045 < 0.30
    assert abs(ekf.k_p - 1.1) < 0.03
    assert abs(ekf.capacity_ah - 1.2) / 1.2 < 0.15
    assert ekf.converged


@pytest.mark.parametrize("prior_factor", [0.6, 1.4])
def test_capacity_learned_when_not_configured(aged_flight, prior_factor):
    f = aged_flight
    ekf = BatteryEKF(flight_profile().battery, capacity_configured=False, capacity_prior_ah=1.2 * prior_factor)
    assert not ekf.converged
    hist = run_ekf(f, ekf)
    assert abs(ekf.capacity_ah - 1.2) / 1.2 < 0.15
    t = np.array([h[0] for h in hist])
    x = np.array([h[1] for h in hist])
    late = t > 0.5 * t[-1]
    assert np.max(np.abs(x[late, SOC] - f.soc[late])) < 0.05
    assert abs(ekf.r0_ohm - 0.045) / 0.045 < 0.30
    assert ekf.converged


def test_not_converged_at_start():
    ekf = BatteryEKF(flight_profile().battery, capacity_configured=False, capacity_prior_ah=1.0)
    assert not ekf.converged  # not even initialised
    ekf.step(0.0, 16.4, 0.1)
    assert ekf.initialized and not ekf.converged
    # Rest voltage -> SoC by inverse OCV: 16.4 V / 4 cells = 4.10 V/cell -> between 0.9 (4.08) and 1.0 (4.20).
    assert 0.9 < ekf.soc < 0.95
    assert ekf.soc_sigma > CONVERGED_SOC_SIGMA


def test_rest_voltage_initialisation_of_half_charged_pack():
    prof = flight_profile()
    ekf = BatteryEKF(prof.battery)
    v = float(battery.ocv_v(prof.battery, 0.55))
    ekf.step(0.0, v, 0.0)
    assert abs(ekf.soc - 0.55) < 1e-3


def test_outliers_rejected_and_estimate_unaffected():
    f = synth_flight(pattern="mixed", duration_s=200.0, kp_truth=1.1, seed=5)
    clean = BatteryEKF(flight_profile().battery)
    run_ekf(f, clean)
    dirty_samples = list(f.samples)
    rng = np.random.default_rng(11)
    idx = rng.choice(np.arange(600, len(dirty_samples)), size=30, replace=False)
    for k in idx:
        s = dirty_samples[k]
        dirty_samples[k] = dataclasses.replace(s, voltage_v=s.voltage_v + rng.choice([-1.0, 1.0]) * 3.0)
    dirty = BatteryEKF(flight_profile().battery)
    run_ekf(dataclasses.replace(f, samples=dirty_samples), dirty)
    assert dirty.stats.rejected_voltage >= 30
    assert clean.stats.rejected_voltage < 5
    assert abs(dirty.soc - clean.soc) < 0.005
    assert abs(dirty.r0_ohm - clean.r0_ohm) / clean.r0_ohm < 0.05


def test_nan_measurement_only_predicts():
    prof = flight_profile()
    a = BatteryEKF(prof.battery)
    b = BatteryEKF(prof.battery)
    for e in (a, b):
        e.step(0.0, 16.0, 0.0)
        e.step(0.1, 15.6, 10.0, 150.0)
    a.step(0.2, math.nan, 10.0, 150.0)   # voltage unknown: prediction only
    b.predict(0.1, 10.0)                 # the same prediction by hand
    b.t_s = 0.2
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-18)
    assert a.stats.skipped_nan >= 1
    # NaN is not zero: a zero voltage would have been a (rejected) huge innovation.
    assert a.stats.rejected_voltage == 0
    # Unknown current: the last current is held and the SoC uncertainty grows faster.
    c = BatteryEKF(prof.battery)
    c.step(0.0, 16.0, 0.0)
    c.step(0.1, 15.6, 10.0, 150.0)
    p0 = c.P[SOC, SOC]
    c.step(1.1, math.nan, math.nan)
    assert c.soc < 0.2 + a.soc  # it still counted charge out
    assert c.P[SOC, SOC] > p0


def test_covariance_stays_symmetric_positive_definite(aged_flight):
    ekf = BatteryEKF(flight_profile().battery, capacity_configured=False, capacity_prior_ah=0.8)
    hist = run_ekf(aged_flight, ekf, every=25)
    for _, _, P in hist:
        assert np.allclose(P, P.T, atol=0, rtol=1e-12)
        assert np.linalg.eigvalsh(P).min() > 0
    snap = ekf.snapshot()
    assert snap["soc_sigma"] == pytest.approx(math.sqrt(ekf.P[SOC, SOC]))
    assert snap["capacity_ah_sigma"] == pytest.approx(math.sqrt(ekf.P[Q, Q]))
    assert len(snap["covariance"]) == 5


def test_gate_constant_is_chi2_999():
    from scipy.stats import chi2
    assert CHI2_GATE_1DOF == pytest.approx(chi2.ppf(0.999, 1), rel=1e-4)


def test_time_backwards_does_not_predict():
    ekf = BatteryEKF(flight_profile().battery)
    ekf.step(10.0, 16.0, 0.0)
    ekf.step(10.1, 15.6, 10.0, 150.0)
    soc = ekf.soc
    ekf.step(5.0, math.nan, 10.0)   # clock jumped back, no voltage
    assert ekf.soc == soc
    assert ekf.t_s == 5.0


def test_indices():
    assert (SOC, R0, Q, KP) == (0, 2, 3, 4)


def test_power_rejection_streak_widens_k_p_and_recovers():
    """A k_p pinned at a wrong value with a tight variance must not stay stuck once power agrees again."""
    ekf = BatteryEKF(load_profile(PROFILE).battery)
    ekf.step(0.0, 16.0, 0.5)
    ekf.kf.x[4, 0] = 1.6            # wrong, as learned during a spool-up
    ekf.kf.P[4, 4] = 1e-6           # and (over)confident
    t = 0.0
    for _ in range(600):            # 60 s of hover where measured power = model power
        t += 0.1
        ekf.step(t, 16.0 - 0.0005 * t, 10.0, (16.0 - 0.0005 * t) * 10.0)  # model power = V I
    assert ekf.stats.inflations >= 1
    assert ekf.k_p == pytest.approx(1.0, abs=0.05)
