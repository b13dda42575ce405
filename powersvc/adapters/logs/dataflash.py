"""ArduPilot DataFlash logs: binary ``.bin`` (read column-wise with numpy, resynchronising past
corruption) and text ``.log`` (pymavlink's DFReader), merged onto the battery records (CURR/BAT)."""
from __future__ import annotations

import contextlib
import io
import logging
import math
import mmap
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters.logs.base import MAX_LISTED_SKIPS, LogError, ReadError
from powersvc.adapters.logs.columnar import MAX_KINEMATIC_AGE_S, ColumnarSource, Topic, asof
from powersvc.adapters.logs.plausibility import outside
from powersvc.adapters.mission_download import MissionItemRecord
from powersvc.core import limits, units

__all__ = [
    "DATAFLASH_BIN_HEAD",
    "DATAFLASH_TEXT_HEAD",
    "DF_EV_ARMED",
    "DF_EV_DISARMED",
    "DF_EV_LAND_COMPLETE",
    "DF_EV_NOT_LANDED",
    "DF_FMT_LEN",
    "DF_FMT_TYPE",
    "DF_HEAD1",
    "DF_HEAD2",
    "DF_HEADER_LEN",
    "DataFlashScan",
    "DataFlashSource",
]

log = logging.getLogger(__name__)

#: The first bytes of a binary DataFlash log (a record header) and of a text one (its FMT line).
DATAFLASH_BIN_HEAD = b"\xa3\x95"
DATAFLASH_TEXT_HEAD = b"FMT, "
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


class DataFlashScan:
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


class DataFlashSource(ColumnarSource):
    kind = "dataflash"

    def __init__(self, path: str, *, chemistry: str | None = None) -> None:
        super().__init__(path, chemistry=chemistry)
        self._params: dict[str, float] = {}
        self._cmds: list[dict] = []
        self._fmt_info: dict[str, dict[str, tuple[str, float | None]]] = {}
        with open(self.path, "rb") as f:
            head = f.read(len(DATAFLASH_TEXT_HEAD))
        if not head:
            raise LogError(f"{self.path}: empty file")
        topics = self._read_text() if head.startswith(DATAFLASH_TEXT_HEAD) else self._read_binary()
        self._topics = self.clean_times(topics)
        self._build()

    # ---------------------------------------------------------------------- binary
    def _read_binary(self) -> dict[str, Topic]:
        with open(self.path, "rb") as f:
            buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            scan = DataFlashScan(buf)
            topics: dict[str, Topic] = {}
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

    def _columns_to_topic(self, name: str, cols: dict[str, np.ndarray]) -> Topic | None:
        if "TimeUS" in cols:
            t = cols["TimeUS"] / 1e6
        elif "TimeMS" in cols:  # logs before ArduPilot 3.3 time in ms
            t = cols["TimeMS"] / 1e3
        else:
            self._notes.append(f"{name} records without a time column: not used")
            return None
        return Topic(t_s=t, cols=cols)

    # ---------------------------------------------------------------------- text (.log)
    def _read_text(self) -> dict[str, Topic]:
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

    def _instance0(self, typ: str) -> Topic | None:
        tp = self._topics.get(typ)
        if tp is None:
            return None
        for inst in ("Instance", "Inst", "I", "C"):
            if inst in tp.cols:
                keep = tp.cols[inst] == 0
                return Topic(tp.t_s[keep], {k: v[keep] for k, v in tp.cols.items()})
        return tp

    def _build(self) -> None:
        """The samples: one per battery record (instance 0 of BAT, else CURR), every other topic as
        of that record's time, then the range and current plausibility checks."""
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
        t = self._merge_battery(bat_typ)
        self._merge_attitude(t)
        self._merge_imu(t)
        self._merge_ekf(t)
        self._merge_height(t)
        self._merge_position(t)
        self._lacks["airspeed_m_s"] = "no airspeed records read (ARSP not mapped)"
        self._merge_motor_outputs(t)
        for k in ("esc_rpm", "esc_voltage_v", "esc_current_a"):
            self._lacks[k] = "no ESC telemetry records read"
        self._lacks["mission_seq"] = "not mapped from DataFlash"
        self._events(t)
        self.check_ranges()
        cap_mah = self._params.get("BATT_CAPACITY", math.nan)
        if "current_a" in self.cols:
            self.check_current_plausibility(float(units.mah_to_ah(cap_mah)))
        if not any(k.startswith(("lat", "lon")) for k in self.cols):
            self._notes.append("no GPS: position only from the EKF (local NED)")

    def _merge_battery(self, bat_typ: str) -> np.ndarray:
        """Voltage, current, charge, energy and remaining from the battery records (time order);
        returns their times, the times of the samples."""
        bat = self._instance0(bat_typ)
        order = np.argsort(bat.t_s, kind="stable")
        t = bat.t_s[order]
        self.t_s = t
        c = self.cols
        bc = {k: v[order] for k, v in bat.cols.items()}
        c["voltage_v"] = np.asarray(self._unit_scale(bat_typ, "Volt", units.cv_to_v)(bc["Volt"]), dtype=float)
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
        self._merge_battery_temperature(bat_typ, bc)
        self._lacks.setdefault("autopilot_time_remaining_s", "ArduPilot logs no time-remaining estimate")
        return t

    def _merge_battery_temperature(self, bat_typ: str, bc: dict[str, np.ndarray]) -> None:
        """BAT.Temp in degC (int16 cdegC, format "c"); ArduPilot logs 0 when the monitor has no
        temperature (AP_BattMonitor_Logging.cpp: ``temperature_cd = 0`` unless ``get_temperature``), so
        exactly 0 is unknown. CURR records (older logs) carry none."""
        if "Temp" not in bc:
            self._lacks["battery_temperature_c"] = "no Temp column in the battery records"
            return
        temp_c = np.asarray(self._unit_scale(bat_typ, "Temp", units.cdeg_to_deg)(bc["Temp"]), dtype=float)
        self.cols["battery_temperature_c"] = np.where(temp_c == 0.0, np.nan, temp_c)

    def _merge_attitude(self, t: np.ndarray) -> None:
        """Attitude quaternion from ATT roll/pitch/yaw (deg); an angle out of range makes it unknown."""
        T = self._topics
        if "ATT" not in T:
            self._lacks["q_wxyz"] = "no ATT records"
            return
        att = asof(T.get("ATT"), t, ["Roll", "Pitch", "Yaw"], MAX_KINEMATIC_AGE_S)
        ang = [units.deg_to_rad(att[k]) for k in ("Roll", "Pitch", "Yaw")]
        bad = np.any([outside(a, limits.ANGLE_RAD) for a in ang], axis=0)
        self.drops.drop("attitude angle out of range", f"[{limits.ANGLE_RAD.lo:g}, {limits.ANGLE_RAD.hi:g}] rad",
                        int(bad.sum()))
        self.cols["q_wxyz"] = md.euler_zyx_to_quat_wxyz_array(*(np.where(bad, np.nan, a) for a in ang))

    def _merge_imu(self, t: np.ndarray) -> None:
        """Body rates and specific force from the first IMU."""
        imu = self._instance0("IMU")
        if imu is None:
            self._lacks["rates_frd_rad_s"] = self._lacks["accel_frd_m_s2"] = "no IMU records"
            return
        g = asof(imu, t, ["GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ"], MAX_KINEMATIC_AGE_S)
        self.cols["rates_frd_rad_s"] = np.stack([g["GyrX"], g["GyrY"], g["GyrZ"]], axis=1)
        self.cols["accel_frd_m_s2"] = np.stack([g["AccX"], g["AccY"], g["AccZ"]], axis=1)

    def _merge_ekf(self, t: np.ndarray) -> None:
        """Local NED position and velocity from the EKF (XKF1, else NKF1, else EKF1)."""
        T = self._topics
        ekf_name = next((k for k in ("XKF1", "NKF1", "EKF1") if k in T), None)
        if ekf_name:
            e = asof(self._instance0(ekf_name), t, ["VN", "VE", "VD", "PN", "PE", "PD"], MAX_KINEMATIC_AGE_S)
            self.cols["vel_ned_m_s"] = np.stack([e["VN"], e["VE"], e["VD"]], axis=1)
            self.cols["pos_ned_m"] = np.stack([e["PN"], e["PE"], e["PD"]], axis=1)
        else:
            self._lacks["vel_ned_m_s"] = self._lacks["pos_ned_m"] = "no EKF (XKF1/NKF1/EKF1) records"
        self._lacks["acc_ned_m_s2"] = "DataFlash logs no kinematic NED acceleration"

    def _merge_height(self, t: np.ndarray) -> None:
        """Height above home: POS.RelHomeAlt, else CTUN.Alt (inertial alt above home), else BARO.Alt."""
        T, c, age = self._topics, self.cols, MAX_KINEMATIC_AGE_S
        if "POS" in T and "RelHomeAlt" in T["POS"].cols:
            c["height_agl_m"] = asof(T["POS"], t, ["RelHomeAlt"], age)["RelHomeAlt"]
        elif "CTUN" in T:
            c["height_agl_m"] = asof(T["CTUN"], t, ["Alt"], age)["Alt"]
        elif "BARO" in T:
            c["height_agl_m"] = asof(self._instance0("BARO"), t, ["Alt"], age)["Alt"]

    def _merge_position(self, t: np.ndarray) -> None:
        """Latitude, longitude, altitude AMSL: POS, else the first GPS with a 3D fix."""
        T, c, age = self._topics, self.cols, MAX_KINEMATIC_AGE_S
        gps = self._instance0("GPS")
        if "POS" in T:
            p = asof(T["POS"], t, ["Lat", "Lng", "Alt"], age)
            c["lat_deg"], c["lon_deg"], c["alt_amsl_m"] = p["Lat"], p["Lng"], p["Alt"]
        elif gps is not None and len(gps.t_s):
            p = asof(gps, t, ["Status", "Lat", "Lng", "Alt"], age)
            fix = p["Status"] >= 3  # GPS_FIX_TYPE_3D_FIX
            for k, src in (("lat_deg", "Lat"), ("lon_deg", "Lng"), ("alt_amsl_m", "Alt")):
                c[k] = np.where(fix, p[src], np.nan)
        else:
            for k in ("lat_deg", "lon_deg", "alt_amsl_m"):
                self._lacks[k] = "no GPS in this log (no GPS/POS records)"

    def _merge_motor_outputs(self, t: np.ndarray) -> None:
        """Normalised motor outputs from RCOU: the leading channels that are ever driven."""
        rc = self._topics.get("RCOU")
        if rc is None:
            self._lacks["motor_outputs"] = "no RCOU records"
            return
        chans = [k for k in (f"C{i}" for i in range(1, 33)) if k in rc.cols] or \
                [k for k in (f"Ch{i}" for i in range(1, 33)) if k in rc.cols]
        # Motors are the leading channels that are ever driven (0 us = channel off).
        used = []
        for k in chans:
            if (rc.cols[k] > 0).any():
                used.append(k)
            else:
                break
        r = asof(rc, t, used, MAX_KINEMATIC_AGE_S)
        pwm = np.stack([r[k] for k in used], axis=1) if used else np.zeros((len(t), 0))
        # 0 us: channel off (unknown); outside the PWM range: garbage, not full or idle throttle.
        bad = (pwm != 0) & outside(pwm, limits.SERVO_PWM_US)
        self.drops.drop("RCOU pwm out of range", f"[{limits.SERVO_PWM_US.lo:g}, {limits.SERVO_PWM_US.hi:g}] us",
                        int(bad.sum()))
        self.cols["motor_outputs"] = np.where((pwm > 0) & ~bad, units.pwm_us_to_unit(np.nan_to_num(pwm)), np.nan)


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
            self.cols[name] = asof(Topic(et[keep], {"v": vals[keep]}), t, ["v"], None)["v"] if keep.any() \
                else np.full(n, np.nan)

    def mission_items(self) -> list:
        """The mission as the log's CMD records hold it (by item number)."""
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

