"""The maneuver-aware per-rotor model against seed values (docs/reference.md §1 and 4)."""
import math

import numpy as np
import pytest

from powersvc.core import rotor_model as rm
from powersvc.core.profile import load_profile
from powersvc.core.rotation import euler_zyx_to_dcm


def _hover(p):
    return rm.maneuver_power(p, rm.steady_state(p, 0.0, 0.0))


def test_seed_microquad_hover_thrust_per_rotor():
    # docs/reference.md §1: hover thrust 0.4405 N per rotor (= m g / 4) within 0.5 %.
    p = load_profile("seed-microquad")
    mp = _hover(p)
    np.testing.assert_allclose(mp.rotors.thrust_n, 0.4405, rtol=0.005)
    assert mp.rotors.thrust_n.sum() == pytest.approx(0.18 * p.airframe.g_m_s2, rel=1e-12)
    # k_F = 1 (toy units): w = sqrt(T / k_F).
    np.testing.assert_allclose(mp.rotors.omega_rad_s, np.sqrt(mp.rotors.thrust_n), rtol=1e-12)
    assert not mp.saturated.any()


def test_f450_hover_matches_momentum_theory_and_motor_voltage():
    p = load_profile("f450")
    mp = _hover(p)
    # seed 001: w_d = sqrt(m g / (4 b)) with b = 1.17678e-5.
    w_d = math.sqrt(1.762 * 9.81 / (4 * 1.17678e-5))
    np.testing.assert_allclose(mp.rotors.omega_rad_s, w_d, rtol=1e-9)
    # Induced power with kappa = 1/FoM = 1.25: 34.36 W shaft per rotor (docs/reference.md §4).
    np.testing.assert_allclose(mp.rotors.shaft_power_w, 34.36, rtol=0.005)
    # Static drag-torque variant: V = Ke w + (R / Kt) d w^2 (seed 001's voltage for a desired speed).
    q = p.with_effects(enabled=["rotor_drag_torque", "motor_copper_loss"])
    mq = _hover(q)
    ke = p.motor.ke_v_s_rad
    expected_v = ke * w_d + (0.117 / ke) * 1.85419e-07 * w_d**2
    np.testing.assert_allclose(mq.rotors.voltage_v, expected_v, rtol=1e-9)
    assert ke == pytest.approx(60.0 / (2 * math.pi * 960.0), rel=1e-12)


def test_forward_flight_trims_nose_down_and_costs_drag_power():
    p = load_profile("f450")
    st = rm.steady_state(p, 10.0, 0.0)
    mp = rm.maneuver_power(p, st)
    drag = 0.5 * 1.2 * 0.03 * 10.0**2
    # Thrust balances weight and drag: |T| = sqrt((m g)^2 + D^2).
    assert mp.wrench[..., 0] == pytest.approx(math.hypot(1.762 * 9.81, drag), rel=1e-9)
    # Body x axis points forward and down (pitch nose down, FRD: R[2,0] > 0 means x below horizon).
    r = st.r_world_from_body
    assert r[2, 0] > 0
    assert math.atan2(drag, 1.762 * 9.81) == pytest.approx(math.asin(r[2, 0]), rel=1e-9)
    # The tilted discs do the drag work: climb_power term = D V.
    assert mp.terms_w["climb_power"] == pytest.approx(drag * 10.0, rel=1e-9)


def test_yaw_acceleration_splits_ccw_and_cw():
    p = load_profile("f450")
    n = 1
    vel = np.zeros((n, 3))
    R = euler_zyx_to_dcm(np.zeros(n), np.zeros(n), np.zeros(n))
    kin = rm.KinematicState(vel, np.zeros((n, 3)), R, np.zeros((n, 3)), np.array([[0.0, 0.0, 2.0]]))
    mp = rm.maneuver_power(p, kin)
    t = mp.rotors.thrust_n[0]
    ccw, cw = t[p.rotor_spins > 0], t[p.rotor_spins < 0]
    # +z (FRD) yaw acceleration: CCW rotors' drag torque yaws the body +z, so they carry more thrust.
    assert np.all(ccw > cw.max())
    assert t.sum() == pytest.approx(1.762 * 9.81, rel=1e-12)
    hover = _hover(p)
    assert mp.total_power_w[0] > float(hover.total_power_w)


def test_fast_descent_hits_idle_floor():
    # Static drag torque + T V_perp: in a fast descent T V_perp < -k_M w^3, the motor idles (no regeneration).
    p = load_profile("dji-air2")
    mp = rm.maneuver_power(p, rm.steady_state(p, 0.0, np.array([0.0, -1.0, -25.0])))
    assert mp.rotors.idle_floor[-1].all() and not mp.rotors.idle_floor[0].any()
    assert np.all(mp.rotors.shaft_power_w >= rm.MIN_SHAFT_POWER_W)


def test_eight_rotors_hover():
    p = load_profile("dragonfly-octo")
    mp = _hover(p)
    np.testing.assert_allclose(mp.rotors.thrust_n, 193.2 * 9.80665 / 8, rtol=1e-9)
    assert mp.rotors.electrical_power_w.shape == (8,)
