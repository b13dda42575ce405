"""Unit conversions used across the project (one place, each tested).

Names carry their units; these helpers are the only place a conversion factor lives.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "STANDARD_GRAVITY_M_S2", "S_PER_H", "J_PER_WH", "RAD_S_PER_RPM", "rpm_to_rad_s", "rad_s_to_rpm",
    "kv_rpm_per_v_to_ke_v_s_rad", "mah_to_ah", "ah_to_mah", "wh_to_j", "j_to_wh", "deg_to_rad", "rad_to_deg",
    "cdeg_to_deg", "mv_to_v", "ca_to_a", "degE7_to_deg", "hj_to_wh", "wh_to_hj", "v_to_mv", "a_to_ca",
    "v_to_cv", "cv_to_v", "deg_to_degE7", "m_to_mm", "mm_to_m", "m_s_to_cm_s", "cm_s_to_m_s", "mg_to_m_s2",
    "cm_to_m", "mrad_to_rad", "ms_to_s", "us_to_s", "s_to_us", "percent_to_fraction", "PWM_MIN_US",
    "PWM_MAX_US", "pwm_us_to_unit", "unit_to_pwm_us",
]

#: Standard gravity, m/s^2 (ISO 80000-3 / CGPM 1901).
STANDARD_GRAVITY_M_S2 = 9.80665
#: Seconds per hour.
S_PER_H = 3600.0
#: Joules per watt-hour.
J_PER_WH = 3600.0
RAD_S_PER_RPM = 2.0 * math.pi / 60.0


def _arr(x):
    """Numbers and arrays pass through (scalars stay Python floats on hot decode paths);
    sequences become float arrays."""
    if isinstance(x, (float, int, np.ndarray, np.generic)) and not isinstance(x, bool):
        return x
    return _arr(x)


def rpm_to_rad_s(rpm):
    return _arr(rpm) * RAD_S_PER_RPM


def rad_s_to_rpm(rad_s):
    return _arr(rad_s) / RAD_S_PER_RPM


def kv_rpm_per_v_to_ke_v_s_rad(kv_rpm_per_v: float) -> float:
    """Motor velocity constant Kv [rpm/V] -> back-EMF constant Ke [V s/rad] (= Kt in N m/A, SI)."""
    if kv_rpm_per_v <= 0:
        raise ValueError("kv_rpm_per_v must be > 0")
    return 1.0 / (kv_rpm_per_v * RAD_S_PER_RPM)


def mah_to_ah(mah):
    return _arr(mah) / 1000.0


def ah_to_mah(ah):
    return _arr(ah) * 1000.0


def wh_to_j(wh):
    return _arr(wh) * J_PER_WH


def j_to_wh(j):
    return _arr(j) / J_PER_WH


def deg_to_rad(deg):
    return np.deg2rad(deg)


def rad_to_deg(rad):
    return np.rad2deg(rad)


def cdeg_to_deg(cdeg):
    """MAVLink centi-degrees -> degrees."""
    return _arr(cdeg) / 100.0


def mv_to_v(mv):
    return _arr(mv) / 1000.0


def ca_to_a(ca):
    """MAVLink centi-amperes (10 mA units) -> amperes."""
    return _arr(ca) / 100.0


def degE7_to_deg(v):
    return _arr(v) * 1e-7


def hj_to_wh(hj):
    """MAVLink BATTERY_STATUS energy_consumed is in hJ (100 J units) -> Wh."""
    return _arr(hj) * 100.0 / J_PER_WH


def wh_to_hj(wh):
    return _arr(wh) * J_PER_WH / 100.0


def v_to_mv(v):
    return _arr(v) * 1000.0


def a_to_ca(a):
    """Amperes -> MAVLink centi-amperes (10 mA units)."""
    return _arr(a) * 100.0


def v_to_cv(v):
    """Volts -> centi-volts (ESC_TELEMETRY voltage units)."""
    return _arr(v) * 100.0


def cv_to_v(cv):
    return _arr(cv) / 100.0


def deg_to_degE7(deg):
    return _arr(deg) * 1e7


def m_to_mm(m):
    return _arr(m) * 1000.0


def mm_to_m(mm):
    return _arr(mm) / 1000.0


def m_s_to_cm_s(v):
    return _arr(v) * 100.0


def cm_s_to_m_s(v):
    return _arr(v) / 100.0


def mg_to_m_s2(mg):
    """Accelerometer milli-g -> m/s^2."""
    return _arr(mg) * STANDARD_GRAVITY_M_S2 / 1000.0


def cm_to_m(cm):
    return _arr(cm) / 100.0


def mrad_to_rad(mrad):
    return _arr(mrad) / 1000.0


def ms_to_s(ms):
    return _arr(ms) / 1000.0


def us_to_s(us):
    return _arr(us) / 1e6


def s_to_us(s):
    return _arr(s) * 1e6


def percent_to_fraction(pct):
    return _arr(pct) / 100.0


#: RC/servo PWM range used by PX4 and ArduPilot for motor outputs (PWM_MAIN_MIN/MAX defaults), us.
PWM_MIN_US = 1000.0
PWM_MAX_US = 2000.0


def pwm_us_to_unit(pwm_us, pwm_min_us: float = PWM_MIN_US, pwm_max_us: float = PWM_MAX_US):
    """Motor PWM pulse width -> normalised output, clipped to 0..1 (outputs beyond the
    configured range are saturated, not more than full or less than idle)."""
    x = (_arr(pwm_us) - pwm_min_us) / (pwm_max_us - pwm_min_us)
    return min(1.0, max(0.0, x)) if isinstance(x, float) else np.clip(x, 0.0, 1.0)


def unit_to_pwm_us(u):
    return PWM_MIN_US + _arr(u) * (PWM_MAX_US - PWM_MIN_US)
