"""Closed-form literature models: reference values of docs/reference.md §2-4, interface, derivation."""
import dataclasses
import math

import numpy as np
import pytest

from powersvc.core import effects as fx
from powersvc.core import literature as lit
from powersvc.core.profile import load_profile, shipped_profile_names

REL = 0.005  # docs/reference.md: reproduce within 0.5 %


@pytest.fixture(scope="module")
def profiles():
    return {n: load_profile(n) for n in shipped_profile_names()}


def test_momentum_f450_hover_seed001(profiles):
    m = lit.get_model(profiles["f450"], "momentum")
    out = m.power(0.0, 0.0)
    # docs/reference.md §4: 4.32 N per rotor, 27.49 W ideal, 34.36 W real per rotor, 137.46 W total.
    assert float(out["total_power_w"]) == pytest.approx(137.46, rel=REL)
    assert float(out["total_power_w"]) / 4 == pytest.approx(34.36, rel=REL)
    assert float(out["total_power_w"]) / 4 * 0.8 == pytest.approx(27.49, rel=REL)


def test_momentum_climb_formula_and_glauert(profiles):
    p = profiles["f450"]
    m = lit.get_model(p, "momentum")
    # Without body drag the thrust is the weight in every direction of flight.
    nodrag = dataclasses.replace(m, drag_area_m2=0.0)
    t = 1.762 * 9.81 / 4
    a = math.pi * 0.119**2
    vh = math.sqrt(t / (2 * 1.2 * a))
    vc = 3.0
    expected = 4 * t * (vc / 2 + math.sqrt((vc / 2) ** 2 + vh**2)) / 0.8
    assert float(nodrag.power(0.0, vc)["total_power_w"]) == pytest.approx(expected, rel=1e-9)
    # With drag (f450 CdA 0.03 m^2), climbing needs more thrust and power.
    assert float(m.power(0.0, vc)["total_power_w"]) > expected
    # Forward flight without drag: Glauert's v_i from effects.induced_velocity_m_s, disc edge-on.
    v = 12.0
    vi = float(fx.induced_velocity_m_s(t, 1.2, a, v, 0.0))
    assert float(nodrag.power(v, 0.0)["total_power_w"]) == pytest.approx(4 * t * vi / 0.8, rel=1e-9)
    # Glauert's equation with the disc edge-on: v_i^2 (V^2 + v_i^2) = v_h^4.
    assert vi**2 * (v**2 + vi**2) == pytest.approx(vh**4, rel=1e-9)


def test_zeng_reference_values(profiles):
    z = lit.get_model(profiles["zeng-default"], "zeng")
    out = z.power(np.array([0.0, 10.0, 25.0]), 0.0)["total_power_w"]
    # docs/reference.md §3 (values from the formula, not the seed's contradicting comments).
    np.testing.assert_allclose(out, [168.49, 126.03, 248.96], rtol=REL)
    v = np.linspace(0.0, 30.0, 3001)
    v_min = v[np.argmin(z.power(v, 0.0)["total_power_w"])]
    assert v_min == pytest.approx(10.2, abs=0.2)


def test_zeng_descent_bounded_below(profiles):
    z = lit.get_model(profiles["zeng-default"], "zeng")
    level = z.power(5.0, 0.0)["total_power_w"]
    # Moderate descent: m g v_z exactly (2 kg, g 9.8).
    assert float(z.power(5.0, -2.0)["total_power_w"]) == pytest.approx(float(level) - 2.0 * 9.8 * 2.0, rel=1e-12)
    # Steep descent: floored at the idle fraction of the level power, never below.
    vz = np.linspace(-30.0, 0.0, 301)
    p = z.power(5.0, vz)["total_power_w"]
    assert np.all(p >= lit.ZENG_IDLE_POWER_FRACTION * level - 1e-9)
    assert float(z.power(5.0, -30.0)["total_power_w"]) == pytest.approx(lit.ZENG_IDLE_POWER_FRACTION * float(level))
    assert lit.ZENG_IDLE_POWER_FRACTION == 0.15


def test_liu_dji_air2_reference_values(profiles):
    liu = lit.get_model(profiles["dji-air2"], "liu")
    out = liu.power(0.0, np.array([0.0, 4.14, -3.02]))["total_power_w"]
    # docs/reference.md §2: hover 145.35 W, ascend 4.14 m/s 186.18 W, descend 3.02 m/s 131.87 W.
    np.testing.assert_allclose(out, [145.35, 186.18, 131.87], rtol=REL)
    # Hover is (c1 + c2) (m g)^1.5 exactly.
    assert float(out[0]) == pytest.approx((1.99 + 9.02) * (0.57 * 9.8) ** 1.5, rel=1e-12)


def test_liu_missing_coefficient_is_a_clear_error(profiles):
    p = profiles["dji-air2"]
    bad = dataclasses.replace(p, literature={"liu": {k: v for k, v in p.literature["liu"].items() if k != "k1"}})
    with pytest.raises(lit.ModelUnavailable, match="k1"):
        lit.get_model(bad, "liu")


def test_unknown_model():
    with pytest.raises(lit.ModelUnavailable, match="unknown model"):
        lit.get_model(load_profile("f450"), "magic")


@pytest.mark.parametrize("name", ["f450", "generic-1500", "zeng-default", "dji-air2", "dragonfly-octo"])
def test_derived_models_reproduce_rotor_hover_shaft_power(profiles, name):
    p = profiles[name]
    rc = lit.derived_rotor_coefficients(p)
    rotor = lit.get_model(p, "rotor").maneuver(0.0, 0.0)
    shaft = float(rotor.rotors.shaft_power_w.sum())
    stripped = dataclasses.replace(p, literature={})
    for mid in ("liu", "zeng", "momentum"):
        hover = float(lit.get_model(stripped, mid).power(0.0, 0.0)["total_power_w"])
        assert hover == pytest.approx(shaft, rel=1e-9), mid
    assert rc.figure_of_merit == pytest.approx(rc.ideal_hover_power_w / shaft, rel=1e-9)


def test_zeng_derived_matches_seed_coefficients(profiles):
    # zeng-default's rotor parameters were chosen to give seed 002's P0, Pi, v0, U_tip.
    p = dataclasses.replace(profiles["zeng-default"], literature={})
    z = lit.get_model(p, "zeng")
    assert z.p0_w == pytest.approx(79.86, rel=0.01)
    assert z.pi_w == pytest.approx(88.63, rel=0.01)
    assert z.u_tip_m_s == pytest.approx(120.0, rel=0.01)
    assert z.v0_m_s == pytest.approx(4.03, rel=0.015)


@pytest.mark.parametrize("mid", lit.MODEL_IDS)
def test_interface_terms_sum_and_broadcast(profiles, mid):
    p = profiles["generic-1500"]
    m = lit.get_model(p, mid)
    assert isinstance(m, lit.LiteratureModel) and m.id == mid
    v = np.array([[0.0], [5.0], [12.0]])
    vz = np.array([-2.0, 0.0, 3.0])
    out = m.power(v, vz)
    assert out["total_power_w"].shape == (3, 3)
    assert set(m.terms) <= set(out)
    np.testing.assert_allclose(sum(out[k] for k in m.terms), out["total_power_w"], rtol=1e-9, atol=1e-9)
    for i in range(3):
        for j in range(3):
            single = m.power(float(v[i, 0]), float(vz[j]))["total_power_w"]
            assert float(single) == pytest.approx(out["total_power_w"][i, j], rel=1e-12)
    if mid == "rotor":
        assert out["rotor_power_w"].shape == (3, 3, 4)
        np.testing.assert_allclose(out["rotor_power_w"].sum(-1) + 5.0, out["total_power_w"])  # + 5 W avionics


def test_toy_profile_momentum_unavailable(profiles):
    # seed-microquad is in toy units (k_F = 1): its derived FoM is not physical.
    with pytest.raises(lit.ModelUnavailable, match="figure of merit"):
        lit.get_model(profiles["seed-microquad"], "momentum")
