"""The live service's record schedule and the engine's refresh / prediction split: edge cases.
"""
from __future__ import annotations

import dataclasses
import math

import pytest

from powersvc import service as svc_mod
from powersvc.adapters.source import SourceBase
from powersvc.config import ServiceConfig
from powersvc.core.profile import load_profile
from powersvc.engine import VehicleEngine
from support.synthetic import PROFILE, synth_flight
from support.scripted import Clock, Recorder, ScriptedSource, run_service


def _engine_after(samples) -> VehicleEngine:
    eng = VehicleEngine(load_profile(PROFILE))
    for s in samples:
        eng.update(s)
    return eng


# ------------------------------------------------------------------ reboot with a new pack
@pytest.fixture(scope="module")
def low_and_full():
    low = synth_flight(pattern="hover", duration_s=30.0, seed=11, start_soc=0.30)
    full = synth_flight(pattern="hover", duration_s=10.0, seed=12, start_soc=0.98)
    return low, full


def _reboot_sample(low, full):
    # the autopilot rebooted on a fresh pack: its clock restarts (60 s behind), the voltage is a full pack's
    s = full.samples[-1]
    return dataclasses.replace(s, t_s=low.samples[0].t_s - 60.0)


def test_reboot_on_new_pack_resets_the_battery_filter(low_and_full):
    """Precondition of the next test: the reboot really re-initialises the battery filter."""
    low, full = low_and_full
    eng = _engine_after(low.samples)
    eng.refresh()
    soc_before = eng.prediction().soc
    eng.update(_reboot_sample(low, full))
    assert eng.counters["reboots"] == 1 and eng.counters["battery_reinit"] == 1
    eng.refresh()
    assert eng.prediction().soc > soc_before + 0.3


class _NoSource(SourceBase):
    """A ``Source`` that brings nothing."""

    def poll(self, timeout_s: float = 0.0):
        return []

    def pending(self) -> bool:
        return False


def _service_with(samples):
    """A Service whose vehicle "1" has consumed ``samples``, and the recorder of its records."""
    clock = Clock()
    rec = Recorder(clock)
    cfg = ServiceConfig(profile=PROFILE, zenoh_enabled=False, mavlink_out=False, rate_hz=2.0)
    svc = svc_mod.Service(cfg, source=_NoSource(), zenoh_output=rec, clock=clock)
    v = svc.vehicle("1")
    v.engine.update_many(samples)
    return svc, v, rec


def _assert_figures_match_claim(p, ref) -> None:
    """A record saying its figures are from its own state (predicted_from_t_s == t_s) has the figures
    of that state."""
    if p.predicted_from_t_s == p.t_s:
        for name in ("hover", "current"):
            a, b = p.time_remaining_s[name].p50, ref.time_remaining_s[name].p50
            assert a == pytest.approx(b, rel=2e-3), f"{name}: record {a:.1f} s, present state {b:.1f} s"


def test_record_after_reboot_does_not_use_the_old_packs_run(low_and_full):
    low, full = low_and_full
    svc, v, rec = _service_with(low.samples[:-1])
    svc.publish(v)                                  # the previous record
    v.engine.update(low.samples[-1])
    v.engine.refresh()                              # idle-time run on the old (30 %) pack, before the deadline
    v.engine.update(_reboot_sample(low, full))      # the deadline's message: reboot on a full pack
    svc.publish(v)
    p = rec.records[-1][1]
    v.engine.refresh()
    ref = v.engine.prediction()           # what the present state says
    assert p.soc == pytest.approx(ref.soc) and p.soc > 0.9
    # the record's time remaining must be the new pack's (whatever predicted_from_t_s says)
    assert p.time_remaining_s["hover"].p50 == pytest.approx(ref.time_remaining_s["hover"].p50, rel=0.05), \
        (f"record hover p50 {p.time_remaining_s['hover'].p50:.0f} s with SoC {p.soc:.2f}; the present state "
         f"gives {ref.time_remaining_s['hover'].p50:.0f} s (predicted_from_t_s {p.predicted_from_t_s}, t_s {p.t_s})")


# ------------------------------------------------------------------ a state change without a time change
def test_same_time_battery_sample_after_the_run_is_not_taken_as_run_on_it():
    fl = synth_flight(pattern="hover", duration_s=40.0, seed=5, start_soc=0.6)
    svc, v, rec = _service_with(fl.samples[:-1])
    svc.publish(v)                                  # the previous record
    last = fl.samples[-1]
    v.engine.update(last)                           # the position message at t
    v.engine.refresh()                              # idle run right after it
    soc_run = v.engine.prediction().soc
    # the battery message after it: same t_s (BATTERY_STATUS has no time field; the decoder gives it
    # the previous timed message's), 0.1 V lower: the battery filter takes it (SoC moves)
    v.engine.update(dataclasses.replace(last, voltage_v=last.voltage_v - 0.1))
    svc.publish(v)                                  # it is the first message after the deadline
    p = rec.records[-1][1]
    v.engine.refresh()
    ref = v.engine.prediction()
    assert ref.soc < soc_run - 1e-4                 # the state did change
    assert p.soc == pytest.approx(ref.soc)
    _assert_figures_match_claim(p, ref)


# ------------------------------------------------------------------ low-rate telemetry
_run_svc = run_service


@pytest.fixture(scope="module")
def one_hz():
    fl = synth_flight(pattern="mixed", duration_s=40.0, seed=9)
    return fl.samples[::10]                          # 1 Hz telemetry (every 10th of the 10 Hz flight)


def test_1hz_telemetry_keeps_2hz_records_on_average(one_hz):
    t0 = one_hz[0].t_s
    arrival = [s.t_s - t0 for s in one_hz]
    svc, rec = _run_svc(one_hz, arrival)
    span = arrival[-1]
    assert abs(len(rec.records) - (2.0 * span + 1)) <= 2
    # every new state is published (none skipped), each once as a fresh record
    fresh = {round(p.t_s, 6) for _, p in rec.records}
    assert len(fresh) == len(one_hz)
    # each new state needs its own run: with 1 Hz telemetry no idle run can precede it (lead window
    # 0.25 s, state unchanged inside it) -> the inline path, predicted_from_t_s == t_s
    v = svc.vehicles["1"]
    assert v.n_inline_runs >= len(one_hz) - 1
    for _, p in rec.records:
        assert p.predicted_from_t_s == p.t_s


def test_1hz_telemetry_just_before_the_deadline_is_published_without_a_wasted_wait(one_hz):
    t0 = one_hz[0].t_s
    # the vehicle's clock runs 0.2 % fast against the wall: messages drift ahead of the 0.5 s grid
    arrival = [(s.t_s - t0) * 0.998 for s in one_hz]
    _, rec = _run_svc(one_hz, arrival)
    arrival_of = {round(s.t_s - t0, 6): a for s, a in zip(one_hz, arrival)}
    lat = []
    seen = set()
    for wall, p in rec.records:
        k = round(p.t_s, 6)
        if k not in seen:                            # first record of each state
            seen.add(k)
            lat.append(wall - arrival_of[k])
    # the design's promise: a record right after its message (here: within two 50 ms polls of the loop)
    assert max(lat[1:]) <= 0.1 + 1e-6, f"message-to-record latency up to {max(lat):.3f} s"


def test_1hz_records_interval_jitter(one_hz):
    """Pin: with 1 Hz telemetry the 2 Hz records keep their average rate; the intervals jitter (today
    0.2 .. 0.8 s: the record alternates between the message and the end of the wait), never beyond."""
    t0 = one_hz[0].t_s
    arrival = [s.t_s - t0 + 0.3 for s in one_hz]     # messages 0.3 s after each full second
    _, rec = _run_svc(one_hz, arrival)
    gaps = [round(b[0] - a[0], 6) for a, b in zip(rec.records[1:], rec.records[2:])]
    assert min(gaps) >= 0.2 - 1e-9 and max(gaps) <= 0.8 + 1e-9
    assert (rec.records[-1][0] - rec.records[1][0]) / (len(rec.records) - 2) == pytest.approx(0.5, abs=0.02)


# ------------------------------------------------------------------ several vehicles
def test_two_interleaved_vehicles_both_get_idle_runs_and_records():
    fl = synth_flight(pattern="mixed", duration_s=30.0, seed=4)
    a = fl.samples
    b = [dataclasses.replace(s, vehicle="2") for s in fl.samples]
    t0 = a[0].t_s
    merged = sorted([(s.t_s - t0, s) for s in a] + [(s.t_s - t0 + 0.05, s) for s in b], key=lambda x: x[0])
    clock = Clock()
    src = ScriptedSource([s for _, s in merged], [t for t, _ in merged], clock)
    rec_by: dict[str, list] = {"1": [], "2": []}

    class R(Recorder):
        def publish(self, p) -> None:
            rec_by[p.vehicle].append((clock.now, p))

    rec = R(clock)
    cfg = ServiceConfig(profile=PROFILE, zenoh_enabled=False, mavlink_out=False, rate_hz=2.0)
    svc = svc_mod.Service(cfg, source=src, zenoh_output=rec, clock=clock)
    while not src.exhausted:
        svc.step(0.05)
    span = merged[-1][0]
    for veh in ("1", "2"):
        v = svc.vehicles[veh]
        assert abs(len(rec_by[veh]) - (2.0 * span + 1)) <= 2
        assert v.n_inline_runs <= 2                  # the idle time suffices for both
        for wall, p in rec_by[veh]:
            assert p.t_s - p.predicted_from_t_s <= svc_mod.REFRESH_LEAD_INTERVALS * 0.1 + 1e-6


# ------------------------------------------------------------------ replay unchanged
def test_replay_records_have_figures_from_their_own_state(tmp_path):
    """The replay path computes each record at its instant: predicted_from_t_s == t_s."""
    import json

    from powersvc.prediction.record import Prediction

    fl = synth_flight(pattern="hover", duration_s=20.0, seed=2)
    eng = _engine_after(fl.samples)
    eng.refresh()
    p = eng.prediction()
    assert isinstance(p, Prediction) and p.predicted_from_t_s == p.t_s
    job = eng.prediction_job()
    q = job.finish(job.run())
    assert q.predicted_from_t_s == q.t_s
    assert json.loads(json.dumps(q.to_json()))["predicted_from_t_s"] == pytest.approx(q.t_s)
    # no battery data: no figures, predicted_from_t_s unknown (null)
    e2 = VehicleEngine(load_profile(PROFILE))
    e2.update(dataclasses.replace(fl.samples[0], voltage_v=math.nan, current_a=math.nan))
    r = e2.prediction()
    assert r.to_json()["predicted_from_t_s"] is None
