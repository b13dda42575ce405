"""`powersvc replay` on the two real logs, plus the energy integral and bad input."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from powersvc.replay import energy_integral_wh
from support.schema import schemas_from_markdown, validate_json

DOCS = Path(__file__).resolve().parents[2] / "docs" / "schema.md"
TIMEOUT_S = 240


def powersvc(*args, timeout=TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "powersvc", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def prediction_schema():
    return schemas_from_markdown(DOCS.read_text(encoding="utf-8"))["powersvc/prediction/v1"]


# ---------------------------------------------------------------------------------------------
def test_energy_integral_known_values():
    t = np.arange(0.0, 37.0, 1.0)                         # 0..36 s
    assert energy_integral_wh(t, np.full(t.size, 100.0))[0] == pytest.approx(1.0)  # 100 W x 36 s = 1 Wh
    # a ramp 0 -> 360 W over 36 s: trapezoid exact, 0.5 * 360 * 36 J = 1.8 Wh
    assert energy_integral_wh(t, 10.0 * t)[0] == pytest.approx(1.8)
    # NaN samples are skipped (bridged: gap 2 s <= max gap), order does not matter
    p = np.full(t.size, 100.0)
    p[5] = np.nan
    e, gaps = energy_integral_wh(t[::-1], p[::-1])
    assert e == pytest.approx(1.0) and gaps == 0.0
    # a 10 s hole is not bridged and is reported
    keep = (t < 10) | (t >= 20)
    e, gaps = energy_integral_wh(t[keep], np.full(keep.sum(), 100.0))
    assert gaps == pytest.approx(11.0) and e == pytest.approx(100.0 * (36 - 11) / 3600.0)
    assert math.isnan(energy_integral_wh([1.0], [5.0])[0])


def _ulog_reference_energy_wh(path: Path) -> float:
    """The log's own V*I straight from PX4 battery_status (pyulog), independent of our readers."""
    from pyulog import ULog

    d = ULog(str(path), ["battery_status"]).data_list[0].data
    t = d["timestamp"] * 1e-6
    v = d["voltage_v"].astype(float)
    i = d["current_a"].astype(float)
    ok = (v > 0) & (i >= 0)          # PX4: current -1 = unknown
    t, p = t[ok], (v * i)[ok]
    return float(np.sum(0.5 * (p[1:] + p[:-1]) * np.diff(t)) / 3600.0)


def test_replay_ulog(tmp_path, ulog_path, prediction_schema):
    out = tmp_path / "pred.jsonl"
    r = powersvc("replay", ulog_path, "--profile", "generic-1500", "--out", out, "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout)
    # predictions come out, one per line, valid against the documented schema
    lines = out.read_text().splitlines()
    assert len(lines) == summary["n_predictions"] > 0
    recs = [json.loads(x) for x in lines]
    for rec in recs[:: max(1, len(recs) // 20)]:
        assert validate_json(rec, prediction_schema) == []
    assert {rec["vehicle"] for rec in recs} == set(summary["vehicles"])
    ts = [rec["t_s"] for rec in recs]
    assert ts == sorted(ts)
    # 2 Hz of log time over a 93 s flight (log README): about 185 records, not one per sample
    assert 0.8 * 2.0 * summary["duration_s"] <= len(recs) <= 1.2 * 2.0 * summary["duration_s"] + 2
    # energy used matches the log's own V*I integral within 2 %
    ref = _ulog_reference_energy_wh(ulog_path)
    assert summary["energy_used_wh"] == pytest.approx(ref, rel=0.02)
    # and is consistent with PX4's own charge counter (439 mAh at 28.5-31 V, README): 12.5-13.6 Wh
    assert 0.439 * 28.5 * 0.95 <= summary["energy_used_wh"] <= 0.439 * 31.0 * 1.05
    # what the log lacked is named
    assert "consumed_wh" in summary["lacks"] and "lat_deg" in summary["lacks"]
    assert summary["final"][summary["vehicles"][0]]["schema"] == "powersvc/prediction/v1"
    # the human summary says the same things
    r2 = powersvc("replay", ulog_path, "--profile", "generic-1500", "--no-progress", "--speed", "1000")
    assert r2.returncode == 0
    assert "energy used (log V*I)" in r2.stdout and "the log lacked:" in r2.stdout
    assert "consumed_wh" in r2.stdout and "final " in r2.stdout


def test_replay_dataflash_says_current_unusable(dataflash_path, prediction_schema):
    r = powersvc("replay", dataflash_path, "--profile", "generic-1500", "--json", "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["n_predictions"] > 0
    # the current channel is flagged unusable (README): no energy figure, and the summary says why
    assert s["energy_used_wh"] is None
    assert "current unusable" in s["energy_note"]
    assert "current_a" in s["lacks"]
    assert "lat_deg" in s["lacks"]           # no GPS in this log (README)
    assert 300.0 < s["duration_s"] < 420.0   # 362 s (README)
    for rec in s["final"].values():
        assert validate_json(rec, prediction_schema) == []
        assert rec["power_w"]["measured"] is None   # unknown stays unknown, not 0


def test_replay_bad_input(tmp_path):
    garbage = tmp_path / "garbage.ulg"
    garbage.write_bytes(bytes(np.random.default_rng(7).integers(0, 256, 4096, dtype=np.uint8)))
    r = powersvc("replay", garbage, "--profile", "generic-1500", "--no-progress")
    assert r.returncode == 1 and "nothing usable" in r.stderr
    truncated = tmp_path / "trunc.ulg"
    truncated.write_bytes(b"ULog\x01\x12\x35")  # magic only
    r = powersvc("replay", truncated, "--profile", "generic-1500", "--no-progress")
    assert r.returncode == 1 and "nothing usable" in r.stderr
    r = powersvc("replay", tmp_path / "absent.ulg", "--profile", "generic-1500")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "not found" in r.stderr
    r = powersvc("replay", garbage, "--profile", "no-such-profile")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "unknown profile" in r.stderr
    r = powersvc("replay", garbage, "--profile", "generic-1500", "--speed", "-3")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_replay_with_a_prediction_worker_gives_the_same_records(tmp_path, ulog_path):
    """--jobs 2: the records' battery forward model runs in a worker process; the records are the
    same, in the same order (the worker keeps the same warm start per vehicle)."""
    one, two = tmp_path / "one.jsonl", tmp_path / "two.jsonl"
    r1 = powersvc("replay", ulog_path, "--profile", "generic-1500", "--out", one, "--no-progress", "--json")
    r2 = powersvc("replay", ulog_path, "--profile", "generic-1500", "--out", two, "--no-progress", "--json",
                  "--jobs", "2")
    assert r1.returncode == 0 and r2.returncode == 0, r2.stderr[-2000:]
    a, b = one.read_text().splitlines(), two.read_text().splitlines()
    assert len(a) == len(b) == json.loads(r1.stdout)["n_predictions"] > 100
    assert [json.loads(x) for x in a] == [json.loads(x) for x in b]
    r = powersvc("replay", ulog_path, "--profile", "generic-1500", "--jobs", "0")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--jobs" in r.stderr


def test_a_failing_prediction_worker_is_reported_not_hidden(monkeypatch):
    """A worker that fails on a job: the replay raises PredictionWorkerError with the worker's reason
    (the CLI prints it in one line and exits 1), and the worker processes are shut down."""
    from powersvc import replay_workers as svc

    workers = svc.PredictionWorkers(1)
    try:
        bad = object()  # not a PredictionJob: the worker's job handling fails
        k = workers.submit(bad)
        with pytest.raises(svc.PredictionWorkerError, match="AttributeError"):
            workers.result(k, bad)
    finally:
        workers.close()
    assert all(not p.is_alive() for p in workers._procs)


def test_automatic_jobs_fall_back_to_this_process_when_the_worker_dies(short_job):
    """--jobs automatic: a worker that dies does not lose the replay: its jobs are computed here,
    with the same result."""
    from powersvc import replay_workers as svc

    workers = svc.PredictionWorkers(1, fallback=True)
    try:
        workers._started.wait(30)
        for p in workers._procs:
            p.kill()
            p.join(5)
        k = workers.submit(short_job)
        got = workers.result(k, short_job)
    finally:
        workers.close()
    assert got.to_json() == short_job.finish(short_job.run()).to_json()


@pytest.fixture()
def short_job():
    from support.synthetic import synth_flight

    from powersvc.core.profile import load_profile
    from powersvc.engine import VehicleEngine

    eng = VehicleEngine(load_profile("f450"))
    eng.update_many(synth_flight(pattern="mixed", duration_s=60.0, kp_truth=1.1, seed=4).samples)
    return eng.prediction_job(stale=False)
