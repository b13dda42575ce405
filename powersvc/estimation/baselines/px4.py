"""PX4's battery estimate (docs/reference.md §7.1), as ``src/lib/battery/battery.cpp`` of PX4-Autopilot main
computes it, with PX4's default parameters and the pack's true capacity and cell count.

Read (not copied) from PX4-Autopilot ``main`` in the public code index (docs/reference.md §7.1 names the
stored versions): ``battery.cpp`` (the version with ``updateDt()``, an unclamped ``_dt_discharge`` for the
coulomb count and ``-1 A`` as the only invalid current), ``battery.h`` (the RLS constants) and the
parameters of ``src/lib/battery/module.yaml`` (BAT1_*) and the shared BAT_* parameters.

One update (``Battery::updateBatteryStatus`` then ``getBatteryStatus``), per battery reading:

1. ``connected`` = voltage >= 2.1 V (``LITHIUM_BATTERY_RECOGNITION_VOLTAGE``); ``initialized`` 2 s after
   connecting. Until then the internal-resistance estimate is reset at every update and the SoC is the
   voltage-based one ("what happens at boot").
2. ``discharged_mah += I dt`` with the real, unclamped ``dt`` (negative current, charging, counts too).
3. Voltage-based SoC: cell voltage ``V / n`` plus ``R I`` (R = ``BAT1_R_INTERNAL`` when >= 0, else the
   RLS estimate; only for ``I > FLT_EPSILON``), low-passed with a 1 s time constant, linear between
   ``BAT1_V_EMPTY`` (0) and ``BAT1_V_CHARGED`` (1).
4. With a capacity: ``SoC = (1 - w) SoC + w SoC_v`` with ``w = 0.03 (1 - SoC_v)`` PER UPDATE, minus this
   update's discharge / capacity, at least 0, at most ``1 - discharged / capacity``. Without a capacity:
   ``SoC = SoC_v``.
5. Warnings: SoC < BAT_EMERGEN_THR emergency, < BAT_CRIT_THR critical, < BAT_LOW_THR low.
6. ``time_remaining_s = SoC C / I_avg`` (h -> s), ``I_avg`` a 50 s alpha filter of ``max(I, 0)`` updated
   only while armed and reset to ``BAT_AVRG_CURRENT`` (15 A) whenever it is below ``FLT_EPSILON`` (so it is
   15 A before arming); NaN without a capacity.

PX4 runs this at the power module's 100 Hz. The filters and the fusion weight are per PX4 update, so they
are applied here as many times as PX4 would between two samples (``common.held_alpha``, and the closed
form of the repeated fusion step in :meth:`PX4Baseline._fuse_soc`); the previous version applied the
weight as a rate per second, which made the voltage pull 100 times weaker than PX4's. The RLS runs once
per sample (its forgetting factor is per update too, so its memory in seconds is longer here than on the
vehicle; it converges on the same resistance when the current varies).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...core.battery_limit import BatteryLimit
from ...core.profile import OCV_TABLES_V_PER_CELL, BatteryParams
from ...core.units import S_PER_H, ah_to_mah, mah_to_ah
from ...samples import TelemetrySample
from .common import (
    FLT_EPSILON, BatteryReading, armed_of, battery_reading, clock_restarted, held_alpha,
    linear_soc_of_cell_voltage, linear_soc_of_energy, time_to_charge_s,
)

__all__ = [
    "PX4_V_EMPTY_V", "PX4_V_CHARGED_V", "PX4_R_INTERNAL_OHM", "PX4_LOW_THR", "PX4_CRIT_THR", "PX4_EMERGEN_THR",
    "PX4_AVRG_CURRENT_A", "PX4_CAPACITY_UNSET_MAH", "PX4_UPDATE_RATE_HZ", "PX4_CURRENT_AVERAGE_TAU_S",
    "PX4_CELL_VOLTAGE_TAU_S", "PX4_INIT_DELAY_S", "PX4_RECOGNITION_VOLTAGE_V", "PX4_VOLTAGE_WEIGHT",
    "PX4_RLS_LAMBDA", "PX4_R_DEFAULT_OHM", "PX4_OCV_DEFAULT_V", "PX4_R_COVARIANCE", "PX4_OCV_COVARIANCE",
    "PX4_WARNINGS", "PX4Params", "pack_empty_charged_v", "PX4InternalResistance", "PX4Baseline", "px4_configuration_note",
]

# ---- parameters (src/lib/battery/module.yaml and the shared BAT_* parameters, PX4 main) ----------------
#: BAT1_V_EMPTY default, V per cell ("empty cell voltage", above the steep drop-off at 3.5 V).
PX4_V_EMPTY_V = 3.6
#: BAT1_V_CHARGED default, V per cell ("full cell voltage", set below the nominal 4.2 V).
PX4_V_CHARGED_V = 4.05
#: BAT1_R_INTERNAL default, Ohm per cell: negative = use the online (RLS) estimate.
PX4_R_INTERNAL_OHM = -1.0
#: BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR defaults (fractions of charge).
PX4_LOW_THR = 0.15
PX4_CRIT_THR = 0.07
PX4_EMERGEN_THR = 0.05
#: BAT_AVRG_CURRENT default, A: the value the in-flight average current starts from.
PX4_AVRG_CURRENT_A = 15.0
#: BAT1_CAPACITY default, mAh: -1 = unknown (no remaining time, SoC from voltage only).
PX4_CAPACITY_UNSET_MAH = -1.0
# ---- constants of battery.cpp / battery.h and battery_status.cpp ---------------------------------------
#: Update rate of the analog power module (battery_status.cpp SAMPLE_FREQUENCY_HZ), Hz.
PX4_UPDATE_RATE_HZ = 100.0
#: _current_average_filter_a time constant, s (Battery constructor).
PX4_CURRENT_AVERAGE_TAU_S = 50.0
#: _cell_voltage_filter_v time constant, s (Battery constructor; _ocv_filter_v, a diagnostic, is also 1 s).
PX4_CELL_VOLTAGE_TAU_S = 1.0
#: Filters initialise this long after the battery connects ("avoid the rising edge"), s.
PX4_INIT_DELAY_S = 2.0
#: LITHIUM_BATTERY_RECOGNITION_VOLTAGE, V: below it the battery counts as disconnected.
PX4_RECOGNITION_VOLTAGE_V = 2.1
#: weight_v = 3e-2 (1 - SoC_v), per update (estimateStateOfCharge).
PX4_VOLTAGE_WEIGHT = 3e-2
#: RLS forgetting factor LAMBDA, initial R per cell R_DEFAULT (Ohm), initial OCV per cell OCV_DEFAULT (V),
#: initial covariances per cell R_COVARIANCE and OCV_COVARIANCE (battery.h).
PX4_RLS_LAMBDA = 0.95
PX4_R_DEFAULT_OHM = 0.005
PX4_OCV_DEFAULT_V = 4.2
PX4_R_COVARIANCE = 0.1
PX4_OCV_COVARIANCE = 1.5
#: battery_status warning levels by falling SoC.
PX4_WARNINGS = ("none", "low", "critical", "emergency")


@dataclass(frozen=True, slots=True)
class PX4Params:
    """The BAT* parameters PX4's estimate uses (defaults = PX4's defaults, except what :meth:`for_pack` sets)."""

    n_cells: int
    capacity_mah: float = PX4_CAPACITY_UNSET_MAH
    v_empty_v: float = PX4_V_EMPTY_V
    v_charged_v: float = PX4_V_CHARGED_V
    r_internal_ohm: float = PX4_R_INTERNAL_OHM
    low_thr: float = PX4_LOW_THR
    crit_thr: float = PX4_CRIT_THR
    emergen_thr: float = PX4_EMERGEN_THR
    avrg_current_a: float = PX4_AVRG_CURRENT_A
    update_rate_hz: float = PX4_UPDATE_RATE_HZ

    def __post_init__(self) -> None:
        if self.n_cells < 1:
            raise ValueError(f"PX4 BAT1_N_CELLS: expected at least 1 cell, got {self.n_cells}")
        if not self.v_charged_v > self.v_empty_v > 0.0:
            raise ValueError(f"PX4 BAT1_V_CHARGED {self.v_charged_v} must exceed BAT1_V_EMPTY {self.v_empty_v} > 0")
        if not self.update_rate_hz > 0.0:
            raise ValueError(f"PX4 update rate: expected > 0 Hz, got {self.update_rate_hz}")

    @classmethod
    def for_pack(cls, battery: BatteryParams, *, capacity_configured: bool = True,
                 pack_voltages: bool = False) -> PX4Params:
        """PX4's defaults with the pack's true cell count and (unless ``capacity_configured`` is False) its
        true capacity: how a careful PX4 user configures BAT1_N_CELLS and BAT1_CAPACITY. With
        ``pack_voltages``, BAT1_V_EMPTY / BAT1_V_CHARGED are also moved to the pack's curve
        (:func:`pack_empty_charged_v`), as a careful user of a Li-ion or LiHV pack would."""
        capacity = ah_to_mah(battery.capacity_ah) if capacity_configured else PX4_CAPACITY_UNSET_MAH
        if not pack_voltages:
            return cls(n_cells=battery.cells_series, capacity_mah=float(capacity))
        v_empty, v_charged = pack_empty_charged_v(battery)
        return cls(n_cells=battery.cells_series, capacity_mah=float(capacity), v_empty_v=v_empty, v_charged_v=v_charged)

    @property
    def has_capacity(self) -> bool:
        return self.capacity_mah > 0.0


def pack_empty_charged_v(battery: BatteryParams) -> tuple[float, float]:
    """PX4's LiPo defaults carried to another pack's rest curve at the same charge: the SoC at which the
    LiPo table (powersvc/core/profile.py ``OCV_TABLES_V_PER_CELL``) reads 3.6 V and 4.05 V, then the pack's
    own OCV (``BatteryParams.ocv_curve_v_per_cell``) at those SoCs. A LiPo pack gets 3.6 / 4.05 V back."""
    lipo_soc, lipo_v = OCV_TABLES_V_PER_CELL["lipo"]
    soc_empty, soc_charged = np.interp([PX4_V_EMPTY_V, PX4_V_CHARGED_V], lipo_v, lipo_soc)
    soc, v_cell = battery.ocv_curve_v_per_cell
    v_empty, v_charged = np.interp([soc_empty, soc_charged], soc, v_cell)
    return float(v_empty), float(v_charged)


def px4_configuration_note(battery: BatteryParams, params: PX4Params) -> str:
    """What of ``params`` is off for ``battery`` (empty when nothing is): the label of a weakened row."""
    notes = []
    if not params.has_capacity:
        notes.append("BAT1_CAPACITY unset: no remaining time, SoC from voltage only")
    elif abs(mah_to_ah(params.capacity_mah) - battery.capacity_ah) > 0.005 * battery.capacity_ah:
        notes.append(f"BAT1_CAPACITY {params.capacity_mah:.0f} mAh for a {ah_to_mah(battery.capacity_ah):.0f} mAh pack")
    if params.n_cells != battery.cells_series:
        notes.append(f"BAT1_N_CELLS {params.n_cells} for a {battery.cells_series}S pack")
    if battery.chemistry != "lipo" and (params.v_empty_v, params.v_charged_v) == (PX4_V_EMPTY_V, PX4_V_CHARGED_V):
        notes.append(f"PX4's LiPo defaults BAT1_V_EMPTY {PX4_V_EMPTY_V} / BAT1_V_CHARGED {PX4_V_CHARGED_V} V "
                     f"on a {battery.chemistry} pack (PX4Params.for_pack(pack_voltages=True) sets the pack's)")
    return "; ".join(notes)


@dataclass
class PX4InternalResistance:
    """PX4's recursive least squares on the pack voltage ``V = OCV - R I`` (x = [1, -I]), state [OCV, R]
    for the whole pack (``updateInternalResistanceEstimation``). An update is kept only when the norm
    ``sqrt(P00^2 + 2 P10^2 + P11^2)`` of the new covariance is below the last kept one; otherwise only the
    OCV moves to ``V + R I``. The published estimate is ``max(R / n, 0)`` per cell."""

    n_cells: int
    ocv_v: float = math.nan
    r_ohm: float = math.nan
    p00: float = math.nan
    p01: float = math.nan
    p11: float = math.nan
    norm: float = math.nan
    r_per_cell_ohm: float = PX4_R_DEFAULT_OHM

    def __post_init__(self) -> None:
        self.reset(PX4_OCV_DEFAULT_V * self.n_cells, 0.0)   # updateParams() initialisation

    def reset(self, voltage_v: float, current_a: float) -> None:
        """``resetInternalResistanceEstimation``: OCV = V, R = R_DEFAULT n, P = diag(1.5 n, 0.1 n)."""
        del current_a   # PX4 uses it only for its diagnostic OCV filter
        self.ocv_v = voltage_v
        self.r_ohm = PX4_R_DEFAULT_OHM * self.n_cells
        self.p00, self.p01, self.p11 = PX4_OCV_COVARIANCE * self.n_cells, 0.0, PX4_R_COVARIANCE * self.n_cells
        self.norm = math.sqrt(self.p00 ** 2 + 2.0 * self.p01 ** 2 + self.p11 ** 2)
        self.r_per_cell_ohm = PX4_R_DEFAULT_OHM

    def update(self, voltage_v: float, current_a: float) -> None:
        lam = PX4_RLS_LAMBDA
        px0 = self.p00 - current_a * self.p01          # P x, x = [1, -I]
        px1 = self.p01 - current_a * self.p11
        denom = lam + px0 - current_a * px1            # lambda + x' P x
        g0, g1 = px0 / denom, px1 / denom
        error_v = voltage_v - (self.ocv_v - current_a * self.r_ohm)
        p00 = (self.p00 - g0 * px0) / lam
        p01 = (self.p01 - g1 * px0) / lam
        p11 = (self.p11 - g1 * px1) / lam
        norm = math.sqrt(p00 ** 2 + 2.0 * p01 ** 2 + p11 ** 2)
        if norm < self.norm:
            self.ocv_v += g0 * error_v
            self.r_ohm += g1 * error_v
            self.p00, self.p01, self.p11, self.norm = p00, p01, p11, norm
            self.r_per_cell_ohm = max(self.r_ohm / self.n_cells, 0.0)
        else:
            self.ocv_v = voltage_v + self.r_ohm * current_a


class PX4Baseline:
    """PX4's SoC, warnings and remaining time from the same telemetry the engine sees (module docstring)."""

    name = "px4"

    def __init__(self, battery: BatteryParams, *, capacity_configured: bool = True, params: PX4Params | None = None,
                 configuration_note: str = ""):
        self.battery = battery
        self.params = params if params is not None else PX4Params.for_pack(battery, capacity_configured=capacity_configured)
        self.configuration_note = configuration_note or px4_configuration_note(battery, self.params)
        self._reboot()

    def _reboot(self) -> None:
        p = self.params
        self.rls = PX4InternalResistance(p.n_cells)
        self.t_last_s = math.nan
        self.connected = False
        self.t_unconnected_s = math.nan
        self.initialized = False
        self.discharged_mah = 0.0
        self.soc_voltage = math.nan     # PX4: -1 = unknown
        self.soc = math.nan             # PX4: -1 = unknown
        self.v_cell_filtered_v = math.nan
        self.i_avg_a = 0.0              # AlphaFilter state starts at 0, so the first use resets it
        self.warning = PX4_WARNINGS[0]
        self._time_remaining_s = math.nan

    # ---- properties the benchmarks and tests read -----------------------------------------------------
    @property
    def capacity_ah(self) -> float:
        return mah_to_ah(self.params.capacity_mah) if self.params.has_capacity else math.nan

    @property
    def n_cells(self) -> int:
        return self.params.n_cells

    @property
    def r_internal_ohm_per_cell(self) -> float:
        """The per-cell resistance the load compensation uses (BAT1_R_INTERNAL, or the RLS estimate)."""
        return self.params.r_internal_ohm if self.params.r_internal_ohm >= 0.0 else self.rls.r_per_cell_ohm

    # ---- one update -------------------------------------------------------------------------------
    def update(self, s: TelemetrySample) -> None:
        r = battery_reading(s)
        if r is None:
            return
        if clock_restarted(self.t_last_s, r.t_s):
            self._reboot()
        elif math.isfinite(self.t_last_s) and r.t_s <= self.t_last_s:
            return                      # PX4 ignores a timestamp that does not advance
        dt_s = r.t_s - self.t_last_s if math.isfinite(self.t_last_s) else 0.0
        self.t_last_s = r.t_s
        self._update_connection(r)
        discharged_loop_mah = self._sum_discharged(r.current_a, dt_s) if self.connected else 0.0
        self.soc_voltage = self._voltage_based_soc(r, dt_s)
        self._estimate_soc(discharged_loop_mah, dt_s)
        if self.connected and self.initialized:
            self.warning = self._warning_of(self.soc)
        self._time_remaining_s = self._remaining_time(r.current_a, dt_s, armed_of(s)) if self.soc >= 0.0 else math.nan

    def _update_connection(self, r: BatteryReading) -> None:
        if math.isfinite(r.voltage_v):
            connected = r.voltage_v >= PX4_RECOGNITION_VOLTAGE_V
            if connected != self.connected:      # a (re)connect invalidates the charge history
                self.discharged_mah = 0.0
                self.soc = math.nan
                self.warning = PX4_WARNINGS[0]
            self.connected = connected
        if not self.connected or not math.isfinite(self.t_unconnected_s):
            self.t_unconnected_s = r.t_s
        self.initialized = self.connected and r.t_s > self.t_unconnected_s + PX4_INIT_DELAY_S
        if self.connected and not self.initialized and math.isfinite(r.voltage_v) and math.isfinite(r.current_a):
            # resetInternalResistanceEstimation(_voltage_v, _current_a): the raw current, a negative (charging)
            # one too. PX4 would pass a NaN on and poison its filters; an unknown current skips the reset here.
            self.rls.reset(r.voltage_v, r.current_a)
            self.v_cell_filtered_v = r.voltage_v / self.n_cells + self.r_internal_ohm_per_cell * r.current_a

    def _sum_discharged(self, current_a: float, dt_s: float) -> float:
        """``sumDischarged``: the current of this update over the real time since the last one (-1 A is
        PX4's "invalid"; negative currents, charging, are counted)."""
        if dt_s > FLT_EPSILON and math.isfinite(current_a) and abs(current_a + 1.0) > FLT_EPSILON:
            loop_mah = ah_to_mah(current_a * dt_s / S_PER_H)
            self.discharged_mah += loop_mah
            return loop_mah
        return 0.0

    def _voltage_based_soc(self, r: BatteryReading, dt_s: float) -> float:
        """``calculateStateOfChargeVoltageBased``: load-compensated, 1 s-filtered cell voltage, linear SoC."""
        if not (math.isfinite(r.voltage_v) and r.voltage_v > 0.0):
            return math.nan
        v_cell = r.voltage_v / self.n_cells
        if math.isfinite(r.current_a) and r.current_a > FLT_EPSILON:
            self.rls.update(r.voltage_v, r.current_a)
            v_cell += self.r_internal_ohm_per_cell * r.current_a
        if not math.isfinite(self.v_cell_filtered_v):
            self.v_cell_filtered_v = v_cell
        else:
            a = held_alpha(dt_s, PX4_CELL_VOLTAGE_TAU_S, self.params.update_rate_hz)
            self.v_cell_filtered_v += a * (v_cell - self.v_cell_filtered_v)
        return linear_soc_of_cell_voltage(self.v_cell_filtered_v, self.params.v_empty_v, self.params.v_charged_v)

    def _estimate_soc(self, discharged_loop_mah: float, dt_s: float) -> None:
        """``estimateStateOfCharge``: fused with a capacity once initialised, else the voltage-based SoC."""
        if not math.isfinite(self.soc_voltage):
            return
        if self.params.has_capacity and self.initialized and math.isfinite(self.soc):
            self.soc = self._fuse_soc(discharged_loop_mah, dt_s)
        else:
            self.soc = self.soc_voltage

    def _fuse_soc(self, discharged_loop_mah: float, dt_s: float) -> float:
        """PX4's per-update step ``s <- (1 - w) s + w SoC_v - d / C`` repeated n = dt x rate times with the
        sample held (d = this interval's discharge / n): ``s_n = a^n s_0 + b (1 - a^n) / w``, a = 1 - w,
        b = w SoC_v - d / C. PX4 clamps at 0 after each step; here after the n steps (the same unless the
        SoC reaches 0 within the interval). Then at most the coulomb-counted ``1 - discharged / C``."""
        c_mah = self.params.capacity_mah
        n = dt_s * self.params.update_rate_hz
        w = PX4_VOLTAGE_WEIGHT * (1.0 - self.soc_voltage)
        if n > 0.0 and w > 0.0:
            a_n = (1.0 - w) ** n
            b = w * self.soc_voltage - discharged_loop_mah / (n * c_mah)
            soc = a_n * self.soc + b * (1.0 - a_n) / w
        else:
            soc = self.soc - discharged_loop_mah / c_mah
        soc = max(soc, 0.0)
        return min(max(1.0 - self.discharged_mah / c_mah, 0.0), soc)

    def _warning_of(self, soc: float) -> str:
        """``determineWarning``: emergency / critical / low below BAT_EMERGEN_THR / BAT_CRIT_THR / BAT_LOW_THR."""
        p = self.params
        if not (math.isfinite(soc) and 0.0 <= soc <= 1.0):
            return PX4_WARNINGS[0]
        if soc < p.emergen_thr:
            return "emergency"
        if soc < p.crit_thr:
            return "critical"
        return "low" if soc < p.low_thr else "none"

    def _remaining_time(self, current_a: float, dt_s: float, armed: bool) -> float:
        """``computeRemainingTime`` (multicopter): the average-current filter, then SoC C / I_avg."""
        p = self.params
        if not (math.isfinite(self.i_avg_a) and self.i_avg_a >= FLT_EPSILON):
            self.i_avg_a = p.avrg_current_a
        if armed and math.isfinite(current_a):
            a = held_alpha(dt_s, PX4_CURRENT_AVERAGE_TAU_S, p.update_rate_hz)
            self.i_avg_a += a * (max(current_a, 0.0) - self.i_avg_a)
        if not p.has_capacity:
            return math.nan
        return self.soc * p.capacity_mah / max(ah_to_mah(self.i_avg_a), FLT_EPSILON) * S_PER_H

    # ---- answers ----------------------------------------------------------------------------------
    def remaining(self) -> float:
        return self.soc

    def time_remaining_s(self) -> float:
        return self._time_remaining_s

    def soc_at_limit(self, limit: BatteryLimit) -> float:
        """The SoC at which PX4's own model says the pack reaches ``limit``: a SoC as is, a charge reserve
        over the capacity, an energy reserve through the linear OCV (v_empty..v_charged), a loaded cell
        voltage plus ``R I_avg`` through the same line."""
        p = self.params
        if limit.kind == "soc":
            return limit.value
        if not p.has_capacity:
            return math.nan
        if limit.kind == "charge_ah":
            return limit.value / self.capacity_ah
        if limit.kind == "energy_wh":
            return linear_soc_of_energy(limit.value, p.n_cells, self.capacity_ah, p.v_empty_v, p.v_charged_v)
        v_ocv = limit.value + self.r_internal_ohm_per_cell * self.i_avg_a
        return linear_soc_of_cell_voltage(v_ocv, p.v_empty_v, p.v_charged_v)

    def time_to_limit_s(self, limit: BatteryLimit) -> float:
        """``(SoC - SoC_limit) C / I_avg``, PX4's remaining-time formula run to the limit (0 once past it)."""
        if not (self.params.has_capacity and self.soc >= 0.0):
            return math.nan
        charge_ah = (self.soc - self.soc_at_limit(limit)) * self.capacity_ah
        return time_to_charge_s(charge_ah, max(self.i_avg_a, FLT_EPSILON))
