"""The built-in multirotor simulator (docs/sim.md).

Modules by job: ``api`` (the vehicle protocol and its records), ``dynamics`` (rigid body, rotors, power and
battery), ``control`` (PX4-like cascaded controller), ``commander`` (modes, arming, missions, failsafes),
``vehicle`` (one simulated vehicle), ``attitude`` and ``wind`` (float attitude arithmetic, wind and gusts),
``mavlink_face`` with ``px4_modes``, ``face_commands``, ``telemetry_streams``, ``mission_protocol`` and ``params``
(the PX4-like MAVLink endpoint), ``scenario`` / ``runner`` / ``truth`` / ``cli`` (scripted flights, the clock,
ground-truth records, ``powersim``).

The package re-exports the vehicle protocol and its records (light: no MAVLink import):

    from sim import VehicleLike, VehicleSnapshot, FlightMode, MissionItem
"""
from .api import BatteryTruth, CommandResult, FlightMode, LandedState, MissionItem, VehicleLike, VehicleSnapshot

__all__ = ["BatteryTruth", "CommandResult", "FlightMode", "LandedState", "MissionItem", "VehicleLike",
           "VehicleSnapshot"]
