"""The live service's run bookkeeping and mission handling: MISSION_CURRENT.total changes, plan changes.

Scripted link and clock only (no sockets).
"""
from __future__ import annotations

import math

import pytest

from powersvc import service as svc_mod
from powersvc.adapters.live import MissionItemRecord
from powersvc.adapters.mavlink_decode import MavlinkDecoder, mavlink, new_mavlink
from powersvc.config import ServiceConfig
from powersvc.core.profile import load_profile
from powersvc.engine import VehicleEngine
from powersvc.prediction import predictor as pred
from support.synthetic import PROFILE, synth_flight
from support.scripted import Clock, Recorder, ScriptedSource

UINT16_MAX = 0xFFFF


# ------------------------------------------------------------------ a changed plan and the kept run
def test_changed_plan_return_band_is_the_new_plans_or_unknown():
    fl = synth_flight(pattern="hover", duration_s=40.0, seed=3)
    near = pred.MissionPlan((pred.Waypoint((10.0, 0.0, -20.0)),), home_ned_m=(0.0, 0.0, 0.0))
    far = pred.MissionPlan((pred.Waypoint((10.0, 0.0, -20.0)),), home_ned_m=(2000.0, 0.0, 0.0))
    ref = VehicleEngine(load_profile(PROFILE))
    ref.set_mission(far)
    eng = VehicleEngine(load_profile(PROFILE))
    eng.set_mission(near)
    for s in fl.samples[:-1]:
        eng.update(s)
        ref.update(s)
    eng.refresh()
    ref.refresh()
    truth_far = ref.prediction().return_margin_s    # far home, from the state the run is on
    eng.set_mission(far)
    eng.update(fl.samples[-1])
    p = eng.prediction()
    assert p.predicted_from_t_s < p.t_s                   # the pipelined path: the kept run is reused
    assert (not math.isfinite(p.return_margin_s) and "return" in p.reasons) or \
        p.return_margin_s == pytest.approx(truth_far, abs=5.0), \
        f"return margin {p.return_margin_s:.0f} s is the old home's; the new home's is {truth_far:.0f} s"


# ------------------------------------------------------------------ mission re-download on MISSION_CURRENT.total
class AnsweringMissionSource(ScriptedSource):
    """A vehicle whose mission download always completes at once with ``records``; the MISSION_CURRENT
    it streams (``hear``) goes through the MAVLink decoder, as on the live link."""

    def __init__(self, records, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.records = records
        self.n_downloads = 0
        self._decoder = MavlinkDecoder()

    @property
    def missions(self):
        return self

    def hear(self, msg) -> None:
        self._decoder.decode(msg)

    def mission_progress(self, vehicle):
        a = self._decoder.assemblers.get(int(vehicle))
        return a.mission_progress if a is not None else None

    def start_mission_download(self, sysid, timeout_s=10.0):
        self.n_downloads += 1
        records = self.records

        class Done:
            finished = True

            def result(self):
                return list(records)

        return Done()


def _mission_current(total: int, sysid: int = 1):
    """A MISSION_CURRENT from the autopilot (1/1) as pymavlink decodes it off the wire."""
    tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    buf = tx.mission_current_encode(0, total, 0, 0).pack(tx)
    return new_mavlink().parse_char(buf)


def _local_items(n: int) -> list[MissionItemRecord]:
    return [MissionItemRecord(seq=k, command=16, frame=1, lat_deg=math.nan, lon_deg=math.nan, alt_m=-20.0,
                              params=(0.0, 0.0, 0.0, 0.0), x_m=10.0 * (k + 1), y_m=0.0) for k in range(n)]


def _downloads_with_total(total: int | None, n_items: int = 3, span_s: float = 4.0):
    fl = synth_flight(pattern="hover", duration_s=span_s, seed=5)
    t0 = fl.samples[0].t_s
    clock = Clock()
    src = AnsweringMissionSource(_local_items(n_items), fl.samples, [s.t_s - t0 for s in fl.samples], clock)
    svc = svc_mod.Service(ServiceConfig(profile=PROFILE, zenoh_enabled=False, mavlink_out=False), source=src,
                          zenoh_output=Recorder(clock), clock=clock)
    while not src.exhausted:
        svc.step(0.05)
        if total is not None:
            src.hear(_mission_current(total))     # the vehicle streams MISSION_CURRENT
    return src, svc


def test_mission_downloaded_once_when_total_matches_the_item_count():
    """Pin (PX4 convention, as sim/ sends it): total == items -> one download."""
    src, svc = _downloads_with_total(3)
    assert src.n_downloads == 1
    assert svc.vehicles["1"].engine.plan is not None


def test_total_zero_not_supported_does_not_loop_downloads():
    src, _ = _downloads_with_total(0)
    assert src.n_downloads == 1, f"{src.n_downloads} downloads in 4 s"


def test_total_excluding_home_does_not_loop_downloads():
    src, _ = _downloads_with_total(3 - 1)
    assert src.n_downloads == 1, f"{src.n_downloads} downloads in 4 s"


def test_cleared_mission_is_noticed():
    fl = synth_flight(pattern="hover", duration_s=4.0, seed=5)
    t0 = fl.samples[0].t_s
    clock = Clock()
    src = AnsweringMissionSource(_local_items(3), fl.samples, [s.t_s - t0 for s in fl.samples], clock)
    svc = svc_mod.Service(ServiceConfig(profile=PROFILE, zenoh_enabled=False, mavlink_out=False), source=src,
                          zenoh_output=Recorder(clock), clock=clock)
    n = 0
    while not src.exhausted:
        svc.step(0.05)
        n += 1
        if n == 20:
            src.records = []                       # the vehicle's mission was cleared ...
        total = 3 if n < 20 else UINT16_MAX        # ... and MISSION_CURRENT says so
        src.hear(_mission_current(total))
    assert svc.vehicles["1"].engine.plan is None


# ------------------------------------------------------------------ generation bookkeeping pins
def test_dropped_sample_without_time_does_not_move_the_generation():
    fl = synth_flight(pattern="hover", duration_s=5.0, seed=2)
    eng = VehicleEngine(load_profile(PROFILE))
    eng.update_many(fl.samples[:20])
    g = eng.state_gen
    import dataclasses
    eng.update_many([dataclasses.replace(fl.samples[20], t_s=math.nan)])
    assert eng.state_gen == g
    eng.refresh()
    assert eng.run_gen == g


def test_reboot_inside_a_block_clears_the_run_and_counts_every_sample():
    import dataclasses
    fl = synth_flight(pattern="hover", duration_s=10.0, seed=2)
    eng = VehicleEngine(load_profile(PROFILE))
    eng.update_many(fl.samples[:50])
    eng.refresh()
    g0 = eng.state_gen
    back = [dataclasses.replace(s, t_s=s.t_s - 60.0) for s in fl.samples[50:55]]
    eng.update_many(fl.samples[50:52] + back)          # 2 samples, then a reboot and 5 more, one block
    assert eng.state_gen == g0 + 7
    assert eng.run_gen == -1                             # the old segment's run is gone
    p = eng.prediction()
    assert p.predicted_from_t_s == p.t_s                 # the record ran on its own state
