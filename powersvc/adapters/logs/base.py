"""What every flight-log reader shares: its errors, the ``LogSource`` base (iteration and ``poll``
as a ``Source``), and the sample fields a reader fills in."""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from typing import Any, Iterator

from powersvc.adapters.source import SourceBase
from powersvc.core.limits import DropCounter
from powersvc.samples import MEASURED_FIELDS, SourceCapabilities, TelemetrySample

__all__ = [
    "BOOL_FIELDS",
    "LOG_POLL_BATCH",
    "MAX_LISTED_SKIPS",
    "LogAccessError",
    "LogError",
    "LogSource",
    "ReadError",
    "SAMPLE_FIELDS",
    "TUPLE_FIELDS",
    "VECTOR_FIELDS",
    "field_present",
]

log = logging.getLogger(__name__)

#: Samples a log's ``poll()`` returns at most: a batch spares a call per sample, and is small
#: enough (a second or so of a 100-200 Hz log) that a consumer's per-batch work stays fine-grained.
LOG_POLL_BATCH = 256
#: At most this many skipped regions are listed one by one in ``.errors``; the rest are summed.
MAX_LISTED_SKIPS = 20
#: The sample fields a reader fills in (all but time, vehicle and segment), in field order.
SAMPLE_FIELDS = MEASURED_FIELDS
#: How a columnar reader holds the sample fields that are not plain floats: vectors as (N, width)
#: columns, booleans as 0/1/NaN, per-motor tuples as (N, motors) columns.
VECTOR_FIELDS: dict[str, int] = {"pos_ned_m": 3, "vel_ned_m_s": 3, "acc_ned_m_s2": 3, "q_wxyz": 4,
                                 "rates_frd_rad_s": 3, "accel_frd_m_s2": 3}
BOOL_FIELDS = ("armed", "in_air")
TUPLE_FIELDS = ("esc_rpm", "esc_voltage_v", "esc_current_a", "motor_outputs")

class LogError(Exception):
    """Nothing usable could be read from the file (empty, garbage, unknown format)."""


class LogAccessError(LogError):
    """The file could not be opened or read at all (permission denied, I/O error, not a file)."""


@dataclass(frozen=True)
class ReadError:
    """Where reading skipped or stopped, and why."""

    reason: str
    offset: int | None = None  # byte offset in the file
    message_index: int | None = None  # index of the raw record where it happened


class LogSource(SourceBase):
    """Base class: a finite, time-ordered stream of TelemetrySample (iterate it, or ``poll`` it as
    a ``Source``: the same samples in the same order, in batches)."""

    kind = "log"

    def __init__(self, path: str) -> None:
        self.path = str(path)
        self.errors: list[ReadError] = []
        self.n_messages = 0
        #: Bytes skipped while resynchronising past corruption (binary formats that resync).
        self.skipped_bytes = 0
        #: Values and rows refused by the range and time checks, counted by reason.
        self.drops = DropCounter(f"log {os.path.basename(self.path)}", logger=log)
        self.duration_s = math.nan
        self._capabilities: SourceCapabilities | None = None
        self._reader: Iterator[TelemetrySample] | None = None  # the pass ``poll`` reads
        self._lookahead: TelemetrySample | None = None  # its next sample (None: at the end)

    def __iter__(self) -> Iterator[TelemetrySample]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _poll_reader(self) -> Iterator[TelemetrySample]:
        if self._reader is None:
            self._reader = iter(self)
            self._lookahead = next(self._reader, None)
        return self._reader

    def poll(self, timeout_s: float = 0.0) -> list[TelemetrySample]:
        """The next ``LOG_POLL_BATCH`` samples in log order (fewer at the end, none after it); a log
        never waits (``timeout_s`` is not used). The pass ends, and its counts are final, when the
        last sample has been returned."""
        reader = self._poll_reader()
        out: list[TelemetrySample] = []
        while self._lookahead is not None and len(out) < LOG_POLL_BATCH:
            out.append(self._lookahead)
            self._lookahead = next(reader, None)
        return out

    def pending(self) -> bool:
        """True while ``poll`` has samples left."""
        self._poll_reader()
        return self._lookahead is not None

    @property
    def capabilities(self) -> SourceCapabilities:
        if self._capabilities is None:
            self._capabilities = self._compute_capabilities()
        return self._capabilities

    def _compute_capabilities(self) -> SourceCapabilities:  # pragma: no cover - abstract
        raise NotImplementedError

    def mission_items(self) -> list:
        """Mission items stored in the log (MISSION_ITEM_INT / CMD); may be empty."""
        return []

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {os.path.basename(self.path)} n_messages={self.n_messages} " \
               f"duration_s={self.duration_s:.1f} errors={len(self.errors)}>"


def field_present(value: Any) -> bool:
    """Whether a sample field's value is known (NaN, None, -1 and empty tuples are unknown)."""
    if value is None:
        return False
    if isinstance(value, tuple):
        return any(isinstance(x, float) and math.isfinite(x) for x in value)
    if isinstance(value, bool):
        return True
    if isinstance(value, int):
        return value >= 0  # mission_seq -1 = unknown
    return isinstance(value, float) and math.isfinite(value)
