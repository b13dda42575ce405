"""Seed 000's maneuver results with the maneuver-aware per-rotor model (docs/reference.md §1).

The seed evaluates RMS rotor power on PD-tracked trajectories of its 0.18 kg plus quad (toy motor
units). Reproduced here: hover thrust 0.4405 N per rotor; maneuvers cost more than hover; the
smooth quintic (trajectory 2) costs less than the cubic that stops abruptly at 11 m (trajectory 1).
The seed's roll-vs-pitch order (pitch +8 % > roll +6 %) cannot follow from its printed, symmetric
parameters: with identical trajectories along x and y, the only asymmetry is the inertia about
the maneuver axis. We assert that physics instead: the maneuver about the larger inertia costs more,
and swapping Ixx and Iyy swaps the order.
"""
import dataclasses

import numpy as np
import pytest

from powersvc.core.profile import load_profile
from powersvc.core.rotor_model import maneuver_power
from support.trajectory import polynomial_reference, track_reference

SEED = load_profile("seed-microquad")
HOVER_NED = np.array([0.0, 0.0, -1.0])
#: Seed 000's pitch/roll maneuver (its OCR shuffles the labels; these three are mutual derivatives):
#: r = 0.0375 t^3 - 0.0028 t^4 + 0.0001 t^5, r' = 0.1125 t^2 - 0.0112 t^3 + 0.0005 t^4,
#: r'' = 0.225 t - 0.0336 t^2 + 0.002 t^3, along x (pitch) or y (roll), over its 200 steps of 0.01 s.
MANEUVER = (0, 0, 0, 0.0375, -0.0028, 0.0001)
MANEUVER_S = 2.0
#: Reaching 11 m along x: trajectory 1 p = t^3 (stopped at 11 m), trajectory 2 the seed's quintic
#: p = 0.3125 t^3 - 0.058 t^4 + 0.0058 t^5 over 4 s (11.09 m), both flown for 5 s.
DIST_M = 11.0
TRAJ2 = (0, 0, 0, 0.3125, -0.058, 0.0058)
TRAJ2_S = 4.0
TRAJ_FLIGHT_S = 5.0


def total_rms_power_w(profile, kin):
    """Seed 000's figure: the sum over rotors of each rotor's RMS electrical power."""
    p = maneuver_power(profile, kin).rotors.electrical_power_w
    return float(np.sqrt(np.mean(p**2, axis=0)).sum())


def hover_ref(t):
    return HOVER_NED, np.zeros(3), np.zeros(3)


def cubic_ref(t):
    t_stop = DIST_M ** (1.0 / 3.0)
    if t < t_stop:
        return HOVER_NED + [t**3, 0, 0], np.array([3 * t**2, 0, 0]), np.array([6 * t, 0, 0])
    return HOVER_NED + [DIST_M, 0, 0], np.zeros(3), np.zeros(3)


def along(axis, profile=SEED):
    ref = polynomial_reference(MANEUVER, np.eye(3)[axis], HOVER_NED)
    return total_rms_power_w(profile, track_reference(profile, ref, MANEUVER_S))


def test_hover_thrust_per_rotor():
    kin = track_reference(SEED, hover_ref, 2.0)
    thrust = maneuver_power(SEED, kin).rotors.thrust_n
    np.testing.assert_allclose(np.sqrt(np.mean(thrust**2, axis=0)), 0.4405, rtol=0.005)


def test_maneuvers_cost_more_than_hover():
    hover = total_rms_power_w(SEED, track_reference(SEED, hover_ref, MANEUVER_S))
    pitch, roll = along(0), along(1)
    assert hover < pitch and hover < roll


def test_roll_pitch_order_follows_the_inertia_about_the_maneuver_axis():
    ixx, iyy = SEED.airframe.inertia[0, 0], SEED.airframe.inertia[1, 1]
    assert ixx > iyy  # seed 000: 0.00025 vs 0.000232 kg m^2
    pitch, roll = along(0), along(1)  # x motion pitches about y; y motion rolls about x
    assert roll > pitch
    inertia = np.array(SEED.airframe.inertia_kg_m2)
    inertia[[0, 1]] = inertia[[1, 0]]
    inertia[:, [0, 1]] = inertia[:, [1, 0]]
    swapped = SEED.replace("airframe", inertia_kg_m2=tuple(map(tuple, inertia)))
    assert along(0, swapped) > along(1, swapped)


def test_trajectory_2_costs_less_than_trajectory_1():
    t1 = total_rms_power_w(SEED, track_reference(SEED, cubic_ref, TRAJ_FLIGHT_S))
    traj2 = polynomial_reference(TRAJ2, (1, 0, 0), HOVER_NED, hold_after_s=TRAJ2_S)
    t2 = total_rms_power_w(SEED, track_reference(SEED, traj2, TRAJ_FLIGHT_S))
    assert t2 < t1


def test_both_trajectories_reach_the_target():
    """Seed 000: both converge to 11 m within the 5 s flown (3.3 s and 4 s)."""
    for ref in (cubic_ref, polynomial_reference(TRAJ2, (1, 0, 0), HOVER_NED, hold_after_s=TRAJ2_S)):
        kin = track_reference(SEED, ref, TRAJ_FLIGHT_S)
        x_end = np.sum(kin.vel_ned_m_s[:, 0]) * (kin.t_s[1] - kin.t_s[0])
        assert x_end == pytest.approx(ref(TRAJ_FLIGHT_S)[0][0], rel=0.02)
