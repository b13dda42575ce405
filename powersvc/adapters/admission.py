"""Which vehicles a live link serves (docs/service.md, "Load, admission and eviction"): the system ids
of ``allow_sysids`` (all when empty), at most ``max_vehicles`` at once, each admitted by its first
message that parses and let go after ``evict_after_s`` without an accepted message."""
from __future__ import annotations

import logging
from typing import Iterable

from powersvc.core.limits import DropCounter

__all__ = ["VehicleAdmission"]

log = logging.getLogger(__name__)


class VehicleAdmission:
    """The admitted system ids and the clock of their last accepted message; refusals counted in
    ``drops`` (``allowlist``, ``max_vehicles``). ``where`` names the link in the log."""

    def __init__(self, *, max_vehicles: int, evict_after_s: float, allow_sysids: Iterable[int],
                 drops: DropCounter, where: str) -> None:
        self.max_vehicles = int(max_vehicles)
        self.evict_after_s = float(evict_after_s)
        #: None: every system id may be admitted.
        self.allow_sysids = frozenset(int(x) for x in allow_sysids) or None
        self.drops = drops
        self.where = where
        self._last: dict[int, float] = {}  # system id -> clock() of its last accepted message

    def __contains__(self, sysid: int) -> bool:
        return sysid in self._last

    def __len__(self) -> int:
        return len(self._last)

    @property
    def admitted(self) -> list[int]:
        """System ids admitted now."""
        return sorted(self._last)

    def allows(self, sysid: int) -> bool:
        """``sysid`` passes the allowlist (not counted: the caller drops with its own detail)."""
        return self.allow_sysids is None or sysid in self.allow_sysids

    def full_for(self, sysid: int) -> bool:
        """``sysid`` is not admitted and ``max_vehicles`` ids are served already."""
        return sysid not in self._last and len(self._last) >= self.max_vehicles

    def admit(self, sysid: int, now: float) -> bool:
        """Whether a parsed message of ``sysid`` is accepted; admits a new id while there is room."""
        if sysid in self._last:
            self._last[sysid] = now
            return True
        if not self.allows(sysid):
            self.drops.drop("allowlist", f"system id {sysid} not in --allow-sysid")
            return False
        if len(self._last) >= self.max_vehicles:
            self.drops.drop("max_vehicles", f"system id {sysid}: {self.max_vehicles} vehicles served already")
            return False
        self._last[sysid] = now
        log.info("%s: system id %d admitted (%d of %d)", self.where, sysid, len(self._last), self.max_vehicles)
        return True

    def silent(self, now: float) -> list[int]:
        """The admitted ids without an accepted message for more than ``evict_after_s``."""
        return [sid for sid, t in self._last.items() if now - t > self.evict_after_s]

    def forget(self, sysid: int) -> None:
        self._last.pop(sysid, None)
