"""The learned pack state across restarts: the record, what the engine restores from it, and the files.

The restart through the real service (kill -9 of `powersvc run` mid-flight) is in
tests/service/test_pack_state_restart.py; here the engine and the store are driven directly.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os

import pytest

from powersvc.adapters import state_store
from powersvc.adapters.state_store import StateStore, file_name, write_atomic
from powersvc.core.profile import load_profile
from powersvc.engine import VehicleEngine
from powersvc.estimation import battery_ekf
from powersvc.estimation.pack_state import (PACK_STATE_MAX_AGE_S, PackState, PackStateError, RestoreKind,
                                            newest, prior_from_state)
from powersvc.samples import TelemetrySample
from support.synthetic import synth_flight

PROFILE = "f450"      # the profile synth_flight flies
CUT = 3000            # samples before the "kill" (300 s of a 0.1 s flight)


@pytest.fixture(scope="module")
def flight():
    # starts at 60 % SoC, where the OCV slope makes the capacity observable within minutes
    return synth_flight(pattern="mixed", duration_s=340.0, seed=4, start_soc=0.6)


@pytest.fixture(scope="module")
def saved(flight):
    """The engine after 300 s of flight with an unknown capacity, and its exported state."""
    e = VehicleEngine(load_profile(PROFILE), vehicle="1", capacity_configured=False)
    for s in flight.samples[:CUT]:
        e.update(s)
    return e, e.export_pack_state(unix_s=1.0e9)


def new_engine(**kw):
    return VehicleEngine(load_profile(PROFILE), vehicle="1", capacity_configured=False, **kw)


# ------------------------------------------------------------------ the record
def test_record_round_trips_through_json_and_holds_the_filter_state(saved):
    e, st = saved
    assert st is not None and st.vehicle == "1" and st.profile == PROFILE
    back = PackState.from_json(json.loads(json.dumps(st.to_json(), allow_nan=False)))
    assert back == st
    assert st.capacity_ah == pytest.approx(e.ekf.capacity_ah) and st.r0_ohm == pytest.approx(e.ekf.r0_ohm)
    assert st.sigma("capacity_ah") == pytest.approx(e.ekf.sigma(battery_ekf.Q))
    # learned: the capacity sigma is well below the unconfigured prior's 50 %
    assert st.sigma("capacity_ah") < 0.25 * battery_ekf.CAPACITY_UNCONFIGURED_REL_SIGMA * e.ekf.q0_ah
    assert dataclasses.is_dataclass(st) and type(st).__dataclass_params__.frozen


@pytest.mark.parametrize("mutate, why", [
    (lambda d: d.update(schema="powersvc/pack_state/v0"), "schema"),
    (lambda d: d.update(state_names=["soc"]), "state_names"),
    (lambda d: d.update(x=d["x"][:3]), "x"),
    (lambda d: d["x"].__setitem__(3, "big"), r"x\[3\]"),
    (lambda d: d["covariance"][0].__setitem__(1, 5.0), "symmetric"),
    (lambda d: d.update(cells_series=True), "cells_series"),
    (lambda d: d.update(vehicle=""), "vehicle"),
    (lambda d: d["x"].__setitem__(3, -1.0), "capacity"),
])
def test_malformed_records_are_refused_with_a_reason(saved, mutate, why):
    d = json.loads(json.dumps(saved[1].to_json()))
    mutate(d)
    with pytest.raises(PackStateError, match=why):
        PackState.from_json(d)


def test_candidate_is_the_newest_of_the_same_battery(saved):
    st = saved[1]
    a = dataclasses.replace(st, battery_serial="A", saved_unix_s=10.0)
    b = dataclasses.replace(st, battery_serial="B", saved_unix_s=20.0)
    assert newest([a, b]) is b
    assert newest([a, b], battery_serial="A") is a
    assert newest([]) is None


# ------------------------------------------------------------------ what the engine restores
def test_restart_mid_flight_restores_everything_and_goes_on(flight, saved):
    e_before, st = saved
    e = new_engine()
    assert e.offer_pack_state(st, age_s=5.0)
    # the restarted service sees the same boot 2 s later (20 samples lost)
    for s in flight.samples[CUT + 20:CUT + 100]:
        e.update(s)
    assert e.pack_restore == RestoreKind.FULL, e.pack_restore_reason
    # capacity and R0 within their sigma of before, with the learned sigma (not the prior's)
    assert abs(e.ekf.capacity_ah - st.capacity_ah) < st.sigma("capacity_ah")
    assert abs(e.ekf.r0_ohm - st.r0_ohm) < st.sigma("r0_ohm")
    assert e.ekf.sigma(battery_ekf.Q) < 1.5 * st.sigma("capacity_ah")
    # SoC continuous: the same as an engine that never stopped, within its sigma; and the truth
    ref = e_before
    for s in flight.samples[CUT:CUT + 100]:
        ref.update(s)
    assert abs(e.ekf.soc - ref.ekf.soc) < ref.ekf.soc_sigma
    assert abs(e.ekf.soc - flight.soc[CUT + 99]) < 3 * e.ekf.soc_sigma + 0.01
    # t_s goes on from the saved engine time (same vehicle clock), not from 0
    assert e.t_s == pytest.approx(ref.t_s)
    e.refresh()
    p = e.prediction()
    assert "pack_state_restored" in p.flags and p.converged == ref.ekf.converged
    assert e.state().pack_state.restored == "full"


def test_a_new_full_pack_after_a_reboot_is_not_the_old_one(saved):
    st = saved[1]
    e = new_engine()
    e.offer_pack_state(st, age_s=60.0)
    full_v = load_profile(PROFILE).battery.full_voltage_v
    for t in (0.4, 0.5):  # new boot, full pack at rest (decided at the second sample)
        e.update(TelemetrySample(t_s=t, voltage_v=full_v, current_a=0.2))
    assert e.pack_restore == RestoreKind.PRIOR, e.pack_restore_reason
    assert e.ekf.soc > 0.95 > st.soc + 0.3           # the OCV of the new pack, not the old SoC
    # no battery serial: capacity and R0 are the profile's priors, k_p (the airframe's) is kept
    fresh = new_engine()
    fresh.update(TelemetrySample(t_s=0.5, voltage_v=full_v, current_a=0.2))
    assert e.ekf.capacity_ah == fresh.ekf.capacity_ah and e.ekf.sigma(battery_ekf.Q) == fresh.ekf.sigma(battery_ekf.Q)
    assert e.ekf.r0_ohm == fresh.ekf.r0_ohm
    assert e.ekf.k_p == pytest.approx(st.k_p)
    assert e.t_s == pytest.approx(0.1)               # another boot: the engine clock starts again
    e.refresh()
    p = e.prediction()
    assert "pack_prior_restored" in p.flags and "pack_state_restored" not in p.flags


def test_same_serial_recharged_keeps_capacity_and_r0_as_prior(saved):
    st = dataclasses.replace(saved[1], battery_serial="SN42")
    e = new_engine()
    e.offer_pack_state(st, age_s=2 * 86400.0)   # two days later: SoC not restored whatever the voltage
    full_v = load_profile(PROFILE).battery.full_voltage_v
    for t in (0.4, 0.5):
        e.update(TelemetrySample(t_s=t, voltage_v=full_v, current_a=0.2, battery_serial="SN42"))
    assert e.pack_restore == RestoreKind.PRIOR and "ago" in e.pack_restore_reason
    pr = prior_from_state(st, same_battery=True)
    assert e.ekf.capacity_ah == pytest.approx(st.capacity_ah)
    assert e.ekf.sigma(battery_ekf.Q) == pytest.approx(pr.capacity_ah[1])
    assert pr.capacity_ah[1] >= 0.05 * st.capacity_ah          # floored: not over-confident a day later
    assert e.ekf.soc > 0.95


def test_another_serial_restores_no_pack_parameters(flight, saved):
    st = dataclasses.replace(saved[1], battery_serial="SN42")
    e = new_engine()
    e.offer_pack_state(st, age_s=5.0)
    for s in flight.samples[CUT + 20:CUT + 40]:
        e.update(dataclasses.replace(s, battery_serial="SN43"))
    assert e.pack_restore == RestoreKind.PRIOR and "serial" in e.pack_restore_reason
    assert e.ekf.sigma(battery_ekf.Q) > 3 * st.sigma("capacity_ah")


def test_stale_state_mid_flight_is_no_soc(flight, saved):
    e = new_engine()
    e.offer_pack_state(saved[1], age_s=PACK_STATE_MAX_AGE_S + 1.0)
    e.update(flight.samples[CUT + 20])
    e.update(flight.samples[CUT + 21])
    assert e.pack_restore == RestoreKind.PRIOR
    assert e.ekf.soc_sigma >= battery_ekf.SOC_LOADED_SIGMA - 1e-9  # initialised from a loaded voltage


@pytest.mark.parametrize("change", [dict(profile="generic-1500"), dict(cells_series=6), dict(vehicle="2"),
                                    dict(nominal_capacity_ah=9.9)])
def test_state_of_another_profile_or_vehicle_is_ignored_with_a_warning(saved, change, caplog):
    e = new_engine()
    with caplog.at_level(logging.WARNING, logger="powersvc.engine"):
        assert not e.offer_pack_state(dataclasses.replace(saved[1], **change), age_s=1.0)
    assert "ignored" in caplog.text
    assert e.pack_restore == RestoreKind.NONE


# ------------------------------------------------------------------ files
def test_store_saves_and_loads_per_vehicle_and_battery(tmp_path, saved):
    st = saved[1]
    store = StateStore(tmp_path / "state")
    assert store.save(st) and store.save(dataclasses.replace(st, battery_serial="A/B 1"))
    names = sorted(p.name for p in (tmp_path / "state").iterdir())
    assert names == sorted([file_name("1", None), file_name("1", "A/B 1")]) and "/" not in names[1][5:]
    assert sorted(s.battery_serial or "" for s in store.load("1")) == ["", "A/B 1"]
    assert store.load("2") == []
    store.save_later(dataclasses.replace(st, saved_unix_s=st.saved_unix_s + 1))
    store.close()
    assert max(s.saved_unix_s for s in store.load("1")) == st.saved_unix_s + 1


def test_a_crash_mid_write_leaves_the_old_file(tmp_path, saved, monkeypatch):
    st = saved[1]
    store = StateStore(tmp_path)
    assert store.save(st)
    real_fsync = os.fsync

    def power_loss(fd):
        raise OSError("simulated power loss before the data reached the disk")

    monkeypatch.setattr(state_store.os, "fsync", power_loss)
    newer = dataclasses.replace(st, saved_unix_s=st.saved_unix_s + 100)
    assert not store.save(newer)            # refused, logged, no exception
    monkeypatch.setattr(state_store.os, "fsync", real_fsync)
    assert store.load("1") == [st]          # the old record, whole
    assert [p.name for p in tmp_path.iterdir()] == [file_name("1", None)]  # no temporary left behind
    # a temporary file left by a real crash (between write and rename) is never read and is cleaned up
    (tmp_path / (file_name("1", None) + ".x1y2.tmp")).write_text('{"torn')
    assert StateStore(tmp_path).load("1") == [st]
    assert [p.name for p in tmp_path.iterdir()] == [file_name("1", None)]


def test_write_atomic_replaces_in_one_step(tmp_path):
    p = tmp_path / "f.json"
    write_atomic(p, "one")
    write_atomic(p, "two")
    assert p.read_text() == "two" and list(tmp_path.iterdir()) == [p]


@pytest.mark.parametrize("content", [b"{not json", b"\xff\xfe\x00garbage", b"[1, 2, 3]",
                                     json.dumps({"schema": "someone/else/v1", "vehicle": "1"}).encode()])
def test_corrupt_or_foreign_files_are_ignored_with_a_warning(tmp_path, content, caplog):
    (tmp_path / file_name("1", None)).write_bytes(content)
    with caplog.at_level(logging.WARNING, logger="powersvc.adapters.state_store"):
        assert StateStore(tmp_path).load("1") == []
    assert "ignored" in caplog.text


def test_a_file_of_another_vehicle_under_this_name_is_ignored(tmp_path, saved, caplog):
    (tmp_path / file_name("1", None)).write_text(json.dumps(dataclasses.replace(saved[1], vehicle="3").to_json()))
    with caplog.at_level(logging.WARNING):
        assert StateStore(tmp_path).load("1") == []
    assert "vehicle '3'" in caplog.text


def test_ekf_import_needs_finite_numbers():
    ekf = battery_ekf.BatteryEKF(load_profile(PROFILE).battery)
    with pytest.raises(ValueError):
        ekf.import_state([math.nan] * 5, [[0.0] * 5] * 5, t_s=0.0)
    assert not ekf.initialized


# ------------------------------------------------------------------ battery identity from MAVLink
def test_smart_battery_info_serial_reaches_the_sample_and_a_change_restarts_the_filter():
    from powersvc.adapters.mavlink_decode import MavlinkDecoder, new_mavlink

    mav, parser, decoder = new_mavlink(), new_mavlink(), MavlinkDecoder()
    mav.srcSystem, mav.srcComponent = 1, 1

    clock = iter(range(1, 100))

    def decode(msg):
        (m,) = parser.parse_buffer(msg.pack(mav))
        return decoder.decode(m, log_time_s=float(next(clock)))  # BATTERY_STATUS has no time of its own

    def info(serial: bytes, battery_id: int = 0):
        return mav.smart_battery_info_encode(battery_id, 1, 1, 5000, 5000, 12, serial, b"pack", 500, 13200, 13200,
                                             13200, 16800, 4, 30000, 60000, b"")

    def status(mv_total: int):
        return mav.battery_status_encode(0, 1, 1, 2500, [mv_total] + [65535] * 9, 1000, -1, -1, 80)

    assert decode(status(15200)).battery_serial is None             # no SMART_BATTERY_INFO: unknown
    decode(info(b"SN-0042"))
    assert decode(status(15200)).battery_serial == "SN-0042"
    decode(info(b"SN-9999", battery_id=1))                          # another battery of the vehicle
    assert decode(status(15200)).battery_serial == "SN-0042"
    decode(info(b"\x00" * 16))                                      # all NUL: not given
    assert decode(status(15200)).battery_serial is None
    # the engine: a serial that changes is another pack
    e = new_engine()
    e.update(TelemetrySample(t_s=1.0, voltage_v=15.2, current_a=1.0, battery_serial="SN-0042"))
    assert e.ekf.initialized
    e.update(TelemetrySample(t_s=1.1, voltage_v=16.7, current_a=1.0, battery_serial="SN-0043"))
    assert e.counters["battery_reinit"] == 1
    assert e.export_pack_state(unix_s=0.0).battery_serial == "SN-0043"


def test_a_filter_that_failed_numerically_exports_nothing(saved):
    e = new_engine()
    e.update(TelemetrySample(t_s=1.0, voltage_v=15.2, current_a=1.0))
    assert e.export_pack_state(unix_s=0.0) is not None
    e.ekf.kf.x[3, 0] = math.nan
    assert e.export_pack_state(unix_s=0.0) is None


# ------------------------------------------------------------------ the service: eviction and return
def test_an_evicted_vehicle_is_saved_and_restored_when_it_comes_back(free_udp_port, monkeypatch, tmp_path):
    from support import network
    from powersvc import service as svc_mod
    from support.mavlink_feed import UdpVehicle
    from support.udp_service import Outputs, run_vehicles, udp_service

    monkeypatch.setattr(svc_mod, "EVICT_CHECK_S", 0.1)
    svc = udp_service(free_udp_port, Outputs(), evict_after_s=1.0, state_dir=str(tmp_path))
    v5 = UdpVehicle(free_udp_port, 5)
    try:
        run_vehicles(svc, [v5], 1.0)
        first = svc.vehicles["5"].engine
        assert first.ekf.initialized and not (tmp_path / file_name("5", None)).exists()
        run_vehicles(svc, [], 4.0, until=lambda: "5" not in svc.vehicles)
        assert "5" not in svc.vehicles
        assert network.wait_for(lambda: (tmp_path / file_name("5", None)).exists(), 5.0)  # background write
        saved = StateStore(tmp_path).load("5")
        assert len(saved) == 1 and saved[0].soc == pytest.approx(first.ekf.soc)
        run_vehicles(svc, [v5], 1.0, until=lambda: "5" in svc.vehicles and svc.vehicles["5"].engine.ekf.initialized)
        back = svc.vehicles["5"].engine
        assert back is not first and back.pack_restore == RestoreKind.FULL, back.pack_restore_reason
        assert back.t_s > first.t_s          # the vehicle clock went on: so does t_s
    finally:
        v5.close()
        svc.close()


def test_a_vehicle_clock_far_ahead_of_the_wall_clock_is_another_boot(flight, saved):
    from powersvc.samples import CLOCK_JUMP_S

    e = new_engine()
    e.offer_pack_state(saved[1], age_s=5.0)
    # a later boot up for longer than the saved one (or a time that is not the vehicle's)
    ahead = 5.0 + CLOCK_JUMP_S + 100.0
    e.update(dataclasses.replace(flight.samples[CUT], t_s=saved[1].vehicle_t_s + ahead))
    assert e.t_s == 0.0                 # not the saved clock: the engine clock starts at 0


# ------------------------------------------------------------------ Zenoh: pack_state and the standby's feed
def test_published_pack_state_reaches_the_feed_and_foreign_records_do_not(saved, monkeypatch):
    from support import network
    from powersvc.adapters import zenoh_out as zo
    from powersvc.config import ZenohOptions

    ep = f"tcp/127.0.0.1:{network.free_port()}"
    a = zo.open_session(ZenohOptions(mode="peer", listen=(ep,), multicast_scouting=False))
    b = zo.open_session(ZenohOptions(mode="peer", connect=(ep,), multicast_scouting=False))
    try:
        feed = zo.ZenohOutput(session=b).pack_state_feed()
        pub = zo.ZenohOutput(session=a).for_vehicle("1")
        rec = saved[1].to_json()
        assert network.wait_for(lambda: (pub.publish_pack_state(rec), feed.latest("1"))[1] is not None, 10.0)
        assert PackState.from_json(feed.latest("1")) == saved[1]
        # a record under another vehicle's key is not that vehicle's
        zo.ZenohOutput(session=a).for_vehicle("2").publish_pack_state(rec)
        assert network.wait_for(lambda: feed.n_ignored >= 1, 10.0) and feed.latest("2") is None
        # bounded: no more vehicles than MAVLink has system ids
        monkeypatch.setattr(zo, "MAX_VEHICLES_LIMIT", 1)
        n = feed.n_ignored
        zo.ZenohOutput(session=a).for_vehicle("3").publish_pack_state(dict(rec, vehicle="3"))
        assert network.wait_for(lambda: feed.n_ignored > n, 10.0) and feed.latest("3") is None
        feed.close()
    finally:
        b.close()
        a.close()


def test_a_first_sample_on_the_receive_clock_does_not_hide_the_same_boot(flight, saved):
    """A restarted service whose first decoded message had no time (BATTERY_STATUS) gets a sample on the
    receive clock, then the vehicle clock (a new segment): the saved clock is recognised there."""
    st = saved[1]
    e = new_engine()
    e.offer_pack_state(st, age_s=5.0)
    first = dataclasses.replace(flight.samples[CUT + 20], t_s=2500.0, battery_t_s=2500.0, segment=0)
    e.update(first)
    assert not e.ekf.initialized                     # the first sample waits
    for s in flight.samples[CUT + 21:CUT + 100]:
        e.update(dataclasses.replace(s, segment=1))
    assert e.pack_restore == RestoreKind.FULL, e.pack_restore_reason
    assert e.t_s == pytest.approx(st.t_s + (flight.samples[CUT + 99].t_s - st.vehicle_t_s))
    assert abs(e.ekf.capacity_ah - st.capacity_ah) < st.sigma("capacity_ah")


# ------------------------------------------------------------------ the learned OCV curve across restarts
def _shifted_table(e, dv: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The profile's curve shifted by ``dv`` per cell: a learned curve close enough to the flown one that the
    restarted filter's voltage check still holds."""
    soc, v = e.profile.battery.ocv_curve_v_per_cell
    return tuple(float(s) for s in soc), tuple(float(x) + dv for x in v)


def test_the_learned_curve_is_saved_and_restored_across_a_restart(flight, saved):
    assert saved[0].ekf.learned_curve is None and saved[1].ocv_soc == ()  # on the profile's curve: nothing kept
    e_before = new_engine()
    for s in flight.samples[:CUT]:
        e_before.update(s)
    curve = _shifted_table(e_before, 0.004)
    e_before.ekf.set_curve(*curve)  # as a taken pack fit does
    st = e_before.export_pack_state(unix_s=1.0e9)
    assert (st.ocv_soc, st.ocv_v_per_cell) == curve
    d = json.loads(json.dumps(st.to_json(), allow_nan=False))
    assert d["schema"] == "powersvc/pack_state/v2" and d["ocv_v_per_cell"] == list(curve[1])
    back = PackState.from_json(d)
    assert back == st
    e = new_engine()
    assert e.offer_pack_state(back, age_s=5.0)
    for s in flight.samples[CUT + 20:CUT + 100]:
        e.update(s)
    assert e.pack_restore == RestoreKind.FULL, e.pack_restore_reason
    assert e.ekf.learned_curve == curve
    assert e.export_pack_state(unix_s=1.0e9 + 10).ocv_v_per_cell == curve[1]


def test_a_v1_record_without_a_curve_still_loads(saved):
    d = json.loads(json.dumps(saved[1].to_json()))
    d["schema"] = "powersvc/pack_state/v1"
    del d["ocv_soc"], d["ocv_v_per_cell"]
    back = PackState.from_json(d)
    assert back.ocv_soc == () and back.ocv_v_per_cell == () and back.x == saved[1].x


def test_a_malformed_curve_is_refused(saved):
    d = json.loads(json.dumps(saved[1].to_json()))
    d["ocv_soc"], d["ocv_v_per_cell"] = [0.0, 0.6, 0.5, 1.0], [3.3, 3.7, 3.8, 4.2]
    with pytest.raises(PackStateError, match="ocv_soc"):
        PackState.from_json(d)
