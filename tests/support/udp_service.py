"""The real live ``Service`` on a loopback UDP port with a recording output, stepped while test vehicles
(support/mavlink_feed.py) send their 10 Hz streams."""
from __future__ import annotations

import time

from powersvc import service as svc_mod
from powersvc.config import ServiceConfig
from support.mavlink_feed import TELEMETRY_DT_S
from support.null_outputs import NullPublisher, NullVehicleOutput

__all__ = ["PROFILE", "Outputs", "udp_service", "run_vehicles"]

PROFILE = "generic-1500"


class Outputs(NullPublisher):
    """A ZenohOutput stand-in (a ``powersvc.outputs.Publisher``): records every publish per vehicle,
    the gone records, the pack states and the drops; no other instances' pack states."""

    def __init__(self) -> None:
        self.records: dict[str, list] = {}
        self.gone: list[tuple[str, float, str]] = []
        self.pack_states: list[tuple[str, dict]] = []
        self.dropped: list[str] = []

    def for_vehicle(self, vehicle, profile=None):
        return _VehicleOut(self, vehicle)

    def drop_vehicle(self, vehicle) -> None:
        self.dropped.append(vehicle)


class _VehicleOut(NullVehicleOutput):
    def __init__(self, outs: Outputs, vehicle: str) -> None:
        self.outs, self.vehicle = outs, vehicle

    def publish(self, p) -> None:
        self.outs.records.setdefault(self.vehicle, []).append(p)

    def publish_gone(self, t_s, reason) -> None:
        self.outs.gone.append((self.vehicle, t_s, reason))

    def publish_pack_state(self, record) -> None:
        self.outs.pack_states.append((self.vehicle, record))


def udp_service(port: int, outs, **cfg) -> svc_mod.Service:
    """The real Service with its own LiveSource on a loopback UDP port (as `powersvc run` builds it)."""
    config = ServiceConfig(mavlink=f"udpin:127.0.0.1:{port}", profile=PROFILE, zenoh_enabled=False,
                           mavlink_out=False, **cfg)
    return svc_mod.Service(config, zenoh_output=outs)


def run_vehicles(svc, vehicles, duration_s: float, *, until=None) -> None:
    """Step the service for ``duration_s`` (or until ``until()``), each vehicle sending its 10 Hz stream."""
    t_end = time.monotonic() + duration_s
    next_burst = time.monotonic()
    while time.monotonic() < t_end and not (until is not None and until()):
        if time.monotonic() >= next_burst:
            for v in vehicles:
                v.burst()
            next_burst += TELEMETRY_DT_S
        svc.step(min(0.02, svc.poll_timeout_s()))
