"""MAVLink face of the built-in simulator: makes a :class:`sim.api.VehicleLike` look like a PX4 quadrotor to
MAVSDK, QGroundControl and pymavlink (MAVLink 2, ``ardupilotmega`` dialect).

The runner owns the clock: after each physics step it calls ``face.service(t_sim_s)``, which drains and answers
incoming messages on every output (passing what others send on to the other outputs, as PX4 forwards between
its MAVLink instances: docs/sim_mavlink.md "Forwarding"), forwards vehicle events and sends the telemetry
streams that are due.
Stream rates and every timestamp sent (time_boot_ms, time_usec, .tlog records) are SIMULATION time; only
protocol retries/timeouts (mission transfer, a stale time-remaining prediction) use the injected wall ``clock``.

This module holds the links (outputs, signing, receive and dispatch, the .tlog) and the service loop; the jobs
behind it live in their own modules: :mod:`sim.telemetry_streams` (stream schedule, message encoding, sensor
noise :class:`NoiseConfig`), :mod:`sim.face_commands` (commands, SET_MODE, offboard setpoints),
:mod:`sim.mission_protocol` (mission upload/download), :mod:`sim.params` (parameter protocol) and
:mod:`sim.px4_modes` (PX4 custom modes). Unknown values go out as the MAVLink sentinels, never as 0 (except where
the protocol defines 0 as "unknown", e.g. BATTERY_STATUS.time_remaining).

The ONE local-NED <-> geodetic conversion of the simulator is :mod:`powersvc.core.geo`
(:func:`ned_to_geodetic` / :func:`geodetic_to_ned`, re-exported here).
"""
from __future__ import annotations

import logging
import math
import os
import select
import struct
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

# pymavlink picks the wire protocol from this variable when a connection sets its dialect (mavutil.set_dialect);
# MAVSDK and QGC speak MAVLink 2 and signing needs it.
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

# The flat-earth conversion lives in the core (one copy); re-exported for the face and its tests.
from powersvc.core.geo import EARTH_RADIUS_M, geodetic_to_ned, ned_to_geodetic  # noqa: E402
from sim.api import (DEFAULT_HOME_ALT_AMSL_M, DEFAULT_HOME_LAT_DEG, DEFAULT_HOME_LON_DEG, LandedState,  # noqa: E402
                     VehicleLike, VehicleSnapshot)
from sim.face_commands import CommandServer  # noqa: E402
from sim.mission_protocol import MissionServer  # noqa: E402
from sim.params import ParamServer  # noqa: E402
from sim.px4_modes import MODE_TO_PX4, decode_custom_mode, encode_custom_mode  # noqa: E402
from sim.telemetry_streams import (DEFAULT_RATES_HZ, NS_PER_S, US_PER_S, NoiseConfig, StreamSchedule,  # noqa: E402
                                   TelemetryConfig, TelemetryEncoder, battery_cell_fields)
from sim.battery_reporting import reporter_for  # noqa: E402

log = logging.getLogger(__name__)

DEFAULT_OUTPUTS = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540", "udpout:127.0.0.1:14580")
#: STATUSTEXT.text is char[50] (common.xml).
STATUSTEXT_LEN = 50
#: Bound on messages handled per link per service() so a flood cannot stall the simulation.
MAX_MSGS_PER_LINK = 500


@dataclass(frozen=True)
class Output:
    """One MAVLink output: a pymavlink connection string and whether it takes part in forwarding (PX4's
    per-instance ``MAV_x_FORWARD``). A plain string in ``outputs`` is an ``Output`` with forwarding on."""

    url: str
    forward: bool = True


@dataclass
class _Link:
    url: str
    conn: object
    forward: bool = True


@dataclass(frozen=True)
class TlogOutput:
    """A .tlog of everything the face sends and receives. Records carry UNIX time (mavutil's convention; readers
    reject anything else): simulation time offset by ``epoch_s``, by default the wall clock at start."""

    path: str
    epoch_s: float | None = None


class MavlinkFace:
    """PX4-like MAVLink endpoint for one simulated vehicle (see module docstring and docs/sim_mavlink.md).

    Optional vehicle methods: see :class:`sim.face_commands.CommandServer`.
    """

    #: The face is the vehicle's autopilot component (common.xml MAV_COMP_ID_AUTOPILOT1).
    compid = mavlink2.MAV_COMP_ID_AUTOPILOT1

    def __init__(self, vehicle: VehicleLike, outputs: Sequence[str | Output] | None = None, *, sysid: int | None = None,
                 telemetry: TelemetryConfig = TelemetryConfig(), signing_key: bytes | None = None,
                 tlog: TlogOutput | None = None, rng: np.random.Generator | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.vehicle = vehicle
        self.sysid = int(sysid if sysid is not None else vehicle.sysid)
        if not 1 <= self.sysid <= 255:
            raise ValueError(f"invalid sysid {self.sysid}")
        self._clock = clock
        self._mav = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self.streams = StreamSchedule(telemetry.rates_hz)
        self._links = self._open_links(outputs, signing_key)
        self._tlog = open(tlog.path, "wb") if tlog is not None else None
        epoch_s = time.time() if tlog is None or tlog.epoch_s is None else tlog.epoch_s
        self._tlog_epoch_us = int(round(epoch_s * US_PER_S))

        self.params = ParamServer(vehicle, self._mav, self._send)
        self.mission = MissionServer(vehicle, self._mav, self._send, clock, self._home)
        self.telemetry = TelemetryEncoder(self._mav, self.sysid, self.mission,
                                          noise=telemetry.noise,
                                          rng=rng if rng is not None else np.random.default_rng(0), clock=clock,
                                          reporter=reporter_for(telemetry.battery_reporting, telemetry.battery))
        #: Counters for tests and diagnostics.
        self.stats = {"rx": 0, "tx": 0, "rejected_signature": 0, "bad_data": 0, "handler_errors": 0,
                      "commands": 0, "forwarded": 0}
        self.commands = CommandServer(vehicle, self._mav, self._send, schedule=self.streams, encoder=self.telemetry,
                                      snapshot=self._snapshot, stats=self.stats)
        self._now = 0.0
        self._last_service_s: float | None = None
        self._snap: VehicleSnapshot | None = None
        self._last_mission_current: int | None = None
        self._statustext_id = 0

    def _open_links(self, outputs: Sequence[str | Output] | None, signing_key: bytes | None) -> list[_Link]:
        """One pymavlink connection per output, signing every outgoing message when a key is given (and then
        accepting only signed ones)."""
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("MAVLink 2 signing key must be 32 bytes")
        links: list[_Link] = []
        for out in (DEFAULT_OUTPUTS if outputs is None else outputs):
            out = out if isinstance(out, Output) else Output(str(out))
            conn = mavutil.mavlink_connection(out.url, source_system=self.sysid, source_component=self.compid,
                                              dialect="ardupilotmega")
            if signing_key is not None:
                conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=lambda *a: False)
            links.append(_Link(out.url, conn, out.forward))
        return links

    # ---- public ---------------------------------------------------------------------------------------------
    @property
    def noise(self) -> NoiseConfig:
        """The sensor noise and biases added to what the face reports."""
        return self.telemetry.noise

    @property
    def rejected_signature_count(self) -> int:
        """Incoming packets dropped because signing is on and they were unsigned or wrongly signed."""
        return self.stats["rejected_signature"]

    def set_time_remaining_s(self, value_s: float) -> None:
        """Prediction to put in BATTERY_STATUS.time_remaining (NaN = unknown). Thread-safe (one assignment).
        A value not refreshed for TIME_REMAINING_STALE_S (wall) is dropped back to the vehicle's own."""
        self.telemetry.set_time_remaining_s(value_s)

    def set_rate_hz(self, name: str, hz: float | None) -> None:
        """Change a stream rate: None restores the default, 0 disables."""
        self.streams.set_rate_hz(name, hz)

    def rate_hz(self, name: str) -> float:
        return self.streams.rates.get(name, 0.0)

    def service(self, now_sim_s: float) -> None:
        """Handle incoming messages, vehicle events and due streams at simulation time ``now_sim_s``."""
        now = float(now_sim_s)
        if not math.isfinite(now):
            log.warning("service() called with non-finite time %r: ignored", now_sim_s)
            return
        if self._last_service_s is not None and now < self._last_service_s:
            # Time went backwards (a runner reset): restart the stream schedule instead of going silent.
            log.warning("simulation time went backwards (%.3f -> %.3f s): stream schedule reset",
                        self._last_service_s, now)
            self.streams.restart()
            self.commands.restart_clock(now)
        dt = 0.0 if self._last_service_s is None else max(0.0, now - self._last_service_s)
        self._now = now
        self._snap = None
        self.telemetry.new_tick(now)
        self._receive_all()
        self._snap = None
        snap = self._snapshot()
        self.telemetry.integrate_esc(snap, dt)
        self._forward_events(snap)
        if self.commands.offboard_lost(snap):
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, "Failsafe: offboard signal lost, holding")
            self.vehicle.hold()
            self._snap = None
        self.mission.poll()
        for name in self.streams.due(now):
            for m in self.telemetry.build(name, snap):
                self._send(None, m)
        self._last_service_s = now

    def close(self) -> None:
        for link in self._links:
            try:
                link.conn.close()
            except OSError as exc:
                log.debug("closing %s: %s", link.url, exc)
        self._links = []
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _log_tlog(self, buf: bytes) -> None:
        if self._tlog is not None:
            usec = self._tlog_epoch_us + max(0, int(round(self._now * US_PER_S)))
            self._tlog.write(struct.pack(">Q", usec) + bytes(buf))

    def _send(self, link: _Link | None, msg) -> None:
        """Send on one link (a reply) or on every link (link None: streams, events)."""
        # The tlog gets one copy packed by the face's own encoder (its own sequence numbers, unsigned);
        # without a tlog that packing would be thrown away, so it is skipped (the sequence still advances).
        if self._tlog is not None:
            self._log_tlog(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        for lk in (self._links if link is None else (link,)):
            try:
                lk.conn.mav.send(msg)
                self.stats["tx"] += 1
            except OSError as exc:
                log.debug("send on %s failed: %s", lk.url, exc)

    def _receive_all(self) -> None:
        for link in self._links:
            conn = link.conn
            # Nothing buffered and nothing readable on a UDP link: skip the parser (a poll is ~1 us, an empty
            # recv_msg ~15 us, at the runner's tick rate). A pending socket error also reads as "readable".
            if isinstance(conn, mavutil.mavudp) and conn.mav.buf_len() == 0:
                try:
                    readable = bool(select.select((conn.port,), (), (), 0.0)[0])
                except (OSError, ValueError):
                    readable = True  # closed or odd socket: let recv_msg report it as before
                if not readable:
                    continue
            for _ in range(MAX_MSGS_PER_LINK):
                try:
                    msg = link.conn.recv_msg()
                except OSError as exc:
                    log.debug("receive on %s: %s", link.url, exc)
                    break
                if msg is None:
                    break
                self._dispatch(link, msg)
            self._drop_partial_datagram(link)

    def _drop_partial_datagram(self, link: _Link) -> None:
        """On UDP a MAVLink packet never spans datagrams: bytes left in the parser once the socket is empty are a
        truncated packet, and keeping them would swallow the start of the next datagram."""
        mav = link.conn.mav
        if isinstance(link.conn, mavutil.mavudp) and mav.buf_len() > 0:
            self.stats["bad_data"] += 1
            log.debug("dropped %d bytes of a truncated packet on %s", mav.buf_len(), link.url)
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _dispatch(self, link: _Link, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason.lower():
                self.stats["rejected_signature"] += 1
                log.debug("dropped a packet on %s: %s", link.url, reason)
            else:
                self.stats["bad_data"] += 1
            return
        self.stats["rx"] += 1
        self._log_tlog(msg.get_msgbuf())
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid:
            return  # our own packet echoed back
        if link.forward and not self._only_for_us(msg):
            self._forward(link, msg)
        ts = getattr(msg, "target_system", None)
        if ts is not None and ts not in (0, self.sysid):
            return
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, self.compid):
            return
        try:
            if mtype in ("COMMAND_LONG", "COMMAND_INT"):
                self.commands.on_command(link, msg)
            elif mtype == "SET_MODE":
                self.commands.on_set_mode(msg)
            elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
                self.commands.on_setpoint(msg)
            elif mtype == "TIMESYNC":
                if msg.tc1 == 0:
                    self._send(link, self._mav.timesync_encode(int(self._now * NS_PER_S), msg.ts1))
            elif mtype.startswith("PARAM_"):
                self.params.handle(link, msg)
            elif mtype.startswith("MISSION_"):
                self.mission.handle(link, msg, self._snapshot)
        except Exception:  # noqa: BLE001 - a hostile or odd packet must never stop the simulation
            self.stats["handler_errors"] += 1
            log.exception("error handling %s from %d/%d", mtype, msg.get_srcSystem(), msg.get_srcComponent())

    # ---- forwarding -----------------------------------------------------------------------------------------
    def _only_for_us(self, msg) -> bool:
        """Addressed to this vehicle's autopilot alone: our system and our component. PX4 keeps exactly these
        (mavlink_main.cpp ``forward_message``, a missing target field read as 0); a component broadcast (0), a
        message with no component target or one for another system is forwarded, since its target may sit on
        another link."""
        return (getattr(msg, "target_system", 0) == self.sysid
                and getattr(msg, "target_component", 0) == self.compid)

    def _forward(self, src: _Link, msg) -> None:
        """Write a received packet unchanged (its raw bytes: sequence, source and signature as they came) to every
        other link with forwarding on, never back to ``src``. Bounded by the receive loop's MAX_MSGS_PER_LINK."""
        raw = bytes(msg.get_msgbuf())
        for lk in self._links:
            if lk is src or not lk.forward:
                continue
            try:
                lk.conn.write(raw)
                self.stats["forwarded"] += 1
            except OSError as exc:
                log.debug("forward on %s failed: %s", lk.url, exc)

    # ---- events ---------------------------------------------------------------------------------------------
    def _statustext(self, severity: int, text: str) -> None:
        raw = text.encode("utf-8", errors="replace")
        chunks = [raw[i:i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)] or [b""]
        # Multi-chunk texts share a non-zero id (common.xml STATUSTEXT.id); single ones use 0.
        msg_id = 0
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 0xFFFF + 1
            msg_id = self._statustext_id
        for i, c in enumerate(chunks):
            self._send(None, self._mav.statustext_encode(max(0, min(int(severity), 7)), c, msg_id, i))

    def _forward_events(self, snap: VehicleSnapshot) -> None:
        for severity, text in self.vehicle.pop_events():
            if severity == -1:
                try:
                    seq = int(text)
                except ValueError:
                    log.warning("mission-reached event with a non-integer seq %r", text)
                    continue
                self.mission.last_reached_seq = seq
                self._send(None, self._mav.mission_item_reached_encode(max(0, min(seq, 0xFFFF))))
                self._last_mission_current = None  # make MISSION_CURRENT go out now
            else:
                self._statustext(severity, str(text))
        if snap.mission_count > 0 and snap.mission_current != self._last_mission_current:
            self._last_mission_current = snap.mission_current
            self._send(None, self.mission.mission_current_msg(snap))

    # ---- state ----------------------------------------------------------------------------------------------
    def _snapshot(self) -> VehicleSnapshot:
        if self._snap is None:
            self._snap = self.vehicle.snapshot()
        return self._snap

    def _home(self) -> tuple[float, float, float]:
        s = self._snapshot()
        return (s.home_lat_deg, s.home_lon_deg, s.home_alt_amsl_m)


__all__ = [
    "MavlinkFace", "Output", "TlogOutput", "TelemetryConfig", "NoiseConfig", "ned_to_geodetic", "geodetic_to_ned",
    "EARTH_RADIUS_M", "encode_custom_mode", "decode_custom_mode", "battery_cell_fields", "DEFAULT_RATES_HZ",
    "DEFAULT_OUTPUTS", "MODE_TO_PX4", "DEFAULT_HOME_LAT_DEG", "DEFAULT_HOME_LON_DEG", "DEFAULT_HOME_ALT_AMSL_M",
    "LandedState",
]
