"""Log readers and `powersvc replay` on damaged, unreadable and hostile files: range and time checks
at the edge, resynchronisation past bad regions, one clear line instead of a traceback."""
from __future__ import annotations

import builtins
import math
import os
import struct
import subprocess
import sys

import numpy as np
import pytest

from powersvc.adapters import logs
from powersvc.adapters.logs import DataFlashSource, LogError, open_log
from powersvc.core import limits
from powersvc.core.limits import DropCounter
from support.logfiles import (dataflash_boundary, dataflash_record_offsets, replay, sane_summary, tlog_bytes,
                              ulog_boundary)

MB = 1_000_000


# ---------------------------------------------------------------------------- unreadable logs
def _one_error_line(r, *words: str) -> bool:
    lines = r.stderr.strip().splitlines()
    return len(lines) == 1 and lines[0].startswith("powersvc replay") and all(w in lines[0] for w in words)


def test_a_log_that_cannot_be_opened_is_one_line_with_exit_2(tmp_path, monkeypatch, ulog_path):
    p = tmp_path / "flight.ulg"
    p.write_bytes(ulog_path.read_bytes()[:200_000])
    real_open = builtins.open

    def denied(file, *a, **k):  # what open() raises on a file without read permission
        if os.fspath(file) == str(p):
            raise PermissionError(13, "Permission denied", str(p))
        return real_open(file, *a, **k)

    monkeypatch.setattr(builtins, "open", denied)
    r = replay(p)
    assert r.rc == 2 and _one_error_line(r, "Permission denied", str(p)), r.stderr
    with pytest.raises(logs.LogAccessError):
        open_log(p)


def test_a_folder_or_an_unsearchable_path_is_one_line_with_exit_2(tmp_path, monkeypatch):
    r = replay(tmp_path)
    assert r.rc == 2 and _one_error_line(r, "not a regular file"), r.stderr
    p = tmp_path / "sub" / "f.bin"
    real_stat = os.stat

    def no_search(path, *a, **k):  # a folder on the way without x permission
        if os.fspath(path) == str(p):
            raise PermissionError(13, "Permission denied", str(p))
        return real_stat(path, *a, **k)

    monkeypatch.setattr(os, "stat", no_search)
    r = replay(p)
    assert r.rc == 2 and _one_error_line(r, "Permission denied"), r.stderr


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads a file whatever its mode (tested above by patching open)")
def test_chmod_000_log_is_one_line_with_exit_2(tmp_path, ulog_path):
    p = tmp_path / "locked.ulg"
    p.write_bytes(ulog_path.read_bytes()[:100_000])
    p.chmod(0)
    r = subprocess.run([sys.executable, "-m", "powersvc", "replay", str(p), "--profile", "generic-1500"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "Permission denied" in r.stderr


# ---------------------------------------------------------------------------- DataFlash bad regions
@pytest.fixture(scope="module")
def bin_full(dataflash_path):
    data = dataflash_path.read_bytes()
    return data, list(open_log(dataflash_path))


@pytest.mark.parametrize("fill", [b"\x00", b"\xff"])
def test_a_filled_region_in_a_bin_is_skipped_and_everything_else_read(tmp_path, bin_full, fill):
    data, full = bin_full
    at = dataflash_boundary(data, len(data) // 2)
    p = tmp_path / "filled.bin"
    p.write_bytes(data[:at] + fill * MB + data[at:])
    src = open_log(p)
    s = list(src)
    # The region is exactly the inserted bytes; every battery record around it is read unchanged.
    assert src.skipped_bytes == MB
    assert [e.offset for e in src.errors] == [at] and "skipped 1000000 bad bytes" in src.errors[0].reason
    assert [(x.t_s, x.voltage_v) for x in s] == [(x.t_s, x.voltage_v) for x in full]


def test_a_filled_region_inside_a_record_costs_that_record_only(tmp_path, bin_full):
    data, full = bin_full
    curr = dataflash_record_offsets(data, "CURR")
    at = curr[len(curr) // 2] + 7  # inside a battery record: it is torn, the others survive
    p = tmp_path / "torn.bin"
    p.write_bytes(data[:at] + b"\x00" * 300_000 + data[at:])
    s = list(open_log(p))
    assert len(s) == len(full) - 1
    assert {x.t_s for x in full} - {x.t_s for x in s} == {full[len(curr) // 2].t_s}


def test_mid_file_corruption_is_skipped_and_the_rest_read(tmp_path, bin_full):
    """A damaged record header at 45 % used to stop reading (55 % unread): now only it is lost."""
    data, full = bin_full
    bad = bytearray(data)
    at = dataflash_boundary(data, int(len(data) * 0.45))
    bad[at + 2] = 0x07  # the message type byte of that record: a type the log never defined
    bad[at + 40:at + 90] = np.random.default_rng(5).integers(0, 256, 50, dtype=np.uint8).tobytes()
    p = tmp_path / "mid.bin"
    p.write_bytes(bytes(bad))
    src = open_log(p)
    s = list(src)
    assert len(s) >= len(full) - 2
    assert s[-1].t_s == full[-1].t_s  # read to the end
    assert src.skipped_bytes > 0 and any(e.offset == at and "skipped" in e.reason for e in src.errors)
    assert src.duration_s == pytest.approx(361.3, abs=0.1)  # as the undamaged log


def test_dataflash_columns_equal_pymavlinks(dataflash_path):
    """The columnar reader gives what pymavlink's DFReader gives, record by record (CURR, ATT)."""
    from pymavlink import DFReader

    os.environ["PYMAVLINK_FAST_INDEX"] = "0"
    try:
        ref = DFReader.DFReader_binary(str(dataflash_path))
    finally:
        os.environ.pop("PYMAVLINK_FAST_INDEX", None)
    want = {"CURR": [], "ATT": []}
    while (m := ref.recv_match(type=list(want))) is not None:
        want[m.get_type()].append((m.TimeUS / 1e6, m.Volt if m.get_type() == "CURR" else m.Roll))
    src = DataFlashSource(str(dataflash_path))
    got_curr = list(zip(src._topics["CURR"].t_s.tolist(), src._topics["CURR"].cols["Volt"].tolist()))
    got_att = list(zip(src._topics["ATT"].t_s.tolist(), src._topics["ATT"].cols["Roll"].tolist()))
    assert got_curr == want["CURR"] and got_att == want["ATT"]
    assert len(got_curr) == 2025  # 362 s of CURR at ~5.6 Hz (README)


# ---------------------------------------------------------------------------- range and time checks
def _patch_bin(data: bytes, name: str, field_offset: int, fmt: str, value, which) -> bytes:
    out = bytearray(data)
    offs = dataflash_record_offsets(data, name)
    for i in which:
        struct.pack_into(fmt, out, offs[i] + 3 + field_offset, value)
    return bytes(out)


def test_out_of_range_values_in_a_bin_become_unknown_and_are_counted(tmp_path, bin_full):
    data, full = bin_full
    # CURR "QhhhHfh": TimeUS, Throttle, Volt (int16 cV) at byte 10 of the body. 300 V: beyond 18S.
    bad_rows = [100, 500, 1500]
    p = tmp_path / "volts.bin"
    p.write_bytes(_patch_bin(data, "CURR", 8 + 2, "<h", 30000, bad_rows))
    src = open_log(p)
    s = list(src)
    assert [i for i, x in enumerate(s) if math.isnan(x.voltage_v)] == bad_rows
    assert src.drops.counts == {"voltage_v out of range": 3}
    assert [x.voltage_v for i, x in enumerate(s) if i not in bad_rows] == \
           [x.voltage_v for i, x in enumerate(full) if i not in bad_rows]
    r = replay(p, "--rate", "0.2")
    assert r.rc == 0 and r.summary["dropped"] == {"voltage_v out of range": 3}


def test_a_corrupted_time_stamp_is_dropped_not_integrated(tmp_path, bin_full):
    data, full = bin_full
    n = len(dataflash_record_offsets(data, "CURR"))
    # The last battery record 49 days ahead, one in the middle back at 0.
    patched = _patch_bin(data, "CURR", 0, "<Q", (2**32 - 2) * 1000, [n - 1])
    patched = _patch_bin(patched, "CURR", 0, "<Q", 0, [n // 2])
    p = tmp_path / "time.bin"
    p.write_bytes(patched)
    src = open_log(p)
    s = list(src)
    assert len(s) == len(full) - 2 and all(np.diff([x.t_s for x in s]) >= 0)
    assert src.drops.counts == {"time out of order": 1, "time jump": 1}
    assert src.duration_s == pytest.approx(361.3, abs=0.1)  # as the undamaged log
    r = replay(p, "--rate", "0.2")
    assert r.rc == 0 and r.summary["duration_s"] == pytest.approx(361.3, abs=0.1)
    assert max(rec["t_s"] for rec in r.summary["final"].values()) < 420.0


@pytest.mark.parametrize("t, kept", [
    ([1.0, 2.0, 3.0, 1e9, 4.0, 5.0], [1, 1, 1, 0, 1, 1]),            # one stamp ahead: off the run
    ([1.0, 2.0, 3.0, 0.5, 4.0, 5.0], [1, 1, 1, 0, 1, 1]),            # one stamp back
    ([math.nan, -1.0, math.inf, 1.0, 2.0, 3.0], [0, 0, 0, 1, 1, 1]),  # not a boot time
    ([0.0] + [50.0 + k for k in range(5)], [0] + [1] * 5),            # alone before a jump
    ([float(k) for k in range(5)] + [4.3e6], [1] * 5 + [0]),          # alone after a jump
    ([float(k) for k in range(5)] + [200.0 + k for k in range(5)], [1] * 10),  # a pause of logging
])
def test_time_checks_of_one_topic(t, kept):
    d = DropCounter("t")
    keep = logs.time_keep_mask(np.array(t), d, "topic", periodic=True)
    assert keep.astype(int).tolist() == kept
    assert d.total == kept.count(0)


def test_range_checks_make_each_bad_value_unknown():
    src = logs.ColumnarSource("x.bin")
    src.t_s = np.arange(5.0)
    src.cols = {
        "voltage_v": np.array([12.0, 1e30, math.inf, math.nan, -5.0]),
        "vel_ned_m_s": np.array([[1.0, 2.0, 3.0], [1.0, 1e38, 0.0], [0.0] * 3, [math.nan] * 3, [-200.0, 0, 0]]),
        "q_wxyz": np.array([[1.0, 0, 0, 0], [2.0, 0, 0, 0], [0.0] * 4, [math.nan] * 4, [0.0, 1.0, 0, 0]]),
        "armed": np.array([1.0, 0.0, 7.0, math.nan, 1.0]),
        "motor_outputs": np.array([[0.5, 0.5], [0.5, 3.0], [math.nan, 0.2], [0.0, 1.0], [-0.5, 0.1]]),
    }
    src.check_ranges()
    c = src.cols
    np.testing.assert_array_equal(c["voltage_v"], [12.0, np.nan, np.nan, np.nan, np.nan])
    assert np.isnan(c["vel_ned_m_s"][[1, 3, 4]]).all() and not np.isnan(c["vel_ned_m_s"][[0, 2]]).any()
    assert np.isnan(c["q_wxyz"][[1, 2, 3]]).all() and not np.isnan(c["q_wxyz"][[0, 4]]).any()
    np.testing.assert_array_equal(c["armed"], [1.0, 0.0, np.nan, np.nan, 1.0])
    np.testing.assert_array_equal(c["motor_outputs"], [[0.5, 0.5], [0.5, np.nan], [np.nan, 0.2], [0.0, 1.0],
                                                       [np.nan, 0.1]])
    # NaN was unknown already: not counted as a drop.
    assert src.drops.counts == {"voltage_v out of range": 3, "vel_ned_m_s out of range": 2,
                                "q_wxyz not a unit quaternion": 2, "armed not a boolean": 1,
                                "motor_outputs out of range": 2}
    assert limits.VOLTAGE_V.hi < 1e30  # the bound comes from the one table


# ---------------------------------------------------------------------------- random and hostile .tlog
def test_a_random_tlog_has_no_negative_duration(tmp_path):
    """Random bytes hold a few records whose 8-byte stamp looks like a date: they must not set the span."""
    rng = np.random.default_rng(2024)
    junk = bytearray(rng.integers(0, 256, 3 * MB, dtype=np.uint8).tobytes())
    # Plant framed records with dates decades apart (and BATTERY_STATUS ids, bad CRC).
    for k, t_us in enumerate([4_000_000_000_000_000, 1_000_000_000_000_000, 2_500_000_000_000_000]):
        pos = 100_000 + k * 500_000
        junk[pos:pos + 14] = struct.pack(">Q", t_us) + bytes([0xFE, 36, 0, 1, 1, 147])
    p = tmp_path / "random.tlog"
    p.write_bytes(bytes(junk))
    with pytest.raises(LogError, match="decodes"):
        open_log(p)
    r = replay(p)
    assert r.rc == 1 and _one_error_line(r, "nothing usable"), r.stderr
    # The same junk around a real 20 s log: the span is the real log's, never the planted dates'.
    q = tmp_path / "mixed.tlog"
    q.write_bytes(bytes(junk[:1_500_000]) + tlog_bytes(200) + bytes(junk[1_500_000:]))
    src = open_log(q)
    assert len(list(src)) > 0
    assert src.duration_s == pytest.approx(19.9, abs=0.01)
    r = replay(q)
    assert r.rc == 0 and sane_summary(r.summary) and r.summary["duration_s"] == pytest.approx(19.9, abs=0.01)


# ---------------------------------------------------------------------------- small, cut and wrong files
def _small_logs(tmp_path, ulog_path, dataflash_path) -> dict[str, bytes]:
    u = ulog_path.read_bytes()
    b = dataflash_path.read_bytes()
    return {".ulg": u[:ulog_boundary(u, 600_000)], ".bin": b[:dataflash_boundary(b, 300_000)],
            ".tlog": tlog_bytes(150)}


@pytest.mark.parametrize("frac", [0.0005, 0.01, 0.5, 0.999])
def test_truncated_logs_of_each_format_replay_or_fail_in_one_line(tmp_path, ulog_path, dataflash_path, frac):
    for ext, data in _small_logs(tmp_path, ulog_path, dataflash_path).items():
        p = tmp_path / f"cut{ext}"
        p.write_bytes(data[:max(1, int(len(data) * frac))])
        r = replay(p)
        assert r.rc in (0, 1), (ext, frac, r.stderr)
        assert sane_summary(r.summary), (ext, frac)
        if r.rc == 1:
            assert _one_error_line(r, "nothing usable"), (ext, frac, r.stderr)
        if frac > 0.4:
            assert r.rc == 0 and r.summary["n_errors"] >= 1, (ext, frac)  # the cut is reported


def test_empty_garbage_and_wrongly_named_files(tmp_path, ulog_path, dataflash_path, monkeypatch):
    rng = np.random.default_rng(11)
    small = _small_logs(tmp_path, ulog_path, dataflash_path)
    cases = {"empty.bin": b"", "empty.ulg": b"", "empty.tlog": b"",
             "junk.bin": rng.integers(0, 256, 100_000, dtype=np.uint8).tobytes(),
             "zeros.bin": b"\x00" * 200_000, "ff.ulg": b"\xff" * 200_000,
             "text.tlog": b"time,voltage\n0,12.1\n" * 1000}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        r = replay(tmp_path / name)
        assert r.rc == 1 and _one_error_line(r, "nothing usable"), (name, r.stderr)
    # A real log under another format's extension: read by its content.
    for ext, data in small.items():
        for wrong in {".ulg", ".bin", ".tlog"} - {ext}:
            p = tmp_path / f"renamed{ext[1:]}{wrong}"
            p.write_bytes(data)
            r = replay(p)
            assert r.rc == 0 and r.summary["n_samples"] > 0, (ext, wrong, r.stderr)


def test_replay_of_a_damaged_log_prints_no_traceback(tmp_path, dataflash_path):
    """The real command line, as a user runs it, on a .bin with a filled region and a torn tail."""
    data = dataflash_path.read_bytes()
    at = dataflash_boundary(data, 150_000)
    p = tmp_path / "damaged.bin"
    p.write_bytes(data[:at] + b"\xff" * 200_000 + data[at:250_007])
    r = subprocess.run([sys.executable, "-m", "powersvc", "replay", str(p), "--profile", "generic-1500",
                        "--no-progress"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr
    assert "skipped 200000 bad bytes" in r.stdout and "truncated" in r.stdout


# ---------------------------------------------------------------------------- ULog bad regions
@pytest.mark.parametrize("damage", ["zeros", "ff", "header", "garbage"])
def test_ulog_resyncs_past_a_bad_region_and_reads_the_rest(tmp_path, ulog_path, damage):
    data = ulog_path.read_bytes()
    full = list(open_log(ulog_path))
    at = ulog_boundary(data, len(data) // 2)
    bad = {"zeros": data[:at] + b"\x00" * MB + data[at:], "ff": data[:at] + b"\xff" * MB + data[at:],
           "header": data[:at] + bytes([7, 0, 0x07]) + data[at + 3:],  # a message header destroyed
           "garbage": data[:at] + np.random.default_rng(9).integers(0, 256, 50_000, dtype=np.uint8).tobytes()
           + data[at:]}[damage]
    p = tmp_path / f"{damage}.ulg"
    p.write_bytes(bad)
    src = open_log(p)
    s = list(src)
    assert len(s) >= len(full) - 1 and s[-1].t_s == full[-1].t_s  # read to the end
    # Reported where it is: at the damage, or at the message before it (a message is kept only when
    # the next header is plausible).
    assert src.skipped_bytes > 0
    assert any("skipped" in e.reason and 0 <= at - e.offset <= logs.ULOG_MAX_MSG_SIZE + 3 for e in src.errors)
    if damage in ("zeros", "ff"):
        assert src.skipped_bytes == MB and [(x.t_s, x.voltage_v) for x in s] == [(x.t_s, x.voltage_v) for x in full]


def test_ulog_with_a_size_past_the_end_in_its_definitions_does_not_hang(tmp_path, ulog_path):
    """pyulog loops forever on this one (a definitions message claiming 28 KB of a 3.5 KB file)."""
    data = bytearray(ulog_path.read_bytes()[:ulog_boundary(ulog_path.read_bytes(), 1600)])
    data += struct.pack("<HB", 28767, ord("a")) + bytes(1820)
    p = tmp_path / "defs.ulg"
    p.write_bytes(bytes(data))
    r = replay(p)
    assert r.rc == 1 and _one_error_line(r, "nothing usable"), r.stderr


@pytest.mark.parametrize("tail", [1, 2])
def test_ulog_ending_inside_a_message_header_is_reported_as_truncated(tmp_path, ulog_path, tail):
    data = ulog_path.read_bytes()
    end = ulog_boundary(data, 700_000)
    p = tmp_path / "cut.ulg"
    p.write_bytes(data[:end + tail])  # one or two bytes of the next header: found by the fuzz test
    src = open_log(p)
    assert len(list(src)) > 0
    assert [e.offset for e in src.errors] == [end] and "truncated" in src.errors[0].reason


@pytest.mark.parametrize("tail", [1, 2])
def test_bin_ending_inside_a_record_header_is_reported_as_truncated(tmp_path, dataflash_path, tail):
    data = dataflash_path.read_bytes()
    end = dataflash_boundary(data, 300_000)
    p = tmp_path / "cut.bin"
    p.write_bytes(data[:end + tail])
    src = open_log(p)
    assert len(list(src)) > 0
    assert [e.offset for e in src.errors] == [end] and "truncated" in src.errors[0].reason


def test_tlog_record_stamps_far_off_and_filled_regions_do_not_change_the_span(tmp_path):
    data = tlog_bytes(300)  # 30 s at 10 Hz: 29.9 s from the first record to the last
    prefix = struct.pack(">Q", 1_700_000_000_000_000)[:4]
    last, mid = data.rfind(prefix), data.find(prefix, len(data) // 2)
    cases = {}
    b = bytearray(data)
    b[last:last + 8] = struct.pack(">Q", 4_000_000_000_000_000)  # the last record stamped in 2096
    cases["late"] = (bytes(b), {"time jump": 1})
    b = bytearray(data)
    b[mid:mid + 8] = struct.pack(">Q", 1_000_000_000_000_000)  # one in the middle in 2001
    cases["early"] = (bytes(b), {"time out of order": 1})
    cases["zeros"] = (data[:mid] + b"\x00" * MB + data[mid:], {})
    for name, (bad, drops) in cases.items():
        p = tmp_path / f"{name}.tlog"
        p.write_bytes(bad)
        src = open_log(p)
        assert len(list(src)) == 600, name  # BATTERY_STATUS + LOCAL_POSITION_NED per tick
        assert src.duration_s == pytest.approx(29.9, abs=1e-6) and src.drops.counts == drops, name
    assert src.errors and "skipped 1000000 bytes" in src.errors[0].reason
