"""Profiles: shipped ones load, validation rejects bad ones, allocation round trips, power-curve properties."""
import copy
import math
import tomllib
from importlib import resources

import numpy as np
import pytest

from powersvc.core import literature as lit
from powersvc.core import rotor_model as rm
from powersvc.core.profile import ProfileError, layout_rotors, load_profile, profile_from_dict, shipped_profile_names
from powersvc.core.profile_new import check_profile_text, generate_profile_toml


def _base() -> dict:
    text = resources.files("powersvc.core.profiles").joinpath("f450.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def test_every_shipped_profile_loads():
    names = shipped_profile_names()
    assert {"f450", "dji-air2", "zeng-default", "seed-microquad", "generic-1500", "dragonfly-octo"} <= set(names)
    for n in names:
        p = load_profile(n)
        assert p.name == n
        assert p.n_rotors >= 4
        assert p.airframe.mass_kg > 0
    assert load_profile("dragonfly-octo").n_rotors == 8  # nothing may assume four rotors


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d["airframe"].pop("mass_kg"), "missing field 'mass_kg'"),
        (lambda d: d["battery"].pop("capacity_ah"), "missing field 'capacity_ah'"),
        (lambda d: d.pop("rotor"), r"missing section \[rotor\]"),
        (lambda d: d["airframe"].update(mass_kg=-1.0), "mass_kg: must be > 0"),
        (lambda d: d["airframe"].update(mass_kg="heavy"), "expected a number"),
        (lambda d: d["airframe"].update(mass_kg=float("nan")), "must be finite"),
        (lambda d: d["battery"].update(reserve_ah=2.0), "reserve"),
        (lambda d: d["battery"].update(cutoff_v_per_cell=4.3), "not below the full-charge voltage"),
        (lambda d: d["effects"].update(enabled=d["effects"]["enabled"] + ["warp_drive"]), "unknown effect id 'warp_drive'"),
        (lambda d: d["effects"].update(parasite_drag={"drag_area_m2": -1.0}), "outside"),
        (lambda d: d["geometry"].update(layout="tricopter_y"), "unknown layout 'tricopter_y'"),
        (lambda d: d["rotor"].update(max_speed_rad_s=100.0), "cannot lift"),
        (lambda d: d["motor"].update(ke_v_s_rad=0.01), "exactly one of"),
        (lambda d: d.update(schema_version=99), "schema_version"),
    ],
)
def test_validation_errors(mutate, match):
    d = _base()
    mutate(d)
    with pytest.raises(ProfileError, match=match):
        profile_from_dict(d)


def test_geometry_that_cannot_yaw_is_rejected():
    d = _base()
    rotors = layout_rotors("quad_x", 0.225)
    # All rotors spinning the same way: no yaw moment from differential drag torque.
    d["geometry"] = {"rotors": [{"x_m": r.x_m, "y_m": r.y_m, "direction": "ccw"} for r in rotors]}
    with pytest.raises(ProfileError, match="yaw"):
        profile_from_dict(d)
    # The same positions with alternating spins are fine.
    d["geometry"] = {"rotors": [{"x_m": r.x_m, "y_m": r.y_m, "direction": "ccw" if r.spin > 0 else "cw"} for r in rotors]}
    assert profile_from_dict(d).n_rotors == 4


def test_unknown_profile_and_bad_toml(tmp_path):
    with pytest.raises(ProfileError, match="unknown profile"):
        load_profile("no-such-vehicle")
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe[airframe\nmass_kg = ")
    with pytest.raises(ProfileError, match="not UTF-8"):
        load_profile(bad)
    bad.write_text("[airframe\nmass_kg = ", encoding="utf-8")
    with pytest.raises(ProfileError, match="invalid TOML"):
        load_profile(bad)
    with pytest.raises(ProfileError, match="not found"):
        load_profile(tmp_path / "missing.toml")


def _layout_profile(layout: str):
    d = _base()
    d["geometry"] = {"layout": layout, "arm_m": 0.3}
    return profile_from_dict(d)


@pytest.mark.parametrize("source", ["shipped", "layout"])
def test_allocation_round_trip(source):
    rng = np.random.default_rng(7)
    profs = [load_profile(n) for n in shipped_profile_names()] if source == "shipped" else [
        _layout_profile(lay) for lay in ("quad_x", "quad_plus", "hexa_x", "octo_x")
    ]
    for p in profs:
        alloc = rm.allocation_for(p)
        wrench = rng.normal(size=(20, 4)) * np.array([10.0, 0.5, 0.5, 0.1])
        back = alloc.wrench(alloc.thrusts(wrench))
        np.testing.assert_allclose(back, wrench, rtol=1e-9, atol=1e-12, err_msg=p.name)
        # Hover: equal thrust m g / n on every rotor of these symmetric layouts, no moments.
        hover = alloc.thrusts(np.array([p.airframe.mass_kg * p.airframe.g_m_s2, 0, 0, 0]))
        np.testing.assert_allclose(hover, p.airframe.mass_kg * p.airframe.g_m_s2 / p.n_rotors, rtol=1e-9)
        if p.n_rotors == 4:  # square: thrusts -> wrench -> thrusts is exact as well
            t = rng.uniform(1, 5, size=(5, 4))
            np.testing.assert_allclose(alloc.thrusts(alloc.wrench(t)), t, rtol=1e-9)


# --------------------------------------------------------------------------------------------
def _random_profiles(n: int, seed: int):
    """Seeded random vehicles: generated from a few numbers and shipped ones with other masses."""
    rng = np.random.default_rng(seed)
    out = []
    shipped = [load_profile(x) for x in ("f450", "generic-1500", "zeng-default")]
    for k in range(n):
        if k % 2 == 0:
            rotors = int(rng.choice([4, 6, 8]))
            mass = float(rng.uniform(0.4, 12.0))
            disc_loading = float(rng.uniform(60.0, 250.0))  # N/m^2, small drones to heavy lifters
            radius = math.sqrt(mass * 9.80665 / disc_loading / (rotors * math.pi))
            arm = 1.15 * radius / math.sin(math.pi / rotors)
            text = generate_profile_toml(mass_kg=mass, rotors=rotors, rotor_radius_m=radius, arm_m=arm,
                                         cells=int(rng.integers(3, 13)), capacity_ah=float(rng.uniform(1, 20)))
            out.append(check_profile_text(text))
        else:
            base = shipped[k % 3]
            out.append(base.replace("airframe", mass_kg=base.airframe.mass_kg * float(rng.uniform(0.7, 1.4))))
    return out


def _u_shaped(p: np.ndarray) -> bool:
    d = np.diff(p)
    if not (d[0] < 0 and d[-1] > 0):
        return False
    k = int(np.argmax(d > 0))
    return bool(np.all(d[:k] < 0) and np.all(d[k:] > 0))


def test_power_over_speed_is_u_shaped_and_grows_with_mass():
    speeds = np.arange(0.0, 25.01, 0.5)
    for p in _random_profiles(50, seed=2026):
        assert p.effects.is_on("parasite_drag")
        heavier = p.replace("airframe", mass_kg=p.airframe.mass_kg * 1.15)
        for mid in ("rotor", "zeng", "momentum"):
            curve = lit.get_model(p, mid).power(speeds, 0.0)["total_power_w"]
            assert _u_shaped(curve), (p.name, mid, np.round(curve, 1))
            curve_h = lit.get_model(heavier, mid).power(speeds, 0.0)["total_power_w"]
            assert np.all(curve_h > curve), (p.name, mid)


def test_u_shape_check_rejects_monotone_and_wiggly():
    assert _u_shaped(np.array([3.0, 2.0, 1.0, 2.0, 4.0]))
    assert not _u_shaped(np.array([1.0, 2.0, 3.0]))
    assert not _u_shaped(np.array([3.0, 2.0, 1.0]))
    assert not _u_shaped(np.array([3.0, 2.0, 2.5, 1.0, 4.0]))


def test_profile_new_loads_and_hovers_below_max_speed(tmp_path):
    for kw in (
        dict(mass_kg=1.5, rotors=4, rotor_radius_m=0.127, arm_m=0.225, cells=4, capacity_ah=4.0),
        dict(mass_kg=0.25, rotors=4, rotor_radius_m=0.0381, arm_m=0.07, cells=1, capacity_ah=0.45, name="tiny"),
        dict(mass_kg=25.0, rotors=8, rotor_radius_m=0.38, arm_m=1.1, cells=12, capacity_ah=22.0, chemistry="liion"),
        dict(mass_kg=40.0, rotors=10, rotor_radius_m=0.4, arm_m=1.5, cells=14, capacity_ah=30.0),
    ):
        text = generate_profile_toml(**kw)
        path = tmp_path / "gen.toml"
        path.write_text(text, encoding="utf-8")
        p = load_profile(path)
        assert p.n_rotors == kw["rotors"] and p.airframe.mass_kg == kw["mass_kg"]
        hover = lit.get_model(p, "rotor").maneuver(0.0, 0.0)
        omega = hover.rotors.omega_rad_s
        assert np.all(omega < p.rotor.max_speed_rad_s)
        assert not hover.saturated.any()
        np.testing.assert_allclose(hover.rotors.thrust_n.sum(), kw["mass_kg"] * p.airframe.g_m_s2, rtol=1e-9)
        # Loaded full-throttle speed fits under the pack's nominal voltage.
        assert p.rotor.max_speed_rad_s * p.motor.ke_v_s_rad < p.battery.nominal_voltage_v
        expected_cutoff = 3.0 if kw.get("chemistry") == "liion" else 3.5
        assert p.battery.cutoff_v_per_cell == expected_cutoff
        assert "#" in text  # commented


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(rotors=3), "even number"),
        (dict(rotors=5), "even number"),
        (dict(mass_kg=-1.0), "mass_kg"),
        (dict(capacity_ah=float("nan")), "capacity_ah"),
        (dict(cells=0), "cells"),
        (dict(chemistry="nimh"), "chemistry"),
        (dict(name="bad name!"), "name"),
    ],
)
def test_profile_new_rejects_bad_input(kw, match):
    args = dict(mass_kg=1.5, rotors=4, rotor_radius_m=0.127, arm_m=0.225, cells=4, capacity_ah=4.0)
    args.update(kw)
    with pytest.raises(ProfileError, match=match):
        generate_profile_toml(**args)


def test_profile_show_round_trips(tmp_path):
    from powersvc.cli_power import profile_to_dict, to_toml

    for n in shipped_profile_names():
        p = load_profile(n)
        path = tmp_path / f"{n}.toml"
        path.write_text(to_toml(profile_to_dict(p)), encoding="utf-8")
        q = load_profile(path)
        for section in ("airframe", "rotors", "rotor", "motor", "battery", "effects", "literature", "name"):
            assert getattr(q, section) == getattr(p, section), (n, section)


def test_profile_dict_is_not_shared():
    # Guard for the helpers above: mutating a test copy must not leak into the next test.
    d = _base()
    d2 = copy.deepcopy(d)
    d["airframe"]["mass_kg"] = 99.0
    assert d2["airframe"]["mass_kg"] == 1.762
