"""benchmarks.power_forecast: the energy scoring of a forecast against persistence."""
from __future__ import annotations

import numpy as np
import pytest

from benchmarks.power_forecast import PERSISTENCE_WINDOWS_S, ForecastSeries, measured_mean_w, score_forecasts


def _series(power_w: np.ndarray, ours_w: np.ndarray, dt_s: float = 0.5) -> ForecastSeries:
    t = np.arange(len(power_w)) * dt_s
    return ForecastSeries(t, power_w, np.ones(len(t), bool), {10.0: ours_w})


def test_exact_forecast_scores_zero_and_a_biased_one_its_bias():
    p = np.full(200, 100.0)
    s = score_forecasts(_series(p, np.full(200, 110.0)))[0]
    assert s.horizon_s == 10.0 and s.n == 200 - 20   # instants whose 10 s lie inside the log
    assert s.ours_median == pytest.approx(0.10) and s.persistence_median == pytest.approx(0.0, abs=1e-12)


def test_energy_is_the_integral_over_the_horizon_ahead():
    # Power steps from 100 W to 300 W at t = 50 s: over [45, 55] s the mean is 200 W.
    t = np.arange(0.0, 100.0, 0.5)
    p = np.where(t < 50.0, 100.0, 300.0)
    ours = np.full(len(t), 200.0)
    s = score_forecasts(ForecastSeries(t, p, t == 45.0, {10.0: ours}))[0]
    assert s.n == 1
    # Trapezoid rule over the samples: 4.5 s at 100 W, the step's half-second at 200 W, 5 s at 300 W.
    e_j = 450.0 + 100.0 + 1500.0
    assert s.ours_median == pytest.approx(abs(2000.0 - e_j) / e_j)
    # Every persistence window sees 100 W before the step.
    assert s.persistence_median == pytest.approx(abs(1000.0 - e_j) / e_j)


def test_persistence_is_the_measured_mean_of_each_window_and_the_strongest_is_compared():
    # A power alternating 100 W / 300 W every 10 s: the mean over the next 10 s is 200 W wherever the
    # 20 s cycle is halfway through; a 0 s window (the last sample) says 100 or 300 W.
    t = np.arange(0.0, 400.0, 0.5)
    p = np.where((t // 10.0) % 2 == 0, 100.0, 300.0)
    series = ForecastSeries(t, p, np.ones(len(t), bool), {10.0: np.full(len(t), 200.0)})
    assert np.array_equal(measured_mean_w(series, 0.0), p)
    m2 = measured_mean_w(series, 2.0)
    k = int(np.searchsorted(t, 111.0))            # 1 s into a 300 W half: the trapezoids of [109, 111] s
    assert m2[k] == pytest.approx((100.0 * 0.5 + 200.0 * 0.5 + 300.0 * 0.5 + 300.0 * 0.5) / 2.0)
    assert measured_mean_w(series, 60.0)[0] == 100.0    # the log's first sample: the window holds only it
    s = score_forecasts(series)[0]
    assert set(s.persistence_medians) == {f"{w:g}" for w in PERSISTENCE_WINDOWS_S}
    # The strongest window is the one with the lowest median, and it is the one compared.
    assert s.persistence_median == pytest.approx(min(s.persistence_medians.values()))
    assert s.persistence_medians[f"{s.persistence_window_s:g}"] == s.persistence_median
    assert s.persistence_medians["0"] > s.persistence_medians["60"]   # the last sample misses by 50 % at best
