"""``powersvc replay --report DIR``: the report's files exist and parse, and its true-time-to-landing
line is right on a synthetic log whose landing time is known."""
from __future__ import annotations

import csv
import json
import math
import re

import numpy as np
import pytest

from powersvc.report import Landing, ReportCollector, ReportError, landing_time, time_to_landing_s
from powersvc.report import collect as report_collect
from support.logfiles import replay, tlog_bytes

#: The synthetic flight: 10 Hz ticks (tlog_bytes' 0.1 s), on the ground and disarmed from tick 150 on.
N_TICKS, LAND_TICK, TICK_S = 200, 150, 0.1
LANDING_T_S = LAND_TICK * TICK_S   # seconds since the first sample (the records' clock)


def test_landing_is_the_first_ground_sample_after_the_last_airborne_one():
    t = np.arange(10.0)
    in_air = np.array([0, 0, 1, 1, 1, 0, 0, 1, 1, 0], dtype=float)   # two flights: the last one ends at t = 9
    assert landing_time(t, in_air, np.full(10, np.nan)) == Landing(9.0, "landed")
    # no landed detector: the disarm
    armed = np.array([0, 1, 1, 1, 1, 1, 0, 0, 0, 0], dtype=float)
    assert landing_time(t, np.full(10, np.nan), armed) == Landing(6.0, "disarm")
    # still in the air at the end: unknown, with the reason
    ld = landing_time(t, np.ones(10), np.ones(10))
    assert ld.t_s is None and "ends before the vehicle landed" in ld.reason


def test_time_to_landing_counts_down_to_zero_and_is_unknown_after():
    left = time_to_landing_s(np.array([0.0, 4.0, 10.0, 12.0]), Landing(10.0, "landed"))
    assert left[:3].tolist() == [10.0, 6.0, 0.0] and math.isnan(left[3])
    assert np.isnan(time_to_landing_s(np.array([1.0]), Landing(None, "none", "no state"))).all()


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    log = d / "flight.tlog"
    log.write_bytes(tlog_bytes(N_TICKS, land_at_tick=LAND_TICK))
    r = replay(log, "--report", str(d / "out"))
    assert r.rc == 0, r.stderr
    return d / "out"


def test_report_files_exist_and_parse(report_dir):
    from matplotlib import image

    index = (report_dir / "index.md").read_text(encoding="utf-8")
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", index)
    assert sorted(links) == sorted(f"{k}_1.png" for k in ("time_left", "power", "soc", "flags"))
    for name in links:
        img = image.imread(report_dir / name)   # a real PNG, decoded
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 500
    doc = json.loads((report_dir / "report.json").read_text(encoding="utf-8"))
    assert set(doc["files"]) >= set(links) | {"series_1.csv"}
    assert "true time to landing" in index and "## Replay summary" in index


def test_true_time_to_landing_is_the_logs_own_landing(report_dir):
    doc = json.loads((report_dir / "report.json").read_text(encoding="utf-8"))
    v = doc["vehicles"]["1"]
    assert v["landing_source"] == "landed"
    assert v["landing_t_s"] == pytest.approx(LANDING_T_S, abs=1e-6)
    with open(report_dir / "series_1.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 30
    for row in rows:
        t = float(row["t_s"])
        left = row["true_time_to_landing_s"]
        if t <= LANDING_T_S:
            assert float(left) == pytest.approx(LANDING_T_S - t, abs=1e-3)
        else:
            assert left == ""   # after the landing: no time left to compare with


def test_missing_matplotlib_is_one_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(report_collect.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ReportError, match=r"needs matplotlib.*pip install 'powersvc\[plots\]'"):
        ReportCollector.for_replay(tmp_path / "r")
    log = tmp_path / "f.tlog"
    log.write_bytes(tlog_bytes(20))
    r = replay(log, "--report", str(tmp_path / "r"))
    assert r.rc == 2 and len(r.stderr.strip().splitlines()) == 1 and "matplotlib" in r.stderr
