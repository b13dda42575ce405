"""MAVLink telemetry logs (``.tlog``: an 8-byte timestamp, then one MAVLink packet, repeated),
decoded with the live link's rule (``mavlink_decode``: BATTERY_STATUS, SYS_STATUS fallback,
LOCAL_POSITION_NED), one assembler per system id."""
from __future__ import annotations

import logging
import math
import mmap
import os
from typing import Any, Iterator

import numpy as np

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters.logs.base import SAMPLE_FIELDS, LogError, LogSource, ReadError, field_present
from powersvc.adapters.logs.plausibility import time_keep_mask
from powersvc.adapters.mavlink_decode import mavlink
from powersvc.adapters.mission_download import MissionItemRecord
from powersvc.core import units
from powersvc.core.limits import DropCounter
from powersvc.samples import MissionProgress, SourceCapabilities, TelemetrySample

__all__ = ["TLOG_TS_MAX_US", "TLOG_TS_MIN_US", "TlogSource", "looks_like_tlog"]

log = logging.getLogger(__name__)

#: A .tlog record is an 8-byte big-endian UNIX time in microseconds, then one MAVLink packet.
#: Plausible range 2000-01-01 .. 2100-01-01 separates real records from garbage.
TLOG_TS_MIN_US = 946_684_800 * 1_000_000
TLOG_TS_MAX_US = 4_102_444_800 * 1_000_000


def looks_like_tlog(head: bytes) -> bool:
    """The first bytes of a file are a tlog record: a plausible timestamp, then a MAVLink magic byte."""
    return len(head) >= 9 and head[8] in (0xFD, 0xFE) and \
        TLOG_TS_MIN_US <= int.from_bytes(head[:8], "big") <= TLOG_TS_MAX_US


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
        """Span of a record clock after the log time checks (``time_keep_mask``); NaN if empty."""
        keep = time_keep_mask(t_s, drops, "tlog record time", periodic=True)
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
        unseen = list(SAMPLE_FIELDS)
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
                new = [k for k in unseen if field_present(getattr(s, k))]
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
        for k in SAMPLE_FIELDS:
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
        """The mission as the log's MISSION_ITEM(_INT) records hold it (the last of each item, cut
        to the last MISSION_COUNT)."""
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

