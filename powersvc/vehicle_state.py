"""One vehicle as the live service and the log replay serve it: its engine, where its records go,
when the next one is due, and what the service tracks about it (arrivals, forward-model runs,
mission download, pack-state saves).

The record schedule ``next_publish`` is wall clock in the live service (``powersvc.service``) and
log time in the replay (``powersvc.replay``); both publish a record the same way
(``publish_record``, then ``publish_power_state`` on Zenoh).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from powersvc.engine import VehicleEngine
from powersvc.mission import GeoOrigin
from powersvc.outputs import RecordOutput, VehicleOutput
from powersvc.prediction.record import Prediction

__all__ = ["BURST_S", "INTERVAL_EWMA_ALPHA", "MissionSync", "VehicleState"]

#: Arrivals closer than this (s) belong to one telemetry burst (an autopilot sends a stream group
#: back to back, within about a millisecond) and do not count as a telemetry interval.
BURST_S = 0.005
#: Smoothing factor of the per-vehicle telemetry interval estimate (exponential moving average).
INTERVAL_EWMA_ALPHA = 0.1


@dataclass
class MissionSync:
    """The live service's mission download of one vehicle (docs/service.md "Mission")."""

    total: int | None = None                        # mission item count the last download answers
    loaded_total: int | None = None                 # item count of the mission loaded (None: none yet)
    next_try: float = 0.0                           # wall clock a download may start again at
    download: Any = None                            # a live MissionDownload in progress
    failures: int = 0                               # failed downloads in a row


@dataclass
class VehicleState:
    """One vehicle served (live or replay). ``outputs``: objects with ``publish(prediction)``, the
    Zenoh publisher among them when there is one; ``zenoh`` also gets the power and state records."""

    vehicle: str
    engine: VehicleEngine
    outputs: list[RecordOutput] = field(default_factory=list)
    zenoh: VehicleOutput | None = None              # e.g. zenoh_out.VehiclePublisher (also power/state)
    next_publish: float = 0.0                       # the next record is due at (live: wall clock; replay: log time)
    n_published: int = 0
    # ---- replay: the clock segment the schedule runs on, the samples waiting for the next record
    segment: int | None = None
    segment_known: bool = False                     # (None is a segment: a log without reboot detection)
    pending: list = field(default_factory=list)
    # ---- live service
    mission: MissionSync = field(default_factory=MissionSync)
    origin: GeoOrigin | None = None
    last_rx: float = math.nan                       # wall clock of the last poll that brought samples
    interval_s: float = math.nan                    # telemetry interval (EWMA, bursts merged)
    n_idle_runs: int = 0                            # forward-model runs in idle time ...
    n_inline_runs: int = 0                          # ... and on the publish path (none idle since the last)
    next_pack_save: float = 0.0                     # wall clock the pack state is saved next at

    def publish_record(self, prediction: Prediction) -> None:
        """Send one prediction record to every output of the vehicle."""
        for out in self.outputs:
            out.publish(prediction)
        self.n_published += 1

    def publish_power_state(self, power: Any, state: Any) -> None:
        """The power and state records that go with a prediction record (Zenoh only)."""
        if self.zenoh is not None:
            self.zenoh.publish_power(power)
            self.zenoh.publish_state(state)

    def enter_segment(self, segment: int | None) -> bool:
        """The clock segment of the vehicle's next timed sample; True when it differs from the one
        the schedule runs on (a reboot, a forged or corrupted time: the schedule restarts)."""
        if not self.segment_known:
            self.segment, self.segment_known = segment, True
            return False
        if segment == self.segment:
            return False
        self.segment = segment
        return True

    def note_arrival(self, now: float) -> None:
        if math.isfinite(self.last_rx):
            gap = now - self.last_rx
            if gap >= BURST_S:
                self.interval_s = gap if not math.isfinite(self.interval_s) else \
                    self.interval_s + INTERVAL_EWMA_ALPHA * (gap - self.interval_s)
        self.last_rx = now
