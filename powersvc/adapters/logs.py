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
"""
from __future__ import annotations

import contextlib
import io
import logging
import math
import mmap
import os
import re
import struct
import warnings
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters.mavlink_decode import mavlink
from powersvc.adapters.source import SourceBase
from powersvc.core import limits, units
from powersvc.core.limits import DropCounter
from powersvc import samples
from powersvc.samples import CLOCK_JUMP_S, MissionProgress, SourceCapabilities, TelemetrySample

log = logging.getLogger(__name__)

ULOG_MAGIC = b"ULog\x01\x12\x35"
DATAFLASH_BIN_HEAD = b"\xa3\x95"
DATAFLASH_TEXT_HEAD = b"FMT, "
#: A .tlog record is an 8-byte big-endian UNIX time in microseconds, then one MAVLink packet.
#: Plausible range 2000-01-01 .. 2100-01-01 separates real records from garbage.
TLOG_TS_MIN_US = 946_684_800 * 1_000_000
TLOG_TS_MAX_US = 4_102_444_800 * 1_000_000
#: A kinematic record older than this at a battery record's time is treated as unknown
#: (topics at 5-20 Hz in both real logs; 1 s covers gaps of several periods, not a stopped topic).
MAX_KINEMATIC_AGE_S = 1.0

# --- current plausibility check (DataFlash/ULog with a configured pack capacity) -------------
#: Fully charged LiPo cell voltage, V (used to count cells from the first rest voltage).
LIPO_CELL_FULL_V = 4.2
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
#: Samples a log's ``poll()`` returns at most: a batch spares a call per sample, and is small
#: enough (a second or so of a 100-200 Hz log) that a consumer's per-batch work stays fine-grained.
LOG_POLL_BATCH = 256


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


# ============================================================================================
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


def _field_present(value: Any) -> bool:
    if value is None:
        return False
    if isinstance(value, tuple):
        return any(isinstance(x, float) and math.isfinite(x) for x in value)
    if isinstance(value, bool):
        return True
    if isinstance(value, int):
        return value >= 0  # mission_seq -1 = unknown
    return isinstance(value, float) and math.isfinite(value)


_SAMPLE_FIELDS = tuple(md._SAMPLE_DEFAULTS)


# ============================================================================================
# .tlog
class TlogSource(LogSource):
    """MAVLink telemetry log (8-byte timestamp + packet, repeated), decoded with mavlink_decode.

    Framing is done here on the raw bytes (one pass, no decoding); only the message ids the
    decoder uses are CRC-checked and decoded, which is what keeps it fast.
    """

    kind = "tlog"

    def __init__(self, path: str, *, skip_fields: frozenset[str] = frozenset()) -> None:
        super().__init__(path)
        #: Messages feeding only fields in ``skip_fields`` are framed but not decoded (a consumer
        #: that does not read those fields, like the replay, saves their decoding).
        self.skip_fields = frozenset(skip_fields)
        self._skipped_ids = frozenset(i for i, f in md.ONLY_FIELDS_OF_MSG_ID.items() if f <= self.skip_fields)
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                raise LogError(f"{self.path}: empty file")
            self._buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        self._scan()
        self._decoder_stats: dict[str, int] = {}
        #: (samples, fields present, vehicles) of the last complete iteration.
        self._content: tuple[int, set[str], set[str]] | None = None
        self._decoder: md.MavlinkDecoder | None = None  # of the latest pass

    @property
    def decoder(self) -> md.MavlinkDecoder | None:
        """The MAVLink decoder of the latest pass over the log (None before the first)."""
        return self._decoder

    def mission_progress(self, vehicle: str) -> MissionProgress | None:
        """The vehicle's last MISSION_CURRENT read so far in the latest pass."""
        a = self._decoder.assemblers.get(int(vehicle)) if self._decoder is not None and vehicle.isdigit() else None
        return a.mission_progress if a is not None else None

    def _frames(self, errors: list[ReadError] | None) -> Iterator[tuple[int, int, int, int]]:
        """Walk the records: yields (record offset, packet length, msgid, t_us); no decoding.

        Unframed bytes are skipped by resynchronising on <plausible timestamp><magic>; each skip and
        a cut at the end is appended to ``errors`` (when given)."""
        buf = self._buf
        n = len(buf)
        pos = 0
        k = 0
        from_bytes = int.from_bytes
        while pos + 9 <= n:
            magic = buf[pos + 8]
            total = -1
            msgid = -1
            if magic == 0xFD and pos + 18 <= n:
                total = 12 + buf[pos + 9] + (13 if buf[pos + 10] & 1 else 0)
                msgid = buf[pos + 15] | (buf[pos + 16] << 8) | (buf[pos + 17] << 16)
            elif magic == 0xFE and pos + 14 <= n:
                total = 8 + buf[pos + 9]
                msgid = buf[pos + 13]
            t_us = from_bytes(buf[pos:pos + 8], "big")
            if total < 0 or not (TLOG_TS_MIN_US <= t_us <= TLOG_TS_MAX_US):
                if total < 0 and pos + 18 > n and magic in (0xFD, 0xFE):
                    if errors is not None:
                        errors.append(ReadError(f"reading stopped at byte {pos}: truncated record at end of file",
                                                pos, k))
                    return
                nxt = self._resync(pos + 1)
                if errors is not None:
                    errors.append(ReadError(f"unframed bytes: skipped {(nxt if nxt >= 0 else n) - pos} bytes",
                                            pos, k))
                if nxt < 0:
                    return
                pos = nxt
                continue
            if pos + 8 + total > n:
                if errors is not None:
                    errors.append(ReadError(f"reading stopped at byte {pos}: truncated record at end of file "
                                            f"({n - pos} of {8 + total} bytes)", pos, k))
                return
            yield pos, total, msgid, t_us
            k += 1
            pos += 8 + total

    def _scan(self) -> None:
        used = md.USED_MSG_IDS - self._skipped_ids
        mission_ids = (mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT, mavlink.MAVLINK_MSG_ID_MISSION_ITEM,
                       mavlink.MAVLINK_MSG_ID_MISSION_COUNT)
        offs: list[int] = []  # offset of the packet (after the timestamp) of used messages
        lens: list[int] = []
        ts: list[int] = []
        moffs: list[tuple[int, int, int]] = []
        present: set[int] = set()
        frames = 0
        chained: list[int] = []  # times of records that follow the previous one without a gap
        prev_end = -1
        for pos, total, msgid, t_us in self._frames(self.errors):
            frames += 1
            present.add(msgid)
            if pos == prev_end:
                chained.append(t_us)
            prev_end = pos + 8 + total
            if msgid in used:
                offs.append(pos + 8)
                lens.append(total)
                ts.append(t_us)
            elif msgid in mission_ids:
                moffs.append((pos + 8, total, msgid))
        self.n_messages = frames
        self._offs = np.asarray(offs, dtype=np.int64)
        self._lens = np.asarray(lens, dtype=np.int32)
        self._ts_us = np.asarray(ts, dtype=np.int64)
        self._mission_offs = moffs
        self._present_ids = present
        if frames == 0 or len(offs) == 0:
            raise LogError(f"{self.path}: no MAVLink telemetry records found ({frames} framed records)")
        if not self._any_packet_decodes():
            raise LogError(f"{self.path}: none of the {len(offs)} framed telemetry packets decodes (bad CRC): "
                           "not a MAVLink log")
        # Before decoding: from the records framed back to back (a record found alone in garbage
        # carries a random time stamp), their clock checked as a log's; exact after iterating.
        self.duration_s = self._span_s(units.us_to_s(np.asarray(chained, dtype=float)), None)

    def iter_messages(self, msg_ids: set[int] | frozenset[int] | None = None) -> Iterator[tuple[float, Any]]:
        """(log time s, decoded pymavlink message) for every record with an id in ``msg_ids``
        (all ids when None), in file order. Bad packets are skipped (not re-reported)."""
        mav = md.new_mavlink()
        decode = mav.decode
        buf = self._buf
        for pos, total, msgid, t_us in self._frames(None):
            if msg_ids is not None and msgid not in msg_ids:
                continue
            try:
                yield t_us * 1e-6, decode(bytearray(buf[pos + 8:pos + 8 + total]))
            except mavlink.MAVError:
                continue

    def _resync(self, start: int) -> int:
        """Next offset >= start where a plausible timestamp is followed by a MAVLink magic byte."""
        buf = self._buf
        n = len(buf)
        pos = start
        while True:
            cands = [c for c in (buf.find(b"\xfd", pos + 8), buf.find(b"\xfe", pos + 8)) if c >= 0]
            if not cands:
                return -1
            c = min(cands)
            p = c - 8
            if p + 9 <= n and TLOG_TS_MIN_US <= int.from_bytes(buf[p:p + 8], "big") <= TLOG_TS_MAX_US:
                return p
            pos = p + 1

    def _any_packet_decodes(self) -> bool:
        """One telemetry packet passes its CRC (the first, in a real log; garbage frames few)."""
        decode = md.new_mavlink().decode
        for o, ln in zip(self._offs.tolist(), self._lens.tolist()):
            try:
                decode(bytearray(self._buf[o:o + ln]))
                return True
            except mavlink.MAVError:
                continue
        return False

    @staticmethod
    def _span_s(t_s: np.ndarray, drops: DropCounter | None) -> float:
        """Span of a record clock after the log time checks (``_time_keep_mask``); NaN if empty."""
        keep = _time_keep_mask(t_s, drops, "tlog record time", periodic=True)
        return float(t_s[keep].max() - t_s[keep].min()) if keep.any() else math.nan

    def __iter__(self) -> Iterator[TelemetrySample]:
        mav = md.new_mavlink()
        dec = self._decoder = md.MavlinkDecoder()
        t_ok: list[int] = []  # log times of the packets that decoded (CRC good)
        self.drops = DropCounter(f"log {os.path.basename(self.path)}", logger=log)  # counts of this pass
        buf = self._buf
        decode = mav.decode
        handle = dec.decode
        n_crc = 0
        # What the samples carry, noted on the way (a field leaves the list once seen), so the
        # capabilities after a full iteration need no second pass over the file.
        unseen = list(_SAMPLE_FIELDS)
        seen: set[str] = set()
        vehicles: set[str] = set()
        n = 0
        for i, (o, ln, t_us) in enumerate(zip(self._offs.tolist(), self._lens.tolist(), self._ts_us.tolist())):
            try:
                msg = decode(bytearray(buf[o:o + ln]))
            except mavlink.MAVError as e:
                n_crc += 1
                if n_crc <= 20:  # do not flood .errors with one entry per bad packet
                    self.errors.append(ReadError(f"bad packet skipped: {e}", o - 8, i))
                continue
            t_ok.append(t_us)
            s = handle(msg, t_us * 1e-6)
            if s is not None:
                n += 1
                vehicles.add(s.vehicle)
                new = [k for k in unseen if _field_present(getattr(s, k))]
                if new:
                    seen.update(new)
                    unseen = [k for k in unseen if k not in seen]
                yield s
        self._decoder_stats = {"bad_packets": n_crc, "segments_started": dec.segments_started,
                               "ignored_component": dec.n_ignored_component}
        for k, v in dec.drops.counts.items():  # the decoder's range checks (logged there already)
            self.drops.counts[k] = self.drops.counts.get(k, 0) + v
        self._content = (n, seen, vehicles)
        # The log's span over the packets that decoded, its clock checked (never negative).
        self.duration_s = self._span_s(units.us_to_s(np.asarray(t_ok, dtype=float)), self.drops)

    def _compute_capabilities(self) -> SourceCapabilities:
        caps = SourceCapabilities(name=f"tlog {os.path.basename(self.path)}")
        if self._content is None:  # not iterated to the end yet: one pass now
            for _ in self:
                pass
        n, seen, vehicles = self._content
        caps.has = set(seen)
        ids = self._present_ids
        why = {
            "voltage_v": ((147, 1), "no BATTERY_STATUS/SYS_STATUS"),
            "current_a": ((147, 1), "no BATTERY_STATUS/SYS_STATUS"),
            "consumed_ah": ((147,), "no BATTERY_STATUS"),
            "consumed_wh": ((147,), "no BATTERY_STATUS"),
            "autopilot_remaining": ((147, 1), "no BATTERY_STATUS/SYS_STATUS"),
            "autopilot_time_remaining_s": ((147,), "no BATTERY_STATUS"),
            "pos_ned_m": ((32,), "no LOCAL_POSITION_NED"),
            "vel_ned_m_s": ((32, 33), "no LOCAL_POSITION_NED/GLOBAL_POSITION_INT"),
            "acc_ned_m_s2": ((), "MAVLink telemetry carries no kinematic NED acceleration"),
            "q_wxyz": ((30, 31), "no ATTITUDE/ATTITUDE_QUATERNION"),
            "rates_frd_rad_s": ((30, 31), "no ATTITUDE/ATTITUDE_QUATERNION"),
            "accel_frd_m_s2": ((105, 26, 27), "no HIGHRES_IMU/SCALED_IMU/RAW_IMU"),
            "height_agl_m": ((33,), "no GLOBAL_POSITION_INT"),
            "alt_amsl_m": ((33, 24), "no GLOBAL_POSITION_INT/GPS_RAW_INT"),
            "lat_deg": ((33, 24), "no GPS (GLOBAL_POSITION_INT/GPS_RAW_INT)"),
            "lon_deg": ((33, 24), "no GPS (GLOBAL_POSITION_INT/GPS_RAW_INT)"),
            "airspeed_m_s": ((74,), "no VFR_HUD"),
            "armed": ((0,), "no vehicle HEARTBEAT"),
            "in_air": ((245,), "no EXTENDED_SYS_STATE"),
            "esc_rpm": ((11030, 11031), "no ESC_TELEMETRY"),
            "esc_voltage_v": ((11030, 11031), "no ESC_TELEMETRY with voltage"),
            "esc_current_a": ((11030, 11031), "no ESC_TELEMETRY"),
            "motor_outputs": ((36,), "no SERVO_OUTPUT_RAW"),
            "mission_seq": ((42,), "no MISSION_CURRENT"),
        }
        not_decoded = []
        for k in _SAMPLE_FIELDS:
            if k in seen:
                continue
            msg_ids, reason = why.get(k, ((), "not reported"))
            if k in self.skip_fields and any(i in ids for i in msg_ids):
                caps.has.add(k)  # the log carries it; this reader was asked not to decode it
                not_decoded.append(k)
                continue
            if msg_ids and any(i in ids for i in msg_ids):
                reason = "message present but value unknown (sentinel) throughout"
            caps.lacks[k] = reason
        if not_decoded:
            caps.notes.append(f"present, not decoded (not needed here): {', '.join(sorted(not_decoded))}")
        caps.notes.append(f"{n} samples from vehicles {sorted(vehicles)}")
        if self._decoder_stats:
            caps.notes.append(f"decoder: {self._decoder_stats}")
        return caps

    def mission_items(self) -> list:
        from powersvc.adapters.live import MissionItemRecord

        mav = md.new_mavlink()
        items: dict[int, Any] = {}
        for o, ln, _mid in self._mission_offs:
            try:
                m = mav.decode(bytearray(self._buf[o:o + ln]))
            except mavlink.MAVError:
                continue
            if getattr(m, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
                continue
            if type(m).id == mavlink.MAVLINK_MSG_ID_MISSION_COUNT:
                items = {k: v for k, v in items.items() if k < m.count}
                continue
            items[m.seq] = MissionItemRecord.from_message(m)
        return [items[k] for k in sorted(items)]

    def close(self) -> None:
        self._buf.close()


# ============================================================================================
# Columnar logs (DataFlash, ULog): per-topic arrays merged onto battery record times.
@dataclass
class _Topic:
    t_s: np.ndarray
    cols: dict[str, np.ndarray] = field(default_factory=dict)


def _asof(topic: _Topic | None, t_query: np.ndarray, cols: list[str], max_age_s: float | None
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


# --- validation at the edge: time columns and physical ranges (core/limits.py) ---------------
#: A run of at most this many rows after a forward step of more than ``samples.CLOCK_JUMP_S`` is a
#: corrupted time stamp, not a resumed log (a flipped byte damages one record; a log resumed after
#: a pause - the ArduCopter log here pauses 140 s while disarmed - has a topic's rate times more).
ISOLATED_MAX_ROWS = 2
#: Topics with at least this many rows are periodic (the jump rule applies); sparser ones (events,
#: arming) are only kept within the span of the periodic ones.
PERIODIC_MIN_ROWS = 20
#: Physical range of every column a columnar reader turns into a sample field: the table the
#: per-sample check uses (samples.validated_sample), applied here to whole columns.
_FIELD_RANGES: dict[str, limits.Range] = {**samples.SCALAR_RANGES, **samples.VECTOR_RANGES,
                                          **samples.PER_MOTOR_RANGES}


def _outside(a: np.ndarray, rng: limits.Range) -> np.ndarray:
    """Mask of values that are known (not NaN) but not finite inside ``rng`` (NaN = unknown passes)."""
    with np.errstate(invalid="ignore"):
        return ~np.isnan(a) & ~((a >= rng.lo) & (a <= rng.hi))


def _longest_nondecreasing(t: np.ndarray) -> np.ndarray:
    """Mask of one longest non-decreasing subsequence of ``t`` (patience sorting, O(n log n))."""
    import bisect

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


def _time_keep_mask(t: np.ndarray, drops: DropCounter | None, what: str, *, periodic: bool) -> np.ndarray:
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
        on = _longest_nondecreasing(tt)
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


class _ColumnarSource(LogSource):
    """Holds merged columns: scalar fields (N,), vector fields (N, k), bool fields as 0/1/NaN."""

    _VEC = {"pos_ned_m": 3, "vel_ned_m_s": 3, "acc_ned_m_s2": 3, "q_wxyz": 4, "rates_frd_rad_s": 3,
            "accel_frd_m_s2": 3}
    _BOOL = ("armed", "in_air")
    _TUPLE = ("esc_rpm", "esc_voltage_v", "esc_current_a", "motor_outputs")

    def __init__(self, path: str) -> None:
        super().__init__(path)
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
        names = [k for k in _SAMPLE_FIELDS if k in self.cols]
        # Pre-convert to Python lists once: per-row numpy indexing would dominate the cost.
        lists: dict[str, list] = {}
        for k in names:
            a = self.cols[k]
            if k in self._BOOL:
                lists[k] = [None if not math.isfinite(x) else bool(x) for x in a.tolist()]
            elif k in self._VEC or k in self._TUPLE:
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
        for k in _SAMPLE_FIELDS:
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
    def _clean_times(self, topics: dict[str, _Topic]) -> dict[str, _Topic]:
        """Drop the rows of each topic whose time cannot be trusted (``_time_keep_mask``); the sparse
        topics keep only rows within ``CLOCK_JUMP_S`` of the periodic topics' span."""
        keeps = {name: _time_keep_mask(tp.t_s, self.drops, name, periodic=len(tp.t_s) >= PERIODIC_MIN_ROWS)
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
        out: dict[str, _Topic] = {}
        for k, tp in topics.items():
            m = keeps[k]
            out[k] = tp if m.all() else _Topic(tp.t_s[m], {c: np.asarray(v)[m] for c, v in tp.cols.items()})
        return out

    def _check_ranges(self) -> None:
        """Every field column against its physical range (core/limits.py), vectorised: a value
        outside is unknown (NaN), a vector with one bad component is unknown as a whole; counted."""
        c = self.cols
        for k, rng in _FIELD_RANGES.items():
            a = c.get(k)
            if a is None or not a.size:
                continue
            bad = _outside(a, rng)
            if k in self._VEC and a.ndim == 2:
                rows = bad.any(axis=1)
                if rows.any():
                    a = a.copy()
                    a[rows] = np.nan
                    self.drops.drop(f"{k} out of range", f"[{rng.lo:g}, {rng.hi:g}]", int(rows.sum()))
            elif bad.any():
                a = np.where(bad, np.nan, a)
                self.drops.drop(f"{k} out of range", f"[{rng.lo:g}, {rng.hi:g}]", int(bad.sum()))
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
                self.drops.drop("q_wxyz not a unit quaternion", "", int(bad.sum()))
        for k in self._BOOL:
            a = c.get(k)
            if a is not None and a.size:
                bad = ~np.isnan(a) & (a != 0.0) & (a != 1.0)
                if bad.any():
                    c[k] = np.where(bad, np.nan, a)
                    self.drops.drop(f"{k} not a boolean", "", int(bad.sum()))

    # ---------------------------------------------------------------------- shared plausibility
    def _check_current_plausibility(self, capacity_ah: float) -> None:
        """Flag a current channel that counts far less charge than the voltage drop demands.

        The rest voltage (low output, on the ground) at the start and at the end of the log gives a
        minimum charge drawn (OCV slope bound, see constants); a current channel that integrates to
        less than COUNTED_CHARGE_MIN_FRACTION of it is uncalibrated. Sets current_a to NaN with the
        reason. Also reports mean current/power at hover-like output.
        """
        V = self.cols.get("voltage_v")
        I = self.cols.get("current_a")
        if V is None or I is None or not np.isfinite(I).any() or len(self.t_s) < 10:
            return
        t = self.t_s
        mo = self.cols.get("motor_outputs")
        if mo is not None and mo.size and np.isfinite(mo).any():
            with warnings.catch_warnings():  # rows with no motor output at all stay NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean_out = np.nanmean(mo, axis=1)
        else:
            mean_out = np.full(len(t), np.nan)
        in_air = self.cols.get("in_air", np.full(len(t), np.nan))
        hover = (mean_out >= HOVER_OUTPUT_RANGE[0]) & (mean_out <= HOVER_OUTPUT_RANGE[1]) & (in_air != 0)
        if hover.sum() >= 10:
            i_h, p_h, o_h = float(np.nanmean(I[hover])), float(np.nanmean((V * I)[hover])), float(np.nanmean(mean_out[hover]))
            hover_txt = f"mean {i_h:.2f} A at {p_h:.1f} W at {100 * o_h:.0f} % hover-like motor output"
            self._notes.append("hover-like: " + hover_txt)
        else:
            hover_txt = "no hover-like segment"
        if not (capacity_ah > 0):
            self._notes.append("current plausibility not checkable: pack capacity not configured")
            return
        # On the ground with motors off or idling: the voltage is close to open-circuit.
        rest = (in_air != 1) & ~(mean_out >= HOVER_OUTPUT_RANGE[0]) & np.isfinite(V)
        if rest.sum() < 4:
            self._notes.append("current plausibility not checkable: no rest periods")
            return
        tr = t[rest]
        v_start = float(np.median(V[rest][tr <= tr[0] + REST_WINDOW_S]))
        v_end = float(np.median(V[rest][tr >= tr[-1] - REST_WINDOW_S]))
        n_cells = max(1, int(math.ceil(np.nanmax(V) / (LIPO_CELL_FULL_V + 0.05))))
        drop_cell = (v_start - v_end) / n_cells - REST_RECOVERY_MARGIN_V_PER_CELL
        if drop_cell <= 0:
            self._notes.append(f"current plausibility: rest voltage drop too small to check "
                               f"({v_start:.2f} -> {v_end:.2f} V)")
            return
        min_ah = drop_cell / LIPO_OCV_SLOPE_MAX_V_PER_SOC * capacity_ah
        finite = np.isfinite(I)
        counted_ah = float(np.trapezoid(np.where(finite, I, 0.0), t)) / units.S_PER_H
        figures = (f"rest voltage {v_start:.2f} -> {v_end:.2f} V ({n_cells}S, {1000 * capacity_ah:.0f} mAh pack) "
                   f"needs >= {1000 * min_ah:.0f} mAh, the current channel counts {1000 * counted_ah:.0f} mAh")
        if counted_ah < COUNTED_CHARGE_MIN_FRACTION * min_ah:
            reason = f"current channel reads implausibly low: {hover_txt}; {figures}"
            log.warning("%s: %s", self.path, reason)
            self.cols["current_a"] = np.full(len(t), np.nan)
            self._lacks["current_a"] = reason
            for k in ("consumed_ah", "consumed_wh"):
                if k in self.cols:  # counted from the same channel
                    self.cols[k] = np.full(len(t), np.nan)
                    self._lacks[k] = "integrated from the implausible current channel"
        else:
            self._notes.append("current plausibility ok: " + figures)


# ============================================================================================
# DataFlash
_DF_TYPES = ["CURR", "BAT", "ATT", "GPS", "POS", "CTUN", "BARO", "IMU", "RCOU", "XKF1", "NKF1", "EKF1",
             "EV", "ARM", "CMD", "PARM"]
#: ArduPilot LOG_EVENT ids (AP_Logger/LogStructure.h: LogEvent).
DF_EV_ARMED, DF_EV_DISARMED, DF_EV_LAND_COMPLETE, DF_EV_NOT_LANDED = 10, 11, 18, 28
_INT_FMT = set("bBhHiIqQ")
#: Every DataFlash record starts with these two bytes, then one message type byte
#: (AP_Logger/LogStructure.h: HEAD_BYTE1 0xA3, HEAD_BYTE2 0x95).
DF_HEAD1, DF_HEAD2 = 0xA3, 0x95
DF_HEADER_LEN = 3
#: The FMT record that defines every other type: type 128, 89 bytes, "BBnNZ" (LogStructure.h:
#: LOG_FORMAT_MSG, struct log_Format).
DF_FMT_TYPE, DF_FMT_LEN = 0x80, 89
#: DataFlash format characters (LogStructure.h, "Format characters in the format string") as
#: little-endian numpy dtypes, with the divisor of the scaled ones (c/C/e/E centi-units, L degE7);
#: the same table as pymavlink's DFReader.FORMAT_TO_STRUCT, whose values these reproduce.
_DF_DTYPES: dict[str, tuple[Any, float | None]] = {
    "a": (("<i2", (32,)), None), "b": ("i1", None), "B": ("u1", None), "g": ("<f2", None),
    "h": ("<i2", None), "H": ("<u2", None), "i": ("<i4", None), "I": ("<u4", None), "f": ("<f4", None),
    "d": ("<f8", None), "n": ("S4", None), "N": ("S16", None), "Z": ("S64", None),
    "c": ("<i2", 0.01), "C": ("<u2", 0.01), "e": ("<i4", 0.01), "E": ("<u4", 0.01), "L": ("<i4", 1.0e-7),
    "M": ("i1", None), "q": ("<i8", None), "Q": ("<u8", None)}
#: A uniform region (erased flash 0xFF, zero-filled blocks) is checked in chunks of this many bytes
#: (bounds the temporary memory of the check).
_UNIFORM_CHUNK = 1 << 20
#: At most this many skipped regions are listed one by one in ``.errors``; the rest are summed.
MAX_LISTED_SKIPS = 20


@dataclass(frozen=True)
class _DfFormat:
    typ: int
    name: str
    length: int  # whole record, header included
    fmt: str
    columns: tuple[str, ...]
    dtype: np.dtype


def _df_format(typ: int, name: str, length: int, fmt: str, columns: str) -> _DfFormat | None:
    """A FMT record's definition, or None when it is not self-consistent (corrupt FMT)."""
    cols = tuple(c for c in columns.split(",") if c) if columns else ()
    if not fmt or len(cols) != len(fmt) or len(set(cols)) != len(cols) or any(c not in _DF_DTYPES for c in fmt):
        return None
    try:
        dt = np.dtype([(c, _DF_DTYPES[ch][0]) for c, ch in zip(cols, fmt)])
    except (TypeError, ValueError):
        return None
    if dt.itemsize + DF_HEADER_LEN != length:
        return None
    return _DfFormat(typ, name, length, fmt, cols, dt)


def _cstr(b: bytes) -> str:
    return b.split(b"\0", 1)[0].decode("utf-8", errors="replace")


class _DataFlashScan:
    """One pass over a binary DataFlash log: record offsets per type, resynchronising past bad bytes.

    A record is accepted when its type is defined (FMT) and the next record's header follows it
    (or the file ends, or a uniform fill region follows); anything else - zero or 0xFF filled
    regions, flipped bytes, a torn record - is skipped by searching (``bytes.find``, C speed) for the
    next header whose record is itself followed by a header. Reading therefore goes on after
    corruption, and a bad region costs a search, not a Python step per byte.
    """

    def __init__(self, buf: mmap.mmap) -> None:
        self.buf = buf
        self.n = len(buf)
        self.formats: dict[int, _DfFormat] = {
            DF_FMT_TYPE: _df_format(DF_FMT_TYPE, "FMT", DF_FMT_LEN, "BBnNZ", "Type,Length,Name,Format,Columns")}
        #: (format, [record offsets]) in file order; a type redefined by a later FMT gets a new group.
        self.groups: list[tuple[_DfFormat, list[int]]] = []
        self.skips: list[tuple[int, int]] = []  # (offset, bytes) of each skipped region
        self.bad_formats = 0
        self.truncated_at: int | None = None
        self.n_records = 0
        self._lengths = [0] * 256
        self._lengths[DF_FMT_TYPE] = DF_FMT_LEN
        self._group_of: dict[int, list[int]] = {}
        self._walk()

    @property
    def skipped_bytes(self) -> int:
        return sum(k for _, k in self.skips)

    def _is_head(self, pos: int) -> bool:
        buf = self.buf
        return pos + 2 <= self.n and buf[pos] == DF_HEAD1 and buf[pos + 1] == DF_HEAD2

    def _walk(self) -> None:
        buf, n, lengths = self.buf, self.n, self._lengths
        pos = 0
        while pos + DF_HEADER_LEN <= n:
            if buf[pos] == DF_HEAD1 and buf[pos + 1] == DF_HEAD2:
                typ = buf[pos + 2]
                ln = lengths[typ]
                if ln:
                    end = pos + ln
                    if end > n:
                        self.truncated_at = pos
                        return
                    if end == n or (end + 1 == n) or (buf[end] == DF_HEAD1 and buf[end + 1] == DF_HEAD2):
                        self._accept(typ, pos)
                        pos = end
                        continue
                    nxt = self._resync(end)
                    if self._uniform(end, nxt if nxt >= 0 else n):
                        self._accept(typ, pos)  # a record, then fill up to the next one
                        pos = end
                    else:
                        # The record is not followed by a header: misframed or torn. Skip it too.
                        nxt = self._resync(pos + 1)
                    self._skip(pos, nxt)
                    if nxt < 0:
                        return
                    pos = nxt
                    continue
            nxt = self._resync(pos + 1)
            self._skip(pos, nxt)
            if nxt < 0:
                return
            pos = nxt
        if pos < n:  # one or two bytes of a header left
            self.truncated_at = pos

    def _skip(self, start: int, nxt: int) -> None:
        end = self.n if nxt < 0 else nxt
        if end > start:
            self.skips.append((start, end - start))

    def _accept(self, typ: int, pos: int) -> None:
        self.n_records += 1
        if typ == DF_FMT_TYPE:
            self._define(pos)
        offs = self._group_of.get(typ)
        if offs is None:
            offs = self._group_of[typ] = []
            self.groups.append((self.formats[typ], offs))
        offs.append(pos)

    def _define(self, pos: int) -> None:
        body = self.buf[pos + DF_HEADER_LEN:pos + DF_FMT_LEN]
        typ, length, name, fmt, cols = struct.unpack("<BB4s16s64s", body)
        try:
            f = _df_format(typ, _cstr(name), length, _cstr(fmt), _cstr(cols))
        except UnicodeDecodeError:  # pragma: no cover - errors="replace"
            f = None
        if typ == DF_FMT_TYPE:
            return  # the log's own definition of FMT: fixed, already known
        if f is None:
            self.bad_formats += 1
            return
        old = self.formats.get(typ)
        if old is not None and (old.length, old.fmt, old.columns, old.name) == (f.length, f.fmt, f.columns, f.name):
            return
        self.formats[typ] = f
        self._lengths[typ] = f.length
        self._group_of.pop(typ, None)  # records after this FMT form a new group

    def _resync(self, start: int) -> int:
        """Next offset >= start holding a defined record that is followed by a header (or the end)."""
        buf, n, lengths = self.buf, self.n, self._lengths
        head = bytes((DF_HEAD1, DF_HEAD2))
        pos = start
        while True:
            c = buf.find(head, pos)
            if c < 0 or c + DF_HEADER_LEN > n:
                return -1
            ln = lengths[buf[c + 2]]
            if ln and (c + ln >= n - 1 or self._is_head(c + ln)):
                return c
            pos = c + 1

    def _uniform(self, a: int, b: int) -> bool:
        """buf[a:b] is one repeated byte (erased or zeroed flash), checked chunk by chunk."""
        if b - a <= 0:
            return True
        arr = np.frombuffer(self.buf, dtype=np.uint8, count=b - a, offset=a)
        v = arr[0]
        for k in range(0, len(arr), _UNIFORM_CHUNK):
            if not (arr[k:k + _UNIFORM_CHUNK] == v).all():
                return False
        return True

    def columns(self, name: str) -> tuple[dict[str, np.ndarray], dict[str, tuple[str, float | None]]] | None:
        """Columns of every record named ``name`` (file order): numbers as float64, scaled types
        divided as pymavlink does, strings as bytes arrays; and {column: (format char, multiplier)}."""
        groups = [(f, offs) for f, offs in self.groups if f.name == name and offs]
        if not groups:
            return None
        arr = np.frombuffer(self.buf, dtype=np.uint8)
        parts: list[dict[str, np.ndarray]] = []
        info: dict[str, tuple[str, float | None]] = {}
        for f, offs in groups:
            o = np.asarray(offs, dtype=np.int64)
            idx = o[:, None] + (DF_HEADER_LEN + np.arange(f.dtype.itemsize, dtype=np.int64))
            rec = arr[idx].reshape(-1).view(f.dtype)
            cols = {}
            for c, ch in zip(f.columns, f.fmt):
                mult = _DF_DTYPES[ch][1]
                info.setdefault(c, (ch, mult))
                if ch == "a":
                    continue  # int16[32] arrays: not read
                v = rec[c]
                if v.dtype.kind == "S":
                    cols[c] = v
                    continue
                v = v.astype(float)
                if mult is not None:
                    # As pymavlink: dividing by 1/mult (100, 1e7) is more accurate than multiplying.
                    v = v / (1 / mult)
                cols[c] = v
            parts.append(cols)
        if len(parts) == 1:
            return parts[0], info
        common = [c for c in parts[0] if all(c in p and p[c].dtype.kind == parts[0][c].dtype.kind for p in parts)]
        return {c: np.concatenate([p[c] for p in parts]) for c in common}, info


class DataFlashSource(_ColumnarSource):
    kind = "dataflash"

    def __init__(self, path: str) -> None:
        super().__init__(path)
        self._params: dict[str, float] = {}
        self._cmds: list[dict] = []
        self._fmt_info: dict[str, dict[str, tuple[str, float | None]]] = {}
        with open(self.path, "rb") as f:
            head = f.read(len(DATAFLASH_TEXT_HEAD))
        if not head:
            raise LogError(f"{self.path}: empty file")
        topics = self._read_text() if head.startswith(DATAFLASH_TEXT_HEAD) else self._read_binary()
        self._topics = self._clean_times(topics)
        self._build()

    # ---------------------------------------------------------------------- binary
    def _read_binary(self) -> dict[str, _Topic]:
        with open(self.path, "rb") as f:
            buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            scan = _DataFlashScan(buf)
            topics: dict[str, _Topic] = {}
            n = 0
            for name in _DF_TYPES:
                got = scan.columns(name)
                if got is None:
                    continue
                cols, info = got
                rows = len(next(iter(cols.values()))) if cols else 0
                n += rows
                self._fmt_info[name] = info
                if name == "PARM":
                    if "Name" in cols and "Value" in cols:
                        self._params.update(zip((_cstr(b) for b in cols["Name"].tolist()), cols["Value"].tolist()))
                    continue
                if name == "CMD":
                    num = {k: v for k, v in cols.items() if v.dtype.kind == "f"}
                    self._cmds = [dict(zip(num, r)) for r in zip(*(v.tolist() for v in num.values()))]
                    continue
                tp = self._columns_to_topic(name, {k: v for k, v in cols.items() if v.dtype.kind == "f"})
                if tp is not None:
                    topics[name] = tp
        finally:
            buf.close()  # the column arrays are copies
        self.n_messages = n
        self.skipped_bytes = scan.skipped_bytes
        for k, (off, nb) in enumerate(scan.skips):
            if k < MAX_LISTED_SKIPS:
                self.errors.append(ReadError(f"skipped {nb} bad bytes (resynchronised on the next record header)",
                                             off, None))
        if len(scan.skips) > MAX_LISTED_SKIPS:
            rest = scan.skips[MAX_LISTED_SKIPS:]
            self.errors.append(ReadError(f"skipped {sum(k for _, k in rest)} bad bytes more in {len(rest)} regions",
                                         rest[0][0], None))
        if scan.bad_formats:
            self.errors.append(ReadError(f"{scan.bad_formats} inconsistent FMT records ignored (their types "
                                         "cannot be read)", None, None))
        if scan.truncated_at is not None:
            self.errors.append(ReadError(f"reading stopped at byte {scan.truncated_at}: file ends inside a record "
                                         f"({scan.n - scan.truncated_at} bytes left, truncated)",
                                         scan.truncated_at, None))
        return topics

    def _columns_to_topic(self, name: str, cols: dict[str, np.ndarray]) -> _Topic | None:
        if "TimeUS" in cols:
            t = cols["TimeUS"] / 1e6
        elif "TimeMS" in cols:  # logs before ArduPilot 3.3 time in ms
            t = cols["TimeMS"] / 1e3
        else:
            self._notes.append(f"{name} records without a time column: not used")
            return None
        return _Topic(t_s=t, cols=cols)

    # ---------------------------------------------------------------------- text (.log)
    def _read_text(self) -> dict[str, _Topic]:
        from pymavlink import DFReader

        captured = io.StringIO()
        rows: dict[str, list[tuple]] = {k: [] for k in _DF_TYPES}
        colnames: dict[str, list[str]] = {}
        n = 0
        # DFReader reports bad lines with print(); capture them into .errors instead.
        with contextlib.redirect_stdout(captured), contextlib.redirect_stderr(captured):
            try:
                reader = DFReader.DFReader_text(self.path)
            except (struct.error, ValueError, IndexError, KeyError, TypeError, OSError, UnicodeDecodeError,
                    AttributeError) as e:
                raise LogError(f"{self.path}: not a readable DataFlash log: {e!r}") from e
            while True:
                try:
                    m = reader.recv_match(type=_DF_TYPES)
                except (struct.error, ValueError, IndexError, KeyError, TypeError, UnicodeDecodeError,
                        OverflowError, AttributeError) as e:
                    self.errors.append(ReadError(f"reading stopped: {e!r}", getattr(reader, "offset", None), n))
                    break
                if m is None:
                    break
                n += 1
                typ = m.get_type()
                if typ == "PARM":
                    with contextlib.suppress(TypeError, ValueError):
                        self._params[m.Name] = float(m.Value)
                    continue
                if typ == "CMD":
                    self._cmds.append(m.to_dict())
                    continue
                if typ not in colnames:
                    colnames[typ] = list(m.get_fieldnames())
                    fmt = m.fmt
                    self._fmt_info[typ] = {c: (fmt.format[i], fmt.msg_mults[i] if fmt.msg_mults else None)
                                           for i, c in enumerate(fmt.columns)}
                try:
                    rows[typ].append(tuple(getattr(m, c) for c in colnames[typ]))
                except (AttributeError, TypeError, ValueError) as e:
                    self.errors.append(ReadError(f"bad {typ} record skipped: {e!r}", getattr(reader, "offset", None), n))
        for line in captured.getvalue().splitlines():
            if line.strip():
                log.debug("DFReader: %s", line)
        self.n_messages = n
        topics = {}
        for typ, r in rows.items():
            if not r:
                continue
            cols = {}
            for j, c in enumerate(colnames.get(typ, [])):
                try:
                    cols[c] = np.asarray([x[j] for x in r], dtype=float)
                except (TypeError, ValueError):
                    continue  # strings (e.g. names) are not needed
            tp = self._columns_to_topic(typ, cols)
            if tp is not None:
                topics[typ] = tp
        return topics

    def _unit_scale(self, typ: str, col: str, raw_to_si) -> Any:
        """Integer columns without a multiplier are in the old centi-units; floats are SI already."""
        fmt_char, mult = self._fmt_info.get(typ, {}).get(col, ("f", None))
        if fmt_char in _INT_FMT and mult is None:
            return raw_to_si
        return lambda x: x

    def _instance0(self, typ: str) -> _Topic | None:
        tp = self._topics.get(typ)
        if tp is None:
            return None
        for inst in ("Instance", "Inst", "I", "C"):
            if inst in tp.cols:
                keep = tp.cols[inst] == 0
                return _Topic(tp.t_s[keep], {k: v[keep] for k, v in tp.cols.items()})
        return tp

    def _build(self) -> None:
        T = self._topics
        bat_typ = "BAT" if "BAT" in T else ("CURR" if "CURR" in T else None)
        all_t = [tp.t_s for tp in T.values() if len(tp.t_s)]
        if not all_t:
            raise LogError(f"{self.path}: no DataFlash records found"
                           + (f" ({self.errors[-1].reason})" if self.errors else ""))
        t_all = np.concatenate(all_t)
        self.duration_s = float(t_all.max() - t_all.min())
        if bat_typ is None:
            raise LogError(f"{self.path}: DataFlash log without battery records (CURR/BAT): nothing to emit")
        bat = self._instance0(bat_typ)
        order = np.argsort(bat.t_s, kind="stable")
        t = bat.t_s[order]
        self.t_s = t
        c = self.cols
        n = len(t)
        bc = {k: v[order] for k, v in bat.cols.items()}
        c["voltage_v"] = np.asarray(self._unit_scale(bat_typ, "Volt", md.cv_to_v)(bc["Volt"]), dtype=float)
        c["voltage_v"][c["voltage_v"] <= 0] = np.nan  # 0 V = no voltage monitor
        if "Curr" in bc:
            c["current_a"] = np.asarray(self._unit_scale(bat_typ, "Curr", units.ca_to_a)(bc["Curr"]), dtype=float)
        else:
            self._lacks["current_a"] = "no current sensor (no Curr column)"
        mon = self._params.get("BATT_MONITOR")
        if mon is not None and mon < 4 and "current_a" not in self._lacks:
            # BATT_MONITOR 3 = analog voltage only, 0 = disabled (ArduPilot parameter docs).
            c.pop("current_a", None)
            self._lacks["current_a"] = f"no current sensor (BATT_MONITOR={mon:.0f})"
        if "CurrTot" in bc and "current_a" in c:
            c["consumed_ah"] = np.asarray(units.mah_to_ah(bc["CurrTot"]))
        if "EnrgTot" in bc and "current_a" in c:
            c["consumed_wh"] = bc["EnrgTot"].astype(float)
        else:
            self._lacks.setdefault("consumed_wh", "no EnrgTot column in this log version")
        if "RemPct" in bc:
            c["autopilot_remaining"] = np.where(bc["RemPct"] >= 0, bc["RemPct"] / 100.0, np.nan)
        self._lacks.setdefault("autopilot_time_remaining_s", "ArduPilot logs no time-remaining estimate")
        age = MAX_KINEMATIC_AGE_S

        att = _asof(T.get("ATT"), t, ["Roll", "Pitch", "Yaw"], age)
        if "ATT" in T:
            ang = [units.deg_to_rad(att[k]) for k in ("Roll", "Pitch", "Yaw")]
            bad = np.any([_outside(a, limits.ANGLE_RAD) for a in ang], axis=0)
            self.drops.drop("attitude angle out of range", f"[{limits.ANGLE_RAD.lo:g}, {limits.ANGLE_RAD.hi:g}] rad",
                            int(bad.sum()))
            c["q_wxyz"] = md.euler_zyx_to_quat_wxyz_array(*(np.where(bad, np.nan, a) for a in ang))
        else:
            self._lacks["q_wxyz"] = "no ATT records"
        imu = self._instance0("IMU")
        if imu is not None:
            g = _asof(imu, t, ["GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ"], age)
            c["rates_frd_rad_s"] = np.stack([g["GyrX"], g["GyrY"], g["GyrZ"]], axis=1)
            c["accel_frd_m_s2"] = np.stack([g["AccX"], g["AccY"], g["AccZ"]], axis=1)
        else:
            self._lacks["rates_frd_rad_s"] = self._lacks["accel_frd_m_s2"] = "no IMU records"
        ekf_name = next((k for k in ("XKF1", "NKF1", "EKF1") if k in T), None)
        if ekf_name:
            e = _asof(self._instance0(ekf_name), t, ["VN", "VE", "VD", "PN", "PE", "PD"], age)
            c["vel_ned_m_s"] = np.stack([e["VN"], e["VE"], e["VD"]], axis=1)
            c["pos_ned_m"] = np.stack([e["PN"], e["PE"], e["PD"]], axis=1)
        else:
            self._lacks["vel_ned_m_s"] = self._lacks["pos_ned_m"] = "no EKF (XKF1/NKF1/EKF1) records"
        self._lacks["acc_ned_m_s2"] = "DataFlash logs no kinematic NED acceleration"
        # Height above home: POS.RelHomeAlt, else CTUN.Alt (inertial alt above home), else BARO.Alt.
        if "POS" in T and "RelHomeAlt" in T["POS"].cols:
            c["height_agl_m"] = _asof(T["POS"], t, ["RelHomeAlt"], age)["RelHomeAlt"]
        elif "CTUN" in T:
            c["height_agl_m"] = _asof(T["CTUN"], t, ["Alt"], age)["Alt"]
        elif "BARO" in T:
            c["height_agl_m"] = _asof(self._instance0("BARO"), t, ["Alt"], age)["Alt"]
        gps = self._instance0("GPS")
        if "POS" in T:
            p = _asof(T["POS"], t, ["Lat", "Lng", "Alt"], age)
            c["lat_deg"], c["lon_deg"], c["alt_amsl_m"] = p["Lat"], p["Lng"], p["Alt"]
        elif gps is not None and len(gps.t_s):
            p = _asof(gps, t, ["Status", "Lat", "Lng", "Alt"], age)
            fix = p["Status"] >= 3  # GPS_FIX_TYPE_3D_FIX
            for k, src in (("lat_deg", "Lat"), ("lon_deg", "Lng"), ("alt_amsl_m", "Alt")):
                c[k] = np.where(fix, p[src], np.nan)
        else:
            for k in ("lat_deg", "lon_deg", "alt_amsl_m"):
                self._lacks[k] = "no GPS in this log (no GPS/POS records)"
        self._lacks["airspeed_m_s"] = "no airspeed records read (ARSP not mapped)"
        if "RCOU" in T:
            rc = T["RCOU"]
            chans = [k for k in (f"C{i}" for i in range(1, 33)) if k in rc.cols] or \
                    [k for k in (f"Ch{i}" for i in range(1, 33)) if k in rc.cols]
            # Motors are the leading channels that are ever driven (0 us = channel off).
            used = []
            for k in chans:
                if (rc.cols[k] > 0).any():
                    used.append(k)
                else:
                    break
            r = _asof(rc, t, used, age)
            pwm = np.stack([r[k] for k in used], axis=1) if used else np.zeros((n, 0))
            # 0 us: channel off (unknown); outside the PWM range: garbage, not full or idle throttle.
            bad = (pwm != 0) & _outside(pwm, limits.SERVO_PWM_US)
            self.drops.drop("RCOU pwm out of range", f"[{limits.SERVO_PWM_US.lo:g}, {limits.SERVO_PWM_US.hi:g}] us",
                            int(bad.sum()))
            c["motor_outputs"] = np.where((pwm > 0) & ~bad, md.pwm_us_to_unit(np.nan_to_num(pwm)), np.nan)
        else:
            self._lacks["motor_outputs"] = "no RCOU records"
        for k in ("esc_rpm", "esc_voltage_v", "esc_current_a"):
            self._lacks[k] = "no ESC telemetry records read"
        self._lacks["mission_seq"] = "not mapped from DataFlash"
        self._events(t)
        self._check_ranges()
        cap_mah = self._params.get("BATT_CAPACITY", math.nan)
        if "current_a" in c:
            self._check_current_plausibility(float(units.mah_to_ah(cap_mah)))
        if not any(k.startswith(("lat", "lon")) for k in c):
            self._notes.append("no GPS: position only from the EKF (local NED)")

    def _events(self, t: np.ndarray) -> None:
        """armed / in_air from EV (and ARM) records: state changes, held until the next change."""
        n = len(t)
        ev_t, armed_v, air_v = [], [], []
        ev = self._topics.get("EV")
        if ev is not None:
            for ti, i in zip(ev.t_s.tolist(), ev.cols["Id"].tolist()):
                if i == DF_EV_ARMED:  # ArduPilot arms only on the ground
                    ev_t.append(ti); armed_v.append(1.0); air_v.append(0.0)
                elif i == DF_EV_DISARMED:
                    ev_t.append(ti); armed_v.append(0.0); air_v.append(0.0)
                elif i == DF_EV_NOT_LANDED:
                    ev_t.append(ti); armed_v.append(np.nan); air_v.append(1.0)
                elif i == DF_EV_LAND_COMPLETE:
                    ev_t.append(ti); armed_v.append(np.nan); air_v.append(0.0)
        arm = self._topics.get("ARM")
        if arm is not None and "ArmState" in arm.cols:
            for ti, a in zip(arm.t_s.tolist(), arm.cols["ArmState"].tolist()):
                ev_t.append(ti); armed_v.append(float(a != 0)); air_v.append(np.nan if a else 0.0)
        if not ev_t:
            self._lacks["armed"] = self._lacks["in_air"] = "no EV/ARM records"
            return
        order = np.argsort(ev_t, kind="stable")
        et = np.asarray(ev_t)[order]
        for name, vals in (("armed", np.asarray(armed_v)[order]), ("in_air", np.asarray(air_v)[order])):
            keep = np.isfinite(vals)
            self.cols[name] = _asof(_Topic(et[keep], {"v": vals[keep]}), t, ["v"], None)["v"] if keep.any() \
                else np.full(n, np.nan)

    def mission_items(self) -> list:
        from powersvc.adapters.live import MissionItemRecord

        items = {}
        for d in self._cmds:
            seq = int(d.get("CNum", -1))
            lat, lon = float(d.get("Lat", math.nan)), float(d.get("Lng", math.nan))
            glob = not (lat == 0.0 and lon == 0.0)
            items[seq] = MissionItemRecord(
                seq=seq, command=int(d.get("CId", -1)), frame=int(d.get("Frame", -1)),
                lat_deg=lat if glob else math.nan, lon_deg=lon if glob else math.nan,
                alt_m=float(d.get("Alt", math.nan)),
                params=tuple(float(d.get(f"Prm{i}", math.nan)) for i in range(1, 5)))
        return [items[k] for k in sorted(items) if k >= 0]


# ============================================================================================
# ULog
_ULOG_TOPICS = ["battery_status", "vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity",
                "sensor_combined", "vehicle_acceleration", "actuator_motors", "vehicle_land_detected",
                "vehicle_status", "vehicle_gps_position", "airspeed_validated"]
#: ULog file header length and message type bytes (PX4 ULog file format specification).
ULOG_HEADER_LEN = 16
_ULOG_MSG_TYPES = frozenset(b"BFIMPQARDLCSO")
#: PX4 vehicle_status.arming_state ARMING_STATE_ARMED (msg/VehicleStatus.msg, v1.14+).
PX4_ARMING_STATE_ARMED = 2
#: Largest plausible ULog message, bytes: pyulog treats larger ones (and size 0) as corruption
#: (pyulog core.py, ULog._check_packet_corruption).
ULOG_MAX_MSG_SIZE = 10000
#: Plausible message headers in a row that resynchronise the walk after corruption (a random
#: header passes with probability ~13/256 x 10000/65536, three in a row ~1e-6).
ULOG_RESYNC_CHAIN = 3
_ULOG_TYPE_RE = re.compile(b"[" + re.escape(bytes(sorted(_ULOG_MSG_TYPES))) + b"]")


def _ulog_header_ok(data: bytes, pos: int, n: int) -> int:
    """The message size when a plausible ULog message starts at ``pos`` and fits the file, else -1."""
    if pos + 3 > n:
        return -1
    size = data[pos] | (data[pos + 1] << 8)
    if data[pos + 2] not in _ULOG_MSG_TYPES or not 0 < size <= ULOG_MAX_MSG_SIZE or pos + 3 + size > n:
        return -1
    return size


def _ulog_header_torn(data: bytes, pos: int, n: int) -> bool:
    """A plausible ULog message header at ``pos`` whose message the end of the file cuts."""
    if pos + 3 > n:
        return pos < n  # not even a whole header left
    size = data[pos] | (data[pos + 1] << 8)
    return data[pos + 2] in _ULOG_MSG_TYPES and 0 < size <= ULOG_MAX_MSG_SIZE and pos + 3 + size > n


def _ulog_resync(data: bytes, start: int, n: int) -> int:
    """Next offset >= start where ``ULOG_RESYNC_CHAIN`` plausible messages follow each other (or
    reach the end of the file); -1 if none. Candidates are found by a C-speed search for a type byte."""
    pos = start
    while True:
        m = _ULOG_TYPE_RE.search(data, pos + 2)
        if m is None:
            return -1
        c = m.start() - 2
        q = c
        for _ in range(ULOG_RESYNC_CHAIN):
            if q == n:
                break
            size = _ulog_header_ok(data, q, n)
            if size < 0:
                q = -1
                break
            q += 3 + size
        if q >= 0:
            return c
        pos = c + 1


class ULogSource(_ColumnarSource):
    kind = "ulog"

    def __init__(self, path: str) -> None:
        super().__init__(path)
        self._ulog = self._parse()
        self.n_messages = sum(len(d.data["timestamp"]) for d in self._ulog.data_list)
        topics: dict[str, _Topic] = {}
        for d in self._ulog.data_list:
            if d.multi_id == 0 and len(d.data["timestamp"]) and d.name not in topics:
                topics[d.name] = _Topic(d.data["timestamp"].astype(float) / 1e6, dict(d.data))
        self._topics = self._clean_times(topics)
        self._build()

    def _parse(self):
        from pyulog import ULog
        from pyulog.exceptions import ULogException

        with open(self.path, "rb") as f:
            data = f.read()
        if not data:
            raise LogError(f"{self.path}: empty file")
        if data.startswith(ULOG_MAGIC):
            # pyulog loops forever on some corrupt headers (a size past the end in the definitions)
            # and stops at others: it gets the well-framed messages only.
            data = self._repair_framing(data)
        # Parse from memory so a failure can be retried on a shorter prefix (salvage).
        end = len(data)
        last_exc: Exception | None = None
        for attempt in range(12):
            captured = io.StringIO()
            try:
                # pyulog reports corruption with print(): keep it off stdout, into the log.
                with contextlib.redirect_stdout(captured):
                    u = ULog(io.BytesIO(data[:end]), _ULOG_TOPICS, disable_str_exceptions=True)
            except (ULogException, struct.error, ValueError, IndexError, KeyError, TypeError,
                    UnicodeDecodeError, OverflowError, AttributeError, EOFError) as e:
                last_exc = e
                if isinstance(e, ULogException) and "header" in str(e).lower():
                    break  # no valid ULog header: a shorter prefix cannot help
                if attempt == 0:
                    self.errors.append(ReadError(f"pyulog failed: {e!r}; salvaging a prefix", None, None))
                # Shrink: halve the distance to the header each time until it parses.
                end = end // 2 if attempt else int(end * 0.9)
                if end < 1024:
                    break
                continue
            for line in captured.getvalue().splitlines()[:20]:
                log.debug("pyulog: %s", line)
            if end < len(data):
                self.errors.append(ReadError(f"salvaged the first {end} of {len(data)} bytes", end, None))
            if getattr(u, "file_corruption", False):
                self.errors.append(ReadError("pyulog detected file corruption (skipped to next sync)", None, None))
            return u
        raise LogError(f"{self.path}: not a readable ULog: {last_exc!r}")

    def _repair_framing(self, data: bytes) -> bytes:
        """The file with its corrupt ULog messages cut out, and without a torn last message.

        Walks the message framing (uint16 size, uint8 type); a message is kept when its header is
        plausible (``_ulog_header_ok``) and the next message's header is too (or the file ends).
        Past anything else the walk resynchronises on the next run of ``ULOG_RESYNC_CHAIN``
        plausible headers. Each skip and a cut at the end is reported; a clean file is returned
        unchanged."""
        n = len(data)
        pos = ULOG_HEADER_LEN
        spans: list[tuple[int, int]] = []
        skips: list[tuple[int, int]] = []
        start = pos
        k = 0
        while pos < n:
            size = _ulog_header_ok(data, pos, n)
            if size >= 0:
                nxt = pos + 3 + size
                if nxt == n or _ulog_header_ok(data, nxt, n) >= 0 or _ulog_header_torn(data, nxt, n):
                    pos = nxt
                    k += 1
                    continue
                after = _ulog_resync(data, nxt, n)
                end = n if after < 0 else after
                if data.count(data[nxt:nxt + 1], nxt, end) == end - nxt:  # then a fill (0x00 / 0xFF)
                    spans.append((start, nxt))
                    skips.append((nxt, end - nxt))
                    start = pos = end
                    k += 1
                    continue
            elif _ulog_header_torn(data, pos, n) and _ulog_resync(data, pos + 1, n) < 0:
                whole = f"{3 + (data[pos] | (data[pos + 1] << 8))} bytes" if pos + 3 <= n else "a 3-byte header"
                self.errors.append(ReadError(f"reading stopped at byte {pos}: file ends inside a ULog message "
                                             f"({n - pos} of {whole}, truncated)", pos, k))
                spans.append((start, pos))
                start = n
                break
            nxt = _ulog_resync(data, pos + 1, n)
            spans.append((start, pos))
            end = n if nxt < 0 else nxt
            skips.append((pos, end - pos))
            start = pos = end
        spans.append((start, n))
        self.skipped_bytes = sum(b for _, b in skips)
        for i, (off, nb) in enumerate(skips[:MAX_LISTED_SKIPS]):
            self.errors.append(ReadError(f"skipped {nb} bad bytes (corrupt ULog messages; resynchronised on the "
                                         "message framing)", off, None))
        if len(skips) > MAX_LISTED_SKIPS:
            rest = skips[MAX_LISTED_SKIPS:]
            self.errors.append(ReadError(f"skipped {sum(b for _, b in rest)} bad bytes more in {len(rest)} regions",
                                         rest[0][0], None))
        if len(spans) == 1 and spans[0] == (ULOG_HEADER_LEN, n):
            return data
        return data[:ULOG_HEADER_LEN] + b"".join(data[a:b] for a, b in spans if b > a)

    def _topic(self, name: str) -> _Topic | None:
        tp = self._topics.get(name)
        return tp if tp is not None and len(tp.t_s) else None

    def _build(self) -> None:
        u = self._ulog
        if not u.data_list:
            raise LogError(f"{self.path}: ULog without data messages")
        # Over the rows whose time passed the checks; in integer microseconds as logged.
        ts = [tp.cols["timestamp"] for tp in self._topics.values() if len(tp.t_s)]
        if not ts:
            raise LogError(f"{self.path}: ULog without data messages with a usable time stamp")
        self.duration_s = (max(int(a.max()) for a in ts) - min(int(a.min()) for a in ts)) / 1e6
        bat = self._topic("battery_status")
        if bat is None:
            raise LogError(f"{self.path}: ULog without battery_status: nothing to emit")
        order = np.argsort(bat.t_s, kind="stable")
        t = bat.t_s[order]
        b = {k: np.asarray(v)[order].astype(float) for k, v in bat.cols.items()}
        self.t_s = t
        n = len(t)
        c = self.cols
        age = MAX_KINEMATIC_AGE_S
        # PX4 battery_status: -1 / 0 / NaN mean "not measured" (msg/BatteryStatus.msg).
        c["voltage_v"] = np.where(b["voltage_v"] > 0, b["voltage_v"], np.nan)
        c["current_a"] = np.where(b["current_a"] >= 0, b["current_a"], np.nan)
        c["consumed_ah"] = np.where(b["discharged_mah"] >= 0, units.mah_to_ah(b["discharged_mah"]), np.nan)
        self._lacks["consumed_wh"] = "PX4 battery_status has no energy counter"
        c["autopilot_remaining"] = np.where((b["remaining"] >= 0) & (b["remaining"] <= 1), b["remaining"], np.nan)
        if "time_remaining_s" in b:
            tr = b["time_remaining_s"]
            c["autopilot_time_remaining_s"] = np.where(np.isfinite(tr) & (tr > 0), tr, np.nan)
            if not np.isfinite(c["autopilot_time_remaining_s"]).any():
                cap = float(self._ulog.initial_parameters.get("BAT1_CAPACITY", -1.0))
                self._lacks["autopilot_time_remaining_s"] = (
                    "PX4 reported no time_remaining_s (NaN/0 throughout"
                    + (", BAT1_CAPACITY not configured)" if cap <= 0 else ")"))

        lp = self._topic("vehicle_local_position")
        if lp is not None:
            cols = ["x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az", "dist_bottom", "ref_alt", "xy_valid",
                    "z_valid", "v_xy_valid", "v_z_valid", "dist_bottom_valid", "z_global"]
            cols = [k for k in cols if k in lp.cols]
            p = _asof(lp, t, cols, age)
            xy_ok = p.get("xy_valid", np.ones(n)) == 1
            z_ok = p.get("z_valid", np.ones(n)) == 1
            vxy_ok = p.get("v_xy_valid", np.ones(n)) == 1
            vz_ok = p.get("v_z_valid", np.ones(n)) == 1
            c["pos_ned_m"] = np.stack([np.where(xy_ok, p["x"], np.nan), np.where(xy_ok, p["y"], np.nan),
                                       np.where(z_ok, p["z"], np.nan)], axis=1)
            c["vel_ned_m_s"] = np.stack([np.where(vxy_ok, p["vx"], np.nan), np.where(vxy_ok, p["vy"], np.nan),
                                         np.where(vz_ok, p["vz"], np.nan)], axis=1)
            c["acc_ned_m_s2"] = np.stack([p["ax"], p["ay"], p["az"]], axis=1)
            if "dist_bottom" in p:
                c["height_agl_m"] = np.where(p.get("dist_bottom_valid", np.ones(n)) == 1, p["dist_bottom"], np.nan)
            if not xy_ok.any():
                self._notes.append("vehicle_local_position: horizontal position/velocity flagged invalid "
                                   "throughout (xy_valid/v_xy_valid = 0): NaN, only z/vz used")
            if "dist_bottom" in p and not (p.get("dist_bottom_valid", np.ones(n)) == 1).any():
                self._lacks["height_agl_m"] = "dist_bottom never valid (no rangefinder / terrain estimate)"
            if "ref_alt" in p and "z_global" in p:
                c["alt_amsl_m"] = np.where((p["z_global"] == 1) & z_ok, p["ref_alt"] - p["z"], np.nan)
        else:
            for k in ("pos_ned_m", "vel_ned_m_s", "acc_ned_m_s2", "height_agl_m"):
                self._lacks[k] = "no vehicle_local_position"
        att = self._topic("vehicle_attitude")
        if att is not None:
            q = _asof(att, t, ["q[0]", "q[1]", "q[2]", "q[3]"], age)
            c["q_wxyz"] = np.stack([q["q[0]"], q["q[1]"], q["q[2]"], q["q[3]"]], axis=1)
        else:
            self._lacks["q_wxyz"] = "no vehicle_attitude"
        sc = self._topic("sensor_combined")
        av = self._topic("vehicle_angular_velocity")
        if av is not None:
            r = _asof(av, t, ["xyz[0]", "xyz[1]", "xyz[2]"], age)
            c["rates_frd_rad_s"] = np.stack([r["xyz[0]"], r["xyz[1]"], r["xyz[2]"]], axis=1)
        elif sc is not None:
            r = _asof(sc, t, ["gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]"], age)
            c["rates_frd_rad_s"] = np.stack([r[f"gyro_rad[{i}]"] for i in range(3)], axis=1)
        va = self._topic("vehicle_acceleration")
        if va is not None:  # bias-corrected specific force, body FRD
            a = _asof(va, t, ["xyz[0]", "xyz[1]", "xyz[2]"], age)
            c["accel_frd_m_s2"] = np.stack([a["xyz[0]"], a["xyz[1]"], a["xyz[2]"]], axis=1)
        elif sc is not None:
            a = _asof(sc, t, [f"accelerometer_m_s2[{i}]" for i in range(3)], age)
            c["accel_frd_m_s2"] = np.stack([a[f"accelerometer_m_s2[{i}]"] for i in range(3)], axis=1)
        am = self._topic("actuator_motors")
        if am is not None:
            ctl = [k for k in (f"control[{i}]" for i in range(16)) if k in am.cols and np.isfinite(am.cols[k]).any()]
            r = _asof(am, t, ctl, age)
            c["motor_outputs"] = np.stack([r[k] for k in ctl], axis=1) if ctl else np.zeros((n, 0))
        else:
            self._lacks["motor_outputs"] = "no actuator_motors"
        ld = self._topic("vehicle_land_detected")
        if ld is not None:
            c["in_air"] = 1.0 - _asof(ld, t, ["landed"], None)["landed"]
        else:
            self._lacks["in_air"] = "no vehicle_land_detected"
        vs = self._topic("vehicle_status")
        if vs is not None:
            a = _asof(vs, t, ["arming_state"], None)["arming_state"]
            c["armed"] = np.where(np.isfinite(a), (a == PX4_ARMING_STATE_ARMED).astype(float), np.nan)
        else:
            self._lacks["armed"] = "no vehicle_status"
        gps = self._topic("vehicle_gps_position")
        if gps is not None:
            if "latitude_deg" in gps.cols:
                lat_k, lon_k, scale = "latitude_deg", "longitude_deg", 1.0
            else:  # PX4 < 1.14: int degE7
                lat_k, lon_k, scale = "lat", "lon", 1e-7
            g = _asof(gps, t, [lat_k, lon_k, "fix_type"], age)
            fix = g["fix_type"] >= 3
            if not fix.any():
                for k in ("lat_deg", "lon_deg", "alt_amsl_m"):
                    self._lacks[k] = "no GPS fix in this log (vehicle_gps_position fix_type < 3 throughout)"
            c["lat_deg"] = np.where(fix, g[lat_k] * scale, np.nan)
            c["lon_deg"] = np.where(fix, g[lon_k] * scale, np.nan)
            if "alt_amsl_m" not in c and "altitude_msl_m" in gps.cols:
                c["alt_amsl_m"] = np.where(fix, _asof(gps, t, ["altitude_msl_m"], age)["altitude_msl_m"], np.nan)
        else:
            self._lacks["lat_deg"] = self._lacks["lon_deg"] = "no vehicle_gps_position"
        asp = self._topic("airspeed_validated")
        if asp is not None and "true_airspeed_m_s" in asp.cols:
            c["airspeed_m_s"] = _asof(asp, t, ["true_airspeed_m_s"], age)["true_airspeed_m_s"]
        else:
            self._lacks["airspeed_m_s"] = "no airspeed_validated (no airspeed sensor)"
        for k in ("esc_rpm", "esc_voltage_v", "esc_current_a"):
            self._lacks[k] = "no esc_status read"
        self._lacks["mission_seq"] = "not mapped from ULog"
        self._check_ranges()
        cap = float(u.initial_parameters.get("BAT1_CAPACITY", -1.0))
        self._check_current_plausibility(float(units.mah_to_ah(cap)) if cap > 0 else math.nan)


# ============================================================================================
def _sniff(path: str) -> str:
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
    if len(head) >= 9 and head[8] in (0xFD, 0xFE) and \
            TLOG_TS_MIN_US <= int.from_bytes(head[:8], "big") <= TLOG_TS_MAX_US:
        return "tlog"
    ext = os.path.splitext(path)[1].lower()
    # Damaged start: fall back on the extension (the reader then resyncs or reports).
    return {".tlog": "tlog", ".bin": "dataflash", ".log": "dataflash", ".ulg": "ulog"}.get(ext, "unknown")


def open_log(path: str | os.PathLike, *, skip_fields: frozenset[str] | set[str] = frozenset()) -> LogSource:
    """Open a flight log by content (magic bytes), extension as fallback. Raises LogError if unusable.

    ``skip_fields``: sample fields the consumer does not read; a .tlog reader then leaves the
    messages that feed only those fields undecoded (``mavlink_decode.ONLY_FIELDS_OF_MSG_ID``; their
    sample values stay unknown, the capabilities still list them as present). The columnar
    readers read their topics anyway."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise LogAccessError(f"{path}: no such file")
    if not os.path.isfile(path):
        raise LogAccessError(f"{path}: not a regular file")
    try:
        kind = _sniff(path)
        if kind == "ulog":
            src: LogSource = ULogSource(path)
        elif kind == "dataflash":
            src = DataFlashSource(path)
        elif kind == "tlog":
            src = TlogSource(path, skip_fields=frozenset(skip_fields))
        else:
            raise LogError(f"{path}: unknown log format (no ULog/DataFlash/tlog signature)")
    except OSError as e:  # permission denied, I/O error: one line, not a traceback
        raise LogAccessError(f"{path}: cannot read: {e.strerror or e}") from e
    for e in src.errors:
        log.warning("%s: %s (offset=%s, message=%s)", path, e.reason, e.offset, e.message_index)
    return src
