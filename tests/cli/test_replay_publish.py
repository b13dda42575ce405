"""``powersvc replay LOG --publish [--speed X]``: a past flight on Zenoh at flight pace or faster,
through the real command line (a subprocess) to a subscriber on loopback."""
from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from powersvc import cli
from powersvc.adapters import zenoh_out as zo
from powersvc.argtypes import AS_FAST_AS_POSSIBLE, replay_speed
from powersvc.config import ZenohOptions
from support.logfiles import tlog_bytes
from support.network import free_port, wait_for
from support.processes import stop_process

#: The synthetic log: 10 Hz ticks for 20 s of log time (tlog_bytes' default tick is 0.1 s).
N_TICKS = 200
SPEED = 10.0
#: Pacing bounds on the wall time between the first and the last record. The replay sleeps until each
#: record's log time is due, so it is never early: at most the subscriber's receive jitter (tens of ms) short.
#: Late is the scheduler's doing on a loaded machine, so the upper bound only tells paced from as fast as
#: possible (~0.1 s for these 40 records) and from real time (20 s).
PACE_EARLY_S = 0.2
PACE_LATE_S = 3.0


def test_speed_parses_max_and_zero_as_fast_as_possible():
    assert replay_speed("max") == AS_FAST_AS_POSSIBLE
    assert replay_speed("0") == AS_FAST_AS_POSSIBLE
    assert replay_speed("2.5") == 2.5
    with pytest.raises(Exception):
        replay_speed("-1")


def test_publish_defaults_to_flight_pace_and_plain_replay_to_as_fast_as_possible():
    from types import SimpleNamespace

    from powersvc.cli_service import _replay_speed

    assert _replay_speed(SimpleNamespace(speed=None, publish=True)) == 1.0
    assert _replay_speed(SimpleNamespace(speed=None, publish=False)) is None
    assert _replay_speed(SimpleNamespace(speed=AS_FAST_AS_POSSIBLE, publish=True)) is None
    assert _replay_speed(SimpleNamespace(speed=4.0, publish=True)) == 4.0


def test_negative_speed_is_one_line_usage_error(tmp_path, capsys):
    log = tmp_path / "f.tlog"
    log.write_bytes(tlog_bytes(20))
    with pytest.raises(SystemExit) as e:
        cli.main(["replay", str(log), "--profile", "generic-1500", "--publish", "--speed", "-2"])
    assert e.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_help_says_the_default_pace_and_as_fast_as_possible(capsys):
    with pytest.raises(SystemExit):
        cli.main(["replay", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--publish" in text and "0 or 'max': as fast as possible" in text
    assert "Default: 1 with --publish" in text


def test_publish_puts_the_records_on_zenoh_in_order_at_the_asked_pace(tmp_path):
    log = tmp_path / "flight.tlog"
    log.write_bytes(tlog_bytes(N_TICKS))
    ep = f"tcp/127.0.0.1:{free_port()}"
    got: list[tuple[float, zo.Received]] = []
    lock = threading.Lock()

    def on_record(r: zo.Received) -> None:
        with lock:
            got.append((time.monotonic(), r))

    session = zo.open_session(ZenohOptions(mode="peer", listen=(ep,), multicast_scouting=False),
                              need_timestamps=False)
    sub = zo.subscribe(session, "powersvc/**", on_record)
    proc = subprocess.Popen(
        [sys.executable, "-m", "powersvc", "replay", str(log), "--profile", "generic-1500", "--no-progress",
         "--publish", "--speed", f"{SPEED:g}", "--json", "-m", "peer", "-e", ep, "-l", "tcp/127.0.0.1:0",
         "--no-multicast-scouting"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        # the last records may still be on their way
        wait_for(lambda: any(r.record.get("t_s", 0) >= 19.0 for _, r in list(got)
                             if r.schema == "powersvc/prediction/v1"), 3.0)
    finally:
        stop_process(proc)
        sub.undeclare()
        session.close()
    preds = [(w, r) for w, r in got if r.schema == "powersvc/prediction/v1"]
    # the same keys and encoding as `powersvc run`: powersvc/<system id>/<topic>, JSON with its schema
    assert {r.key for _, r in got} >= {"powersvc/1/prediction", "powersvc/1/power", "powersvc/1/state"}
    assert all(r.encoding.startswith("application/json;powersvc/") for _, r in got)
    t_log = [r.record["t_s"] for _, r in preds]
    assert len(t_log) >= 35, f"expected ~40 records at 2 Hz over 20 s of log, got {len(t_log)}"
    assert t_log == sorted(t_log) and len(set(t_log)) == len(t_log)
    wall = preds[-1][0] - preds[0][0]
    expected = (t_log[-1] - t_log[0]) / SPEED
    assert expected - PACE_EARLY_S <= wall <= expected + PACE_LATE_S, f"{wall:.2f} s wall for {expected:.2f} s expected"
