"""Unit conversions used across the project (one place, each tested).

Names carry their units; these helpers are the only place a conversion factor lives.
"""
from __future__ import annotations

import math

import numpy as np

#: Standard gravity, m/s^2 (ISO 80000-3 / CGPM 1901).
STANDARD_GRAVITY_M_S2 = 9.80665
#: Seconds per hour.
S_PER_H = 3600.0
#: Joules per watt-hour.
J_PER_WH = 3600.0
RAD_S_PER_RPM = 2.0 * math.pi / 60.0


def rpm_to_rad_s(rpm):
    return np.asarray(rpm, dtype=float) * RAD_S_PER_RPM


def rad_s_to_rpm(rad_s):
    return np.asarray(rad_s, dtype=float) / RAD_S_PER_RPM


def kv_rpm_per_v_to_ke_v_s_rad(kv_rpm_per_v: float) -> float:
    """Motor velocity constant Kv [rpm/V] -> back-EMF constant Ke [V s/rad] (= Kt in N m/A, SI)."""
    if kv_rpm_per_v <= 0:
        raise ValueError("kv_rpm_per_v must be > 0")
    return 1.0 / (kv_rpm_per_v * RAD_S_PER_RPM)


def mah_to_ah(mah):
    return np.asarray(mah, dtype=float) / 1000.0


def ah_to_mah(ah):
    return np.asarray(ah, dtype=float) * 1000.0


def wh_to_j(wh):
    return np.asarray(wh, dtype=float) * J_PER_WH


def j_to_wh(j):
    return np.asarray(j, dtype=float) / J_PER_WH


def deg_to_rad(deg):
    return np.deg2rad(deg)


def rad_to_deg(rad):
    return np.rad2deg(rad)


def cdeg_to_deg(cdeg):
    """MAVLink centi-degrees -> degrees."""
    return np.asarray(cdeg, dtype=float) / 100.0


def mv_to_v(mv):
    return np.asarray(mv, dtype=float) / 1000.0


def ca_to_a(ca):
    """MAVLink centi-amperes (10 mA units) -> amperes."""
    return np.asarray(ca, dtype=float) / 100.0


def degE7_to_deg(v):
    return np.asarray(v, dtype=float) * 1e-7


def hj_to_wh(hj):
    """MAVLink BATTERY_STATUS energy_consumed is in hJ (100 J units) -> Wh."""
    return np.asarray(hj, dtype=float) * 100.0 / J_PER_WH


def wh_to_hj(wh):
    return np.asarray(wh, dtype=float) * J_PER_WH / 100.0


def v_to_mv(v):
    return np.asarray(v, dtype=float) * 1000.0


def a_to_ca(a):
    """Amperes -> MAVLink centi-amperes (10 mA units)."""
    return np.asarray(a, dtype=float) * 100.0


def v_to_cv(v):
    """Volts -> centi-volts (ESC_TELEMETRY voltage units)."""
    return np.asarray(v, dtype=float) * 100.0


def cv_to_v(cv):
    return np.asarray(cv, dtype=float) / 100.0


def deg_to_degE7(deg):
    return np.asarray(deg, dtype=float) * 1e7


def m_to_mm(m):
    return np.asarray(m, dtype=float) * 1000.0


def mm_to_m(mm):
    return np.asarray(mm, dtype=float) / 1000.0


def m_s_to_cm_s(v):
    return np.asarray(v, dtype=float) * 100.0


def cm_s_to_m_s(v):
    return np.asarray(v, dtype=float) / 100.0


def mg_to_m_s2(mg):
    """Accelerometer milli-g -> m/s^2."""
    return np.asarray(mg, dtype=float) * STANDARD_GRAVITY_M_S2 / 1000.0
