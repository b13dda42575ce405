"""What autopilots estimate today (docs/reference.md §7): the baselines our predictor must beat.

Every baseline has ``update(sample)`` and ``time_remaining_s()`` (NaN = no estimate, never 0),
and ``remaining()`` (0..1, NaN when unknown). They integrate the current themselves
(trapezoidal), so they see exactly the samples the engine sees.

* :class:`PX4Baseline`: ``src/lib/battery/battery.cpp``: SoC = coulomb counting fused with a
  voltage-based estimate (``v_cell = V / n + R I``, linear between empty and charged, ``R`` by
  recursive least squares on ``V = V_oc - R I``); ``time_remaining_s = SoC * C / I_avg`` with
  ``I_avg`` an alpha filter of ~50 s time constant; NaN without a configured capacity.
* :class:`ArduPilotBaseline`: remaining Ah from the consumed charge; time = remaining_Ah / I
  (instantaneous current), as ArduPilot reports for smart batteries.
* :class:`LinearSoCBaseline`: least-squares line through the recent SoC history, extrapolated to 0.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from ..core.profile import BatteryParams
from ..core.units import S_PER_H
from ..samples import TelemetrySample

__all__ = [
    "PX4_CURRENT_AVERAGE_TAU_S", "PX4_V_CHARGED_PER_CELL", "PX4_VOLTAGE_WEIGHT_PER_S", "PX4_RLS_LAMBDA",
    "PX4_R_INIT_OHM_PER_CELL", "PX4_RLS_P0", "MIN_CURRENT_A", "MAX_GAP_S", "LINEAR_WINDOW_S",
    "LINEAR_MIN_SPAN_S", "PX4Baseline", "ArduPilotBaseline", "LinearSoCBaseline", "BASELINES",
]

#: PX4 battery.cpp: _current_average_filter_a time constant, s.
PX4_CURRENT_AVERAGE_TAU_S = 50.0
#: PX4 BAT1_V_CHARGED default, V per cell (BAT1_V_EMPTY comes from the profile's cutoff).
PX4_V_CHARGED_PER_CELL = 4.05
#: Weight of the voltage-based SoC in PX4's complementary fusion, per second: PX4 mixes
#: ``weight_v = 3e-2 (1 - SoC_v)`` when the voltage-based SoC is low (trusting coulomb counting
#: when full); we apply it as a rate so the fusion is independent of the sample rate.
PX4_VOLTAGE_WEIGHT_PER_S = 3e-2
#: RLS forgetting factor for the internal-resistance estimate (PX4 uses 0.99-0.999 class values;
#: 0.995 at 10 Hz = 20 s memory).
PX4_RLS_LAMBDA = 0.995
#: Initial R guess per cell (PX4 BAT1_R_INTERNAL default 5 mOhm) and RLS covariance.
PX4_R_INIT_OHM_PER_CELL = 0.005
PX4_RLS_P0 = 10.0
#: Current below which no time is reported (PX4 checks I_avg > FLT_EPSILON; we use 0.1 A so a
#: noisy zero on the ground does not produce days).
MIN_CURRENT_A = 0.1
#: Gap after which integration restarts (samples lost, time jump), s.
MAX_GAP_S = 5.0
#: Linear extrapolation window, s, and minimum span.
LINEAR_WINDOW_S = 60.0
LINEAR_MIN_SPAN_S = 10.0


class _Coulomb:
    """Trapezoidal charge integration with time-jump protection."""

    def __init__(self):
        self.consumed_ah = 0.0
        self.t_last = math.nan
        self.i_last = math.nan

    def update(self, t_s: float, current_a: float) -> float:
        """Adds the charge since the last sample; returns dt used (0 when skipped)."""
        dt = t_s - self.t_last if math.isfinite(self.t_last) else math.nan
        used = 0.0
        if math.isfinite(dt) and 0 < dt <= MAX_GAP_S and math.isfinite(current_a) and math.isfinite(self.i_last):
            self.consumed_ah += 0.5 * (current_a + self.i_last) * dt / S_PER_H
            used = dt
        if math.isfinite(t_s) and (not math.isfinite(self.t_last) or t_s > self.t_last or not (dt > 0)):
            self.t_last = t_s
        if math.isfinite(current_a):
            self.i_last = current_a
        return used


class PX4Baseline:
    name = "px4"

    def __init__(self, battery: BatteryParams, *, capacity_configured: bool = True):
        self.battery = battery
        self.capacity_ah = battery.capacity_ah if capacity_configured else math.nan
        self.n_cells = battery.cells_series
        self.v_empty = battery.cutoff_v_per_cell
        self.v_charged = PX4_V_CHARGED_PER_CELL
        self._cc = _Coulomb()
        self.i_avg_a = math.nan
        self.soc = math.nan
        self.soc_voltage = math.nan
        # RLS on per-cell V = theta0 - theta1 I: theta = [V_oc, R].
        self._theta = np.array([np.nan, PX4_R_INIT_OHM_PER_CELL])
        self._P = np.eye(2) * PX4_RLS_P0

    @property
    def r_internal_ohm_per_cell(self) -> float:
        return float(self._theta[1])

    def _rls(self, v_cell: float, current_a: float) -> None:
        if not math.isfinite(self._theta[0]):
            self._theta[0] = v_cell + self._theta[1] * current_a
        phi = np.array([1.0, -current_a])
        P = self._P
        k = P @ phi / (PX4_RLS_LAMBDA + phi @ P @ phi)
        self._theta = self._theta + k * (v_cell - phi @ self._theta)
        self._P = (P - np.outer(k, phi @ P)) / PX4_RLS_LAMBDA
        self._theta[1] = max(self._theta[1], 0.0)

    def update(self, s: TelemetrySample) -> None:
        t, v, i = float(s.t_s), float(s.voltage_v), float(s.current_a)
        dt = self._cc.update(t, i)
        if math.isfinite(i):
            if not math.isfinite(self.i_avg_a):
                self.i_avg_a = i
            elif dt > 0:
                alpha = dt / (PX4_CURRENT_AVERAGE_TAU_S + dt)
                self.i_avg_a += alpha * (i - self.i_avg_a)
        if not (math.isfinite(v) and math.isfinite(i)):
            return
        v_cell = v / self.n_cells
        self._rls(v_cell, i)
        v_cell_ocv = v_cell + self._theta[1] * i
        self.soc_voltage = float(np.clip((v_cell_ocv - self.v_empty) / (self.v_charged - self.v_empty), 0.0, 1.0))
        if not math.isfinite(self.soc):
            self.soc = self.soc_voltage   # PX4 initialises from the voltage-based estimate
            self._soc_cc_ref = self._cc.consumed_ah
            return
        if math.isfinite(self.capacity_ah):
            soc_cc = self.soc - (self._cc.consumed_ah - self._soc_cc_ref) / self.capacity_ah
            self._soc_cc_ref = self._cc.consumed_ah
            w = min(1.0, PX4_VOLTAGE_WEIGHT_PER_S * (1.0 - self.soc_voltage) * dt)
            self.soc = float(max((1.0 - w) * soc_cc + w * self.soc_voltage, 0.0))
        else:
            self.soc = self.soc_voltage

    def remaining(self) -> float:
        return self.soc

    def time_remaining_s(self) -> float:
        if not (math.isfinite(self.capacity_ah) and math.isfinite(self.soc) and self.i_avg_a > MIN_CURRENT_A):
            return math.nan
        return self.soc * self.capacity_ah / self.i_avg_a * S_PER_H


class ArduPilotBaseline:
    name = "ardupilot"

    def __init__(self, battery: BatteryParams, *, capacity_configured: bool = True):
        self.capacity_ah = battery.capacity_ah if capacity_configured else math.nan
        self._cc = _Coulomb()
        self.current_a = math.nan

    def update(self, s: TelemetrySample) -> None:
        self._cc.update(float(s.t_s), float(s.current_a))
        self.current_a = float(s.current_a)

    @property
    def remaining_ah(self) -> float:
        return self.capacity_ah - self._cc.consumed_ah

    def remaining(self) -> float:
        return float(np.clip(self.remaining_ah / self.capacity_ah, 0.0, 1.0)) if math.isfinite(self.capacity_ah) else math.nan

    def time_remaining_s(self) -> float:
        if not (math.isfinite(self.capacity_ah) and self.current_a > MIN_CURRENT_A):
            return math.nan
        return max(self.remaining_ah, 0.0) / self.current_a * S_PER_H


class LinearSoCBaseline:
    """SoC from coulomb counting (with capacity) or else the voltage-based PX4 estimate; a line
    through the last ``LINEAR_WINDOW_S`` extrapolated to SoC 0."""

    name = "linear_soc"

    def __init__(self, battery: BatteryParams, *, capacity_configured: bool = True, window_s: float = LINEAR_WINDOW_S):
        self._px4 = PX4Baseline(battery, capacity_configured=capacity_configured)
        self.window_s = window_s
        self._hist: deque[tuple[float, float]] = deque()

    def update(self, s: TelemetrySample) -> None:
        self._px4.update(s)
        soc = self._px4.soc
        t = float(s.t_s)
        if self._hist and math.isfinite(t) and t < self._hist[-1][0]:
            self._hist.clear()   # time went backwards: the history is of another clock
        if math.isfinite(soc) and math.isfinite(t):
            self._hist.append((t, soc))
        while self._hist and self._hist[0][0] < t - self.window_s:
            self._hist.popleft()

    def remaining(self) -> float:
        return self._hist[-1][1] if self._hist else math.nan

    def time_remaining_s(self) -> float:
        if len(self._hist) < 3:
            return math.nan
        a = np.asarray(self._hist)
        if a[-1, 0] - a[0, 0] < LINEAR_MIN_SPAN_S:
            return math.nan
        slope, _ = np.polyfit(a[:, 0] - a[-1, 0], a[:, 1], 1)
        if not slope < 0:
            return math.nan
        return float(a[-1, 1] / -slope)


BASELINES = {c.name: c for c in (PX4Baseline, ArduPilotBaseline, LinearSoCBaseline)}
