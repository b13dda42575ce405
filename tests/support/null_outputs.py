"""No-op halves of the service's output protocols (``powersvc.outputs``): test recorders subclass
them and override only what they record."""
from __future__ import annotations

__all__ = ["NullPublisher", "NullVehicleOutput"]


class NullPublisher:
    """A ``Publisher`` that drops nothing it is not told to and offers no other instances' pack states."""

    def drop_vehicle(self, _vehicle) -> None:
        pass

    def pack_state_feed(self):
        return None

    def close(self) -> None:
        pass


class NullVehicleOutput:
    """A ``VehicleOutput`` that throws every record away."""

    def publish(self, _p) -> None:
        pass

    def publish_power(self, _rec) -> None:
        pass

    def publish_state(self, _rec) -> None:
        pass

    def publish_gone(self, _t_s, _reason) -> None:
        pass

    def publish_pack_state(self, _record) -> None:
        pass

    def close(self) -> None:
        pass
