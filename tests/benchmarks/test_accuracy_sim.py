"""Prediction accuracy against the simulator's truth (issue 4): a hover flight flown to the battery
cutoff, its telemetry read back from the tlog the simulator wrote (what a real service sees), the
engine's `current` and `hover` p50 compared with the true remaining time (truth file's cutoff time - t)
after the first 60 s of flight, and the p05-p95 band's coverage of the truth.

The flight and scoring are the benchmark suite's (benchmarks/accuracy.py), started at 30 % charge
so it lasts ~6 simulated minutes."""
from __future__ import annotations

import numpy as np
import pytest

from benchmarks import accuracy as acc

#: Issue 4's acceptance figures (not tuned): median error within 5 %, band covers the truth >= 80 %.
MAX_MEDIAN_REL_ERROR = 0.05
MIN_BAND_COVERAGE = 0.80


@pytest.fixture(scope="module")
def hover_result(tmp_path_factory):
    flights = acc.load_suite(["01_hover_new"], initial_soc=0.3)
    files, info = acc.generate(flights, tmp_path_factory.mktemp("acc"), workers=1)
    assert not info["errors"], info["errors"]
    return acc.evaluate(flights[0], files[flights[0].name])


def test_flight_reached_the_cutoff_after_the_scoring_window(hover_result):
    assert hover_result.cutoff_s > acc.SKIP_START_S + acc.SKIP_END_S + 60.0
    assert hover_result.in_window.sum() > 60


@pytest.mark.parametrize("scenario", ["ours_current", "ours_hover"])
def test_median_error_of_p50_within_5_percent(hover_result, scenario):
    err = acc.rel_errors(hover_result, scenario)
    assert len(err) > 0.9 * hover_result.in_window.sum()  # an estimate at (almost) every instant
    assert float(np.median(err)) <= MAX_MEDIAN_REL_ERROR, float(np.median(err))


@pytest.mark.parametrize("band", ["band_current", "band_hover"])
def test_band_covers_the_truth(hover_result, band):
    assert acc.coverage(hover_result, getattr(hover_result, band)) >= MIN_BAND_COVERAGE
