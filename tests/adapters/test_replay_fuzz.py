"""Fuzz `powersvc replay` with mutated logs (Hypothesis): byte flips, cuts, inserted garbage, zeroed
and 0xFF regions, duplicated spans, on short slices of the real .ulg / .bin and on a .tlog built here.

Whatever the bytes, the real CLI entry point exits 0 with a sane summary, or 1/2 with one line on
stderr; it never raises (a traceback) and never states a negative duration."""
from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from support.logfiles import dataflash_boundary, replay, sane_summary, tlog_bytes, ulog_boundary

#: Bounded: the whole file runs in a few seconds (each example replays ~20-40 s of log).
EXAMPLES_PER_FORMAT = 12
#: No shrinking phase: a failure is reported with its unshrunk example, in bounded time.
SETTINGS = settings(max_examples=EXAMPLES_PER_FORMAT, deadline=None, derandomize=True, database=None,
                    phases=[Phase.explicit, Phase.reuse, Phase.generate],
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

frac = st.floats(0.0, 1.0, allow_nan=False)
mutation = st.one_of(
    st.tuples(st.just("flip"), frac, st.integers(1, 255)),
    st.tuples(st.just("cut"), frac),
    st.tuples(st.just("insert"), frac, st.binary(min_size=1, max_size=3000)),
    st.tuples(st.just("fill"), frac, st.integers(1, 60_000), st.sampled_from([0x00, 0xFF])),
    st.tuples(st.just("duplicate"), frac, frac, frac),
)


def mutate(data: bytes, ops) -> bytes:
    b = bytearray(data)
    for op in ops:
        n = len(b)
        if n == 0:
            break
        at = min(n - 1, int(op[1] * n))
        if op[0] == "flip":
            b[at] ^= op[2]
        elif op[0] == "cut":
            del b[at:]
        elif op[0] == "insert":
            b[at:at] = op[2]
        elif op[0] == "fill":
            b[at:at + op[2]] = bytes([op[3]]) * len(b[at:at + op[2]])
        else:  # duplicate a span (up to 20 % of the file) somewhere else
            span = b[at:at + max(1, int(op[2] * 0.2 * n))]
            to = int(op[3] * n)
            b[to:to] = span
    return bytes(b)


@pytest.fixture(scope="module")
def seeds(ulog_path, dataflash_path) -> dict[str, bytes]:
    u = ulog_path.read_bytes()
    b = dataflash_path.read_bytes()
    # Short slices cut at a message boundary: the definitions and ~20-40 s of flight.
    return {".ulg": u[:ulog_boundary(u, 700_000)], ".bin": b[:dataflash_boundary(b, 200_000)],
            ".tlog": tlog_bytes(300)}


def _check(r) -> None:
    assert r.rc in (0, 1, 2)
    s = r.summary
    assert sane_summary(s), s
    d = s.get("duration_s")
    assert d is None or (math.isfinite(d) and d >= 0.0)
    if r.rc == 0:
        assert s["n_samples"] > 0 and s["n_predictions"] > 0
        for rec in s["final"].values():
            t = rec.get("t_s")
            assert t is None or (math.isfinite(t) and t >= 0.0)
    else:
        lines = [ln for ln in r.stderr.splitlines() if ln.startswith("powersvc")]
        assert len(lines) == 1, r.stderr
        assert "Traceback" not in r.stderr


@pytest.mark.parametrize("ext", [".tlog", ".bin", ".ulg"])
def test_replay_survives_mutated_logs(tmp_path, seeds, ext):
    p = tmp_path / f"fuzz{ext}"

    @SETTINGS
    @given(ops=st.lists(mutation, min_size=1, max_size=4))
    def run(ops):
        p.write_bytes(mutate(seeds[ext], ops))
        _check(replay(p, "--rate", "0.5"))

    run()


def test_the_seeds_replay_cleanly(seeds, tmp_path):
    """The fuzz starts from logs that replay: a failure above is the mutation's doing."""
    for ext, data in seeds.items():
        p = tmp_path / f"seed{ext}"
        p.write_bytes(data)
        r = replay(p, "--rate", "0.5")
        assert r.rc == 0 and r.summary["n_errors"] == 0 and r.summary["n_samples"] > 10, (ext, r.stderr)
