"""Discrepancy workflow on analytic flights with one (or two, or no) hidden effect.

The truth is the model profile plus a hidden catalog effect; its power comes from
``rotor_model.maneuver_power(truth, ...)`` on the noise-free trajectory, then seeded noise is
added to power and kinematics. The workflow sees only the noisy data and the model profile.
Truth values below are the values we hide (not outputs of the code under test).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from powersvc.core.profile import load_profile
from powersvc.core import rotor_model as rm
from powersvc.discrepancy.fit import MIN_DELTA_BIC, effective_n, interleaved_blocks, search_effects
from powersvc.discrepancy.flight import FlightData, Leg, MeasurementNoise, synthetic_flight, synthetic_trajectory
from powersvc.discrepancy.regimes import classify, lag1_autocorrelation
from powersvc.discrepancy.report import analyse, set_toml_value
from powersvc.samples import TelemetrySample

BASE = load_profile("generic-1500")

#: hidden effect -> (parameters of the truth, the fitted coefficient we expect back)
HIDDEN = {
    "ground_effect": ({"coefficient": 1.0}, 1.0),
    "payload_mass": ({"payload_kg": 0.3}, 0.3),
    "avionics_load": ({"power_w": 15.0}, 15.0),
    "wind": ({"wind_ned_m_s": (3.0, -2.0, 0.0)}, (3.0, -2.0)),
    "parasite_drag": ({"drag_area_m2": 0.04}, 0.04),
    "motor_copper_loss": ({"resistance_scale": 1.0}, 1.0),
}


def model_without(*ids):
    return BASE.with_effects(enabled=[e for e in BASE.effects.enabled if e not in ids])


def with_hidden(model, **hidden):
    return model.with_effects(enabled=list(model.effects.enabled) + list(hidden), **hidden)


@pytest.fixture(scope="session")
def single_results():
    """One search per hidden effect (cached for the session: ~1.5 s each)."""
    out = {}
    for eid, (params, _) in HIDDEN.items():
        model = model_without(eid)
        truth = with_hidden(model, **{eid: params})
        fd, _ = synthetic_flight(truth, seed=11)
        out[eid] = (search_effects(model, fd), fd)
    return out


@pytest.mark.parametrize("eid", list(HIDDEN))
def test_names_the_hidden_effect(single_results, eid):
    res, _ = single_results[eid]
    ids = [f["id"] for f in res.found]
    assert ids == [eid], f"expected exactly {eid}, got {ids}"
    f = res.found[0]
    assert f["heldout_rmse_after_w"] <= 0.5 * f["heldout_rmse_before_w"]
    assert f["delta_bic"] > MIN_DELTA_BIC
    expected = np.atleast_1d(HIDDEN[eid][1])
    coef = np.atleast_1d(f["coefficient"])
    np.testing.assert_allclose(coef, expected, rtol=0.1, atol=0.05 * np.max(np.abs(expected)))
    lo, hi = np.atleast_1d(f["ci_low"]), np.atleast_1d(f["ci_high"])
    assert np.all(lo < coef) and np.all(coef < hi)
    # the CI excludes the null value (0 for every hidden effect here)
    assert np.any((lo > 0) | (hi < 0))
    # the runner-up is a different effect, reported
    assert f["runner_up"] not in (None, eid)


def test_null_flight_finds_nothing():
    fd, _ = synthetic_flight(BASE, seed=5)
    rep = analyse(BASE, fd)
    assert rep.data["effects_found"] == []
    assert rep.data["conclusion"] == "no missing effect found"
    # the held-out gap is at the noise level (2 W) before and after
    assert rep.data["gap"]["before"]["rmse_w"] < 3.0
    assert not any(r["significant"] for r in rep.data["regimes"])


def test_two_hidden_effects_named_in_order_of_size():
    model = model_without("parasite_drag", "avionics_load")
    truth = with_hidden(model, parasite_drag={"drag_area_m2": 0.05}, avionics_load={"power_w": 8.0})
    fd, p_true = synthetic_flight(truth, seed=21)
    # size = RMS power contribution of each hidden effect on this flight (from the truth)
    kin = rm.KinematicState(*_clean_kin(truth))
    sizes = {}
    for eid in ("parasite_drag", "avionics_load"):
        without = truth.with_effects(enabled=[e for e in truth.effects.enabled if e != eid])
        sizes[eid] = float(np.sqrt(np.mean((p_true - rm.maneuver_power(without, kin).total_power_w) ** 2)))
    order = sorted(sizes, key=lambda k: -sizes[k])
    res = search_effects(model, fd)
    assert [f["id"] for f in res.found] == order
    assert res.found[0]["coefficient"] == pytest.approx(0.05, rel=0.1)
    assert res.found[1]["coefficient"] == pytest.approx(8.0, rel=0.15)


def _clean_kin(truth):
    """The noise-free kinematics synthetic_flight uses (same construction)."""
    from powersvc.core import effects as fx
    from powersvc.discrepancy.flight import body_rates_from_dcm

    t, pos, vel, acc, yaw = synthetic_trajectory()
    g = truth.airframe.g_m_s2
    rho = rm.density_for(truth, np.zeros(len(t)))
    v_air = fx.air_velocity(vel, truth.effects.get("wind", "wind_ned_m_s"), truth.effects.is_on("wind"))
    f = truth.total_mass_kg * (acc - np.array([0, 0, g]))
    if truth.effects.is_on("parasite_drag"):
        f = f - fx.parasite_drag_force_n(rho, truth.effects.get("parasite_drag", "drag_area_m2"), v_air)
    R = rm.attitude_for_thrust_direction(f, yaw)
    return vel, acc, R, body_rates_from_dcm(R, t), None, np.maximum(-pos[:, 2], 0), np.zeros(len(t)), t


@pytest.mark.parametrize("eid,seed", [("wind", 101), ("payload_mass", 202)])
def test_robust_to_more_noise(eid, seed):
    """4x the power noise, 3x the velocity noise, other seeds: still the right effect."""
    params, expected = HIDDEN[eid]
    model = model_without(eid)
    truth = with_hidden(model, **{eid: params})
    fd, _ = synthetic_flight(truth, seed=seed, noise=MeasurementNoise(power_noise_w=8.0, vel_noise_m_s=0.1,
                                                                      rate_noise_rad_s=0.03))
    res = search_effects(model, fd)
    assert [f["id"] for f in res.found] == [eid]
    np.testing.assert_allclose(np.atleast_1d(res.found[0]["coefficient"]), np.atleast_1d(expected), rtol=0.15)


# ------------------------------------------------------------------------------------------
# FlightData from samples: gaps masked, derivatives, bad input
def _samples_from(t, vel, q=(1.0, 0.0, 0.0, 0.0), v=15.0, i=10.0):
    return [TelemetrySample(t_s=float(tt), vel_ned_m_s=tuple(vv), q_wxyz=q, rates_frd_rad_s=(0.0, 0.0, 0.0),
                            height_agl_m=5.0, voltage_v=v, current_a=i) for tt, vv in zip(t, vel)]


def test_savgol_acceleration_of_a_quadratic_velocity_is_exact():
    t = np.arange(0, 20, 0.1)
    vel = np.stack([0.3 * t**2, -0.5 * t, np.zeros_like(t)], axis=1)
    fd = FlightData.from_samples(_samples_from(t, vel))
    ok = np.isfinite(fd.acc_ned_m_s2[:, 0])
    assert ok.all()
    np.testing.assert_allclose(fd.acc_ned_m_s2[:, 0], 0.6 * fd.t_s, atol=1e-6)
    np.testing.assert_allclose(fd.acc_ned_m_s2[:, 1], -0.5, atol=1e-9)


def test_gaps_stay_gaps_and_nan_is_not_zero():
    t = np.concatenate([np.arange(0, 10, 0.1), np.arange(15, 25, 0.1)])  # a 5 s gap
    vel = np.ones((len(t), 3))
    s = _samples_from(t, vel)
    s[30] = TelemetrySample(t_s=s[30].t_s, vel_ned_m_s=s[30].vel_ned_m_s, q_wxyz=s[30].q_wxyz,
                            rates_frd_rad_s=(0, 0, 0), height_agl_m=5.0, voltage_v=math.nan, current_a=10.0)
    fd = FlightData.from_samples(s)
    gap = (fd.t_s > 10.5) & (fd.t_s < 14.5)
    assert gap.any() and np.all(np.isnan(fd.vel_ned_m_s[gap])) and np.all(np.isnan(fd.power_w[gap]))
    assert not fd.valid[gap].any()
    # one missing voltage among 10 Hz neighbours is bridged (within max_gap), not zeroed
    assert np.all(fd.power_w[np.isfinite(fd.power_w)] > 100)


def test_time_going_backwards_is_dropped_and_noted():
    t = np.arange(0, 5, 0.1)
    s = _samples_from(t, np.zeros((len(t), 3)))
    s.insert(20, TelemetrySample(t_s=0.5, voltage_v=1.0, current_a=1.0))  # backwards
    fd = FlightData.from_samples(s)
    assert any("backwards" in n for n in fd.notes)
    assert np.all(np.diff(fd.t_s) > 0)
    assert np.nanmin(fd.voltage_v) == pytest.approx(15.0)


def test_too_few_samples_is_an_error():
    with pytest.raises(ValueError):
        FlightData.from_samples([])
    with pytest.raises(ValueError):
        FlightData.from_samples([TelemetrySample(t_s=math.nan)] * 5)


def test_unknown_kinematics_are_masked_not_evaluated():
    t = np.arange(0, 10, 0.1)
    vel = np.zeros((len(t), 3))
    s = [TelemetrySample(t_s=float(tt), vel_ned_m_s=tuple(vv), voltage_v=15.0, current_a=10.0) for tt, vv in zip(t, vel)]
    fd = FlightData.from_samples(s)  # no attitude at all
    assert not fd.valid.any()
    from powersvc.discrepancy.fit import model_power_w
    assert np.all(np.isnan(model_power_w(BASE, fd)))


# ------------------------------------------------------------------------------------------
def test_effective_n_of_ar1_noise():
    rng = np.random.default_rng(3)
    rho = 0.8
    x = np.zeros(20000)
    e = rng.normal(size=x.size)
    for k in range(1, x.size):
        x[k] = rho * x[k - 1] + e[k]
    assert lag1_autocorrelation(x) == pytest.approx(rho, abs=0.02)
    assert effective_n(x) == pytest.approx(20000 * (1 - rho) / (1 + rho), rel=0.1)
    assert effective_n(rng.normal(size=5000)) == pytest.approx(5000, rel=0.05)


def test_interleaved_blocks_put_every_regime_in_both_parts():
    fd, _ = synthetic_flight(BASE, seed=1)
    fit, hold, b = interleaved_blocks(fd)
    assert b == pytest.approx(20.0)
    assert not (fit & hold).any() and (fit | hold).all()
    reg = classify(fd, BASE.rotor.radius_m)
    for name in ("hover", "near_ground", "accelerating"):
        m = reg.masks()[name]
        assert (m & fit).sum() > 20 and (m & hold).sum() > 20, name


def test_regimes_of_the_synthetic_flight():
    legs = [Leg(0, 0, 10, 5, 5), Leg(100, 0, 10, 10, 2), Leg(0, 0, 10, 10, 2), Leg(0, 0, 10, 2, 2, yaw_deg=90)]
    fd, _ = synthetic_flight(BASE, legs=legs, seed=2,
                             noise=MeasurementNoise(vel_noise_m_s=0.0, att_noise_rad=0.0, rate_noise_rad_s=0.0))
    reg = classify(fd, BASE.rotor.radius_m)
    p = reg.primary
    t = fd.t_s
    assert p[np.argmin(np.abs(t - 7.5))] == "hover"
    assert p[np.argmin(np.abs(t - 1.0))] == "takeoff"  # climbing below 2.5 m
    assert p[np.argmin(np.abs(t - 15.0))] == "cruise_fast_fore"     # mid-leg north, heading north: 18.75 m/s
    assert p[np.argmin(np.abs(t - 27.0))] == "cruise_fast_aft"
    assert reg.flags["turning"][np.argmin(np.abs(t - 35.0))]


def test_set_toml_value_keeps_comments():
    text = "# head\n[a]\nx = 1.0   # why x\ny = 2\n\n[b]\nz = 3\n"
    out = set_toml_value(text, "a", "x", 1.5, "fitted")
    assert "# head" in out and "x = 1.5  # fitted; was: why x" in out and "y = 2" in out and "[b]\nz = 3" in out
    out = set_toml_value(out, "a", "w", 7.0, "new")
    assert out.index("w = 7.0") < out.index("[b]")
    out = set_toml_value(out, "c.d", "v", [1.0, 2.0])
    import tomllib
    d = tomllib.loads(out)
    assert d == {"a": {"x": 1.5, "y": 2, "w": 7.0}, "b": {"z": 3}, "c": {"d": {"v": [1.0, 2.0]}}}


# ------------------------------------------------------------------------------------------
# Steady-state table input: the DJI Air 2 field tests of docs/reference.md §6 (measured totals,
# (horizontal, vertical) speeds). The shipped dji-air2 profile uses the static rotor-drag
# torque and has no parasite drag, so its forward-flight power is flat while the measured power
# rises to ~300 W at 16 m/s: the workflow must name parasite_drag.
AIR2_TABLE = """maneuver,speed_h_m_s,climb_m_s,direction,total_w
hover,0,0,none,145.34
pitch fwd,11.9,0,fore,186.2
pitch back,11.98,0,aft,154.88
roll left,12.01,0,left,171
roll right,11.1,0,right,181.73
ascend,0,4.14,none,190.5
descend,0,-3.02,none,136.79
ascend + pitch back,8.61,3.99,aft,218.13
descend + pitch fwd,11.1,-4.9,fore,121.5
pitch fwd,16.38,0,fore,297.44
pitch back,16.82,0,aft,230.9
roll right,18.4,0,right,262.96
roll left,18.94,0,left,244.67
ascend + pitch back,15.14,4.02,aft,275.64
descend + pitch fwd,17.95,-5,fore,187.37
"""


def test_steady_table_names_parasite_drag_for_the_air2():
    from powersvc.discrepancy.flight import steady_table_flight

    prof = load_profile("dji-air2")
    assert not prof.effects.is_on("parasite_drag")
    fd = steady_table_flight(AIR2_TABLE, prof)
    assert fd.n == 15 and fd.valid.all()
    rep = analyse(prof, fd)
    found = rep.data["effects_found"]
    assert [f["id"] for f in found] == ["parasite_drag"]
    f = found[0]
    # CdA of a 0.57 kg foldable quad: well below a 450-class quad's ~0.04 m^2, above 0
    assert 0.005 < f["ci_low"] < f["coefficient"] < f["ci_high"] < 0.04
    assert rep.data["gap"]["after"]["rmse_w"] <= 0.5 * rep.data["gap"]["before"]["rmse_w"]


def test_steady_table_bad_input():
    from powersvc.discrepancy.flight import steady_table_flight

    with pytest.raises(ValueError, match="missing column"):
        steady_table_flight("maneuver,speed\nhover,0\n", BASE)
    with pytest.raises(ValueError, match="empty"):
        steady_table_flight("", BASE)
    fd = steady_table_flight(AIR2_TABLE + "broken,abc,0,fore,100\nnan,1,0,sideways,100\n", BASE)
    assert fd.n == 15 and any("skipped 2" in n for n in fd.notes)
