"""The overlay's view model (powersvc/overlay/view.py) and store (fleet.py), without a browser or Zenoh.

Records are built as docs/schema.md describes them (powersvc/prediction/v1); the expectations are the
schema's rules: `recent` is the figure to display and `current` stands in before it is known, `null` is
unknown with its reason (never 0), `stale` and the `gone` record, the return flags.
"""
from __future__ import annotations

import copy

from powersvc.overlay.fleet import Fleet
from powersvc.overlay.view import (
    BAT_CRIT_THR, BAT_LOW_THR, Level, VehicleInputs, fleet_order, history_point, vehicle_view,
)


def band(p50, spread=60.0):
    return {"p05": None if p50 is None else p50 - spread, "p50": p50, "p95": None if p50 is None else p50 + spread}


def record(vehicle="1", t_s=100.0, recent=600.0, current=580.0, **over):
    rec = {
        "schema": "powersvc/prediction/v1", "t_s": t_s, "vehicle": vehicle, "converged": True, "stale": False,
        "soc": 0.6, "soc_sigma": 0.02, "energy_remaining_wh": 30.0,
        "power_w": {"measured": 150.0, "model": 148.0, "model_corrected": 149.0, "rotors": [37.0, 37.5, 36.8, 37.1]},
        "time_remaining_s": {"hover": band(700.0), "current": band(current), "recent": band(recent),
                             "mission": band(None), "return": band(450.0)},
        "return": {"margin_s": 450.0, "margin_wh": 20.0}, "mission": {"end_s": None, "energy_left_wh": None},
        "reasons": {"mission": "no mission"}, "flags": [],
    }
    for k, v in over.items():
        rec[k] = v
    return rec


def view(rec, **kw):
    return vehicle_view(VehicleInputs(rec["vehicle"] if rec else "1", rec, **kw))


def test_headline_is_recent_with_its_band_and_the_rest_beside():
    v = view(record())
    assert v.level is Level.OK and v.status_text == "OK"
    assert v.headline.name == "recent" and (v.headline.band.p05, v.headline.band.p50, v.headline.band.p95) == (
        540.0, 600.0, 660.0)
    assert [s.name for s in v.scenarios] == ["recent", "current", "hover", "mission", "return"]
    assert v.return_margin_s.value == 450.0 and v.soc.value == 0.6 and v.energy_wh.value == 30.0


def test_before_recent_is_known_current_stands_in_and_says_why():
    rec = record(recent=None)
    rec["reasons"]["recent"] = "20 s of flight in the recent mix, 45 s needed"
    v = view(rec)
    assert v.headline.name == "current" and v.headline.band.p50 == 580.0
    assert "20 s of flight in the recent mix" in v.headline_note


def test_null_is_unknown_with_its_reason_never_zero():
    rec = record()
    rec["power_w"]["measured"] = None
    rec["reasons"]["power_w.measured"] = "no voltage or current reported"
    rec["soc"] = None
    v = view(rec)
    assert v.power_measured_w.value is None and v.power_measured_w.reason == "no voltage or current reported"
    assert v.soc.value is None and v.soc.reason  # a reason even when the record gives none
    mission = next(s for s in v.scenarios if s.name == "mission")
    assert mission.band.p50 is None and mission.band.reason == "no mission"
    # nothing the service left unknown turns into a number
    assert history_point(view(record(recent=None, current=None))) is None


def test_return_states_and_low_battery_by_px4_thresholds():
    assert view(record(flags=["return_at_risk"])).level is Level.WARNING
    infeasible = view(record(flags=["return_infeasible"], **{"return": {"margin_s": -35.0, "margin_wh": -2.0}}))
    assert infeasible.level is Level.DANGER and "RETURN NOT POSSIBLE" in infeasible.status_text
    assert "35 s" in infeasible.status_text
    # docs/reference.md 7.1: BAT_LOW_THR 0.15, BAT_CRIT_THR 0.07
    assert (BAT_LOW_THR, BAT_CRIT_THR) == (0.15, 0.07)
    assert view(record(soc=0.16)).level is Level.OK
    assert view(record(soc=0.14)).alerts[0].code == "battery_low"
    assert view(record(soc=0.06)).level is Level.DANGER


def test_not_converged_is_a_caution_in_words():
    v = view(record(converged=False, flags=["not_converged"]))
    assert v.level is Level.CAUTION and v.status_text.startswith("NOT CONVERGED")


def test_stale_by_the_service_by_silence_and_gone():
    by_service = view(record(stale=True, flags=["stale"]))
    assert by_service.level is Level.STALE and "telemetry stopped" in by_service.stale_reason
    silent = view(record(), age_s=12.0, stale_after_s=5.0)
    assert silent.level is Level.STALE and "no record for 12 s" in silent.stale_reason
    assert view(record(), age_s=4.0, stale_after_s=5.0).level is Level.OK
    token_gone = view(record(), alive=False)
    assert token_gone.level is Level.STALE and "liveliness" in token_gone.stale_reason
    gone = view(record(stale=True, flags=["stale", "gone"], reasons={"gone": "no telemetry for 60 s"}))
    assert gone.level is Level.GONE and "no telemetry for 60 s" in gone.status_text
    # stale keeps the last figures (marked), it does not blank them; a stale danger is stale first
    assert by_service.headline.band.p50 == 600.0
    stale_danger = view(record(stale=True, flags=["stale", "return_infeasible"]))
    assert stale_danger.level is Level.STALE and stale_danger.alerts[0].code == "return_infeasible"


def test_a_vehicle_without_a_record_yet_is_waiting_not_ok():
    v = vehicle_view(VehicleInputs("9", None, alive=True))
    assert v.level is Level.CAUTION and v.status_text.startswith("WAITING")
    assert v.headline.band.p50 is None and v.headline.band.reason == "no prediction record yet"
    assert v.soc.reason == "no prediction record yet"


def test_saturated_rotor_from_the_flag_and_the_profile_speed():
    rec = record(flags=["rotor_saturation"])
    power = {"rotors": [{"index": i, "model_w": 37.0, "model_omega_rad_s": w} for i, w in
                        enumerate((850.0, 700.0, 700.0, 700.0))]}
    v = vehicle_view(VehicleInputs("1", rec, power, max_rotor_speed_rad_s=850.0))
    assert [r.saturated for r in v.rotors] == [True, False, False, False]
    # the profile unknown: every rotor is drawn saturated (which one is not known), never none
    assert all(r.saturated for r in vehicle_view(VehicleInputs("1", rec, power)).rotors)
    assert not any(r.saturated for r in view(record()).rotors)


def test_worst_first():
    views = [view(record("1", recent=900.0)), view(record("2", recent=300.0)),
             view(record("3", flags=["return_infeasible"])), view(record("4", stale=True, flags=["stale"])),
             view(record("5", flags=["return_at_risk"]))]
    assert [v.vehicle for v in fleet_order(views)] == ["3", "4", "5", "2", "1"]


def test_fleet_history_follows_t_s_and_restarts_with_a_new_engine():
    now = [0.0]
    fleet = Fleet(stale_after_s=5.0, clock=lambda: now[0])
    for t in (10.0, 10.5, 11.0):
        got = fleet.ingest("powersvc/1/prediction", "powersvc/prediction/v1", record(t_s=t, recent=600.0 - t))
        assert got.point is not None and got.point.t_s == t
    assert fleet.ingest("powersvc/1/prediction", None, record(t_s=11.0)).point is None  # the same record again
    restarted = fleet.ingest("powersvc/1/prediction", None, record(t_s=0.5))
    assert restarted.reset and [p.t_s for p in fleet.history("1")] == [0.5]
    now[0] = 6.0
    assert fleet.view("1").level is Level.STALE


def test_fleet_ignores_what_it_does_not_show():
    fleet = Fleet()
    rec = record()
    assert fleet.ingest("powersvc/2/prediction", None, rec) is None  # key and vehicle disagree
    assert fleet.ingest("powersvc/1/state", "powersvc/state/v1", {"vehicle": "1"}) is None
    assert fleet.ingest("powersvc/1/prediction", "powersvc/prediction/v2", copy.deepcopy(rec)) is None
    assert fleet.ingest("powersvc/1/prediction", None, "not json") is None
    assert fleet.vehicles() == []
    assert fleet.ingest("powersvc/1/power", "powersvc/power/v1", {"vehicle": "1", "rotors": []}) is not None


def test_a_full_fleet_drops_the_vehicle_silent_longest_but_never_a_live_one():
    now = [0.0]
    fleet = Fleet(stale_after_s=5.0, clock=lambda: now[0], max_vehicles=2)
    assert fleet.ingest("powersvc/1/prediction", None, record(vehicle="1")) is not None
    now[0] = 10.0
    assert fleet.ingest("powersvc/2/prediction", None, record(vehicle="2")) is not None
    # full, and vehicle 1 silent for 10 s only (< 60 stale periods of 5 s): the newcomer is refused
    assert fleet.ingest("powersvc/3/prediction", None, record(vehicle="3")) is None
    assert sorted(fleet.vehicles()) == ["1", "2"]
    now[0] = 10.0 + 60 * 5.0 + 1.0   # vehicle 1 silent past the limit (vehicle 2 too, but for less long)
    assert fleet.ingest("powersvc/3/prediction", None, record(vehicle="3")) is not None
    assert sorted(fleet.vehicles()) == ["2", "3"]
