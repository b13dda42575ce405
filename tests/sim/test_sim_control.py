"""Flight controller allocation and the commander's PX4-like behaviour (arming, takeoff, mission,
RTL, land + auto-disarm, offboard, battery failsafe, parameters)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from powersvc.core.profile import load_profile, shipped_profile_names
from sim.api import CommandResult, FlightMode, LandedState, MissionItem
from sim.control import RATE_GAIN_TAU_PRODUCT, Controller
from sim.vehicle import SimVehicle

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def run_until(v, cond, timeout_s, dt=0.1):
    t_end = v.t_s + timeout_s
    events = []
    while v.t_s < t_end:
        v.step(dt)
        events += v.pop_events()
        if cond(v.snapshot()):
            return events
    raise AssertionError(f"condition not met within {timeout_s} s (mode {v.snapshot().mode}, pos {v.snapshot().pos_ned_m})")


# ---------------------------------------------------------------------------------------------- allocation
def test_allocation_keeps_collective_and_roll_pitch_over_yaw():
    prof = load_profile("generic-1500")
    c = Controller(prof)
    weight = prof.total_mass_kg * prof.airframe.g_m_s2
    # A small roll moment and an impossible yaw moment.
    t = c.allocate(weight, [0.2, 0.0, 50.0])
    assert np.all(t >= 0) and np.all(t <= c.t_max_each)
    wrench = c.alloc.wrench(t)
    assert wrench[0] == pytest.approx(weight, rel=1e-9)
    assert wrench[1] == pytest.approx(0.2, rel=1e-6)
    assert 0 < wrench[3] < 0.05 * 50.0  # yaw given up (mostly), sign kept
    assert c.saturated
    # Unsaturated: the wrench is reproduced exactly.
    t2 = c.allocate(weight, [0.1, -0.1, 0.01])
    np.testing.assert_allclose(c.alloc.wrench(t2), [weight, 0.1, -0.1, 0.01], rtol=1e-9, atol=1e-12)
    assert not c.saturated


def test_allocation_works_for_eight_rotors():
    prof = load_profile("dragonfly-octo")
    c = Controller(prof)
    weight = prof.total_mass_kg * prof.airframe.g_m_s2
    t = c.allocate(weight, [100.0, -50.0, 5.0])
    assert t.shape == (8,)
    np.testing.assert_allclose(c.alloc.wrench(t), [weight, 100.0, -50.0, 5.0], rtol=1e-9)


@pytest.mark.parametrize("name", [n for n in shipped_profile_names() if n != "seed-microquad"])
def test_rate_gain_respects_rotor_lag(name):
    prof = load_profile(name)
    c = Controller(prof)
    assert c.k_rate * prof.rotor.time_constant_s <= RATE_GAIN_TAU_PRODUCT + 1e-12
    assert 0 < c.yaw_moment_scale <= 1


# ---------------------------------------------------------------------------------------------- commander
def test_arming_rules():
    v = SimVehicle("generic-1500", initial_soc=0.001)
    v.step(1.0)  # let a power block run so the cutoff is known
    assert v.arm() == CommandResult.DENIED
    assert not v.snapshot().armed
    assert any("battery" in t.lower() for _, t in v.pop_events())

    v = SimVehicle("generic-1500")
    assert v.takeoff() == CommandResult.DENIED  # not armed
    assert v.arm() == CommandResult.ACCEPTED
    assert v.snapshot().armed
    assert v.takeoff() == CommandResult.ACCEPTED
    run_until(v, lambda s: s.mode == FlightMode.HOLD, 15)
    s = v.snapshot()
    # MIS_TAKEOFF_ALT default 2.5 m (PX4).
    assert -s.pos_ned_m[2] == pytest.approx(2.5, abs=0.35)
    assert s.landed_state == LandedState.IN_AIR
    assert v.disarm() == CommandResult.DENIED  # in the air
    assert v.snapshot().armed


def test_no_takeoff_after_arming_disarms_after_prflt():
    v = SimVehicle("generic-1500")
    v.arm()
    events = run_until(v, lambda s: not s.armed, 15)
    assert v.t_s == pytest.approx(v.params()["COM_DISARM_PRFLT"], abs=0.2)
    assert any("no takeoff" in t for _, t in events)


def test_land_detects_touchdown_and_auto_disarms_after_two_seconds():
    v = SimVehicle("generic-1500")
    v.arm()
    v.takeoff(3.0)
    run_until(v, lambda s: s.mode == FlightMode.HOLD, 15)
    assert v.land() == CommandResult.ACCEPTED
    events = run_until(v, lambda s: not s.armed, 20, dt=0.02)
    assert v.landing_time_s is not None
    assert v.t_s - v.landing_time_s == pytest.approx(2.0, abs=0.1)  # COM_DISARM_LAND
    texts = [t for _, t in events]
    assert "Landing detected" in texts and "Disarmed by landing" in texts
    s = v.snapshot()
    assert s.landed_state == LandedState.ON_GROUND and s.pos_ned_m[2] == 0.0


def test_mission_items_reached_in_order_with_speed_change_and_skip():
    v = SimVehicle("generic-1500")
    items = [
        MissionItem(0, 22, math.nan, math.nan, 6.0),                       # TAKEOFF here
        MissionItem(1, 16, 15.0, 0.0, 6.0, acceptance_radius_m=1.0),
        MissionItem(2, 178, 0.0, 0.0, 0.0, params=(1.0, 8.0, -1.0, 0.0)),  # DO_CHANGE_SPEED 8 m/s
        MissionItem(3, 16, 15.0, 30.0, 6.0, hold_s=2.0),
        MissionItem(4, 183, 0.0, 0.0, 0.0),                                # DO_SET_SERVO: unsupported
        MissionItem(5, 16, 0.0, 0.0, 6.0),
    ]
    v.set_mission(items)
    assert v.mission() == tuple(items)
    v.arm()
    assert v.start_mission() == CommandResult.ACCEPTED
    reached, vmax, texts = [], 0.0, []
    t_end = v.t_s + 90
    while v.t_s < t_end and v.snapshot().mode == FlightMode.MISSION:
        v.step(0.1)
        s = v.snapshot()
        if s.mission_current == 3:
            vmax = max(vmax, math.hypot(*s.vel_ned_m_s[:2]))
        for sev, t in v.pop_events():
            (reached.append(int(t)) if sev == -1 else texts.append(t))
    assert reached == [0, 1, 2, 3, 5]  # DO_CHANGE_SPEED completes at once; 4 is skipped
    assert v.snapshot().mode == FlightMode.HOLD
    assert vmax == pytest.approx(8.0, abs=0.8)   # the changed speed, not MPC_XY_CRUISE 5
    assert any("unsupported" in t for t in texts)
    assert math.hypot(*v.snapshot().pos_ned_m[:2]) < 2.0


def test_rtl_climbs_returns_lands_and_disarms():
    v = SimVehicle("generic-1500", params={"RTL_RETURN_ALT": 12.0})
    v.arm()
    v.takeoff(5.0)
    run_until(v, lambda s: s.mode == FlightMode.HOLD, 15)
    v.set_mission([MissionItem(0, 16, 25.0, 10.0, 5.0)])
    v.start_mission()
    run_until(v, lambda s: s.mode == FlightMode.HOLD, 40)
    assert v.return_to_launch() == CommandResult.ACCEPTED
    max_alt = 0.0
    t_end = v.t_s + 120
    while v.t_s < t_end and v.snapshot().armed:
        v.step(0.1)
        max_alt = max(max_alt, -v.snapshot().pos_ned_m[2])
    s = v.snapshot()
    assert not s.armed
    assert max_alt == pytest.approx(12.0, abs=0.7)
    assert math.hypot(*s.pos_ned_m[:2]) < 1.0
    assert v.return_to_launch() == CommandResult.DENIED  # on the ground


def test_offboard_needs_setpoints_and_falls_back_to_hold():
    v = SimVehicle("generic-1500")
    v.arm()
    v.takeoff(4.0)
    run_until(v, lambda s: s.mode == FlightMode.HOLD, 15)
    assert v.set_offboard(True) == CommandResult.DENIED  # no setpoint streaming yet
    for _ in range(60):
        v.offboard_setpoint(pos_ned_m=(5.0, 0.0, -4.0))
        v.step(0.05)
        if v.snapshot().mode != FlightMode.OFFBOARD:
            assert v.set_offboard(True) == CommandResult.ACCEPTED
    assert v.snapshot().mode == FlightMode.OFFBOARD
    t_last = v.t_s
    events = run_until(v, lambda s: s.mode == FlightMode.HOLD, 3, dt=0.02)
    # COM_OF_LOSS_T = 0.5 s
    assert v.t_s - t_last == pytest.approx(0.5, abs=0.1)
    assert any("offboard" in t.lower() for _, t in events)
    # Velocity setpoints
    for i in range(100):
        v.offboard_setpoint(vel_ned_m_s=(0.0, 2.0, 0.0))
        if i == 0:
            assert v.set_offboard(True) == CommandResult.ACCEPTED
        v.step(0.05)
    assert v.snapshot().vel_ned_m_s[1] == pytest.approx(2.0, abs=0.3)


def test_battery_failsafe_warns_then_lands_at_critical():
    # Start just above the low threshold; COM_LOW_BAT_ACT = 2 lands at the critical level.
    v = SimVehicle("generic-1500", initial_soc=0.16, params={"COM_LOW_BAT_ACT": 2})
    v.arm()
    v.takeoff(5.0)
    events = run_until(v, lambda s: s.mode == FlightMode.LAND, 200, dt=0.2)
    sev = {t: s for s, t in events if s >= 0}
    low = [t for t in sev if t.startswith("Low battery")]
    crit = [t for t in sev if t.startswith("Critical battery")]
    assert low and sev[low[0]] == 4       # MAV_SEVERITY_WARNING
    assert crit and sev[crit[0]] == 2     # MAV_SEVERITY_CRITICAL
    rem = v.snapshot().battery.remaining
    assert rem <= 0.07 + 0.002
    assert not v.snapshot().battery.cutoff_reached


def test_params_have_px4_names_and_reject_garbage():
    v = SimVehicle("generic-1500")
    p = v.params()
    expect = {"MIS_TAKEOFF_ALT": 2.5, "RTL_RETURN_ALT": 30.0, "MPC_XY_CRUISE": 5.0, "MPC_XY_VEL_MAX": 12.0,
              "MPC_Z_VEL_MAX_UP": 3.0, "MPC_LAND_SPEED": 0.7, "BAT_LOW_THR": 0.15, "BAT_CRIT_THR": 0.07,
              "BAT_EMERGEN_THR": 0.05, "BAT1_N_CELLS": 4.0, "BAT1_CAPACITY": 4000.0, "BAT1_V_EMPTY": 3.5}
    for k, val in expect.items():
        assert p[k] == pytest.approx(val), k
    assert "COM_LOW_BAT_ACT" in p and "BAT1_V_CHARGED" in p
    assert v.set_param("MIS_TAKEOFF_ALT", 4.0) and v.params()["MIS_TAKEOFF_ALT"] == 4.0
    assert not v.set_param("NOT_A_PARAM", 1.0)
    assert not v.set_param("MPC_XY_CRUISE", math.nan)
    assert not v.set_param("COM_LOW_BAT_ACT", 7)
    assert not v.set_param("BAT_LOW_THR", 1.5)
    assert not v.set_param("MPC_XY_CRUISE", "fast")
    with pytest.raises(ValueError):
        SimVehicle("generic-1500", params={"BOGUS": 1.0})
    with pytest.raises(ValueError):
        SimVehicle("generic-1500", sysid=0)


def test_snapshot_fields():
    v = SimVehicle("f450", sysid=7)
    v.arm()
    v.takeoff(3.0)
    run_until(v, lambda s: s.mode == FlightMode.HOLD, 15)
    v.step(4.0)
    s = v.snapshot()
    assert s.sysid == 7 and s.armed
    n = v.profile.n_rotors
    for f in (s.rotor_speed_rad_s, s.motor_current_a, s.motor_voltage_v, s.rotor_power_w, s.motor_output):
        assert len(f) == n and all(math.isfinite(x) for x in f)
    assert all(0 < x < 1 for x in s.motor_output)
    # Hover: the accelerometer reads about -g along body z.
    assert s.specific_force_frd_m_s2[2] == pytest.approx(-v.profile.airframe.g_m_s2, abs=0.3)
    assert sum(s.rotor_power_w) == pytest.approx(v.dyn.power_total_w, rel=0.05)
    assert s.battery.voltage_v * s.battery.current_a == pytest.approx(v.dyn.power_total_w, rel=1e-6)
    assert abs(sum(x * x for x in s.q_wxyz) - 1.0) < 1e-9
    assert s.home_alt_amsl_m == v.home[2]
