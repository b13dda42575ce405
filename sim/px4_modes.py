"""PX4 custom flight modes as HEARTBEAT.custom_mode carries them (PX4 src/modules/commander/px4_custom_mode.h),
and their mapping to the simulator's :class:`sim.api.FlightMode`."""
from __future__ import annotations

from sim.api import FlightMode

PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED, PX4_MAIN_RATTITUDE = 5, 6, 7, 8
PX4_SUB_AUTO_READY, PX4_SUB_AUTO_TAKEOFF, PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_MISSION = 1, 2, 3, 4
PX4_SUB_AUTO_RTL, PX4_SUB_AUTO_LAND, PX4_SUB_AUTO_RTGS = 5, 6, 7
PX4_SUB_AUTO_FOLLOW_TARGET, PX4_SUB_AUTO_PRECLAND = 8, 9
#: PX4 main modes the simulator does not fly (requests answer UNSUPPORTED, not DENIED).
PX4_UNSIMULATED_MAIN = frozenset({PX4_MAIN_ALTCTL, PX4_MAIN_ACRO, PX4_MAIN_STABILIZED, PX4_MAIN_RATTITUDE})
#: PX4 AUTO sub-modes the simulator does not fly.
PX4_UNSIMULATED_AUTO = frozenset({PX4_SUB_AUTO_READY, PX4_SUB_AUTO_RTGS, PX4_SUB_AUTO_FOLLOW_TARGET,
                                  PX4_SUB_AUTO_PRECLAND})

MODE_TO_PX4: dict[FlightMode, tuple[int, int]] = {
    FlightMode.MANUAL: (PX4_MAIN_MANUAL, 0),
    FlightMode.POSCTL: (PX4_MAIN_POSCTL, 0),
    FlightMode.OFFBOARD: (PX4_MAIN_OFFBOARD, 0),
    FlightMode.TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF),
    FlightMode.HOLD: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
    FlightMode.MISSION: (PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION),
    FlightMode.RTL: (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
    FlightMode.LAND: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
}
_PX4_TO_MODE = {v: k for k, v in MODE_TO_PX4.items()}


def encode_custom_mode(mode: FlightMode) -> int:
    """FlightMode -> HEARTBEAT.custom_mode as PX4 packs it (main << 16 | sub << 24)."""
    main, sub = MODE_TO_PX4[mode]
    return (main << 16) | (sub << 24)


def split_custom_mode(custom_mode: int) -> tuple[int, int]:
    """HEARTBEAT / SET_MODE custom_mode -> (PX4 main mode, sub mode)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def decode_custom_mode(custom_mode: int) -> FlightMode | None:
    """HEARTBEAT.custom_mode -> FlightMode, None for a PX4 mode the simulator does not have."""
    main, sub = split_custom_mode(custom_mode)
    if main != PX4_MAIN_AUTO:
        sub = 0
    return _PX4_TO_MODE.get((main, sub))


__all__ = [
    "PX4_MAIN_MANUAL", "PX4_MAIN_ALTCTL", "PX4_MAIN_POSCTL", "PX4_MAIN_AUTO", "PX4_MAIN_ACRO", "PX4_MAIN_OFFBOARD",
    "PX4_MAIN_STABILIZED", "PX4_MAIN_RATTITUDE", "PX4_SUB_AUTO_READY", "PX4_SUB_AUTO_TAKEOFF", "PX4_SUB_AUTO_LOITER",
    "PX4_SUB_AUTO_MISSION", "PX4_SUB_AUTO_RTL", "PX4_SUB_AUTO_LAND", "PX4_SUB_AUTO_RTGS", "PX4_SUB_AUTO_FOLLOW_TARGET",
    "PX4_SUB_AUTO_PRECLAND", "PX4_UNSIMULATED_MAIN", "PX4_UNSIMULATED_AUTO", "MODE_TO_PX4", "encode_custom_mode",
    "split_custom_mode", "decode_custom_mode",
]
