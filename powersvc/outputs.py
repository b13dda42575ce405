"""Where the service and the replay put their records: the output seams.

``RecordOutput`` takes prediction records (``replay.JsonlWriter``, the MAVLink companion output).
``Publisher`` is the per-vehicle record publisher (``adapters.zenoh_out.ZenohOutput``, or a test's or
a benchmark's recorder): ``for_vehicle`` gives a ``VehicleOutput`` that also takes the power, state,
gone and pack-state records; ``pack_state_feed`` other instances' pack states (docs/service.md
"Pack state across restarts"), None when the publisher has none.
"""
from __future__ import annotations

from typing import Any, Mapping, Protocol, runtime_checkable

from powersvc.core.profile import Profile
from powersvc.prediction.record import Prediction

__all__ = ["PackStateFeed", "Publisher", "RecordOutput", "VehicleOutput"]


@runtime_checkable
class RecordOutput(Protocol):
    """Takes prediction records."""

    def publish(self, prediction: Prediction) -> Any:
        """Send one prediction record."""


@runtime_checkable
class VehicleOutput(RecordOutput, Protocol):
    """Everything one vehicle publishes (``adapters.zenoh_out.VehiclePublisher``)."""

    def publish_power(self, power: Mapping[str, Any]) -> Any:
        """The power record that goes with a prediction record."""

    def publish_state(self, state: Mapping[str, Any]) -> Any:
        """The state record that goes with a prediction record."""

    def publish_gone(self, t_s: float, reason: str) -> Any:
        """The vehicle left the service (evicted): one record flagged ``gone``."""

    def publish_pack_state(self, record: Mapping[str, Any]) -> None:
        """The vehicle's learned pack state (``PackState.to_json()``)."""

    def close(self) -> None:
        """Undeclare the vehicle's publishers and liveliness token."""


@runtime_checkable
class PackStateFeed(Protocol):
    """The newest pack state other instances published, per vehicle (``adapters.zenoh_out.PackStateFeed``)."""

    def latest(self, vehicle: str) -> dict[str, Any] | None:
        """The newest pack-state record of ``vehicle``, None when none came."""

    def close(self) -> None:
        """Stop listening."""


@runtime_checkable
class Publisher(Protocol):
    """One ``VehicleOutput`` per vehicle (``adapters.zenoh_out.ZenohOutput``)."""

    def for_vehicle(self, vehicle: str, *, profile: Profile | None = None) -> VehicleOutput:
        """The vehicle's output (made on first use)."""

    def drop_vehicle(self, vehicle: str) -> None:
        """Close the vehicle's output and forget it (a later ``for_vehicle`` makes a new one)."""

    def pack_state_feed(self) -> PackStateFeed | None:
        """A feed of the pack states other instances publish, None when the publisher has none."""

    def close(self) -> None:
        """Close every vehicle's output (and the session, if the publisher owns it)."""
