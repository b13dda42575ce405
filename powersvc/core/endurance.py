"""Flight time from a power demand: the ideal energy bound and the battery-model simulation.

* :func:`flight_time_ideal_s`: usable rated energy / power (seed 001: 22.2 Wh / 137.46 W =
  9.69 min = 581 s). No sag, no cutoff, no reserve effects beyond the reserve charge.
* :func:`simulate_to_cutoff`: the equivalent circuit of :mod:`powersvc.core.battery` stepped at
  the demanded power until the terminal voltage reaches the cutoff, the charge reaches the
  reserve, or the pack cannot deliver the power. Vectorised over a batch (packs, powers, initial
  states): one numpy step per time step for the whole batch, stopping when every member is done.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.signal import lfilter  # the RC pair's linear recurrence along a block, in C

from . import battery as bat
from .effects import EffectConfig
from .literature import get_model
from .profile import BatteryParams, Profile
from .units import S_PER_H

#: Default simulation horizon: no battery multirotor flies 24 h; members still flying then end
#: with reason "max_time" (a bound, not an estimate).
DEFAULT_MAX_S = 24.0 * 3600.0

REASONS = ("running", "cutoff_voltage", "reserve", "brownout", "max_time", "unknown_power")
_RUNNING, _CUTOFF, _RESERVE, _BROWNOUT, _MAX_TIME, _UNKNOWN = range(len(REASONS))


@dataclass(frozen=True)
class EnduranceResult:
    """Result of :func:`simulate_to_cutoff`; scalars for a scalar problem, else arrays of the batch shape.

    ``reason`` is one of "cutoff_voltage", "reserve", "brownout" (power above the pack's maximum),
    "max_time" (still flying at ``max_s``), "unknown_power" (NaN demand: time is NaN).
    Traces have the step index first: (n_steps, *batch_shape); members that are done hold NaN.
    """

    time_s: Any
    reason: Any
    energy_wh: Any
    charge_ah: Any
    final_state: bat.BatteryState
    trace_t_s: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    trace_voltage_v: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    trace_current_a: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    trace_soc: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    trace_power_w: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    #: :func:`simulate_piecewise_to_cutoff`: terminal voltage at the first block's steps (B, steps),
    #: NaN for members done before it; a warm start for a similar problem.
    block_voltage_v: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))


def flight_time_ideal_s(battery: BatteryParams, power_w):
    """Usable rated energy (capacity above the reserve x nominal voltage) / power [s].

    Non-positive or NaN power gives NaN (no finite endurance can be claimed from it).
    """
    p = np.asarray(power_w, dtype=float)
    e_j = np.asarray(battery.usable_energy_wh, dtype=float) * S_PER_H
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(p > 0, e_j / p, np.nan)
    return float(out) if out.ndim == 0 else out


def simulate_to_cutoff(
    params: BatteryParams,
    power_w: float | np.ndarray | Callable[[float, bat.BatteryState], Any],
    dt_s: float = 0.5,
    *,
    effects: EffectConfig | None = None,
    state: bat.BatteryState | None = None,
    max_s: float = DEFAULT_MAX_S,
    record_trace: bool = True,
    peak_power_w: float | np.ndarray | Callable[[float, bat.BatteryState], Any] | None = None,
) -> EnduranceResult:
    """Step the pack at ``power_w`` (constant, array, or ``f(t_s, state) -> power``) until done.

    ``peak_power_w`` (same forms; default: ``power_w``): the sustained peaks of a manoeuvre that
    averages ``power_w`` (a climb inside a survey). Charge and energy follow the mean; the cutoff
    and brownout are checked at the peak — the voltage under the peak's current, with the RC state
    of the mean (peaks of seconds are short against the RC time constant) — as an autopilot's
    filtered voltage crosses the cutoff in the first climb that pulls it there.

    Crossing times of the cutoff voltage and of the reserve are interpolated linearly inside the
    step in which they happen (energy and charge too), so the result converges at O(dt).
    """
    if not dt_s > 0 or not math.isfinite(dt_s):
        raise ValueError(f"dt_s must be a positive finite number, got {dt_s}")
    st = bat.initial_state(params) if state is None else state
    fn = power_w if callable(power_w) else None
    p_const = None if fn is not None else np.asarray(power_w, dtype=float)
    peak_fn = peak_power_w if callable(peak_power_w) else None
    peak_const = None if (peak_fn is not None or peak_power_w is None) else np.asarray(peak_power_w, dtype=float)

    r0, r1, c1, rc_on = bat.effective_circuit(params, effects)
    cap = np.asarray(params.capacity_ah, dtype=float)
    v_cut = np.asarray(params.cutoff_voltage_v, dtype=float)
    reserve = np.asarray(params.reserve_ah, dtype=float)
    r1 = np.asarray(r1, dtype=float)
    decay = bat.rc_decay(r1, c1, dt_s) if rc_on else np.asarray(0.0)

    shapes = [np.shape(st.soc), np.shape(cap), np.shape(r0), np.shape(v_cut), np.shape(reserve), np.shape(r1)]
    if p_const is not None:
        shapes.append(p_const.shape)
    else:
        shapes.append(np.shape(fn(0.0, st)))
    shape = np.broadcast_shapes(*shapes)
    # Work on at least 1-d arrays (boolean-mask assignment); results are reshaped at the end.
    ishape = shape if shape else (1,)

    def full(x):
        return np.broadcast_to(np.asarray(x, dtype=float), ishape).copy()

    soc, v_rc = full(st.soc), full(st.v_rc_v if rc_on else 0.0)
    q, e = full(st.consumed_ah), full(st.consumed_wh)
    cap, v_cut, reserve, r0 = full(cap), full(v_cut), full(reserve), full(r0)
    time_s = np.full(ishape, np.nan)
    reason = np.zeros(ishape, dtype=np.int8)
    active = np.ones(ishape, dtype=bool)
    v_prev = np.full(ishape, np.nan)
    dq_prev = np.zeros(ishape)
    de_prev = np.zeros(ishape)

    # Already at or below the reserve at the start.
    at_res = soc * cap <= reserve + bat.CHARGE_TOLERANCE_AH
    reason[at_res] = _RESERVE
    time_s[at_res] = 0.0
    active &= ~at_res

    tr_t, tr_v, tr_i, tr_soc, tr_p = [], [], [], [], []
    n_steps = int(math.ceil(max_s / dt_s))
    t = 0.0
    for _k in range(n_steps):
        if not active.any():
            break
        p = p_const if fn is None else np.asarray(fn(t, bat.BatteryState(soc, v_rc, q, e)), dtype=float)
        p = np.broadcast_to(p, ishape)
        ocv = bat.ocv_v(params, soc)
        current, voltage, feasible = bat.solve_current(ocv, v_rc, r0, p)
        if peak_power_w is None:
            v_check, feasible_check = voltage, feasible
        else:
            pk = peak_const if peak_fn is None else np.asarray(peak_fn(t, bat.BatteryState(soc, v_rc, q, e)), dtype=float)
            pk = np.maximum(np.broadcast_to(pk, ishape), p)  # a peak is never below the mean
            _, v_check, feasible_check = bat.solve_current(ocv, v_rc, r0, pk)
            feasible_check = feasible_check & feasible

        unknown = active & np.isnan(p)
        brown = active & ~feasible_check
        cut = active & ~brown & ~unknown & (v_check <= v_cut)
        if unknown.any():
            reason[unknown] = _UNKNOWN
            active &= ~unknown
        if brown.any():
            reason[brown] = _BROWNOUT
            time_s[brown] = t
            active &= ~brown
        if cut.any():
            # Linear interpolation between the previous sample (above cutoff) and this one.
            with np.errstate(divide="ignore", invalid="ignore"):
                frac = np.where(np.isfinite(v_prev) & (v_prev > v_check), (v_prev - v_cut) / (v_prev - v_check), 1.0)
            frac = np.clip(frac, 0.0, 1.0)
            back = (1.0 - frac) * (t > 0)
            time_s[cut] = (t - back * dt_s)[cut]
            q[cut] = (q - back * dq_prev)[cut]
            e[cut] = (e - back * de_prev)[cut]
            reason[cut] = _CUTOFF
            active &= ~cut
        if record_trace:
            tr_t.append(t)
            tr_v.append(np.where(active, voltage, np.nan))
            tr_i.append(np.where(active, current, np.nan))
            tr_soc.append(np.where(active, soc, np.nan))
            tr_p.append(np.where(active, p, np.nan))

        dq = np.where(active, current * dt_s / S_PER_H, 0.0)
        de = np.where(active, voltage * current * dt_s / S_PER_H, 0.0)
        soc_new = soc - dq / cap
        rem_old, rem_new = soc * cap, soc_new * cap
        res = active & (rem_new <= reserve + bat.CHARGE_TOLERANCE_AH)
        if res.any():
            with np.errstate(divide="ignore", invalid="ignore"):
                frac = np.clip(np.where(rem_old > rem_new, (rem_old - reserve) / (rem_old - rem_new), 1.0), 0.0, 1.0)
            time_s[res] = (t + frac * dt_s)[res]
            reason[res] = _RESERVE
            dq = np.where(res, frac * dq, dq)
            de = np.where(res, frac * de, de)
            soc_new = np.where(res, soc - dq / cap, soc_new)
            active &= ~res
            moved = active | res
        else:
            moved = active
        if rc_on:
            v_rc = np.where(moved, v_rc * decay + r1 * current * (1.0 - decay), v_rc)
        soc = np.where(moved, soc_new, soc)
        q = q + dq
        e = e + de
        v_prev, dq_prev, de_prev = v_check, dq, de
        t += dt_s

    still = active
    reason[still] = _MAX_TIME
    time_s[still] = t

    def out(x):
        x = np.reshape(x, shape)
        return x.item() if x.ndim == 0 else x

    names = np.asarray(np.array(REASONS, dtype=object)[reason].reshape(shape), dtype=object)
    final = bat.BatteryState(out(soc), out(v_rc), out(q), out(e))

    return EnduranceResult(
        time_s=out(time_s),
        reason=str(names.item()) if names.ndim == 0 else names,
        energy_wh=out(e),
        charge_ah=out(q),
        final_state=final,
        trace_t_s=np.asarray(tr_t),
        trace_voltage_v=np.asarray(tr_v).reshape((-1,) + shape),
        trace_current_a=np.asarray(tr_i).reshape((-1,) + shape),
        trace_soc=np.asarray(tr_soc).reshape((-1,) + shape),
        trace_power_w=np.asarray(tr_p).reshape((-1,) + shape),
    )


#: Steps solved together by :func:`simulate_piecewise_to_cutoff` (one block of the time grid; members
#: still flying at its end continue in the next). The predictor aims at ~100 steps per run, so one
#: block usually holds every member's cutoff.
BLOCK_STEPS = 128
#: Fixed-point iteration of a block stops when no current moves by more than this fraction of itself
#: (plus ``BLOCK_CURRENT_ATOL_A``): the time to cutoff then carries a relative error of the same order,
#: 0.02 s in a 30 min flight, far below anything reported (and below MAVLink's 10 mA current resolution).
#: Largest block length in RC time constants (h kb / tau) for which the block solver's RC pair uses the
#: scaled cumulative sum: its terms reach exp(this) x R1 x current, far inside the float range (1e308).
RC_SCALED_MAX_EXPONENT = 300.0
BLOCK_CURRENT_RTOL = 1e-5
BLOCK_CURRENT_ATOL_A = 1e-9
#: Bound on the iterations of one block. Iteration m is exact for the first m steps (the system is
#: causal), so a block's step count of iterations always converges; in practice 3-6 do.
BLOCK_MAX_ITERS = BLOCK_STEPS + 1


def _cumsum_before(a: np.ndarray) -> np.ndarray:
    """Sum of the steps before each step, along axis 1 (a step's own NaN does not reach its start)."""
    out = np.zeros_like(a)
    np.cumsum(a[:, :-1], axis=1, out=out[:, 1:])
    return out


#: Regula-falsi (Illinois) iterations that place the cutoff inside its step: the voltage along a
#: step is nearly linear (one or two OCV table segments). Measured against 8 iterations: on the
#: solver tests' random packs 3 place it within 1e-4 s; on the live benchmark's predictions (60 s
#: steps, far sigma members with an inflated k_p) within 1.5 s at the p05/p95 members, exact at p50.
CROSSING_ITERS = 3


def _current(emf_v, r0_ohm, power_w):
    """The current that delivers ``power_w`` from E = ``emf_v`` through R0 where the demand is feasible
    (:func:`battery.root_current_a`; the block solver's ``errstate`` holds, infeasible points are found
    afterwards with :func:`battery.solve_current`)."""
    return bat.root_current_a(emf_v, emf_v * emf_v - 4.0 * r0_ohm * power_w, power_w)


def _margin_v(params: BatteryParams, soc, v_rc, r0, power_w, v_cut) -> np.ndarray:
    """Terminal voltage under ``power_w`` minus the cutoff [V] (:func:`battery.solve_current`'s voltage);
    -1 where the pack cannot deliver the demand (below the cutoff too); NaN where the demand or the
    state is unknown (as solve_current's NaN voltage: unknown is not at the cutoff). The only quantity
    the cutoff search needs, in a third of the operations of the full solve."""
    e = bat.ocv_v(params, soc) - v_rc
    disc = e * e - 4.0 * r0 * power_w  # NaN exactly where the state, R0 or the demand is NaN
    v = e - r0 * bat.root_current_a(e, disc, power_w)
    return np.where((disc >= 0.0) & (e > 0.0), v - v_cut, np.where(np.isnan(disc), np.nan, -1.0))


def _crossing_in_step(params: BatteryParams, soc_a, soc_b, vrc_a, vrc_b, r0, power_w, v_cut, f_a, f_b) -> np.ndarray:
    """Fraction of a step at which the terminal voltage under ``power_w`` reaches ``v_cut``, with the
    state moving linearly from (``soc_a``, ``vrc_a``) to (``soc_b``, ``vrc_b``) over the step.

    The OCV table is piecewise linear in SoC, so near the end of the discharge the voltage bends at
    every breakpoint: an interpolation in time between grid points misplaces the crossing by an
    error of the order of the step, whatever the scheme's order; here the voltage is the model's at
    every trial point. Where the voltage is still above the cutoff at the step's end (the demand
    changes there), the crossing is the step's end (1); where it is already below at the start, the
    start (0). ``f_a``/``f_b``: :func:`_margin_v` at the step's start and end under ``power_w``
    (already known to the caller)."""
    lo, hi = np.zeros_like(soc_a), np.ones_like(soc_a)
    f_lo, f_hi = f_a, f_b
    done = f_hi > 0
    side = np.zeros(soc_a.shape, dtype=np.int8)
    for _ in range(CROSSING_ITERS):
        x = np.where(f_lo > f_hi, (lo * f_hi - hi * f_lo) / (f_hi - f_lo), 0.5 * (lo + hi))
        x = np.minimum(np.maximum(x, lo), hi)  # (np.clip's wrapper costs more than the clamp here)
        fx = _margin_v(params, soc_a + x * (soc_b - soc_a), vrc_a + x * (vrc_b - vrc_a), r0, power_w, v_cut)
        up = fx > 0  # still above: the crossing is later
        # Illinois: halve the retained end's value when the same end is kept twice (no stalling).
        f_hi = np.where(up & (side == 1), 0.5 * f_hi, f_hi)
        f_lo = np.where(~up & (side == -1), 0.5 * f_lo, f_lo)
        lo, f_lo = np.where(up, x, lo), np.where(up, fx, f_lo)
        hi, f_hi = np.where(up, hi, x), np.where(up, f_hi, fx)
        side = np.where(up, 1, -1).astype(np.int8)
    x = np.where(f_lo > f_hi, (lo * f_hi - hi * f_lo) / (f_hi - f_lo), 0.5 * (lo + hi))
    # Already at or below the cutoff at the start under this demand (it steps up inside the step):
    # the crossing is the step's start (early by less than a step, on the safe side).
    return np.where(done, 1.0, np.where(f_a > 0, np.minimum(np.maximum(x, 0.0), 1.0), 0.0))


def _step_power(breaks: np.ndarray, power_w: np.ndarray, peak_w: np.ndarray, t_k: np.ndarray, dt_s: float):
    """Per step [t_k, t_k + dt): the mean demand, and the peak of the leg in force at the step's start
    and just before its end (the instants at which the cutoff is checked); (B, K) each.

    ``breaks`` (B, L) ascending per row (inf-padded). The mean is the energy of the piecewise-constant
    demand between the step's edges / dt: the energy to an edge is that of the legs completed before
    it plus the part of the leg in force (a NaN leg makes the energy unknown from its start on).
    """
    b, n_brk = breaks.shape
    kb = t_k.size
    if n_brk == 0:  # one leg: the same demand in every step
        shape = (b, kb)
        return (np.broadcast_to(power_w[:, :1], shape), np.broadcast_to(peak_w[:, :1], shape),
                np.broadcast_to(peak_w[:, :1], shape))
    edges = np.append(t_k, t_k[-1] + dt_s)  # (K + 1,)
    starts = np.concatenate([np.zeros((b, 1)), breaks], axis=1)  # (B, L + 1) leg start times
    with np.errstate(invalid="ignore"):  # inf - inf of padded breaks: zero-length legs, no energy
        dur = np.concatenate([breaks, np.full((b, 1), np.inf)], axis=1) - starts
    # Leg in force at each edge = breaks at or before it; just before the next edge = breaks before
    # it. Counted for all rows by one sorted search: each break's edge index, offset per row so that
    # the rows follow each other in one ascending array.
    span = kb + 2
    rows = np.arange(b)[:, None]
    off = rows * span
    q = np.arange(kb + 1)[None, :] + off
    first_at_or_after = (np.searchsorted(edges, breaks, side="left") + off).ravel()
    first_after = (np.searchsorted(edges, breaks, side="right") + off).ravel()
    at = np.searchsorted(first_at_or_after, q, side="right") - rows * n_brk  # (B, K + 1)
    before_end = np.searchsorted(first_after, q[:, 1:], side="right") - rows * n_brk  # (B, K)
    with np.errstate(invalid="ignore"):  # 0 x inf of a zero demand on the open last leg
        leg_e = np.where(dur > 0, power_w * dur, 0.0)
    done = np.zeros((b, n_brk + 1))
    np.cumsum(leg_e[:, :-1], axis=1, out=done[:, 1:])  # energy of the legs before each leg
    into = edges[None, :] - starts[rows, at]
    energy = done[rows, at] + np.where(into > 0, power_w[rows, at] * into, 0.0)
    mean = (energy[:, 1:] - energy[:, :-1]) / dt_s
    return mean, peak_w[rows, at[:, :-1]], peak_w[rows, before_end]


#: Fixed-point iterations of the sub-step that carries a member's state from a step's start (or a
#: leg's start inside it) to a leg break under that leg's demand (the currents at its two ends).
#: Measured on the solver tests' random packs and the live benchmark's predictions: 2 put the
#: cutoff within 0.013 s of a 6-iteration sub-step (3: 0.0002 s, 1: 0.8 s); on steps grown to 640 s
#: (later blocks) within 0.2 s, far below the error of such a step itself.
SUBSTEP_ITERS = 2


def _trapezoid_events(params, live, rows, t_k, h, kb, kv, kr, unknown, brown, cut, feas_chk, v_chk, p_chk, p_chk_end,
                      v_end, feas_end, breaks, peaks, soc_k, soc_after, vrc_k, vrc_after, dq, de, q_k, e_k, rem_old, rem_new,
                      r0, v_cut, reserve, cap, time_s, q, e, soc, v_rc, reason, rc, means) -> np.ndarray:
    """Ends of the members of one block for the second-order scheme; writes the ended members'
    results into ``time_s``/``q``/``e``/``soc``/``v_rc``/``reason``, returns which ended.

    Each member's end is the earliest of four candidates, each placed at its time:
    a voltage event at a step's start (its demand steps up there, a NaN demand, a brownout);
    the voltage crossing the cutoff inside a step, seen at the step's end; the voltage crossing it
    before a leg break inside a step, under the ending leg's peak (a demand that steps down at the
    break lets the voltage recover by the step's end, so the end check alone misses it); the reserve
    inside a step. A crossing is placed from the model's voltage along the step (state interpolated
    linearly within the step).
    """
    n = live.size
    inf = np.full(n, np.inf)
    vcut_l = v_cut[live]
    step_t = t_k[np.minimum(kv, kb - 1)]
    t_start = np.where(kv < kb, step_t, np.inf)

    def crossing(r, k, ta, tb, p):
        """Crossing time under demand ``p`` in step k between fractions ta < tb (or ta if already below)."""
        sa = soc_k[r, k] + ta * (soc_after[r, k] - soc_k[r, k])
        sb = soc_k[r, k] + tb * (soc_after[r, k] - soc_k[r, k])
        va_rc = vrc_k[r, k] + ta * (vrc_after[r, k] - vrc_k[r, k])
        vb_rc = vrc_k[r, k] + tb * (vrc_after[r, k] - vrc_k[r, k])
        g = live[r]
        x = _crossing_in_step(params, sa, sb, va_rc, vb_rc, r0[g], p, v_cut[g],
                              _margin_v(params, sa, va_rc, r0[g], p, v_cut[g]),
                              _margin_v(params, sb, vb_rc, r0[g], p, v_cut[g]))
        return ta + x * (tb - ta)

    def substep(r, k, ta, tb, p_mean, sa=None, va_rc=None):
        """State at fraction tb of step k, drawing ``p_mean`` from fraction ta (state there given, or
        interpolated): one trapezoidal sub-step, its end current iterated (the scheme of the steps)."""
        g = live[r]
        if sa is None:
            sa = soc_k[r, k] + ta * (soc_after[r, k] - soc_k[r, k])
            va_rc = vrc_k[r, k] + ta * (vrc_after[r, k] - vrc_k[r, k])
        dt = (tb - ta) * h
        decay, c_start, c_end, r1 = rc(dt)
        i_a = _current(bat.ocv_v(params, sa) - va_rc, r0[g], p_mean)
        i_b = i_a
        for _ in range(SUBSTEP_ITERS):
            sb = sa - 0.5 * (i_a + i_b) * dt / S_PER_H / cap[g]
            vb_rc = decay * va_rc + r1 * (c_start * i_a + c_end * i_b)
            i_b = _current(bat.ocv_v(params, sb) - vb_rc, r0[g], p_mean)
        return sa, va_rc, sb, vb_rc

    # Inside a step, seen at its end (under the peak of the leg in force just before the end:
    # ``v_end``, ``feas_end``).

    def margin(v, ok, r, k):
        """The checks' margins above the cutoff at steps (r, k) (-1 where infeasible or unknown, as
        _margin_v gives them)."""
        v = v[r, k]
        return np.where(ok[r, k] & np.isfinite(v), v - vcut_l[r], -1.0)

    inside = ~(unknown | brown | cut) & ((v_end <= vcut_l[:, None]) | ~feas_end)
    ke = np.where(inside.any(axis=1), inside.argmax(axis=1), kb)
    t_inside, f_inside = inf.copy(), np.zeros(n)
    m = ke < kb
    if m.any():
        r, k = rows[m], ke[m]
        pe = p_chk_end[r, k]
        # The step's own start and end voltages where one demand holds over it (already solved).
        same = pe == p_chk[r, k]
        f = np.zeros(r.size)
        if same.any():
            rs, ks = r[same], k[same]
            g = live[rs]
            f[same] = _crossing_in_step(params, soc_k[rs, ks], soc_after[rs, ks], vrc_k[rs, ks], vrc_after[rs, ks],
                                        r0[g], pe[same], v_cut[g], margin(v_chk, feas_chk, rs, ks),
                                        margin(v_end, feas_end, rs, ks))
        if (~same).any():
            f[~same] = crossing(r[~same], k[~same], np.zeros((~same).sum()), np.ones((~same).sum()), pe[~same])
        if breaks.shape[1]:
            # The leg in force at the end may start inside the step: the crossing is at or after its
            # start, from the state there (a sub-step under the step's first leg) to the step's end.
            starts = np.concatenate([np.zeros((n, 1)), breaks], axis=1)
            leg_end = (breaks[r] < (t_k[k] + h)[:, None]).sum(axis=1)
            leg_start = (breaks[r] <= t_k[k][:, None]).sum(axis=1)
            o = leg_end != leg_start
            if o.any():
                ro, ko = r[o], k[o]
                t0 = np.minimum(np.maximum((starts[ro, leg_end[o]] - t_k[ko]) / h, 0.0), 1.0)
                _, _, s0, v0 = substep(ro, ko, np.zeros(ro.size), t0, means[ro, leg_start[o]])
                g = live[ro]
                x = _crossing_in_step(params, s0, soc_after[ro, ko], v0, vrc_after[ro, ko], r0[g], pe[o], v_cut[g],
                                      _margin_v(params, s0, v0, r0[g], pe[o], v_cut[g]), margin(v_end, feas_end, ro, ko))
                f[o] = t0 + x * (1.0 - t0)
        f_inside[m] = f
        t_inside[m] = t_k[k] + f * h
    # Before each leg break inside the block's steps, under the ending leg's peak: the state at the
    # break from a sub-step under that leg's demand (a step's own end state mixes in the next leg).
    t_break, k_break, f_break = inf.copy(), np.zeros(n, dtype=int), np.zeros(n)
    if breaks.shape[1]:
        kj = np.floor((breaks - t_k[0]) / h)
        ok = np.isfinite(breaks) & (kj >= 0) & (kj < kb)
        r, j = np.nonzero(ok)
        if r.size:
            k = kj[r, j].astype(int)
            tb = (breaks[r, j] - t_k[k]) / h
            keep = tb > 0  # a break on a step start is the previous step's end check
            r, j, k, tb = r[keep], j[keep], k[keep], tb[keep]
            p = peaks[r, j]
            leg_start = np.where(j > 0, breaks[r, np.maximum(j - 1, 0)], 0.0)
            ta = np.minimum(np.maximum((leg_start - t_k[k]) / h, 0.0), tb)
            sa, va_rc, sb, vb_rc = substep(r, k, ta, tb, means[r, j])
            fb = _margin_v(params, sb, vb_rc, r0[live[r]], p, vcut_l[r])
            hit = np.isfinite(p) & (fb <= 0)
            if hit.any():
                r, k, ta, tb, p = r[hit], k[hit], ta[hit], tb[hit], p[hit]
                sa, va_rc, sb, vb_rc, fb = sa[hit], va_rc[hit], sb[hit], vb_rc[hit], fb[hit]
                g = live[r]
                x = _crossing_in_step(params, sa, sb, va_rc, vb_rc, r0[g], p, v_cut[g],
                                      _margin_v(params, sa, va_rc, r0[g], p, v_cut[g]), fb)
                fr = ta + x * (tb - ta)
                tt = t_k[k] + fr * h
                # The earliest break crossing of each member.
                order = np.argsort(-tt, kind="stable")
                t_break[r[order]], k_break[r[order]], f_break[r[order]] = tt[order], k[order], fr[order]
    # The reserve inside step kr.
    t_res, f_res = inf.copy(), np.zeros(n)
    m = kr < kb
    if m.any():
        r, k = rows[m], kr[m]
        ro, rn = rem_old[r, k], rem_new[r, k]
        with np.errstate(divide="ignore", invalid="ignore"):
            f_res[m] = np.minimum(np.maximum(np.where(ro > rn, (ro - reserve[live[r]]) / (ro - rn), 1.0), 0.0), 1.0)
        t_res[m] = t_k[k] + f_res[m] * h

    cand = np.concatenate([t_start, t_inside, t_break, t_res]).reshape(4, n)
    kind = np.argmin(cand, axis=0)  # ties: the earlier kind (a start event is checked first)
    done = np.isfinite(cand.min(axis=0))
    # Start events: at the step's start, the state there.
    ev = done & (kind == 0)
    if ev.any():
        r, k = rows[ev], kv[ev]
        g = live[ev]
        is_brown, is_unknown = brown[r, k], unknown[r, k]
        time_s[g] = np.where(is_unknown, np.nan, t_k[k])
        q[g], e[g] = q_k[r, k], e_k[r, k]
        reason[g] = np.where(is_unknown, _UNKNOWN, np.where(is_brown, _BROWNOUT, _CUTOFF))
        soc[g], v_rc[g] = soc_k[r, k], vrc_k[r, k]
    # Crossings inside a step and the reserve: at the fraction of their step.
    for kk, k_of, f_of, why in ((1, ke, f_inside, _CUTOFF), (2, k_break, f_break, _CUTOFF), (3, kr, f_res, _RESERVE)):
        ev = done & (kind == kk)
        if not ev.any():
            continue
        r, k, f = rows[ev], k_of[ev], f_of[ev]
        g = live[ev]
        time_s[g] = t_k[k] + f * h
        q[g] = q_k[r, k] + f * dq[r, k]
        e[g] = e_k[r, k] + f * de[r, k]
        soc[g] = soc_k[r, k] + f * (soc_after[r, k] - soc_k[r, k])
        v_rc[g] = vrc_k[r, k] + f * (vrc_after[r, k] - vrc_k[r, k])
        reason[g] = why
    return done


def simulate_piecewise_to_cutoff(
    params: BatteryParams,
    breaks_s: np.ndarray,
    power_w: np.ndarray,
    dt_s: float,
    *,
    peak_power_w: np.ndarray | None = None,
    state: bat.BatteryState | None = None,
    effects: EffectConfig | None = None,
    max_s: float = DEFAULT_MAX_S,
    voltage_guess_v: np.ndarray | None = None,
    scheme: str = "zoh",
    block_steps: int = BLOCK_STEPS,
    block_growth: float = 1.0,
    current_rtol: float = BLOCK_CURRENT_RTOL,
) -> EnduranceResult:
    """:func:`simulate_to_cutoff` for a batch of piecewise-constant demands, solved a block of steps at once.

    ``voltage_guess_v`` (B, k): a first guess of the terminal voltage at the first block's steps
    (e.g. the solution of a similar problem, ``block_voltage_v`` of its result), from which the
    first currents are demand / voltage: only the number of iterations depends on it, not the
    result. Missing or non-finite entries start from the current of the initial state. (A voltage,
    not a current: it changes little when the demand of the similar problem differs.)

    ``scheme``: "zoh" holds the current of a step's start over the step (the model of
    :func:`simulate_to_cutoff` and :func:`battery.step`, first order in ``dt``); "trapezoid" draws
    the mean of the currents at the step's start and end (the same demand at both) and integrates
    the RC pair exactly for a current varying linearly over the step: second order, so a few tens of
    steps give what the zero-order hold needs hundreds for. Both converge to the same solution as
    ``dt`` -> 0; the end of the flight is found on the grid of step starts in both.

    ``block_growth`` (trapezoid only): each block's step is this factor longer than the previous
    block's, so members flying far beyond the first block (a band's far side) reach their end or the
    horizon in a few blocks instead of many.

    ``current_rtol``: the fixed-point iteration of a block stops when no current before a member's end
    moves by more than this fraction (default ``BLOCK_CURRENT_RTOL``). The error left is about the
    contraction factor (~0.15) times the last move, so the times carry a far smaller relative error.

    Member ``b`` draws ``power_w[b, j]`` while ``t < breaks_s[b, j]`` (the first such ``j``; pad
    ``breaks_s`` with ``inf``) and ``power_w[b, -1]`` after the last break; ``peak_power_w`` (same
    shape) is the sustained peak checked for the cutoff. ``breaks_s``: (B, L); ``power_w``: (B, L + 1).
    The battery fields of ``params`` and of ``state`` may be scalars or (B,) arrays; the RC pair
    (R1, C1) must be one scalar pair.

    Same discrete model, same step rule, same crossing interpolation and the same results (to
    ``BLOCK_CURRENT_RTOL``) as :func:`simulate_to_cutoff` with the equivalent power function, but
    instead of one numpy step per time step it solves ``block_steps`` steps together: the currents
    of the block are iterated to their fixed point (state along the block from the currents by a
    cumulative sum for the charge and a first-order linear filter for the RC pair, then the
    currents from the state by :func:`battery.solve_current`). Each iteration makes one more step
    exact and shrinks the error of the later ones by the factor
    (fraction of the charge drawn in the block) x (dOCV/dSoC) / (terminal voltage), ~0.2 for a whole
    discharge, so 6-10 iterations reach ``BLOCK_CURRENT_RTOL``.
    """
    if not dt_s > 0 or not math.isfinite(dt_s):
        raise ValueError(f"dt_s must be a positive finite number, got {dt_s}")
    breaks = np.asarray(breaks_s, dtype=float)
    pw = np.asarray(power_w, dtype=float)
    if breaks.ndim != 2 or pw.shape != (breaks.shape[0], breaks.shape[1] + 1):
        raise ValueError(f"breaks_s must be (B, L) and power_w (B, L + 1), got {breaks.shape} and {pw.shape}")
    pk = pw if peak_power_w is None else np.maximum(np.asarray(peak_power_w, dtype=float), pw)  # a peak >= the mean
    if pk.shape != pw.shape:
        raise ValueError(f"peak_power_w must have the shape of power_w {pw.shape}, got {pk.shape}")
    nb = pw.shape[0]
    st = bat.initial_state(params) if state is None else state
    r0, r1, c1, rc_on = bat.effective_circuit(params, effects)
    if np.ndim(r1) or np.ndim(c1):
        raise ValueError("simulate_piecewise_to_cutoff needs one scalar RC pair (R1, C1) for the batch")
    r1 = float(r1) if rc_on else 0.0
    tau_rc = r1 * float(c1) if r1 > 0 else 0.0
    if scheme not in ("zoh", "trapezoid"):
        raise ValueError(f"scheme must be 'zoh' or 'trapezoid', got {scheme!r}")
    if not (block_growth >= 1.0 and (scheme == "trapezoid" or block_growth == 1.0)):
        raise ValueError(f"block_growth must be >= 1 (and 1 for 'zoh'), got {block_growth}")
    w_start, w_end = (1.0, 0.0) if scheme == "zoh" else (0.5, 0.5)

    def rc_substep(dt):
        """``coefficients`` of the trapezoid for an array of sub-step lengths, and R1."""
        dt = np.asarray(dt, dtype=float)
        if not rc_on or tau_rc <= 0:
            z = np.zeros_like(dt)
            return z, z, z, 0.0
        decay = np.exp(-dt / tau_rc)
        with np.errstate(divide="ignore", invalid="ignore"):
            lag = np.where(dt > 0, tau_rc * (1.0 - decay) / dt, 1.0)
        return decay, lag - decay, 1.0 - lag, r1

    def coefficients(h: float) -> tuple[float, float, float]:
        """RC decay over a step of ``h`` and the weights of the start/end currents in V_rc's update."""
        decay = float(bat.rc_decay(r1, c1, h)) if rc_on else 0.0
        if scheme == "zoh":
            return decay, 1.0 - decay, 0.0
        # V_rc after a step whose current goes linearly from I_a to I_b (exact solution of
        # dV/dt = (R1 I - V) / tau): a V + R1 (c_start I_a + c_end I_b), tau = R1 C1.
        lag = tau_rc * (1.0 - decay) / h
        return decay, lag - decay, 1.0 - lag

    trap = w_end > 0

    def full(x):
        a = np.asarray(x, dtype=float)
        return a.copy() if a.shape == (nb,) else np.full(nb, a)  # np.full broadcasts a 0-d or (1,) value

    soc, v_rc = full(st.soc), full(st.v_rc_v if rc_on else 0.0)
    q, e = full(st.consumed_ah), full(st.consumed_wh)
    cap, v_cut, reserve, r0 = (full(x) for x in (params.capacity_ah, params.cutoff_voltage_v, params.reserve_ah, r0))
    time_s = np.full(nb, np.nan)
    reason = np.zeros(nb, dtype=np.int8)
    v_prev = np.full(nb, np.nan)
    dq_prev = np.zeros(nb)
    de_prev = np.zeros(nb)

    at_res = soc * cap <= reserve + bat.CHARGE_TOLERANCE_AH
    reason[at_res] = _RESERVE
    time_s[at_res] = 0.0
    live = np.flatnonzero(~at_res)
    first_block = np.zeros((nb, 0))
    n_left = int(math.ceil(max_s / dt_s))  # steps of dt_s to the horizon
    t0 = 0.0
    h = dt_s
    k0 = 0
    # Steps after a member's end (a demand it cannot meet: infinite or NaN currents) feed only later
    # steps of that member, which are discarded: their floating-point warnings mean nothing.
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        while live.size and n_left > 0:
            kb = min(block_steps, n_left)
            t_k = t0 + np.arange(kb) * h
            decay, c_start, c_end = coefficients(h)
            if trap:
                # The demand averaged over each step (a leg may end inside it): the energy of the
                # piecewise-constant demand is then exact, which second order needs. The cutoff is
                # checked at every step's start and end under the peak of the leg in force there.
                p, p_chk, p_chk_end = _step_power(breaks[live], pw[live], pk[live], t_k, h)
            else:
                # Leg of every step: the number of breaks at or before its start (as the step function sees it).
                leg = (breaks[live][:, None, :] <= t_k[None, :, None]).sum(axis=2)
                p_chk = np.take_along_axis(pk[live], leg, axis=1)
                p = np.take_along_axis(pw[live], leg, axis=1)
            soc0, vrc0, r0l, capl = soc[live, None], v_rc[live, None], r0[live, None], cap[live, None]
            vcut_l = v_cut[live, None]
            zi = decay * vrc0
            n_live = live.size
            # The RC recurrence V' = d V + R1 u along the block in closed form,
            # V_k = d^k (V_0 + R1 sum_{j<k} d^-(j+1) u_j): a cumulative sum instead of a filter call. The
            # scaled terms grow as d^-k = exp(k h / tau); beyond RC_SCALED_MAX_EXPONENT (they would
            # approach the float range) the filter runs instead. Both are exact; they differ by rounding.
            rc_scaled = rc_on and tau_rc > 0 and kb * h / tau_rc <= RC_SCALED_MAX_EXPONENT
            if rc_scaled:
                ramp = np.arange(1, kb + 1) * (h / tau_rc)
                rc_up, rc_down = r1 * np.exp(ramp), np.exp(-ramp)
            # The state at the kb + 1 edges of the block's steps (edge k: the start of step k, edge k + 1
            # its end): a step's end state is the next step's start state, so one OCV lookup and one
            # current solve per edge serve both the start and the end currents of the trapezoid.
            soc_e = np.empty((n_live, kb + 1))
            vrc_e = np.empty((n_live, kb + 1))
            vrc_e[:, :1] = vrc0
            # (start, end) edge of every step, to read the edges' EMF as (B, 2, kb) in one indexing.
            pair = (np.arange(kb)[None, :] + np.arange(2)[:, None]) if trap else np.arange(kb)[None, :]
            p_pair = p[:, None, :]
            four_r0p = 4.0 * r0l[:, :, None] * p_pair

            def edges_from(i_ab):
                """Charge per step and the state at the edges from the currents at the steps' starts
                (``i_ab[:, 0]``) and, for the trapezoid, ends (``i_ab[:, 1]``)."""
                if trap:
                    i_a, i_b = i_ab[:, 0], i_ab[:, 1]
                    dq = (i_a + i_b) * (0.5 * h / S_PER_H)
                    u = c_start * i_a + c_end * i_b
                else:
                    i_a = i_ab[:, 0]
                    dq = i_a * (h / S_PER_H)
                    u = c_start * i_a
                soc_e[:, 0] = 0.0
                np.cumsum(dq, axis=1, out=soc_e[:, 1:])
                np.subtract(soc0, soc_e / capl, out=soc_e)
                if rc_scaled:
                    np.cumsum(u * rc_up, axis=1, out=vrc_e[:, 1:])
                    vrc_e[:, 1:] += vrc0
                    vrc_e[:, 1:] *= rc_down
                elif rc_on:
                    vrc_e[:, 1:] = lfilter([r1], [1.0, -decay], u, axis=1, zi=zi)[0]
                else:
                    vrc_e[:, 1:] = 0.0
                return dq

            def emf_pairs():
                return (bat.ocv_v(params, soc_e) - vrc_e)[:, pair]

            def currents(emf):
                """:func:`battery.root_current_a` on (B, 2, kb), the block's demand at both edges
                (the errstate of the block holds; 4 R0 P made once per block)."""
                return bat.root_current_a(emf, emf * emf - four_r0p, p_pair)

            # First guess: every step at the block's initial state (only the iteration count depends on it).
            cur = _current(bat.ocv_v(params, soc0) - vrc0, r0l, p)
            if k0 == 0 and voltage_guess_v is not None:
                g = np.asarray(voltage_guess_v, dtype=float)
                if g.ndim == 2 and g.shape[0] == nb:
                    g = g[live, :kb]
                    w = g.shape[1]
                    ok = np.isfinite(g) & (g > 0)
                    cur[:, :w] = np.where(ok, p[:, :w] / np.where(ok, g, 1.0), cur[:, :w])
            if k0 == 0:
                first_block = np.full((nb, kb), np.nan)
            # A step's end current starts from the next step's start current: the same state, so
            # about the same voltage, under this step's demand (they differ at a leg change).
            i_ab = np.empty((n_live, pair.shape[0], kb))
            i_ab[:, 0] = cur
            if trap:
                nxt = cur[:, 1:] * (p[:, :-1] / p[:, 1:])
                i_ab[:, 1, :-1] = np.where(np.isfinite(nxt), nxt, cur[:, :-1])
                i_ab[:, 1, -1] = cur[:, -1]
            for _it in range(max(BLOCK_MAX_ITERS, kb + 1)):
                edges_from(i_ab)
                emf = emf_pairs()
                new = currents(emf)
                moved = (np.abs(new - i_ab) > current_rtol * np.abs(new) + BLOCK_CURRENT_ATOL_A).any(axis=1)
                # Only steps before a member's end matter: those before its terminal voltage at the
                # mean demand first falls to the cutoff (the peak check ends it there or earlier; a
                # NaN demand ends it too). Their state depends only on earlier steps, so once those
                # are converged the end is found exactly; what comes after never feeds back.
                before_end = np.logical_and.accumulate(emf[:, 0] - r0l * new[:, 0] > vcut_l, axis=1)
                i_ab = new
                if not (moved & before_end).any():
                    break
            dq = edges_from(i_ab)
            ocv_e = bat.ocv_v(params, soc_e)
            emf_e = ocv_e - vrc_e
            soc_k, vrc_k, soc_after, vrc_after = soc_e[:, :-1], vrc_e[:, :-1], soc_e[:, 1:], vrc_e[:, 1:]
            # Every voltage the events need from one solve: (start, mean demand), (end, mean demand),
            # (start, peak at the start), (end, peak before the end).
            if trap:
                idx = np.concatenate([pair, pair])
                demand = np.concatenate([p, p, p_chk, p_chk_end], axis=1).reshape(n_live, 4, kb)
            else:
                idx = np.concatenate([pair, pair])
                demand = np.concatenate([p, p_chk], axis=1).reshape(n_live, 2, kb)
            cur_all, volt_all, feas_all = bat.solve_current(emf_e[:, idx], 0.0, r0l[:, :, None], demand)
            half = pair.shape[0]
            cur, volt, feas = cur_all[:, 0], volt_all[:, 0], feas_all[:, 0]
            if trap:
                end, volt_end = cur_all[:, 1], volt_all[:, 1]
                v_end, feas_end = volt_all[:, 3], feas_all[:, 3]
            if peak_power_w is None:
                v_chk, feas_chk = volt, feas
            else:
                v_chk, feas_chk = volt_all[:, half], feas_all[:, half] & feas
            if k0 == 0:
                first_block[live] = volt
            de = (w_start * volt * cur + (w_end * volt_end * end if trap else 0.0)) * (h / S_PER_H)
            q_k = q[live, None] + _cumsum_before(dq)
            e_k = e[live, None] + _cumsum_before(de)

            unknown = np.isnan(p)
            brown = ~feas_chk & ~unknown
            cut = ~brown & ~unknown & (v_chk <= v_cut[live, None])
            rem_old, rem_new = soc_k * capl, soc_after * capl
            res = rem_new <= reserve[live, None] + bat.CHARGE_TOLERANCE_AH
            volt_ev = unknown | brown | cut
            kv = np.where(volt_ev.any(axis=1), volt_ev.argmax(axis=1), kb)
            kr = np.where(res.any(axis=1), res.argmax(axis=1), kb)
            rows = np.arange(live.size)
            if not trap:
                # Voltage events at step kv (checked at its start, before the step is taken).
                ev = (kv < kb) & (kv <= kr)
                if ev.any():
                    r, k = rows[ev], kv[ev]
                    g = live[ev]
                    vp = np.where(k > 0, v_chk[r, np.maximum(k - 1, 0)], v_prev[g])
                    dqp = np.where(k > 0, dq[r, np.maximum(k - 1, 0)], dq_prev[g])
                    dep = np.where(k > 0, de[r, np.maximum(k - 1, 0)], de_prev[g])
                    vc, vcut, tk = v_chk[r, k], v_cut[g], t_k[k]
                    with np.errstate(divide="ignore", invalid="ignore"):
                        frac = np.where(np.isfinite(vp) & (vp > vc), (vp - vcut) / (vp - vc), 1.0)
                    back = (1.0 - np.clip(frac, 0.0, 1.0)) * (tk > 0)
                    is_cut, is_brown, is_unknown = cut[r, k], brown[r, k], unknown[r, k]
                    time_s[g] = np.where(is_cut, tk - back * h, np.where(is_brown, tk, np.nan))
                    q[g] = q_k[r, k] - np.where(is_cut, back * dqp, 0.0)
                    e[g] = e_k[r, k] - np.where(is_cut, back * dep, 0.0)
                    reason[g] = np.where(is_unknown, _UNKNOWN, np.where(is_brown, _BROWNOUT, _CUTOFF))
                    soc[g], v_rc[g] = soc_k[r, k], vrc_k[r, k]
                # Reserve reached inside step kr (interpolated within it).
                er = (kr < kb) & (kr < kv)
                if er.any():
                    r, k = rows[er], kr[er]
                    g = live[er]
                    ro, rn = rem_old[r, k], rem_new[r, k]
                    with np.errstate(divide="ignore", invalid="ignore"):
                        frac = np.clip(np.where(ro > rn, (ro - reserve[g]) / (ro - rn), 1.0), 0.0, 1.0)
                    time_s[g] = t_k[k] + frac * h
                    q[g] = q_k[r, k] + frac * dq[r, k]
                    e[g] = e_k[r, k] + frac * de[r, k]
                    soc[g] = soc_k[r, k] - frac * dq[r, k] / cap[g]
                    v_rc[g] = vrc_after[r, k]
                    reason[g] = _RESERVE
                done = ev | er
            else:
                done = _trapezoid_events(
                    params, live, rows, t_k, h, kb, kv, kr, unknown, brown, cut, feas_chk, v_chk, p_chk, p_chk_end,
                    v_end, feas_end, breaks[live], pk[live], soc_k, soc_after, vrc_k, vrc_after, dq, de, q_k, e_k, rem_old, rem_new,
                    r0, v_cut, reserve, cap, time_s, q, e, soc, v_rc, reason, rc_substep, pw[live])
            # Members still flying carry the block's end state into the next block.
            go = ~done
            g = live[go]
            soc[g] = soc_after[go, -1]
            v_rc[g] = vrc_after[go, -1]
            q[g] = q_k[go, -1] + dq[go, -1]
            e[g] = e_k[go, -1] + de[go, -1]
            v_prev[g], dq_prev[g], de_prev[g] = v_chk[go, -1], dq[go, -1], de[go, -1]
            live = g
            k0 += kb
            t0 += kb * h
            # Later blocks hold the members that fly longest (the band's far side): longer steps.
            n_left = int(math.ceil((max_s - t0) / (h * block_growth) - 1e-9)) if t0 < max_s else 0
            h *= block_growth
    reason[live] = _MAX_TIME
    time_s[live] = t0
    names = np.array(REASONS, dtype=object)[reason]
    return EnduranceResult(time_s=time_s, reason=names, energy_wh=e, charge_ah=q,
                           final_state=bat.BatteryState(soc, v_rc, q.copy(), e.copy()),
                           block_voltage_v=first_block)


def flight_time_to_cutoff_s(
    battery: BatteryParams, power_w, *, effects: EffectConfig | None = None, dt_s: float = 0.5,
    state: bat.BatteryState | None = None, max_s: float = DEFAULT_MAX_S,
):
    """Flight time [s] at ``power_w`` with the battery model (sag, cutoff, reserve)."""
    return simulate_to_cutoff(battery, power_w, dt_s, effects=effects, state=state, max_s=max_s, record_trace=False).time_s


@dataclass(frozen=True)
class EnduranceSummary:
    profile: str
    model: str
    speed_h_m_s: float
    climb_m_s: float
    power_w: float
    usable_energy_wh: float
    flight_time_ideal_s: float
    flight_time_to_cutoff_s: float
    reason: str
    energy_to_cutoff_wh: float
    charge_to_cutoff_ah: float


def endurance(profile: Profile, model_id: str, speed_h_m_s: float = 0.0, climb_m_s: float = 0.0, *, dt_s: float = 0.5) -> EnduranceSummary:
    """Both flight times of ``profile`` at the steady-flight power of model ``model_id``.

    The power is the model's total power (the rotor model includes the profile's avionics load,
    the closed-form models are propulsion only, as published).
    """
    model = get_model(profile, model_id)
    p = float(np.asarray(model.power(speed_h_m_s, climb_m_s)["total_power_w"]))
    res = simulate_to_cutoff(profile.battery, p, dt_s, effects=profile.effects, record_trace=False)
    return EnduranceSummary(
        profile=profile.name,
        model=model_id,
        speed_h_m_s=float(speed_h_m_s),
        climb_m_s=float(climb_m_s),
        power_w=p,
        usable_energy_wh=float(profile.battery.usable_energy_wh),
        flight_time_ideal_s=flight_time_ideal_s(profile.battery, p),
        flight_time_to_cutoff_s=res.time_s,
        reason=res.reason,
        energy_to_cutoff_wh=res.energy_wh,
        charge_to_cutoff_ah=res.charge_ah,
    )
