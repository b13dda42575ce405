"""The curve hypotheses of the learned pack (docs/estimation.md "Learned pack"): which one the battery filter runs
on, and how the band mixes in the one it does not run on."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from powersvc.estimation.battery_ekf import Q, SOC, BatteryEKF
from powersvc.estimation.learned_pack import learned_pack
from powersvc.estimation.pack_fit import PackFit
from support import pack_harness as ph

#: A 4S LiPo pack at rest, 3.85 V per cell (mid plateau of the LiPo table).
REST_V = 4 * 3.85


def _filter(**params) -> BatteryEKF:
    ekf = BatteryEKF(dataclasses.replace(ph.NAMEPLATE, **params))
    ekf.step(0.0, REST_V, 0.0)
    return ekf


def _fit(ekf: BatteryEKF, *, own: bool, soc: float, capacity_ah: float, p_own: float, sigma_soc: float = 0.02,
         correction_v: float = 0.0, alternative: PackFit | None = None) -> PackFit:
    k = ekf.curve.size
    return PackFit(soc=soc, capacity_ah=capacity_ah, cov_soc_q=np.diag([sigma_soc**2, 0.1**2]),
                   correction_v_per_cell=np.full(k, correction_v), correction_cov=np.eye(k) * 1e-8, bins=10,
                   own_curve_probability=p_own, own_curve=own, charge_ah=ekf.charge_ah, alternative=alternative)


def test_a_fit_that_rejects_the_own_curve_restores_the_profiles():
    """After an own-curve fit was taken (its curve the measurement model's), a later fit that favours the profile's
    curve puts the profile's curve back, clears the taken fit and takes that fit's SoC and capacity: no mix of the
    own curve with the other hypothesis's SoC."""
    ekf = _filter()
    profile = ekf.params
    own = _fit(ekf, own=True, soc=0.6, capacity_ah=4.2, p_own=0.9, correction_v=-0.05)
    ekf.take_fit(own)
    assert ekf.taken_fit is own and ekf.params.ocv_soc
    assert ekf.ocv_v(0.6) == pytest.approx(float(np.interp(0.6, ekf.curve.grid_soc, ekf.curve.base_on_grid_v)) * 4 - 0.2)
    table = _fit(ekf, own=False, soc=0.55, capacity_ah=4.8, p_own=0.2)
    ekf.take_fit(table)
    assert ekf.taken_fit is None and ekf.params == profile
    assert (ekf.soc, ekf.capacity_ah) == pytest.approx((0.55, 4.8))


def test_band_mixes_in_the_hypothesis_not_run_on():
    """With a reserve above the voltage end (SoC 0.3: the curve does not decide the end), the band's SoC and capacity are the mixture of the filter's (running) and the alternative's by its
    probability w: mean (1-w) m + w m', variance (1-w) s^2 + w s'^2 + w (1-w) d^2."""
    ekf = _filter(reserve_soc=0.3)
    run_soc, run_var, run_q = ekf.soc, ekf.P[SOC, SOC], ekf.capacity_ah
    w, alt_soc, alt_sigma, alt_q = 0.3, ekf.soc + 0.1, 0.05, 4.0
    alt = _fit(ekf, own=True, soc=alt_soc, capacity_ah=alt_q, p_own=w, sigma_soc=alt_sigma)
    ekf.fit = _fit(ekf, own=False, soc=run_soc, capacity_ah=run_q, p_own=w, alternative=alt)
    lp = learned_pack(ekf, 200.0)
    assert lp.x[SOC] == pytest.approx((1 - w) * run_soc + w * alt_soc)
    assert lp.x[Q] == pytest.approx((1 - w) * run_q + w * alt_q)
    assert lp.P[SOC, SOC] == pytest.approx((1 - w) * run_var + w * alt_sigma**2 + w * (1 - w) * 0.1**2)
    assert np.all(np.linalg.eigvalsh(0.5 * (lp.P + lp.P.T)) > -1e-12)


def test_band_of_a_pack_on_the_profiles_curve_is_the_filters():
    """Where the evidence gives the other hypothesis no probability the band's SoC and capacity are the filter's."""
    ekf = _filter(reserve_soc=0.3)
    alt = _fit(ekf, own=True, soc=ekf.soc + 0.2, capacity_ah=3.0, p_own=0.0)
    ekf.fit = _fit(ekf, own=False, soc=ekf.soc, capacity_ah=ekf.capacity_ah, p_own=0.0, alternative=alt)
    lp = learned_pack(ekf, 200.0)
    assert (lp.x[SOC], lp.x[Q], lp.P[SOC, SOC]) == pytest.approx((ekf.soc, ekf.capacity_ah, ekf.P[SOC, SOC]))
    assert math.isfinite(lp.end_soc)

