"""The live service's loop on a scripted link and clock: when records go out, and what they hold.

The source delivers a synthetic 10 Hz flight at the wall times it was flown; the clock only moves
when the loop waits for input, so "published at" is the arrival of the message being processed.
"""
from __future__ import annotations

import pytest

from powersvc import service as svc_mod
from powersvc.config import ServiceConfig
from powersvc.core.profile import load_profile
from powersvc.engine import EngineConfig, VehicleEngine
from powersvc.prediction.record import SCENARIOS
from support.scripted import Clock, Recorder, ScriptedSource, run_service
from support.synthetic import PROFILE, synth_flight

TELEMETRY_DT_S = 0.1   # synth_flight's sample interval


@pytest.fixture(scope="module")
def flight():
    return synth_flight(pattern="mixed", duration_s=60.0, seed=7)


def _run(flight, **kw):
    t0 = flight.samples[0].t_s
    arrival = [s.t_s - t0 for s in flight.samples]
    svc, rec = run_service(flight.samples, arrival, **kw)
    return svc, rec, arrival


def test_records_follow_their_message_at_the_publish_rate(flight):
    svc, rec, arrival = _run(flight)
    t0 = flight.samples[0].t_s
    arrival_of = {round(s.t_s - t0, 6): a for s, a in zip(flight.samples, arrival)}
    span_s = arrival[-1] - arrival[0]
    # 2 Hz of wall clock, each due record waiting for the next message (<= one telemetry interval)
    assert abs(len(rec.records) - (span_s * 2.0 + 1)) <= 2
    gaps = [b[0] - a[0] for a, b in zip(rec.records, rec.records[1:])]
    assert min(gaps) >= 0.5 - TELEMETRY_DT_S - 1e-9 and max(gaps) <= 0.5 + TELEMETRY_DT_S + 1e-9
    for wall, p in rec.records:
        # the record reflects the newest message and went out when that message arrived
        assert wall == pytest.approx(arrival_of[round(p.t_s, 6)], abs=1e-9)


def test_forward_model_runs_in_idle_time_before_the_record(flight):
    svc, rec, _ = _run(flight)
    v = svc.vehicles["1"]
    # only the very first record ran the model itself; every other run happened while the link was idle
    assert v.n_inline_runs == 1
    # (one more may have run for the record due after the stream ended)
    assert len(rec.records) - 1 <= v.n_idle_runs <= len(rec.records)
    first, later = rec.records[0][1], [p for _, p in rec.records[1:]]
    assert first.predicted_from_t_s == first.t_s
    for p in later:
        age = p.t_s - p.predicted_from_t_s
        # from the state one or two telemetry intervals earlier (REFRESH_LEAD_INTERVALS = 2)
        assert TELEMETRY_DT_S - 1e-6 <= age <= svc_mod.REFRESH_LEAD_INTERVALS * TELEMETRY_DT_S + 1e-6


def test_figures_are_those_of_the_state_they_say(flight):
    """A record's time figures equal a synchronous prediction on the state at predicted_from_t_s;
    its SoC and power are those of its own t_s."""
    svc, rec, _ = _run(flight)
    t0 = flight.samples[0].t_s
    picks = {round(p.predicted_from_t_s, 6): p for _, p in rec.records[10::20]}
    eng = VehicleEngine(svc.profile, vehicle="1", config=EngineConfig.of_service(svc.config))
    checked = 0
    for s in flight.samples:
        eng.update(s)
        t = round(s.t_s - t0, 6)
        if t in picks:
            eng.refresh()
            ref = eng.prediction()
            p = picks[t]
            for name in SCENARIOS:
                a, b = p.time_remaining_s.get(name), ref.time_remaining_s.get(name)
                assert (a is None) == (b is None)
                if a is not None and b.known:
                    # warm and cold starts differ by milliseconds at the predictor's tolerance
                    assert a.p50 == pytest.approx(b.p50, abs=0.05) and a.p05 == pytest.approx(b.p05, abs=0.05)
            checked += 1
    assert checked >= 2
    for _, p in rec.records:
        s = next(x for x in flight.samples if round(x.t_s - t0, 6) == round(p.t_s, 6))
        assert p.power_measured_w == pytest.approx(s.voltage_v * s.current_a)


def test_busy_link_runs_the_model_on_the_publish_path(flight):
    """Input always waiting: no idle time, so each record runs the model itself (on its own state)."""
    svc, rec, _ = _run(flight, always_pending=True)
    v = svc.vehicles["1"]
    assert v.n_idle_runs == 0 and v.n_inline_runs == len(rec.records)
    assert all(p.predicted_from_t_s == p.t_s for _, p in rec.records)


def test_telemetry_gap_keeps_the_rate_and_goes_stale_without_new_runs(flight):
    svc, rec, arrival = _run(flight, extra_s=6.0)
    end = arrival[-1]
    after = [(w, p) for w, p in rec.records if w > end]
    assert len(after) == pytest.approx(6.0 * 2.0, abs=1)
    assert all(p.t_s == after[0][1].t_s for _, p in after)          # the last state, re-published
    assert not after[0][1].stale and after[-1][1].stale and "stale" in after[-1][1].flags
    v = svc.vehicles["1"]
    runs = v.n_idle_runs + v.n_inline_runs
    # one run per record while telemetry flowed, one on the very last state, then nothing new to run on
    assert runs <= len(rec.records) - len(after) + 2
    assert after[1][1].predicted_from_t_s == after[1][1].t_s


def test_scenario_added_since_the_run_is_unknown_until_the_next():
    """A mission that arrived after the last run, on a newer state: its band is unknown (with a reason)
    until a run has it. With no new sample since the run, the record runs the model again at once."""
    from powersvc.prediction import predictor as pred

    fl = synth_flight(pattern="hover", duration_s=40.0, seed=3)
    plan = pred.MissionPlan((pred.Waypoint((100.0, 0.0, -20.0)), pred.Waypoint((0.0, 0.0, -20.0))))
    eng = VehicleEngine(load_profile(PROFILE))
    for s in fl.samples[:-1]:
        eng.update(s)
    eng.refresh()
    assert "mission" not in eng.prediction().time_remaining_s
    eng.update(fl.samples[-1])
    eng.set_mission(plan)
    p = eng.prediction()
    assert p.predicted_from_t_s < p.t_s
    assert "mission" not in p.time_remaining_s and "not computed yet" in p.reasons["mission"]
    eng.refresh()
    p = eng.prediction()
    assert p.time_remaining_s["mission"].known and "mission" not in p.reasons
    # a changed plan on the same state: not the old plan's band, the new one's, computed for this record
    eng.set_mission(pred.MissionPlan((pred.Waypoint((300.0, 0.0, -20.0)), pred.Waypoint((0.0, 0.0, -20.0)))))
    q = eng.prediction()
    assert q.predicted_from_t_s == q.t_s
    assert q.mission_end_s > p.mission_end_s + 10.0          # 400 m more to fly


def test_idle_run_waits_while_another_vehicles_record_is_due(flight):
    """Vehicle 2's record is due and waits for its message; vehicle 1's is not due yet. The idle run goes
    to vehicle 2 (its own record needs it); vehicle 1's waits until no record is waiting."""
    clock = Clock()
    clock.now = 100.0
    src = ScriptedSource([], [], clock)
    svc = svc_mod.Service(ServiceConfig(profile=PROFILE, zenoh_enabled=False, mavlink_out=False), source=src,
                          zenoh_output=Recorder(clock), clock=clock)
    a, b = svc.vehicle("1"), svc.vehicle("2")
    for v in (a, b):
        v.engine.update_many(flight.samples[:50])
        v.interval_s = TELEMETRY_DT_S
    a.next_publish = clock.now + 0.05          # inside its lead window (2 intervals), not due
    b.next_publish = clock.now - 0.01          # due, waiting for its message
    svc._refresh_when_idle(clock.now)
    assert (a.n_idle_runs, b.n_idle_runs) == (0, 1)
    svc._refresh_when_idle(clock.now)
    assert a.n_idle_runs == 0                  # b still waits: a's run would hold b's message up
    b.next_publish += 0.5                      # b's record went out
    svc._refresh_when_idle(clock.now)
    assert a.n_idle_runs == 1


class SilentMissionSource(ScriptedSource):
    """A vehicle that never answers the mission protocol."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.downloads = []
        self.requests = []

    @property
    def missions(self):
        return self

    def start_mission_download(self, sysid, timeout_s=10.0):
        from powersvc.adapters.live import MissionDownload, MissionRequest
        from powersvc.adapters.mavlink_decode import mavlink, new_mavlink

        dl = MissionDownload(self.requests.append, new_mavlink(),
                             MissionRequest(sysid, 1, mavlink.MAV_MISSION_TYPE_MISSION, timeout_s), self._clock.now)
        self.downloads.append(dl)
        return dl

    def poll(self, timeout_s: float = 0.0):
        out = super().poll(timeout_s)
        for dl in self.downloads:
            dl.tick(self._clock.now)
        return out


def test_unanswered_mission_download_never_holds_the_records(flight):
    clock = Clock()
    t0 = flight.samples[0].t_s
    arrival = [s.t_s - t0 for s in flight.samples]
    src = SilentMissionSource(flight.samples, arrival, clock)
    rec = Recorder(clock)
    svc = svc_mod.Service(ServiceConfig(profile=PROFILE, zenoh_enabled=False, mavlink_out=False), source=src,
                          zenoh_output=rec, clock=clock)
    while not src.exhausted:
        svc.step(0.05)
    span_s = arrival[-1]
    assert abs(len(rec.records) - (span_s * 2.0 + 1)) <= 2       # the 2 Hz records, as without downloads
    for wall, p in rec.records:
        assert wall == pytest.approx(p.t_s, abs=1e-9)          # each right after its message
    # tries: one per (timeout + retry wait), each re-sending its request while it runs
    period = svc_mod.MISSION_TIMEOUT_S + svc_mod.MISSION_RETRY_S
    assert len(src.downloads) == pytest.approx(span_s / period, abs=1)
    assert all(dl.finished for dl in src.downloads[:-1])
    assert len(src.requests) > len(src.downloads)
