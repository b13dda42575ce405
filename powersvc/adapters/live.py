"""Live MAVLink source: a pymavlink connection decoded into TelemetrySamples per vehicle.

``LiveSource(url)`` accepts pymavlink connection strings (``udpin:HOST:PORT``, ``udpout:``,
``tcp:HOST:PORT``, ``tcpin:``, a serial device ``/dev/ttyACM0[,baud]``). ``poll(timeout_s)`` is
non-blocking beyond ``timeout_s`` and returns the samples emitted meanwhile (any vehicle on the
link, ``sample.vehicle`` = system id). Garbage on the link is counted (``n_bad_data``) and
skipped. Stream links (tcp, serial) are re-opened after a loss with exponential backoff when
``reconnect`` is set. ``download_mission`` runs the MAVLink mission download protocol
(:mod:`powersvc.adapters.mission_download`). The options are one frozen ``LiveOptions``.

Input is bounded and shared fairly (docs/service.md, "Load, admission and eviction"): each poll
reads at most ``UDP_READ_BUDGET`` datagrams (stream links: ``STREAM_MSGS_PER_POLL`` messages) and
parses at most ``PARSE_BUDGET`` frames of them, one datagram per source (system id and sender
address) in turn. Before the expensive pymavlink parse, a datagram is looked at cheaply (its first
MAVLink frame's system id) and dropped when that id is refused (``allow_sysids``), new while
``max_vehicles`` ids are served, over its source's quota, or when it is not MAVLink at all;
``drops`` counts each reason. A system id is admitted by its first frame that parses; ``expire()``
lets go of the ids silent for ``evict_after_s``. The lanes and quotas are
:mod:`powersvc.adapters.udp_input`, the admission :mod:`powersvc.adapters.admission`.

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
from dataclasses import dataclass
from typing import Callable

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters import mavlink_signing as msig
from powersvc.adapters.admission import VehicleAdmission
from powersvc.adapters.mavlink_decode import mavlink, mavutil
from powersvc.adapters.mission_download import (
    MISSION_RETRY_S, MavlinkAddress, MissionDownload, MissionDownloadError, MissionItemRecord, MissionRequest,
)
from powersvc.adapters.source import MissionDownloader, OutputLink
from powersvc.adapters.udp_input import (
    LANE_MAX_DATAGRAMS, MAX_SOURCES_PER_VEHICLE, PARSE_BUDGET, UDP_MAX_PAYLOAD, UDP_RCVBUF_BYTES, UDP_READ_BUDGET,
    VEHICLE_BURST_FRAMES, VEHICLE_MAX_FRAMES_S, DatagramLanes, header_sysid,
)
from powersvc.config import DEFAULT_EVICT_AFTER_S, DEFAULT_MAX_VEHICLES, ServiceConfig
from powersvc.core.limits import DropCounter
from powersvc.samples import MissionProgress, TelemetrySample

__all__ = [
    # this module
    "GCS_COMPONENT",
    "RECONNECT_BACKOFF_MAX_S",
    "RECONNECT_BACKOFF_MIN_S",
    "STREAM_MSGS_PER_POLL",
    "LinkInUseError",
    "LiveLink",
    "LiveOptions",
    "LiveSource",
    # re-exported: the mission download, the UDP lanes and quotas (callers import them from here)
    "LANE_MAX_DATAGRAMS",
    "MAX_SOURCES_PER_VEHICLE",
    "MISSION_RETRY_S",
    "PARSE_BUDGET",
    "UDP_MAX_PAYLOAD",
    "UDP_RCVBUF_BYTES",
    "UDP_READ_BUDGET",
    "VEHICLE_BURST_FRAMES",
    "VEHICLE_MAX_FRAMES_S",
    "MavlinkAddress",
    "MissionDownload",
    "MissionDownloadError",
    "MissionItemRecord",
    "MissionRequest",
    "header_sysid",
]

log = logging.getLogger(__name__)

#: Reconnect backoff: first retry after this, doubling up to the maximum (s).
RECONNECT_BACKOFF_MIN_S = 0.5
RECONNECT_BACKOFF_MAX_S = 10.0
#: MAV_COMP_ID_MISSIONPLANNER: the component a ground-side reader identifies as by default.
GCS_COMPONENT = mavlink.MAV_COMP_ID_MISSIONPLANNER

# --- load bounds (docs/service.md, "Load, admission and eviction") -------------------------------
#: MAVLink messages read per poll at most on a stream link (tcp, serial): the same bound for bytes.
STREAM_MSGS_PER_POLL = 256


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


def _is_stream_url(url: str) -> bool:
    """tcp / serial links can be lost and re-opened; udp is connectionless."""
    return not url.startswith(("udp", "udpin", "udpout", "udpbcast", "mcast"))


@dataclass(frozen=True)
class LiveOptions:
    """How a ``LiveSource`` talks on its link and whom it serves (``powersvc run`` builds it from the
    service configuration: ``from_service_config``)."""

    # --- who we are on the link
    source_system: int = 255
    source_component: int = GCS_COMPONENT
    dialect: str = md.DIALECT
    #: Re-open a stream link (tcp, serial) after a loss, with backoff.
    reconnect: bool = True
    # --- admission and eviction (adapters.admission)
    #: A vehicle without telemetry the decoder took for this long is stale (s).
    stale_after_s: float = 2.0
    max_vehicles: int = DEFAULT_MAX_VEHICLES
    #: An admitted system id without an accepted message for this long is let go (s).
    evict_after_s: float = DEFAULT_EVICT_AFTER_S
    #: The system ids that may be admitted; empty: all.
    allow_sysids: frozenset[int] = frozenset()
    # --- quotas (adapters.udp_input)
    #: The per-source frame quota and burst times this (a simulator sped up N times sends N times a
    #: vehicle's telemetry: the demo scales the quota with it).
    quota_scale: float = 1.0
    # --- signing
    #: MAVLink 2 signing key (adapters.mavlink_signing); None: unsigned link.
    signing_key: bytes | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "allow_sysids", frozenset(int(x) for x in self.allow_sysids))

    @classmethod
    def from_service_config(cls, config: ServiceConfig, *, signing_key: bytes | None = None,
                            quota_scale: float = 1.0) -> "LiveOptions":
        """The options of the service's link (``--source-system``, ``--dialect``, ``--stale-after-s``,
        ``--max-vehicles``, ``--evict-after-s``, ``--allow-sysid``; the key read from ``--signing-key-file``)."""
        return cls(source_system=config.source_system, dialect=config.dialect, stale_after_s=config.stale_after_s,
                   reconnect=True, max_vehicles=config.max_vehicles, evict_after_s=config.evict_after_s,
                   allow_sysids=frozenset(config.allow_sysids or ()), quota_scale=quota_scale,
                   signing_key=signing_key)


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

    def __init__(self, url: str, options: LiveOptions | None = None, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """``options``: the link's options (``LiveOptions()``, the defaults, when None)."""
        opts = options or LiveOptions()
        self.options = opts
        self.url = url
        self.source_system = opts.source_system
        self.source_component = opts.source_component
        self.dialect = opts.dialect
        self.stale_after_s = opts.stale_after_s
        self.reconnect = opts.reconnect
        self.clock = clock
        self.decoder = md.MavlinkDecoder()
        self.n_bad_data = 0
        self.n_messages = 0
        self.n_reconnects = 0
        #: MAVLink 2 signing: the key, the pymavlink signing state (None: unsigned link), frames refused.
        self._signing_key = opts.signing_key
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
        self.drops = DropCounter(f"mavlink {url}")
        self.admission = VehicleAdmission(max_vehicles=opts.max_vehicles, evict_after_s=opts.evict_after_s,
                                          allow_sysids=opts.allow_sysids, drops=self.drops, where=url)
        self._lanes = DatagramLanes(opts.quota_scale)
        self._rxbuf = bytearray(UDP_MAX_PAYLOAD)
        self._rxview = memoryview(self._rxbuf)
        self._sock: socket.socket | None = None
        self.conn = None
        self._datagram = not _is_stream_url(url)
        self._link = LiveLink(self)
        self._open()

    @property
    def max_vehicles(self) -> int:
        return self.admission.max_vehicles

    @property
    def evict_after_s(self) -> float:
        return self.admission.evict_after_s

    @property
    def allow_sysids(self) -> frozenset[int] | None:
        """The system ids that may be admitted; None: all."""
        return self.admission.allow_sysids

    @property
    def quota_frames_s(self) -> float:
        """Per-source quota of parsed frames per second (``VEHICLE_MAX_FRAMES_S`` x ``quota_scale``)."""
        return self._lanes.quota_frames_s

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

    def _read_datagrams(self) -> None:
        """Read what the socket holds (at most ``UDP_READ_BUDGET``) and queue what may be parsed."""
        now = self.clock()
        admission, lanes = self.admission, self._lanes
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
            if not admission.allows(sysid):
                self.drops.drop("allowlist", f"system id {sysid} not in --allow-sysid")
                continue
            if not lanes.knows(sysid, addr) and admission.full_for(sysid):
                self.drops.drop("max_vehicles", f"system id {sysid}: {admission.max_vehicles} vehicles served already")
                continue
            refused = lanes.offer(sysid, addr, bytes(data), now)
            if refused == "over_quota":
                self.drops.drop("over_quota", f"system id {sysid} above {lanes.quota_frames_s:g} frames/s")
            elif refused == "backlog":
                self.drops.drop("backlog", f"system id {sysid}: {LANE_MAX_DATAGRAMS} datagrams waiting to be parsed")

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
        budget = PARSE_BUDGET
        if budget <= 0 or self.conn is None:
            return
        lanes = self._lanes
        for key, data, addr, newcomer in lanes.in_turn():
            if lanes.overdrawn(key):  # its earlier datagrams held many frames
                self.drops.drop("over_quota", f"system id {key[0]} above {lanes.quota_frames_s:g} frames/s")
                continue
            budget -= 1
            try:
                msgs = self._parse_datagram(data)
            except mavlink.MAVError as e:  # bad CRC / framing with robust parsing off somewhere
                self.n_bad_data += 1
                log.debug("bad data: %s", e)
            else:
                if len(msgs) > 1:
                    lanes.charge(key, len(msgs) - 1, self.clock())
                    budget -= len(msgs) - 1
                self._route_datagram(msgs, key, addr, newcomer, out)
            if budget <= 0 or self.conn is None:
                return

    def _route_datagram(self, msgs: list, key: tuple, addr, newcomer: bool, out: list[TelemetrySample]) -> None:
        """Handle the messages of one datagram; a sender of accepted ones (from the shared lane: a new
        source of an admitted id) is noted."""
        accepted = False
        for msg in msgs:
            if self._handle(msg, out):
                accepted = True
                if newcomer:
                    sysid = msg.get_srcSystem()
                    if sysid in self.admission:
                        self._lanes.add_source(sysid, addr, key)
        if accepted:
            self._note_client(addr)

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

    def backlog(self) -> int:
        """Datagrams read and accepted but not parsed yet."""
        return self._lanes.backlog()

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
    def expire(self) -> list[str]:
        """Let go of the system ids silent for ``evict_after_s``: their slot, queue, quota, decoder
        state and mission download are dropped. Returns them as vehicle ids (the service evicts
        their vehicles)."""
        gone = self.admission.silent(self.clock())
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
        self.admission.forget(sysid)
        self._lanes.forget(sysid)
        self._last_rx.pop(str(sysid), None)
        self.decoder.forget(sysid)
        dl = self._downloads.pop(sysid, None)
        if dl is not None:
            dl.cancel(f"vehicle {sysid}: evicted")

    @property
    def admitted(self) -> list[int]:
        """System ids admitted now."""
        return self.admission.admitted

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
        if not self.admission.admit(sysid, now):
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
        dl = MissionDownload(self.send, self.mav, MissionRequest(sysid, compid, mission_type, timeout_s), self.clock(),
                             own=MavlinkAddress(self.source_system, self.source_component))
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
