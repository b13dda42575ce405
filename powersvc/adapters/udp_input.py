"""UDP input shared fairly between vehicles (docs/service.md, "Load, admission and eviction").

Before the expensive pymavlink parse a datagram is looked at cheaply (``header_sysid``: its first
frame's system id) and queued in its source's lane (``DatagramLanes``): a source is a system id and
a sender address whose message was accepted, with its own queue and frame quota (token bucket);
datagrams of no known source wait in one shared lane. The parse takes the lanes one datagram each in
turn (round-robin), so that a saturated loop still serves every vehicle its share.
"""
from __future__ import annotations

from collections import deque
from typing import Any, Iterator

__all__ = [
    "LANE_MAX_DATAGRAMS",
    "MAVLINK_V1_STX",
    "MAVLINK_V1_SYSID_AT",
    "MAVLINK_V2_STX",
    "MAVLINK_V2_SYSID_AT",
    "MAX_SOURCES_PER_VEHICLE",
    "PARSE_BUDGET",
    "UDP_MAX_PAYLOAD",
    "UDP_RCVBUF_BYTES",
    "UDP_READ_BUDGET",
    "UNKNOWN_SOURCE",
    "VEHICLE_BURST_FRAMES",
    "VEHICLE_MAX_FRAMES_S",
    "DatagramLanes",
    "header_sysid",
]

#: MAVLink start bytes and the offset of the system id in each header (MAVLink serialization:
#: v2 frame STX 0xFD, len, incompat, compat, seq, sysid; v1 frame STX 0xFE, len, seq, sysid).
MAVLINK_V2_STX, MAVLINK_V2_SYSID_AT = 0xFD, 5
MAVLINK_V1_STX, MAVLINK_V1_SYSID_AT = 0xFE, 3
#: Datagrams read from a UDP socket per poll at most. Reading and dropping one costs ~1-2 us; the
#: bound keeps one loop step short under any flood (at 20 000 datagrams/s and a ~5 ms step there
#: are ~100 waiting), while reading far faster than any flood arrives keeps the kernel's buffer
#: from overflowing and dropping the good vehicle's datagrams with the rest.
UDP_READ_BUDGET = 2048
#: Frames parsed per poll at most (a datagram counts the frames it held; pymavlink's parse, our decode
#: and the engine update cost ~10-200 us per frame), datagrams taken one per vehicle in turn, so that a
#: saturated loop still serves every vehicle its share.
PARSE_BUDGET = 64
#: Per-vehicle quota of MAVLink frames parsed per second (token bucket: a datagram needs a token to be
#: queued, and pays for each further frame it held once parsed) and its burst. The busiest
#: stock stream set, PX4's "onboard" mode (mavlink_main.cpp, MAVLINK_MODE_ONBOARD: ATTITUDE 100 Hz,
#: HIGHRES_IMU 50, ATTITUDE_QUATERNION 50, LOCAL_POSITION_NED 30, ODOMETRY 30 and some twenty
#: streams at 10 Hz or less), sends ~400 messages/s: 2.5 x that leaves room for a router merging
#: streams; what is beyond is not a vehicle's telemetry.
VEHICLE_MAX_FRAMES_S = 1000.0
VEHICLE_BURST_FRAMES = 500.0
#: Accepted datagrams waiting to be parsed, per vehicle (and for the one lane of not yet admitted
#: system ids): a quarter second of the quota; beyond it the loop is saturated and they are dropped.
LANE_MAX_DATAGRAMS = 256
#: Sender addresses that get their own queue and quota per system id: a vehicle heard directly,
#: through a router and through a companion's relay is three; further senders share the lane of
#: unknown traffic (parsed in their turn, not refused).
MAX_SOURCES_PER_VEHICLE = 4
#: Quota key of the datagrams of a system id from no known source (the shared lane).
UNKNOWN_SOURCE = "unknown"
#: Receive buffer asked for a UDP link (bytes): at a 20 000 datagrams/s flood a small datagram takes
#: ~1 kB of kernel memory (skb truesize), so 4 MiB absorbs ~0.2 s of it while the loop runs a
#: forward model. Linux caps it at net.core.rmem_max (socket(7)); the value granted is logged.
UDP_RCVBUF_BYTES = 4 * 1024 * 1024
#: Largest UDP payload (IPv4: 65535 - 8 UDP - 20 IP header bytes).
UDP_MAX_PAYLOAD = 65507


def header_sysid(buf) -> int | None:
    """The system id of the MAVLink frame at the start of ``buf`` (bytes-like), or None when ``buf``
    does not start with a MAVLink v1/v2 header. Only a look at the header: no CRC, no signature."""
    n = len(buf)
    if n > MAVLINK_V2_SYSID_AT and buf[0] == MAVLINK_V2_STX:
        return buf[MAVLINK_V2_SYSID_AT]
    if n > MAVLINK_V1_SYSID_AT and buf[0] == MAVLINK_V1_STX:
        return buf[MAVLINK_V1_SYSID_AT]
    return None


class DatagramLanes:
    """The queues and quotas of the datagrams waiting to be parsed (module docstring).

    A quota key is a source (system id, sender address), or (system id, ``UNKNOWN_SOURCE``) for that
    id's datagrams from no known source. ``quota_scale`` multiplies the per-source quota and burst
    (``VEHICLE_MAX_FRAMES_S``, ``VEHICLE_BURST_FRAMES``): a simulator sped up N times sends N times a
    vehicle's telemetry.
    """

    def __init__(self, quota_scale: float = 1.0) -> None:
        #: Per-source quota (frames/s) and burst.
        self.quota_frames_s = VEHICLE_MAX_FRAMES_S * quota_scale
        self._quota_burst = VEHICLE_BURST_FRAMES * quota_scale
        # A source has its own queue and quota, so that frames forged with its id from elsewhere
        # (refused by signing, say) neither fill its queue nor spend its quota.
        self._lanes: dict[tuple, deque] = {}  # source -> datagrams waiting to be parsed
        self._n_sources: dict[int, int] = {}  # system id -> its sources
        self._newcomers: deque = deque()  # datagrams of no known source (new ids, unknown senders)
        self._tokens: dict[tuple, tuple[float, float]] = {}  # quota key -> (tokens, clock() of refill)
        self._rr = 0  # round-robin start of the parse phase

    def knows(self, sysid: int, addr: Any) -> bool:
        """Whether (``sysid``, ``addr``) is a known source (its own lane)."""
        return (sysid, addr) in self._lanes

    def offer(self, sysid: int, addr: Any, data: bytes, now: float) -> str | None:
        """Queue one datagram of ``sysid`` from ``addr`` (in its source's lane, else the shared one)
        if its quota has a token and its lane room; else the drop reason (``over_quota``, ``backlog``)."""
        key = (sysid, addr)
        lane = self._lanes.get(key)
        if lane is None:
            lane, key = self._newcomers, (sysid, UNKNOWN_SOURCE)
        if not self._take_token(key, now):
            return "over_quota"
        if len(lane) >= LANE_MAX_DATAGRAMS:
            return "backlog"
        lane.append((key, data, addr))
        return None

    def _take_token(self, key: tuple, now: float) -> bool:
        """Spend one parse token of a quota key (token bucket, ``quota_frames_s``)."""
        burst = self._quota_burst
        tokens, t = self._tokens.get(key, (burst, now))
        tokens = min(burst, tokens + (now - t) * self.quota_frames_s)
        if tokens < 1.0:
            self._tokens[key] = (tokens, now)
            return False
        self._tokens[key] = (tokens - 1.0, now)
        return True

    def overdrawn(self, key: tuple) -> bool:
        """The key's earlier datagrams held more frames than it had tokens: its next ones wait for
        the refill (dropped when their turn comes)."""
        return self._tokens.get(key, (0.0, 0.0))[0] < 0.0

    def charge(self, key: tuple, n: int, now: float) -> None:
        """Spend ``n`` more tokens (frames beyond the first of a datagram: the quota counts frames, a
        datagram packed with frames costs what it holds). May go below zero: the next datagrams of
        that key wait for the refill."""
        tokens, t = self._tokens.get(key, (self._quota_burst, now))
        self._tokens[key] = (tokens - n, t)

    def in_turn(self) -> Iterator[tuple[tuple, bytes, Any, bool]]:
        """The queued datagrams in parse order, one per lane in turn (the first lane rotating from one
        call to the next): (quota key, datagram, sender address, from the shared lane). Stop taking
        when the parse budget is spent: the rest stays queued."""
        lanes = [q for q in self._lanes.values() if q]
        if self._newcomers:
            lanes.append(self._newcomers)
        while lanes:
            k = self._rr % len(lanes)
            self._rr += 1
            for lane in lanes[k:] + lanes[:k]:
                key, data, addr = lane.popleft()
                yield key, data, addr, lane is self._newcomers
            lanes = [q for q in lanes if q]

    def add_source(self, sysid: int, addr: Any, key: tuple) -> None:
        """A message of admitted ``sysid`` from ``addr`` was accepted: give that sender its own lane and
        quota (what it had spent as an unknown sender comes along), up to ``MAX_SOURCES_PER_VEHICLE``."""
        src = (sysid, addr)
        if src in self._lanes or self._n_sources.get(sysid, 0) >= MAX_SOURCES_PER_VEHICLE:
            return
        self._lanes[src] = deque()
        self._n_sources[sysid] = self._n_sources.get(sysid, 0) + 1
        if key[0] == sysid and key in self._tokens:
            self._tokens[src] = self._tokens[key]

    def backlog(self) -> int:
        """Datagrams queued and not parsed yet."""
        return sum(len(q) for q in self._lanes.values()) + len(self._newcomers)

    def forget(self, sysid: int) -> None:
        """Drop the lanes and quotas of ``sysid`` (its datagrams in the shared lane stay queued)."""
        for table in (self._lanes, self._tokens):
            for key in [k for k in table if k[0] == sysid]:
                del table[key]
        self._n_sources.pop(sysid, None)
