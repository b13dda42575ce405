"""Learning the pack (docs/estimation.md "Learned pack"): on packs whose OCV curve, capacity and resistance are not
the nameplate's (tests/support/pack_harness.py), the estimator converges to the true remaining time."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from powersvc.core import battery
from powersvc.estimation.battery_ekf import R0_PRIOR_ARRHENIUS_K, BatteryEKF
from powersvc.estimation.pack_fit import PackFitter
from support import pack_harness as ph
from support.pack_scoring import run_estimator, score

#: The last 20 % of a flight: median relative error of p50 (the issue's target is 10 % on the foreign suite; one
#: harness flight here, scored every 15 s).
LAST_FIFTH_MEDIAN_REL_ERROR = 0.20


def _pack(name: str) -> ph.TruthPack:
    return next(p for p in ph.harness_packs() if p.name == name)


@pytest.fixture(scope="module", params=["lgm50_liion"])
def foreign_run(request):
    """A pack with a published curve that is not the nameplate's (a Li-ion 21700 whose plateau is steeper than the
    table's and whose knee is lower), capacity +10 %, R0 1.2 x rising near empty, current gain +4 % and offset, a
    voltage offset, flown to its cutoff; predictions every 15 s."""
    pack = _pack(request.param)
    flight = ph.fly(pack, seed=1)
    return pack, flight, run_estimator(flight, predict_every_s=15.0)


def test_foreign_curve_converges_to_true_remaining_time(foreign_run):
    """Tolerance: in the last 20 % of the flight the median relative error of p50 against the truth pack's own
    time to cutoff is within 20 %, and from 60 % of the flight on, while more than a minute remains, no p50 is
    more than 50 % off (the filter that takes the profile's curve as the pack's: 38 % in the last 20 %, 41 % over
    the flight, its band holding the truth 7 % of the time)."""
    pack, flight, tr = foreign_run
    ok = np.isfinite(tr.truth_s) & (tr.truth_s > 0)
    rel = np.abs(tr.p50_s[ok] - tr.truth_s[ok]) / tr.truth_s[ok]
    t = tr.t_s[ok]
    last = t >= 0.8 * tr.t_end_s
    assert last.sum() >= 3
    assert np.median(rel[last]) <= LAST_FIFTH_MEDIAN_REL_ERROR, (pack.name, rel[last])
    assert np.max(rel[(t >= 0.6 * tr.t_end_s) & (tr.truth_s[ok] > 60.0)]) <= 0.5, (pack.name, rel)


def test_learned_capacity_is_the_packs(foreign_run):
    """At the end the learned capacity is the pack's (in the current sensor's units: gain x true) within 8 %,
    nearer than the nameplate's 5.0 Ah."""
    pack, _flight, tr = foreign_run
    truth_ah = pack.params.capacity_ah * pack.sensors.current_gain
    assert abs(tr.capacity_ah[-1] - truth_ah) <= 0.08 * truth_ah
    assert abs(tr.capacity_ah[-1] - truth_ah) < abs(pack.nameplate.capacity_ah - truth_ah)


def test_band_covers_the_truth(foreign_run):
    """The p05-p95 band holds the truth at most instants (~90 % is its meaning; >= 75 % here on one flight): the band
    mixes in the curve hypothesis the filter does not run on (with the held-out priors of prior_cells.toml the
    filter's band alone held the truth 51 % of the time here)."""
    _pack_, _flight, tr = foreign_run
    assert score(tr).coverage_p05_p95 >= 0.75


def _curve_points(fitter: PackFitter, params, capacity_ah: float, to_soc: float) -> float:
    """Rest-curve points of ``params`` (its own curve or its chemistry's) from full to ``to_soc``; the charge drawn."""
    charge = np.linspace(0.0, (1.0 - to_soc) * capacity_ah, 300)
    for c in charge:
        fitter.add(float(c), float(battery.ocv_v(params, 1.0 - c / capacity_ah)))
    return float(charge[-1])


def _fitter(bp) -> PackFitter:
    return PackFitter(bp, soc0=1.0, soc0_sigma=0.04, q0_ah=bp.capacity_ah, q0_sigma_ah=0.2 * bp.capacity_ah)


def test_fitter_learns_capacity_on_the_plateau_of_the_profiles_own_curve():
    """Points of the nameplate's own curve from a pack 20 % smaller: the base curve itself is the more likely
    hypothesis and the capacity is the pack's by half charge."""
    bp = ph.NAMEPLATE
    f = _fitter(bp)
    c = _curve_points(f, bp, 0.8 * bp.capacity_ah, to_soc=0.5)
    fit = f.fit(c, 0.5, bp.capacity_ah)
    assert fit.own_curve_probability < 0.5
    assert fit.capacity_ah == pytest.approx(0.8 * bp.capacity_ah, rel=0.05)


def test_fitter_on_a_foreign_curve_learns_capacity_from_the_knee():
    """Points of a published LiPo curve (Chen & Rincon-Mora 2006) from a pack 20 % smaller than the nameplate: on
    the plateau the capacity is within 3 of its sigmas (a flatter curve and a larger pack look alike there),
    through the knee it is the pack's within 8 % (the nameplate is 25 % off)."""
    bp = ph.NAMEPLATE
    soc, v = ph.truth_curve("lipo_chen2006")
    truth = dataclasses.replace(bp, ocv_soc=soc, ocv_v_per_cell=v)
    true_ah = 0.8 * bp.capacity_ah
    plateau = _fitter(bp)
    fit = plateau.fit(_curve_points(plateau, truth, true_ah, to_soc=0.5), 0.5, bp.capacity_ah)
    assert abs(fit.capacity_ah - true_ah) < 3.0 * fit.cov_soc_q[1, 1] ** 0.5  # not confidently wrong
    knee = _fitter(bp)
    fit = knee.fit(_curve_points(knee, truth, true_ah, to_soc=0.03), 0.03, true_ah)
    assert fit.capacity_ah == pytest.approx(true_ah, rel=0.08)
    assert fit.soc == pytest.approx(0.03, abs=0.03)


def test_fitter_has_no_pull_towards_a_large_capacity():
    """On the nameplate's own curve and capacity the posterior mean stays at the truth (within its 5 % grid step
    and the prior's pull): no Occam factor favouring a capacity under which the points span less of the curve."""
    bp = ph.NAMEPLATE
    f = _fitter(bp)
    c = _curve_points(f, bp, bp.capacity_ah, to_soc=0.4)
    assert f.fit(c, 0.4, bp.capacity_ah).capacity_ah == pytest.approx(bp.capacity_ah, rel=0.05)


def test_measured_temperature_sets_the_resistance_shape():
    """A cold pack (0 degC) whose R0 rises from 25 degC with k = 3000 K (the Palladium 1500 mAh cell of
    powersvc/estimation/prior_cells.toml: R0 x 2.5), the filter assuming the published median
    R0_PRIOR_ARRHENIUS_K (2660 K, x 2.26): with the temperature the filter's R0 state is the resistance at
    25 degC as its own k refers it back, R0(0 degC) / its factor, i.e. the truth's 25 degC value x
    exp((3000 - 2660) (1/273.15 - 1/298.15)) = 1.11 (the documented bias of an assumed shape); without the
    temperature, the resistance at 0 degC."""
    k_truth = 3000.0
    truth = dataclasses.replace(ph.NAMEPLATE, r0_ohm=0.020, r0_arrhenius_k=k_truth)
    assert k_truth != R0_PRIOR_ARRHENIUS_K
    pack = ph.TruthPack("cold", truth, ph.NAMEPLATE, 0.0, ph.SensorErrors(), 1.0, 220.0)
    flight = ph.fly(pack, seed=3, max_s=300.0)
    r0 = {}
    for known in (True, False):
        ekf = BatteryEKF(ph.NAMEPLATE)
        for k in range(len(flight.t_s)):
            ekf.step(float(flight.t_s[k]), float(flight.voltage_v[k]), float(flight.current_a[k]), math.nan,
                     float(flight.temperature_c[k]) if known else math.nan)
        r0[known] = ekf.r0_ohm
    bias = math.exp((k_truth - R0_PRIOR_ARRHENIUS_K) * (1.0 / 273.15 - 1.0 / 298.15))
    assert r0[True] == pytest.approx(0.020 * bias, rel=0.05)
    assert r0[False] == pytest.approx(float(battery.r0_ohm_at(truth, None, 0.0)), rel=0.15)
