"""The rotor model's fast paths give the same numbers as its vectorised form.

The service calls rotor_model.maneuver_power once per telemetry sample and the simulator calls the core's
float forms in its 400 Hz loop, so the core evaluates small inputs differently (Python floats for Glauert's
Newton iteration, gathered cross products, 0-d coefficients, cached profile constants). These tests hold
every such path to the array path bit for bit (or to 1e-12 where the brief allows it), on inputs that
include the awkward cases (zero and negative thrust, descent, NaN, no in-plane flow).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from powersvc.core import effects as fx
from powersvc.core import rotor_model as rm
from powersvc.core.profile import load_profile
from powersvc.core.rotation import euler_zyx_to_dcm

PROFILES = ["generic-1500", "f450", "dji-air2", "dragonfly-octo", "seed-microquad", "zeng-default"]


def _glauert_inputs(rng, n):
    """Thrust, density, in-plane and axial inflow covering climb, descent, hover, off and NaN rotors."""
    thrust = rng.uniform(-1.0, 40.0, n)
    thrust[rng.random(n) < 0.1] = 0.0
    v_par = rng.uniform(0.0, 25.0, n)
    v_par[rng.random(n) < 0.2] = 0.0
    v_perp = rng.uniform(-8.0, 8.0, n)
    v_perp[rng.random(n) < 0.1] = 0.0
    thrust[rng.random(n) < 0.02] = np.nan
    v_perp[rng.random(n) < 0.02] = np.nan
    return thrust, v_par, v_perp


def _array_path(thrust, rho, area, v_par, v_perp):
    vh = fx.hover_induced_velocity_m_s(thrust, rho, area)
    return fx._induced_array(vh, np.square(vh), np.square(np.square(vh)), np.square(v_par), np.asarray(v_perp))


def test_induced_velocity_float_path_is_bit_identical_to_the_array_path():
    rng = np.random.default_rng(1)
    area = math.pi * 0.127**2
    for _ in range(300):
        n = int(rng.integers(1, fx.INDUCED_FLOAT_MAX_ELEMENTS + 1))
        thrust, v_par, v_perp = _glauert_inputs(rng, n)
        rho = np.full(n, rng.uniform(0.9, 1.3))
        fast = fx.induced_velocity_m_s(thrust, rho, area, v_par, v_perp)
        with np.errstate(invalid="ignore"):
            ref = _array_path(thrust, rho, area, v_par, v_perp)
        np.testing.assert_array_equal(fast, ref)
        assert fast.shape == ref.shape and fast.dtype == np.float64


def test_induced_velocity_solves_glauert_in_climb_and_forward_flight():
    # Physics check independent of either path: v solves v^2 (V_par^2 + (V_perp + v)^2) = v_h^4 and
    # equals momentum theory's hover value sqrt(T / (2 rho A)) with no inflow (Leishman eq. 2.14).
    area, rho = 0.05, 1.225
    thrust = np.array([[5.0, 10.0, 20.0, 5.0]])
    v_par = np.array([[0.0, 5.0, 12.0, 0.0]])
    v_perp = np.array([[0.0, 1.0, 3.0, 2.0]])
    v = fx.induced_velocity_m_s(thrust, rho, area, v_par, v_perp)
    vh = np.sqrt(thrust / (2 * rho * area))
    assert v[0, 0] == pytest.approx(vh[0, 0], rel=1e-12)
    residual = v**2 * (v_par**2 + (v_perp + v) ** 2) - vh**4
    np.testing.assert_allclose(residual / vh**4, 0.0, atol=1e-9)
    # Axial climb has the closed form v = -V_c/2 + sqrt((V_c/2)^2 + v_h^2).
    assert v[0, 3] == pytest.approx(-1.0 + math.sqrt(1.0 + vh[0, 3] ** 2), rel=1e-12)


def _random_kinematics(rng, shape):
    e = rng.normal(0, 0.3, shape + (3,))
    return rm.KinematicState(
        vel_ned_m_s=rng.normal(0, 6, shape + (3,)),
        acc_ned_m_s2=rng.normal(0, 2, shape + (3,)),
        r_world_from_body=euler_zyx_to_dcm(e[..., 0], e[..., 1], e[..., 2]),
        rates_frd_rad_s=rng.normal(0, 0.6, shape + (3,)),
        ang_acc_frd_rad_s2=rng.normal(0, 1.5, shape + (3,)),
        height_agl_m=rng.uniform(0.05, 8.0, shape),
        alt_amsl_m=rng.uniform(-100.0, 3000.0, shape),
    )


def _one(kin, i):
    take = (lambda a: None if a is None else np.asarray(a)[i:i + 1])
    return rm.KinematicState(*(take(getattr(kin, f)) for f in (
        "vel_ned_m_s", "acc_ned_m_s2", "r_world_from_body", "rates_frd_rad_s", "ang_acc_frd_rad_s2",
        "height_agl_m", "alt_amsl_m")))


@pytest.mark.parametrize("name", PROFILES)
def test_one_sample_at_a_time_equals_the_batch(name):
    # The engine's per-sample call (float paths) against one vectorised call over 200 samples (array
    # paths): the same numbers, to 1e-12 relative (the brief's bound; in practice bit for bit).
    p = load_profile(name)
    en = list(p.effects.enabled)
    if "induced" in en:
        p = p.with_effects(en + ["ground_effect", "wind"], wind={"wind_ned_m_s": (2.0, -1.0, 0.0)})
    rng = np.random.default_rng(7)
    kin = _random_kinematics(rng, (200,))
    batch = rm.maneuver_power(p, kin)
    for i in range(0, 200, 7):
        one = rm.maneuver_power(p, _one(kin, i))
        np.testing.assert_allclose(one.total_power_w, batch.total_power_w[i:i + 1], rtol=1e-12, atol=0)
        np.testing.assert_allclose(one.rotors.electrical_power_w, batch.rotors.electrical_power_w[i:i + 1],
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(one.wrench, batch.wrench[i:i + 1], rtol=1e-12, atol=1e-12)
        for k in batch.terms_w:
            np.testing.assert_allclose(one.terms_w[k], batch.terms_w[k][i:i + 1], rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(one.saturated, batch.saturated[i:i + 1])


def test_batch_of_batches_broadcasts_like_single_batches():
    p = load_profile("generic-1500")
    rng = np.random.default_rng(8)
    kin = _random_kinematics(rng, (3, 5))
    mp = rm.maneuver_power(p, kin)
    assert mp.total_power_w.shape == (3, 5) and mp.rotors.current_a.shape == (3, 5, p.n_rotors)
    for b in range(3):
        row = rm.KinematicState(*(None if getattr(kin, f) is None else getattr(kin, f)[b] for f in (
            "vel_ned_m_s", "acc_ned_m_s2", "r_world_from_body", "rates_frd_rad_s", "ang_acc_frd_rad_s2",
            "height_agl_m", "alt_amsl_m")))
        np.testing.assert_allclose(rm.maneuver_power(p, row).total_power_w, mp.total_power_w[b], rtol=1e-12)


def test_cached_constants_follow_the_profile():
    # Constants are cached per profile object: a profile with other coefficients must not reuse them.
    p = load_profile("generic-1500")
    hover = rm.steady_state(p)
    base = float(rm.maneuver_power(p, hover).terms_w["induced"])
    kappa = p.effects.get("induced", "induced_power_factor")
    q = p.with_effects(induced={"induced_power_factor": 1.1})  # induced power is linear in kappa
    assert float(rm.maneuver_power(q, hover).terms_w["induced"]) == pytest.approx(1.1 / kappa * base, rel=1e-12)
    assert float(rm.maneuver_power(p, hover).terms_w["induced"]) == base


def test_nan_altitude_uses_the_reference_density():
    p = load_profile("generic-1500")
    rho = rm.density_for(p, np.array([np.nan, 0.0, np.inf, 1000.0]))
    assert rho[0] == rho[1] == p.rotor.reference_density_kg_m3
    # ISA troposphere at 1000 m: 0.9075 of sea-level density (ICAO Doc 7488 table: 1.1117 / 1.2250).
    assert rho[3] / rho[1] == pytest.approx(1.1117 / 1.2250, rel=2e-4)
    assert rho[2] == pytest.approx(p.rotor.reference_density_kg_m3 * 0.1**fx.ISA_DENSITY_EXPONENT)


@pytest.mark.parametrize("name", PROFILES)
def test_simulator_float_forms_equal_the_array_forms(name):
    p = load_profile(name)
    rng = np.random.default_rng(9)
    for _ in range(200):
        w = rng.uniform(0.0, 3000.0, p.n_rotors)
        t = rng.uniform(-1.0, 30.0, p.n_rotors)
        rho = float(rng.uniform(0.8, 1.3))
        np.testing.assert_array_equal(np.array(rm.thrust_from_omega_floats(p, w.tolist(), rho)),
                                      rm.thrust_from_omega(p, w, rho))
        np.testing.assert_array_equal(np.array(rm.omega_from_thrust_floats(p, t.tolist(), rho)),
                                      rm.omega_from_thrust(p, t, rho))
        v = rng.normal(0.0, 10.0, 3)
        np.testing.assert_array_equal(np.array(fx.parasite_drag_force_xyz_n(rho, 0.03, *v.tolist())),
                                      fx.parasite_drag_force_n(rho, 0.03, v))
        wind = tuple(rng.normal(0.0, 3.0, 3).tolist())
        np.testing.assert_array_equal(np.array(fx.air_velocity_xyz(*v.tolist(), wind)), fx.air_velocity(v, wind))
    # A NaN thrust stays NaN (np.maximum's rule), a negative one gives a stopped rotor.
    out = rm.omega_from_thrust_floats(p, [math.nan, -1.0], 1.2)
    assert math.isnan(out[0]) and out[1] == 0.0


def test_rotor_inflow_gather_and_component_forms_agree():
    # Few samples use the gathered form, many the component form: the same numbers.
    p = load_profile("dragonfly-octo")
    rng = np.random.default_rng(10)
    v = rng.normal(0, 5, (300, 3))
    w = rng.normal(0, 1, (300, 3))
    par_big, perp_big = rm.rotor_inflow(p, v, w)
    for i in range(0, 300, 13):
        par, perp = rm.rotor_inflow(p, v[i], w[i])
        np.testing.assert_array_equal(par, par_big[i])
        np.testing.assert_array_equal(perp, perp_big[i])
    # Hub velocity = v + omega x r: a pure yaw rate moves each hub tangentially at |omega| r.
    r = np.hypot(p.rotor_positions_frd_m[:, 0], p.rotor_positions_frd_m[:, 1])
    par, perp = rm.rotor_inflow(p, np.zeros(3), np.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(par, 2.0 * r, rtol=1e-12)
    np.testing.assert_allclose(perp, 0.0, atol=1e-15)
