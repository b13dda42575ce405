"""Columnar logs (DataFlash, ULog): per-topic arrays merged onto the battery record times.

One sample per battery record (CURR/BAT, battery_status), carrying the latest record of every other
topic at or before that time (``asof``: searchsorted, never a later record and never interpolated);
a record older than ``MAX_KINEMATIC_AGE_S`` counts as unknown.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from powersvc.adapters.logs.base import BOOL_FIELDS, SAMPLE_FIELDS, TUPLE_FIELDS, VECTOR_FIELDS, LogSource
from powersvc.adapters.logs.plausibility import (
    PERIODIC_MIN_ROWS, check_current_plausibility, check_ranges, time_keep_mask,
)
from powersvc.samples import CLOCK_JUMP_S, SourceCapabilities, TelemetrySample

__all__ = ["ColumnarSource", "MAX_KINEMATIC_AGE_S", "Topic", "asof"]

#: A kinematic record older than this at a battery record's time is treated as unknown
#: (topics at 5-20 Hz in both real logs; 1 s covers gaps of several periods, not a stopped topic).
MAX_KINEMATIC_AGE_S = 1.0


@dataclass
class Topic:
    """One topic of a columnar log: its record times (s) and columns (file order)."""

    t_s: np.ndarray
    cols: dict[str, np.ndarray] = field(default_factory=dict)


def asof(topic: Topic | None, t_query: np.ndarray, cols: list[str], max_age_s: float | None
         ) -> dict[str, np.ndarray]:
    """Latest topic values at or before each query time (NaN before the first / when too old)."""
    n = len(t_query)
    if topic is None or len(topic.t_s) == 0:
        return {c: np.full(n, np.nan) for c in cols}
    order = np.argsort(topic.t_s, kind="stable")
    tt = topic.t_s[order]
    idx = np.searchsorted(tt, t_query, side="right") - 1
    ok = idx >= 0
    if max_age_s is not None:
        ok &= (t_query - tt[np.clip(idx, 0, None)]) <= max_age_s
    out = {}
    for c in cols:
        v = np.asarray(topic.cols[c], dtype=float)[order]
        r = np.full(n, np.nan)
        r[ok] = v[idx[ok]]
        out[c] = r
    return out


class ColumnarSource(LogSource):
    """Holds merged columns: scalar fields (N,), vector fields (N, k), bool fields as 0/1/NaN
    (``base.VECTOR_FIELDS``, ``BOOL_FIELDS``, ``TUPLE_FIELDS``). A reader fills ``t_s`` (the battery
    record times), ``cols``, ``_lacks`` and ``_notes``, then runs ``check_ranges`` and, with a pack
    capacity, ``check_current_plausibility``."""

    def __init__(self, path: str, *, chemistry: str | None = None) -> None:
        super().__init__(path)
        #: The pack's chemistry where the caller knows it (the profile's): the current check's cell count.
        self.chemistry = chemistry
        self.t_s = np.zeros(0)
        self.cols: dict[str, np.ndarray] = {}
        self.vehicle = os.path.splitext(os.path.basename(self.path))[0]
        self._lacks: dict[str, str] = {}
        self._notes: list[str] = []

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def length(self) -> int | None:
        """One sample per battery record: all known after opening."""
        return len(self.t_s)

    def __iter__(self) -> Iterator[TelemetrySample]:
        n = len(self.t_s)
        names = [k for k in SAMPLE_FIELDS if k in self.cols]
        # Pre-convert to Python lists once: per-row numpy indexing would dominate the cost.
        lists: dict[str, list] = {}
        for k in names:
            a = self.cols[k]
            if k in BOOL_FIELDS:
                lists[k] = [None if not math.isfinite(x) else bool(x) for x in a.tolist()]
            elif k in VECTOR_FIELDS or k in TUPLE_FIELDS:
                lists[k] = [tuple(r) for r in a.tolist()]
            elif k == "mission_seq":
                lists[k] = [int(x) if math.isfinite(x) else -1 for x in a.tolist()]
            else:
                lists[k] = a.tolist()
        t = self.t_s.tolist()
        veh = self.vehicle
        # One row per battery record: every sample carries a new battery measurement.
        for i in range(n):
            yield TelemetrySample(t_s=t[i], vehicle=veh, battery_t_s=t[i], **{k: lists[k][i] for k in names})

    def _compute_capabilities(self) -> SourceCapabilities:
        caps = SourceCapabilities(name=f"{self.kind} {os.path.basename(self.path)}")
        for k in SAMPLE_FIELDS:
            a = self.cols.get(k)
            if k == "battery_t_s" and len(self.t_s):
                caps.has.add(k)  # one sample per battery record: each carries its own measurement time
            elif k in self._lacks:
                caps.lacks[k] = self._lacks[k]
            elif a is not None and a.size and np.isfinite(a).any():
                caps.has.add(k)
            else:
                caps.lacks[k] = "not in this log" if a is None else "present but unknown throughout"
        caps.notes.extend(self._notes)
        return caps

    # ---------------------------------------------------------------------- validation at the edge
    def clean_times(self, topics: dict[str, Topic]) -> dict[str, Topic]:
        """Drop the rows of each topic whose time cannot be trusted (``time_keep_mask``); the sparse
        topics keep only rows within ``CLOCK_JUMP_S`` of the periodic topics' span."""
        keeps = {name: time_keep_mask(tp.t_s, self.drops, name, periodic=len(tp.t_s) >= PERIODIC_MIN_ROWS)
                 for name, tp in topics.items()}
        spans = [(tp.t_s[keeps[k]].min(), tp.t_s[keeps[k]].max()) for k, tp in topics.items()
                 if len(tp.t_s) >= PERIODIC_MIN_ROWS and keeps[k].any()]
        if spans:
            lo = min(a for a, _ in spans) - CLOCK_JUMP_S
            hi = max(b for _, b in spans) + CLOCK_JUMP_S
            for k, tp in topics.items():
                if len(tp.t_s) < PERIODIC_MIN_ROWS:
                    out = keeps[k] & ((tp.t_s < lo) | (tp.t_s > hi))
                    self.drops.drop("time jump", k, int(out.sum()))
                    keeps[k] &= ~out
        out: dict[str, Topic] = {}
        for k, tp in topics.items():
            m = keeps[k]
            out[k] = tp if m.all() else Topic(tp.t_s[m], {c: np.asarray(v)[m] for c, v in tp.cols.items()})
        return out

    def check_ranges(self) -> None:
        """Every field column against its physical range (``plausibility.check_ranges``)."""
        check_ranges(self.cols, self.drops)

    def check_current_plausibility(self, capacity_ah: float, cells: int | None = None) -> None:
        """Flag a current channel that counts far less charge than the voltage drop demands
        (``plausibility.check_current_plausibility``): its notes and the fields made unknown."""
        found = check_current_plausibility(self.t_s, self.cols, capacity_ah, self.path, chemistry=self.chemistry,
                                           cells=cells)
        self._notes.extend(found.notes)
        self._lacks.update(found.lacks)
