"""Autopilot baselines (docs/reference.md §7) on constant-current telemetry."""
from __future__ import annotations

import math

import numpy as np
import pytest

from powersvc.core import battery
from powersvc.core.profile import load_profile
from powersvc.core.units import S_PER_H
from powersvc.estimation.baselines import (
    PX4_CURRENT_AVERAGE_TAU_S, ArduPilotBaseline, LinearSoCBaseline, PX4Baseline,
)
from powersvc.samples import TelemetrySample

CURRENT_A = 10.0
CAPACITY_AH = 1.5  # f450 profile


def constant_current_samples(duration_s=120.0, dt_s=0.1, current_a=CURRENT_A, start_soc=0.9):
    b = load_profile("f450").battery
    st = battery.initial_state(b, soc=start_soc)
    out = []
    for k in range(int(duration_s / dt_s)):
        st, v = battery.step_current(b, st, current_a, dt_s)
        out.append(TelemetrySample(t_s=k * dt_s, voltage_v=float(v), current_a=current_a))
    return b, out


def test_px4_time_remaining_is_soc_capacity_over_average_current():
    b, samples = constant_current_samples()
    px4 = PX4Baseline(b)
    for s in samples:
        px4.update(s)
    # Constant current: the 50 s alpha filter sits at the current itself.
    assert px4.i_avg_a == pytest.approx(CURRENT_A, rel=1e-9)
    assert px4.time_remaining_s() == pytest.approx(px4.soc * CAPACITY_AH / CURRENT_A * 3600.0, rel=1e-9)
    assert 0.0 < px4.soc < 1.0


def test_px4_soc_follows_coulomb_counting():
    b, samples = constant_current_samples(duration_s=120.0)
    px4 = PX4Baseline(b)
    px4.update(samples[0])
    soc0 = px4.soc
    for s in samples[1:]:
        px4.update(s)
    dsoc_cc = CURRENT_A * (samples[-1].t_s - samples[0].t_s) / S_PER_H / CAPACITY_AH  # 0.222
    # The voltage weight is small (3e-2/s x (1 - SoC_v)): within 25 % of pure coulomb counting.
    assert soc0 - px4.soc == pytest.approx(dsoc_cc, rel=0.25)


def test_px4_average_current_has_50_s_time_constant():
    b = load_profile("f450").battery
    px4 = PX4Baseline(b)
    dt = 0.1
    px4.update(TelemetrySample(t_s=0.0, voltage_v=16.0, current_a=0.0))
    n = int(PX4_CURRENT_AVERAGE_TAU_S / dt)
    for k in range(1, n + 1):
        px4.update(TelemetrySample(t_s=k * dt, voltage_v=15.5, current_a=10.0))
    # After one time constant a first-order filter reaches 1 - 1/e of the step.
    assert px4.i_avg_a == pytest.approx(10.0 * (1 - math.exp(-1)), rel=0.01)


@pytest.mark.parametrize("cls", [PX4Baseline, ArduPilotBaseline])
def test_nan_without_capacity(cls):
    b, samples = constant_current_samples(duration_s=20.0)
    est = cls(b, capacity_configured=False)
    for s in samples:
        est.update(s)
    assert math.isnan(est.time_remaining_s())


def test_ardupilot_remaining_ah_over_current():
    b, samples = constant_current_samples(duration_s=60.0)
    ap = ArduPilotBaseline(b)
    for s in samples:
        ap.update(s)
    consumed = CURRENT_A * (samples[-1].t_s - samples[0].t_s) / S_PER_H
    assert ap.remaining_ah == pytest.approx(CAPACITY_AH - consumed, rel=1e-9)
    assert ap.time_remaining_s() == pytest.approx((CAPACITY_AH - consumed) / CURRENT_A * 3600.0, rel=1e-9)


def test_zero_or_nan_current_gives_nan_not_zero():
    b = load_profile("f450").battery
    for cls in (PX4Baseline, ArduPilotBaseline, LinearSoCBaseline):
        est = cls(b)
        est.update(TelemetrySample(t_s=0.0, voltage_v=16.0, current_a=0.0))
        est.update(TelemetrySample(t_s=0.1, voltage_v=math.nan, current_a=math.nan))
        assert math.isnan(est.time_remaining_s())


def test_linear_extrapolation_on_constant_current():
    b, samples = constant_current_samples(duration_s=90.0)
    lin = LinearSoCBaseline(b)
    for s in samples:
        lin.update(s)
    soc = lin.remaining()
    slope = CURRENT_A / S_PER_H / CAPACITY_AH  # SoC per second by coulomb counting
    assert lin.time_remaining_s() == pytest.approx(soc / slope, rel=0.25)


def test_time_backwards_does_not_count_negative_charge():
    b = load_profile("f450").battery
    ap = ArduPilotBaseline(b)
    for t in (10.0, 10.1, 10.2, 3.0, 3.1):
        ap.update(TelemetrySample(t_s=t, voltage_v=15.5, current_a=10.0))
    assert ap.remaining_ah <= CAPACITY_AH
    assert ap.remaining_ah == pytest.approx(CAPACITY_AH - 10.0 * 0.3 / S_PER_H, rel=1e-9)
