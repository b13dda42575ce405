"""argparse value types shared by the ``powersvc`` and ``powersim`` command lines (one clear
message per bad value; the parsers turn it into one line and exit code 2)."""
from __future__ import annotations

import argparse
import math

__all__ = ["AS_FAST_AS_POSSIBLE", "pos_float", "nonneg_float", "pos_int", "replay_speed", "soc_fraction",
           "port_number"]

#: ``replay_speed``'s value for "as fast as possible" (``0`` or ``max`` on the command line).
AS_FAST_AS_POSSIBLE = math.inf


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def pos_float(text: str) -> float:
    v = _finite(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def nonneg_float(text: str) -> float:
    v = _finite(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def soc_fraction(text: str) -> float:
    """A state of charge as a fraction in [0, 1) (a limit at 1 would end every flight at once)."""
    v = _finite(text)
    if not 0 <= v < 1:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1) (0.15 = 15 %), got {text!r}")
    return v


def pos_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return v


def replay_speed(text: str) -> float:
    """A replay speed, x real time: a number > 0, or ``0`` / ``max`` for as fast as possible
    (``AS_FAST_AS_POSSIBLE``)."""
    if text.strip().lower() == "max":
        return AS_FAST_AS_POSSIBLE
    v = _finite(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a speed > 0, or 0 / 'max' for as fast as possible, got {text!r}")
    return AS_FAST_AS_POSSIBLE if v == 0 else v


def port_number(text: str) -> int:
    """A TCP/UDP port, 0..65535 (0: the system picks a free one)."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range 0..65535: {port}")
    return port
