"""The learned pack's temperature for the forward model (learned_pack.pack_thermal): measured now, the air's the
lowest measured, the profile's thermal coefficients; none where the temperature is unknown or nothing varies."""
import dataclasses
import math

import pytest

from powersvc.core import battery as bat
from powersvc.core.profile import load_profile
from powersvc.estimation.battery_ekf import R0_PRIOR_ARRHENIUS_K, BatteryEKF
from powersvc.estimation.learned_pack import learned_pack, pack_thermal


def _filter(params, temperatures_c):
    """A filter fed a pack at 90 % and 5 A, one sample a second at each temperature."""
    ekf = BatteryEKF(params)
    v = float(bat.ocv_v(params, 0.9)) - params.r0_ohm * 5.0
    for k, t_c in enumerate(temperatures_c):
        ekf.step(float(k), v, 5.0, temperature_c=t_c)
    return ekf


def test_a_pack_with_a_heat_capacity_carries_its_temperature_from_now_towards_the_lowest_measured():
    b = dataclasses.replace(load_profile("f450").battery, thermal_mass_j_k=200.0, thermal_conductance_w_k=0.3)
    ekf = _filter(b, [-5.0, -5.0, -4.0, -3.0])
    assert ekf.temperature_min_c == -5.0 and ekf.temperature_c == -3.0
    th = pack_thermal(ekf, 0.2)
    assert (th.temperature_c, th.ambient_c, th.r0_soc, th.r0_temperature_c) == (-3.0, -5.0, 0.2, -3.0)
    # The filter's shape (the profile gives none: the prior's Arrhenius temperature) and the profile's heat.
    assert th.pack.r0_arrhenius_k == R0_PRIOR_ARRHENIUS_K and th.pack.thermal_mass_j_k == 200.0
    assert th.r0_factor(0.2, -3.0) == pytest.approx(1.0)
    assert th.r0_factor(0.2, 20.0) < 0.6                    # warmer: lower, as the Arrhenius law says
    assert learned_pack(ekf, 100.0).thermal is not None


def test_no_temperature_or_nothing_varying_is_the_constant_resistance():
    b = load_profile("f450").battery                         # isothermal, no rise near empty (the defaults)
    assert pack_thermal(_filter(b, [-5.0, -3.0]), 0.2) is None
    warm = dataclasses.replace(b, thermal_mass_j_k=200.0, thermal_conductance_w_k=0.3)
    assert pack_thermal(_filter(warm, [math.nan, math.nan]), 0.2) is None
