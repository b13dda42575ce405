"""The block solver carrying the pack's temperature and R0(SoC, T) along the flight (endurance.PackThermal,
docs/physics.md §5.2, §5.3, §6), against the simulator's own physics stepped finely: ``battery.step`` at the
temperature of ``battery.pack_temperature_step_c`` heated by ``battery.pack_heat_w``.

The pack: the shipped f450 (4S 1.5 Ah LiPo, R0 30 mOhm, cutoff 3.5 V/cell) with the resistance doubling from
25 to 0 degC (docs/physics.md §5.2: k = ln 2 / (1/273.15 - 1/298.15)), a heat capacity of 1 J/(g K) for its
~0.2 kg of cells (Maleki et al., J. Electrochem. Soc. 146, 947 (1999)) and a loss to the air of 0.3 W/K.
"""
import dataclasses
import math

import numpy as np
import pytest

from powersvc.core import battery as bat
from powersvc.core import endurance as en
from powersvc.core.profile import load_profile

DOUBLING_25_TO_0_K = math.log(2.0) / (1.0 / 273.15 - 1.0 / 298.15)
COLD_C = -10.0


@pytest.fixture(scope="module")
def pack():
    b = load_profile("f450").battery
    return dataclasses.replace(b, r0_arrhenius_k=DOUBLING_25_TO_0_K, r0_low_soc_gain=1.0, thermal_mass_j_k=200.0,
                               thermal_conductance_w_k=0.3)


def _reference_s(pack, power_w: float, t0_c: float, dt_s: float = 0.05) -> tuple[float, float]:
    """Time to the loaded cutoff and the pack's temperature then: the simulator's physics, stepped finely."""
    st, t_c, t = bat.initial_state(pack, 1.0), t0_c, 0.0
    while t < 4 * 3600:
        new, i, v, ok = bat.step(pack, st, power_w, dt_s, temperature_c=t_c)
        if not ok or v <= pack.cutoff_voltage_v:
            return t, t_c
        t_c = bat.pack_temperature_step_c(pack, t_c, COLD_C, float(bat.pack_heat_w(i, bat.ocv_v(pack, st.soc), v)), dt_s)
        st, t = new, t + dt_s
    return math.nan, t_c


def _solve(pack, powers_w, thermal, dt_s=20.0):
    """The predictor's solver (trapezoid, grown blocks) for members at ``powers_w``, the members' R0 where
    ``thermal`` gives it (or the reference R0 at the cold start without)."""
    n = len(powers_w)
    at = (thermal.r0_soc, thermal.r0_temperature_c) if thermal is not None else (1.0, COLD_C)
    flat = dataclasses.replace(pack, r0_ohm=float(bat.r0_ohm_at(pack, *at)), r0_arrhenius_k=0.0, r0_low_soc_gain=0.0)
    opts = en.BlockOptions(scheme="trapezoid", block_steps=30, block_growth=4.0, current_rtol=1e-6)
    demand = en.PiecewiseDemand.of(np.zeros((n, 0)), np.asarray(powers_w, dtype=float)[:, None])
    return en.solve_piecewise(flat, demand, dt_s, state=bat.initial_state(flat, np.ones(n)), options=opts,
                              thermal=thermal)


def test_a_cold_pack_warming_in_flight_reaches_the_cutoff_when_the_simulator_says(pack):
    powers = [150.0, 200.0, 250.0]
    th = en.PackThermal(temperature_c=COLD_C, ambient_c=COLD_C, pack=pack, r0_soc=0.3, r0_temperature_c=COLD_C)
    carried = _solve(pack, powers, th)
    cold = _solve(pack, powers, None)
    for k, p in enumerate(powers):
        t_ref, temp_ref = _reference_s(pack, p, COLD_C)
        assert carried.time_s[k] == pytest.approx(t_ref, rel=0.005), p
        # Held at the cold start's resistance the same pack ends far earlier: what carrying the temperature mends.
        assert cold.time_s[k] < t_ref - 0.03 * t_ref
        assert temp_ref > COLD_C + 3.0


def test_an_isothermal_pack_at_its_resistance_point_is_the_constant_resistance_run(pack):
    iso = dataclasses.replace(pack, thermal_mass_j_k=math.inf, r0_low_soc_gain=0.0)
    th = en.PackThermal(temperature_c=COLD_C, ambient_c=COLD_C, pack=iso, r0_soc=0.3, r0_temperature_c=COLD_C)
    carried = _solve(iso, [150.0, 250.0], th)
    plain = _solve(iso, [150.0, 250.0], None)
    np.testing.assert_allclose(carried.time_s, plain.time_s, rtol=1e-9)


def test_thermal_step_coefficients_are_the_simulators_step(pack):
    for dt in (0.02, 1.0, 60.0):
        d, g = bat.pack_temperature_coefficients(pack, dt)
        assert COLD_C + d * (5.0 - COLD_C) + g * 12.0 == pytest.approx(bat.pack_temperature_step_c(pack, 5.0, COLD_C, 12.0, dt))
    assert bat.pack_temperature_coefficients(dataclasses.replace(pack, thermal_mass_j_k=math.inf), 1.0) == (1.0, 0.0)
    adiabatic = dataclasses.replace(pack, thermal_conductance_w_k=0.0)
    assert bat.pack_temperature_coefficients(adiabatic, 2.0) == (1.0, 2.0 / 200.0)
    with pytest.raises(ValueError):
        en.PackThermal(temperature_c=math.nan, ambient_c=0.0, pack=pack, r0_soc=0.3, r0_temperature_c=0.0)
