"""What a telemetry source offers its consumer (the service, the replay): the ``Source`` protocol.

The live MAVLink link (``adapters.live.LiveSource``) and the flight logs (``adapters.logs``: .tlog,
DataFlash, ULog) implement it, so that a consumer needs no probing of what a source can do:

* every source: ``poll(timeout_s)`` the samples that arrived (a log: its next batch, never waiting),
  ``pending()`` whether input waits, ``stale(vehicle)``, ``mission_progress(vehicle)`` (the
  vehicle's MISSION_CURRENT, decoded here in the adapters, not by the consumer),
  ``expire()`` / ``forget(vehicle)`` (the source's own admission of vehicles), ``decode_drops``,
  ``close()``, the counters ``drops`` and ``skipped_bytes``;
* optional capabilities are typed attributes that are None when the source lacks them: ``link``
  (where the companion outputs write, with its MAVLink signing state), ``missions`` (the mission
  download protocol), ``decoder`` (the MAVLink decoder), ``length`` (a log's record count).

``SourceBase`` holds the defaults of a source that has none of the optional parts (a log, a
scripted test source): subclass it and override what the source does.
"""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from powersvc.adapters.mavlink_decode import MavlinkDecoder
from powersvc.adapters.mission_download import MissionDownloadError
from powersvc.core.limits import DropCounter
from powersvc.samples import MissionProgress, TelemetrySample

__all__ = [
    "MissionDownloadError",
    "MissionDownloadHandle",
    "MissionDownloader",
    "MissionProgress",
    "OutputLink",
    "Source",
    "SourceBase",
]


@runtime_checkable
class OutputLink(Protocol):
    """The link a source receives on, as something to send on (companion outputs)."""

    #: pymavlink signing state of the link (``adapters.mavlink_signing``), None: unsigned.
    signing: Any

    def write(self, buf: bytes) -> None:
        """Send bytes on the link; raises ``ConnectionError`` while it is down."""


@runtime_checkable
class MissionDownloadHandle(Protocol):
    """One mission download in progress (``adapters.live.MissionDownload``)."""

    finished: bool

    def result(self) -> list:
        """The mission items (``MissionItemRecord``); raises ``MissionDownloadError`` on failure."""

    def cancel(self, reason: str) -> None:
        """End the download now with ``reason`` as its error."""


@runtime_checkable
class MissionDownloader(Protocol):
    """Runs the MAVLink mission download protocol; the source's ``poll`` advances the downloads."""

    def start_mission_download(self, sysid: int, timeout_s: float = 10.0) -> MissionDownloadHandle:
        """Start downloading ``sysid``'s mission; raises ``ConnectionError``/``OSError`` when it
        cannot be sent now."""


@runtime_checkable
class Source(Protocol):
    """A stream of ``TelemetrySample`` of one or more vehicles (see the module docstring)."""

    #: Values, rows and frames refused by the source's checks, counted by reason.
    drops: DropCounter
    #: Bytes skipped while resynchronising past corruption (0 when none, or not a byte stream).
    skipped_bytes: int

    @property
    def length(self) -> int | None:
        """Samples the source holds in all (a log read in advance), None when not known."""

    @property
    def link(self) -> OutputLink | None:
        """Where outputs to the vehicles may be written (the live link), None: nowhere."""

    @property
    def missions(self) -> MissionDownloader | None:
        """The mission download of the vehicles on this source, None: not offered."""

    @property
    def decoder(self) -> MavlinkDecoder | None:
        """The MAVLink decoder of the source, None for a source that decodes no MAVLink."""

    def poll(self, timeout_s: float = 0.0) -> list[TelemetrySample]:
        """The samples that arrived, waiting at most ``timeout_s`` for some (a log: the next batch
        at once, an empty list at its end)."""

    def pending(self) -> bool:
        """True when samples or input wait to be read (a consumer's heavy work waits for False)."""

    def stale(self, vehicle: str) -> bool:
        """True when ``vehicle`` has gone silent by the source's rule (False: the source has none)."""

    def mission_progress(self, vehicle: str) -> MissionProgress | None:
        """The vehicle's last reported mission progress (MISSION_CURRENT), None before any."""

    def expire(self) -> list[str] | None:
        """Let go of the vehicles silent by the source's admission rule and return them; None when
        the source keeps no admission (the consumer then judges silence from the samples)."""

    def forget(self, vehicle: str) -> None:
        """Drop all the source keeps for ``vehicle`` (a later message admits it anew)."""

    def decode_drops(self, vehicle: str) -> dict[str, int]:
        """What the source's decoder refused from ``vehicle`` before any sample was made, by reason."""

    def close(self) -> None:
        """Release the link or file."""


class SourceBase:
    """Defaults of a ``Source`` without admission, link, missions or decoder (a log, a test's
    scripted source): nothing pending, never stale, no mission progress, nothing to expire."""

    drops: DropCounter
    skipped_bytes: int = 0

    @property
    def length(self) -> int | None:
        return None

    @property
    def link(self) -> OutputLink | None:
        return None

    @property
    def missions(self) -> MissionDownloader | None:
        return None

    @property
    def decoder(self) -> MavlinkDecoder | None:
        return None

    def poll(self, timeout_s: float = 0.0) -> list[TelemetrySample]:  # pragma: no cover - abstract
        raise NotImplementedError

    def pending(self) -> bool:
        return False

    def stale(self, vehicle: str) -> bool:
        return False

    def mission_progress(self, vehicle: str) -> MissionProgress | None:
        return None

    def expire(self) -> list[str] | None:
        return None

    def forget(self, vehicle: str) -> None:
        return None

    def decode_drops(self, vehicle: str) -> dict[str, int]:
        return {}

    def close(self) -> None:
        return None
