"""Scoring of the foreign suite on hand-made results (exact expected figures), and one short flight through the
whole path (generate -> replay -> score -> report) via ``python -m benchmarks --sections foreign``."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from benchmarks import __main__ as bench
from benchmarks import accuracy as acc
from benchmarks.foreign import run as R
from benchmarks.foreign import scoring as S
from benchmarks.foreign.truth import load_foreign
from benchmarks.power_forecast import ForecastSeries


def _result(pred_s, true_end_s: float = 400.0, takeoff_s: float = 0.0, band=None, name="f01_1.5kg-4s-lipo_mild"):
    """A ForeignResult scored once per second on [0, end), every predictor saying ``pred_s(t)``."""
    fl = load_foreign([name])[0]
    t = np.arange(0.0, true_end_s, 1.0)
    p = np.asarray(pred_s(t), dtype=float)
    lo, hi = band if band is not None else (p * 0.9, p * 1.1)
    z = np.zeros(0)
    return R.ForeignResult(fl.name, fl.draw.set, fl.draw, true_end_s, takeoff_s, t, true_end_s - t,
                           {k: p.copy() for k in R.PREDICTORS}, {k: (lo, hi) for k in R.OURS},
                           (t >= takeoff_s + acc.SKIP_START_S) & (t <= true_end_s - acc.SKIP_END_S),
                           ForecastSeries(z, z, z.astype(bool), {h: z for h in acc.ENERGY_HORIZONS_S}))


def test_relative_error_phases_and_last_fifth():
    # predicted = 1.1 x truth in the first half, exact afterwards
    r = _result(lambda t: np.where(t < 200, 1.1 * (400 - t), 400 - t))
    e = S.rel_errors(r, "ours_current")
    assert len(e) == int(r.in_window.sum()) == 400 - 60 - 30 + 1
    assert np.allclose(e[e > 0], 0.1)
    s = S.summarize([r])
    ph = s["phases"]
    assert ph["first third"]["ours_current"]["median"] == pytest.approx(0.1)
    assert ph["last third"]["ours_current"]["median"] == pytest.approx(0.0)
    assert s["last20"]["median"] == pytest.approx(0.0)
    assert s["coverage"] == pytest.approx(1.0)   # the truth lies inside +-10 % of a prediction within 10 %


def test_false_low_counts_instants_saying_under_30_s_with_over_90_s_left():
    # the p50 says 20 s for t in [300, 310) where 100..91 s remain; 10 such instants
    r = _result(lambda t: np.where((t >= 300) & (t < 310), 20.0, 400 - t))
    assert S.false_lows(r, "ours_current") == 10
    assert S.summarize([r])["last20"]["false_lows"] == 0   # t < 320: before the last fifth of 400 s
    r2 = _result(lambda t: np.where((t >= 325) & (t < 330), 20.0, 400 - t))
    assert S.summarize([r2])["last20"]["false_lows"] == 0  # 75..71 s left: not a false low
    assert S.false_lows(r2, "ours_current") == 0


def test_band_coverage_counts_the_truth_inside_p05_p95():
    r = _result(lambda t: 400 - t, band=(lambda t: (400 - t + 5, 400 - t + 10))(np.arange(0.0, 400.0)))
    assert S.coverage(r, "ours_current") == (0, int(r.in_window.sum()))


def test_predictors_are_compared_on_common_instants_and_their_answer_rate_is_reported():
    # PX4 gives no figure in the first 100 s of the window; ours is 10 % off there and exact afterwards. On
    # common instants ours is exact (as PX4), and both are scored on the same n; PX4's answer rate shows the gap.
    r = _result(lambda t: np.where(t < 160, 1.1 * (400 - t), 400 - t))
    r.pred["px4"] = np.where(r.t < 160, np.nan, r.true_s)
    r.pred["ours_mission"][:] = np.nan       # answers nowhere on this flight: left out of the intersection
    s = S.summarize([r])
    ov = s["overall"]
    common = int((r.in_window & (r.t >= 160)).sum())
    assert ov["ours_current"]["n"] == ov["px4"]["n"] == common == s["common_instants"]["full"]
    assert ov["ours_current"]["median"] == pytest.approx(0.0)
    assert ov["px4"]["answers"] == pytest.approx(common / int(r.in_window.sum()))
    assert ov["ours_current"]["answers"] == pytest.approx(1.0)
    assert ov["ours_mission"]["n"] == 0 and ov["ours_mission"]["answers"] == 0.0
    # A false low is counted wherever ours gives a figure (not only where PX4 does).
    r2 = _result(lambda t: np.where((t >= 100) & (t < 110), 20.0, 400 - t))
    r2.pred["px4"] = np.where(r2.t < 160, np.nan, r2.true_s)
    assert S.false_lows(r2, "ours_current") == 10


def test_our_absolute_targets_count_the_instants_a_baseline_leaves_blank():
    # Ours is 10 % off in the first 100 s of the window, where PX4 gives no figure, and exact afterwards: the
    # comparison (common instants) sees 0 %, our own median/p95 and coverage must still see the 10 % instants.
    r = _result(lambda t: np.where(t < 160, 1.1 * (400 - t), 400 - t), band=None)
    r.pred["px4"] = np.where(r.t < 160, np.nan, r.true_s)
    s = S.summarize([r])
    own = s["headline_own"]
    n_all, n_off = int(r.in_window.sum()), int((r.in_window & (r.t < 160)).sum())
    assert own["n"] == n_all and s["overall"][s["headline"]]["n"] == n_all - n_off
    assert own["p95"] == pytest.approx(0.10)          # more than 5 % of the instants are 10 % off
    assert s["overall"][s["headline"]]["p95"] == pytest.approx(0.0)


def test_soc_limit_time_interpolates_between_truth_samples():
    t = np.array([0.0, 10.0, 20.0, 30.0])
    soc = np.array([0.30, 0.20, 0.10, 0.05])
    assert R.soc_limit_time_s(t, soc, 0.15) == pytest.approx(15.0)
    assert math.isnan(R.soc_limit_time_s(t, soc, 0.01))


def test_headline_is_recent_when_the_engine_emits_it():
    r = _result(lambda t: 400 - t)
    assert S.headline_key([r]) == "ours_recent"
    r.pred["ours_recent"][:] = np.nan
    assert S.headline_key([r]) == "ours_current"


def test_targets_compare_with_the_true_capacity_px4_not_the_misconfigured_row():
    r = _result(lambda t: 1.04 * (400 - t))
    r.pred["px4"] = 1.2 * r.true_s
    r.pred["px4_label_capacity"] = 1.01 * r.true_s
    rows = {w: ok for w, _m, ok in S.targets(S.summarize([r]))}
    first = next(w for w in rows if w.startswith("foreign suite") and "1/3" in w)
    assert rows[first] is True   # 4 % <= min(5 %, 20 % / 3); the misconfigured 1 % row is not the reference


def test_foreign_section_end_to_end(tmp_path):
    out, js = tmp_path / "B.md", tmp_path / "b.json"
    names = [n for n in R.QUICK_FLIGHTS if n.startswith("f")]
    rc = bench.main(["--sections", "foreign", "--foreign-flights", *names, "--initial-soc", str(R.QUICK_INITIAL_SOC),
                     "--out", str(out), "--cache-dir", str(tmp_path / "cache"), "--workers", "1", "--json", str(js), "--no-plots"])
    assert rc == 0
    text = out.read_text()
    for heading in ("## 1. Remaining flight time on foreign vehicles", "| Must show (issue 14) |", "### Per phase",
                    "### Per flight", "### Battery telemetry only", "### Power forecast", "### Truth curves"):
        assert heading in text, heading
    fx = json.loads(js.read_text())["foreign"]["summary"]
    row = fx["per_flight"][0]
    assert row["end_s"] > acc.SKIP_START_S + acc.SKIP_END_S
    med = fx["overall"]["ours_current"]["median"]
    assert math.isfinite(med) and med >= 0          # a relative error (its size is the benchmark's, not a test's)
    assert fx["overall"]["ours_current"]["answers"] == 1.0        # an estimate at every scored instant
    assert fx["overall"]["ours_current"]["n"] == fx["overall"]["px4"]["n"] == row["common"] <= row["scored"]
    assert fx["overall"]["px4"]["n"] > 0
    assert row["draws"]["curve"] in text and "lipo_chen2006" in text


def test_forecast_targets_use_the_fixed_persistence_window_with_the_strongest_beside_it():
    # ours 6 %; the 15 s persistence 7 % (the reference: met); the strongest window, 60 s, 5 % (not met)
    d = {"n": 100, "ours_median": 0.06, "persistence_median": 0.05, "persistence_window_s": 60.0,
         "persistence_medians": {"0": 0.09, "15": 0.07, "60": 0.05}}
    rows = S._power_rows("foreign suite", "60", True, d)
    assert [ok for _w, _m, ok in rows] == [True, False]
    assert "15 s" in rows[0][0] and "after the fact" in rows[1][0]
    d_missing = {**d, "persistence_medians": {"0": 0.09}}
    assert S._power_rows("real PX4 log", "10", False, d_missing)[0][2] is None   # no reference: not measurable
