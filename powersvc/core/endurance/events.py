"""The ends of the members' flights inside a solved block (docs/physics.md §6): a voltage event at a
step's start (the cutoff, a brownout, an unknown demand), the cutoff crossed inside a step, the
first reserve (charge, SoC or energy: :mod:`.stop`) reached inside a step; the ended members'
results are written into the :class:`MemberState`."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import battery as bat
from ..units import S_PER_H
from .block import Block, BlockModel, BlockSolution
from .crossing import CutoffLoad, StepSegment, crossing_fraction, current_for_power_a, cutoff_margin_v
from .result import BROWNOUT, CUTOFF_VOLTAGE, UNKNOWN_POWER
from .state import MemberState

__all__ = ["SUBSTEP_ITERS", "BlockEvents", "find_events", "end_members_zoh", "end_members_trapezoid", "carry_on"]

#: Fixed-point iterations of the sub-step that carries a member's state from a step's start (or a
#: leg's start inside it) to a leg break under that leg's demand (the currents at its two ends).
#: Measured on the solver tests' random packs and the live benchmark's predictions: 2 put the
#: cutoff within 0.013 s of a 6-iteration sub-step (3: 0.0002 s, 1: 0.8 s); on steps grown to 640 s
#: (later blocks) within 0.2 s, far below the error of such a step itself.
SUBSTEP_ITERS = 2


@dataclass(frozen=True)
class BlockEvents:
    """Per step (n_live, kb): the voltage events at its start and the reserve inside it; per member the
    first step of each (``kv``, ``kr``; kb where none)."""

    unknown: np.ndarray
    brown: np.ndarray
    cut: np.ndarray
    rem_old_ah: np.ndarray
    rem_new_ah: np.ndarray
    kv: np.ndarray
    kr: np.ndarray
    rows: np.ndarray


def find_events(model: BlockModel, blk: Block, sol: BlockSolution) -> BlockEvents:
    unknown = np.isnan(blk.power_w)
    brown = ~sol.check_feasible & ~unknown
    cut = ~brown & ~unknown & (sol.check_v <= model.pack.cutoff_v[blk.live, None])
    rem_old, rem_new = sol.soc_k * blk.capacity_ah, sol.soc_after * blk.capacity_ah
    res = rem_new <= model.pack.reserve_ah[blk.live, None] + bat.CHARGE_TOLERANCE_AH
    volt_ev = unknown | brown | cut
    kb = blk.kb
    kv = np.where(volt_ev.any(axis=1), volt_ev.argmax(axis=1), kb)
    kr = np.where(res.any(axis=1), res.argmax(axis=1), kb)
    return BlockEvents(unknown, brown, cut, rem_old, rem_new, kv, kr, np.arange(blk.n_live))


def _reserve_fraction(model: BlockModel, blk: Block, ev: BlockEvents, r: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Fraction of step k of members r at which the charge left reaches the reserve."""
    ro, rn = ev.rem_old_ah[r, k], ev.rem_new_ah[r, k]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.clip(np.where(ro > rn, (ro - model.pack.reserve_ah[blk.live[r]]) / (ro - rn), 1.0), 0.0, 1.0)


def end_members_zoh(model: BlockModel, blk: Block, sol: BlockSolution, ev: BlockEvents, ms: MemberState) -> np.ndarray:
    """Ends of the block's members for the zero-order hold; returns which ended."""
    kv, kr, kb, h, t_k, rows = ev.kv, ev.kr, blk.kb, blk.h_s, blk.t_k, ev.rows
    # Voltage events at step kv (checked at its start, before the step is taken).
    at_v = (kv < kb) & (kv <= kr)
    if at_v.any():
        r, k = rows[at_v], kv[at_v]
        g = blk.live[at_v]
        before = np.maximum(k - 1, 0)
        vp = np.where(k > 0, sol.check_v[r, before], ms.v_prev_v[g])
        dqp = np.where(k > 0, sol.dq_ah[r, before], ms.dq_prev_ah[g])
        dep = np.where(k > 0, sol.de_wh[r, before], ms.de_prev_wh[g])
        vc, vcut, tk = sol.check_v[r, k], model.pack.cutoff_v[g], t_k[k]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(np.isfinite(vp) & (vp > vc), (vp - vcut) / (vp - vc), 1.0)
        back = (1.0 - np.clip(frac, 0.0, 1.0)) * (tk > 0)
        is_cut, is_brown, is_unknown = ev.cut[r, k], ev.brown[r, k], ev.unknown[r, k]
        ms.time_s[g] = np.where(is_cut, tk - back * h, np.where(is_brown, tk, np.nan))
        ms.charge_ah[g] = sol.q_k_ah[r, k] - np.where(is_cut, back * dqp, 0.0)
        ms.energy_wh[g] = sol.e_k_wh[r, k] - np.where(is_cut, back * dep, 0.0)
        ms.reason[g] = np.where(is_unknown, UNKNOWN_POWER, np.where(is_brown, BROWNOUT, CUTOFF_VOLTAGE))
        ms.soc[g], ms.v_rc_v[g] = sol.soc_k[r, k], sol.v_rc_k_v[r, k]
    # Reserve reached inside step kr (interpolated within it).
    at_r = (kr < kb) & (kr < kv)
    if at_r.any():
        r, k = rows[at_r], kr[at_r]
        g = blk.live[at_r]
        frac = _reserve_fraction(model, blk, ev, r, k)
        ms.time_s[g] = t_k[k] + frac * h
        ms.charge_ah[g] = sol.q_k_ah[r, k] + frac * sol.dq_ah[r, k]
        ms.energy_wh[g] = sol.e_k_wh[r, k] + frac * sol.de_wh[r, k]
        ms.soc[g] = sol.soc_k[r, k] - frac * sol.dq_ah[r, k] / model.pack.capacity_ah[g]
        ms.v_rc_v[g] = sol.v_rc_after_v[r, k]
        ms.reason[g] = model.pack.reserve_reason[g]
    return at_v | at_r


# ------------------------------------------------------------------------------------- trapezoid
@dataclass(frozen=True)
class _Candidate:
    """One kind of end per member: its time (inf where none), step and fraction of the step."""

    t_s: np.ndarray
    k: np.ndarray
    f: np.ndarray


def _segment(sol: BlockSolution, r: np.ndarray, k: np.ndarray) -> StepSegment:
    """The state along step k of members r (and R0 where it varies along the flight)."""
    if sol.r0_after_ohm is None:
        return StepSegment(sol.soc_k[r, k], sol.soc_after[r, k], sol.v_rc_k_v[r, k], sol.v_rc_after_v[r, k])
    return StepSegment(sol.soc_k[r, k], sol.soc_after[r, k], sol.v_rc_k_v[r, k], sol.v_rc_after_v[r, k],
                       sol.r0_k_ohm[r, k], sol.r0_after_ohm[r, k])


def _load(model: BlockModel, sol: BlockSolution, r: np.ndarray, k: np.ndarray, g: np.ndarray,
          power_w: np.ndarray) -> CutoffLoad:
    """``power_w`` on members g (rows r of the block) in their step k: R0 of the step's start."""
    return CutoffLoad(sol.r0_k_ohm[r, k], power_w, model.pack.cutoff_v[g])


def _crossing_between(model: BlockModel, seg: StepSegment, load: CutoffLoad, ta, tb) -> np.ndarray:
    """Crossing fraction under ``load`` in the step ``seg`` between fractions ta < tb (or ta if already below)."""
    part = seg.part(ta, tb)
    x = crossing_fraction(model.params, part, load,
                          cutoff_margin_v(model.params, part.soc_a, part.v_rc_a_v, part.load_at(load, 0.0)),
                          cutoff_margin_v(model.params, part.soc_b, part.v_rc_b_v, part.load_at(load, 1.0)))
    return ta + x * (tb - ta)


def _substep(model: BlockModel, seg: StepSegment, g: np.ndarray, r0: np.ndarray, h: float, ta, tb,
             p_mean) -> StepSegment:
    """The state from fraction ta to fraction tb of the step ``seg`` of members g (R0 ``r0``), drawing
    ``p_mean`` from ta (state there interpolated): one trapezoidal sub-step, its end current iterated (the
    scheme of the steps)."""
    sa, va_rc = seg.at(ta)
    dt = (tb - ta) * h
    decay, c_start, c_end, r1 = model.rc_substep_coefficients(dt)
    cap = model.pack.capacity_ah[g]
    i_a = current_for_power_a(bat.ocv_v(model.params, sa) - va_rc, r0, p_mean)
    i_b = i_a
    for _ in range(SUBSTEP_ITERS):
        sb = sa - 0.5 * (i_a + i_b) * dt / S_PER_H / cap
        vb_rc = decay * va_rc + r1 * (c_start * i_a + c_end * i_b)
        i_b = current_for_power_a(bat.ocv_v(model.params, sb) - vb_rc, r0, p_mean)
    return StepSegment(sa, sb, va_rc, vb_rc)


def _check_margin(blk: Block, v: np.ndarray, ok: np.ndarray, r: np.ndarray, k: np.ndarray) -> np.ndarray:
    """A check's margin above the cutoff at steps (r, k) (-1 where infeasible or unknown, as
    cutoff_margin_v gives them)."""
    v = v[r, k]
    return np.where(ok[r, k] & np.isfinite(v), v - blk.cutoff_v[r, 0], -1.0)


def _inside_from_leg_start(model: BlockModel, blk: Block, sol: BlockSolution, r, k, pe) -> tuple[np.ndarray, np.ndarray]:
    """Where the leg in force at the step's end starts inside the step: the crossing is at or after its
    start, from the state there (a sub-step under the step's first leg) to the step's end. Returns
    (which of r, their fractions)."""
    breaks, h, t_k = blk.demand.breaks_s, blk.h_s, blk.t_k
    starts = np.concatenate([np.zeros((blk.n_live, 1)), breaks], axis=1)
    leg_end = (breaks[r] < (t_k[k] + h)[:, None]).sum(axis=1)
    leg_start = (breaks[r] <= t_k[k][:, None]).sum(axis=1)
    o = leg_end != leg_start
    if not o.any():
        return o, np.zeros(0)
    ro, ko = r[o], k[o]
    t0 = np.minimum(np.maximum((starts[ro, leg_end[o]] - t_k[ko]) / h, 0.0), 1.0)
    g = blk.live[ro]
    seg = _segment(sol, ro, ko)
    sub = _substep(model, seg, g, sol.r0_k_ohm[ro, ko], h, np.zeros(ro.size), t0, blk.demand.power_w[ro, leg_start[o]])
    load = _load(model, sol, ro, ko, g, pe[o])
    rest = StepSegment(sub.soc_b, sol.soc_after[ro, ko], sub.v_rc_b_v, sol.v_rc_after_v[ro, ko], seg.r0_at(t0),
                       seg.r0_b_ohm)
    x = crossing_fraction(model.params, rest, load,
                          cutoff_margin_v(model.params, sub.soc_b, sub.v_rc_b_v, rest.load_at(load, 0.0)),
                          _check_margin(blk, sol.end_check_v, sol.end_check_feasible, ro, ko))
    return o, t0 + x * (1.0 - t0)


def _inside_candidate(model: BlockModel, blk: Block, sol: BlockSolution, ev: BlockEvents) -> _Candidate:
    """The voltage crossing the cutoff inside a step, seen at the step's end (under the peak of the leg
    in force just before the end)."""
    n, kb = blk.n_live, blk.kb
    inside = ~(ev.unknown | ev.brown | ev.cut) & ((sol.end_check_v <= blk.cutoff_v) | ~sol.end_check_feasible)
    ke = np.where(inside.any(axis=1), inside.argmax(axis=1), kb)
    t_inside, f_inside = np.full(n, np.inf), np.zeros(n)
    m = ke < kb
    if m.any():
        r, k = ev.rows[m], ke[m]
        pe = blk.check_end_w[r, k]
        # The step's own start and end voltages where one demand holds over it (already solved).
        same = pe == blk.check_w[r, k]
        f = np.zeros(r.size)
        if same.any():
            rs, ks = r[same], k[same]
            f[same] = crossing_fraction(model.params, _segment(sol, rs, ks), _load(model, sol, rs, ks, blk.live[rs], pe[same]),
                                        _check_margin(blk, sol.check_v, sol.check_feasible, rs, ks),
                                        _check_margin(blk, sol.end_check_v, sol.end_check_feasible, rs, ks))
        if (~same).any():
            rd, kd = r[~same], k[~same]
            f[~same] = _crossing_between(model, _segment(sol, rd, kd), _load(model, sol, rd, kd, blk.live[rd], pe[~same]),
                                         np.zeros((~same).sum()), np.ones((~same).sum()))
        if model.demand.breaks_s.shape[1]:
            o, f_o = _inside_from_leg_start(model, blk, sol, r, k, pe)
            if o.any():
                f[o] = f_o
        f_inside[m] = f
        t_inside[m] = blk.t_k[k] + f * blk.h_s
    return _Candidate(t_inside, ke, f_inside)


def _break_candidate(model: BlockModel, blk: Block, sol: BlockSolution) -> _Candidate:
    """The voltage crossing the cutoff before a leg break inside a step, under the ending leg's peak (a
    demand that steps down at the break lets the voltage recover by the step's end, so the end check
    alone misses it): the state at the break from a sub-step under that leg's demand (a step's own end
    state mixes in the next leg)."""
    n, kb, h, t_k = blk.n_live, blk.kb, blk.h_s, blk.t_k
    t_break, k_break, f_break = np.full(n, np.inf), np.zeros(n, dtype=int), np.zeros(n)
    demand = blk.demand
    breaks = demand.breaks_s
    if not breaks.shape[1]:
        return _Candidate(t_break, k_break, f_break)
    kj = np.floor((breaks - t_k[0]) / h)
    ok = np.isfinite(breaks) & (kj >= 0) & (kj < kb)
    r, j = np.nonzero(ok)
    if not r.size:
        return _Candidate(t_break, k_break, f_break)
    k = kj[r, j].astype(int)
    tb = (breaks[r, j] - t_k[k]) / h
    keep = tb > 0  # a break on a step start is the previous step's end check
    r, j, k, tb = r[keep], j[keep], k[keep], tb[keep]
    p = demand.peak_w[r, j]
    leg_start = np.where(j > 0, breaks[r, np.maximum(j - 1, 0)], 0.0)
    ta = np.minimum(np.maximum((leg_start - t_k[k]) / h, 0.0), tb)
    g = blk.live[r]
    seg = _segment(sol, r, k)
    sub = _substep(model, seg, g, sol.r0_k_ohm[r, k], h, ta, tb, demand.power_w[r, j])
    sub = StepSegment(sub.soc_a, sub.soc_b, sub.v_rc_a_v, sub.v_rc_b_v, seg.r0_at(ta), seg.r0_at(tb))
    fb = cutoff_margin_v(model.params, sub.soc_b, sub.v_rc_b_v, sub.load_at(_load(model, sol, r, k, g, p), 1.0))
    hit = np.isfinite(p) & (fb <= 0)
    if hit.any():
        r, k, ta, tb, p, g = r[hit], k[hit], ta[hit], tb[hit], p[hit], g[hit]
        sub = StepSegment(sub.soc_a[hit], sub.soc_b[hit], sub.v_rc_a_v[hit], sub.v_rc_b_v[hit],
                          *((None, None) if sub.r0_a_ohm is None else (sub.r0_a_ohm[hit], sub.r0_b_ohm[hit])))
        load = _load(model, sol, r, k, g, p)
        x = crossing_fraction(model.params, sub, load,
                              cutoff_margin_v(model.params, sub.soc_a, sub.v_rc_a_v, sub.load_at(load, 0.0)), fb[hit])
        fr = ta + x * (tb - ta)
        tt = t_k[k] + fr * h
        # The earliest break crossing of each member.
        order = np.argsort(-tt, kind="stable")
        t_break[r[order]], k_break[r[order]], f_break[r[order]] = tt[order], k[order], fr[order]
    return _Candidate(t_break, k_break, f_break)


def _reserve_candidate(model: BlockModel, blk: Block, ev: BlockEvents) -> _Candidate:
    """The reserve reached inside step kr."""
    n = blk.n_live
    t_res, f_res = np.full(n, np.inf), np.zeros(n)
    m = ev.kr < blk.kb
    if m.any():
        r, k = ev.rows[m], ev.kr[m]
        ro, rn = ev.rem_old_ah[r, k], ev.rem_new_ah[r, k]
        with np.errstate(divide="ignore", invalid="ignore"):
            f_res[m] = np.minimum(np.maximum(np.where(ro > rn, (ro - model.pack.reserve_ah[blk.live[r]]) / (ro - rn), 1.0),
                                             0.0), 1.0)
        t_res[m] = blk.t_k[k] + f_res[m] * blk.h_s
    return _Candidate(t_res, ev.kr, f_res)


def end_members_trapezoid(model: BlockModel, blk: Block, sol: BlockSolution, ev: BlockEvents,
                          ms: MemberState) -> np.ndarray:
    """Ends of the block's members for the second-order scheme; writes the ended members' results
    into ``ms``, returns which ended.

    Each member's end is the earliest of four candidates, each placed at its time:
    a voltage event at a step's start (its demand steps up there, a NaN demand, a brownout);
    the voltage crossing the cutoff inside a step, seen at the step's end; the voltage crossing it
    before a leg break inside a step, under the ending leg's peak; the reserve inside a step. A
    crossing is placed from the model's voltage along the step (state interpolated linearly within
    the step).
    """
    kv, kb, t_k, rows = ev.kv, blk.kb, blk.t_k, ev.rows
    t_start = np.where(kv < kb, t_k[np.minimum(kv, kb - 1)], np.inf)
    inside = _inside_candidate(model, blk, sol, ev)
    at_break = _break_candidate(model, blk, sol)
    reserve = _reserve_candidate(model, blk, ev)
    cand = np.concatenate([t_start, inside.t_s, at_break.t_s, reserve.t_s]).reshape(4, blk.n_live)
    kind = np.argmin(cand, axis=0)  # ties: the earlier kind (a start event is checked first)
    done = np.isfinite(cand.min(axis=0))
    # Start events: at the step's start, the state there.
    at_start = done & (kind == 0)
    if at_start.any():
        r, k = rows[at_start], kv[at_start]
        g = blk.live[at_start]
        is_brown, is_unknown = ev.brown[r, k], ev.unknown[r, k]
        ms.time_s[g] = np.where(is_unknown, np.nan, t_k[k])
        ms.charge_ah[g], ms.energy_wh[g] = sol.q_k_ah[r, k], sol.e_k_wh[r, k]
        ms.reason[g] = np.where(is_unknown, UNKNOWN_POWER, np.where(is_brown, BROWNOUT, CUTOFF_VOLTAGE))
        ms.soc[g], ms.v_rc_v[g] = sol.soc_k[r, k], sol.v_rc_k_v[r, k]
    # Crossings inside a step and the reserve: at the fraction of their step.
    for kk, c in ((1, inside), (2, at_break), (3, reserve)):
        sel = done & (kind == kk)
        if sel.any():
            why = model.pack.reserve_reason[blk.live[sel]] if kk == 3 else CUTOFF_VOLTAGE
            _end_inside_step(blk, sol, ms, rows[sel], c.k[sel], c.f[sel], why)
    return done


def _end_inside_step(blk: Block, sol: BlockSolution, ms: MemberState, r, k, f, why) -> None:
    """End members r at fraction f of their step k, for reason ``why`` (a code, or one per member)."""
    g = blk.live[r]
    ms.time_s[g] = blk.t_k[k] + f * blk.h_s
    ms.charge_ah[g] = sol.q_k_ah[r, k] + f * sol.dq_ah[r, k]
    ms.energy_wh[g] = sol.e_k_wh[r, k] + f * sol.de_wh[r, k]
    ms.soc[g] = sol.soc_k[r, k] + f * (sol.soc_after[r, k] - sol.soc_k[r, k])
    ms.v_rc_v[g] = sol.v_rc_k_v[r, k] + f * (sol.v_rc_after_v[r, k] - sol.v_rc_k_v[r, k])
    ms.reason[g] = why


def carry_on(blk: Block, sol: BlockSolution, ms: MemberState, done: np.ndarray) -> np.ndarray:
    """Members still flying carry the block's end state into the next block; returns them (indices)."""
    go = ~done
    g = blk.live[go]
    ms.soc[g] = sol.soc_after[go, -1]
    ms.v_rc_v[g] = sol.v_rc_after_v[go, -1]
    ms.charge_ah[g] = sol.q_k_ah[go, -1] + sol.dq_ah[go, -1]
    ms.energy_wh[g] = sol.e_k_wh[go, -1] + sol.de_wh[go, -1]
    ms.v_prev_v[g], ms.dq_prev_ah[g], ms.de_prev_wh[g] = sol.check_v[go, -1], sol.dq_ah[go, -1], sol.de_wh[go, -1]
    ms.temperature_c[g] = sol.temp_end_c[go]
    return g
