"""Simulator physics: hover equilibrium against the core power model, energy bookkeeping, the U-shaped
power curve, battery sag, a depleted battery, the 8-rotor profile, wind, ground contact, gusts.

Reference values come from powersvc.core (rotor_model.maneuver_power on rotor_model.steady_state): the
simulator must reproduce the core's steady-state power from its own integrated rotor speeds.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from powersvc.core import battery as bat
from powersvc.core import rotor_model as rm
from powersvc.core.profile import load_profile
from sim.api import FlightMode, LandedState
from sim.control import Controller, Setpoint
from sim.dynamics import Dynamics
from sim.truth import TruthRecorder
from sim.vehicle import Environment, SimVehicle
from sim.wind import Wind

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def fly_to_hover(v: SimVehicle, alt_m: float, settle_s: float = 12.0) -> None:
    assert v.arm().name == "ACCEPTED"
    assert v.takeoff(alt_m).name == "ACCEPTED"
    t_end = v.t_s + alt_m / 1.0 + 8.0
    while v.snapshot().mode != FlightMode.HOLD and v.t_s < t_end:
        v.step(0.1)
    assert v.snapshot().mode == FlightMode.HOLD, "takeoff did not complete"
    v.step(settle_s)


def average_power(v: SimVehicle, seconds: float, dt: float = 0.02) -> float:
    vals = []
    for _ in range(int(seconds / dt)):
        v.step(dt)
        vals.append(v.dyn.power_total_w)
    return float(np.mean(vals))


@pytest.fixture(scope="module")
def hovering():
    v = SimVehicle("generic-1500", seed=0)
    fly_to_hover(v, 10.0)
    return v


def test_hover_power_matches_core_steady_state(hovering):
    v = hovering
    p_sim = average_power(v, 5.0)
    alt = v.home[2] - v.dyn.pos[2]
    ref = rm.maneuver_power(v.profile, rm.steady_state(v.profile, alt_amsl_m=alt, height_agl_m=-v.dyn.pos[2]))
    p_ref = float(ref.total_power_w)
    assert p_sim == pytest.approx(p_ref, rel=0.01)
    # And it is not trivially the avionics load: the rotors draw > 100 W on this 1.5 kg quad.
    assert p_sim > 100.0
    # Per-rotor thrust carries the weight (hover thrust = m g / n, seed 001 / docs/reference.md §4).
    w = v.profile.total_mass_kg * v.profile.airframe.g_m_s2 / v.profile.n_rotors
    np.testing.assert_allclose(v.dyn.thrust, w, rtol=0.02)


def test_battery_sags_under_load(hovering):
    b = hovering.snapshot().battery
    assert b.voltage_v < b.ocv_v - 0.1
    # V = OCV - V_rc - R0 I (battery_resistance effect), the terminal voltage of the equivalent circuit.
    expect = float(bat.terminal_voltage_v(hovering.profile.battery, hovering.dyn.battery, b.current_a,
                                          effects=hovering.profile.effects))
    assert b.voltage_v == pytest.approx(expect, abs=0.05)
    assert b.v_rc_v > 0


def test_effect_contributions_sum_to_total(hovering):
    s = hovering.snapshot()
    eff = s.effect_power_w
    assert {"induced", "blade_profile", "motor_copper_loss", "avionics_load"} <= set(eff)
    assert sum(eff.values()) == pytest.approx(hovering.dyn.power_total_w, rel=1e-9)
    assert eff["induced"] > eff["blade_profile"] > 0


def test_energy_bookkeeping_matches_power_integral():
    v = SimVehicle("generic-1500", seed=4)
    rec = TruthRecorder(v, rate_hz=1.0 / (v.dyn.power_every * v.dyn.dt_s))  # one sample per power block
    v.arm()
    v.takeoff(5.0)
    for _ in range(int(30.0 / 0.02)):
        v.step(0.02)
        rec.maybe_record(v.t_s)
    a = rec.arrays()
    # The block-mean power held over each block: rectangle rule over the samples is the exact integral.
    dt = np.diff(a["t_s"])
    e_wh = float(np.sum(a["power_total_w"][1:] * dt)) / 3600.0
    consumed = v.snapshot().battery.consumed_wh
    assert consumed > 0.5
    assert consumed == pytest.approx(e_wh, rel=0.005)
    assert consumed == pytest.approx(v.dyn.energy_integral_wh, rel=0.005)


def test_power_vs_forward_speed_is_u_shaped():
    v = SimVehicle("generic-1500", seed=5, params={"MPC_XY_VEL_MAX": 16.0})
    fly_to_hover(v, 20.0, settle_s=3.0)
    speeds = [0.0, 4.0, 8.0, 12.0, 16.0]
    powers = []
    for sp in speeds:
        samples = []
        for i in range(int(12.0 / 0.02)):
            v.offboard_setpoint(vel_ned_m_s=(sp, 0.0, 0.0))
            if i == 0:
                assert v.set_offboard(True).name == "ACCEPTED"
            v.step(0.02)
            if i * 0.02 >= 7.0:  # steady part of the leg
                samples.append(v.dyn.power_total_w)
        assert v.snapshot().vel_ned_m_s[0] == pytest.approx(sp, abs=0.5)
        powers.append(float(np.mean(samples)))
    p = np.array(powers)
    i_min = int(np.argmin(p))
    assert 0 < i_min < len(p) - 1, f"minimum at an end: {dict(zip(speeds, p.round(1)))}"
    assert p[0] > p[i_min] * 1.03 and p[-1] > p[i_min] * 1.03
    # The same ordering as the core model in steady flight at those speeds.
    ref = rm.maneuver_power(v.profile, rm.steady_state(v.profile, np.array(speeds), alt_amsl_m=v.home[2] + 20))
    assert int(np.argmin(ref.total_power_w)) == i_min


def test_depleted_battery_cannot_hold_the_vehicle():
    prof = load_profile("generic-1500").replace("battery", r0_ohm=0.4)
    d = Dynamics(prof, initial_soc=0.0)
    d.place((0.0, 0.0, -20.0))
    d.set_hover_state()
    c = Controller(prof, d.rho)
    sp = Setpoint(pos_n=0.0, pos_e=0.0, pos_d=-20.0, yaw_rad=0.0)
    for i in range(int(6.0 / d.dt_s)):
        if i % 8 == 0:
            c.update_position(8 * d.dt_s, sp, d.pos, d.vel, d.acc, d.q)
        cmd = c.update_attitude_rate(d.dt_s, d.q, d.w, d.R)
        d.step(cmd)
    # The controller asks for hover speed but the terminal voltage caps the rotors: it comes down.
    assert d.pos[2] > -15.0
    assert d.cutoff_time_s is not None
    assert float(np.max(d.omega_cap)) < float(rm.omega_from_thrust(prof, np.array([prof.total_mass_kg * 9.80665 / 4]), d.rho)[0])


@pytest.mark.parametrize("name", ["generic-1500", "f450", "zeng-default", "dji-air2", "dragonfly-octo"])
def test_every_shipped_profile_flies(name):
    v = SimVehicle(name, seed=6)
    fly_to_hover(v, 5.0, settle_s=4.0)
    s = v.snapshot()
    assert s.landed_state == LandedState.IN_AIR
    assert -s.pos_ned_m[2] == pytest.approx(5.0, abs=0.3)
    assert math.hypot(*s.pos_ned_m[:2]) < 0.3
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (s.q_wxyz[1] ** 2 + s.q_wxyz[2] ** 2)))))
    assert tilt < 2.0
    assert len(s.rotor_speed_rad_s) == v.profile.n_rotors


def test_octocopter_hover_power_and_thrust_split():
    v = SimVehicle("dragonfly-octo", seed=7)
    fly_to_hover(v, 5.0, settle_s=6.0)
    assert v.profile.n_rotors == 8
    p_sim = average_power(v, 3.0)
    ref = float(rm.maneuver_power(v.profile, rm.steady_state(v.profile, alt_amsl_m=v.home[2] + 5)).total_power_w)
    assert p_sim == pytest.approx(ref, rel=0.02)
    w = v.profile.total_mass_kg * v.profile.airframe.g_m_s2 / 8
    np.testing.assert_allclose(v.dyn.thrust, w, rtol=0.05)


def test_wind_makes_the_vehicle_tilt_into_it():
    v = SimVehicle("generic-1500", seed=8, environment=Environment((6.0, 0.0, 0.0)))  # air moving north at 6 m/s
    fly_to_hover(v, 10.0, settle_s=10.0)
    s = v.snapshot()
    R = v.dyn.R
    thrust_dir_north = -R[2]   # world north component of the thrust direction (body -z)
    assert thrust_dir_north < -0.05, "thrust must lean south, against the wind"
    assert math.hypot(*s.pos_ned_m[:2]) < 1.0
    # Without wind the same vehicle hangs level.
    v0 = SimVehicle("generic-1500", seed=8)
    fly_to_hover(v0, 10.0, settle_s=10.0)
    assert abs(v0.dyn.R[2]) < 0.01


def test_on_the_ground_at_rest():
    v = SimVehicle("generic-1500")
    v.step(2.0)
    s = v.snapshot()
    assert s.pos_ned_m == (0.0, 0.0, 0.0)
    assert s.specific_force_frd_m_s2[2] == pytest.approx(-v.profile.airframe.g_m_s2, rel=1e-6)
    assert s.landed_state == LandedState.ON_GROUND and not s.armed
    # Disarmed: only the avionics draw power.
    assert v.dyn.power_total_w == pytest.approx(rm.avionics_power_w(v.profile))


def test_gusts_have_the_requested_sigma_and_are_seeded():
    sig = 1.5
    w1 = Wind((2.0, 0.0, 0.0), sig, tau_s=0.5, rng=np.random.default_rng(3))
    x = np.array([w1.step(0.01) for _ in range(100000)])
    assert np.mean(x[:, 0]) == pytest.approx(2.0, abs=0.15)
    assert np.std(x[:, 0]) == pytest.approx(sig, rel=0.1)
    assert np.std(x[:, 2]) == pytest.approx(sig / 2, rel=0.1)
    w2 = Wind((2.0, 0.0, 0.0), sig, tau_s=0.5, rng=np.random.default_rng(3))
    y = np.array([w2.step(0.01) for _ in range(1000)])
    np.testing.assert_array_equal(x[:1000], y)
    with pytest.raises(ValueError):
        Wind((0.0, math.nan, 0.0))
    with pytest.raises(ValueError):
        Wind((0.0, 0.0, 0.0), -1.0)


def test_step_rejects_bad_time():
    v = SimVehicle("generic-1500")
    for bad in (math.nan, -0.1, math.inf):
        with pytest.raises(ValueError):
            v.step(bad)


def test_swarm_batched_power_equals_per_vehicle():
    from sim.runner import Pacing, Runner

    def make():
        vs = [SimVehicle("generic-1500", sysid=i + 1, seed=i, environment=Environment((2.0, 0.0, 0.0), 0.5))
              for i in range(3)]
        for v in vs:
            v.arm()
            v.takeoff(3.0 + v.sysid)
        return vs

    swarm = make()
    r = Runner(swarm, pacing=Pacing("lockstep"), duration_s=8.0)
    assert r._swarm, "batched path not active"
    assert len({v.dyn.swarm_key for v in swarm}) == 1  # one rotor_power call for the three
    r.run()
    alone = make()
    for v in alone:
        Runner([v], pacing=Pacing("lockstep"), duration_s=8.0).run()
    for a, b in zip(swarm, alone):
        sa, sb = a.snapshot(), b.snapshot()
        assert sa.battery.consumed_wh == pytest.approx(sb.battery.consumed_wh, rel=1e-9)
        np.testing.assert_allclose(sa.pos_ned_m, sb.pos_ned_m, atol=1e-9)
        assert sa.effect_power_w == pytest.approx(sb.effect_power_w, rel=1e-9)
    assert swarm[0].snapshot().battery.consumed_wh != swarm[2].snapshot().battery.consumed_wh
