"""End to end: the real MAVSDK 4.1.0 client against SimVehicle (physics) + MavlinkFace, sped up.

MAVSDK 4 runs in-process (no mavsdk_server process to kill); it binds the UDP port itself, so a free port is
picked at run time. Loopback only.
"""
from __future__ import annotations

import asyncio
import math
import socket

import numpy as np
import pytest

from sim.api import FlightMode
from sim.runner import Pacing, Runner
from sim.vehicle import SimVehicle
from support import network

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

#: MAVSDK's timeouts are wall clock; at 8x the 1 Hz heartbeat arrives every 125 ms and replies are immediate.
SPEEDUP = 8.0


def test_mavsdk_flies_a_mission_and_rtl_on_the_physics_simulator():
    import mavsdk.asyncio as mavsdk_asyncio  # a declared dependency: missing must fail, not skip
    import sim.mavlink_face as face_mod
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    port = network.free_port(socket.SOCK_DGRAM)
    vehicle = SimVehicle("generic-1500", seed=11, params={"RTL_RETURN_ALT": 8.0})
    face = face_mod.MavlinkFace(vehicle, [f"udpout:127.0.0.1:{port}"], rng=np.random.default_rng(2),
                                telemetry=face_mod.TelemetryConfig(noise=face_mod.NoiseConfig.zero()))
    runner = Runner([vehicle], [face], pacing=Pacing("speedup", SPEEDUP), duration_s=600.0)
    runner.start()
    reached = []

    first = network.first

    async def fly():
        cfg = mavsdk_asyncio.Configuration.create_with_component_type(mavsdk_asyncio.ComponentType.GROUND_STATION)
        async with mavsdk_asyncio.Mavsdk(cfg) as mav:
            await mav.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await mav.first_autopilot(timeout_s=10.0)
            assert system is not None
            tel, act, mis = TelemetryAsync(system), ActionAsync(system), MissionAsync(system)
            bat = await first(tel.subscribe_battery(), lambda b: math.isfinite(b.voltage_v), 10)
            # generic-1500: 4S LiPo full (OCV table 4.20 V/cell) at rest, minus the avionics load sag.
            assert bat.voltage_v == pytest.approx(16.8, abs=0.1)
            pos = await first(tel.subscribe_position(), lambda p: math.isfinite(p.latitude_deg), 10)
            assert pos.latitude_deg == pytest.approx(vehicle.home[0], abs=1e-5)
            assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.5)
            assert (await first(tel.subscribe_in_air(), lambda v: True, 10)) is False
            await asyncio.wait_for(act.arm(), 10)
            await asyncio.wait_for(act.takeoff(), 10)
            await first(tel.subscribe_in_air(), bool, 15)
            items = []
            for n, e in ((12.0, 0.0), (12.0, 12.0), (0.0, 12.0)):
                lat, lon, _ = face_mod.ned_to_geodetic(n, e, 0.0, *vehicle.home)
                items.append(MissionItem(latitude_deg=float(lat), longitude_deg=float(lon), relative_altitude_m=5.0,
                                         speed_m_s=5.0, is_fly_through=True, acceptance_radius_m=1.5))
            await asyncio.wait_for(mis.upload_mission(MissionPlan(items)), 10)
            assert sum(1 for it in vehicle.mission() if it.command == 16) == 3  # MAVSDK adds DO_CHANGE_SPEED items
            await asyncio.wait_for(mis.start_mission(), 10)
            prog = await first(mis.subscribe_mission_progress(), lambda p: (reached.append(p.current) or True)
                               and p.total == 3 and p.current == 3, 30)
            assert prog.current == 3
            await asyncio.wait_for(act.return_to_launch(), 10)
            await first(tel.subscribe_in_air(), lambda v: not v, 40)
            await first(tel.subscribe_armed(), lambda a: not a, 15)

    try:
        asyncio.run(fly())
    finally:
        runner.stop()
        runner.join(10)
        face.close()
    s = vehicle.snapshot()
    assert not s.armed and s.mode == FlightMode.MANUAL
    assert math.hypot(*s.pos_ned_m[:2]) < 1.5          # landed at home
    assert s.battery.consumed_wh > 0.5                 # it really flew on the battery
    assert vehicle.landing_time_s is not None and vehicle.cmd.takeoff_time_s is not None
    assert reached and max(reached) == 3
