"""The shared physical ranges and the rate-limited drop counter."""
from __future__ import annotations

import logging
import math

from powersvc.core import limits


def test_ranges_refuse_non_finite_and_accept_their_bounds():
    r = limits.BODY_RATE_RAD_S
    assert limits.finite_in(r.hi, r) and limits.finite_in(r.lo, r)
    for bad in (math.inf, -math.inf, math.nan, 1e38, r.hi * 1.01):
        assert not limits.finite_in(bad, r)
    assert limits.all_in((0.0, 1.0, -1.0), r)
    assert not limits.all_in((0.0, math.inf, 0.0), r) and not limits.all_in((math.nan,), r)


def test_gyro_range_is_2000_deg_per_s():
    # the bound's source: +-2000 deg/s full scale
    assert math.isclose(limits.BODY_RATE_RAD_S.hi, math.radians(2000.0), rel_tol=0.01)


def test_drop_counter_counts_every_drop_and_rate_limits_its_log(caplog):
    t = [0.0]
    c = limits.DropCounter("test", interval_s=10.0, clock=lambda: t[0])
    with caplog.at_level(logging.WARNING, logger="powersvc.core.limits"):
        for _ in range(1000):
            c.drop("roll_not_finite")
        first_lines = len(caplog.records)
        t[0] = 11.0
        c.drop("roll_not_finite")
    assert c.counts == {"roll_not_finite": 1001} and c.total == 1001
    assert first_lines == 1                    # the first drop, not a line per drop
    assert len(caplog.records) == 2            # one summary after the interval
    assert "x1000" in caplog.records[-1].getMessage()


def test_log_throttle_lets_one_line_per_interval_through_and_counts_the_rest():
    t = [0.0]
    th = limits.LogThrottle(interval_s=10.0, clock=lambda: t[0])
    assert th.ready("segment") == 0           # the first line goes out
    assert [th.ready("segment") for _ in range(99)] == [None] * 99
    assert th.ready("other") == 0             # keys are independent
    t[0] = 10.0
    assert th.ready("segment") == 99          # the next line says how many were held back
    assert th.ready("segment") is None
