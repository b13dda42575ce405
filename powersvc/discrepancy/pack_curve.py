"""A pack's own curve learned from a log that went low (``powersvc calibrate``, docs/discrepancy.md
"The pack's curve").

From battery telemetry alone (pack voltage V, current I, the temperature T when logged) of one
discharge from a charged pack to near empty:

* the charge drawn q(t) by the coulomb count (trapezoid over the log's own samples);
* the rest voltage along it, OCV(q) = V + R0(SoC, T) I + V_rc: OCV piecewise linear in q (one node
  every ``NODE_SPACING`` of the charge drawn), R0 = r0 x :func:`powersvc.core.battery.r0_ohm_at`'s
  shape (its rise near empty, gain and scale, and with a logged temperature that varies, its
  Arrhenius temperature), V_rc = R1 x the current low-passed with the RC time constant tau (the
  pack's one RC pair, ``battery.py``). Linear in (OCV nodes, r0, R1) for given (gain, scale, k, tau):
  those are solved exactly inside an outer least-squares fit of the four (variable projection);
* the usable charge Q: from the SoC at the log's start (``start_soc``: 1, a charged pack) down to
  SoC 0, the chemistry's empty, where the unseen tail below the lowest rest voltage reached follows
  the profile's own curve: its SoC at that voltage is the charge fraction left below it, so
  Q = q_end / (start_soc - SoC_curve(OCV_end)). Refused (:class:`NotLowEnough`) when that fraction is
  above ``MAX_UNSEEN_SOC``: then the profile's curve, not the log, would set too much of Q.

The learned curve (per cell, SoC 0..1) is the log's OCV(q) mapped to SoC = start_soc - q / Q where
the log has it and the profile's curve below (and above the start when it was not full), made
non-decreasing.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from ..core import battery as bat
from ..core.profile import BatteryParams, Profile
from ..core.units import S_PER_H
from ..core.profile import KELVIN_AT_0_C
from ..core.profile_new import RC_TIME_CONSTANT_S
from ..estimation.battery_ekf import R0_PUBLISHED_ARRHENIUS_K, R0_PUBLISHED_LOW_SOC_GAIN, r0_shape_params
from ..estimation.ocv_learning import hat_matrix
from ..samples import TelemetrySample

__all__ = [
    "MAX_UNSEEN_SOC", "NODE_SPACING", "SAMPLES_PER_NODE", "MIN_NODES", "MIN_SPAN_SOC", "END_NODES_DROPPED", "BIN_S", "UNIFORM_DT_RTOL", "R1_PRIOR_REL_SIGMA", "NOISE_V", "MIN_TEMPERATURE_SPAN_C", "CURVE_STEP_SOC", "SMOOTHING",
    "FIT_BOUNDS", "PackLog", "NotLowEnough", "PackCurveFit", "learn_pack_curve",
]

log = logging.getLogger(__name__)

#: Largest charge fraction below the lowest rest voltage reached that the profile's curve may supply:
#: 0.2 = the log reached SoC 0.2 by that curve. Derived from published curves the benchmark does not use
#: (``powersvc.estimation.prior_derivation.derive_max_unseen_soc``: the usable charge read through the
#: chemistry's table instead of the cell's own curve is off by 3-5 % (root mean square over the held-out
#: curves) up to SoC 0.25 and 8.7 % at 0.3; the largest 0.05 step within the 5 % tolerance,
#: ``CALIBRATE_CAPACITY_REL_TOLERANCE``; docs/discrepancy.md "The pack's curve").
MAX_UNSEEN_SOC = 0.2
#: OCV nodes: one every this fraction of the charge drawn (41 nodes over the log; at 0.05 the curve's
#: kinks between nodes leaked into the RC pair of a truth pack: tau 49 s for 36 s, at 0.025 38 s).
NODE_SPACING = 0.025
#: The SoC span a log must cover (start to its lowest point) for the usable charge to be read from it.
MIN_SPAN_SOC = 0.5
#: A sparse log (BATTERY_STATUS every ~12 s: ~100 samples in a flight) gets fewer nodes: one per this
#: many samples, at least ``MIN_NODES`` (fewer samples than that many nodes need: refused).
SAMPLES_PER_NODE = 3
MIN_NODES = 12
#: The lowest rest voltage is read at this many nodes before the log's end: the last node rests on the
#: last samples alone (an end inside a dash, where R0 rises fastest near empty, put it 0.14 V/cell off
#: on a truth pack; the one before it within 10 mV).
END_NODES_DROPPED = 1
#: A log whose sample spacing varies by less than this fraction runs the RC pair as one filter.
UNIFORM_DT_RTOL = 1e-6
#: Samples closer than this are averaged into one (a 10 Hz log: 1 s bins; the RC pair's time
#: constant is tens of seconds and R0 shows at every step of the current, which 1 s keeps).
BIN_S = 1.0
#: R0's temperature dependence is learned only when the logged temperature spans this much: below
#: it the Arrhenius factor changes R0 by < 20 % (k = 2660 K, ``battery_ekf.R0_PRIOR_ARRHENIUS_K``) and is
#: not separable from the SoC dependence on one flight; such a log's R0 is referred back to 25 degC
#: with that k (``_r0_at_reference``).
MIN_TEMPERATURE_SPAN_C = 5.0
#: SoC spacing of the learned curve written into the profile.
CURVE_STEP_SOC = 0.025
#: Weight of the second difference of the OCV nodes against the data (volts of curvature per node,
#: as a fraction of the samples per node): keeps nodes without much data smooth, bends the knee little.
SMOOTHING = 0.1
#: Prior of R1: the profile's, with this relative 1-sigma (generated profiles set R1 = 0.6 R0, a
#: typical LiPo pack's ratio, powersvc/core/profile_new.py), weighed against samples of ``NOISE_V``
#: noise (MAVLink reports the voltage in mV; ADC noise of a pack voltage divider ~10 mV).
R1_PRIOR_REL_SIGMA = 0.5
NOISE_V = 0.01
#: Bounds of the outer parameters: gain of the rise near empty, its SoC scale, the Arrhenius
#: temperature Ea/R [K], the RC time constant [s] (packs: 10-300 s, Plett 2015 ch. 2).
FIT_BOUNDS = {"gain": (0.0, 20.0), "scale": (0.02, 0.3), "arrhenius_k": (0.0, 8000.0), "tau_s": (5.0, 600.0)}


@dataclass(frozen=True)
class PackLog:
    """Battery telemetry of one discharge, time ordered: pack voltage, current (discharge positive),
    temperature (NaN: unknown) and the autopilot's own charge counter (BATTERY_STATUS.current_consumed;
    NaN: not reported)."""

    t_s: np.ndarray
    voltage_v: np.ndarray
    current_a: np.ndarray
    temperature_c: np.ndarray
    consumed_ah: np.ndarray
    source: str = "log"

    @classmethod
    def from_samples(cls, samples: Iterable[TelemetrySample], source: str = "log") -> "PackLog":
        """The samples with a known voltage and current (time going back: dropped)."""
        rows, t_max = [], -math.inf
        for s in samples:
            t = float(s.t_s)
            if math.isfinite(t) and t > t_max and math.isfinite(s.voltage_v) and math.isfinite(s.current_a):
                rows.append((t, s.voltage_v, s.current_a, s.battery_temperature_c, s.consumed_ah))
                t_max = t
        a = np.array(rows, dtype=float).reshape(-1, 5)
        return cls(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], source)

    @property
    def n(self) -> int:
        return self.t_s.size

    def charge_ah(self) -> np.ndarray:
        """Charge drawn since the first sample, Ah: the autopilot's counter where it is reported at
        every sample and never decreases (it integrates the current at its own rate, far above a
        sparse log's: BATTERY_STATUS every ~12 s), else the trapezoid over the samples."""
        c = self.consumed_ah
        if np.all(np.isfinite(c)) and np.all(np.diff(c) >= 0) and c[-1] > c[0]:
            return c - c[0]
        dq = 0.5 * (self.current_a[1:] + self.current_a[:-1]) * np.diff(self.t_s) / S_PER_H
        return np.concatenate([[0.0], np.cumsum(dq)])

    def binned(self, bin_s: float = BIN_S) -> "PackLog":
        """Samples averaged in bins of ``bin_s`` (a log sparser than that: unchanged)."""
        if self.n < 2 or np.median(np.diff(self.t_s)) >= bin_s:
            return self
        k = np.floor((self.t_s - self.t_s[0]) / bin_s).astype(int)
        _, first, counts = np.unique(k, return_index=True, return_counts=True)

        def mean(x):
            known = np.isfinite(x)
            with np.errstate(invalid="ignore"):
                return np.add.reduceat(np.where(known, x, 0.0), first) / np.add.reduceat(known.astype(float), first)

        return PackLog(mean(self.t_s), mean(self.voltage_v), mean(self.current_a), mean(self.temperature_c),
                       mean(self.consumed_ah), self.source)


class NotLowEnough(ValueError):
    """The log did not go low enough to learn the pack's curve; the message says how low it went."""


@dataclass(frozen=True)
class PackCurveFit:
    """What :func:`learn_pack_curve` learned, and how well the model with it explains the voltage."""

    #: The learned rest curve (SoC 0..1, V per cell).
    ocv_soc: tuple[float, ...]
    ocv_v_per_cell: tuple[float, ...]
    #: Usable charge (SoC 1 to 0), Ah.
    capacity_ah: float
    #: R0 at the reference temperature, before the near-empty rise [ohm], and the rise.
    r0_ohm: float
    r0_low_soc_gain: float
    r0_low_soc_scale: float
    #: Arrhenius temperature [K]; None: not learned (no or too little temperature in the log).
    r0_arrhenius_k: float | None
    rc_r1_ohm: float
    rc_tau_s: float
    #: The charge drawn, the lowest rest voltage read (``END_NODES_DROPPED`` nodes before the end) and
    #: its SoC on the learned curve.
    drawn_ah: float
    lowest_v_per_cell: float
    lowest_soc: float
    #: Voltage RMSE of the profile's pack and of the learned one, driven by the measured current, V.
    voltage_rmse_before_v: float
    voltage_rmse_after_v: float
    #: The rest voltage against the charge drawn (the curve's raw points), V per cell.
    charge_nodes_ah: tuple[float, ...]
    ocv_nodes_v_per_cell: tuple[float, ...]
    notes: tuple[str, ...] = ()

    def battery(self, base: BatteryParams, r0_scale: float = 1.0) -> BatteryParams:
        """``base`` with the learned curve, capacity, R0 (divided by the profile's ``battery_resistance``
        ``r0_scale``, which multiplies it again) and RC pair."""
        k = base.r0_arrhenius_k if self.r0_arrhenius_k is None else self.r0_arrhenius_k
        return dataclasses.replace(
            base, ocv_soc=self.ocv_soc, ocv_v_per_cell=self.ocv_v_per_cell, capacity_ah=self.capacity_ah,
            r0_ohm=self.r0_ohm / r0_scale, r0_low_soc_gain=self.r0_low_soc_gain, r0_low_soc_scale=self.r0_low_soc_scale,
            r0_arrhenius_k=k, rc_r1_ohm=self.rc_r1_ohm, rc_c1_f=self.rc_tau_s / self.rc_r1_ohm if self.rc_r1_ohm > 0
            else base.rc_c1_f)


# ------------------------------------------------------------------------------------------- the model
def _low_passed_current(t_s: np.ndarray, current_a: np.ndarray, tau_s: float) -> np.ndarray:
    """V_rc / R1 of the RC pair driven by the current (zero-order hold between samples, the pair at
    the first sample's current: a pack at rest before take-off). A uniform grid runs as one filter."""
    dt = np.diff(t_s)
    decay = np.exp(-dt / tau_s)
    if dt.size and np.ptp(dt) <= UNIFORM_DT_RTOL * dt[0]:
        d = float(decay[0])
        return lfilter([0.0, 1.0 - d], [1.0, -d], current_a, zi=[current_a[0]])[0]
    u = np.empty(t_s.size)
    u[0] = current_a[0]
    for k in range(1, t_s.size):
        u[k] = decay[k - 1] * u[k - 1] + (1.0 - decay[k - 1]) * current_a[k - 1]
    return u


@dataclass(frozen=True)
class _Data:
    """The binned log, its coulomb count, the nodes of OCV(q) and their basis, the smoothing rows."""

    log: PackLog
    q_ah: np.ndarray
    nodes_ah: np.ndarray
    basis: np.ndarray
    smooth: np.ndarray
    temperature_c: np.ndarray | None
    #: basis' basis + smooth' smooth and basis' V: the node block of the normal equations.
    node_gram: np.ndarray
    node_rhs: np.ndarray

    @classmethod
    def of(cls, plog: PackLog, learn_temperature: bool) -> "_Data":
        q = plog.charge_ah()
        n_nodes = min(int(round(1.0 / NODE_SPACING)) + 1, max(MIN_NODES, plog.n // SAMPLES_PER_NODE))
        nodes = np.linspace(0.0, q[-1], n_nodes)
        k = nodes.size
        d2 = np.zeros((k - 2, k))
        for i in range(k - 2):
            d2[i, i:i + 3] = (1.0, -2.0, 1.0)
        smooth = SMOOTHING * math.sqrt(plog.n / k) * d2
        temp = plog.temperature_c if learn_temperature else None
        basis = hat_matrix(nodes, q)
        return cls(plog, q, nodes, basis, smooth, temp, basis.T @ basis + smooth.T @ smooth, basis.T @ plog.voltage_v)


@dataclass(frozen=True)
class _Shape:
    """The outer parameters and the linear solution (OCV nodes [V], r0 [ohm], R1 [ohm]) they give."""

    gain: float
    scale: float
    arrhenius_k: float
    tau_s: float
    nodes_v: np.ndarray
    r0_ohm: float
    r1_ohm: float
    residual_v: np.ndarray


def _r0_shape(base: BatteryParams, soc: np.ndarray, temp_c, gain: float, scale: float, k: float) -> np.ndarray:
    """R0(SoC, T) / r0 by :func:`battery.r0_ohm_at` (THE formula) for these coefficients."""
    unit = dataclasses.replace(base, r0_ohm=1.0, r0_low_soc_gain=gain, r0_low_soc_scale=scale, r0_arrhenius_k=k)
    return np.asarray(bat.r0_ohm_at(unit, soc, temp_c), dtype=float) * np.ones(soc.shape)


def _solve_linear(base: BatteryParams, data: _Data, soc: np.ndarray, theta: np.ndarray) -> _Shape:
    """The OCV nodes, r0 and R1 that fit best for the outer parameters ``theta`` (normal equations: the
    node block is the same for every ``theta``, made once in :class:`_Data`)."""
    gain, scale, k, tau = (float(x) for x in theta)
    plog = data.log
    g = _r0_shape(base, soc, data.temperature_c, gain, scale, k)
    cols = np.stack([-g * plog.current_a, -_low_passed_current(plog.t_s, plog.current_a, tau)])  # (2, N)
    k_nodes = data.nodes_ah.size
    # R1's prior (the profile's): the data hold R1 only through the RC transients; its steady part,
    # R1 x the mean current, trades against an offset of the whole curve.
    w_r1 = NOISE_V / (R1_PRIOR_REL_SIGMA * max(base.rc_r1_ohm, 1e-4))
    ata = np.empty((k_nodes + 2, k_nodes + 2))
    ata[:k_nodes, :k_nodes] = data.node_gram
    cross = cols @ data.basis  # (2, K)
    ata[k_nodes:, :k_nodes], ata[:k_nodes, k_nodes:] = cross, cross.T
    ata[k_nodes:, k_nodes:] = cols @ cols.T
    ata[-1, -1] += w_r1 * w_r1
    atb = np.concatenate([data.node_rhs, cols @ plog.voltage_v])
    atb[-1] += w_r1 * w_r1 * base.rc_r1_ohm
    x = np.linalg.solve(ata, atb)
    fitted = data.basis @ x[:k_nodes] + x[k_nodes:] @ cols
    return _Shape(gain, scale, k, tau, x[:k_nodes], float(x[k_nodes]), float(x[k_nodes + 1]),
                  np.concatenate([fitted - plog.voltage_v, data.smooth @ x[:k_nodes], [w_r1 * (x[-1] - base.rc_r1_ohm)]]))


def _fit_shape(base: BatteryParams, data: _Data, soc: np.ndarray, start: _Shape | None) -> _Shape:
    """The outer least squares over (gain, scale, k, tau); k held at 0 without a temperature to learn it. Started
    at the published cells' shape (``battery_ekf.R0_PUBLISHED_*``: a gain > 0, at which the scale has a gradient)
    and the profile's RC time constant, else the typical pack's (``profile_new.RC_TIME_CONSTANT_S``)."""
    names = ("gain", "scale", "arrhenius_k", "tau_s")
    x0 = np.array([R0_PUBLISHED_LOW_SOC_GAIN, base.r0_low_soc_scale,
                   R0_PUBLISHED_ARRHENIUS_K if data.temperature_c is not None else 0.0,
                   base.rc_r1_ohm * base.rc_c1_f if base.rc_r1_ohm > 0 else RC_TIME_CONSTANT_S]) if start is None else \
        np.array([start.gain, start.scale, start.arrhenius_k, start.tau_s])
    free = [n != "arrhenius_k" or data.temperature_c is not None for n in names]
    lo = np.array([FIT_BOUNDS[n][0] for n in names])
    hi = np.array([FIT_BOUNDS[n][1] for n in names])
    x0 = np.minimum(np.maximum(x0, lo + 1e-9 * (hi - lo)), hi - 1e-9 * (hi - lo))
    idx = np.flatnonzero(free)

    def theta_of(z):
        th = x0.copy()
        th[idx] = z
        return th

    res = least_squares(lambda z: _solve_linear(base, data, soc, theta_of(z)).residual_v, x0[idx],
                        bounds=(lo[idx], hi[idx]), x_scale=(hi - lo)[idx] * 0.1, max_nfev=40)
    return _solve_linear(base, data, soc, theta_of(res.x))


# ------------------------------------------------------------------------------------------- the curve
def _soc_on_curve(base: BatteryParams, v_per_cell: float) -> float:
    soc_t, v_t = (np.asarray(a, dtype=float) for a in base.ocv_curve_v_per_cell)
    return float(np.interp(v_per_cell, v_t, soc_t))


def _check_low_enough(base: BatteryParams, plog: PackLog, drawn_ah: float, v_low: float) -> float:
    """The profile curve's SoC at the lowest rest voltage reached; raises :class:`NotLowEnough` above the bound."""
    s_low = _soc_on_curve(base, v_low)
    if s_low > MAX_UNSEEN_SOC:
        soc_t, v_t = base.ocv_curve_v_per_cell
        v_need = float(np.interp(MAX_UNSEEN_SOC, soc_t, v_t))
        raise NotLowEnough(
            f"{plog.source}: did not go low enough to learn the pack's curve: the rest voltage reached "
            f"{v_low:.3f} V/cell after {drawn_ah:.2f} Ah, SoC {s_low:.2f} by the profile's curve; a curve needs a "
            f"flight down to SoC {MAX_UNSEEN_SOC:.2f} ({v_need:.2f} V/cell at rest) or below")
    return s_low


def _check_span(plog: PackLog, start_soc: float, s_low: float) -> None:
    """ValueError when the log covers less than ``MIN_SPAN_SOC`` of the pack (start to its lowest point)."""
    if not start_soc - s_low >= MIN_SPAN_SOC:
        raise ValueError(f"{plog.source}: from SoC {start_soc:.2f} at the start to {s_low:.2f}: the log spans too "
                         f"little of the pack to learn its curve (at least {MIN_SPAN_SOC:.1f})")


def _curve_table(base: BatteryParams, shape: _Shape, nodes_ah: np.ndarray, q_ah: float, start_soc: float,
                 s_low: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The learned curve per cell on SoC 0..1: the log's OCV(q) between SoC ``s_low`` and the start,
    the profile's curve outside (joined at the start), non-decreasing."""
    cells = base.cells_series
    soc_t, v_t = (np.asarray(a, dtype=float) for a in base.ocv_curve_v_per_cell)
    seen = np.unique(np.concatenate([np.arange(0.0, 1.0 + 1e-9, CURVE_STEP_SOC), [s_low, start_soc]]))
    seen = seen[(seen >= s_low) & (seen <= start_soc)]
    q_of = (start_soc - seen) * q_ah / (start_soc - s_low)
    v_seen = np.interp(q_of, nodes_ah, shape.nodes_v) / cells
    below = soc_t < s_low
    above = soc_t > start_soc
    v_above = v_t[above] + (v_seen[-1] - float(np.interp(start_soc, soc_t, v_t)))
    soc = np.concatenate([soc_t[below], seen, soc_t[above]])
    v = np.maximum.accumulate(np.concatenate([v_t[below], v_seen, v_above]))
    soc[0], soc[-1] = 0.0, 1.0
    keep = np.concatenate([[True], np.diff(soc) > 1e-9])
    return tuple(float(x) for x in np.round(soc[keep], 6)), tuple(float(x) for x in np.round(v[keep], 4))


def _voltage_rmse_v(params: BatteryParams, plog: PackLog, soc: np.ndarray, temp_c) -> float:
    """RMSE of the terminal voltage of ``params`` driven by the measured current along ``soc``."""
    r0 = np.asarray(bat.r0_ohm_at(params, soc, temp_c), dtype=float)
    u = _low_passed_current(plog.t_s, plog.current_a, params.rc_r1_ohm * params.rc_c1_f) if params.rc_r1_ohm > 0 \
        else np.zeros(plog.n)
    v = bat.ocv_v(params, soc) - r0 * plog.current_a - params.rc_r1_ohm * u
    return float(np.sqrt(np.mean((plog.voltage_v - v) ** 2)))


def learn_pack_curve(profile: Profile, plog: PackLog, *, start_soc: float = 1.0) -> PackCurveFit:
    """The pack's curve, usable charge, R0 and its rise, RC pair from one discharge (module doc).
    Raises :class:`NotLowEnough` when the log did not go low enough, ``ValueError`` when it holds
    too little to fit (fewer samples than unknowns, no charge drawn)."""
    base = profile.battery
    data_log = plog.binned()
    temp = data_log.temperature_c
    known_t = temp[np.isfinite(temp)]
    learn_t = known_t.size > 0.5 * data_log.n and float(np.ptp(known_t)) >= MIN_TEMPERATURE_SPAN_C
    data = _Data.of(data_log, learn_t)
    drawn = float(data.q_ah[-1])
    if data_log.n < SAMPLES_PER_NODE * MIN_NODES or not drawn > 0:
        raise ValueError(f"{plog.source}: {data_log.n} samples with voltage and current, {drawn:.3f} Ah drawn: "
                         "too little to learn a curve from")
    _check_span(plog, start_soc, MAX_UNSEEN_SOC)  # a start this low can never span enough
    cap_ah, shape, s_low = base.capacity_ah, None, 0.0
    for _ in range(2):  # the SoC of the near-empty rise depends on Q, which the fitted curve's end gives
        shape = _fit_shape(base, data, start_soc - data.q_ah / cap_ah, shape)
        q_low = float(data.nodes_ah[-1 - END_NODES_DROPPED])
        v_low = float(shape.nodes_v[-1 - END_NODES_DROPPED]) / base.cells_series
        s_low = _check_low_enough(base, plog, drawn, v_low)
        _check_span(plog, start_soc, s_low)
        cap_ah = q_low / (start_soc - s_low)
    soc = start_soc - data.q_ah / cap_ah
    notes = [] if learn_t else [f"{plog.source}: R0's temperature dependence not learned (the log's temperature "
                                f"{'is unknown' if not known_t.size else f'spans {float(np.ptp(known_t)):.1f} degC'})"]
    r0_ref_ohm, k_out = _r0_at_reference(base, shape, known_t, learn_t)
    curve = _curve_table(base, shape, data.nodes_ah, q_low, start_soc, s_low)
    fit = PackCurveFit(
        ocv_soc=curve[0], ocv_v_per_cell=curve[1], capacity_ah=cap_ah, r0_ohm=r0_ref_ohm, r0_low_soc_gain=shape.gain,
        r0_low_soc_scale=shape.scale, r0_arrhenius_k=k_out,
        rc_r1_ohm=shape.r1_ohm, rc_tau_s=shape.tau_s, drawn_ah=drawn, lowest_v_per_cell=v_low, lowest_soc=s_low,
        voltage_rmse_before_v=_voltage_rmse_v(base, data_log, start_soc - data.q_ah / base.capacity_ah, data.temperature_c),
        voltage_rmse_after_v=math.nan, charge_nodes_ah=tuple(data.nodes_ah.tolist()),
        ocv_nodes_v_per_cell=tuple((shape.nodes_v / base.cells_series).tolist()), notes=tuple(notes))
    learned = fit.battery(base)
    temp_rmse = data.temperature_c if learn_t or not known_t.size else \
        np.where(np.isfinite(data_log.temperature_c), data_log.temperature_c, float(np.median(known_t)))
    return dataclasses.replace(fit, voltage_rmse_after_v=_voltage_rmse_v(learned, data_log, soc, temp_rmse))


def _r0_at_reference(base: BatteryParams, shape: _Shape, known_t: np.ndarray, learn_t: bool) -> tuple[float, float | None]:
    """R0 at the reference temperature and the Arrhenius temperature to write. Learned: the fit's. A log with a
    temperature that spans too little to learn k was fitted at its own temperature (k held at 0): that R0 is
    referred back to ``r0_reference_c`` with the k the filter assumes (the profile's, else
    ``R0_PRIOR_ARRHENIUS_K``), at the log's median temperature, and that k is written (so the cold is neither lost
    nor counted twice). No temperature at all: the fit's R0 as it is, k not learned (None)."""
    if learn_t:
        return shape.r0_ohm, shape.arrhenius_k
    if not known_t.size:
        return shape.r0_ohm, None
    k = float(r0_shape_params(base).r0_arrhenius_k)
    t_log_k = float(np.median(known_t)) + KELVIN_AT_0_C
    factor = math.exp(k * (1.0 / t_log_k - 1.0 / (base.r0_reference_c + KELVIN_AT_0_C)))
    return shape.r0_ohm / factor, k
