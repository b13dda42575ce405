"""When the flight in a log ended: the log's own landed detector, else its disarm (pure numpy).

The true time to landing at log time ``t`` is ``landing_t_s - t`` (for ``t`` up to the landing): the
flight time that was actually left. It is what a remaining-time prediction is compared with; for a
flight that landed before its battery limit it is shorter than the time the battery had left (the
report says so).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Landing", "landing_time", "time_to_landing_s"]


@dataclass(frozen=True)
class Landing:
    """The end of the log's last flight: ``t_s`` on the records' clock (None: not known, ``reason`` says why);
    ``source`` the signal it was read from (``landed`` or ``disarm``)."""

    t_s: float | None
    source: str
    reason: str = ""


def _first_off_after_last_on(t_s: np.ndarray, state: np.ndarray) -> tuple[bool, float | None]:
    """(whether the state was ever on, the time of the first off sample after its last on sample)."""
    on = np.flatnonzero(state == 1.0)
    if on.size == 0:
        return False, None
    after = np.flatnonzero(state[on[-1] + 1:] == 0.0)
    return True, (float(t_s[on[-1] + 1 + after[0]]) if after.size else None)


def landing_time(t_s: np.ndarray, in_air: np.ndarray, armed: np.ndarray) -> Landing:
    """The landing time of the log's last flight: the first sample on the ground (``in_air`` 0) after
    the last one in the air; without a landed detector, the first disarmed sample after the last armed
    one. ``in_air``/``armed``: 1, 0, or NaN (unknown) per sample at ``t_s``."""
    t = np.asarray(t_s, dtype=float)
    for source, state in (("landed", np.asarray(in_air, dtype=float)), ("disarm", np.asarray(armed, dtype=float))):
        seen, t_land = _first_off_after_last_on(t, state)
        if t_land is not None:
            return Landing(t_land, source)
        if seen:
            return Landing(None, source, f"the log ends before the vehicle {'landed' if source == 'landed' else 'disarmed'}")
    return Landing(None, "none", "the log has no in-air or armed state in flight")


def time_to_landing_s(t_s: np.ndarray, landing: Landing) -> np.ndarray:
    """The true flight time left at each ``t_s``: ``landing.t_s - t_s`` up to the landing, NaN after it
    and when the landing time is unknown."""
    t = np.asarray(t_s, dtype=float)
    if landing.t_s is None or not math.isfinite(landing.t_s):
        return np.full(t.shape, np.nan)
    left = landing.t_s - t
    return np.where(left >= 0.0, left, np.nan)
