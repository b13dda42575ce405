"""Scores of the foreign suite (pure numpy over :class:`benchmarks.foreign.run.ForeignResult`).

Relative error ``|pred - true| / true`` at the scored instants (once per second, takeoff + 60 s to end - 30 s);
pooled over flights. The predictors are compared on common instants: on each flight, the scored instants where
every predictor that answers on that flight gives a figure (a predictor that gives none on a flight, such as
``mission`` without a mission, is left out of that flight's intersection and has no figure for it). How often
each predictor answers at the scored instants is reported beside its errors (``answers``), so a predictor that
withholds a figure is seen, not hidden by the intersection. The headline's own targets (its median and p95, band
coverage, the last 20 %, false lows) are scored at every scored instant where the headline gives a figure
(``own_errors``), not only at the common ones: an instant another predictor leaves blank must not drop out of
our own score. Phases: first, middle and last third of each flight's
time from takeoff to its end; the last 20 % likewise. A *false low* is an instant where the headline p50
says under 30 s while more than 90 s remain (a needless low-battery return).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from benchmarks import accuracy as acc
from benchmarks.foreign.run import LABELS, MISCONFIGURED, OURS, PREDICTORS, ForeignResult

__all__ = [
    "PHASES", "LAST_FRACTION", "FALSE_LOW_SAYS_S", "FALSE_LOW_REMAINS_S", "TARGET_MEDIAN", "TARGET_RATIO_PX4",
    "TARGET_P95", "TARGET_COVERAGE", "TARGET_BATTERY_RATIO", "TARGET_LAST_MEDIAN", "PERSISTENCE_REFERENCE_WINDOW_S",
    "headline_key", "answers", "own_instants", "own_errors",
    "common_instants", "availability", "rel_errors", "stats", "coverage", "false_lows", "summarize_flight", "summarize",
    "targets",
]

PHASES = {"first third": (0.0, 1.0 / 3.0), "middle third": (1.0 / 3.0, 2.0 / 3.0), "last third": (2.0 / 3.0, 1.0)}
LAST_FRACTION = 0.8
FALSE_LOW_SAYS_S = 30.0
FALSE_LOW_REMAINS_S = 90.0
#: Issue 14 "Must show".
TARGET_MEDIAN = 0.05
TARGET_RATIO_PX4 = 1.0 / 3.0
TARGET_P95 = 0.15
TARGET_COVERAGE = (0.85, 0.95)
TARGET_BATTERY_RATIO = 0.5
TARGET_LAST_MEDIAN = 0.10


def headline_key(results: list[ForeignResult]) -> str:
    """``recent`` when the engine emits it, else ``current``."""
    has_recent = any(np.isfinite(r.pred["ours_recent"][r.in_window]).any() for r in results if not r.error)
    return "ours_recent" if has_recent else "ours_current"


def _scored(r: ForeignResult, mask: np.ndarray | None = None) -> np.ndarray:
    m = r.in_window & (r.true_s > 0)
    return m if mask is None else m & mask


def answers(r: ForeignResult, key: str) -> bool:
    """The predictor gives a figure at some scored instant of this flight."""
    return bool(np.isfinite(r.pred[key][_scored(r)]).any())


def common_instants(r: ForeignResult, mask: np.ndarray | None = None) -> np.ndarray:
    """The scored instants (and ``mask``) where every predictor that answers on this flight gives a figure."""
    m = _scored(r, mask)
    for k in PREDICTORS:
        if answers(r, k):
            m = m & np.isfinite(r.pred[k])
    return m


def availability(r: ForeignResult, key: str) -> tuple[int, int]:
    """(scored instants where the predictor gives a figure, scored instants)."""
    m = _scored(r)
    return int(np.isfinite(r.pred[key][m]).sum()), int(m.sum())


def rel_errors(r: ForeignResult, key: str, mask: np.ndarray | None = None) -> np.ndarray:
    """Relative errors at the common instants (empty when the predictor gives no figure on this flight)."""
    if not answers(r, key):
        return np.zeros(0)
    p = r.pred[key]
    m = common_instants(r, mask)
    return np.abs(p[m] - r.true_s[m]) / r.true_s[m]


def own_instants(r: ForeignResult, key: str, mask: np.ndarray | None = None) -> np.ndarray:
    """The scored instants (and ``mask``) where ``key`` gives a figure, whatever the others do."""
    return _scored(r, mask) & np.isfinite(r.pred[key])


def own_errors(r: ForeignResult, key: str, mask: np.ndarray | None = None) -> np.ndarray:
    """Relative errors of ``key`` at all its own scored instants (for its absolute targets)."""
    m = own_instants(r, key, mask)
    return np.abs(r.pred[key][m] - r.true_s[m]) / r.true_s[m]


def stats(e: np.ndarray) -> dict[str, Any]:
    if not len(e):
        return {"median": math.nan, "p95": math.nan, "n": 0}
    return {"median": float(np.median(e)), "p95": float(np.percentile(e, 95)), "n": int(len(e))}


def coverage(r: ForeignResult, key: str, mask: np.ndarray | None = None) -> tuple[int, int]:
    """(own scored instants inside the p05-p95 band, own scored instants with a band)."""
    lo, hi = r.bands[key]
    m = own_instants(r, key, mask) & np.isfinite(lo) & np.isfinite(hi)
    return int(((r.true_s[m] >= lo[m]) & (r.true_s[m] <= hi[m])).sum()), int(m.sum())


def false_lows(r: ForeignResult, key: str, mask: np.ndarray | None = None) -> int:
    """False lows at every scored instant where ``key`` gives a figure (a count of its own, not a comparison:
    the more instants, the stricter)."""
    p = r.pred[key]
    m = _scored(r, mask) & np.isfinite(p)
    return int(((p[m] < FALSE_LOW_SAYS_S) & (r.true_s[m] > FALSE_LOW_REMAINS_S)).sum())


def _phase_mask(r: ForeignResult, lo: float, hi: float) -> np.ndarray:
    f = r.flight_frac
    return (f >= lo) & ((f < hi) if hi < 1.0 else (f <= hi))


def _draws_row(r: ForeignResult) -> dict[str, Any]:
    d = r.draw
    w = d.wind.wind_ned_m_s
    return {"airframe": d.airframe, "curve": d.pack.curve, "capacity_factor": d.pack.capacity_factor,
            "r0_factor": d.pack.r0_factor, "temperature_c": d.pack.temperature_c, "thrust_factor": d.aero.thrust_factor,
            "torque_factor": d.aero.torque_factor, "drag_factor": d.aero.drag_factor,
            "esc_efficiency": (d.aero.esc_efficiency_low, d.aero.esc_efficiency_full),
            "current_gain": d.sensors.current_gain, "current_offset_a": d.sensors.current_offset_a,
            "voltage_offset_v": d.sensors.voltage_offset_v, "wind_m_s": math.hypot(w[0], w[1]),
            "turbulence_m_s": d.wind.turbulence_m_s, "mission": d.mission}


def summarize_flight(r: ForeignResult, head: str) -> dict[str, Any]:
    """One row of the per-flight table."""
    if r.error or not math.isfinite(r.end_s):
        return {"name": r.name, "set": r.set, "error": r.error or "; ".join(r.notes), "draws": _draws_row(r)}
    last = r.flight_frac >= LAST_FRACTION
    hits, tot = coverage(r, head) if head in OURS else (0, 0)
    return {"name": r.name, "set": r.set, "end_s": r.end_s - r.takeoff_s, "scored": int(_scored(r).sum()),
            "common": int(common_instants(r).sum()),
            "draws": _draws_row(r), "true_soc_at_end": r.true_soc_at_end, "notes": r.notes,
            "applied": r.applied, "coverage": hits / tot if tot else math.nan,
            "pred": {k: {**stats(rel_errors(r, k)), "answers": _fraction(*availability(r, k))} for k in PREDICTORS},
            "last20": {"median": stats(own_errors(r, head, last))["median"], "false_lows": false_lows(r, head, last),
                       "false_lows_whole_flight": false_lows(r, head)},
            "eval_wall_s": r.eval_wall_s}


def _fraction(hits: int, total: int) -> float:
    return hits / total if total else math.nan


def _pooled(results: list[ForeignResult], key: str, mask_fn=None) -> dict[str, Any]:
    es = [rel_errors(r, key, mask_fn(r) if mask_fn else None) for r in results]
    avail = [availability(r, key) for r in results]
    return {**stats(np.concatenate(es) if es else np.zeros(0)),
            "flights": sum(1 for e in es if len(e)),
            "answers": _fraction(sum(a for a, _ in avail), sum(n for _, n in avail))}


def _own_pooled(results: list[ForeignResult], key: str, mask_fn=None) -> dict[str, Any]:
    """``key``'s errors pooled over all its own scored instants (its absolute targets)."""
    es = [own_errors(r, key, mask_fn(r) if mask_fn else None) for r in results]
    return stats(np.concatenate(es) if es else np.zeros(0))


def _power(results: list[ForeignResult]) -> dict[str, Any]:
    """Energy over each horizon, pooled: in the air, from takeoff + SKIP_START_S to the truth's end."""
    from benchmarks.power_forecast import forecast_errors, pooled_errors, score_of

    out = {}
    for h in acc.ENERGY_HORIZONS_S:
        errs = [forecast_errors(r.forecast, h, (r.forecast.t_s >= r.takeoff_s + acc.SKIP_START_S)
                                & (r.forecast.t_s <= r.end_s)) for r in results]
        out[f"{h:.0f}"] = dataclasses.asdict(score_of(pooled_errors(errs, h)))
    return out


def summarize(results: list[ForeignResult]) -> dict[str, Any]:
    ok = [r for r in results if not r.error and math.isfinite(r.end_s)]
    full = [r for r in ok if r.set == "full"]
    bo = [r for r in ok if r.set == "battery_only"]
    head = headline_key(full)
    hits = sum(coverage(r, head)[0] for r in full)
    tot = sum(coverage(r, head)[1] for r in full)
    last = lambda r: r.flight_frac >= LAST_FRACTION  # noqa: E731
    return {
        "headline": head, "headline_label": LABELS[head],
        "overall": {k: _pooled(full, k) for k in PREDICTORS},
        "headline_own": _own_pooled(full, head),
        "coverage": hits / tot if tot else math.nan,
        "phases": {ph: {k: _pooled(full, k, lambda r, a=a, b=b: _phase_mask(r, a, b)) for k in PREDICTORS}
                   for ph, (a, b) in PHASES.items()},
        "last20": {"median": _own_pooled(full, head, last)["median"],
                   "false_lows": sum(false_lows(r, head, last(r)) for r in full),
                   "false_lows_whole_flight": sum(false_lows(r, head) for r in full)},
        "battery_only": {k: _pooled(bo, k) for k in PREDICTORS},
        "common_instants": {"full": sum(int(common_instants(r).sum()) for r in full),
                            "battery_only": sum(int(common_instants(r).sum()) for r in bo)},
        "power": _power(full),
        "per_flight": [summarize_flight(r, head) for r in results],
        "misconfigured": list(MISCONFIGURED),
    }


def targets(s: dict[str, Any], real_power: dict[str, Any] | None = None) -> list[tuple[str, str, bool | None]]:
    """The Must-show rows: (what, measured, met / not met / None = not measurable yet)."""
    ov, head = s["overall"], s["headline"]
    ours, px4, own = ov[head], ov["px4"], s["headline_own"]
    rows = [(f"foreign suite, {LABELS[head]}: median <= 1/3 of PX4's (common instants) and <= 5 % (all its instants)",
             f"{_p(own['median'])} (n {own['n']}); common instants {_p(ours['median'])} vs PX4 {_p(px4['median'])}",
             _ok(own["median"] <= TARGET_MEDIAN and ours["median"] <= TARGET_RATIO_PX4 * px4["median"], own, ours, px4)),
            (f"foreign suite, {LABELS[head]}: p95 <= 15 % (all its instants)", _p(own["p95"]),
             _ok(own["p95"] <= TARGET_P95, own)),
            ("p05-p95 band coverage between 85 and 95 %", _p(s["coverage"]),
             None if not math.isfinite(s["coverage"]) else TARGET_COVERAGE[0] <= s["coverage"] <= TARGET_COVERAGE[1])]
    bo, coul = s["battery_only"][head], s["battery_only"]["px4_coulomb"]
    rows.append((f"battery-only packs, {LABELS[head]}, time to the SoC limit: median <= 1/2 of PX4-style coulomb "
                 "counting's",
                 f"{_p(bo['median'])} vs {_p(coul['median'])}" if bo["n"] and coul["n"] else
                 "no battery-only pack scored",
                 _ok(bo["median"] <= TARGET_BATTERY_RATIO * coul["median"], bo, coul)))
    l20 = s["last20"]
    rows.append(("last 20 % of each flight: median <= 10 %", _p(l20["median"]),
                 None if not math.isfinite(l20["median"]) else l20["median"] <= TARGET_LAST_MEDIAN))
    rows.append(("no instant where the p50 says < 30 s while > 90 s remain",
                 f"{l20['false_lows_whole_flight']} instants ({l20['false_lows']} in the last 20 %)",
                 l20["false_lows_whole_flight"] == 0 if ours["n"] else None))
    for where, pw in (("foreign suite", s["power"]), ("real PX4 log", real_power)):
        for h, better in (("10", False), ("60", True)):
            d = (pw or {}).get(h)
            if d is not None:
                rows += _power_rows(where, h, better, d)
    return rows


#: The persistence the issue measured against: the measured mean power of the last 15 s (the ``current``
#: window), fixed before any figure was seen. The strongest window per horizon is chosen after the fact on the
#: scored instants themselves, so it is a stricter row beside it, not the reference.
PERSISTENCE_REFERENCE_WINDOW_S = 15.0


def _power_rows(where: str, h: str, better: bool, d: dict[str, Any]) -> list[tuple[str, str, bool | None]]:
    """The forecast rows of one place and horizon: against the reference persistence, then the strongest."""
    cmp = "<" if better else "<="
    ref = d["persistence_medians"].get(f"{PERSISTENCE_REFERENCE_WINDOW_S:g}", math.nan)

    def ok(other: float) -> bool | None:
        if not d["n"] or not math.isfinite(other):
            return None
        return d["ours_median"] < other if better else d["ours_median"] <= other

    return [(f"{where}: energy forecast over {h} s {cmp} persistence (median; the measured mean of the last "
             f"{PERSISTENCE_REFERENCE_WINDOW_S:g} s)", f"{_p(d['ours_median'], 2)} vs {_p(ref, 2)}", ok(ref)),
            (f"{where}: the same against the strongest persistence window (chosen after the fact; stricter)",
             f"{_p(d['ours_median'], 2)} vs {_p(d['persistence_median'], 2)} (last {d['persistence_window_s']:g} s)",
             ok(d["persistence_median"]))]


def _ok(cond: bool, *parts: dict[str, Any]) -> bool | None:
    return None if any(not p["n"] for p in parts) else bool(cond)


def _p(x: float, nd: int = 1) -> str:
    return f"{100 * x:.{nd}f} %" if x is not None and math.isfinite(x) else "—"
