"""The numbers a report plots, per vehicle, as typed numpy series (from the prediction records and the
log's own samples)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from powersvc.report.landing import Landing, landing_time, time_to_landing_s

__all__ = ["SCENARIOS", "Band", "RecordSeries", "SampleSeries", "VehicleReport"]

#: The scenarios of ``time_remaining_s`` in the order a ground station shows them (docs/schema.md:
#: ``recent`` first, the one to display).
SCENARIOS = ("recent", "current", "hover", "mission", "return")


def _num(x: Any) -> float:
    """A record's number (None: unknown) as a float, NaN when unknown."""
    return math.nan if x is None else float(x)


@dataclass(frozen=True)
class Band:
    """One scenario's p05/p50/p95 over the records, s (NaN where unknown)."""

    p05: np.ndarray
    p50: np.ndarray
    p95: np.ndarray

    @property
    def known(self) -> bool:
        return bool(np.isfinite(self.p50).any())


@dataclass(frozen=True)
class RecordSeries:
    """The prediction records of one vehicle as arrays over the record time ``t_s``."""

    t_s: np.ndarray
    bands: dict[str, Band]
    measured_w: np.ndarray
    model_w: np.ndarray
    model_corrected_w: np.ndarray
    soc: np.ndarray
    soc_sigma: np.ndarray
    #: The flags of each record (``stale`` included when the record is stale).
    flags: tuple[tuple[str, ...], ...]

    @classmethod
    def of(cls, records: Sequence[Mapping[str, Any]]) -> "RecordSeries":
        def col(get) -> np.ndarray:
            return np.array([_num(get(r)) for r in records], dtype=float)

        def band(k: str) -> Band:
            return Band(*(col(lambda r, q=q: ((r.get("time_remaining_s") or {}).get(k) or {}).get(q))
                          for q in ("p05", "p50", "p95")))

        power = lambda q: col(lambda r: (r.get("power_w") or {}).get(q))  # noqa: E731
        return cls(t_s=col(lambda r: r.get("t_s")), bands={k: band(k) for k in SCENARIOS},
                   measured_w=power("measured"), model_w=power("model"), model_corrected_w=power("model_corrected"),
                   soc=col(lambda r: r.get("soc")), soc_sigma=col(lambda r: r.get("soc_sigma")),
                   flags=tuple(tuple(r.get("flags") or ()) for r in records))

    def flag_names(self) -> list[str]:
        """Every flag seen, in order of first appearance."""
        return list(dict.fromkeys(f for fl in self.flags for f in fl))


@dataclass
class SampleSeries:
    """The log's own samples of one vehicle on the records' clock: seconds since the vehicle's first
    timed sample, continuous across clock segments as the engine's (``powersvc.engine``)."""

    t_s: list[float] = field(default_factory=list)
    in_air: list[float] = field(default_factory=list)
    armed: list[float] = field(default_factory=list)
    _t0_s: float = math.nan
    _offset_s: float = 0.0
    _segment: int | None = None

    def add(self, t_vehicle_s: float, segment: int | None, in_air: bool | None, armed: bool | None) -> None:
        if not math.isfinite(self._t0_s):
            self._t0_s, self._segment = t_vehicle_s, segment
        elif segment != self._segment:  # a new clock segment: the clock goes on from the last sample
            self._segment = segment
            self._offset_s = (self.t_s[-1] if self.t_s else 0.0) - (t_vehicle_s - self._t0_s)
        self.t_s.append(t_vehicle_s - self._t0_s + self._offset_s)
        self.in_air.append(math.nan if in_air is None else float(in_air))
        self.armed.append(math.nan if armed is None else float(armed))

    def landing(self) -> Landing:
        return landing_time(np.array(self.t_s), np.array(self.in_air), np.array(self.armed))


@dataclass(frozen=True)
class VehicleReport:
    """What the report shows of one vehicle."""

    vehicle: str
    records: RecordSeries
    landing: Landing

    @property
    def true_left_s(self) -> np.ndarray:
        """The true time to landing at each record."""
        return time_to_landing_s(self.records.t_s, self.landing)
