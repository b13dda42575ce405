"""PX4 ULog (``.ulg``), read with pyulog after repairing its message framing, merged onto the
battery_status records."""
from __future__ import annotations

import contextlib
import io
import logging
import math
import re
import struct

import numpy as np

from powersvc.adapters.logs.base import MAX_LISTED_SKIPS, LogError, ReadError
from powersvc.adapters.logs.columnar import MAX_KINEMATIC_AGE_S, ColumnarSource, Topic, asof
from powersvc.core import units

__all__ = [
    "PX4_ARMING_STATE_ARMED",
    "ULOG_HEADER_LEN",
    "ULOG_MAGIC",
    "ULOG_MAX_MSG_SIZE",
    "ULOG_RESYNC_CHAIN",
    "ULogSource",
]

log = logging.getLogger(__name__)

#: The first bytes of a ULog file (PX4 ULog file format specification: magic and version 1).
ULOG_MAGIC = b"ULog\x01\x12\x35"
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


class ULogSource(ColumnarSource):
    kind = "ulog"

    def __init__(self, path: str, *, chemistry: str | None = None) -> None:
        super().__init__(path, chemistry=chemistry)
        self._ulog = self._parse()
        self.n_messages = sum(len(d.data["timestamp"]) for d in self._ulog.data_list)
        topics: dict[str, Topic] = {}
        for d in self._ulog.data_list:
            if d.multi_id == 0 and len(d.data["timestamp"]) and d.name not in topics:
                topics[d.name] = Topic(d.data["timestamp"].astype(float) / 1e6, dict(d.data))
        self._topics = self.clean_times(topics)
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

    def _topic(self, name: str) -> Topic | None:
        tp = self._topics.get(name)
        return tp if tp is not None and len(tp.t_s) else None

    def _build(self) -> None:
        """The samples: one per battery_status record, every other topic as of that record's time,
        then the range and current plausibility checks."""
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
        t = self._merge_battery(bat)
        self._merge_local_position(t)
        self._merge_attitude(t)
        self._merge_rates_and_specific_force(t)
        self._merge_motor_outputs(t)
        self._merge_status(t)
        self._merge_gps(t)
        asp = self._topic("airspeed_validated")
        if asp is not None and "true_airspeed_m_s" in asp.cols:
            self.cols["airspeed_m_s"] = asof(asp, t, ["true_airspeed_m_s"], MAX_KINEMATIC_AGE_S)["true_airspeed_m_s"]
        else:
            self._lacks["airspeed_m_s"] = "no airspeed_validated (no airspeed sensor)"
        for k in ("esc_rpm", "esc_voltage_v", "esc_current_a"):
            self._lacks[k] = "no esc_status read"
        self._lacks["mission_seq"] = "not mapped from ULog"
        self.check_ranges()
        cap = float(u.initial_parameters.get("BAT1_CAPACITY", -1.0))
        cells = int(u.initial_parameters.get("BAT1_N_CELLS", 0) or 0)
        self.check_current_plausibility(float(units.mah_to_ah(cap)) if cap > 0 else math.nan, cells if cells > 0 else None)

    def _merge_battery(self, bat: Topic) -> np.ndarray:
        """Voltage, current, charge, remaining and time remaining from battery_status (time order);
        returns its times, the times of the samples."""
        order = np.argsort(bat.t_s, kind="stable")
        t = bat.t_s[order]
        b = {k: np.asarray(v)[order].astype(float) for k, v in bat.cols.items()}
        self.t_s = t
        c = self.cols
        # PX4 battery_status: -1 / 0 / NaN mean "not measured" (msg/BatteryStatus.msg).
        c["voltage_v"] = np.where(b["voltage_v"] > 0, b["voltage_v"], np.nan)
        c["current_a"] = np.where(b["current_a"] >= 0, b["current_a"], np.nan)
        c["consumed_ah"] = np.where(b["discharged_mah"] >= 0, units.mah_to_ah(b["discharged_mah"]), np.nan)
        self._lacks["consumed_wh"] = "PX4 battery_status has no energy counter"
        c["autopilot_remaining"] = np.where((b["remaining"] >= 0) & (b["remaining"] <= 1), b["remaining"], np.nan)
        # msg/BatteryStatus.msg: temperature in degC, NaN if unknown.
        if "temperature" in b:
            c["battery_temperature_c"] = np.where(np.isfinite(b["temperature"]), b["temperature"], np.nan)
        else:
            self._lacks["battery_temperature_c"] = "battery_status has no temperature field in this log"
        if "time_remaining_s" in b:
            tr = b["time_remaining_s"]
            c["autopilot_time_remaining_s"] = np.where(np.isfinite(tr) & (tr > 0), tr, np.nan)
            if not np.isfinite(c["autopilot_time_remaining_s"]).any():
                cap = float(self._ulog.initial_parameters.get("BAT1_CAPACITY", -1.0))
                self._lacks["autopilot_time_remaining_s"] = (
                    "PX4 reported no time_remaining_s (NaN/0 throughout"
                    + (", BAT1_CAPACITY not configured)" if cap <= 0 else ")"))
        return t

    def _merge_local_position(self, t: np.ndarray) -> None:
        """Position, velocity, acceleration (NED), height above ground and altitude AMSL from
        vehicle_local_position, each where its validity flag says so."""
        lp = self._topic("vehicle_local_position")
        if lp is None:
            for k in ("pos_ned_m", "vel_ned_m_s", "acc_ned_m_s2", "height_agl_m"):
                self._lacks[k] = "no vehicle_local_position"
            return
        n, c = len(t), self.cols
        cols = ["x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az", "dist_bottom", "ref_alt", "xy_valid",
                "z_valid", "v_xy_valid", "v_z_valid", "dist_bottom_valid", "z_global"]
        cols = [k for k in cols if k in lp.cols]
        p = asof(lp, t, cols, MAX_KINEMATIC_AGE_S)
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

    def _merge_attitude(self, t: np.ndarray) -> None:
        att = self._topic("vehicle_attitude")
        if att is None:
            self._lacks["q_wxyz"] = "no vehicle_attitude"
            return
        q = asof(att, t, ["q[0]", "q[1]", "q[2]", "q[3]"], MAX_KINEMATIC_AGE_S)
        self.cols["q_wxyz"] = np.stack([q["q[0]"], q["q[1]"], q["q[2]"], q["q[3]"]], axis=1)

    def _merge_rates_and_specific_force(self, t: np.ndarray) -> None:
        """Body rates (vehicle_angular_velocity, else sensor_combined) and specific force
        (vehicle_acceleration, else sensor_combined)."""
        c, age = self.cols, MAX_KINEMATIC_AGE_S
        sc = self._topic("sensor_combined")
        av = self._topic("vehicle_angular_velocity")
        if av is not None:
            r = asof(av, t, ["xyz[0]", "xyz[1]", "xyz[2]"], age)
            c["rates_frd_rad_s"] = np.stack([r["xyz[0]"], r["xyz[1]"], r["xyz[2]"]], axis=1)
        elif sc is not None:
            r = asof(sc, t, ["gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]"], age)
            c["rates_frd_rad_s"] = np.stack([r[f"gyro_rad[{i}]"] for i in range(3)], axis=1)
        va = self._topic("vehicle_acceleration")
        if va is not None:  # bias-corrected specific force, body FRD
            a = asof(va, t, ["xyz[0]", "xyz[1]", "xyz[2]"], age)
            c["accel_frd_m_s2"] = np.stack([a["xyz[0]"], a["xyz[1]"], a["xyz[2]"]], axis=1)
        elif sc is not None:
            a = asof(sc, t, [f"accelerometer_m_s2[{i}]" for i in range(3)], age)
            c["accel_frd_m_s2"] = np.stack([a[f"accelerometer_m_s2[{i}]"] for i in range(3)], axis=1)

    def _merge_motor_outputs(self, t: np.ndarray) -> None:
        """Normalised motor outputs: the actuator_motors controls that are ever known."""
        am = self._topic("actuator_motors")
        if am is None:
            self._lacks["motor_outputs"] = "no actuator_motors"
            return
        ctl = [k for k in (f"control[{i}]" for i in range(16)) if k in am.cols and np.isfinite(am.cols[k]).any()]
        r = asof(am, t, ctl, MAX_KINEMATIC_AGE_S)
        self.cols["motor_outputs"] = np.stack([r[k] for k in ctl], axis=1) if ctl else np.zeros((len(t), 0))

    def _merge_status(self, t: np.ndarray) -> None:
        """in_air from vehicle_land_detected, armed from vehicle_status (held until the next record)."""
        ld = self._topic("vehicle_land_detected")
        if ld is not None:
            self.cols["in_air"] = 1.0 - asof(ld, t, ["landed"], None)["landed"]
        else:
            self._lacks["in_air"] = "no vehicle_land_detected"
        vs = self._topic("vehicle_status")
        if vs is not None:
            a = asof(vs, t, ["arming_state"], None)["arming_state"]
            self.cols["armed"] = np.where(np.isfinite(a), (a == PX4_ARMING_STATE_ARMED).astype(float), np.nan)
        else:
            self._lacks["armed"] = "no vehicle_status"

    def _merge_gps(self, t: np.ndarray) -> None:
        """Latitude, longitude (and altitude AMSL when the local position gave none) with a 3D fix."""
        gps = self._topic("vehicle_gps_position")
        if gps is None:
            self._lacks["lat_deg"] = self._lacks["lon_deg"] = "no vehicle_gps_position"
            return
        c, age = self.cols, MAX_KINEMATIC_AGE_S
        if "latitude_deg" in gps.cols:
            lat_k, lon_k, scale = "latitude_deg", "longitude_deg", 1.0
        else:  # PX4 < 1.14: int degE7
            lat_k, lon_k, scale = "lat", "lon", 1e-7
        g = asof(gps, t, [lat_k, lon_k, "fix_type"], age)
        fix = g["fix_type"] >= 3
        if not fix.any():
            for k in ("lat_deg", "lon_deg", "alt_amsl_m"):
                self._lacks[k] = "no GPS fix in this log (vehicle_gps_position fix_type < 3 throughout)"
        c["lat_deg"] = np.where(fix, g[lat_k] * scale, np.nan)
        c["lon_deg"] = np.where(fix, g[lon_k] * scale, np.nan)
        if "alt_amsl_m" not in c and "altitude_msl_m" in gps.cols:
            c["alt_amsl_m"] = np.where(fix, asof(gps, t, ["altitude_msl_m"], age)["altitude_msl_m"], np.nan)
