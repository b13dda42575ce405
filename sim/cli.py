"""``powersim``: the built-in SITL simulator.

Without ``--scenario`` it runs vehicles with MAVLink faces for a client (MAVSDK, QGroundControl, powersvc)
in real time or sped up. With ``--scenario FILE`` it flies the scenario itself, as fast as possible, and
writes ``--tlog`` / ``--truth``.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
from pathlib import Path

import numpy as np

from powersvc.adapters.mavlink_signing import read_signing_key
from powersvc.argtypes import nonneg_float, pos_float
from powersvc.core import effects as fx
from powersvc.core.profile import ProfileError, shipped_profile_names

from .mavlink_face import MavlinkFace, NoiseConfig, Output, TelemetryConfig, TlogOutput
from .runner import Pacing, Runner, offset_url
from .scenario import (Scenario, ScenarioError, ScenarioPilot, VehicleConfig, build_profile, environment_of,
                       load_scenario, telemetry_of)
from .truth import TruthRecorder
from .vehicle import SimVehicle

log = logging.getLogger("powersim")

DEFAULT_OUT = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540", "udpout:127.0.0.1:14580")
#: Safety bound for a scenario that never finishes (simulated seconds).
SCENARIO_MAX_S = 6 * 3600.0


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one clear line, exit 2 (argparse's usage dump is noise for a bad value)
        sys.stderr.write(f"powersim: error: {message}\n")
        sys.exit(2)


def _triple(text: str):
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N,E,D numbers, got {text!r}") from None
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected three finite numbers N,E,D, got {text!r}")
    return vals


def _soc(text: str):
    v = pos_float(text)
    if v > 1:
        raise argparse.ArgumentTypeError(f"initial SoC must be in (0, 1], got {text!r}")
    return v


def _effect(text: str):
    if text not in fx.CATALOG:
        raise argparse.ArgumentTypeError(f"unknown effect {text!r}; known: {', '.join(fx.EFFECT_IDS)}")
    return text


def _vehicles(text: str):
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 1 <= n <= 255:
        raise argparse.ArgumentTypeError(f"--vehicles must be 1..255, got {n}")
    return n


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="powersim", description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--profile", default="generic-1500",
                   help=f"vehicle profile: shipped name ({', '.join(shipped_profile_names())}) or TOML path")
    p.add_argument("--out", action="append", metavar="URL",
                   help=f"MAVLink output (pymavlink URL), repeatable; default {' '.join(DEFAULT_OUT)} "
                        "(with --scenario: none); vehicle i uses port + i except 14550")
    p.add_argument("--mavlink-forward", choices=("on", "off"), default="on",
                   help="forward what one output receives from another system or component (not addressed to "
                        "this vehicle's autopilot alone) unchanged to the other outputs, as PX4 does between its "
                        "MAVLink instances with MAV_x_FORWARD; on by default, like PX4's first instance "
                        "(MAV_0_FORWARD), so a companion's messages reach a GCS on another output; never back to "
                        "the output it came from, so with one output it changes nothing")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speedup", type=pos_float, default=None, metavar="N",
                      help="run N x faster than real time (default: 1 without --scenario)")
    pace.add_argument("--lockstep", action="store_true",
                      help="as fast as possible, all timestamps simulation time (default with --scenario)")
    p.add_argument("--vehicles", type=_vehicles, default=1, metavar="N", help="vehicles with sysids 1..N")
    p.add_argument("--wind", type=_triple, default=(0.0, 0.0, 0.0), metavar="N,E,D", help="mean wind NED, m/s")
    p.add_argument("--turbulence", type=nonneg_float, default=0.0, metavar="SIGMA", help="gust sigma, m/s")
    p.add_argument("--effect", type=_effect, action="append", default=[], metavar="ID",
                   help="switch an effect on (repeatable)")
    p.add_argument("--payload-kg", type=nonneg_float, default=None, help="payload mass (payload_mass effect)")
    p.add_argument("--avionics-w", type=nonneg_float, default=None, help="avionics load (avionics_load effect)")
    p.add_argument("--scenario", type=Path, default=None, metavar="FILE", help="fly a scenario TOML and exit")
    p.add_argument("--tlog", type=Path, default=None, metavar="PATH", help="telemetry log of what the face sends")
    p.add_argument("--truth", type=Path, default=None, metavar="PATH", help="ground-truth .npz")
    p.add_argument("--seed", type=int, default=0, help="random seed (vehicle i uses seed + i)")
    p.add_argument("--duration", type=pos_float, default=None, metavar="S",
                   help="stop after S simulated seconds (default: until Ctrl-C, or the scenario's end)")
    p.add_argument("--initial-soc", type=_soc, default=None, metavar="X", help="initial state of charge 0..1")
    p.add_argument("--signing-key-file", type=Path, default=None, metavar="PATH",
                   help="MAVLink 2 signing: a file with the 32-byte secret key (raw, or 64 hex digits); "
                        "outgoing messages are signed and unsigned commands are rejected (default: unsigned)")
    p.add_argument("--no-noise", action="store_true",
                   help="report true values (default: small realistic sensor noise, seeded by --seed)")
    p.add_argument("--current-bias-a", type=float, default=0.0, metavar="A",
                   help="fixed bias added to the reported current, A (an uncalibrated power module)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    return p


def _path_for(base: Path, i: int, n: int, suffix: str) -> Path:
    if n == 1:
        return base
    return base.with_name(f"{base.stem}_{i + 1}{base.suffix or suffix}")


def _vehicle_config(args, scenario: Scenario | None) -> VehicleConfig:
    """The scenario's vehicle (or the default one) with the command-line flags added / overriding."""
    cfg = scenario.vehicle if scenario else VehicleConfig(profile=args.profile)
    return dataclasses.replace(
        cfg,
        profile=args.profile if (scenario is None or args.profile != "generic-1500") else cfg.profile,
        payload_kg=args.payload_kg if args.payload_kg is not None else cfg.payload_kg,
        avionics_w=args.avionics_w if args.avionics_w is not None else cfg.avionics_w,
        effects=tuple(cfg.effects) + tuple(args.effect),
        effects_off=cfg.effects_off,
        wind_ned_m_s=args.wind if any(args.wind) else cfg.wind_ned_m_s,
        turbulence=args.turbulence or cfg.turbulence,
        seed=args.seed or cfg.seed,
        initial_soc=args.initial_soc if args.initial_soc is not None else cfg.initial_soc,
    )


def _build_vehicles(args, cfg: VehicleConfig, profile) -> list[SimVehicle]:
    """``--vehicles`` vehicles of the profile, sysids 1..N, seeds seed + i."""
    environment = environment_of(cfg)
    return [SimVehicle(profile, sysid=i + 1, seed=cfg.seed + i, environment=environment,
                       initial_soc=cfg.initial_soc, params=cfg.params)
            for i in range(args.vehicles)]


def _open_faces(args, vehicles: list[SimVehicle], outs: list[str], cfg: VehicleConfig, clock,
                signing_key: bytes | None) -> list[MavlinkFace]:
    """One MAVLink face per vehicle on its offset outputs (see offset_url), with the flags' noise, signing
    and tlog; ``clock`` None: the wall clock. Faces opened before a failure are closed."""
    base = NoiseConfig.zero() if args.no_noise else NoiseConfig()
    faces: list[MavlinkFace] = []
    try:
        for i, v in enumerate(vehicles):
            kw = {} if clock is None else {"clock": clock}
            tlog = TlogOutput(str(_path_for(args.tlog, i, len(vehicles), ".tlog"))) if args.tlog else None
            links = [Output(offset_url(u, i), forward=args.mavlink_forward == "on") for u in outs]
            faces.append(MavlinkFace(v, links, sysid=v.sysid, tlog=tlog,
                                     rng=np.random.default_rng(cfg.seed + 1000 + i),
                                     telemetry=_telemetry(args, cfg, v.profile, base), signing_key=signing_key,
                                     **kw))
    except (OSError, ValueError):
        for f in faces:
            f.close()
        raise
    return faces


def _telemetry(args, cfg: VehicleConfig, profile, base: NoiseConfig) -> TelemetryConfig:
    """The scenario's telemetry (sensor errors, battery reporting) with ``--current-bias-a`` overriding."""
    tc = telemetry_of(cfg, profile, base)
    if args.current_bias_a:
        tc = dataclasses.replace(tc, noise=dataclasses.replace(tc.noise, current_bias_a=args.current_bias_a))
    return tc


def _run(runner: Runner, faces: list[MavlinkFace], truths: list[TruthRecorder], args) -> None:
    """Run until the end (or Ctrl-C); close the faces and write the truth records."""
    try:
        runner.run()
    except KeyboardInterrupt:
        log.info("interrupted at t=%.1f s", runner.t_s)
    finally:
        for f in faces:
            f.close()
        for i, r in enumerate(truths):
            r.record()
            r.save(_path_for(args.truth, i, len(truths), ".npz"))


def _report(vehicles: list[SimVehicle], runner: Runner) -> None:
    """One line per vehicle and the real-time factor (CLI output)."""
    for v in vehicles:
        s = v.snapshot()
        print(f"vehicle {v.sysid}: t={s.t_s:.1f} s, mode {s.mode.name}, armed {s.armed}, "
              f"SoC {s.battery.soc:.3f}, consumed {s.battery.consumed_wh:.2f} Wh, "
              f"cutoff at {v.cutoff_time_s if v.cutoff_time_s is not None else '-'} s, "
              f"landed at {v.landing_time_s if v.landing_time_s is not None else '-'} s")
    print(f"simulated {runner.t_s:.1f} s in {runner.wall_s:.1f} s wall ({runner.real_time_factor:.1f} x real time)")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        scenario = load_scenario(args.scenario) if args.scenario else None
        cfg = _vehicle_config(args, scenario)
        profile = build_profile(cfg)
        signing_key = read_signing_key(args.signing_key_file) if args.signing_key_file else None
        vehicles = _build_vehicles(args, cfg, profile)
    except (ProfileError, ScenarioError, ValueError, OSError) as exc:
        sys.stderr.write(f"powersim: error: {exc}\n")
        return 2

    if scenario is not None:
        mode = "speedup" if args.speedup else "lockstep"
        outs = list(args.out or [])
    else:
        mode = "lockstep" if args.lockstep else "speedup"
        outs = list(args.out or DEFAULT_OUT)
    runner_holder: list[Runner] = []
    faces: list[MavlinkFace] = []
    if outs or args.tlog:
        clock = (lambda: runner_holder[0].t_s) if mode == "lockstep" else None
        try:
            faces = _open_faces(args, vehicles, outs, cfg, clock, signing_key)
        except (OSError, ValueError) as exc:
            sys.stderr.write(f"powersim: error: cannot open MAVLink output: {exc}\n")
            return 2
    truths = [TruthRecorder(v) for v in vehicles] if args.truth else []
    pilots = [ScenarioPilot(v, scenario.steps, name=f"v{v.sysid}") for v in vehicles] if scenario else []
    duration = args.duration if args.duration is not None else (SCENARIO_MAX_S if scenario else None)
    runner = Runner(vehicles, faces, pacing=Pacing(mode, args.speedup or 1.0), pilots=pilots, truths=truths,
                    duration_s=duration)
    runner_holder.append(runner)
    _run(runner, faces, truths, args)
    _report(vehicles, runner)
    if pilots and not all(p.done for p in pilots):
        sys.stderr.write("powersim: scenario did not finish within the duration\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "DEFAULT_OUT", "SCENARIO_MAX_S", "build_parser", "main"
]
