"""The overlay's store: the latest records of every vehicle seen, and its strip-chart history.

Thread-safe (Zenoh callbacks write, the web server reads). No Zenoh or web imports: records come in as
``(key, schema, record)`` (what ``powersvc.adapters.zenoh_out.Received`` carries), views go out as
:class:`powersvc.overlay.view.VehicleView`. The clock is injected (monotonic seconds) so the staleness of
a vehicle is testable without waiting.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from powersvc.overlay.view import (
    OVERLAY_STALE_AFTER_S, HistoryPoint, VehicleInputs, VehicleView, fleet_order, history_point, vehicle_view,
)

__all__ = ["HISTORY_POINTS", "MAX_VEHICLES", "EVICT_AFTER_STALE_PERIODS", "PREDICTION_SCHEMA", "POWER_SCHEMA", "Fleet", "Ingested"]

PREDICTION_SCHEMA = "powersvc/prediction/v1"
POWER_SCHEMA = "powersvc/power/v1"
#: Strip-chart points kept per vehicle: 2 h at the service's default 2 Hz (docs/service.md ``--rate``);
#: a multirotor pack lasts well under that, so a whole flight fits.
HISTORY_POINTS = 14_400
#: Vehicles shown at once: MAVLink has 255 system ids (a peer publishing under made-up ids gains no memory).
MAX_VEHICLES = 255
#: A full store drops a vehicle silent for this many stale periods (60 at the default 5 s: five minutes, longer
#: than a GCS link dropout a pilot waits out), so made-up or long-gone ids do not lock real vehicles out.
EVICT_AFTER_STALE_PERIODS = 60


@dataclass
class _Vehicle:
    prediction: Mapping[str, Any] | None = None
    power: Mapping[str, Any] | None = None
    received_s: float | None = None
    alive: bool | None = None
    max_rotor_speed_rad_s: float | None = None
    history: deque = field(default_factory=lambda: deque(maxlen=HISTORY_POINTS))
    #: The view as of the last change (records, liveliness, profile) or the last fresh look.
    view: VehicleView | None = None


@dataclass(frozen=True)
class Ingested:
    """What one record changed: the vehicle, and the strip-chart point it added (None: none); ``reset``
    when the history started again (the vehicle time went back: a new engine, docs/schema.md ``t_s``)."""

    vehicle: str
    point: HistoryPoint | None = None
    reset: bool = False


class Fleet:
    """Latest prediction and power record per vehicle, liveliness, profile facts, history."""

    def __init__(self, *, stale_after_s: float = OVERLAY_STALE_AFTER_S,
                 clock: Callable[[], float] = time.monotonic, max_vehicles: int = MAX_VEHICLES) -> None:
        self.stale_after_s = stale_after_s
        self._clock = clock
        self._max = max_vehicles
        self._lock = threading.Lock()
        self._vehicles: dict[str, _Vehicle] = {}
        self.n_ignored = 0

    def _slot(self, vehicle: str) -> _Vehicle | None:
        v = self._vehicles.get(vehicle)
        if v is None and len(self._vehicles) >= self._max:
            self._evict_longest_silent()
        if v is None and len(self._vehicles) < self._max:
            v = self._vehicles[vehicle] = _Vehicle()
        return v

    def _evict_longest_silent(self) -> None:
        """Make room for a new vehicle: drop the one silent longest, if it has been silent for
        ``EVICT_AFTER_STALE_PERIODS`` stale periods (a full store of live vehicles takes no newcomer)."""
        now = self._clock()
        silent = {k: now - v.received_s for k, v in self._vehicles.items() if v.received_s is not None}
        if silent:
            oldest = max(silent, key=silent.get)
            if silent[oldest] > EVICT_AFTER_STALE_PERIODS * self.stale_after_s:
                del self._vehicles[oldest]

    def ingest(self, key: str, schema: str | None, record: Any) -> Ingested | None:
        """Take one record; None when it is not one the page shows (other schema, not an object, key and
        ``vehicle`` disagree, too many vehicles)."""
        parts = key.split("/")
        if len(parts) != 3 or parts[0] != "powersvc" or not isinstance(record, dict):
            return None
        vehicle, topic = parts[1], parts[2]
        schema = schema or record.get("schema")
        if record.get("vehicle") != vehicle or (topic, schema) not in (
                ("prediction", PREDICTION_SCHEMA), ("power", POWER_SCHEMA)):
            self.n_ignored += 1
            return None
        with self._lock:
            slot = self._slot(vehicle)
            if slot is None:
                self.n_ignored += 1
                return None
            if topic == "power":
                slot.power = record
                self._view(vehicle, slot)
                return Ingested(vehicle)
            slot.prediction, slot.received_s = record, self._clock()
            return self._add_point(vehicle, slot)

    def _add_point(self, vehicle: str, slot: _Vehicle) -> Ingested:
        point = history_point(self._view(vehicle, slot))
        if point is None:
            return Ingested(vehicle)
        reset = bool(slot.history) and point.t_s < slot.history[-1].t_s
        if reset:
            slot.history.clear()
        if slot.history and point.t_s == slot.history[-1].t_s:
            return Ingested(vehicle)  # the same record again (a late joiner's cached sample)
        slot.history.append(point)
        return Ingested(vehicle, point, reset)

    def set_alive(self, vehicle: str, alive: bool) -> bool:
        """The vehicle's liveliness token appeared or went; True when the vehicle is known to the page."""
        with self._lock:
            slot = self._vehicles.get(vehicle) if not alive else self._slot(vehicle)
            if slot is None:
                return False
            slot.alive = alive
            self._view(vehicle, slot)
            return True

    def set_max_rotor_speed(self, vehicle: str, speed_rad_s: float | None) -> None:
        with self._lock:
            slot = self._vehicles.get(vehicle)
            if slot is not None:
                slot.max_rotor_speed_rad_s = speed_rad_s
                self._view(vehicle, slot)

    def max_rotor_speed(self, vehicle: str) -> float | None:
        """The profile's rotor top speed the overlay learned for ``vehicle`` (None: not known)."""
        with self._lock:
            slot = self._vehicles.get(vehicle)
            return None if slot is None else slot.max_rotor_speed_rad_s

    def vehicles(self) -> list[str]:
        with self._lock:
            return sorted(self._vehicles)

    def _view(self, vehicle: str, slot: _Vehicle) -> VehicleView:
        """The view now (and kept as the slot's)."""
        age = None if slot.received_s is None else max(0.0, self._clock() - slot.received_s)
        slot.view = vehicle_view(VehicleInputs(vehicle, slot.prediction, slot.power, age, slot.alive,
                                               slot.max_rotor_speed_rad_s, self.stale_after_s))
        return slot.view

    def view(self, vehicle: str) -> VehicleView | None:
        """The vehicle's view now (its age and the overlay's own staleness as of this call)."""
        with self._lock:
            slot = self._vehicles.get(vehicle)
            return None if slot is None else self._view(vehicle, slot)

    def views(self, *, fresh: bool = True) -> list[VehicleView]:
        """Every vehicle's view, worst first: computed now (``fresh``), or as of each vehicle's last change
        (cheap: what a record changed is pushed at once, ages and silence move with the fresh look once a second)."""
        with self._lock:
            views = [self._view(v, s) if fresh or s.view is None else s.view for v, s in self._vehicles.items()]
        return fleet_order(views)

    def history(self, vehicle: str) -> list[HistoryPoint]:
        with self._lock:
            slot = self._vehicles.get(vehicle)
            return [] if slot is None else list(slot.history)
