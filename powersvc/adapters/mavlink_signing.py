"""MAVLink 2 message signing (mavlink.io/en/guide/message_signing.html), shared by powersvc and powersim.

* The key file (``--signing-key-file`` of both): 32 raw bytes, or 64 hex digits (:func:`read_signing_key`).
* A signing link refuses every frame that is unsigned or wrongly signed (bad signature, a timestamp not
  newer than the stream's last one, a new stream more than a minute behind ours: pymavlink's
  ``check_signature``, as the spec says) and signs what it sends (:func:`enable`).
* The signing timestamp is in 10 us units since 2015-01-01 00:00 UTC and strictly increasing per stream
  (link id, system, component). pymavlink starts it from the wall clock, adds 1 per frame sent and takes
  the maximum with every correctly signed frame received; at a few frames per second it thus falls
  behind real time by nearly a second per second, and a receiver refuses a *new* stream more than one
  minute behind its own timestamp (a ground station restarted after a long flight).
  :func:`refresh_timestamp` moves it forward to the clock before sending, never back.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from powersvc.adapters.mavlink_decode import mavlink

__all__ = [
    "MAVLINK_SIGNING_EPOCH_UNIX_S",
    "MAVLINK_V2_INCOMPAT_FLAGS_AT",
    "SIGNING_KEY_BYTES",
    "SIGNING_TICKS_PER_S",
    "enable",
    "is_signature_refusal",
    "read_signing_key",
    "refresh_timestamp",
    "refuse_unsigned",
    "signing_timestamp",
    "unsigned_frame",
]

#: MAVLink 2 signing keys are 32 bytes (message_signing.html, "Secret Key Management").
SIGNING_KEY_BYTES = 32
#: Start of the signing timestamp's epoch, 2015-01-01 00:00:00 UTC, as a UNIX time (s) (message_signing.html,
#: "Timestamp": "offset ... 1420070400 seconds" from the UNIX epoch).
MAVLINK_SIGNING_EPOCH_UNIX_S = 1420070400
#: Signing timestamp units per second (10 us units, message_signing.html "Timestamp").
SIGNING_TICKS_PER_S = 100_000
#: BAD_DATA reason pymavlink gives a frame it refused for its signature (MAVLink.decode: "Invalid signature").
_SIGNATURE_REASON = "signature"
#: Offset of the incompatibility flags in a MAVLink 2 header (serialization.html: STX, len, incompat_flags).
MAVLINK_V2_INCOMPAT_FLAGS_AT = 2


def read_signing_key(path: str | Path) -> bytes:
    """The key in ``path``: 32 raw bytes, or 64 hex digits (whitespace ignored). ValueError otherwise."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) == SIGNING_KEY_BYTES:
        return data
    text = data.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != SIGNING_KEY_BYTES:
        raise ValueError(f"{path}: a signing key is {SIGNING_KEY_BYTES} raw bytes "
                         f"or {2 * SIGNING_KEY_BYTES} hex digits")
    return key


def refuse_unsigned(_mav, _msg_id: int) -> bool:
    """pymavlink's ``allow_unsigned_callback``: no message is accepted unsigned (not even a HEARTBEAT)."""
    return False


def signing_timestamp(unix_s: float) -> int:
    """The signing timestamp (10 us units since 2015-01-01 UTC) of a UNIX time; 0 for times before it."""
    return max(0, int((unix_s - MAVLINK_SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S))


def refresh_timestamp(signing, clock: Callable[[], float] = time.time) -> None:
    """Move a pymavlink ``MAVLinkSigning`` timestamp forward to ``clock()`` (UNIX s); never back."""
    if signing is not None and signing.secret_key is not None:
        signing.timestamp = max(signing.timestamp, signing_timestamp(clock()))


def enable(conn, key: bytes, signing=None):
    """Make the mavutil connection ``conn`` sign what it sends and refuse what is not signed with ``key``.

    ``signing`` is the state of an earlier connection of the same link (a reconnect): it is kept, so the
    outgoing timestamp never steps back and a replayed frame from before the reconnect is still refused.
    Returns the state in use (``conn.mav.signing``)."""
    if len(key) != SIGNING_KEY_BYTES:
        raise ValueError(f"a MAVLink 2 signing key is {SIGNING_KEY_BYTES} bytes, got {len(key)}")
    if signing is None:
        conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=refuse_unsigned)
    else:
        conn.mav.signing = signing
    refresh_timestamp(conn.mav.signing)
    return conn.mav.signing


def is_signature_refusal(msg) -> bool:
    """True for pymavlink's BAD_DATA of a frame refused by signing (unsigned or wrongly signed)."""
    return msg.get_type() == "BAD_DATA" and _SIGNATURE_REASON in str(getattr(msg, "reason", "")).lower()


def unsigned_frame(buf) -> bool:
    """True when the MAVLink frame at the start of ``buf`` is unsigned: MAVLink 1 (it cannot be signed), or
    MAVLink 2 without the IFLAG_SIGNED bit. Only a look at the header: a frame with the bit may still be
    wrongly signed (pymavlink's parse decides)."""
    if len(buf) > MAVLINK_V2_INCOMPAT_FLAGS_AT and buf[0] == mavlink.PROTOCOL_MARKER_V2:
        return not buf[MAVLINK_V2_INCOMPAT_FLAGS_AT] & mavlink.MAVLINK_IFLAG_SIGNED
    return len(buf) > 0 and buf[0] == mavlink.PROTOCOL_MARKER_V1
