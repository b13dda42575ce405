"""The power forecast: the mean electrical power over the next H seconds (``VehicleEngine.power_forecast_w``).

Pure numerics over what the engine measures (docs/estimation.md "The power forecast"):

* The present power (:class:`PresentPower`): the measured power of the vehicle carrying its weight (the power
  on the ground and in the takeoff transient says nothing of the power in flight), averaged over the longest
  of ``LEVEL_WINDOWS_S`` in which it has kept one level. The mean of the last ``LEVEL_WINDOW_S`` is compared
  with the mean of the samples before it in the window; the window is kept when the two agree within
  ``LEVEL_CHANGE_Z`` standard errors of the measured power's own sample noise (estimated from the window's
  successive differences), else a shorter one is tried. A steady hover is averaged over the whole ``current``
  window (a noisy sensor's samples smoothed), a maneuver that just changed the power counts from its start.
* It relaxes to the power of the flight's recent mix (the ``recent`` scenario's) with the mean remaining
  duration of a maneuver (``predictor.mean_reverting_power_w``); without a mix yet it persists.
* Before the vehicle carries its weight (the takeoff transient) the forecast is the hover power it is about
  to draw, k_p times the model's hover power, reached over ``TAKEOFF_TRANSIENT_S``.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from . import predictor as pred

__all__ = ["TAKEOFF_TRANSIENT_S", "LEVEL_WINDOWS_S", "LEVEL_CHANGE_Z", "PresentPower"]

#: The takeoff transient the hover power is reached over, s: PX4's takeoff thrust ramp (MPC_TKO_RAMP_T 3 s)
#: and the climb to MIS_TAKEOFF_ALT 2.5 m at MPC_TKO_SPEED 1.5 m/s, ~5 s: the engine's KP_AIRBORNE_SETTLE_S.
TAKEOFF_TRANSIENT_S = 5.0
#: Windows the present power is averaged over, longest first, s: from the ``current`` window (one maneuver
#: cycle) down to the onset of a maneuver (``LEVEL_WINDOW_S``) in steps of that onset: the longest window
#: over which the power kept one level, to within one onset.
LEVEL_WINDOWS_S = tuple(float(w) for w in np.arange(pred.CURRENT_WINDOW_S, pred.LEVEL_WINDOW_S - 1e-9,
                                                    -pred.LEVEL_WINDOW_S))
#: A level change: the last seconds' mean differs from the window's earlier mean by more than this many
#: standard errors: Shewhart's three-sigma control limit (a steady power is cut short by its noise at 0.3 %
#: of the tests; a 10 % test would shorten the window of a steady hover every tenth sample).
LEVEL_CHANGE_Z = 3.0
#: Fewest samples for a noise estimate (two successive differences).
_MIN_NOISE_SAMPLES = 3


class PresentPower:
    """The measured power of the vehicle carrying its weight over the last ``window_s``; cleared when it stops
    (landed), so a takeoff starts afresh."""

    def __init__(self, window_s: float = pred.CURRENT_WINDOW_S, recent_s: float = pred.LEVEL_WINDOW_S):
        self.window_s, self.recent_s = float(window_s), float(recent_s)
        self._t: deque[float] = deque()
        self._p: deque[float] = deque()
        self._level = math.nan
        self._stale = False

    def clear(self) -> None:
        self._t.clear()
        self._p.clear()
        self._level, self._stale = math.nan, False

    def add(self, t_s: float, measured_w: float, carrying: bool) -> None:
        if not carrying:
            if self._t:
                self.clear()
            return
        if math.isfinite(measured_w):
            self._t.append(t_s)
            self._p.append(measured_w)
            self._stale = True
        while self._t and self._t[0] < t_s - self.window_s:
            self._t.popleft()
            self._p.popleft()

    @property
    def known(self) -> bool:
        return bool(self._t)

    def level_w(self) -> float:
        """The present power (W; NaN while the vehicle has not carried its weight): the mean over the longest
        window of ``LEVEL_WINDOWS_S`` without a level change."""
        if self._stale:
            self._level, self._stale = self._steady_mean_w(), False
        return self._level

    def _steady_mean_w(self) -> float:
        if not self._t:
            return math.nan
        t, p = np.fromiter(self._t, float), np.fromiter(self._p, float)
        recent = t >= t[-1] - self.recent_s
        if len(p) < _MIN_NOISE_SAMPLES or recent.all():
            return float(np.mean(p))
        # The sample noise: successive differences hold twice its variance (a level that drifts slowly adds little).
        noise_var = 0.5 * float(np.mean(np.diff(p) ** 2))
        m_recent, n_recent = float(np.mean(p[recent])), int(recent.sum())
        for w in LEVEL_WINDOWS_S:   # 15, 13, ... 3 s; when each shows a level change, the onset window alone
            before = (t >= t[-1] - w) & ~recent
            n_before = int(before.sum())
            if n_before == 0:
                continue
            se = math.sqrt(noise_var * (1.0 / n_recent + 1.0 / n_before))
            if abs(m_recent - float(np.mean(p[before]))) <= LEVEL_CHANGE_Z * se:
                return float(np.mean(p[t >= t[-1] - w]))
        return m_recent
