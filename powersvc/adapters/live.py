"""Live MAVLink source: a pymavlink connection decoded into TelemetrySamples per vehicle.

``LiveSource(url)`` accepts pymavlink connection strings (``udpin:HOST:PORT``, ``udpout:``,
``tcp:HOST:PORT``, ``tcpin:``, a serial device ``/dev/ttyACM0[,baud]``). ``poll(timeout_s)`` is
non-blocking beyond ``timeout_s`` and returns the samples emitted meanwhile (any vehicle on the
link, ``sample.vehicle`` = system id). Garbage on the link is counted (``n_bad_data``) and
skipped. Stream links (tcp, serial) are re-opened after a loss with exponential backoff when
``reconnect`` is set. ``download_mission`` runs the MAVLink mission download protocol.
"""
from __future__ import annotations

import logging
import math
import select
import socket
import time
from dataclasses import dataclass
from typing import Callable

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters.mavlink_decode import mavlink, mavutil
from powersvc.core import units
from powersvc.samples import TelemetrySample

log = logging.getLogger(__name__)

#: Reconnect backoff: first retry after this, doubling up to the maximum (s).
RECONNECT_BACKOFF_MIN_S = 0.5
RECONNECT_BACKOFF_MAX_S = 10.0
#: Mission protocol: resend a request after this long without an answer (MAVLink mission
#: protocol default timeout is 1.5 s for items; shorter here since we retry).
MISSION_RETRY_S = 0.5
#: MAV_COMP_ID_MISSIONPLANNER: the component a ground-side reader identifies as by default.
GCS_COMPONENT = mavlink.MAV_COMP_ID_MISSIONPLANNER
#: Frames whose x/y are latitude/longitude (MAV_FRAME, common.xml).
_GLOBAL_FRAMES = frozenset(getattr(mavlink, n) for n in (
    "MAV_FRAME_GLOBAL", "MAV_FRAME_GLOBAL_RELATIVE_ALT", "MAV_FRAME_GLOBAL_INT",
    "MAV_FRAME_GLOBAL_RELATIVE_ALT_INT", "MAV_FRAME_GLOBAL_TERRAIN_ALT", "MAV_FRAME_GLOBAL_TERRAIN_ALT_INT")
    if hasattr(mavlink, n))


class MissionDownloadError(RuntimeError):
    """The vehicle did not complete the mission download in time (or refused it)."""


@dataclass(frozen=True, slots=True)
class MissionItemRecord:
    """One mission item. lat/lon NaN for non-global frames (x/y then local, see x_m/y_m)."""

    seq: int
    command: int
    frame: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    params: tuple[float, float, float, float] = (math.nan, math.nan, math.nan, math.nan)
    #: Local-frame x/y in m (MISSION_ITEM_INT: x/y * 1e-4 for local frames), NaN for global frames.
    x_m: float = math.nan
    y_m: float = math.nan

    @classmethod
    def from_message(cls, m) -> "MissionItemRecord":
        """From MISSION_ITEM_INT (x/y int: degE7 global, m*1e4 local) or MISSION_ITEM (float)."""
        is_int = type(m).id == mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT
        glob = m.frame in _GLOBAL_FRAMES
        if glob:
            lat = float(units.degE7_to_deg(m.x)) if is_int else float(m.x)
            lon = float(units.degE7_to_deg(m.y)) if is_int else float(m.y)
            x_m = y_m = math.nan
        else:
            lat = lon = math.nan
            # MISSION_ITEM_INT local frames: "x position in meters * 1e4" (common.xml).
            x_m = m.x * 1e-4 if is_int else float(m.x)
            y_m = m.y * 1e-4 if is_int else float(m.y)
        return cls(seq=int(m.seq), command=int(m.command), frame=int(m.frame), lat_deg=lat, lon_deg=lon,
                   alt_m=float(m.z), params=(float(m.param1), float(m.param2), float(m.param3), float(m.param4)),
                   x_m=x_m, y_m=y_m)


def _is_stream_url(url: str) -> bool:
    """tcp / serial links can be lost and re-opened; udp is connectionless."""
    return not url.startswith(("udp", "udpin", "udpout", "udpbcast", "mcast"))


class MissionDownload:
    """One mission download, advanced by the source's poll loop (it never blocks that loop):
    MISSION_REQUEST_LIST -> MISSION_COUNT -> (MISSION_REQUEST_INT -> MISSION_ITEM_INT)* -> MISSION_ACK.
    A request without an answer is re-sent every ``MISSION_RETRY_S``; the download fails when the
    vehicle has not answered for ``timeout_s`` (each answer restarts it, so a long mission on a slow
    radio still completes) or aborts it with a MISSION_ACK. ``finished`` tells when
    ``result()`` has the items (or raises ``MissionDownloadError``)."""

    def __init__(self, send: Callable[[object], None], mav, sysid: int, compid: int, mission_type: int,
                 timeout_s: float, now: float, *, own_system: int = 0, own_component: int = 0) -> None:
        self._send, self._mav = send, mav
        self.sysid, self.compid, self.mission_type = sysid, compid, mission_type
        # Answers addressed to another ground station on the link (its own transfer) are not ours;
        # 0 = broadcast (and "not known" for own ids) is accepted.
        self._own = (own_system, own_component)
        self.timeout_s = timeout_s
        self._deadline = now + timeout_s
        self._count: int | None = None
        self._items: list[MissionItemRecord] = []
        self._error: str | None = None
        self.finished = False
        self._request(now)

    def _request(self, now: float) -> None:
        if self._count is None:
            msg = self._mav.mission_request_list_encode(self.sysid, self.compid, self.mission_type)
        else:
            msg = self._mav.mission_request_int_encode(self.sysid, self.compid, len(self._items), self.mission_type)
        self._next_send = now + MISSION_RETRY_S
        try:
            self._send(msg)
        except (ConnectionError, OSError) as exc:  # link down for now: the next retry or the timeout decides
            log.debug("vehicle %d: mission request not sent (%s)", self.sysid, exc)

    def _done(self, error: str | None = None) -> None:
        self._error, self.finished = error, True
        if error is None:
            try:
                self._send(self._mav.mission_ack_encode(self.sysid, self.compid, mavlink.MAV_MISSION_ACCEPTED,
                                                        self.mission_type))
            except (ConnectionError, OSError) as exc:  # the items are ours; the vehicle times out on its side
                log.debug("vehicle %d: mission ACK not sent (%s)", self.sysid, exc)

    def on_message(self, msg, now: float) -> None:
        if self.finished or msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != self.compid \
                or getattr(msg, "mission_type", 0) != self.mission_type:
            return
        for target, own in ((getattr(msg, "target_system", 0), self._own[0]),
                            (getattr(msg, "target_component", 0), self._own[1])):
            if target and own and target != own:
                return
        typ = msg.get_type()
        if typ == "MISSION_COUNT" and self._count is None:
            self._deadline = now + self.timeout_s
            self._count = int(msg.count)
            if self._count == 0:
                self._done()
            else:
                self._request(now)
        elif typ == "MISSION_ITEM_INT" and self._count is not None and msg.seq == len(self._items):
            self._deadline = now + self.timeout_s
            self._items.append(MissionItemRecord.from_message(msg))
            if len(self._items) == self._count:
                self._done()
            else:
                self._request(now)
        elif typ == "MISSION_ACK":  # an error answer to the list request too (e.g. MAV_MISSION_UNSUPPORTED)
            self._done(f"vehicle {self.sysid}: download aborted by MISSION_ACK type {msg.type}")

    def cancel(self, reason: str) -> None:
        """End the download now with ``reason`` as its error (no ACK is sent)."""
        if not self.finished:
            self._error, self.finished = reason, True

    def tick(self, now: float) -> None:
        if self.finished:
            return
        if now >= self._deadline:
            self._done(f"vehicle {self.sysid}: no MISSION_COUNT within {self.timeout_s} s" if self._count is None
                       else f"vehicle {self.sysid}: item {len(self._items)}/{self._count} not received within "
                            f"{self.timeout_s} s of the previous answer")
        elif now >= self._next_send:
            self._request(now)

    def result(self) -> list[MissionItemRecord]:
        if not self.finished:
            raise MissionDownloadError(f"vehicle {self.sysid}: download still in progress")
        if self._error is not None:
            raise MissionDownloadError(self._error)
        return list(self._items)


class LiveSource:
    """Telemetry from a live MAVLink link, decoded per vehicle (system id)."""

    def __init__(self, url: str, *, source_system: int = 255, source_component: int = GCS_COMPONENT,
                 dialect: str = md.DIALECT, stale_after_s: float = 2.0, reconnect: bool = True,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.url = url
        self.source_system = source_system
        self.source_component = source_component
        self.dialect = dialect
        self.stale_after_s = stale_after_s
        self.reconnect = reconnect
        self.clock = clock
        self.decoder = md.MavlinkDecoder()
        self.n_bad_data = 0
        self.n_messages = 0
        self.n_reconnects = 0
        self._last_rx: dict[str, float] = {}  # vehicle -> clock() of its last message
        self._pending: list[TelemetrySample] = []  # samples decoded while inside download_mission
        self._downloads: dict[int, MissionDownload] = {}  # in progress, by system id
        self._backoff_s = RECONNECT_BACKOFF_MIN_S
        self._next_attempt = 0.0
        self.conn = None
        self._datagram = not _is_stream_url(url)
        self._open()

    # ------------------------------------------------------------------ connection
    def _open(self) -> None:
        self.conn = mavutil.mavlink_connection(
            self.url, source_system=self.source_system, source_component=self.source_component,
            # retries=0: one connect attempt; our own backoff handles the rest without blocking poll().
            dialect=self.dialect, autoreconnect=False, retries=0)
        self.conn.mav.robust_parsing = True
        self._backoff_s = RECONNECT_BACKOFF_MIN_S

    @property
    def mav(self):
        """The pymavlink MAVLink codec of the connection (for ``.mav.xxx_send``)."""
        return self.conn.mav if self.conn is not None else None

    @property
    def connected(self) -> bool:
        return self.conn is not None

    def _link_lost(self, why: str) -> None:
        log.warning("%s: link lost (%s)%s", self.url, why,
                    f", reconnecting in {self._backoff_s:.1f} s" if self.reconnect else "")
        self._close_conn()
        self._next_attempt = self.clock() + self._backoff_s

    def _close_conn(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError as e:
                log.debug("close: %s", e)
            self.conn = None

    def _try_reconnect(self) -> None:
        if not self.reconnect or self.clock() < self._next_attempt:
            return
        try:
            self._open()
        except (OSError, ValueError) as e:  # refused / device missing: back off and retry later
            self._backoff_s = min(self._backoff_s * 2.0, RECONNECT_BACKOFF_MAX_S)
            self._next_attempt = self.clock() + self._backoff_s
            log.warning("%s: reconnect failed (%s); next try in %.1f s", self.url, e, self._backoff_s)
            return
        self.n_reconnects += 1
        log.info("%s: reconnected (#%d)", self.url, self.n_reconnects)

    def close(self) -> None:
        self._close_conn()

    def __enter__(self) -> "LiveSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ receiving
    def _wait_readable(self, timeout_s: float) -> bool:
        fd = getattr(self.conn, "fd", None)
        if fd is None:  # no selectable fd (some serial backends): short sleep instead
            time.sleep(min(timeout_s, 0.01))
            return True
        try:
            r, _, _ = select.select([fd], [], [], max(0.0, timeout_s))
        except (OSError, ValueError) as e:
            self._link_lost(f"select: {e}")
            return False
        if r and isinstance(getattr(self.conn, "port", None), socket.socket) and \
                self.conn.port.type == socket.SOCK_STREAM:
            try:  # readable with 0 bytes = the peer closed the TCP stream
                if self.conn.port.recv(1, socket.MSG_PEEK) == b"":
                    self._link_lost("EOF")
                    return False
            except BlockingIOError:
                return False
            except OSError as e:
                self._link_lost(str(e))
                return False
        return bool(r)

    def _recv_datagram_msgs(self) -> list | None:
        """UDP: parse one datagram on its own. A MAVLink packet never spans datagrams, so bytes left
        over from a previous (garbage) datagram are dropped instead of eating the next real packet."""
        s = self.conn.recv()
        if not s:
            return None
        mav = self.conn.mav
        if mav.buf_len() > 0:
            self.n_bad_data += 1
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        msgs = mav.parse_buffer(s) or []
        for m in msgs:
            self.conn.post_message(m)
        return msgs

    def _next_msgs(self) -> list | None:
        if self._datagram:
            return self._recv_datagram_msgs()
        m = self.conn.recv_msg()
        return None if m is None else [m]

    def _drain(self, out: list[TelemetrySample]) -> None:
        """Read every message currently buffered; decode; append samples."""
        while self.conn is not None:
            try:
                msgs = self._next_msgs()
            except mavlink.MAVError as e:  # bad CRC / framing with robust parsing off somewhere
                self.n_bad_data += 1
                log.debug("bad data: %s", e)
                continue
            except OSError as e:
                if _is_stream_url(self.url):
                    self._link_lost(str(e))
                else:
                    log.debug("udp recv: %s", e)
                return
            if msgs is None:
                return
            for msg in msgs:
                self._handle(msg, out)

    def _handle(self, msg, out: list[TelemetrySample] | None) -> None:
        if msg.get_type() == "BAD_DATA":
            self.n_bad_data += 1
            return
        self.n_messages += 1
        now = self.clock()
        s = self.decoder.decode(msg, now)
        try:
            veh = str(msg.get_srcSystem())
        except (AttributeError, TypeError):
            return
        if type(msg).id in md.USED_MSG_IDS and msg.get_srcComponent() == self.decoder.autopilot_component:
            self._last_rx[veh] = now
        if self._downloads:
            dl = self._downloads.get(msg.get_srcSystem())
            if dl is not None:
                dl.on_message(msg, now)
        if s is not None and out is not None:
            out.append(s)

    def _tick_downloads(self) -> None:
        if self._downloads:
            now = self.clock()
            for sysid, dl in list(self._downloads.items()):
                dl.tick(now)
                if dl.finished:
                    del self._downloads[sysid]

    def poll(self, timeout_s: float = 0.0) -> list[TelemetrySample]:
        """Samples emitted within ``timeout_s`` (returns early when some arrived)."""
        out = self._pending
        self._pending = []
        deadline = self.clock() + max(0.0, timeout_s)
        while True:
            if self.conn is None:
                self._try_reconnect()
                if self.conn is None:
                    self._tick_downloads()
                    rest = deadline - self.clock()
                    if rest > 0:
                        time.sleep(min(rest, 0.05))
                        continue
                    return out
            self._drain(out)
            self._tick_downloads()
            rest = deadline - self.clock()
            if out or rest <= 0:
                return out
            self._wait_readable(min(rest, 0.05))

    def pending(self) -> bool:
        """True when samples or link input wait to be read (a select with no timeout; links without a
        selectable descriptor report False). The service runs its forward models only when this is
        False, so that a message never waits behind one."""
        if self._pending:
            return True
        fd = getattr(self.conn, "fd", None) if self.conn is not None else None
        if fd is None:
            return False
        try:
            r, _, _ = select.select([fd], [], [], 0.0)
        except (OSError, ValueError):
            return True  # let poll() find out and handle the link loss
        return bool(r)

    # ------------------------------------------------------------------ state
    @property
    def vehicles(self) -> list[str]:
        return sorted(self._last_rx)

    def last_seen(self, vehicle: str | int) -> float:
        return self._last_rx.get(str(vehicle), math.nan)

    def stale(self, vehicle: str | int, now: float | None = None) -> bool:
        """True when no telemetry came from ``vehicle`` for more than ``stale_after_s`` (or never)."""
        t = self._last_rx.get(str(vehicle))
        if t is None:
            return True
        return ((self.clock() if now is None else now) - t) > self.stale_after_s

    def segment(self, vehicle: str | int) -> int:
        """Segment index of a vehicle (increments at each detected reboot / clock step back)."""
        a = self.decoder.assemblers.get(int(vehicle))
        return a.segment if a is not None else 0

    # ------------------------------------------------------------------ sending
    def send(self, msg) -> None:
        """Send a pymavlink message object on the link (with our source system/component)."""
        if self.conn is None:
            raise ConnectionError(f"{self.url}: not connected")
        self.conn.mav.send(msg)

    # ------------------------------------------------------------------ mission download
    def start_mission_download(self, sysid: int, timeout_s: float = 10.0, *, compid: int = md.AUTOPILOT_COMPONENT,
                               mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION) -> MissionDownload:
        """Start downloading ``sysid``'s mission; ``poll()`` advances it (see :class:`MissionDownload`).
        A download already running for that vehicle is replaced (it ends with an error)."""
        if self.conn is None:
            raise ConnectionError(f"{self.url}: not connected")
        old = self._downloads.pop(sysid, None)
        if old is not None:
            old.cancel(f"vehicle {sysid}: replaced by a new download")
        dl = MissionDownload(self.send, self.mav, sysid, compid, mission_type, timeout_s, self.clock(),
                             own_system=self.source_system, own_component=self.source_component)
        if not dl.finished:
            self._downloads[sysid] = dl
        return dl

    def download_mission(self, sysid: int, timeout_s: float = 10.0, *, compid: int = md.AUTOPILOT_COMPONENT,
                         mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION) -> list[MissionItemRecord]:
        """The mission of ``sysid``, blocking until it is downloaded (raises ``MissionDownloadError``
        when the vehicle stops answering for ``timeout_s``). Telemetry received meanwhile is kept for
        the next ``poll()``."""
        dl = self.start_mission_download(sysid, timeout_s, compid=compid, mission_type=mission_type)
        kept: list[TelemetrySample] = []
        while not dl.finished:
            kept.extend(self.poll(min(MISSION_RETRY_S, timeout_s)))
        self._pending = kept + self._pending
        return dl.result()
