"""The pack the forward model runs on: the battery filter's estimate as a ``BatteryParams`` (the learned OCV
curve as ``ocv_soc``/``ocv_v_per_cell``, the learned capacity, R0) and the state and covariance of its five
states for the band's sigma points.

The forward model's members vary the filter's states (SoC, V_rc, R0, Q, k_p) around the learned pack; the OCV
curve is one (the learned mean) for all of them. Its uncertainty enters the band through the SoC axis: a
correction ``dc`` of the curve near the end of the flight moves the SoC at which the loaded voltage reaches the
cutoff by ``-phi(s_end) . dc / slope(s_end)`` (per cell), which for the time to cutoff is the same as the
present SoC moved the other way; that variance is added to the SoC's (docs/estimation.md "Learned pack"). Where
the time runs to a charge limit (a reserve above the voltage cutoff's SoC) the curve does not decide the end.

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

__all__ = ["END_SLOPE_WINDOW_SOC", "MIN_END_SLOPE_V_PER_CELL", "LearnedPack", "learned_pack", "end_soc", "pack_thermal"]

#: The curve's slope at the end is averaged over this SoC window (the end is not known to better than that).
END_SLOPE_WINDOW_SOC = 0.05
#: Floor of that slope, V per cell per unit SoC: on a flat stretch a voltage correction would map to an
#: unbounded SoC shift; 0.2 V/unit SoC is about the flattest stretch of the published LiPo curves (AN4189:
#: 3.741 to 3.775 V over 0.2-0.3 SoC, 0.34 V/unit; the QRD 4.35 V cell over 0.06-0.11: 0.1 V/unit).
MIN_END_SLOPE_V_PER_CELL = 0.2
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
    if not (math.isfinite(power_w) and power_w > 0):
        return math.nan
    p = ekf.params
    ocv = np.interp(_END_GRID, *(np.asarray(a, dtype=float) for a in p.ocv_table)) if not p.ocv_soc else \
        np.interp(_END_GRID, np.asarray(p.ocv_soc), np.asarray(p.ocv_v_per_cell)) * p.cells_series
    r0 = float(ekf.kf.x[R0, 0]) * np.asarray(ekf.r0_shape(_END_GRID), dtype=float)
    disc = ocv * ocv - 4.0 * r0 * power_w
    v_loaded = np.where(disc >= 0, 0.5 * (ocv + np.sqrt(np.maximum(disc, 0.0))), 0.0)
    below = np.flatnonzero(v_loaded <= p.cutoff_voltage_v)
    return float(_END_GRID[below[-1]]) if below.size else math.nan


def _curve_soc_variance(ekf: BatteryEKF, s_end: float) -> float:
    """Variance of the SoC-equivalent of the learned curve's uncertainty at the end."""
    fit = ekf.taken_fit
    if fit is None or not math.isfinite(s_end):
        return 0.0
    c = ekf.curve
    lo, hi = max(s_end - END_SLOPE_WINDOW_SOC, 0.0), min(s_end + END_SLOPE_WINDOW_SOC, 1.0)
    v = c.table_v_per_cell(fit.correction_v_per_cell)
    slope = (np.interp(hi, c.grid_soc, v) - np.interp(lo, c.grid_soc, v)) / max(hi - lo, 1e-9)
    row = c.basis(s_end) / max(slope, MIN_END_SLOPE_V_PER_CELL)
    return float(row @ fit.correction_cov @ row)


def learned_pack(ekf: BatteryEKF, power_w: float) -> LearnedPack:
    """The learned pack of an initialised filter, at the present demand ``power_w`` (measured watts: it places
    the end on the curve for the band)."""
    x, P = ekf.x, ekf.P
    s_end = end_soc(ekf, power_w)
    # The reserves (critical SoC, Ah, Wh) as a SoC: where one lies above the voltage cutoff's SoC it ends the
    # flight, and the curve does not decide the end. (Q > 0: the filter clamps it to Q_MIN_REL of its prior.)
    reserve_soc = max(ekf.params.reserve_soc, ekf.params.reserve_ah / float(x[Q]),
                      float(soc_at_energy_left(ekf.params, ekf.params.reserve_wh, float(x[Q])))
                      if ekf.params.reserve_wh > 0 else 0.0)
    if math.isfinite(s_end) and s_end > reserve_soc:
        P[SOC, SOC] += _curve_soc_variance(ekf, s_end)
    r0_soc = max(s_end if math.isfinite(s_end) else 0.0, reserve_soc)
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
    the learned pack puts it). None, today's constant R0, where the temperature is unknown or nothing varies."""
    t_now, t_air = ekf.temperature_c, ekf.temperature_min_c
    shape = r0_shape_params(ekf.params)
    if not (math.isfinite(t_now) and math.isfinite(t_air)):
        return None
    if shape.thermal_mass_j_k == math.inf and shape.r0_low_soc_gain == 0.0:
        return None
    return PackThermal(temperature_c=t_now, ambient_c=t_air, pack=shape, r0_soc=r0_soc, r0_temperature_c=t_now)
