"""A scripted link and clock for the live service's loop (no sockets): samples arrive at given wall
times, the clock only moves when the loop waits for input, and a recording output keeps every record."""
from __future__ import annotations

import math

from powersvc import service as svc_mod
from powersvc.adapters.source import SourceBase
from powersvc.config import ServiceConfig
from powersvc.core.limits import DropCounter
from support.null_outputs import NullPublisher, NullVehicleOutput
from support.synthetic import PROFILE

__all__ = ["Clock", "ScriptedSource", "Recorder", "run_service"]


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class ScriptedSource(SourceBase):
    """A ``Source``: samples arrive at ``arrival_s`` (wall clock); poll() waits on the shared clock."""

    def __init__(self, samples, arrival_s, clock: Clock, *, always_pending: bool = False,
                 stale_after_s: float = 3.0) -> None:
        self._queue = list(zip(arrival_s, samples))
        self._clock = clock
        self._always_pending = always_pending
        self._stale_after_s = stale_after_s
        self._last_rx = -math.inf
        self.drops = DropCounter("scripted source")

    def poll(self, timeout_s: float = 0.0):
        if not self._queue:
            self._clock.now += timeout_s
        elif self._queue[0][0] > self._clock.now:
            self._clock.now = min(self._queue[0][0], self._clock.now + timeout_s)
        out = []
        while self._queue and self._queue[0][0] <= self._clock.now:
            out.append(self._queue.pop(0)[1])
            self._last_rx = self._clock.now
        return out

    def pending(self) -> bool:
        return self._always_pending or bool(self._queue and self._queue[0][0] <= self._clock.now)

    def stale(self, vehicle) -> bool:
        return self._clock.now - self._last_rx > self._stale_after_s

    @property
    def exhausted(self) -> bool:
        return not self._queue


class Recorder(NullPublisher, NullVehicleOutput):
    """A ``powersvc.outputs.Publisher`` and the ``VehicleOutput`` of every vehicle: keeps each prediction
    record with the wall clock it went out at; no other instances' pack states."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.records: list[tuple[float, object]] = []   # (wall clock at publish, Prediction)

    def for_vehicle(self, vehicle, profile=None):
        return self

    def publish(self, p) -> None:
        self.records.append((self.clock.now, p))


def run_service(samples, arrival, *, always_pending=False, extra_s=0.0, rate_hz=2.0):
    """The service on the scripted link until it has delivered everything, then ``extra_s`` more."""
    clock = Clock()
    src = ScriptedSource(samples, arrival, clock, always_pending=always_pending)
    rec = Recorder(clock)
    cfg = ServiceConfig(profile=PROFILE, zenoh_enabled=False, mavlink_out=False, rate_hz=rate_hz)
    svc = svc_mod.Service(cfg, source=src, zenoh_output=rec, clock=clock)
    while not src.exhausted:
        svc.step(0.05)
    t_end = clock.now + extra_s
    while clock.now < t_end:
        svc.step(0.05)
    return svc, rec
