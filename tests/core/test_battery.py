"""Battery equivalent circuit (the endurance solvers: test_endurance.py)."""
import dataclasses
import math

import numpy as np
import pytest

from powersvc.core import battery as bat
from powersvc.core.profile import OCV_TABLES_V_PER_CELL, load_profile


@pytest.fixture(scope="module")
def f450():
    return load_profile("f450")


@pytest.fixture(scope="module")
def pack(f450):
    return f450.battery


def test_ocv_endpoints_match_table(pack):
    soc_t, v_cell = OCV_TABLES_V_PER_CELL["lipo"]
    # 4S LiPo: 4 x 4.20 V full, 4 x 3.27 V empty (table ends), held beyond.
    assert bat.ocv_v(pack, 1.0) == pytest.approx(4 * 4.20)
    assert bat.ocv_v(pack, 0.0) == pytest.approx(4 * 3.27)
    assert bat.ocv_v(pack, 1.2) == pytest.approx(16.8)
    assert bat.ocv_v(pack, -0.1) == pytest.approx(13.08)
    # Interior point halfway between the 0.5 (3.82) and 0.6 (3.87) breakpoints.
    assert bat.ocv_v(pack, 0.55) == pytest.approx(4 * 3.845)
    soc, v = pack.ocv_table
    np.testing.assert_allclose(bat.ocv_v(pack, soc), v)


def test_ocv_slope(pack):
    # Segment 0.9..1.0 of the LiPo table: (4.20 - 4.08) / 0.1 V per cell.
    assert bat.docv_dsoc_v(pack, 0.95) == pytest.approx(4 * 1.2)
    assert bat.docv_dsoc_v(pack, 0.02) == pytest.approx(4 * (3.61 - 3.27) / 0.05)
    # Away from breakpoints (where the one-sided slopes differ).
    s = np.array([0.013, 0.07, 0.15, 0.26, 0.33, 0.47, 0.52, 0.68, 0.71, 0.85, 0.93, 0.99])
    h = 1e-6
    num = (bat.ocv_v(pack, s + h) - bat.ocv_v(pack, s - h)) / (2 * h)
    np.testing.assert_allclose(bat.docv_dsoc_v(pack, s), num, rtol=1e-5)


def test_solve_current_power_balance():
    e = np.array([16.8, 15.0, 12.0])
    vrc = np.array([0.0, 0.3, 0.1])
    r0 = 0.03
    p = np.array([137.46, 400.0, 50.0])
    i, v, ok = bat.solve_current(e, vrc, r0, p)
    assert ok.all()
    np.testing.assert_allclose(v * i, p, rtol=1e-12)
    np.testing.assert_allclose(v, e - vrc - r0 * i, rtol=1e-12)
    # Hand value: E = 16.8, R0 = 0.03, P = 137.46: I = (16.8 - sqrt(16.8^2 - 4*0.03*137.46)) / 0.06
    assert i[0] == pytest.approx((16.8 - math.sqrt(16.8**2 - 4 * 0.03 * 137.46)) / 0.06, rel=1e-12)
    # Sag under load.
    assert (v < e - vrc).all()


def test_solve_current_r0_zero_limit():
    i, v, ok = bat.solve_current(14.8, 0.0, 0.0, 100.0)
    assert ok and i == pytest.approx(100.0 / 14.8) and v == pytest.approx(14.8)
    i_small, _, _ = bat.solve_current(14.8, 0.0, 1e-9, 100.0)
    assert i_small == pytest.approx(100.0 / 14.8, rel=1e-6)


def test_solve_current_infeasible_flagged():
    e, r0 = 16.8, 0.03
    p_max = e * e / (4 * r0)  # 2352 W
    i, v, ok = bat.solve_current(e, 0.0, r0, [0.99 * p_max, 1.01 * p_max, 10 * p_max])
    assert ok.tolist() == [True, False, False]
    # Max-power point for the infeasible ones.
    np.testing.assert_allclose(i[1:], e / (2 * r0))
    np.testing.assert_allclose(v[1:], e / 2)


def test_solve_current_nan_is_unknown_not_infeasible():
    i, v, ok = bat.solve_current(16.8, 0.0, 0.03, np.nan)
    assert np.isnan(i) and np.isnan(v) and ok


def test_rc_step_exact_vs_analytic(pack):
    st = bat.initial_state(pack)
    current, dt = 10.0, 7.0
    tau = pack.rc_r1_ohm * pack.rc_c1_f
    # One big step equals many small ones and the analytic exponential (I held constant).
    one, _ = bat.step_current(pack, st, current, dt)
    many = st
    for _ in range(700):
        many, _ = bat.step_current(pack, many, current, dt / 700)
    analytic = pack.rc_r1_ohm * current * (1 - math.exp(-dt / tau))
    assert one.v_rc_v == pytest.approx(analytic, rel=1e-12)
    assert many.v_rc_v == pytest.approx(analytic, rel=1e-9)
    # Relaxation with no current: V_rc decays by exp(-dt/tau).
    rest, _ = bat.step_current(pack, one, 0.0, 20.0)
    assert rest.v_rc_v == pytest.approx(analytic * math.exp(-20.0 / tau), rel=1e-12)


def test_coulomb_and_energy_counting(pack, f450):
    rng = np.random.default_rng(1)
    st = bat.initial_state(pack)
    dt = 0.2
    powers = rng.uniform(50, 300, size=500)
    q_int = e_int = 0.0
    for p in powers:
        st_new, i, v, ok = bat.step(pack, st, p, dt, effects=f450.effects)
        assert ok
        q_int += i * dt / 3600.0
        e_int += v * i * dt / 3600.0
        # Energy at terminals is the demanded power when feasible.
        assert v * i == pytest.approx(p, rel=1e-10)
        st = st_new
    assert st.consumed_ah == pytest.approx(q_int, rel=1e-12)
    assert st.consumed_wh == pytest.approx(e_int, rel=1e-12)
    assert st.consumed_wh == pytest.approx(powers.sum() * dt / 3600.0, rel=1e-10)
    assert st.soc == pytest.approx(1.0 - q_int / pack.capacity_ah, rel=1e-12)


def test_sag_under_load(pack):
    st = bat.initial_state(pack, soc=0.6)
    ocv = bat.ocv_v(pack, 0.6)
    v = bat.terminal_voltage_v(pack, st, 20.0)
    assert v < ocv
    assert v == pytest.approx(ocv - 20.0 * pack.r0_ohm)
    st2, v_start = bat.step_current(pack, st, 20.0, 30.0)
    # Polarisation builds up: lower voltage later at the same current.
    assert bat.terminal_voltage_v(pack, st2, 20.0) < v_start


def test_effects_switch_resistance(f450, pack):
    st = bat.initial_state(pack, soc=0.5)
    off = f450.with_effects(enabled=[e for e in f450.effects.enabled if e != "battery_resistance"]).effects
    assert bat.terminal_voltage_v(pack, st, 30.0, effects=off) == pytest.approx(bat.ocv_v(pack, 0.5))
    doubled = f450.with_effects(battery_resistance={"r0_scale": 2.0}).effects
    assert bat.terminal_voltage_v(pack, st, 30.0, effects=doubled) == pytest.approx(bat.ocv_v(pack, 0.5) - 60.0 * pack.r0_ohm)
    st2, _, _, _ = bat.step(pack, st, 200.0, 10.0, effects=off)
    assert st2.v_rc_v == 0.0


def test_cutoff_reserve_remaining(pack):
    assert bat.cutoff_reached(pack, 13.9) and bat.cutoff_reached(pack, 14.0) and not bat.cutoff_reached(pack, 14.1)
    assert not bat.cutoff_reached(pack, np.nan)
    with_res = dataclasses.replace(pack, reserve_ah=0.3)
    st = bat.initial_state(with_res, soc=0.2)   # 0.3 Ah left = reserve
    assert bat.reserve_reached(with_res, st)
    assert bat.remaining_fraction(with_res, st) == pytest.approx(0.0)
    st = bat.initial_state(with_res, soc=0.6)   # 0.9 Ah left, 0.6 Ah above the reserve of 1.2 usable
    assert not bat.reserve_reached(with_res, st)
    assert bat.remaining_fraction(with_res, st) == pytest.approx(0.5)


def test_vectorised_batch_equals_loop(pack, f450):
    r0 = np.array([0.01, 0.03, 0.08])
    soc = np.array([1.0, 0.7, 0.4])
    p = np.array([100.0, 250.0, 600.0])
    batch = dataclasses.replace(pack, r0_ohm=r0)
    st = bat.initial_state(batch, soc=soc)
    for _ in range(20):
        st, i, v, ok = bat.step(batch, st, p, 1.0, effects=f450.effects)
    for k in range(3):
        pk = dataclasses.replace(pack, r0_ohm=float(r0[k]))
        s = bat.initial_state(pk, soc=float(soc[k]))
        for _ in range(20):
            s, ik, vk, okk = bat.step(pk, s, float(p[k]), 1.0, effects=f450.effects)
        assert st.soc[k] == pytest.approx(s.soc, rel=1e-13)
        assert st.v_rc_v[k] == pytest.approx(s.v_rc_v, rel=1e-13)
        assert v[k] == pytest.approx(vk, rel=1e-13)


# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("effects_on", [True, False])
def test_float_path_equals_the_array_path(effects_on):
    """One pack on floats (the simulator's 50 Hz step) gives what the array path gives, including
    NaN demand, an infeasible demand, an empty pack and the ideal source (resistance effect off)."""
    prof = load_profile("f450")
    b = prof.battery
    eff = prof.effects if effects_on else \
        prof.with_effects(enabled=[e for e in prof.effects.enabled if e != "battery_resistance"]).effects
    rng = np.random.default_rng(7)
    cases = [(float(rng.uniform(0, 1)), float(rng.uniform(0, 0.4)), float(rng.uniform(20, 400))) for _ in range(40)]
    cases += [(0.5, 0.1, math.nan), (0.5, 0.1, 1e5), (0.0, 0.0, 100.0), (1.0, 0.0, 0.0), (-0.05, 0.0, 50.0)]
    for soc, vrc, p in cases:
        st = bat.BatteryState(soc, vrc, 0.1, 1.2)
        arr = bat.BatteryState(np.array([soc]), np.array([vrc]), np.array([0.1]), np.array([1.2]))
        got = bat.step(b, st, p, 0.02, effects=eff)
        ref = bat.step(b, arr, np.array([p]), 0.02, effects=eff)
        for f in ("soc", "v_rc_v", "consumed_ah", "consumed_wh"):
            np.testing.assert_allclose(float(getattr(got[0], f)), getattr(ref[0], f)[0], rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose([float(got[1]), float(got[2])], [ref[1][0], ref[2][0]], rtol=1e-13, atol=1e-15)
        assert bool(got[3]) == bool(ref[3][0])
        np.testing.assert_allclose(float(bat.ocv_v(b, soc)), bat.ocv_v(b, np.array([soc]))[0], rtol=1e-15)
        np.testing.assert_allclose(float(bat.remaining_fraction(b, st)), bat.remaining_fraction(b, arr)[0], rtol=1e-15)
    assert math.isnan(float(bat.ocv_v(b, math.nan)))


def test_ocv_of_int_and_list_inputs_equals_float(pack):
    """ocv_v no longer converts its input: ints, lists, tuples and int cell counts give the float result."""
    ref = bat.ocv_v(pack, np.array([0.0, 1.0]))
    for soc in (np.array([0, 1]), [0, 1], (0, 1), np.array([0.0, 1.0], dtype=np.float32)):
        np.testing.assert_allclose(bat.ocv_v(pack, soc), ref, rtol=1e-7)
    assert float(bat.ocv_v(pack, 1)) == pytest.approx(float(ref[1]))
    for cells in (np.int64(pack.cells_series), np.array([pack.cells_series, pack.cells_series])):
        np.testing.assert_allclose(bat.ocv_v(dataclasses.replace(pack, cells_series=cells), np.array([0.0, 1.0])), ref)
