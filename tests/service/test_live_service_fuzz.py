"""Fuzz through the real UDP path into ``Service``: random and mutated MAVLink frames, non-finite and
extreme values in every field the decoder reads, time jumps both ways, from the good vehicle's own
system id and from others, beside a good vehicle's 10 Hz stream.

The service never exits; the good vehicle's records (prediction, power, state) stay sane (every
figure finite or null, inside its plausible range, schema-valid) and keep coming. Bounded: three
Hypothesis examples of ~1.5 s each.
"""
from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters import zenoh_out as zo
from powersvc.config import ServiceConfig
from powersvc.core import limits
from powersvc.core.profile import load_profile
from powersvc.prediction.record import OutputLimits
from powersvc.service import Service
from support import hover_stream as hs
from support import network
from support.mavlink_strategies import ANY_USED_MESSAGE
from support.null_outputs import NullPublisher, NullVehicleOutput
from support.schema import schemas_from_markdown, validate_json

PROFILE = "generic-1500"
DOCS = Path(__file__).resolve().parents[2] / "docs" / "schema.md"
#: Good-vehicle ticks per example (0.1 s each) while the fuzz goes on, and after it.
FUZZ_TICKS = 8
AFTER_TICKS = 6
#: Fuzz datagrams sent after each good tick (~100/s: fuzz, not a flood; floods are a scheduling test).
FUZZ_PER_TICK = 10
#: Hang guard for the final check (generous: two shared cores), not a timing criterion.
WAIT_S = 20.0

#: Vehicle times that break naive clocks (the good stream runs at ~10 000 ms): 0 and 5 s (back: a
#: "reboot"), the uint32 end (the issue's 2**32 - 2), one hour ahead, anything.
_TIMES_MS = st.one_of(st.sampled_from([0, 5_000, 2**32 - 2, 2**32 - 1, 3_610_000]), st.integers(0, 2**32 - 1))


def _time_jump(mav, ms: int, kind: int):
    if kind == 0:
        return mav.local_position_ned_encode(ms, 0.0, 0.0, -5.0, 0.0, 0.0, 0.0)
    if kind == 1:
        return mav.attitude_encode(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return mav.highres_imu_encode(ms * 1000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)


#: One fuzz datagram: (kind, payload) drawn by Hypothesis, packed at send time.
_FUZZ = st.one_of(
    st.tuples(st.just("msg"), st.sampled_from([1, 1, 2, 3]), ANY_USED_MESSAGE),            # sysid 1 = the good id
    st.tuples(st.just("time"), _TIMES_MS, st.integers(0, 2)),
    st.tuples(st.just("flip"), st.integers(0, 200), st.integers(0, 255)),                  # a mutated good frame
    st.tuples(st.just("bytes"), st.binary(min_size=1, max_size=300)),                      # random datagram
)


class Recorder(NullPublisher):
    """The service's output (a ``powersvc.outputs.Publisher``): every record of every vehicle
    (prediction, power, state); no other instances' pack states."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.predictions: list = []
        self.power: list[dict] = []
        self.state: list[dict] = []

    def for_vehicle(self, vehicle, profile=None):
        return _VehicleRecorder(self, vehicle)


class _VehicleRecorder(NullVehicleOutput):
    def __init__(self, parent: Recorder, vehicle: str) -> None:
        self.parent, self.vehicle = parent, vehicle

    def publish(self, p) -> None:
        with self.parent.lock:
            self.parent.predictions.append(p)

    def publish_power(self, rec) -> None:
        with self.parent.lock:
            self.parent.power.append(zo.envelope("powersvc/power/v1", self.vehicle, rec))

    def publish_state(self, rec) -> None:
        with self.parent.lock:
            self.parent.state.append(zo.envelope("powersvc/state/v1", self.vehicle, rec))


class Sender:
    """The good vehicle (sysid 1) at 10 Hz, and the fuzz datagrams between its ticks."""

    def __init__(self, port: int, fuzz: list) -> None:
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.good = hs.new_mav(1)
        self.fuzz_mav = {sid: hs.new_mav(sid) for sid in (1, 2, 3)}
        self.fuzz = fuzz
        self.k = 0
        self.n_fuzz = 0

    def good_tick(self) -> None:
        for m in hs.tick(self.good, self.k):
            self.sock.sendto(m.pack(self.good), self.addr)
        self.k += 1

    def fuzz_datagram(self, item) -> bytes | None:
        kind = item[0]
        try:
            if kind == "msg":
                mav = self.fuzz_mav[item[1]]
                return item[2].pack(mav)
            if kind == "time":
                mav = self.fuzz_mav[1]
                return _time_jump(mav, item[1], item[2]).pack(mav)
            if kind == "flip":
                frame = bytearray(hs.tick(self.good, self.k)[-1].pack(self.good))
                frame[item[1] % len(frame)] = item[2]
                return bytes(frame)
            return item[1]
        except (OverflowError, ValueError, TypeError, __import__("struct").error):
            return None  # pymavlink cannot encode it: it cannot come off a wire either

    def reproducers(self) -> None:
        """Issue 12's frames, from the good vehicle's own id: inf roll, rollspeed and vx of 1e38, and
        the forged time_boot_ms = 2**32 - 2."""
        m = self.fuzz_mav[1]
        for msg in (hs.inf_roll_attitude(m), m.attitude_encode(10_000, 0.0, 0.0, 0.0, 1e38, 0.0, 0.0),
                    m.local_position_ned_encode(10_000, 0.0, 0.0, -5.0, 1e38, 0.0, 0.0),
                    hs.forged_local_position(m)):
            self.sock.sendto(msg.pack(m), self.addr)

    def run(self, stop: threading.Event) -> None:
        i = 0
        while not stop.is_set() and self.k < FUZZ_TICKS:
            self.good_tick()
            if self.k == FUZZ_TICKS // 2:
                self.reproducers()
            for _ in range(FUZZ_PER_TICK):
                if self.fuzz:
                    buf = self.fuzz_datagram(self.fuzz[i % len(self.fuzz)])
                    i += 1
                    if buf:
                        self.sock.sendto(buf, self.addr)
                        self.n_fuzz += 1
            time.sleep(hs.TICK_S)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def schemas():
    return schemas_from_markdown(DOCS.read_text(encoding="utf-8"))


def _assert_sane(p, lim: OutputLimits, schemas) -> None:
    j = p.to_json()
    assert validate_json(j, schemas["powersvc/prediction/v1"]) == []
    zo.dumps(j)                                                     # no NaN/inf left
    if j["soc"] is not None:
        assert j["soc"] in limits.OUTPUT_SOC
    for key, rng in (("measured", limits.OUTPUT_MEASURED_POWER_W), ("model", lim.model_power_w),
                     ("model_corrected", lim.model_power_w)):
        x = j["power_w"][key]
        assert x is None or x in rng, (key, x)
    for band in j["time_remaining_s"].values():
        assert all(x is None or x in limits.OUTPUT_TIME_S for x in band.values())
    assert j["t_s"] is None or 0.0 <= j["t_s"] <= 1e6


@settings(max_examples=3, deadline=None, phases=(Phase.explicit, Phase.generate),
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                 HealthCheck.data_too_large])
@given(fuzz=st.lists(_FUZZ, min_size=20, max_size=60))
def test_service_survives_fuzz_and_keeps_publishing_the_good_vehicle(fuzz, schemas):
    port = network.free_port(socket.SOCK_DGRAM)
    rec = Recorder()
    cfg = ServiceConfig(profile=PROFILE, mavlink=f"udpin:127.0.0.1:{port}", zenoh_enabled=False, mavlink_out=False,
                        rate_hz=4.0)
    svc = Service(cfg, zenoh_output=rec)
    sender = Sender(port, fuzz)
    stop = threading.Event()
    th = threading.Thread(target=sender.run, args=(stop,), daemon=True)
    lim = OutputLimits.for_profile(load_profile(PROFILE))
    try:
        th.start()
        while th.is_alive():
            svc.step(svc.poll_timeout_s())               # raises if the service would die
        during = [p for p in rec.predictions if p.vehicle == "1"]
        # after the fuzz the good vehicle goes on: its records follow, on new data (engine time moves on)
        k_final = sender.k + AFTER_TICKS
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            if sender.k < k_final:
                sender.good_tick()
                t_tick = time.monotonic() + hs.TICK_S
                while time.monotonic() < t_tick:
                    svc.step(min(svc.poll_timeout_s(), t_tick - time.monotonic()))
            else:
                svc.step(svc.poll_timeout_s())
                after = [p for p in rec.predictions if p.vehicle == "1"][len(during):]
                if len(after) >= 2 and during and after[-1].t_s > during[-1].t_s:
                    break
    finally:
        stop.set()
        th.join(5)
        sender.close()
        svc.close()
    mine = [p for p in rec.predictions if p.vehicle == "1"]
    assert during and len(mine) >= len(during) + 2              # records came during the fuzz and after it
    assert mine[-1].t_s > during[-1].t_s                        # ... on the good vehicle's new data
    assert sender.n_fuzz > 0
    for p in rec.predictions:                                      # every vehicle's, not only the good one's
        _assert_sane(p, lim, schemas)
    for r in rec.power:
        assert validate_json(r, schemas["powersvc/power/v1"]) == []
        zo.dumps(r)
        for key in ("model_w", "model_corrected_w"):
            assert r[key] is None or r[key] in lim.model_power_w
    for r in rec.state:
        assert validate_json(r, schemas["powersvc/state/v1"]) == []
        zo.dumps(r)
    # what the decoder refused from the good vehicle is reported in its state record
    drops = [r for r in rec.state if r["vehicle"] == "1"][-1]["drops"]
    assert {"ATTITUDE.angle", "ATTITUDE.rate", "LOCAL_POSITION_NED.velocity"} <= drops.keys()
    # the good vehicle's figures stayed usable: a known SoC and hover time at the end (fuzz from its own
    # id may have moved them with plausible fake numbers, never out of range: checked above)
    final = mine[-1].to_json()
    assert final["soc"] is not None and final["time_remaining_s"]["hover"]["p50"] is not None


def test_powersvc_run_survives_the_issue_reproducers(tmp_path):
    """The issue's reproducer through the CLI: `powersvc run --no-zenoh` on a UDP port, the frames from
    pymavlink; the process keeps running, logs the drops (once per reason) and stops cleanly."""
    import signal
    import subprocess
    import sys

    port = network.free_port(socket.SOCK_DGRAM)
    err = tmp_path / "svc.err"
    with open(err, "w") as ferr:
        proc = subprocess.Popen([sys.executable, "-m", "powersvc", "run", "--mavlink", f"udpin:127.0.0.1:{port}",
                                 "--profile", PROFILE, "--no-zenoh"], stdout=subprocess.DEVNULL, stderr=ferr)
    sender = Sender(port, [])
    try:
        def feed() -> bool:  # until the service is up and has seen the frames (it logs the drops)
            for _k in range(2):
                sender.good_tick()
            sender.reproducers()
            return "dropped LOCAL_POSITION_NED.velocity" in err.read_text() or proc.poll() is not None

        assert network.wait_for(feed, WAIT_S, step_s=0.2)
        assert proc.poll() is None                                  # still running
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(WAIT_S) == 0
    finally:
        sender.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    text = err.read_text()
    assert "Traceback" not in text and "math domain error" not in text
    assert text.count("dropped ATTITUDE.angle") == 1                # logged once, then summarised
    assert "clock jumped ahead" in text
