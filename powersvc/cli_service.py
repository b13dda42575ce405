"""``powersvc run | replay | demo | listen``: the service, log replay, the all-in-one demo, a listener.

Zenoh flags are the Zenoh examples' (z_pub/z_sub): ``-m/--mode``, ``-e/--connect`` (repeatable),
``-l/--listen`` (repeatable), ``-c/--config`` (Zenoh JSON5 file), ``--no-multicast-scouting``.
Our own TOML file is ``--service-config FILE`` (``-c`` stays Zenoh's, see powersvc/config.py).
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

from powersvc.argtypes import nonneg_float, port_number, pos_float, pos_int, replay_speed, soc_fraction
from powersvc.cli import UsageError

__all__ = [
    "DEMO_ALT_M", "DEMO_LEGS", "DEMO_LEG_M", "DEMO_PROFILE", "DEMO_RATE_HZ", "DEMO_SPACING_M", "DEMO_SPEEDUP",
    "DEMO_SPEED_M_S", "DemoPilot", "add_zenoh_flags", "add_limit_flags", "limit_flags", "build_service_config", "cmd_demo", "cmd_listen", "cmd_replay",
    "cmd_run", "configure", "demo_mission", "format_prediction", "zenoh_flags", "zenoh_options_from_args",
]

log = logging.getLogger(__name__)

#: Demo defaults: 10x real time shows a ~8 min survey flight in well under a minute of wall time.
DEMO_SPEEDUP = 10.0
DEMO_RATE_HZ = 2.0
DEMO_PROFILE = "generic-1500"
#: Demo mission: a lawnmower survey at 20 m, legs LEG_M long, SPACING_M apart, at SPEED_M_S.
DEMO_ALT_M = 20.0
DEMO_LEG_M = 250.0
DEMO_SPACING_M = 40.0
DEMO_LEGS = 5
DEMO_SPEED_M_S = 6.0


# ------------------------------------------------------------------------------------------------
# shared argument helpers
def add_zenoh_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("Zenoh (as the Zenoh examples)")
    g.add_argument("-m", "--mode", choices=("peer", "client", "router"), default=None,
                   help="session mode (default: peer, or the -c file's)")
    g.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/192.0.2.10:7447 (repeatable)")
    g.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("-c", "--config", dest="zenoh_config", default=None, metavar="FILE",
                   help="Zenoh JSON5 configuration file (flags override it). Not the powersvc TOML: see --service-config")
    g.add_argument("--no-multicast-scouting", dest="multicast_scouting", action="store_const", const=False,
                   default=None, help="disable multicast scouting (then give -e/-l endpoints)")


def add_limit_flags(p: argparse.ArgumentParser) -> None:
    """The limits the remaining time runs to (docs/service.md "Limits"): each over the profile's
    ``[battery]`` value; several may be set, the time runs to the first one reached."""
    g = p.add_argument_group("limits the remaining time runs to (first reached wins; default: the profile's "
                             "[battery] values)")
    g.add_argument("--cutoff-v-per-cell", type=pos_float, default=None, metavar="V",
                   help="loaded cell voltage, V per cell, at which the flight ends (PX4 BAT1_V_EMPTY, ArduPilot "
                        "BATT_CRT_VOLT divided by the cell count; default: the profile's cutoff_v_per_cell)")
    g.add_argument("--reserve-soc", type=soc_fraction, default=None, metavar="F",
                   help="critical state of charge, a fraction, e.g. 0.15 (PX4 BAT_CRIT_THR, default 0.07 there, "
                        "or BAT_EMERGEN_THR; default: the profile's reserve_soc, 0 = none)")
    g.add_argument("--reserve-wh", type=nonneg_float, default=None, metavar="WH",
                   help="energy to keep in the pack, Wh at rest (no PX4/ArduPilot parameter: an energy budget; "
                        "default: the profile's reserve_wh, 0 = none)")
    g.add_argument("--reserve-ah", type=nonneg_float, default=None, metavar="AH",
                   help="charge to keep in the pack, Ah (ArduPilot BATT_CRT_MAH / 1000; default: the profile's "
                        "reserve_ah, 0 = to empty)")


def limit_flags(args) -> dict[str, float | None]:
    """The limit flags by ``[battery]`` key (None: not given)."""
    return {"cutoff_v_per_cell": args.cutoff_v_per_cell, "reserve_soc": args.reserve_soc,
            "reserve_wh": args.reserve_wh, "reserve_ah": args.reserve_ah}


def zenoh_flags(args) -> dict[str, Any]:
    return {"mode": args.mode, "connect": list(args.connect), "listen": list(args.listen),
            "config": args.zenoh_config, "multicast_scouting": args.multicast_scouting}


def zenoh_options_from_args(args):
    from powersvc.config import ConfigError, zenoh_options

    z = {k: v for k, v in zenoh_flags(args).items() if v not in (None, [])}
    try:
        return zenoh_options(z, "command line")
    except ConfigError as exc:
        raise UsageError(str(exc)) from exc


def format_prediction(rec: dict) -> str:
    """One line: t, soc, hover/current/recent/mission p50 with the p05-p95 band."""
    def num(x, fmt):
        return "  --" if x is None else fmt.format(x)

    tr = rec.get("time_remaining_s", {})

    def band(k: str) -> str:
        b = tr.get(k) or {}
        if b.get("p50") is None:
            return f"{k} unknown"
        return (f"{k} {num(b.get('p50'), '{:5.0f}')} s [{num(b.get('p05'), '{:.0f}')}-"
                f"{num(b.get('p95'), '{:.0f}')}]")

    soc = rec.get("soc")
    flags = []
    if rec.get("stale"):
        flags.append("STALE")
    if not rec.get("converged"):
        flags.append("not converged")
    pw = (rec.get("power_w") or {}).get("measured")
    return (f"[{rec.get('vehicle')}] t={num(rec.get('t_s'), '{:7.1f}')} s  soc={num(soc, '{:5.3f}')}  "
            f"P={num(pw, '{:5.0f}')} W  {band('hover')}  {band('current')}  {band('recent')}  {band('mission')}"
            + (f"  ({', '.join(flags)})" if flags else ""))


# ------------------------------------------------------------------------------------------------
# run
def _service_flags(args) -> dict[str, Any]:
    flags = {
        "mavlink": args.mavlink, "profile": args.profile, "rate_hz": args.rate_hz, "plan": args.plan,
        "stale_after_s": args.stale_after_s, "source_system": args.source_system,
        "mavlink_out": args.mavlink_out, "capacity_configured": args.capacity_configured,
        "zenoh_enabled": args.zenoh_enabled, "zenoh": zenoh_flags(args),
        "max_vehicles": args.max_vehicles, "evict_after_s": args.evict_after_s,
        "allow_sysids": args.allow_sysids or None, "signing_key_file": args.signing_key_file,
        "state_dir": "" if args.no_state else args.state_dir,
    } | limit_flags(args)
    if args.zenoh_config is not None and args.zenoh_config.endswith(".toml"):
        raise UsageError(f"-c/--config takes the Zenoh JSON5 config; {args.zenoh_config} looks like the powersvc "
                         "TOML file: use --service-config")
    return flags


def build_service_config(args):
    from powersvc.config import ConfigError, build_config

    try:
        return build_config(_service_flags(args), file=args.service_config)
    except ConfigError as exc:
        raise UsageError(str(exc)) from exc


def cmd_run(args) -> int:
    from powersvc.mission import PlanError
    from powersvc.service import Service, ServiceError

    cfg = build_service_config(args)
    if args.print_config:
        print(json.dumps(cfg.to_toml_dict(), indent=2))
        return 0
    if cfg.profile is None:
        raise UsageError("--profile NAME is required (or 'profile' in the --service-config file)")
    if cfg.origin.get("log_level") == "file" and args.log_level is None and not args.verbose:
        logging.getLogger().setLevel(cfg.log_level.upper())
    try:
        svc = Service(cfg)
    except (ServiceError, PlanError) as exc:
        raise UsageError(str(exc)) from exc
    return svc.run(max_s=args.duration)


def _configure_run(p: argparse.ArgumentParser) -> None:
    from powersvc.config import (
        DEFAULT_EVICT_AFTER_S, DEFAULT_MAVLINK_URL, DEFAULT_MAX_VEHICLES, DEFAULT_RATE_HZ, DEFAULT_STALE_AFTER_S,
        STATE_DIRECTORY_ENV,
    )

    p.add_argument("--mavlink", default=None, metavar="URL",
                   help=f"pymavlink URL of the autopilot link (default {DEFAULT_MAVLINK_URL}, where powersim's "
                        "companion output goes; serial: /dev/ttyAMA0,921600)")
    p.add_argument("--profile", default=None, metavar="NAME", help="vehicle profile name or TOML path (required)")
    p.add_argument("--service-config", default=None, metavar="FILE",
                   help="powersvc TOML file with the same keys as these flags (flags win over it)")
    p.add_argument("--rate", "--rate-hz", dest="rate_hz", type=pos_float, default=None, metavar="HZ",
                   help=f"publish rate (default {DEFAULT_RATE_HZ:g} Hz)")
    p.add_argument("--plan", default=None, metavar="FILE",
                   help="QGroundControl .plan mission (default: downloaded from the vehicle)")
    p.add_argument("--stale-after-s", type=pos_float, default=None, metavar="S",
                   help=f"telemetry silence before records say stale (default {DEFAULT_STALE_AFTER_S:g} s)")
    p.add_argument("--source-system", type=int, default=None, metavar="ID",
                   help="our MAVLink system id for mission requests (default 255)")
    p.add_argument("--no-mavlink-out", dest="mavlink_out", action="store_const", const=False, default=None,
                   help="do not send NAMED_VALUE_FLOAT/HEARTBEAT as component 191")
    p.add_argument("--capacity-unknown", dest="capacity_configured", action="store_const", const=False,
                   default=None, help="the pack capacity in the profile is not trusted (estimated online)")
    p.add_argument("--no-zenoh", dest="zenoh_enabled", action="store_const", const=False, default=None,
                   help="MAVLink output only")
    p.add_argument("--duration", type=pos_float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--print-config", action="store_true", help="print the effective configuration and exit")
    g = p.add_argument_group("vehicles and trust")
    g.add_argument("--max-vehicles", type=pos_int, default=None, metavar="N",
                   help=f"system ids served at once; more are refused until one is evicted "
                        f"(default {DEFAULT_MAX_VEHICLES})")
    g.add_argument("--evict-after-s", type=pos_float, default=None, metavar="S",
                   help=f"telemetry silence before a vehicle is dropped, published once as gone "
                        f"(default {DEFAULT_EVICT_AFTER_S:g} s)")
    g.add_argument("--allow-sysid", dest="allow_sysids", type=pos_int, action="append", default=[], metavar="ID",
                   help="accept telemetry only from this MAVLink system id (repeatable; default: any)")
    g.add_argument("--signing-key-file", default=None, metavar="PATH",
                   help="MAVLink 2 signing key (32 raw bytes or 64 hex digits, as powersim's): unsigned or "
                        "wrongly signed frames are refused and ours are signed (default: unsigned)")
    g.add_argument("--state-dir", default=None, metavar="DIR",
                   help=f"where the learned pack state is kept across restarts (default ${STATE_DIRECTORY_ENV}, "
                        "which systemd sets from StateDirectory=; unset: not kept)")
    g.add_argument("--no-state", action="store_true", help="do not restore or keep the pack state")
    add_limit_flags(p)
    add_zenoh_flags(p)
    p.set_defaults(func=cmd_run)


# ------------------------------------------------------------------------------------------------
# replay
def _check_log_file(path: str) -> None:
    """Bad usage (one line, exit 2) when the log is missing, not a regular file or not readable."""
    import os
    import stat

    try:
        is_file = stat.S_ISREG(os.stat(path).st_mode)
    except FileNotFoundError as exc:
        raise UsageError(f"log file not found: {path}") from exc
    except OSError as exc:  # e.g. a folder on the way without search permission
        raise UsageError(f"cannot read log file {path}: {exc.strerror or exc}") from exc
    if not is_file:
        raise UsageError(f"log is not a regular file: {path}")


def _replay_options(args):
    """The profile and the ``ReplayOptions`` of the flags (bad usage before any output)."""
    from powersvc.config import ConfigError, LimitOverrides
    from powersvc.core.profile import load_profile
    from powersvc.mission import PlanError, load_qgc_plan
    from powersvc.replay import ReplayOptions

    try:
        limits = LimitOverrides(**limit_flags(args))
    except ConfigError as exc:
        raise UsageError(str(exc)) from exc
    profile = load_profile(args.profile)
    limits.apply(profile)  # ProfileError (one line, exit 2) before any output when they do not fit the pack
    plan = None
    if args.plan:
        try:
            plan, _ = load_qgc_plan(args.plan)
        except PlanError as exc:
            raise UsageError(str(exc)) from exc
    return profile, ReplayOptions(rate_hz=args.rate_hz, speed=_replay_speed(args), plan=plan, jobs=args.jobs,
                                  capacity_configured=not args.capacity_unknown, progress=not args.no_progress,
                                  limits=limits)


def _open_replay_outputs(args, outputs: list) -> tuple[Any, Any]:
    """Append the --out and --report outputs to ``outputs``; the Zenoh output (--publish/--zenoh) and
    the report collector, None when not asked for."""
    from powersvc.replay import JsonlWriter

    zout = report = None
    if args.out:
        try:
            outputs.append(JsonlWriter(args.out))
        except OSError as exc:
            raise UsageError(f"cannot write {args.out}: {exc}") from exc
    if args.report:
        from powersvc.report import ReportCollector, ReportError

        try:
            report = ReportCollector.for_replay(args.report)
        except ReportError as exc:
            raise UsageError(str(exc)) from exc
        outputs.append(report)
    if args.zenoh or args.publish:
        from powersvc.adapters.zenoh_out import ZenohOutput, ZenohOutputError

        try:
            zout = ZenohOutput(zenoh_options_from_args(args))
        except ZenohOutputError as exc:
            raise UsageError(str(exc)) from exc
    return zout, report


def cmd_replay(args) -> int:
    from powersvc.adapters.logs import LogAccessError, LogError
    from powersvc.replay import PredictionWorkerError, replay_log

    _check_log_file(args.log)
    profile, options = _replay_options(args)
    outputs: list = []
    zout = report = None
    try:
        zout, report = _open_replay_outputs(args, outputs)
        try:
            summary = replay_log(args.log, profile, options, outputs=outputs, zenoh_output=zout,
                                 observers=[report] if report is not None else ())
        except LogAccessError as exc:  # the file exists but cannot be read: the user's to fix (exit 2)
            raise UsageError(str(exc)) from exc
        except LogError as exc:
            print(f"powersvc replay: nothing usable in {args.log}: {exc}", file=sys.stderr)
            return 1
        except PredictionWorkerError as exc:
            print(f"powersvc replay: {exc} (try --jobs 1)", file=sys.stderr)
            return 1
    finally:
        for o in outputs:
            o.close()
        if zout is not None:
            zout.close()
    return _finish_replay(args, summary, report)


def _finish_replay(args, summary, report) -> int:
    """The report (--report), the summary on stdout, the exit code."""
    written = None
    if report is not None and summary.usable:
        from powersvc.report import ReportError

        try:
            written = report.write(summary)
        except ReportError as exc:
            print(f"powersvc replay: {exc}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(summary.to_json(), indent=2))
    else:
        print("\n".join(summary.lines()))
        if args.out:
            print(f"wrote {summary.n_predictions} records to {args.out}")
        if written is not None:
            print(f"wrote the report to {written}")
    if not summary.usable:
        print(f"powersvc replay: nothing usable in {args.log} (no samples / predictions)", file=sys.stderr)
        return 1
    return 0


def _replay_speed(args) -> float | None:
    """The replay's pace, x real time (None: as fast as possible): --speed, else 1 with --publish."""
    from powersvc.argtypes import AS_FAST_AS_POSSIBLE

    if args.speed is None:
        return 1.0 if args.publish else None
    return None if args.speed == AS_FAST_AS_POSSIBLE else args.speed


def _configure_replay(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="LOG", help="flight log: PX4 .ulg, ArduPilot DataFlash .bin, MAVLink .tlog")
    p.add_argument("--profile", required=True, metavar="NAME", help="vehicle profile name or TOML path")
    p.add_argument("--out", default=None, metavar="FILE", help="write prediction records as JSON lines")
    p.add_argument("--publish", action="store_true",
                   help="put the records on Zenoh as 'powersvc run' does (keys powersvc/<vehicle>/prediction, "
                        "power, state, the same encoding; <vehicle> is the tlog's system id, else the log's file "
                        "name), paced by the log's timestamps at --speed (default 1 = flight pace), so "
                        "'powersvc overlay' or 'powersvc listen' shows a past flight")
    p.add_argument("--zenoh", action="store_true",
                   help="also publish on Zenoh like --publish, but as fast as possible unless --speed is given")
    p.add_argument("--speed", type=replay_speed, default=None, metavar="X",
                   help="X x real time, paced by the log's timestamps (X > 1: faster than the flight); "
                        "0 or 'max': as fast as possible. Default: 1 with --publish, else as fast as possible")
    p.add_argument("--report", default=None, metavar="DIR",
                   help="write a self-contained report to DIR: PNG figures and index.md (predicted time left "
                        "per scenario against the true time to landing, measured vs model power, SoC, flags); "
                        "needs matplotlib (pip install 'powersvc[plots]')")
    p.add_argument("--rate", "--rate-hz", dest="rate_hz", type=pos_float, default=2.0, metavar="HZ",
                   help="predictions per second of log time (default 2)")
    p.add_argument("--plan", default=None, metavar="FILE", help="QGroundControl .plan flown in the log")
    p.add_argument("--capacity-unknown", action="store_true", help="estimate the pack capacity online")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_limit_flags(p)
    p.add_argument("-j", "--jobs", type=pos_int, default=None, metavar="N",
                   help="processes: N > 1 runs the records' battery forward model in N - 1 worker processes "
                        "beside the log reader (as fast as possible only). Default: 2 for a log of 10 min or "
                        "more on a machine with 2+ cores, else 1")
    add_zenoh_flags(p)
    p.set_defaults(func=cmd_replay)


# ------------------------------------------------------------------------------------------------
# listen
def cmd_listen(args) -> int:
    import zenoh

    from powersvc.adapters import zenoh_out as zo

    opts = zenoh_options_from_args(args)
    try:
        key = zenoh.KeyExpr(args.key)
    except zenoh.ZError as exc:
        raise UsageError(f"invalid key expression {args.key!r}: {exc}") from exc
    try:
        session = zo.open_session(opts)
    except zo.ZenohOutputError as exc:
        raise UsageError(str(exc)) from exc
    stop = threading.Event()
    out_lock = threading.Lock()
    count = [0]

    def emit(line: str) -> None:
        with out_lock:
            try:
                print(line, flush=True)
            except BrokenPipeError:
                stop.set()
        count[0] += 1
        if args.count and count[0] >= args.count:
            stop.set()

    def on_record(r: zo.Received) -> None:
        if args.brief and isinstance(r.record, dict) and r.schema == "powersvc/prediction/v1":
            emit(format_prediction(r.record))
        else:
            emit(json.dumps({"key": r.key, "schema": r.schema, "record": r.record}, separators=(",", ":")))

    def on_alive(k: str, alive: bool) -> None:
        emit(json.dumps({"key": k, "alive": alive}))

    subs = []
    alive_key = zenoh.KeyExpr("powersvc/*/alive")
    try:
        subs.append(zo.subscribe(session, str(key), on_record))
        if key.intersects(alive_key):
            subs.append(zo.watch_liveliness(session, str(alive_key), on_alive))
        old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            t_end = None if args.duration is None else time.monotonic() + args.duration
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                stop.wait(0.1)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    return 0


def _configure_listen(p: argparse.ArgumentParser) -> None:
    p.add_argument("--key", default="powersvc/**", metavar="KEYEXPR",
                   help="key expression to subscribe to (default powersvc/**; liveliness shown when it "
                        "matches powersvc/*/alive)")
    p.add_argument("--brief", action="store_true", help="predictions as one human-readable line")
    p.add_argument("--count", type=int, default=0, metavar="N", help="exit after N records")
    p.add_argument("--duration", type=pos_float, default=None, metavar="S", help="exit after S seconds")
    add_zenoh_flags(p)
    p.set_defaults(func=cmd_listen)


# ------------------------------------------------------------------------------------------------
# demo
def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo_mission(alt_m: float = DEMO_ALT_M, legs: int = DEMO_LEGS, leg_m: float = DEMO_LEG_M,
                 spacing_m: float = DEMO_SPACING_M, speed_m_s: float = DEMO_SPEED_M_S):
    """A lawnmower survey in the simulator's local frame: takeoff, legs, RTL."""
    from sim.api import MissionItem

    items = [MissionItem(0, 22, 0.0, 0.0, alt_m)]
    for k in range(legs):
        east = k * spacing_m
        north_a, north_b = (0.0, leg_m) if k % 2 == 0 else (leg_m, 0.0)
        items.append(MissionItem(len(items), 16, north_a, east, alt_m, speed_m_s=speed_m_s, acceptance_radius_m=2.0))
        items.append(MissionItem(len(items), 16, north_b, east, alt_m, speed_m_s=speed_m_s, acceptance_radius_m=2.0))
    items.append(MissionItem(len(items), 20, 0.0, 0.0, alt_m))
    return items


class DemoPilot:
    """Arms, starts the mission once, and is done when the vehicle has landed (or disarmed) after flying."""

    def __init__(self, vehicle, start_at_s: float = 2.0) -> None:
        self.v = vehicle
        self.start_at_s = start_at_s
        self.started = False
        self.flew = False
        self.done = False

    def update(self, t_s: float) -> None:
        if self.done:
            return
        if not self.started and t_s >= self.start_at_s:
            self.started = True
            self.v.arm()
            self.v.start_mission(0)
            return
        if not self.started:
            return
        snap = self.v.snapshot()
        if snap.landed_state in (2, 3, 4):  # IN_AIR, TAKEOFF, LANDING
            self.flew = True
        elif self.flew and (snap.landed_state == 1 or not snap.armed):
            self.done = True


def cmd_demo(args) -> int:
    from powersvc.adapters import zenoh_out as zo
    from powersvc.adapters.mavlink_out import follow_predictions
    from powersvc.overlay.run import demo_overlay
    from powersvc.config import ServiceConfig, ZenohOptions
    from powersvc.core.profile import load_profile
    from powersvc.service import Service
    from sim.mavlink_face import MavlinkFace
    from sim.runner import Pacing, Runner
    from sim.vehicle import SimVehicle

    profile = load_profile(args.profile)
    udp = _free_port(socket.SOCK_DGRAM)
    ztcp = _free_port(socket.SOCK_STREAM)
    endpoint = f"tcp/127.0.0.1:{ztcp}"
    vehicle = SimVehicle(profile, sysid=1, seed=args.seed)
    vehicle.set_mission(demo_mission())
    face = MavlinkFace(vehicle, [f"udpout:127.0.0.1:{udp}"], sysid=1)
    pilot = DemoPilot(vehicle)
    runner = Runner([vehicle], [face], pacing=Pacing("speedup", args.speedup), pilots=[pilot],
                    duration_s=args.duration * args.speedup if args.duration else None)
    cfg = ServiceConfig(mavlink=f"udpin:127.0.0.1:{udp}", profile=args.profile, rate_hz=args.rate_hz,
                        zenoh=ZenohOptions(mode="peer", listen=(endpoint,), multicast_scouting=False))
    svc = Service(cfg, profile=profile, quota_scale=max(1.0, args.speedup))  # N x real time: N x the telemetry
    sub_session = zo.open_session(ZenohOptions(mode="peer", connect=(endpoint,), listen=("tcp/127.0.0.1:0",),
                                               multicast_scouting=False), need_timestamps=False)
    lock = threading.Lock()

    def on_record(r: zo.Received) -> None:
        if isinstance(r.record, dict):
            with lock:
                print(format_prediction(r.record), flush=True)

    sub = zo.subscribe(sub_session, "powersvc/*/prediction", on_record)
    # the simulator's own BATTERY_STATUS.time_remaining follows the service (closed loop)
    feed = follow_predictions(1, face.set_time_remaining_s, scenario="recent", session=sub_session)
    overlay = None if args.no_overlay else demo_overlay(sub_session, args.overlay_port)
    print(f"demo: simulator at {args.speedup:g}x real time -> MAVLink udp 127.0.0.1:{udp} -> powersvc -> "
          f"Zenoh {endpoint} (peer, no multicast) -> this subscriber. Ctrl-C stops.", flush=True)
    if overlay is not None:
        print(f"demo: the overlay page: {overlay.url}", flush=True)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    runner.start()
    try:
        while not stop.is_set():
            svc.step(0.05)
            if runner.finished or (runner._thread is not None and not runner._thread.is_alive()):
                break
        svc.publish_all()  # the last state after landing
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        runner.stop()
        try:
            runner.join(5.0)
        except Exception as exc:  # noqa: BLE001 - the runner's own failure, reported once, then cleanup
            log.error("simulator failed: %s", exc)
        feed.close()
        if overlay is not None:
            overlay.close()
        sub.undeclare()
        svc.close()
        sub_session.close()
        face.close()
    s = vehicle.snapshot()
    print(f"demo: simulated {runner.t_s:.0f} s; vehicle {'landed' if pilot.done else s.landed_state.name.lower()}, "
          f"SoC {s.battery.soc:.3f}, used {s.battery.consumed_wh:.1f} Wh", flush=True)
    return 0


def _configure_demo(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default=DEMO_PROFILE, metavar="NAME", help=f"profile (default {DEMO_PROFILE})")
    p.add_argument("--speedup", type=pos_float, default=DEMO_SPEEDUP, metavar="N",
                   help=f"simulation speed, x real time (default {DEMO_SPEEDUP:g})")
    p.add_argument("--duration", type=pos_float, default=None, metavar="S",
                   help="stop after S seconds of wall time (default: when the vehicle has landed)")
    p.add_argument("--rate", "--rate-hz", dest="rate_hz", type=pos_float, default=DEMO_RATE_HZ, metavar="HZ",
                   help=f"publish rate, wall clock (default {DEMO_RATE_HZ:g} Hz)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed")
    p.add_argument("--overlay-port", type=port_number, default=8080, metavar="PORT",
                   help="HTTP port of the overlay page on 127.0.0.1 (default 8080; when taken, a free one; the "
                        "address is printed)")
    p.add_argument("--no-overlay", action="store_true", help="do not serve the overlay page")
    p.set_defaults(func=cmd_demo)


_CONFIGURE = {"run": _configure_run, "replay": _configure_replay, "listen": _configure_listen,
              "demo": _configure_demo}


def configure(name: str, parser: argparse.ArgumentParser) -> None:
    """powersvc.cli entry point: add the arguments of subcommand ``name``."""
    _CONFIGURE[name](parser)

    def one_line_error(message: str):  # bad usage: one clear line on stderr, exit 2 (no usage dump)
        sys.stderr.write(f"{parser.prog}: error: {message} (see {parser.prog} --help)\n")
        sys.exit(2)

    parser.error = one_line_error
