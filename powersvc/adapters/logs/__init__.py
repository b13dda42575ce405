"""Flight-log sources: MAVLink ``.tlog``, ArduPilot DataFlash (``.bin`` / text ``.log``), PX4 ``.ulg``.

``open_log(path)`` picks the reader by magic bytes (extension only as a tie-breaker) and returns a
``LogSource``: iterate it for ``TelemetrySample``s in time order; ``.capabilities`` says what the
log has and lacks (with reasons), ``.errors`` where reading stopped or skipped and why,
``.n_messages`` raw records parsed, ``.duration_s``. Bad data never raises mid-iteration;
``LogError`` is raised by ``open_log`` only when nothing usable is in the file.

Emit rules (docs/sources.md):
  * ``.tlog``: the MAVLink emit rule of ``mavlink_decode`` (BATTERY_STATUS, SYS_STATUS fallback,
    LOCAL_POSITION_NED), one assembler per system id.
  * DataFlash and ULog: one sample per battery record (CURR/BAT, battery_status), carrying the
    latest record of every other topic at or before that time (searchsorted, never a later record
    and never interpolated); a record older than ``MAX_KINEMATIC_AGE_S`` counts as unknown.

Modules: ``base`` (errors, the ``LogSource`` base), ``tlog``, ``dataflash``, ``ulog``, ``columnar``
(the merge onto battery records shared by DataFlash and ULog), ``plausibility`` (time, range and
current plausibility checks). Every reader is a ``Source`` (:mod:`powersvc.adapters.source`):
iterate it, or ``poll`` it for the same samples in batches.
"""
from __future__ import annotations

import logging
import os

from powersvc.adapters.logs.base import LogAccessError, LogError, LogSource, ReadError
from powersvc.adapters.logs.columnar import MAX_KINEMATIC_AGE_S, ColumnarSource
from powersvc.adapters.logs.dataflash import DATAFLASH_BIN_HEAD, DATAFLASH_TEXT_HEAD, DataFlashScan, DataFlashSource
from powersvc.adapters.logs.plausibility import time_keep_mask
from powersvc.adapters.logs.tlog import TLOG_TS_MAX_US, TLOG_TS_MIN_US, TlogSource, looks_like_tlog
from powersvc.adapters.logs.ulog import ULOG_HEADER_LEN, ULOG_MAGIC, ULOG_MAX_MSG_SIZE, ULogSource

__all__ = [
    "DATAFLASH_BIN_HEAD",
    "DATAFLASH_TEXT_HEAD",
    "MAX_KINEMATIC_AGE_S",
    "TLOG_TS_MAX_US",
    "TLOG_TS_MIN_US",
    "ULOG_HEADER_LEN",
    "ULOG_MAGIC",
    "ULOG_MAX_MSG_SIZE",
    "ColumnarSource",
    "DataFlashScan",
    "DataFlashSource",
    "LogAccessError",
    "LogError",
    "LogSource",
    "ReadError",
    "TlogSource",
    "ULogSource",
    "open_log",
    "time_keep_mask",
]

log = logging.getLogger(__name__)


def _sniff(path: str) -> str:
    """The format of a log by its first bytes (magic), by its extension when they are damaged."""
    with open(path, "rb") as f:
        head = f.read(64)
    if not head:
        raise LogError(f"{path}: empty file")
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    if head.startswith(DATAFLASH_TEXT_HEAD):
        return "dataflash"
    if head.startswith(DATAFLASH_BIN_HEAD):
        return "dataflash"
    if looks_like_tlog(head):
        return "tlog"
    ext = os.path.splitext(path)[1].lower()
    # Damaged start: fall back on the extension (the reader then resyncs or reports).
    return {".tlog": "tlog", ".bin": "dataflash", ".log": "dataflash", ".ulg": "ulog"}.get(ext, "unknown")


def open_log(path: str | os.PathLike, *, skip_fields: frozenset[str] | set[str] = frozenset(),
             chemistry: str | None = None) -> LogSource:
    """Open a flight log by content (magic bytes), extension as fallback. Raises LogError if unusable.

    ``skip_fields``: sample fields the consumer does not read; a .tlog reader then leaves the
    messages that feed only those fields undecoded (``mavlink_decode.ONLY_FIELDS_OF_MSG_ID``; their
    sample values stay unknown, the capabilities still list them as present). The columnar
    readers read their topics anyway. ``chemistry``: the pack's (the profile's), for the columnar readers'
    current check (``plausibility.check_current_plausibility``: the cell count from its full voltage)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise LogAccessError(f"{path}: no such file")
    if not os.path.isfile(path):
        raise LogAccessError(f"{path}: not a regular file")
    try:
        kind = _sniff(path)
        if kind == "ulog":
            src: LogSource = ULogSource(path, chemistry=chemistry)
        elif kind == "dataflash":
            src = DataFlashSource(path, chemistry=chemistry)
        elif kind == "tlog":
            src = TlogSource(path, skip_fields=frozenset(skip_fields))
        else:
            raise LogError(f"{path}: unknown log format (no ULog/DataFlash/tlog signature)")
    except OSError as e:  # permission denied, I/O error: one line, not a traceback
        raise LogAccessError(f"{path}: cannot read: {e.strerror or e}") from e
    for e in src.errors:
        log.warning("%s: %s (offset=%s, message=%s)", path, e.reason, e.offset, e.message_index)
    return src

