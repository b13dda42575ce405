"""Remaining flight time for four scenarios, with an uncertainty band from the battery filter.

Scenarios (the power demand each one assumes, all through the same maneuver-aware rotor model of
the estimator's profile, times the learned correction ``k_p``):

* ``hover``: ``rotor_model.steady_state(profile)`` at the current altitude.
* ``current``: the present maneuver continued: the mean maneuver-aware model power of the last
  ``CURRENT_WINDOW_S`` (the caller keeps that window, see :class:`PowerWindow`).
* ``recent``: the flight's recent mix of maneuvers continued: the time-weighted mean model power of
  the last ``RECENT_WINDOW_S`` in the air (ground time and the takeoff transient left out; the
  caller keeps that window, see :class:`MixWindow`), with the spread of the mix in its band
  (:class:`PowerSpread`).
* ``mission``: the remaining mission items (legs from the current position through the remaining
  waypoints at their speed with climbs, holds and the landing), then ``current`` after it ends.
* ``return``: fly home at cruise speed (climbing to the return altitude first if configured),
  descend and land, then hover. Reported as a margin: the flight time left at landing if the
  return started now (negative: the pack reaches the cutoff before).

Every scenario is a piecewise-constant power profile; all of them, for every sigma point, run as
ONE batch through :func:`powersvc.core.endurance.simulate_piecewise_to_cutoff`, to the first of the
pack's limits (``BatteryParams``: the loaded cell voltage ``cutoff_v_per_cell``, the reserves
``reserve_ah``, ``reserve_soc``, ``reserve_wh``; :mod:`powersvc.core.endurance.stop`); each result
says which limit its p50 run ended at.

Band: "percentile sigma points". With P = L L^T (Cholesky of the EKF covariance of
(SoC, V_rc, R0, Q, k_p)), the state is x = m + L u, u ~ N(0, I). Each axis i is evaluated at
u_i = +-z (z = 1.645, the 5/95 % normal quantile): d_i+- = f(m +- z L_i) - f(m). Then
p50 = f(m), p95 = f(m) + sqrt(sum_i max(d_i+, d_i-, 0)^2), p05 = f(m) - sqrt(sum_i min(d_i+, d_i-, 0)^2).
Exact for f linear in x (then it is the normal 5/95 % quantile); for a monotone f it also keeps
the skew per axis. 2n + 1 = 11 runs per scenario, deterministic (no random draws).
p50 = f(mean) is the median of f(x) when f is monotone along the state, which the time to cutoff is.
"""
from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections import deque
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core import battery as bat
from ..core import endurance
from ..core import rotor_model as rm
from ..core.battery_limit import BatteryLimit
from ..core.profile import BatteryParams, Profile
from ..core.units import S_PER_H
from .record import Band

__all__ = [
    "Z_05_95", "CURRENT_WINDOW_S", "DEFAULT_CRUISE_M_S", "DEFAULT_CLIMB_M_S", "DEFAULT_LAND_M_S", "TARGET_STEPS",
    "MIN_DT_S", "MAX_DT_S", "BLOCK_STEPS", "BLOCK_GROWTH", "PREDICTION_CURRENT_RTOL", "PEAK_SMOOTH_S",
    "PEAK_PERCENTILE", "PEAK_WINDOW_S", "MAX_HORIZON_S", "MIN_LEG_M", "LEG_SPEED_QUANTUM_M_S", "LEG_YAW_QUANTUM_RAD",
    "LEG_ALT_QUANTUM_M", "LEG_CACHE_SIZE", "Waypoint", "MissionPlan", "Legs", "mission_legs", "return_legs",
    "legs_model_power_w", "LegPowerCache", "hover_model_power_w", "quantile_linear", "PowerWindow", "RECENT_WINDOW_S",
    "RECENT_BLOCK_S", "RECENT_MIN_S", "RECENT_CLIMB_SKIP_S", "RECENT_MAX_HOLD_S", "RECENT_LANDED_S",
    "RECENT_MAX_BLOCK_CORR", "RECENT_PEAK_HOLD_S", "RECENT_PEAK_PERCENTILE", "weighted_percentile", "SustainedLevels",
    "MixStats", "MixWindow", "PowerSpread", "FORECAST_REVERSION_S", "LEVEL_WINDOW_S", "mean_reverting_power_w",
    "Scenario",
    "ScenarioResult", "sigma_offsets", "bands_from_runs", "band_from_runs", "WarmStart", "RunOptions",
    "predict_scenarios",
]

log = logging.getLogger(__name__)

#: 5 % / 95 % quantile of the standard normal distribution.
Z_05_95 = 1.6448536269514722
#: Window of the ``current`` scenario, s. Long enough to average one maneuver cycle (an
#: acceleration + deceleration between waypoints, a turn: 5-10 s at PX4's default jerk/acceleration
#: limits), short enough to follow a change of flight phase within seconds, unlike PX4's ~50 s
#: current filter that users complain adapts in minutes (docs/reference.md §7).
CURRENT_WINDOW_S = 15.0
#: Window of the ``recent`` scenario: the last 4 minutes in the air. Long enough to hold several
#: cycles of a repeating mix (survey legs of 30-60 s with their turns, a climb, a hover, a dash), so
#: that a 20 s dash moves its mean by at most 20/240 of the dash's excess power (a dash at twice the
#: mix's power: 8 %, where the 15 s ``current`` window doubles); short enough to follow a change of
#: the flight's phase within a quarter of a 15-25 min flight.
RECENT_WINDOW_S = 240.0
#: Block length of the mix's spread (batch means, see :class:`MixWindow`): the ``current`` window,
#: one maneuver cycle; 16 blocks in a full window.
RECENT_BLOCK_S = CURRENT_WINDOW_S
#: Air time the mix window must hold before ``recent`` is known: three blocks, the fewest whose
#: spread has two degrees of freedom, and three maneuver cycles (a mix, not one maneuver).
RECENT_MIN_S = 3.0 * RECENT_BLOCK_S
#: Left out of the mix after the vehicle starts carrying its weight (which the engine counts from
#: 5 s after takeoff, engine.KP_AIRBORNE_SETTLE_S): the takeoff climb, PX4's MIS_TAKEOFF_ALT 2.5 m at
#: MPC_TKO_SPEED 1.5 m/s (docs/sim.md) and the settling after it, a transient the flight does not repeat.
RECENT_CLIMB_SKIP_S = 10.0
#: A sample stands for at most this long before it (zero-order hold backwards): longer than the
#: ~12 s between BATTERY_STATUS messages of a battery-telemetry-only link; a longer gap is a loss
#: of telemetry, whose power is unknown.
RECENT_MAX_HOLD_S = 20.0
#: Not carrying its weight this long is a landing: the next takeoff transient is left out again.
#: Shorter stretches (a fast descent below the hover-power test of a log without a landed state)
#: continue the mix.
RECENT_LANDED_S = 10.0
#: Sustained peak of the recent mix, for the cutoff check of ``recent``: the level of the power averaged over
#: ``PEAK_SMOOTH_S`` (the autopilot's voltage filter, as for ``current``) that the mix's window exceeds for two of its
#: blocks (2 x 15 s of 240 s: the 87.5th percentile of its air time). A maneuver flown once for less than two
#: maneuver cycles (a 20 s dash) interrupts the mix and is not its peak; one the mix repeats, or holds longer, is.
#: (``current``'s 95th percentile of the last 120 s is its peak for the present maneuver: it would hold a single
#: dash for two minutes, docs/estimation.md "The recent scenario".)
RECENT_PEAK_HOLD_S = 2.0 * RECENT_BLOCK_S
RECENT_PEAK_PERCENTILE = 100.0 * (1.0 - RECENT_PEAK_HOLD_S / RECENT_WINDOW_S)
#: Largest lag-1 correlation of the block means taken from the data: at 0.8 the 16 blocks of a full
#: window hold under two independent ones ((1 - 0.8) / (1 + 0.8) x 16), the most the window can say.
RECENT_MAX_BLOCK_CORR = 0.8
#: Default speeds when no mission plan gives them (PX4 defaults): MPC_XY_CRUISE 5 m/s,
#: MPC_Z_VEL_MAX_UP 3 m/s, MPC_LAND_SPEED 0.7 m/s.
DEFAULT_CRUISE_M_S = 5.0
DEFAULT_CLIMB_M_S = 3.0
DEFAULT_LAND_M_S = 0.7
#: Time-step target: about this many battery steps per run, solved by the second-order block
#: solver (``scheme="trapezoid"``, the cutoff placed inside its step from the model's voltage). On
#: generic-1500 flights of 12-18 min (hover at 200 W, 240 W with 320 W peaks, a four-leg mission;
#: the sigma spread of a converged filter), 24 steps (56 s) put p05/p50/p95 within 1.1 s of a 0.25 s
#: reference of the same solver, 32 steps within 1.4 s (the rest is the crossing search at the far
#: members, not the step); the former 100 first-order steps were 6 s off. Each step costs time
#: (the arrays are members x steps): 24 instead of 32 makes a prediction ~13 % cheaper.
TARGET_STEPS = 24
MIN_DT_S = 0.5
MAX_DT_S = 60.0
#: Steps per solver block: the cutoff of the longest member lands near TARGET_STEPS, with room for
#: members that fly longer (the band's optimistic side); the few beyond continue in later blocks of
#: steps BLOCK_GROWTH times longer each (a member with k_p at its clamp may fly hours: without
#: growth it would take a dozen blocks to reach the horizon). 30 leaves 25 % of room (the ideal-energy
#: estimate that sets the step already overstates the flight by the sag); the live benchmark's widely
#: spread members (k_p inflated) end inside the first block.
BLOCK_STEPS = 30
BLOCK_GROWTH = 4.0
#: Fixed-point tolerance of the predictor's block solver (relative move of a current). Measured against
#: 1e-5: the live benchmark's predictions within 0.0025 s, the solver tests' random packs within
#: 9e-6 of their flight time; warm runs take 2.5 iterations instead of 4.3.
PREDICTION_CURRENT_RTOL = 1e-3
#: Sustained peak power of the flight, for the cutoff check of ``current``: the 95th
#: percentile of the measured power averaged over 1 s, over the last 120 s in the air. PX4 and the simulator judge
#: the cutoff on a voltage low-passed over about a second (PX4 battery.cpp voltage filter), so shorter
#: spikes do not count; 120 s holds a typical mission cycle, so the next climb's demand is in it.
PEAK_SMOOTH_S = 1.0
PEAK_PERCENTILE = 95.0
PEAK_WINDOW_S = 120.0
#: Simulation horizon: a bound, not a prediction (members still flying end as "max_time").
MAX_HORIZON_S = 6.0 * 3600.0
#: Legs shorter than this are dropped (already at the waypoint).
MIN_LEG_M = 0.1
#: Index of k_p in the battery filter's state (battery_ekf.STATE_NAMES: soc, v_rc_v, r0_ohm, capacity_ah, k_p).
_KP_INDEX = 4


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Waypoint:
    """A mission item in the local NED frame (origin at home)."""

    pos_ned_m: tuple[float, float, float]
    #: Speed towards this waypoint, m/s; NaN = the plan's cruise speed.
    speed_m_s: float = math.nan
    #: Hover time at the waypoint, s.
    hold_s: float = 0.0


@dataclass(frozen=True)
class MissionPlan:
    waypoints: tuple[Waypoint, ...]
    cruise_speed_m_s: float = DEFAULT_CRUISE_M_S
    climb_speed_m_s: float = DEFAULT_CLIMB_M_S
    land_speed_m_s: float = DEFAULT_LAND_M_S
    #: Land after the last waypoint (descend to ``ground_down_m``).
    land_at_end: bool = True
    home_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Down coordinate of the ground at home/landing (0 = home altitude).
    ground_down_m: float = 0.0
    #: Return altitude above home, m (PX4 RTL_RETURN_ALT); NaN = return at the current altitude.
    return_alt_m: float = math.nan

    def __post_init__(self):
        for name in ("cruise_speed_m_s", "climb_speed_m_s", "land_speed_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"MissionPlan.{name} must be > 0, got {v}")

    def remaining(self, seq: int) -> tuple[Waypoint, ...]:
        """Items not yet reached; ``seq`` is the index being flown to (-1/unknown = all)."""
        if seq is None or seq < 0:
            return self.waypoints
        return self.waypoints[seq:]


@dataclass(frozen=True)
class Legs:
    """A piecewise-constant flight: per leg duration and steady-state (velocity, climb)."""

    duration_s: np.ndarray
    speed_h_m_s: np.ndarray
    climb_m_s: np.ndarray
    yaw_rad: np.ndarray

    @property
    def total_s(self) -> float:
        return float(np.sum(self.duration_s))

    @staticmethod
    def empty() -> "Legs":
        z = np.zeros(0)
        return Legs(z, z, z, z)


def _segment_legs(points: np.ndarray, speeds: np.ndarray, holds: np.ndarray, climb_max: float, descent_max: float) -> list:
    """Straight segments between consecutive points (NED), at ``speeds[i]`` along the segment,
    with the vertical speed limited; then a hover of ``holds[i]`` at the end point."""
    out = []
    for i in range(1, len(points)):
        d = points[i] - points[i - 1]
        dh = float(np.hypot(d[0], d[1]))
        up = float(-d[2])
        length = math.hypot(dh, up)
        if length >= MIN_LEG_M:
            v = float(speeds[i])
            vz = v * up / length
            lim = climb_max if up > 0 else descent_max
            if abs(vz) > lim:
                v *= lim / abs(vz)
            dur = length / v
            out.append((dur, dh / dur, up / dur, math.atan2(d[1], d[0]) if dh > 0 else 0.0))
        if holds[i] > 0:
            out.append((float(holds[i]), 0.0, 0.0, 0.0))
    return out


def _legs(rows: list) -> Legs:
    if not rows:
        return Legs.empty()
    a = np.asarray(rows, dtype=float)
    return Legs(a[:, 0], a[:, 1], a[:, 2], a[:, 3])


def mission_legs(plan: MissionPlan, pos_ned_m, seq: int = -1) -> Legs:
    """Legs from ``pos_ned_m`` through the remaining waypoints (and the landing)."""
    wps = plan.remaining(seq)
    pos = np.asarray(pos_ned_m, dtype=float)
    pts = [pos] + [np.asarray(w.pos_ned_m, dtype=float) for w in wps]
    speeds = [plan.cruise_speed_m_s] + [plan.cruise_speed_m_s if not math.isfinite(w.speed_m_s) else w.speed_m_s for w in wps]
    holds = [0.0] + [max(w.hold_s, 0.0) for w in wps]
    if plan.land_at_end:
        last = pts[-1]
        pts.append(np.array([last[0], last[1], plan.ground_down_m]))
        speeds.append(plan.land_speed_m_s)
        holds.append(0.0)
    return _legs(_segment_legs(np.array(pts), np.array(speeds), np.array(holds), plan.climb_speed_m_s, plan.land_speed_m_s))


def return_legs(pos_ned_m, *, home_ned_m=(0.0, 0.0, 0.0), ground_down_m: float = 0.0, cruise_m_s: float = DEFAULT_CRUISE_M_S,
                climb_m_s: float = DEFAULT_CLIMB_M_S, land_m_s: float = DEFAULT_LAND_M_S, return_alt_m: float = math.nan) -> Legs:
    """Climb to the return altitude (if set and above), fly home level, descend and land."""
    pos = np.asarray(pos_ned_m, dtype=float)
    home = np.asarray(home_ned_m, dtype=float)
    pts = [pos]
    down = pos[2]
    if math.isfinite(return_alt_m) and -(down - home[2]) < return_alt_m:
        down = home[2] - return_alt_m
        pts.append(np.array([pos[0], pos[1], down]))
    pts.append(np.array([home[0], home[1], down]))
    pts.append(np.array([home[0], home[1], ground_down_m]))
    speeds = [cruise_m_s] + [climb_m_s] * (len(pts) - 3) + [cruise_m_s, land_m_s]
    # Vertical-only legs use their own limit; the horizontal leg flies level at cruise.
    holds = [0.0] * len(pts)
    return _legs(_segment_legs(np.array(pts), np.array(speeds, dtype=float), np.array(holds), climb_m_s, land_m_s))


def legs_model_power_w(profile: Profile, legs: Legs, alt_amsl_m: float = math.nan) -> np.ndarray:
    """Steady-state model power of every leg (one vectorised rotor-model call)."""
    if len(legs.duration_s) == 0:
        return np.zeros(0)
    kin = rm.steady_state(profile, legs.speed_h_m_s, legs.climb_m_s, yaw_rad=legs.yaw_rad, alt_amsl_m=alt_amsl_m)
    return np.asarray(rm.maneuver_power(profile, kin).total_power_w, dtype=float).reshape(-1)


#: Resolution of the steady legs a :class:`LegPowerCache` tells apart: 0.01 m/s of speed or climb
#: (below any autopilot's speed setpoint resolution), 1 degree of heading (the rotor model's yaw
#: dependence is the airframe's small asymmetry) and 1 m of altitude (air density: 0.01 % per m).
LEG_SPEED_QUANTUM_M_S = 0.01
LEG_YAW_QUANTUM_RAD = math.radians(1.0)
LEG_ALT_QUANTUM_M = 1.0
LEG_CACHE_SIZE = 512


class LegPowerCache:
    """:func:`legs_model_power_w` of the legs quantised as above, remembered: a return or mission
    plan asks for the same few steady legs at every prediction. The power is a function of the
    quantised leg only (computed at the quantised values), so it does not depend on the cache's history."""

    def __init__(self, profile: Profile, size: int = LEG_CACHE_SIZE):
        self.profile = profile
        self.size = size
        self._w: dict[tuple[int, int, int, int], float] = {}

    def power_w(self, legs: Legs, alt_amsl_m: float = math.nan) -> np.ndarray:
        n = len(legs.duration_s)
        if n == 0:
            return np.zeros(0)
        alt_q = round(alt_amsl_m / LEG_ALT_QUANTUM_M) if math.isfinite(alt_amsl_m) else None
        keys = [(round(v / LEG_SPEED_QUANTUM_M_S), round(c / LEG_SPEED_QUANTUM_M_S), round(y / LEG_YAW_QUANTUM_RAD), alt_q)
                for v, c, y in zip(legs.speed_h_m_s.tolist(), legs.climb_m_s.tolist(), legs.yaw_rad.tolist())]
        missing = sorted({k for k in keys if k not in self._w})
        if missing:
            if len(self._w) + len(missing) > self.size:
                self._w.clear()  # full: start again (every key of this call is then computed)
                missing = sorted(set(keys))
            q = np.array([k[:3] for k in missing], dtype=float)
            alt = alt_q * LEG_ALT_QUANTUM_M if alt_q is not None else math.nan
            z = np.zeros(len(missing))
            w = legs_model_power_w(self.profile, Legs(z, q[:, 0] * LEG_SPEED_QUANTUM_M_S, q[:, 1] * LEG_SPEED_QUANTUM_M_S,
                                                      q[:, 2] * LEG_YAW_QUANTUM_RAD), alt)
            self._w.update(zip(missing, w.tolist()))
        return np.array([self._w[k] for k in keys])


def hover_model_power_w(profile: Profile, alt_amsl_m: float = math.nan) -> float:
    kin = rm.steady_state(profile, 0.0, 0.0, alt_amsl_m=alt_amsl_m)
    return float(np.asarray(rm.maneuver_power(profile, kin).total_power_w))


def quantile_linear(a: np.ndarray, q_percent: float) -> float:
    """``np.percentile(a, q_percent)`` (its default "linear" method) of a 1-d array without NaN, by a
    partial sort of the two order statistics it interpolates: the same value at a tenth of
    np.percentile's call overhead, which dominates for the few hundred samples of a window."""
    n = a.size
    if n == 0:
        return math.nan
    k = (n - 1) * q_percent / 100.0
    lo = int(math.floor(k))
    hi = min(lo + 1, n - 1)
    part = np.partition(a, (lo, hi)) if hi != lo else np.partition(a, lo)
    return float(part[lo] + (part[hi] - part[lo]) * (k - lo))


# --------------------------------------------------------------------------------------------
class PowerWindow:
    """Time-windowed mean of a power series (NaN entries ignored).

    Kept in two numpy arrays with a moving start (amortised O(1) add and trim, compacted when the
    dead head passes half the length), so the peak check reads the window as a view.
    """

    _INITIAL_CAPACITY = 256

    def __init__(self, window_s: float = CURRENT_WINDOW_S):
        self.window_s = window_s
        self.clear()

    def add(self, t_s: float, power_w: float) -> None:
        if math.isfinite(power_w):
            n = self._n
            if n == len(self._p):
                self._grow()
                n = self._n
            self._t[n] = t_s
            self._p[n] = power_w
            self._n = n + 1
            self._sum += power_w
        self._trim(t_s)

    def _grow(self) -> None:
        live = slice(self._i, self._n)
        m = self._n - self._i
        cap = max(self._INITIAL_CAPACITY, 2 * m)
        t, p = np.empty(cap), np.empty(cap)
        t[:m], p[:m] = self._t[live], self._p[live]
        self._t, self._p, self._i, self._n = t, p, 0, m
        self._sum = math.fsum(p[:m].tolist())  # re-summed on compaction: no drift of the running sum

    def _trim(self, t_s: float) -> None:
        lo = t_s - self.window_s
        t, p, i, n = self._t, self._p, self._i, self._n
        while i < n and t[i] < lo:
            self._sum -= p[i]
            i += 1
        self._i = i

    def clear(self) -> None:
        self._t = np.empty(self._INITIAL_CAPACITY)
        self._p = np.empty(self._INITIAL_CAPACITY)
        self._i = self._n = 0
        self._sum = 0.0

    @property
    def mean_w(self) -> float:
        n = self._n - self._i
        return self._sum / n if n else math.nan

    def sustained_peak_w(self, smooth_s: float = PEAK_SMOOTH_S, percentile: float = PEAK_PERCENTILE) -> float:
        """The window's sustained peak: ``percentile`` of the power averaged over ``smooth_s``."""
        if len(self) < 2:
            return self.mean_w
        p = self._p[self._i:self._n]
        # Median spacing: NaN samples are not stored, so gaps must not stretch the spacing (a mean would).
        t = self._t[self._i:self._n]
        dt = quantile_linear(t[1:] - t[:-1], 50.0)
        n = max(1, int(round(smooth_s / dt))) if dt > 0 else 1
        if n > 1 and len(p) >= n:
            c = np.empty(len(p) + 1)
            c[0] = 0.0
            np.cumsum(p, out=c[1:])
            p = (c[n:] - c[:-n]) / n
        return quantile_linear(p, percentile)

    def __len__(self) -> int:
        return self._n - self._i


@dataclass(frozen=True)
class MixStats:
    """What a :class:`MixWindow` holds: the time-weighted mean power, the air time it covers and the
    spread of its block means (NaN: fewer than two complete blocks)."""

    mean_w: float
    span_s: float
    block_s: float
    #: Standard deviation of the means of the complete blocks (W).
    block_sigma_w: float = math.nan
    #: Lag-1 correlation of consecutive block means, in [0, RECENT_MAX_BLOCK_CORR] (0: fewer than 4 blocks).
    block_corr: float = 0.0
    #: The window's sustained peak (W): ``RECENT_PEAK_PERCENTILE`` of its air time of the power averaged over
    #: ``PEAK_SMOOTH_S`` (NaN: no complete average yet).
    peak_w: float = math.nan

    def spread(self, *, measured: bool = False) -> "PowerSpread":
        """The relative uncertainty of this mix's mean as a forecast of the power to come: the
        batch-means variance (the blocks' variance, times (1 + r) / (1 - r) for correlated blocks)
        over the blocks in the window, and over the blocks of the horizon to come (PowerSpread)."""
        if not (math.isfinite(self.block_sigma_w) and self.mean_w > 0):
            return PowerSpread(measured=measured, block_s=self.block_s)
        r = self.block_corr
        block_rel = self.block_sigma_w / self.mean_w * math.sqrt((1.0 + r) / (1.0 - r))
        window_rel = block_rel * math.sqrt(self.block_s / max(self.span_s, self.block_s))
        return PowerSpread(rel_sigma=window_rel, block_rel_sigma=block_rel, block_s=self.block_s, measured=measured)


def weighted_percentile(values: np.ndarray, weights: np.ndarray, q_percent: float) -> float:
    """The ``q_percent`` percentile of ``values`` each standing for ``weights`` (time): the smallest value at
    or below which ``q_percent`` of the total weight lies (NaN: no weight)."""
    total = float(np.sum(weights))
    if not total > 0:
        return math.nan
    order = np.argsort(values, kind="stable")
    cum = np.cumsum(weights[order])
    k = int(np.searchsorted(cum, q_percent / 100.0 * total, side="left"))
    return float(values[order[min(k, len(order) - 1)]])


class SustainedLevels:
    """The power averaged over ``smooth_s`` of air time, kept for the last ``window_s`` of air time: the
    sustained levels a mix held (what pulls an autopilot's filtered voltage down), for its peak."""

    def __init__(self, window_s: float, smooth_s: float = PEAK_SMOOTH_S):
        self.window_s, self.smooth_s = float(window_s), float(smooth_s)
        self.clear()

    def clear(self) -> None:
        #: Complete averages, oldest first: (mean power W, air time s).
        self._levels: deque[tuple[float, float]] = deque()
        self._levels_s = 0.0
        self._open_ws = self._open_s = 0.0

    def add(self, power_w: float, weight_s: float) -> None:
        """``power_w`` held for ``weight_s`` of air time (both finite, the weight > 0)."""
        self._open_ws += power_w * weight_s
        self._open_s += weight_s
        if self._open_s >= self.smooth_s:
            self._levels.append((self._open_ws / self._open_s, self._open_s))
            self._levels_s += self._open_s
            self._open_ws = self._open_s = 0.0
            while self._levels and self._levels_s - self._levels[0][1] >= self.window_s:
                self._levels_s -= self._levels.popleft()[1]

    def percentile_w(self, q_percent: float) -> float:
        """The level below which ``q_percent`` of the window's air time lies (NaN: no complete average)."""
        if not self._levels:
            return math.nan
        a = np.array(self._levels, dtype=float)
        return weighted_percentile(a[:, 0], a[:, 1], q_percent)


class MixWindow:
    """Time-weighted mean of a power series over the last ``window_s`` of air time, kept in blocks of
    ``block_s`` (the spread of the block means measures how well the window's mean
    forecasts the mean power to come: batch means, docs/estimation.md "The recent scenario").

    Samples count only while the vehicle carries its weight (``airborne``) and from ``skip_s`` after
    it started to (the takeoff transient); each weighs the time since the sample before it (at most
    ``max_hold_s``). Ground time does not age the window: it holds the last minutes of flight. The
    oldest block counts with the part of it still inside the window. Its sustained peak
    (``MixStats.peak_w``) is from the same air time (:class:`SustainedLevels`). O(1) per sample."""

    def __init__(self, window_s: float = RECENT_WINDOW_S, block_s: float = RECENT_BLOCK_S, *,
                 skip_s: float = RECENT_CLIMB_SKIP_S, max_hold_s: float = RECENT_MAX_HOLD_S,
                 landed_s: float = RECENT_LANDED_S):
        if not (window_s > 0 and 0 < block_s <= window_s):
            raise ValueError(f"MixWindow needs 0 < block_s <= window_s, got {block_s!r}, {window_s!r}")
        self.window_s, self.block_s = float(window_s), float(block_s)
        self.skip_s, self.max_hold_s, self.landed_s = float(skip_s), float(max_hold_s), float(landed_s)
        self.clear()

    def clear(self) -> None:
        #: Complete blocks, oldest first: (energy W s, air time s).
        self._blocks: deque[tuple[float, float]] = deque()
        self._blocks_s = 0.0
        self._open_ws = self._open_s = 0.0
        self._t_prev = math.nan
        self._segment_start_s = math.nan
        self._not_carrying_since_s = math.nan
        self._levels = SustainedLevels(self.window_s)

    def add(self, t_s: float, power_w: float, airborne: bool) -> None:
        dt = t_s - self._t_prev if math.isfinite(self._t_prev) else 0.0
        self._t_prev = t_s
        if not airborne:
            if not math.isfinite(self._not_carrying_since_s):
                self._not_carrying_since_s = t_s
            return
        if not math.isfinite(self._segment_start_s) or t_s - self._not_carrying_since_s >= self.landed_s:
            self._segment_start_s = t_s  # a takeoff: its transient is left out
        self._not_carrying_since_s = math.nan
        w = min(dt, self.max_hold_s)
        if t_s - self._segment_start_s < self.skip_s or not math.isfinite(power_w) or not w > 0:
            return
        self._open_ws += power_w * w
        self._open_s += w
        self._levels.add(power_w, w)
        if self._open_s >= self.block_s:
            self._blocks.append((self._open_ws, self._open_s))
            self._blocks_s += self._open_s
            self._open_ws = self._open_s = 0.0
            # Drop the oldest block once the others fill the window on their own.
            while self._blocks and self._blocks_s - self._blocks[0][1] >= self.window_s:
                self._blocks_s -= self._blocks.popleft()[1]

    @property
    def span_s(self) -> float:
        """Air time in the window, s."""
        return min(self._blocks_s + self._open_s, self.window_s)

    def stats(self) -> MixStats:
        if not self._blocks and not self._open_s > 0:
            return MixStats(math.nan, 0.0, self.block_s)
        blocks = np.array(list(self._blocks) + [(self._open_ws, self._open_s)], dtype=float)
        ws, s = blocks[:, 0], blocks[:, 1].copy()
        excess = s.sum() - self.window_s
        mean_of_block = np.divide(ws, s, out=np.zeros_like(ws), where=s > 0)
        if excess > 0:
            s[0] -= excess        # the oldest block's part still inside the window
        mean_w = float(np.sum(mean_of_block * s) / np.sum(s))
        full = mean_of_block[:-1]  # the complete blocks
        sigma = float(np.std(full, ddof=1)) if len(full) >= 2 else math.nan
        corr = 0.0
        if len(full) >= 4 and sigma > 0:
            d = full - full.mean()
            corr = float(min(max(np.sum(d[1:] * d[:-1]) / np.sum(d * d), 0.0), RECENT_MAX_BLOCK_CORR))
        return MixStats(mean_w, self.span_s, self.block_s, sigma, corr, self._levels.percentile_w(RECENT_PEAK_PERCENTILE))


@dataclass(frozen=True)
class PowerSpread:
    """Uncertainty of a scenario's power that the filter's k_p does not hold (the ``recent`` mix's).

    ``rel_sigma``: relative sigma of the power level assumed now (the window mean's own error); it is
    added to k_p's variance for this scenario's members, so it goes through the forward model.
    ``block_rel_sigma``: relative sigma of the power averaged over one block of ``block_s``: the mean
    power over the T s to come has ``block_rel_sigma * sqrt(block_s / max(T, block_s))`` (blocks
    independent), added to the time band after the run (``future_rel_sigma``).
    ``measured``: the power is measured electrical power over k_p (no model power): the k_p
    uncertainty does not apply to it, only this spread."""

    rel_sigma: float = 0.0
    block_rel_sigma: float = 0.0
    block_s: float = RECENT_BLOCK_S
    measured: bool = False

    def future_rel_sigma(self, horizon_s: float) -> float:
        if not (self.block_rel_sigma > 0 and math.isfinite(horizon_s)):
            return 0.0
        return self.block_rel_sigma * math.sqrt(self.block_s / max(horizon_s, self.block_s))

    def covariance(self, P: np.ndarray, k_p: float) -> np.ndarray:
        """The covariance of this scenario's members: ``P`` (without k_p's own variance and
        correlations when the power is measured) with ``(rel_sigma k_p)^2`` added to k_p's variance."""
        P = np.array(P, dtype=float)
        if self.measured:
            P[_KP_INDEX, :] = 0.0
            P[:, _KP_INDEX] = 0.0
        P[_KP_INDEX, _KP_INDEX] += (self.rel_sigma * k_p) ** 2
        return P


#: Time constant over which the present power gives way to the recent mix's in the power forecast
#: (``mean_reverting_power_w``): the mean time the present maneuver still lasts, memoryless. The
#: maneuvers of a mix last 20-60 s (a 150-300 m survey leg at 5-12 m/s, a 20 s dash, a climb of
#: 20-50 m at 1-3 m/s), two ``current`` windows: 30 s. Checked, not fitted, on data (docs/estimation.md
#: "The power forecast"): 15 s gives up the 10 s horizon on flights whose maneuvers last, 60 s the
#: 60 s horizon on flights that alternate them.
FORECAST_REVERSION_S = 2.0 * CURRENT_WINDOW_S
#: The present maneuver's model power for the forecast: its mean over the last 2 s (one sample carries
#: the noise of the kinematic filter's derived acceleration; a maneuver lasts ten times longer).
LEVEL_WINDOW_S = 2.0


def mean_reverting_power_w(level_w: float, mix_w: float, horizon_s: float,
                           tau_s: float = FORECAST_REVERSION_S) -> float:
    """The mean power over the next ``horizon_s`` when the present power ``level_w`` relaxes to the
    mix's mean ``mix_w`` with time constant ``tau_s`` (an Ornstein-Uhlenbeck mean): ``mix_w +
    (level_w - mix_w) tau/h (1 - exp(-h/tau))``; ``level_w`` at h -> 0, ``mix_w`` for h >> tau. A
    missing mix (NaN) leaves the present power."""
    if not math.isfinite(mix_w):
        return level_w
    if not horizon_s > 0:
        return level_w
    x = horizon_s / tau_s
    g = -math.expm1(-x) / x
    return mix_w + (level_w - mix_w) * g


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """A power profile in model watts: leg durations and powers, then ``after_w`` forever.

    ``peak_floor_w``: sustained peak power the flight keeps demanding (its climbs and accelerations,
    from the recent history); the cutoff is checked at max(leg power, this) on every leg and after
    (see endurance.simulate_to_cutoff). NaN: steady power, checked at the mean.
    """

    name: str
    durations_s: np.ndarray
    model_power_w: np.ndarray
    after_w: float
    peak_floor_w: float = math.nan
    #: Uncertainty of this scenario's power beyond the filter's k_p (None: k_p's only).
    spread: PowerSpread | None = None

    # Read several times per prediction: computed once (the fields are frozen).
    @functools.cached_property
    def end_s(self) -> float:
        return float(np.sum(self.durations_s))

    @functools.cached_property
    def energy_model_wh(self) -> float:
        return float(np.sum(self.durations_s * self.model_power_w)) / S_PER_H


@dataclass(frozen=True)
class ScenarioResult:
    time_to_cutoff: Band
    reason: str
    #: Scenario end (mission/return) and, per band quantile, the energy left above cutoff at that end.
    end_s: float = math.nan
    energy_left_at_end_wh: Band = Band()
    after_end_s: Band = Band()
    #: Energy delivered at the terminals until the cutoff/reserve, Wh.
    energy_to_cutoff_wh: Band = Band()
    #: The configured limit the p50 run ended at (``reason``'s, :func:`endurance.bound_limit`); None:
    #: it ended at none (a brownout, the horizon, an unknown demand).
    limit: BatteryLimit | None = None


def sigma_offsets(P: np.ndarray, z: float = Z_05_95) -> np.ndarray:
    """(2n+1, n) offsets: 0, then +z L_i, -z L_i for each column of the Cholesky factor."""
    n = P.shape[0]
    Ps = 0.5 * (P + P.T)
    try:
        L = np.linalg.cholesky(Ps)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(Ps)
        L = V * np.sqrt(np.maximum(w, 0.0))
    out = np.zeros((2 * n + 1, n))
    out[1:n + 1] = z * L.T
    out[n + 1:] = -z * L.T
    return out


def bands_from_runs(values: np.ndarray) -> list[Band]:
    """:func:`band_from_runs` for every row of ``values`` (S, 2n + 1) at once."""
    v = np.asarray(values, dtype=float)
    f0 = v[:, 0]
    n = (v.shape[1] - 1) // 2
    with np.errstate(invalid="ignore"):  # rows with f(m) beyond the horizon (inf - inf) are unknown anyway
        d = np.stack([v[:, 1:n + 1], v[:, n + 1:]]) - f0[None, :, None]  # (2, S, n)
    # A member beyond the horizon (+inf) makes its side of the band unknown, not narrow.
    beyond = np.isposinf(d).any(axis=(0, 2))
    d = np.where(np.isfinite(d), d, 0.0)
    up = np.sqrt(np.sum(np.max(np.maximum(d, 0.0), axis=0) ** 2, axis=1))
    lo = np.sqrt(np.sum(np.min(np.minimum(d, 0.0), axis=0) ** 2, axis=1))
    out = []
    for c, u, l, b in zip(f0.tolist(), up.tolist(), lo.tolist(), beyond.tolist()):
        out.append(Band(c - l, c, math.nan if b else c + u) if math.isfinite(c) else Band())
    return out


def band_from_runs(values: np.ndarray) -> Band:
    """Combine f(m), f(m + z L_i), f(m - z L_i) into (p05, p50, p95). NaN members are ignored per axis."""
    return bands_from_runs(np.asarray(values, dtype=float)[None, :])[0]


def _members(params: BatteryParams, x: np.ndarray, P: np.ndarray, z: float):
    """Battery params + state + k_p per sigma point (physically clamped)."""
    pts = x[None, :] + sigma_offsets(P, z)
    soc = np.minimum(np.maximum(pts[:, 0], 0.0), 1.0)
    v_rc = pts[:, 1]
    r0 = np.maximum(pts[:, 2], 0.0)
    q = np.maximum(pts[:, 3], 0.05 * max(x[3], 1e-6))
    kp = np.maximum(pts[:, 4], 0.05)
    return soc, v_rc, r0, q, kp


def _scenario_members(params: BatteryParams, x: np.ndarray, P: np.ndarray, scenarios: Sequence[Scenario],
                      z: float) -> np.ndarray:
    """(5, S m) members of every scenario, scenario-major: those of ``P``, or of the scenario's own
    covariance (``PowerSpread.covariance``) for a scenario with a spread."""
    base = np.stack(_members(params, x, P, z))
    if not scenarios:
        return base[:, :0]
    return np.concatenate([base if sc.spread is None else np.stack(_members(params, x, sc.spread.covariance(P, x[_KP_INDEX]), z))
                           for sc in scenarios], axis=1)


def _power_elasticity(t_members: np.ndarray, kp_members: np.ndarray) -> float:
    """-d ln(time) / d ln(power) at the mean member, from the members on k_p's own axis (sigma points
    1 + KP and 1 + n + KP: k_p alone moves there when KP is the last state); 1 (time = energy /
    power) when k_p has no spread or a member is beyond the horizon."""
    n = (len(t_members) - 1) // 2
    hi, lo = 1 + _KP_INDEX, 1 + n + _KP_INDEX
    t0, dk = t_members[0], kp_members[hi] - kp_members[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        e = -(t_members[hi] - t_members[lo]) / t0 / (dk / kp_members[0])
    return float(e) if math.isfinite(e) and e > 0 and dk > 0 else 1.0


def _with_future_spread(band: Band, spread: PowerSpread, t_members: np.ndarray, kp_members: np.ndarray,
                        z: float) -> Band:
    """``band`` widened by the spread of the mean power to come over the band's own p50
    (``PowerSpread.future_rel_sigma``), through the time's elasticity to the power, in quadrature
    with the state's spread on each side."""
    t0 = band.p50
    rel = spread.future_rel_sigma(t0)
    if not (band.known and rel > 0):
        return band
    extra = z * rel * _power_elasticity(t_members, kp_members) * t0
    lo = t0 - math.hypot(t0 - band.p05, extra) if math.isfinite(band.p05) else band.p05
    hi = t0 + math.hypot(band.p95 - t0, extra) if math.isfinite(band.p95) else band.p95
    return Band(max(lo, 0.0), t0, hi)


class WarmStart:
    """The previous run's terminal voltages, to start the next run of the same scenarios near its solution.

    Consecutive predictions of one vehicle differ by a fraction of a second of flight: the
    voltages of the new grid are the old ones read at the shifted times (linear interpolation),
    and the block solver starts from demand / voltage. It changes the iteration count, and the
    result only within the solver's tolerance (the same fixed point to PREDICTION_CURRENT_RTOL: warm
    and cold runs differ by milliseconds, measured up to 15 ms; a replay worker that fails over to
    this process restarts its warm start, so its records may differ from a one-process run by that)."""

    def __init__(self) -> None:
        self.key: tuple | None = None
        self.t_s = math.nan
        self.dt_s = math.nan
        self.voltage_v = np.zeros((0, 0))

    def guess(self, key: tuple, t_s: float, dt_s: float) -> np.ndarray | None:
        c = self.voltage_v
        if key != self.key or not math.isfinite(t_s) or not t_s >= self.t_s or c.shape[1] < 2:
            return None
        # New step j starts at t + j dt; in the old grid that is fractional index x.
        x = (t_s - self.t_s + np.arange(c.shape[1]) * dt_s) / self.dt_s
        i0 = np.minimum(np.maximum(np.floor(x).astype(int), 0), c.shape[1] - 2)
        f = np.minimum(np.maximum(x - i0, 0.0), 1.0)
        return c[:, i0] * (1.0 - f) + c[:, i0 + 1] * f

    def remember(self, key: tuple, t_s: float, dt_s: float, voltage_v: np.ndarray) -> None:
        self.key, self.t_s, self.dt_s, self.voltage_v = key, t_s, dt_s, voltage_v


@dataclass(frozen=True)
class RunOptions:
    """How a forward-model run is made: the band's quantile, the time step and the horizon."""

    #: Sigma-point offset in standard deviations (the 5/95 % normal quantile).
    z: float = Z_05_95
    #: Fixed time step, s (None: adaptive, ~``TARGET_STEPS`` steps per run).
    dt_s: float | None = None
    #: Simulation horizon, s.
    max_s: float = MAX_HORIZON_S


def predict_scenarios(
    params: BatteryParams,
    x: np.ndarray,
    P: np.ndarray,
    scenarios: Sequence[Scenario],
    *,
    options: RunOptions = RunOptions(),
    warm: WarmStart | None = None,
    t_s: float = math.nan,
    thermal: endurance.PackThermal | None = None,
) -> tuple[dict[str, ScenarioResult], float]:
    """Push every scenario x every sigma point through ``simulate_piecewise_to_cutoff`` as one batch.

    ``warm`` / ``t_s``: a :class:`WarmStart` kept between calls and the time of this call (s, any
    clock that does not jump), to start from the previous solution.

    ``thermal``: the pack's temperature and R0(SoC, T) carried along every member's flight
    (:class:`endurance.PackThermal`; R0 of the members is where it says); None: R0 constant.

    ``x``/``P``: battery filter mean (5,) and covariance (5, 5), order (SoC, V_rc, R0, Q, k_p).
    Returns per-scenario results and the time step used.
    """
    dt_s, max_s = options.dt_s, options.max_s
    x = np.asarray(x, dtype=float)
    # Batch layout (scenario, member), flattened scenario-major.
    members = _scenario_members(params, x, np.asarray(P, dtype=float), scenarios, options.z)
    s = len(scenarios)
    m = members.shape[1] // max(s, 1)
    soc_b, vrc_b, r0_b, q_b, kp_b = members
    kp = kp_b.reshape(s, m)
    # Breakpoints per scenario padded to a common length: power is piecewise constant.
    n_leg = max((len(sc.durations_s) for sc in scenarios), default=0)
    ends = np.full((s, n_leg + 1), np.inf)
    pw = np.zeros((s, n_leg + 1))
    pk = np.zeros((s, n_leg + 1))
    for i, sc in enumerate(scenarios):
        k = len(sc.durations_s)
        ends[i, :k] = np.cumsum(sc.durations_s)
        pw[i, :k] = sc.model_power_w
        pw[i, k:] = sc.after_w
        pk[i] = np.maximum(pw[i], sc.peak_floor_w) if math.isfinite(sc.peak_floor_w) else pw[i]
    ends_b = np.repeat(ends, m, axis=0)
    pw_b = np.repeat(pw, m, axis=0)
    pk_b = np.repeat(pk, m, axis=0)
    has_peaks = bool(np.any(pk > pw))

    if dt_s is None:
        # Time step from the longest mean-member flight time by the ideal energy bound.
        e_wh = min(max(float(x[0]), 0.0), 1.0) * float(x[3]) * params.nominal_voltage_v
        p_min = max(float(np.nanmin(np.where(pw > 0, pw, np.nan))) * float(max(x[4], 0.05)), 1e-3) if np.any(pw > 0) else 1.0
        t_est = e_wh * S_PER_H / p_min
        dt_s = float(min(max(t_est / TARGET_STEPS, MIN_DT_S), MAX_DT_S)) if math.isfinite(t_est) else MAX_DT_S

    bp = dataclasses.replace(params, capacity_ah=q_b, r0_ohm=r0_b)
    state0 = bat.BatteryState(soc=soc_b, v_rc_v=vrc_b, consumed_ah=np.zeros(s * m), consumed_wh=np.zeros(s * m))
    # The last column of ``ends`` is the open end (inf): breaks are the leg ends before it.
    key = (tuple(sc.name for sc in scenarios), m)
    guess = warm.guess(key, t_s, dt_s) if warm is not None else None
    solver = endurance.BlockOptions(max_s=max_s, voltage_guess_v=guess, scheme="trapezoid", block_steps=BLOCK_STEPS,
                                    block_growth=BLOCK_GROWTH, current_rtol=PREDICTION_CURRENT_RTOL)
    demand = endurance.PiecewiseDemand.of(ends_b[:, :n_leg], kp_b[:, None] * pw_b,
                                          kp_b[:, None] * pk_b if has_peaks else None)
    res = endurance.solve_piecewise(bp, demand, dt_s, state=state0, options=solver, thermal=thermal)
    if warm is not None:
        warm.remember(key, t_s, dt_s, res.block_voltage_v)
    return _scenario_results(params, scenarios, res, kp, options.z), dt_s


def _scenario_results(params: BatteryParams, scenarios: Sequence[Scenario], res, kp: np.ndarray,
                      z: float) -> dict[str, ScenarioResult]:
    """Per scenario, the bands of the batch run ``res`` (members scenario-major, ``kp`` (S, m) theirs)."""
    s, m = kp.shape
    t = np.asarray(res.time_s, dtype=float).reshape(s, m)
    # A member still flying at the horizon has no cutoff time we know: +inf (the band says unknown).
    t = np.where(np.asarray(res.reason, dtype=object).reshape(s, m) == "max_time", np.inf, t)
    e = np.asarray(res.energy_wh, dtype=float).reshape(s, m)
    reasons = np.asarray(res.reason, dtype=object).reshape(s, m)
    has_end = np.array([sc.end_s > 0 and len(sc.durations_s) > 0 for sc in scenarios])
    ends_s = np.array([sc.end_s for sc in scenarios])
    e_needed = kp * np.array([sc.energy_model_wh for sc in scenarios])[:, None]
    # One vectorised band computation for every quantity of every scenario.
    bands = bands_from_runs(np.concatenate([t, e, e - e_needed, t - ends_s[:, None]]))
    tb, eb, left, after = (bands[i * s:(i + 1) * s] for i in range(4))
    out: dict[str, ScenarioResult] = {}
    for i, sc in enumerate(scenarios):
        if sc.spread is not None:
            tb[i] = _with_future_spread(tb[i], sc.spread, t[i], kp[i], z)
        reason = str(reasons[i, 0])
        limit = endurance.bound_limit(params, reason)
        if has_end[i]:
            out[sc.name] = ScenarioResult(tb[i], reason, sc.end_s, left[i], after[i], eb[i], limit)
        else:
            out[sc.name] = ScenarioResult(tb[i], reason, energy_to_cutoff_wh=eb[i], limit=limit)
    return out
