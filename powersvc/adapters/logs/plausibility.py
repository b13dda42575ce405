"""Validation of a log's columns at the edge: the time checks of a topic, the physical range of every
field column (the table of core/limits.py through ``samples``), and the plausibility of a current
channel against the voltage drop (DataFlash and ULog readers)."""
from __future__ import annotations

import bisect
import logging
import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from powersvc import samples
from powersvc.adapters.logs.base import BOOL_FIELDS, VECTOR_FIELDS
from powersvc.core import limits, units
from powersvc.core.limits import DropCounter
from powersvc.core.profile import OCV_TABLES_V_PER_CELL
from powersvc.samples import CLOCK_JUMP_S

__all__ = [
    "CELL_FULL_MARGIN_V",
    "COUNTED_CHARGE_MIN_FRACTION",
    "CurrentCheck",
    "FIELD_RANGES",
    "HOVER_OUTPUT_RANGE",
    "ISOLATED_MAX_ROWS",
    "LIPO_CELL_FULL_V",
    "LIPO_OCV_SLOPE_MAX_V_PER_SOC",
    "PERIODIC_MIN_ROWS",
    "REST_RECOVERY_MARGIN_V_PER_CELL",
    "REST_WINDOW_S",
    "cell_full_v",
    "check_current_plausibility",
    "check_ranges",
    "ocv_slope_max_v_per_soc",
    "longest_nondecreasing",
    "outside",
    "time_keep_mask",
]

log = logging.getLogger(__name__)

# --- time columns and physical ranges (core/limits.py) -----------------------------------------
#: A run of at most this many rows after a forward step of more than ``samples.CLOCK_JUMP_S`` is a
#: corrupted time stamp, not a resumed log (a flipped byte damages one record; a log resumed after
#: a pause - the ArduCopter log here pauses 140 s while disarmed - has a topic's rate times more).
ISOLATED_MAX_ROWS = 2
#: Topics with at least this many rows are periodic (the jump rule applies); sparser ones (events,
#: arming) are only kept within the span of the periodic ones.
PERIODIC_MIN_ROWS = 20
#: Physical range of every column a columnar reader turns into a sample field: the table the
#: per-sample check uses (samples.validated_sample), applied here to whole columns.
FIELD_RANGES: dict[str, limits.Range] = {**samples.SCALAR_RANGES, **samples.VECTOR_RANGES,
                                         **samples.PER_MOTOR_RANGES}


def outside(a: np.ndarray, rng: limits.Range) -> np.ndarray:
    """Mask of values that are known (not NaN) but not finite inside ``rng`` (NaN = unknown passes)."""
    with np.errstate(invalid="ignore"):
        return ~np.isnan(a) & ~((a >= rng.lo) & (a <= rng.hi))


def longest_nondecreasing(t: np.ndarray) -> np.ndarray:
    """Mask of one longest non-decreasing subsequence of ``t`` (patience sorting, O(n log n))."""
    vals: list[float] = []
    ends: list[int] = []
    prev = [-1] * len(t)
    for i, x in enumerate(t.tolist()):
        k = bisect.bisect_right(vals, x)
        if k:
            prev[i] = ends[k - 1]
        if k == len(vals):
            vals.append(x)
            ends.append(i)
        else:
            vals[k] = x
            ends[k] = i
    on = np.zeros(len(t), dtype=bool)
    j = ends[-1] if ends else -1
    while j >= 0:
        on[j] = True
        j = prev[j]
    return on


def time_keep_mask(t: np.ndarray, drops: DropCounter | None, what: str, *, periodic: bool) -> np.ndarray:
    """Rows of one topic (file order) whose time can be trusted.

    Refused: a time that is not finite, negative (boot clocks count up from 0) or beyond
    ``limits.VEHICLE_TIME_S``; rows off the topic's longest non-decreasing run (one topic is
    written in time order, so a corrupted stamp steps back or ahead of its neighbours and leaves
    the run); for periodic topics, a run of at most ``ISOLATED_MAX_ROWS`` rows after a forward
    jump of more than ``CLOCK_JUMP_S`` (a corrupted stamp at the end of the run). Counted by
    reason in ``drops`` (None: not counted).
    """
    def count(reason: str, n: int) -> None:
        if drops is not None:
            drops.drop(reason, what, n)

    with np.errstate(invalid="ignore"):
        keep = (t >= 0.0) & (t <= limits.VEHICLE_TIME_S.hi)  # NaN compares false
    count("time not finite or negative", int((~keep).sum()))
    idx = np.flatnonzero(keep)
    tt = t[idx]
    if len(tt) > 1 and (np.diff(tt) < 0).any():
        on = longest_nondecreasing(tt)
        count("time out of order", int((~on).sum()))
        keep[idx[~on]] = False
        idx, tt = idx[on], tt[on]
    if periodic and len(tt) > ISOLATED_MAX_ROWS:
        cuts = np.flatnonzero(np.diff(tt) > CLOCK_JUMP_S) + 1
        if cuts.size:
            bounds = np.concatenate([[0], cuts, [len(tt)]])
            sizes = np.diff(bounds)
            if sizes.max() > ISOLATED_MAX_ROWS:
                for a, b in zip(bounds[:-1], bounds[1:]):
                    if b - a <= ISOLATED_MAX_ROWS:
                        keep[idx[a:b]] = False
                        count("time jump", int(b - a))
    return keep


def check_ranges(cols: dict[str, np.ndarray], drops: DropCounter) -> None:
    """Every field column of ``cols`` against its physical range (core/limits.py), vectorised: a value
    outside is unknown (NaN), a vector with one bad component is unknown as a whole; counted in ``drops``."""
    c = cols
    for k, rng in FIELD_RANGES.items():
        a = c.get(k)
        if a is None or not a.size:
            continue
        bad = outside(a, rng)
        if k in VECTOR_FIELDS and a.ndim == 2:
            rows = bad.any(axis=1)
            if rows.any():
                a = a.copy()
                a[rows] = np.nan
                drops.drop(f"{k} out of range", f"[{rng.lo:g}, {rng.hi:g}]", int(rows.sum()))
        elif bad.any():
            a = np.where(bad, np.nan, a)
            drops.drop(f"{k} out of range", f"[{rng.lo:g}, {rng.hi:g}]", int(bad.sum()))
        c[k] = a
    q = c.get("q_wxyz")
    if q is not None and q.size:
        with np.errstate(invalid="ignore"):
            norm = np.sqrt(np.sum(q * q, axis=1))
        bad = ~np.isnan(norm) & ~((norm >= limits.QUAT_NORM.lo) & (norm <= limits.QUAT_NORM.hi))
        if bad.any():
            q = q.copy()
            q[bad] = np.nan
            c["q_wxyz"] = q
            drops.drop("q_wxyz not a unit quaternion", "", int(bad.sum()))
    for k in BOOL_FIELDS:
        a = c.get(k)
        if a is not None and a.size:
            bad = ~np.isnan(a) & (a != 0.0) & (a != 1.0)
            if bad.any():
                c[k] = np.where(bad, np.nan, a)
                drops.drop(f"{k} not a boolean", "", int(bad.sum()))


# --- current plausibility check (DataFlash/ULog with a configured pack capacity) -------------
#: Fully charged LiPo cell voltage, V: the cell count from the highest voltage when the log's chemistry is not
#: known (a profile's chemistry gives its own full voltage, ``cell_full_v``: LiHV 4.35 V).
LIPO_CELL_FULL_V = 4.2
#: Margin over the full cell voltage in that count (a charger's tolerance, ~50 mV per cell).
CELL_FULL_MARGIN_V = 0.05
#: Steepest average open-circuit-voltage slope of a LiPo cell over its usable range: 4.2 V full to
#: 3.0 V empty = 1.2 V per 100 % state of charge. The curve is flatter than that in the middle
#: (3.7-4.05 V), so dividing a rest-voltage drop by this slope gives a LOWER bound of charge used.
LIPO_OCV_SLOPE_MAX_V_PER_SOC = 1.2
#: Rest voltage after landing may not have recovered from polarisation yet; credit this much per
#: cell (typical LiPo recovery within seconds is < 50 mV/cell) before computing the drop.
REST_RECOVERY_MARGIN_V_PER_CELL = 0.05
#: Flag the current channel when it counts less than this fraction of the minimum charge.
COUNTED_CHARGE_MIN_FRACTION = 0.5
#: Motor output range counted as "hover-like" for the reported mean current/power.
HOVER_OUTPUT_RANGE = (0.25, 0.85)
#: Minimum rest period used to read a rest voltage, s.
REST_WINDOW_S = 2.0


def cell_full_v(chemistry: str | None) -> float:
    """Full (rest) cell voltage of ``chemistry``: its OCV table's top (LiPo 4.20, LiHV 4.35, Li-ion 4.20 V);
    unknown chemistry (None): ``LIPO_CELL_FULL_V``."""
    if chemistry is None:
        return LIPO_CELL_FULL_V
    return float(OCV_TABLES_V_PER_CELL[chemistry][1][-1])


def ocv_slope_max_v_per_soc(chemistry: str | None) -> float:
    """The steepest average OCV slope the charge bound divides by: the LiPo bound, or the chemistry's table from
    full to empty where that is steeper (Li-ion 4.20 to 2.75 V: 1.45 V per unit SoC), so the bound stays a
    lower bound."""
    if chemistry is None:
        return LIPO_OCV_SLOPE_MAX_V_PER_SOC
    v = OCV_TABLES_V_PER_CELL[chemistry][1]
    return max(LIPO_OCV_SLOPE_MAX_V_PER_SOC, float(v[-1] - v[0]))


@dataclass
class CurrentCheck:
    """What the current plausibility check found: notes for the capabilities, and the fields it made
    unknown with the reason."""

    notes: list[str] = field(default_factory=list)
    lacks: dict[str, str] = field(default_factory=dict)


def _mean_motor_output(cols: dict[str, np.ndarray], n: int) -> np.ndarray:
    """Mean normalised motor output of each row (NaN where no motor output is known)."""
    mo = cols.get("motor_outputs")
    if mo is not None and mo.size and np.isfinite(mo).any():
        with warnings.catch_warnings():  # rows with no motor output at all stay NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmean(mo, axis=1)
    return np.full(n, np.nan)


def _hover_summary(V: np.ndarray, I: np.ndarray, mean_out: np.ndarray, in_air: np.ndarray) -> str | None:
    """Mean current and power at hover-like motor output (``HOVER_OUTPUT_RANGE``, not on the ground),
    None when fewer than 10 rows are hover-like."""
    hover = (mean_out >= HOVER_OUTPUT_RANGE[0]) & (mean_out <= HOVER_OUTPUT_RANGE[1]) & (in_air != 0)
    if hover.sum() < 10:
        return None
    i_h, p_h, o_h = float(np.nanmean(I[hover])), float(np.nanmean((V * I)[hover])), float(np.nanmean(mean_out[hover]))
    return f"mean {i_h:.2f} A at {p_h:.1f} W at {100 * o_h:.0f} % hover-like motor output"


def check_current_plausibility(t: np.ndarray, cols: dict[str, np.ndarray], capacity_ah: float,
                               where: str, *, chemistry: str | None = None, cells: int | None = None) -> CurrentCheck:
    """Flag a current channel that counts far less charge than the voltage drop demands.

    The rest voltage (low output, on the ground) at the start and at the end of the log gives a
    minimum charge drawn (OCV slope bound, see constants); a current channel that integrates to
    less than COUNTED_CHARGE_MIN_FRACTION of it is uncalibrated: current_a (and the charge and
    energy counted from it) become NaN in ``cols``, with the reason in the result's ``lacks``. Also
    reports mean current/power at hover-like output. ``where`` names the log in the warning. ``cells``: the
    cell count where the log gives it (PX4's BAT1_N_CELLS), else counted from the highest voltage and the
    ``chemistry``'s full cell voltage (None: LiPo's).
    """
    out = CurrentCheck()
    V = cols.get("voltage_v")
    I = cols.get("current_a")
    if V is None or I is None or not np.isfinite(I).any() or len(t) < 10:
        return out
    mean_out = _mean_motor_output(cols, len(t))
    in_air = cols.get("in_air", np.full(len(t), np.nan))
    hover_txt = _hover_summary(V, I, mean_out, in_air)
    if hover_txt is not None:
        out.notes.append("hover-like: " + hover_txt)
    else:
        hover_txt = "no hover-like segment"
    if not (capacity_ah > 0):
        out.notes.append("current plausibility not checkable: pack capacity not configured")
        return out
    # On the ground with motors off or idling: the voltage is close to open-circuit.
    rest = (in_air != 1) & ~(mean_out >= HOVER_OUTPUT_RANGE[0]) & np.isfinite(V)
    if rest.sum() < 4:
        out.notes.append("current plausibility not checkable: no rest periods")
        return out
    tr = t[rest]
    v_start = float(np.median(V[rest][tr <= tr[0] + REST_WINDOW_S]))
    v_end = float(np.median(V[rest][tr >= tr[-1] - REST_WINDOW_S]))
    n_cells = cells if cells else max(1, int(math.ceil(np.nanmax(V) / (cell_full_v(chemistry) + CELL_FULL_MARGIN_V))))
    drop_cell = (v_start - v_end) / n_cells - REST_RECOVERY_MARGIN_V_PER_CELL
    if drop_cell <= 0:
        out.notes.append(f"current plausibility: rest voltage drop too small to check "
                         f"({v_start:.2f} -> {v_end:.2f} V)")
        return out
    min_ah = drop_cell / ocv_slope_max_v_per_soc(chemistry) * capacity_ah
    finite = np.isfinite(I)
    counted_ah = float(np.trapezoid(np.where(finite, I, 0.0), t)) / units.S_PER_H
    figures = (f"rest voltage {v_start:.2f} -> {v_end:.2f} V ({n_cells}S, {1000 * capacity_ah:.0f} mAh pack) "
               f"needs >= {1000 * min_ah:.0f} mAh, the current channel counts {1000 * counted_ah:.0f} mAh")
    if counted_ah < COUNTED_CHARGE_MIN_FRACTION * min_ah:
        reason = f"current channel reads implausibly low: {hover_txt}; {figures}"
        log.warning("%s: %s", where, reason)
        cols["current_a"] = np.full(len(t), np.nan)
        out.lacks["current_a"] = reason
        for k in ("consumed_ah", "consumed_wh"):
            if k in cols:  # counted from the same channel
                cols[k] = np.full(len(t), np.nan)
                out.lacks[k] = "integrated from the implausible current channel"
    else:
        out.notes.append("current plausibility ok: " + figures)
    return out
