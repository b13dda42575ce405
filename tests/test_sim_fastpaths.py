"""The simulator's float hot paths behave like the array code they replaced.

The 400 Hz step, the 200 Hz allocation and the MAVLink face work on Python floats (numpy's per-call cost on
3-vectors and four rotors was most of a tick); these tests pin the behaviour that must not change with it:
lists and arrays give the same step, numpy's NaN rules are kept, the battery figures follow a reset at once,
and streams meant to go out together (20 Hz and 10 Hz) share runner ticks.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from pymavlink import mavutil

from powersvc.core import rotor_model as rm
from sim.dynamics import Dynamics, _nan_max, _nan_min
from sim.mavlink_face import MavlinkFace, NoiseConfig
from sim.vehicle import SimVehicle

from fake_vehicle import FakeVehicle

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def _state(d: Dynamics):
    return (tuple(d.pos), tuple(d.vel), tuple(d.q), tuple(d.w), tuple(d.omega.tolist()), d.voltage_v,
            float(d.battery.soc), d.energy_integral_wh)


def test_step_takes_lists_and_arrays_alike():
    from powersvc.core.profile import load_profile

    prof = load_profile("generic-1500")
    a, b = Dynamics(prof), Dynamics(prof)
    for d in (a, b):
        d.place((0.0, 0.0, -10.0))
        d.set_hover_state()
    rng = np.random.default_rng(2)
    for i in range(100):  # 12 power blocks
        cmd = a.omega * (1.0 + 0.05 * rng.standard_normal(prof.n_rotors))
        a.step(cmd)
        b.step(cmd.tolist())
    assert _state(a) == _state(b)
    # The public per-rotor figures are arrays, and the thrust is the core's for the rotor speeds.
    assert isinstance(a.omega, np.ndarray) and isinstance(a.thrust, np.ndarray) and isinstance(a.omega_cap, np.ndarray)
    np.testing.assert_array_equal(a.thrust, rm.thrust_from_omega(prof, a.omega, a.rho))


def test_nan_helpers_follow_numpy():
    vals = [0.0, -1.0, 2.5, math.nan, math.inf, -math.inf]
    for x in vals:
        for y in vals:
            for ours, ref in ((_nan_min(x, y), np.minimum(x, y)), (_nan_max(x, y), np.maximum(x, y))):
                assert (math.isnan(ours) and np.isnan(ref)) or ours == ref


def test_snapshot_battery_follows_a_reset_at_once():
    v = SimVehicle("generic-1500", seed=1)
    v.arm()
    v.takeoff(5.0)
    v.step(3.0)
    before = v.snapshot().battery
    v.dyn.reset_battery(0.3)
    v.step(0.02)  # the snapshot is rebuilt after a step
    after = v.snapshot().battery
    assert after.soc == pytest.approx(0.3, abs=1e-4) and before.soc > 0.9
    assert after.remaining < before.remaining
    assert v.dyn.remaining_fraction == after.remaining


def test_streams_of_one_grid_share_ticks_and_keep_their_rates():
    client = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190,
                                        dialect="ardupilotmega")
    port = client.port.getsockname()[1]
    vehicle = FakeVehicle()
    face = MavlinkFace(vehicle, [f"udpout:127.0.0.1:{port}"], rng=np.random.default_rng(3), noise=NoiseConfig.zero())
    seen: dict[str, list[int]] = {}
    try:
        t, dt = 0.0, 0.02
        for _ in range(int(round(10.0 / dt))):  # 10 s of simulation at the runner's 50 Hz tick
            vehicle.step(dt)
            t += dt
            face.service(t)
            while (m := client.recv_msg()) is not None:
                if hasattr(m, "time_boot_ms"):
                    seen.setdefault(m.get_type(), []).append(m.time_boot_ms)
    finally:
        face.close()
        client.close()
    att = seen["ATTITUDE"]
    # Rates in simulation time (DEFAULT_RATES_HZ: ATTITUDE 20 Hz, LOCAL_POSITION_NED 10 Hz, VFR_HUD has no time).
    assert len(att) == pytest.approx(200, abs=2)
    assert len(seen["LOCAL_POSITION_NED"]) == pytest.approx(100, abs=2)
    assert len(seen["GLOBAL_POSITION_INT"]) == pytest.approx(100, abs=2)
    # Every 10 Hz message goes out on a tick that also carries the 20 Hz ones (one estimate per such tick).
    assert set(seen["LOCAL_POSITION_NED"]) <= set(att)
    assert set(seen["GLOBAL_POSITION_INT"]) <= set(att)
    assert set(seen["ATTITUDE_QUATERNION"]) == set(att)
