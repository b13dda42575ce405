"""VehicleEngine and the kinematic filter: bad input, clocks, caching, outputs."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from powersvc.core import rotor_model as rm
from powersvc.core.profile import load_profile
from powersvc.engine import EngineConfig, VehicleEngine
from powersvc.estimation.kinematics import MAX_DT_S, KinematicFilter
from powersvc.samples import TelemetrySample
from support.synthetic import synth_flight


@pytest.fixture(scope="module")
def short_flight():
    return synth_flight(pattern="mixed", duration_s=120.0, kp_truth=1.1, seed=4)


def engine(**kw):
    return VehicleEngine(load_profile("f450"), vehicle="7", **kw)


# ------------------------------------------------------------------ kinematics
def test_kinematic_filter_recovers_constant_acceleration():
    kf = KinematicFilter()
    rng = np.random.default_rng(0)
    a_true = np.array([1.5, -0.5, 0.2])
    acc = []
    for k in range(300):
        t = k * 0.1
        est = kf.update(t, a_true * t + rng.normal(0, 0.05, 3), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
        acc.append(est.kin.acc_ned_m_s2[0])
    acc = np.array(acc[100:])
    # Unbiased (mean over 20 s) and smoother than differencing (0.05 m/s noise / 0.1 s x sqrt 2 = 0.7 m/s^2 RMS).
    np.testing.assert_allclose(acc.mean(axis=0), a_true, atol=0.05)
    assert np.sqrt(np.mean((acc - a_true) ** 2)) < 0.3
    assert est.kin.vel_ned_m_s.shape == (1, 3) and est.kin.r_world_from_body.shape == (1, 3, 3)
    assert not est.flags


def test_kinematic_filter_missing_and_time_jumps():
    kf = KinematicFilter()
    est = kf.update(0.0, (math.nan, math.nan, math.nan))
    assert est.kin is None and "no_velocity" in est.flags
    kf.update(0.1, (1.0, 0.0, 0.0))
    est = kf.update(0.2, (1.0, 0.0, 0.0))
    assert est.kin is not None
    assert "attitude_from_flatness" in est.flags and "no_rates" in est.flags
    # Level attitude from flatness at zero acceleration: body z down.
    np.testing.assert_allclose(est.kin.r_world_from_body[0][:, 2], [0.0, 0.0, 1.0], atol=1e-6)
    est = kf.update(0.2 + MAX_DT_S + 0.1, (1.0, 0.0, 0.0))
    assert "reset" in est.flags and kf.resets == 1
    est = kf.update(0.1, (1.0, 0.0, 0.0))  # backwards
    assert "reset" in est.flags and kf.resets == 2


# ------------------------------------------------------------------ engine
def test_all_nan_samples_give_unknown_with_reasons():
    e = engine()
    for k in range(20):
        e.update(TelemetrySample(t_s=k * 0.1))
    e.refresh()
    p = e.prediction()
    assert p.converged is False
    assert math.isnan(p.soc) and not p.time_remaining_s
    assert "time_remaining_s" in p.reasons and "power_w.measured" in p.reasons
    j = p.to_json()
    json.dumps(j)  # NaN became None, so strict JSON works
    assert j["time_remaining_s"]["hover"]["p50"] is None
    assert j["soc"] is None


def test_sample_without_time_is_dropped():
    e = engine()
    e.update(TelemetrySample(t_s=math.nan, voltage_v=16.0, current_a=0.0))
    assert e.counters["dropped_no_time"] == 1 and not e.ekf.initialized


def test_no_velocity_falls_back_to_hover_power_with_flag(short_flight):
    e = engine()
    for s in short_flight.samples[:300]:
        e.update(dataclasses.replace(s, vel_ned_m_s=(math.nan,) * 3))
    e.refresh()
    p = e.prediction()
    assert "model_power_from_hover_no_velocity" in p.flags
    assert p.power_model_w == pytest.approx(e.power().model_w)
    assert p.time_remaining_s["hover"].known


def test_reboot_keeps_battery_filter_when_voltage_continuous(short_flight):
    e = engine()
    samples = short_flight.samples
    for s in samples[:600]:
        e.update(s)
    soc = e.ekf.soc
    t_engine = e.t_s
    # Autopilot reboot: its clock restarts near zero, same pack.
    for k, s in enumerate(samples[600:700]):
        e.update(dataclasses.replace(s, t_s=1.0 + 0.1 * k))
    assert e.counters["reboots"] == 1 and e.counters["battery_reinit"] == 0
    assert e.kin.resets >= 1
    assert abs(e.ekf.soc - soc) < 0.05
    assert e.t_s > t_engine  # engine time keeps increasing


def test_reboot_with_pack_swap_reinitialises_battery(short_flight):
    e = engine()
    for s in short_flight.samples[:600]:
        e.update(s)
    soc_before = e.ekf.soc
    e.update(TelemetrySample(t_s=0.5, voltage_v=16.8, current_a=0.2))  # full pack at rest
    assert e.counters["battery_reinit"] == 1
    assert e.ekf.soc > 0.95 > soc_before


def test_prediction_cached_at_rate(short_flight):
    e = engine(config=EngineConfig(rate_hz=2.0))
    s = short_flight.samples
    for x in s[:100]:
        e.update(x)
    p1 = e.prediction()
    e.update(s[100])                 # +0.1 s
    assert e.prediction() is p1
    for x in s[101:106]:             # +0.6 s in total
        e.update(x)
    assert e.prediction() is not p1


def test_power_side_by_side_with_esc(short_flight):
    e = engine()
    for s in short_flight.samples[:100]:
        e.update(s)
    pw = e.power()
    assert len(pw.rotors) == 4 and all(math.isnan(r.esc_current_a) for r in pw.rotors)
    s = dataclasses.replace(short_flight.samples[100], esc_current_a=(2.0, 2.1, 2.2, 2.3), esc_voltage_v=(15.0,) * 4)
    e.update(s)
    pw = e.power()
    assert pw.rotors[1].esc_power_w == pytest.approx(2.1 * 15.0)
    assert sum(r.model_w for r in pw.rotors) == pytest.approx(pw.model_w, rel=1e-9)
    assert pw.measured_w == pytest.approx(s.voltage_v * s.current_a)


def test_power_and_state_records_keep_the_published_field_order(short_flight):
    """The typed records serialise to the bodies docs/schema.md describes, in the order the Zenoh
    payloads have always had (a consumer diffing payloads sees no change)."""
    e = engine()
    for s in short_flight.samples[:100]:
        e.update(s)
    pw = e.power().as_dict()
    assert list(pw) == ["schema", "t_s", "vehicle", "measured_w", "model_w", "model_corrected_w", "k_p",
                        "model_source", "window_model_w", "window_measured_w", "rotors"]
    assert [list(r) for r in pw["rotors"]] == [["index", "model_w", "model_current_a", "model_voltage_v",
                                                "model_omega_rad_s", "esc_current_a", "esc_voltage_v",
                                                "esc_power_w", "esc_rpm"]] * 4
    st = e.state().as_dict()
    assert list(st) == ["schema", "t_s", "vehicle", "battery", "kinematics", "counters", "drops", "pack_state",
                        "mission"]
    assert list(st["kinematics"]) == ["vel_ned_m_s", "acc_ned_m_s2", "flags", "resets"]
    assert st["pack_state"] == {"restored": "none", "reason": "no saved state offered"} and st["mission"] is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        e.power().model_w = 0.0  # type: ignore[misc]


def test_state_dict_has_covariance(short_flight):
    e = engine(capacity_configured=False, config=EngineConfig(capacity_prior_ah=1.0))
    for s in short_flight.samples[:200]:
        e.update(s)
    st = e.state()
    b = st.battery
    P = np.array(b["covariance"])
    assert P.shape == (5, 5) and np.allclose(P, P.T)
    assert b["capacity_configured"] is False and b["capacity_ah_sigma"] > 0
    assert st.counters["samples"] == 200
    e.refresh()
    p = e.prediction()
    assert "capacity_estimated" in p.flags


def test_on_ground_has_no_model_power(short_flight):
    e = engine()
    for s in short_flight.samples[:20]:   # first 5 s are disarmed on the ground
        e.update(s)
    assert math.isnan(e.power().model_w)
    e.refresh()
    assert e.prediction().reasons["power_w.model"] == "on_ground"


def test_garbage_values_do_not_crash():
    e = engine()
    rng = np.random.default_rng(5)
    for k in range(100):
        vals = rng.choice([math.nan, math.inf, -math.inf, 0.0, 1e9, -5.0, 15.5])
        e.update(TelemetrySample(t_s=k * 0.1 + float(rng.choice([0.0, -3.0])), voltage_v=float(vals),
                                 current_a=float(rng.choice([math.nan, 10.0, -1.0])),
                                 vel_ned_m_s=(float(vals), 0.0, 0.0), q_wxyz=(0.0, 0.0, 0.0, 0.0)))
        p = e.prediction()
    assert p.to_json()["vehicle"] == "7"


def test_stale_flag_from_wall_clock(short_flight):
    fresh = engine()
    stale = engine(config=EngineConfig(stale_after_s=0.0))
    for e in (fresh, stale):
        for x in short_flight.samples[:50]:
            e.update(x)
    fresh.refresh()
    assert fresh.prediction().stale is False
    stale.refresh()
    assert stale.prediction().stale is True


def test_pack_voltage_of_another_cell_count_is_reported_not_filtered():
    """An 8S log (30 V) against a 4S profile: no SoC or time from a pack the profile does not describe."""
    eng = VehicleEngine(load_profile("generic-1500"), vehicle="1")
    for k in range(50):
        eng.update(TelemetrySample(t_s=0.2 * k, voltage_v=30.5 - 0.01 * k, current_a=18.0))
    eng.refresh()
    p = eng.prediction()
    assert "pack_voltage_mismatch" in p.flags
    assert "4S" in p.reasons["time_remaining_s"] and "30." in p.reasons["time_remaining_s"]
    assert math.isnan(p.soc)
    assert all(not b.known for b in p.time_remaining_s.values())
    assert p.power_measured_w == pytest.approx(30.01 * 18.0, rel=0.02)  # measured power is still measured


def test_k_p_not_learned_from_the_takeoff_spool_up():
    """In the air but still spooling up (thrust < weight), measured power is far from the hover
    model's; k_p must come from the flight after it, not from those seconds."""
    prof = load_profile("generic-1500")
    eng = VehicleEngine(prof, vehicle="1")
    hover_w = float(rm.maneuver_power(prof, rm.steady_state(prof)).total_power_w)
    q = (1.0, 0.0, 0.0, 0.0)
    t = 0.0
    for k in range(70):  # 4 s of spool-up at a third of hover power, then 3 s of hover
        t = 0.1 * k
        p = hover_w / 3.0 if t < 4.0 else hover_w
        v = 16.0 - 0.002 * t
        eng.update(TelemetrySample(t_s=t, voltage_v=v, current_a=p / v, vel_ned_m_s=(0.0, 0.0, 0.0),
                                   q_wxyz=q, rates_frd_rad_s=(0.0, 0.0, 0.0), armed=True, in_air=True))
    assert eng.ekf.k_p == pytest.approx(1.0, abs=0.05)


def test_kinematic_filter_fuses_samples_of_one_instant_without_reset():
    kf = KinematicFilter()
    for k in range(20):
        t = 0.2 * (k // 2)  # two samples per instant, as a logger cycle emits them
        kf.update(t, (1.0 + 0.1 * t, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    assert kf.resets == 0


def test_a_repeated_battery_measurement_is_fused_once(short_flight):
    """Samples emitted by other messages carry the last battery measurement (same battery_t_s):
    fusing it again would shrink the filter's covariance as if it were new information."""
    once, thrice = engine(), engine()
    for s in short_flight.samples[:200]:
        s = dataclasses.replace(s, battery_t_s=s.t_s)
        once.update(s)
        thrice.update(s)
        for _ in range(2):
            thrice.update(dataclasses.replace(s, t_s=s.t_s + 0.01))  # a position message 10 ms later
    np.testing.assert_allclose(thrice.ekf.P, once.ekf.P, rtol=1e-6, atol=1e-15)
    # Without battery_t_s (a source that does not say), every sample counts: the covariance shrinks more.
    blind = engine()
    for s in short_flight.samples[:200]:
        for dt in (0.0, 0.01, 0.01):
            blind.update(dataclasses.replace(s, t_s=s.t_s + dt, battery_t_s=math.nan))
    assert blind.ekf.P[0, 0] < once.ekf.P[0, 0]


def test_update_many_equals_update_one_by_one(short_flight):
    """A block through the vectorised rotor model gives what the samples give one at a time,
    including across a reboot inside the block and samples without time."""
    samples = list(short_flight.samples[:400])
    samples.insert(150, TelemetrySample(t_s=math.nan, voltage_v=16.0))
    rebooted = [dataclasses.replace(s, t_s=s.t_s - 30.0) for s in samples[300:]]
    samples = samples[:300] + rebooted
    one, many = engine(), engine()
    for s in samples:
        one.update(s)
    for k in range(0, len(samples), 37):
        many.update_many(samples[k:k + 37])
    assert one.counters == many.counters and one.counters["reboots"] == 1
    np.testing.assert_allclose(one.ekf.P, many.ekf.P, rtol=1e-10, atol=1e-18)
    # Batched and single-sample numpy paths may differ in the last bit (summation order): 1e-12.
    np.testing.assert_allclose([r.model_w for r in one.power().rotors],
                               [r.model_w for r in many.power().rotors], rtol=1e-12)
    np.testing.assert_allclose(one.ekf.x, many.ekf.x, rtol=1e-12)
    one.refresh()
    many.refresh()
    a, b = one.prediction().to_json(), many.prediction().to_json()
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
