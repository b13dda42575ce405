"""Live MAVLink source: a pymavlink connection decoded into TelemetrySamples per vehicle.

``LiveSource(url)`` accepts pymavlink connection strings (``udpin:HOST:PORT``, ``udpout:``,
``tcp:HOST:PORT``, ``tcpin:``, a serial device ``/dev/ttyACM0[,baud]``). ``poll(timeout_s)`` is
non-blocking beyond ``timeout_s`` and returns the samples emitted meanwhile (any vehicle on the
link, ``sample.vehicle`` = system id). Garbage on the link is counted (``n_bad_data``) and
skipped. Stream links (tcp, serial) are re-opened after a loss with exponential backoff when
``reconnect`` is set. ``download_mission`` runs the MAVLink mission download protocol.

Input is bounded and shared fairly (docs/service.md, "Load, admission and eviction"): each poll
reads at most ``UDP_READ_BUDGET`` datagrams (stream links: ``STREAM_MSGS_PER_POLL`` messages) and
parses at most ``PARSE_BUDGET`` frames of them, one datagram per source (system id and sender
address) in turn. Before the expensive pymavlink parse, a datagram is looked at cheaply (its first
MAVLink frame's system id) and dropped when that id is refused (``allow_sysids``), new while
``max_vehicles`` ids are served, over its source's quota, or when it is not MAVLink at all;
``drops`` counts each reason. A system id is admitted by its first frame that parses; ``expire()``
lets go of the ids silent for ``evict_after_s``.

With ``signing_key`` (MAVLink 2 signing, see :mod:`powersvc.adapters.mavlink_signing`) every frame that is
not signed with that key is refused before decoding, counted in ``n_rejected_signature`` (by reason in
``signature_drops``, logged rate-limited), and what we send is signed; the signing state survives a
reconnect (``signing``, shared with the companion output).
"""
from __future__ import annotations

import errno
import logging
import math
import select
import socket
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Iterable

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters import mavlink_signing as msig
from powersvc.adapters.mavlink_decode import mavlink, mavutil
from powersvc.adapters.source import MissionDownloader, OutputLink
from powersvc.config import DEFAULT_EVICT_AFTER_S, DEFAULT_MAX_VEHICLES
from powersvc.core import units
from powersvc.core.limits import DropCounter
from powersvc.samples import MissionProgress, TelemetrySample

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

# --- load bounds (docs/service.md, "Load, admission and eviction") -------------------------------
#: MAVLink start bytes and the offset of the system id in each header (MAVLink serialization:
#: v2 frame STX 0xFD, len, incompat, compat, seq, sysid; v1 frame STX 0xFE, len, seq, sysid).
MAVLINK_V2_STX, MAVLINK_V2_SYSID_AT = 0xFD, 5
MAVLINK_V1_STX, MAVLINK_V1_SYSID_AT = 0xFE, 3
#: Datagrams read from a UDP socket per poll at most. Reading and dropping one costs ~1-2 us; the
#: bound keeps one loop step short under any flood (at 20 000 datagrams/s and a ~5 ms step there
#: are ~100 waiting), while reading far faster than any flood arrives keeps the kernel's buffer
#: from overflowing and dropping the good vehicle's datagrams with the rest.
UDP_READ_BUDGET = 2048
#: MAVLink messages read per poll at most on a stream link (tcp, serial): the same bound for bytes.
STREAM_MSGS_PER_POLL = 256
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
_UNKNOWN_SOURCE = "unknown"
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


class LinkInUseError(OSError):
    """The UDP port of a ``udpin`` link is bound by another socket (another ``powersvc run``?)."""


def _udpin_address(url: str) -> tuple[str, int] | None:
    """(host, port) of a ``udpin:HOST:PORT`` / ``udp:HOST:PORT`` (listening) URL, else None."""
    for prefix in ("udpin:", "udp:"):
        if url.startswith(prefix):
            host, _, port = url[len(prefix):].rpartition(":")
            try:
                return host, int(port)
            except ValueError:
                return None
    return None


def _check_port_free(host: str, port: int) -> None:
    """Raise LinkInUseError when another socket holds (host, port). pymavlink binds udpin with
    SO_REUSEADDR, and on Linux two sockets that both set it may bind the same UDP port (the datagrams
    then go to one of them): a second instance would start silently. A bind without it fails while
    any socket holds the port."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, port))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise LinkInUseError(exc.errno, f"UDP port {host}:{port} is already in use (another powersvc run "
                                            "on this port?)") from None
        raise
    finally:
        probe.close()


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


class LiveLink:
    """The connection of a ``LiveSource`` as an ``OutputLink``: what the companion outputs write
    goes out on whichever connection is open (a reconnect keeps it), signed with its state."""

    def __init__(self, source: "LiveSource") -> None:
        self._source = source

    @property
    def signing(self):
        """The pymavlink signing state of the link (None: unsigned)."""
        return self._source.signing

    def write(self, buf: bytes) -> None:
        conn = self._source.conn
        if conn is None:
            raise ConnectionError("link down")
        conn.write(buf)


class LiveSource:
    """Telemetry from a live MAVLink link, decoded per vehicle (system id); a ``Source``
    (:mod:`powersvc.adapters.source`) with a link, mission downloads and admission."""

    def __init__(self, url: str, *, source_system: int = 255, source_component: int = GCS_COMPONENT,
                 dialect: str = md.DIALECT, stale_after_s: float = 2.0, reconnect: bool = True,
                 clock: Callable[[], float] = time.monotonic, max_vehicles: int = DEFAULT_MAX_VEHICLES,
                 evict_after_s: float = DEFAULT_EVICT_AFTER_S, allow_sysids: Iterable[int] = (),
                 quota_scale: float = 1.0,
                 signing_key: bytes | None = None) -> None:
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
        #: MAVLink 2 signing: the key, the pymavlink signing state (None: unsigned link), frames refused.
        self._signing_key = signing_key
        self.signing = None
        self.n_rejected_signature = 0
        self.signature_drops = DropCounter(f"{url}: MAVLink signing", clock=clock, logger=log)
        self._signing_vehicles: set[int] = set()  # without a key: system ids seen signing (told once)
        self._last_rx: dict[str, float] = {}  # vehicle -> clock() of its last message
        self._pending: list[TelemetrySample] = []  # samples decoded while inside download_mission
        self._downloads: dict[int, MissionDownload] = {}  # in progress, by system id
        self._backoff_s = RECONNECT_BACKOFF_MIN_S
        self._next_attempt = 0.0
        # Admission and fairness (module docstring): what was refused, by reason.
        self.max_vehicles = int(max_vehicles)
        self.evict_after_s = float(evict_after_s)
        self.allow_sysids = frozenset(int(x) for x in allow_sysids) or None
        self.drops = DropCounter(f"mavlink {url}")
        #: Per-source quota (frames/s) and burst: ``VEHICLE_MAX_FRAMES_S`` x ``quota_scale`` (a simulator
        #: sped up N times sends N times a vehicle's telemetry: the demo scales the quota with it).
        self.quota_frames_s = VEHICLE_MAX_FRAMES_S * quota_scale
        self._quota_burst = VEHICLE_BURST_FRAMES * quota_scale
        self._admitted: dict[int, float] = {}  # system id -> clock() of its last accepted message
        # A source is (system id, sender address) once a message of it parsed and was accepted: its own
        # queue and quota, so that frames forged with its id from elsewhere (refused by signing, say)
        # neither fill its queue nor spend its quota. The rest waits in one shared lane.
        self._lanes: dict[tuple, deque] = {}  # source -> datagrams waiting to be parsed
        self._n_sources: dict[int, int] = {}  # system id -> its sources
        self._newcomers: deque = deque()  # datagrams of no known source (new ids, unknown senders)
        self._tokens: dict[tuple, tuple[float, float]] = {}  # quota key -> (tokens, clock() of refill)
        self._rr = 0  # round-robin start of the parse phase
        self._rxbuf = bytearray(UDP_MAX_PAYLOAD)
        self._rxview = memoryview(self._rxbuf)
        self._sock: socket.socket | None = None
        self.conn = None
        self._datagram = not _is_stream_url(url)
        self._link = LiveLink(self)
        self._open()

    # ------------------------------------------------------------------ Source capabilities
    @property
    def link(self) -> OutputLink:
        """The connection as an output link (companion outputs)."""
        return self._link

    @property
    def missions(self) -> MissionDownloader:
        """This source runs the mission downloads (``start_mission_download``)."""
        return self

    @property
    def length(self) -> None:
        """A live link has no known length."""
        return None

    @property
    def skipped_bytes(self) -> int:
        """Garbage is counted by datagram or frame (``n_bad_data``), not by byte."""
        return 0

    def _assembler(self, vehicle: str | int) -> md.SampleAssembler | None:
        try:
            return self.decoder.assemblers.get(int(vehicle))
        except ValueError:  # not a system id
            return None

    def mission_progress(self, vehicle: str | int) -> MissionProgress | None:
        """The vehicle's last MISSION_CURRENT (its total: the last one reported), None before any."""
        a = self._assembler(vehicle)
        return a.mission_progress if a is not None else None

    def decode_drops(self, vehicle: str | int) -> dict[str, int]:
        """What the decoder refused from ``vehicle`` (by message and reason) before any sample was made."""
        a = self._assembler(vehicle)
        return dict(a.drop_counts) if a is not None else {}

    # ------------------------------------------------------------------ connection
    def _open(self) -> None:
        listen = _udpin_address(self.url)
        if listen is not None:
            _check_port_free(*listen)
        conn = mavutil.mavlink_connection(
            self.url, source_system=self.source_system, source_component=self.source_component,
            # retries=0: one connect attempt; our own backoff handles the rest without blocking poll().
            dialect=self.dialect, autoreconnect=False, retries=0)
        conn.mav.robust_parsing = True
        if self._signing_key is not None:  # before the first read, also after a reconnect
            self.signing = msig.enable(conn, self._signing_key, self.signing)
        self.conn = conn
        self._backoff_s = RECONNECT_BACKOFF_MIN_S
        port = getattr(self.conn, "port", None)
        self._sock = port if isinstance(port, socket.socket) and port.type == socket.SOCK_DGRAM else None
        if self._sock is not None:
            self._setup_udp_socket(listen is not None)

    def _setup_udp_socket(self, bound_here: bool) -> None:
        s = self._sock
        if bound_here:
            # Bound now: take SO_REUSEADDR back, so that no later socket can share the port with us.
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 0)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
        except OSError as exc:
            log.warning("%s: receive buffer not enlarged (%s)", self.url, exc)
        # Linux reports twice the granted size (the kernel's bookkeeping share, socket(7)).
        log.info("%s: UDP receive buffer %d bytes", self.url, s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))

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
        self._sock = None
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

    # --- datagram links: cheap read and admission, then a bounded, fair parse ---------------------
    def _read_datagram(self) -> tuple[object, object] | None:
        """One datagram (a memoryview into the receive buffer, valid until the next read; and the
        sender's address), or None when none is waiting."""
        if self._sock is None:  # a datagram link that is not a plain UDP socket (multicast): pymavlink reads
            data = self.conn.recv()
            return (memoryview(bytes(data)) if isinstance(data, str) else memoryview(data), None) if data else None
        try:
            n, addr = self._sock.recvfrom_into(self._rxbuf)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            # ConnectionRefused: udpout after an ICMP port unreachable (pymavlink treats it as no data)
            return None
        return self._rxview[:n], addr

    def _take_token(self, key: tuple, now: float) -> bool:
        """Spend one parse token of a source, or of a system id's unknown senders (token bucket,
        ``quota_frames_s``)."""
        burst = self._quota_burst
        tokens, t = self._tokens.get(key, (burst, now))
        tokens = min(burst, tokens + (now - t) * self.quota_frames_s)
        if tokens < 1.0:
            self._tokens[key] = (tokens, now)
            return False
        self._tokens[key] = (tokens - 1.0, now)
        return True

    def _charge(self, key: tuple, n: int) -> None:
        """Spend ``n`` more tokens (frames beyond the first of a datagram: the quota counts frames, a
        datagram packed with frames costs what it holds). May go below zero: the next datagrams of
        that key wait for the refill."""
        tokens, t = self._tokens.get(key, (self._quota_burst, self.clock()))
        self._tokens[key] = (tokens - n, t)

    def _read_datagrams(self) -> None:
        """Read what the socket holds (at most ``UDP_READ_BUDGET``) and queue what may be parsed."""
        now = self.clock()
        allow = self.allow_sysids
        lanes = self._lanes
        for _ in range(UDP_READ_BUDGET):
            got = self._read_datagram()
            if got is None:
                return
            data, addr = got
            sysid = header_sysid(data)
            if sysid is None:
                self.n_bad_data += 1
                self.drops.drop("not_mavlink", f"{len(data)} bytes not starting with a MAVLink header")
                continue
            if self.signing is not None and msig.unsigned_frame(data):
                self._count_refused(data)  # before any quota: an unsigned flood under a real id costs it nothing
                continue
            if allow is not None and sysid not in allow:
                self.drops.drop("allowlist", f"system id {sysid} not in --allow-sysid")
                continue
            key = (sysid, addr)
            lane = lanes.get(key)
            if lane is None:
                if sysid not in self._admitted and len(self._admitted) >= self.max_vehicles:
                    self.drops.drop("max_vehicles", f"system id {sysid}: {self.max_vehicles} vehicles served already")
                    continue
                lane, key = self._newcomers, (sysid, _UNKNOWN_SOURCE)
            if not self._take_token(key, now):
                self.drops.drop("over_quota", f"system id {sysid} above {self.quota_frames_s:g} frames/s")
                continue
            if len(lane) >= LANE_MAX_DATAGRAMS:
                self.drops.drop("backlog", f"system id {sysid}: {LANE_MAX_DATAGRAMS} datagrams waiting to be parsed")
                continue
            lane.append((key, bytes(data), addr))

    def _parse_datagram(self, data: bytes) -> list:
        """Parse one datagram on its own (as pymavlink's udp recv_msg would). A MAVLink packet never
        spans datagrams, so bytes left over from a previous (garbage) datagram are dropped instead
        of eating the next real packet."""
        conn = self.conn
        mav = conn.mav
        if mav.buf_len() > 0:
            self.n_bad_data += 1
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        msgs = mav.parse_buffer(data) or []
        for m in msgs:
            conn.post_message(m)
        return msgs

    def _parse_lanes(self, out: list[TelemetrySample]) -> None:
        """Parse queued datagrams, one per lane in turn (round-robin), up to ``PARSE_BUDGET`` frames."""
        lanes = [q for q in self._lanes.values() if q]
        if self._newcomers:
            lanes.append(self._newcomers)
        budget = PARSE_BUDGET
        while lanes and budget > 0 and self.conn is not None:
            k = self._rr % len(lanes)
            self._rr += 1
            for lane in lanes[k:] + lanes[:k]:
                if budget <= 0 or self.conn is None:
                    break
                key, data, addr = lane.popleft()
                if self._tokens.get(key, (0.0, 0.0))[0] < 0.0:  # its earlier datagrams held many frames
                    self.drops.drop("over_quota", f"system id {key[0]} above {self.quota_frames_s:g} frames/s")
                    continue
                budget -= 1
                try:
                    msgs = self._parse_datagram(data)
                except mavlink.MAVError as e:  # bad CRC / framing with robust parsing off somewhere
                    self.n_bad_data += 1
                    log.debug("bad data: %s", e)
                    continue
                if len(msgs) > 1:
                    self._charge(key, len(msgs) - 1)
                    budget -= len(msgs) - 1
                accepted = False
                for msg in msgs:
                    if self._handle(msg, out):
                        accepted = True
                        if lane is self._newcomers:
                            self._add_source(msg.get_srcSystem(), addr, key)
                if accepted:
                    self._note_client(addr)
            lanes = [q for q in lanes if q]

    def _note_client(self, addr) -> None:
        """pymavlink's udpin sends what we write to every client it heard (its recv notes them): here
        only senders of accepted messages count (with signing: validly signed ones), so our requests
        never go to a flood's address."""
        conn = self.conn
        if addr is None:
            return
        if getattr(conn, "udp_server", False):
            conn.clients.add(addr)
            conn.clients_last_alive[addr] = time.time()
        elif getattr(conn, "broadcast", False):  # udpbcast: pymavlink answers the last sender heard
            conn.last_address = addr

    def _add_source(self, sysid: int, addr, key: tuple) -> None:
        """A message of ``sysid`` from ``addr`` was accepted: give that sender its own lane and quota
        (what it had spent as an unknown sender comes along), up to ``MAX_SOURCES_PER_VEHICLE``."""
        src = (sysid, addr)
        if src in self._lanes or sysid not in self._admitted or \
                self._n_sources.get(sysid, 0) >= MAX_SOURCES_PER_VEHICLE:
            return
        self._lanes[src] = deque()
        self._n_sources[sysid] = self._n_sources.get(sysid, 0) + 1
        if key[0] == sysid and key in self._tokens:
            self._tokens[src] = self._tokens[key]

    def backlog(self) -> int:
        """Datagrams read and accepted but not parsed yet."""
        return sum(len(q) for q in self._lanes.values()) + len(self._newcomers)

    def _drain_datagrams(self, out: list[TelemetrySample]) -> None:
        try:
            self._read_datagrams()
        except OSError as e:
            log.debug("udp recv: %s", e)
        self._parse_lanes(out)

    # --- stream links -------------------------------------------------------------------------------
    def _drain_stream(self, out: list[TelemetrySample]) -> None:
        """Read at most ``STREAM_MSGS_PER_POLL`` messages of what is buffered; decode; append samples."""
        for _ in range(STREAM_MSGS_PER_POLL):
            if self.conn is None:
                return
            try:
                msg = self.conn.recv_msg()
            except mavlink.MAVError as e:  # bad CRC / framing with robust parsing off somewhere
                self.n_bad_data += 1
                log.debug("bad data: %s", e)
                continue
            except OSError as e:  # includes serial.SerialException: the device went away
                self._link_lost(str(e))
                return
            if msg is None:
                return
            self._handle(msg, out)

    def _drain(self, out: list[TelemetrySample]) -> None:
        """One bounded round of input: read, admit, parse, decode; append samples."""
        if self.conn is None:
            return
        if self._datagram:
            self._drain_datagrams(out)
        else:
            self._drain_stream(out)

    # --- admission ----------------------------------------------------------------------------------
    def _admit(self, sysid: int, now: float) -> bool:
        """Whether a parsed message of ``sysid`` is accepted; admits a new id while there is room."""
        if sysid in self._admitted:
            self._admitted[sysid] = now
            return True
        if self.allow_sysids is not None and sysid not in self.allow_sysids:
            self.drops.drop("allowlist", f"system id {sysid} not in --allow-sysid")
            return False
        if len(self._admitted) >= self.max_vehicles:
            self.drops.drop("max_vehicles", f"system id {sysid}: {self.max_vehicles} vehicles served already")
            return False
        self._admitted[sysid] = now
        log.info("%s: system id %d admitted (%d of %d)", self.url, sysid, len(self._admitted), self.max_vehicles)
        return True

    def expire(self) -> list[str]:
        """Let go of the system ids silent for ``evict_after_s``: their slot, queue, quota, decoder
        state and mission download are dropped. Returns them as vehicle ids (the service evicts
        their vehicles)."""
        now = self.clock()
        gone = [sid for sid, t in self._admitted.items() if now - t > self.evict_after_s]
        for sid in gone:
            self.forget(sid)
        return [str(sid) for sid in gone]

    def forget(self, vehicle: str | int) -> None:
        """Drop everything kept for system id ``vehicle`` (a later message admits it anew, as a new
        vehicle); nothing for an id that is not a system id."""
        try:
            sysid = int(vehicle)
        except ValueError:
            return
        self._admitted.pop(sysid, None)
        for table in (self._lanes, self._tokens):
            for key in [k for k in table if k[0] == sysid]:
                del table[key]
        self._n_sources.pop(sysid, None)
        self._last_rx.pop(str(sysid), None)
        self.decoder.forget(sysid)
        dl = self._downloads.pop(sysid, None)
        if dl is not None:
            dl.cancel(f"vehicle {sysid}: evicted")

    @property
    def admitted(self) -> list[int]:
        """System ids admitted now."""
        return sorted(self._admitted)

    def _refuse_unsigned(self, msg) -> bool:
        """Signing on: count and drop a frame refused for its signature, and an unsigned one that pymavlink
        passes (a message id unknown to the dialect is returned before its signature is checked)."""
        if self.signing is None:
            self._hint_signing_vehicle(msg)
            return False
        if msig.is_signature_refusal(msg):
            self._count_refused(bytes(getattr(msg, "data", b"")))
        elif msg.get_type() != "BAD_DATA" and not msg.get_signed():
            # signed or not, the signature of a message id the dialect does not know is never checked
            self._count_refused(bytes(msg.get_msgbuf()),
                                "unknown message id" if msg.get_type().startswith("UNKNOWN") else None)
        else:
            return False
        return True

    def _hint_signing_vehicle(self, msg) -> None:
        """No key, but a vehicle signs its frames: say once (per system id) what that costs."""
        if msg.get_type() == "BAD_DATA":
            return
        sysid = msg.get_srcSystem()
        if sysid in self._signing_vehicles or msig.unsigned_frame(msg.get_msgbuf()):
            return
        self._signing_vehicles.add(sysid)
        log.warning("%s: vehicle %d signs its MAVLink frames but no signing key is set (--signing-key-file): "
                    "they are decoded unchecked, and it refuses our unsigned requests (mission download)",
                    self.url, sysid)

    def _count_refused(self, frame: bytes, reason: str | None = None) -> None:
        """One frame refused by signing: counted by reason (unsigned / bad signature: wrong key, replayed
        or stale timestamp), logged rate-limited."""
        if reason is None:
            reason = "unsigned" if msig.unsigned_frame(frame) else "bad signature"
        self.n_rejected_signature += 1
        self.signature_drops.drop(reason, f"system id {header_sysid(frame)}")

    def _handle(self, msg, out: list[TelemetrySample] | None) -> bool:
        """Admit, decode, route one parsed message; False when it was refused (or bad data)."""
        if self._refuse_unsigned(msg):
            return False
        if msg.get_type() == "BAD_DATA":
            self.n_bad_data += 1
            return False
        try:
            sysid = int(msg.get_srcSystem())
        except (AttributeError, TypeError):
            return False
        now = self.clock()
        if not self._admit(sysid, now):
            return False
        self.n_messages += 1
        used_before = self.decoder.n_used(sysid)
        s = self.decoder.decode(msg, now)
        if self.decoder.n_used(sysid) > used_before:
            # Only telemetry the decoder took counts as "heard from": a sender of garbage or of values
            # out of range goes stale like a silent one.
            self._last_rx[str(sysid)] = now
        if self._downloads:
            dl = self._downloads.get(msg.get_srcSystem())
            if dl is not None:
                dl.on_message(msg, now)
        if s is not None and out is not None:
            out.append(s)
        return True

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
            if not self.backlog():
                self._wait_readable(min(rest, 0.05))

    def pending(self) -> bool:
        """True when samples or link input wait to be read (a select with no timeout; links without a
        selectable descriptor report False). The service runs its forward models only when this is
        False, so that a message never waits behind one."""
        if self._pending or self.backlog():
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
        msig.refresh_timestamp(self.signing)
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
