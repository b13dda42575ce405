"""The pack the forward model runs on: the battery filter's estimate as a ``BatteryParams`` (the learned OCV
curve as ``ocv_soc``/``ocv_v_per_cell``, the learned capacity, R0) and the state and covariance of its five
states for the band's sigma points.

The forward model's members vary the filter's states (SoC, V_rc, R0, Q, k_p) around the learned pack; the OCV
curve is one (the learned mean) for all of them. Its uncertainty enters the band through the SoC axis: a
correction ``dc`` of the curve near the end of the flight moves the SoC at which the loaded voltage reaches the
cutoff by ``-phi(s_end) . dc / slope(s_end)`` (per cell), which for the time to cutoff is the same as the
present SoC moved the other way; that variance is added to the SoC's (docs/estimation.md "Learned pack"). Where
the time runs to a charge limit (a reserve above the voltage cutoff's SoC) the curve does not decide the end.

The filter runs on one hypothesis about the curve: the profile's, or the pack's own once the pack fitter finds
it the more likely (``pack_fit``). The other one keeps its posterior probability, and the band mixes it in
(Bayesian model averaging of SoC and capacity): its SoC, carried to the present by the charge drawn since the fit
and expressed as the same charge above the end on the running curve (``s_end + (SoC - s_end')`` with ``s_end'``
the end on its own curve), and its capacity enter the mean and covariance of those two states by the
probability (mixture moments), so a hypothesis the evidence has not ruled out widens the band instead of
being ignored.

R0 of the forward model is the filter's reference R0 times the shape of ``battery.r0_ohm_at`` at the end's SoC
and the last measured temperature: the resistance that decides when the loaded voltage reaches the cutoff
(earlier in the flight it only changes the losses, by a few percent of the IR drop).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..core.endurance import PackThermal, soc_at_energy_left
from ..core.profile import BatteryParams
from .battery_ekf import Q, R0, SOC, BatteryEKF, r0_shape_params
from .pack_fit import PackFit

__all__ = ["END_SLOPE_WINDOW_SOC", "MIN_END_SLOPE_V_PER_CELL", "MIN_CAPACITY_AH", "LearnedPack", "learned_pack",
           "end_soc", "reserve_soc_of", "pack_thermal"]

#: The curve's slope at the end is averaged over this SoC window (the end is not known to better than that).
END_SLOPE_WINDOW_SOC = 0.05
#: Floor of that slope, V per cell per unit SoC: on a flat stretch a voltage correction would map to an
#: unbounded SoC shift; 0.2 V/unit SoC is about the flattest stretch of the published LiPo curves (AN4189:
#: 3.741 to 3.775 V over 0.2-0.3 SoC, 0.34 V/unit; the QRD 4.35 V cell over 0.06-0.11: 0.1 V/unit).
MIN_END_SLOPE_V_PER_CELL = 0.2
#: Smallest capacity a reserve in Ah or Wh is divided by, Ah (keeps it finite; far below any flown pack's).
MIN_CAPACITY_AH = 1e-9
_END_GRID = np.linspace(0.0, 1.0, 401)


@dataclass(frozen=True)
class LearnedPack:
    """What the forward model runs on."""

    params: BatteryParams
    #: The filter's states (SoC, V_rc, R0 where the end is decided, Q, k_p) and their band covariance.
    x: np.ndarray
    P: np.ndarray
    #: SoC at which the loaded voltage reaches the cutoff at the demand given (NaN: not within 0..1).
    end_soc: float
    #: Last measured pack temperature, degC (NaN: unknown).
    temperature_c: float
    #: The pack's temperature and R0(SoC, T) for the forward model to carry along the flight, None where
    #: nothing would vary (an isothermal pack without a rise of R0 near empty) or the temperature is unknown.
    thermal: PackThermal | None = None


def end_soc(ekf: BatteryEKF, power_w: float) -> float:
    """The highest SoC of the filter's curve at which the loaded voltage at ``power_w`` is at or below the
    cutoff (NaN when nowhere in 0..1, or the demand is unknown)."""
    p = ekf.params
    ocv = np.interp(_END_GRID, *(np.asarray(a, dtype=float) for a in p.ocv_table)) if not p.ocv_soc else \
        np.interp(_END_GRID, np.asarray(p.ocv_soc), np.asarray(p.ocv_v_per_cell)) * p.cells_series
    return _end_on(ekf, ocv, power_w)


def _end_on(ekf: BatteryEKF, ocv_v: np.ndarray, power_w: float) -> float:
    """``end_soc`` on the pack curve ``ocv_v`` (pack volts at ``_END_GRID``)."""
    if not (math.isfinite(power_w) and power_w > 0):
        return math.nan
    r0 = float(ekf.kf.x[R0, 0]) * np.asarray(ekf.r0_shape(_END_GRID), dtype=float)
    disc = ocv_v * ocv_v - 4.0 * r0 * power_w
    # where the pack cannot deliver the power at all (disc < 0) there is no loaded voltage: NaN, and past the end
    v_loaded = np.where(disc >= 0, 0.5 * (ocv_v + np.sqrt(np.maximum(disc, 0.0))), np.nan)
    below = np.flatnonzero((disc < 0) | (v_loaded <= ekf.params.cutoff_voltage_v))
    return float(_END_GRID[below[-1]]) if below.size else math.nan


def _curve_soc_variance(ekf: BatteryEKF, fit: PackFit | None, s_end: float) -> float:
    """Variance of the SoC-equivalent of the uncertainty of ``fit``'s curve at the end."""
    if fit is None or not math.isfinite(s_end):
        return 0.0
    c = ekf.curve
    lo, hi = max(s_end - END_SLOPE_WINDOW_SOC, 0.0), min(s_end + END_SLOPE_WINDOW_SOC, 1.0)
    v = c.table_v_per_cell(fit.correction_v_per_cell)
    slope = (np.interp(hi, c.grid_soc, v) - np.interp(lo, c.grid_soc, v)) / max(hi - lo, 1e-9)
    row = c.basis(s_end) / max(slope, MIN_END_SLOPE_V_PER_CELL)
    return float(row @ fit.correction_cov @ row)


def reserve_soc_of(params: BatteryParams, capacity_ah: float) -> float:
    """The reserves (critical SoC, Ah, Wh) as a SoC of a pack of ``capacity_ah``: the highest of them."""
    q = max(capacity_ah, MIN_CAPACITY_AH)
    wh = float(soc_at_energy_left(params, params.reserve_wh, q)) if params.reserve_wh > 0 else 0.0
    return max(params.reserve_soc, params.reserve_ah / q, wh)


@dataclass(frozen=True)
class _Member:
    """One curve hypothesis's (SoC, capacity) mean and covariance, its SoC as the charge above the end."""

    mean: np.ndarray
    cov: np.ndarray


def _running(ekf: BatteryEKF, x: np.ndarray, P: np.ndarray, s_end: float, reserve_soc: float) -> _Member:
    """The hypothesis the filter runs on: its (SoC, Q) and covariance, the curve's uncertainty at the end added."""
    cov = P[np.ix_((SOC, Q), (SOC, Q))].copy()
    if math.isfinite(s_end) and s_end > reserve_soc:
        cov[0, 0] += _curve_soc_variance(ekf, ekf.fit, s_end)
    return _Member(np.array([x[SOC], x[Q]]), cov)


def _alternative(ekf: BatteryEKF, fit: PackFit, power_w: float, end_eff: float, reserve_soc: float) -> _Member:
    """The other hypothesis's (SoC, Q) at the present charge, its SoC moved to the same charge above the end on the
    running curve."""
    soc, cov = _at_present(ekf, fit)
    c = ekf.curve
    ocv = np.interp(_END_GRID, c.grid_soc, c.table_v_per_cell(fit.correction_v_per_cell)) * c.cells
    s_end = _end_on(ekf, np.maximum.accumulate(ocv), power_w)
    own_end = max(s_end if math.isfinite(s_end) else 0.0, reserve_soc)
    if math.isfinite(s_end) and s_end > reserve_soc:
        cov[0, 0] += _curve_soc_variance(ekf, fit, s_end)
    return _Member(np.array([end_eff + soc - own_end, fit.capacity_ah]), cov)


def _mix(x: np.ndarray, P: np.ndarray, members: list[tuple[float, _Member]]) -> None:
    """Mixture moments of (SoC, Q) into ``x``, ``P`` (in place); the first member is the filter's state. The
    cross-covariances of SoC and Q with the other states scale by the square root of the filter's weight (what its
    share of them keeps), so ``P`` stays positive semi-definite."""
    idx = (SOC, Q)
    total = sum(w for w, _m in members)  # 1 (the weights are probabilities), summed for rounding
    mean = sum(w * m.mean for w, m in members) / total
    cov = sum(w * (m.cov + np.outer(m.mean - mean, m.mean - mean)) for w, m in members) / total
    k = math.sqrt(members[0][0] / total)
    P[idx, :] *= k
    P[:, idx] *= k
    P[np.ix_(idx, idx)] = cov
    x[SOC], x[Q] = mean


def _at_present(ekf: BatteryEKF, fit: PackFit) -> tuple[float, np.ndarray]:
    """A fit's SoC carried to the present by the charge drawn since it, and its (SoC, Q) covariance."""
    return (fit.soc - (ekf.charge_ah - fit.charge_ah) / max(fit.capacity_ah, MIN_CAPACITY_AH),
            np.array(fit.cov_soc_q, dtype=float))


def _members(ekf: BatteryEKF, run: _Member, power_w: float, end_eff: float, reserve_soc: float) -> list:
    """(weight, member) of the band's mixture: the filter's state (the hypothesis it runs on) and the hypothesis not
    run on, by their probabilities."""
    fit = ekf.fit
    if fit is None or fit.alternative is None:
        return [(1.0, run)]
    p_other = 1.0 - fit.own_curve_probability if fit.own_curve else fit.own_curve_probability
    return [(1.0 - p_other, run), (p_other, _alternative(ekf, fit.alternative, power_w, end_eff, reserve_soc))]


def learned_pack(ekf: BatteryEKF, power_w: float) -> LearnedPack:
    """The learned pack of an initialised filter, at the present demand ``power_w`` (measured watts: it places
    the end on the curve for the band)."""
    x, P = ekf.x, ekf.P
    s_end = end_soc(ekf, power_w)
    # The reserves as a SoC: where one lies above the voltage cutoff's SoC it ends the flight, and the curve does
    # not decide the end.
    reserve_soc = reserve_soc_of(ekf.params, float(x[Q]))
    end_eff = max(s_end if math.isfinite(s_end) else 0.0, reserve_soc)
    _mix(x, P, _members(ekf, _running(ekf, x, P, s_end, reserve_soc), power_w, end_eff, reserve_soc))
    r0_soc = end_eff
    shape_end = float(ekf.r0_shape(r0_soc))
    x[R0] *= shape_end
    P[R0, :] *= shape_end
    P[:, R0] *= shape_end
    params = dataclasses.replace(ekf.params, capacity_ah=float(x[Q]), r0_ohm=float(x[R0]), r0_low_soc_gain=0.0,
                                 r0_arrhenius_k=0.0)
    return LearnedPack(params=params, x=x, P=P, end_soc=s_end, temperature_c=ekf.temperature_c,
                       thermal=pack_thermal(ekf, r0_soc))


def pack_thermal(ekf: BatteryEKF, r0_soc: float) -> PackThermal | None:
    """The pack's temperature for the forward model (:class:`PackThermal`): measured now, the air's the lowest
    measured (``BatteryEKF.temperature_min_c``), the profile's heat capacity and loss to the air and the
    filter's R0 shape (``r0_shape_params``), the members' R0 given at ``r0_soc`` and the temperature now (where
    the learned pack puts it). None (a constant R0, no thermal model) where the temperature is unknown or nothing varies."""
    t_now, t_air = ekf.temperature_c, ekf.temperature_min_c
    shape = r0_shape_params(ekf.params)
    if not (math.isfinite(t_now) and math.isfinite(t_air)):
        return None
    if shape.thermal_mass_j_k == math.inf and shape.r0_low_soc_gain == 0.0:
        return None
    return PackThermal(temperature_c=t_now, ambient_c=t_air, pack=shape, r0_soc=r0_soc, r0_temperature_c=t_now)
