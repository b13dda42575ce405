"""Kinematics of a flown reference trajectory, for the maneuver-aware power model.

Seed 000 evaluates power on trajectories tracked by its PD position law
``r_ddot_cmd = r_ddot_des + k_d (r_dot_des - r_dot) + k_p (r_des - r)`` with an attitude loop much
faster than the position loop (its attitude gains on I ~ 2.5e-4 kg m^2 give ~50 rad/s against the
position loop's ~14 rad/s). :func:`track_reference` integrates that position law with the attitude
following the commanded thrust direction at once (differential flatness, the same
:func:`rotor_model.attitude_for_thrust_direction` the model uses), and returns the flown
:class:`~powersvc.core.rotor_model.KinematicState`, body rates from the attitude history, ready
for :func:`rotor_model.maneuver_power`.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from powersvc.core.profile import Profile
from powersvc.core.rotor_model import KinematicState, attitude_for_thrust_direction

#: Seed 000 position gains (x, y, z), as printed.
SEED000_KP = (200.0, 200.0, 100.0)
SEED000_KD = (40.0, 40.0, 20.0)
#: Seed 000 solver step, s.
SEED000_DT_S = 0.01

Reference = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]


def track_reference(profile: Profile, reference: Reference, duration_s: float, *, dt_s: float = SEED000_DT_S,
                    kp=SEED000_KP, kd=SEED000_KD, yaw_rad: float = 0.0) -> KinematicState:
    """Fly ``reference(t) -> (pos_ned_m, vel_ned_m_s, acc_ned_m_s2)`` with the PD position law.

    Semi-implicit Euler at ``dt_s``; starts at rest on the reference's initial point.
    """
    kp = np.asarray(kp, dtype=float)
    kd = np.asarray(kd, dtype=float)
    n = int(round(duration_s / dt_s))
    m = profile.total_mass_kg
    gravity = np.array([0.0, 0.0, profile.airframe.g_m_s2])
    r = np.array(reference(0.0)[0], dtype=float)
    v = np.zeros(3)
    vel = np.empty((n, 3))
    acc = np.empty((n, 3))
    for k in range(n):  # sequential by nature (closed loop)
        r_des, v_des, a_des = reference(k * dt_s)
        a = a_des + kd * (v_des - v) + kp * (r_des - r)
        vel[k], acc[k] = v, a
        v = v + a * dt_s
        r = r + v * dt_s
    t = np.arange(n) * dt_s
    R = attitude_for_thrust_direction(m * (acc - gravity), yaw_rad)
    # Body rates from the attitude history: [w]x = R^T dR/dt.
    w_hat = np.einsum("nji,njk->nik", R, np.gradient(R, t, axis=0))
    rates = np.stack([w_hat[:, 2, 1], w_hat[:, 0, 2], w_hat[:, 1, 0]], axis=-1)
    return KinematicState(vel, acc, R, rates, None, None, None, t)


def min_jerk_reference(start_ned_m, end_ned_m, duration_s: float) -> Reference:
    """Rest-to-rest quintic p = p0 + (p1 - p0)(10 s^3 - 15 s^4 + 6 s^5), s = t/T, held at the end."""
    p0 = np.asarray(start_ned_m, dtype=float)
    d = np.asarray(end_ned_m, dtype=float) - p0
    T = float(duration_s)

    def ref(t: float):
        s = min(max(t / T, 0.0), 1.0)
        pos = p0 + d * (10 * s**3 - 15 * s**4 + 6 * s**5)
        vel = d * (30 * s**2 - 60 * s**3 + 30 * s**4) / T if t < T else 0.0 * d
        acc = d * (60 * s - 180 * s**2 + 120 * s**3) / T**2 if t < T else 0.0 * d
        return pos, vel, acc

    return ref


def polynomial_reference(coeffs, direction_ned, start_ned_m, hold_after_s: float = float("inf")) -> Reference:
    """p(t) = start + direction * sum(c_k t^k), held (at rest) from ``hold_after_s`` on."""
    c = np.asarray(coeffs, dtype=float)
    k = np.arange(len(c))
    e = np.asarray(direction_ned, dtype=float)
    p0 = np.asarray(start_ned_m, dtype=float)

    def ref(t: float):
        moving = t < hold_after_s
        t = min(t, hold_after_s)
        pos = float(c @ t**k)
        vel = float((c[1:] * k[1:]) @ t ** (k[1:] - 1)) if moving else 0.0
        acc = float((c[2:] * k[2:] * (k[2:] - 1)) @ t ** (k[2:] - 2)) if moving else 0.0
        return p0 + pos * e, vel * e, acc * e

    return ref
