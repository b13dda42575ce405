"""The simulator's float hot paths behave like the array code they replaced.

The 400 Hz step, the 200 Hz allocation and the MAVLink face work on Python floats (numpy's per-call cost on
3-vectors and four rotors was most of a tick); these tests pin the behaviour that must not change with it:
lists and arrays give the same step, numpy's NaN rules are kept, the battery figures follow a reset at once,
and the stream rates hold with the face's due-time shortcut.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from pymavlink import mavutil

from powersvc.core import rotor_model as rm
from sim.dynamics import Dynamics, nan_max, nan_min
from sim.mavlink_face import MavlinkFace, NoiseConfig, TelemetryConfig
from sim.vehicle import SimVehicle

from support.fake_vehicle import FakeVehicle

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
            for ours, ref in ((nan_min(x, y), np.minimum(x, y)), (nan_max(x, y), np.maximum(x, y))):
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


def test_stream_rates_hold_with_the_due_time_shortcut():
    # The face skips its stream scan until the earliest due time; the rates must come out as configured,
    # also after a rate change (which resets the shortcut).
    client = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190,
                                        dialect="ardupilotmega")
    port = client.port.getsockname()[1]
    vehicle = FakeVehicle()
    face = MavlinkFace(vehicle, [f"udpout:127.0.0.1:{port}"], rng=np.random.default_rng(3),
                       telemetry=TelemetryConfig(noise=NoiseConfig.zero()))
    counts: dict[str, int] = {}
    try:
        t, dt = 0.0, 0.02
        for i in range(int(round(10.0 / dt))):  # 10 s of simulation at the runner's 50 Hz tick
            if i == 250:
                face.set_rate_hz("LOCAL_POSITION_NED", 2.0)
                counts["LOCAL_POSITION_NED@5s"] = counts.get("LOCAL_POSITION_NED", 0)
            vehicle.step(dt)
            t += dt
            face.service(t)
            while (m := client.recv_msg()) is not None:
                counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    finally:
        face.close()
        client.close()
    # DEFAULT_RATES_HZ in simulation time: ATTITUDE 20 Hz, GLOBAL_POSITION_INT 10 Hz, BATTERY_STATUS 5 Hz.
    assert counts["ATTITUDE"] == pytest.approx(200, abs=2)
    assert counts["GLOBAL_POSITION_INT"] == pytest.approx(100, abs=2)
    assert counts["BATTERY_STATUS"] == pytest.approx(50, abs=2)
    # 10 Hz for 5 s, then 2 Hz for 5 s.
    assert counts["LOCAL_POSITION_NED@5s"] == pytest.approx(50, abs=2)
    assert counts["LOCAL_POSITION_NED"] - counts["LOCAL_POSITION_NED@5s"] == pytest.approx(10, abs=2)
