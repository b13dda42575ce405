"""Scenario files (TOML) and the pilot that flies them through the VehicleLike API.

Format::

    [vehicle]
    profile = "generic-1500"       # shipped name or path to a profile TOML
    payload_kg = 0.3               # switches the payload_mass effect on
    avionics_w = 8.0               # switches the avionics_load effect on
    effects = ["ground_effect"]    # extra effect ids to switch on
    effects_off = ["blade_profile"]
    wind_ned_m_s = [3.0, 0.0, 0.0]
    turbulence = 0.5               # gust sigma, m/s
    gust_tau_s = 2.0               # gust correlation time, s (sim.wind)
    ambient_temperature_c = 5.0    # air temperature, degC (default 25)
    battery_reporting = "px4"      # what the face reports as remaining: "truth" (default) or "px4"
    seed = 1
    initial_soc = 0.9
    capacity_factor = 0.9          # ageing: capacity x 0.9
    r0_factor = 1.5                # ageing: internal resistance x 1.5
    [vehicle.params]               # PX4 parameters (sim.commander.DEFAULT_PARAMS names)
    COM_LOW_BAT_ACT = 0
    [vehicle.pack]                 # the pack's truth (sim.vehicle_truth.PackTruth)
    ocv_soc = [0.0, 0.1, 0.5, 1.0]
    ocv_v_per_cell = [3.0, 3.4, 3.7, 4.1]
    r0_low_soc_gain = 1.5
    r0_arrhenius_k = 2260.0
    thermal_mass_j_k = 700.0
    thermal_conductance_w_k = 0.5
    [vehicle.power_train]          # sim.vehicle_truth.PowerTrainTruth
    esc_efficiency_throttle = [0.2, 0.5, 1.0]
    esc_efficiency = [0.80, 0.90, 0.95]
    thrust_coeff_factor = 1.1
    [vehicle.sensors]              # sim.vehicle_truth.SensorErrors
    current_gain = 1.04
    current_bias_a = 0.3
    [vehicle.effect_params.parasite_drag]
    drag_area_m2 = 0.05

    [[steps]]
    takeoff = { alt_m = 10 }
    [[steps]]
    goto = { north_m = 100, east_m = 0, alt_m = 10, speed_m_s = 8 }
    [[steps]]
    hover = { s = 30 }
    [[steps]]
    repeat = { until = "cutoff", steps = [ { goto = { north_m = 0, east_m = 0, alt_m = 10 } },
                                           { goto = { north_m = 50, east_m = 0, alt_m = 10 } } ] }
    [[steps]]
    land = {}

``repeat`` takes ``until = "cutoff"`` (the battery's true cutoff, see :mod:`sim.dynamics`) or
``count = N``. ``land`` and ``rtl`` wait until the vehicle has landed and disarmed. A failsafe that takes
the vehicle (battery LAND/RTL) ends the scenario once the vehicle is disarmed.
"""
from __future__ import annotations

import logging
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from powersvc.core import effects as fx
from powersvc.core.profile import Profile, ProfileError, load_profile
from sim.api import CommandResult, FlightMode, MissionItem
from sim.battery_reporting import BATTERY_REPORTING_MODES
from sim.dynamics import DEFAULT_AMBIENT_C
from sim.telemetry_streams import NoiseConfig, TelemetryConfig
from sim.vehicle import Environment
from sim.vehicle_truth import PackTruth, PowerTrainTruth, SensorErrors, apply_pack, apply_power_train, apply_sensors
from sim.wind import DEFAULT_GUST_TAU_S

log = logging.getLogger(__name__)

#: Lowest altitude a step may command, m: low enough for ground-effect hovers (z ~ R of a 10" prop).
MIN_STEP_ALT_M = 0.1
STEP_KINDS = ("takeoff", "goto", "hover", "land", "rtl", "repeat", "wait")
#: Acceptance radius of scenario gotos (m): tight enough for speed legs, loose enough not to circle.
GOTO_ACCEPTANCE_M = 1.5
#: A repeat{} loop that does no flying (e.g. an empty list) must not spin forever.
MAX_REPEAT_COUNT = 100000


class ScenarioError(ValueError):
    """A scenario file is malformed (message names the place)."""


@dataclass(frozen=True)
class VehicleConfig:
    profile: str = "generic-1500"
    payload_kg: float | None = None
    avionics_w: float | None = None
    effects: tuple[str, ...] = ()
    effects_off: tuple[str, ...] = ()
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence: float = 0.0
    seed: int = 0
    initial_soc: float | None = None
    capacity_factor: float = 1.0
    r0_factor: float = 1.0
    params: dict[str, float] = field(default_factory=dict)
    effect_params: dict[str, dict[str, Any]] = field(default_factory=dict)
    gust_tau_s: float = DEFAULT_GUST_TAU_S
    ambient_temperature_c: float = DEFAULT_AMBIENT_C
    battery_reporting: str = "truth"
    pack: PackTruth = PackTruth()
    power_train: PowerTrainTruth = PowerTrainTruth()
    sensors: SensorErrors = SensorErrors()


@dataclass(frozen=True)
class Scenario:
    vehicle: VehicleConfig
    steps: tuple[dict, ...]
    source: str = ""


# ------------------------------------------------------------------------------------------------
def build_profile(cfg: VehicleConfig) -> Profile:
    """The profile the simulator flies: the named one with the config's effects and ageing applied."""
    prof = load_profile(cfg.profile)
    enabled = [e for e in prof.effects.enabled if e not in cfg.effects_off]
    for e in cfg.effects:
        if e not in fx.CATALOG:
            raise ProfileError(f"unknown effect id {e!r}; known: {', '.join(fx.EFFECT_IDS)}")
        if e not in enabled:
            enabled.append(e)
    params = {k: dict(v) for k, v in cfg.effect_params.items()}
    if cfg.payload_kg is not None:
        if not (math.isfinite(cfg.payload_kg) and cfg.payload_kg >= 0):
            raise ProfileError(f"payload_kg must be >= 0, got {cfg.payload_kg}")
        enabled.append("payload_mass")
        params.setdefault("payload_mass", {})["payload_kg"] = float(cfg.payload_kg)
    if cfg.avionics_w is not None:
        if not (math.isfinite(cfg.avionics_w) and cfg.avionics_w >= 0):
            raise ProfileError(f"avionics_w must be >= 0, got {cfg.avionics_w}")
        enabled.append("avionics_load")
        params.setdefault("avionics_load", {})["power_w"] = float(cfg.avionics_w)
    prof = prof.with_effects(tuple(dict.fromkeys(enabled)), **params)
    for name, f in (("capacity_factor", cfg.capacity_factor), ("r0_factor", cfg.r0_factor)):
        if not (math.isfinite(f) and f > 0):
            raise ProfileError(f"{name} must be > 0, got {f}")
    if cfg.capacity_factor != 1.0:
        b = prof.battery
        prof = prof.replace("battery", capacity_ah=b.capacity_ah * cfg.capacity_factor,
                            reserve_ah=b.reserve_ah * cfg.capacity_factor)
    if cfg.r0_factor != 1.0:
        prof = prof.replace("battery", r0_ohm=prof.battery.r0_ohm * cfg.r0_factor)
    return apply_power_train(apply_pack(prof, cfg.pack), cfg.power_train)


def environment_of(cfg: VehicleConfig) -> Environment:
    """The air the scenario's vehicle flies in: wind, gusts, ambient temperature and the pack's start temperature."""
    return Environment(cfg.wind_ned_m_s, cfg.turbulence, gust_tau_s=cfg.gust_tau_s,
                       ambient_temperature_c=cfg.ambient_temperature_c,
                       initial_pack_temperature_c=cfg.pack.initial_temperature_c)


def telemetry_of(cfg: VehicleConfig, profile: Profile, noise: NoiseConfig = NoiseConfig()) -> TelemetryConfig:
    """What the face reports for the scenario's vehicle: ``noise`` with the power module's errors, and the battery
    estimate of ``battery_reporting`` (PX4 configured with ``profile``'s true pack)."""
    return TelemetryConfig(noise=apply_sensors(noise, cfg.sensors), battery_reporting=cfg.battery_reporting,
                           battery=profile.battery)


def _num(tbl, key, where, default=None, lo=-math.inf, hi=math.inf):
    if key not in tbl:
        if default is None:
            raise ScenarioError(f"{where}: missing '{key}'")
        return default
    v = tbl[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise ScenarioError(f"{where}.{key}: expected a finite number in [{lo}, {hi}], got {v!r}")
    return float(v)


def _numbers(tbl, key, where) -> tuple[float, ...]:
    """An optional list of finite numbers (empty when absent)."""
    v = tbl.get(key, [])
    if not (isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                                        for x in v)):
        raise ScenarioError(f"{where}.{key}: expected a list of finite numbers, got {v!r}")
    return tuple(float(x) for x in v)


def _table(veh, key, where) -> dict:
    """An optional sub-table of [vehicle] (empty when absent)."""
    t = veh.get(key, {})
    if not isinstance(t, dict):
        raise ScenarioError(f"{where}.{key}: must be a table")
    return t


def _only(tbl, cls, where) -> None:
    """One clear error for a key the sub-table's dataclass does not have."""
    unknown = set(tbl) - set(cls.__dataclass_fields__)
    if unknown:
        raise ScenarioError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}; known: "
                            f"{', '.join(cls.__dataclass_fields__)}")


def _choice(tbl, key, where, choices: tuple[str, ...]) -> str:
    v = tbl.get(key, choices[0])
    if v not in choices:
        raise ScenarioError(f"{where}.{key}: expected one of {', '.join(map(repr, choices))}, got {v!r}")
    return str(v)


def _optional(tbl, key, where, lo, hi) -> float | None:
    return _num(tbl, key, where, lo=lo, hi=hi) if key in tbl else None


def _pack(tbl, where) -> PackTruth:
    """[vehicle.pack]: ranges here, curve shape by the profile's own validation (build_profile)."""
    _only(tbl, PackTruth, where)
    return PackTruth(
        ocv_soc=_numbers(tbl, "ocv_soc", where), ocv_v_per_cell=_numbers(tbl, "ocv_v_per_cell", where),
        r0_low_soc_gain=_optional(tbl, "r0_low_soc_gain", where, 0.0, 100.0),
        r0_low_soc_scale=_optional(tbl, "r0_low_soc_scale", where, 1e-3, 1.0),
        r0_arrhenius_k=_optional(tbl, "r0_arrhenius_k", where, 0.0, 20000.0),
        thermal_mass_j_k=_optional(tbl, "thermal_mass_j_k", where, 1.0, 1e9),
        thermal_conductance_w_k=_optional(tbl, "thermal_conductance_w_k", where, 0.0, 1e6),
        initial_temperature_c=_optional(tbl, "initial_temperature_c", where, -60.0, 80.0),
    )


def _power_train(tbl, where) -> PowerTrainTruth:
    _only(tbl, PowerTrainTruth, where)
    x, eta = _numbers(tbl, "esc_efficiency_throttle", where), _numbers(tbl, "esc_efficiency", where)
    if len(x) != len(eta):
        raise ScenarioError(f"{where}: esc_efficiency_throttle and esc_efficiency need the same length, "
                            f"got {len(x)} and {len(eta)}")
    return PowerTrainTruth(
        esc_efficiency_throttle=x, esc_efficiency=eta,
        thrust_coeff_factor=_num(tbl, "thrust_coeff_factor", where, 1.0, 0.1, 10.0),
        torque_coeff_factor=_num(tbl, "torque_coeff_factor", where, 1.0, 0.1, 10.0),
        drag_factor=_num(tbl, "drag_factor", where, 1.0, 0.0, 10.0),
    )


def _sensors(tbl, where) -> SensorErrors:
    _only(tbl, SensorErrors, where)
    return SensorErrors(current_gain=_num(tbl, "current_gain", where, 1.0, 0.5, 2.0),
                        current_bias_a=_num(tbl, "current_bias_a", where, 0.0, -100.0, 100.0),
                        voltage_bias_v=_num(tbl, "voltage_bias_v", where, 0.0, -10.0, 10.0))


def parse_steps(steps, where: str) -> tuple[dict, ...]:
    """Validate a list of scenario steps (TOML tables of one step kind each); ``where`` names it in errors."""
    if not isinstance(steps, list):
        raise ScenarioError(f"{where}: expected a list of steps")
    out = []
    for i, st in enumerate(steps):
        w = f"{where}[{i}]"
        if not isinstance(st, dict) or len(st) != 1:
            raise ScenarioError(f"{w}: a step is a table with exactly one of {', '.join(STEP_KINDS)}")
        (kind, args), = st.items()
        if kind not in STEP_KINDS:
            raise ScenarioError(f"{w}: unknown step {kind!r}; known: {', '.join(STEP_KINDS)}")
        if not isinstance(args, dict):
            raise ScenarioError(f"{w}.{kind}: expected a table of arguments")
        w = f"{w}.{kind}"
        if kind == "takeoff":
            args = {"alt_m": _num(args, "alt_m", w, 2.5, MIN_STEP_ALT_M, 1000)}
        elif kind == "goto":
            args = {"north_m": _num(args, "north_m", w, lo=-1e5, hi=1e5), "east_m": _num(args, "east_m", w, lo=-1e5, hi=1e5),
                    "alt_m": _num(args, "alt_m", w, lo=MIN_STEP_ALT_M, hi=1000),
                    "speed_m_s": _num(args, "speed_m_s", w, math.nan, 0.1, 50) if "speed_m_s" in args else math.nan}
        elif kind in ("hover", "wait"):
            args = {"s": _num(args, "s", w, lo=0, hi=1e6)}
        elif kind == "repeat":
            until = args.get("until")
            if until not in (None, "cutoff"):
                raise ScenarioError(f"{w}.until: only 'cutoff' is supported, got {until!r}")
            count = int(_num(args, "count", w, 0, 0, MAX_REPEAT_COUNT)) if "count" in args else None
            if until is None and count is None:
                raise ScenarioError(f"{w}: give until = \"cutoff\" or count = N")
            inner = parse_steps(args.get("steps"), f"{w}.steps")
            if not inner:
                raise ScenarioError(f"{w}.steps: empty")
            if any("repeat" in s for s in inner):
                raise ScenarioError(f"{w}.steps: nested repeat is not supported")
            args = {"until": until, "count": count, "steps": inner}
        else:
            args = {}
        out.append({kind: args})
    return tuple(out)


def parse_scenario(data: dict, source: str = "") -> Scenario:
    where = source or "scenario"
    veh = data.get("vehicle", {})
    if not isinstance(veh, dict):
        raise ScenarioError(f"{where}: [vehicle] must be a table")
    known = set(VehicleConfig.__dataclass_fields__)
    unknown = set(veh) - known
    if unknown:
        raise ScenarioError(f"{where}.vehicle: unknown key(s) {', '.join(sorted(unknown))}")
    w = f"{where}.vehicle"
    wind = veh.get("wind_ned_m_s", [0.0, 0.0, 0.0])
    if not (isinstance(wind, list) and len(wind) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                            and math.isfinite(x) for x in wind)):
        raise ScenarioError(f"{w}.wind_ned_m_s: expected 3 finite numbers")
    for key in ("effects", "effects_off"):
        lst = veh.get(key, [])
        if not (isinstance(lst, list) and all(isinstance(e, str) for e in lst)):
            raise ScenarioError(f"{w}.{key}: expected a list of effect ids")
    params = veh.get("params", {})
    if not isinstance(params, dict):
        raise ScenarioError(f"{w}.params: must be a table")
    eparams = veh.get("effect_params", {})
    if not isinstance(eparams, dict) or not all(isinstance(v, dict) for v in eparams.values()):
        raise ScenarioError(f"{w}.effect_params: must be a table of tables")
    cfg = VehicleConfig(
        profile=str(veh.get("profile", "generic-1500")),
        payload_kg=_num(veh, "payload_kg", w, lo=0, hi=1000) if "payload_kg" in veh else None,
        avionics_w=_num(veh, "avionics_w", w, lo=0, hi=5000) if "avionics_w" in veh else None,
        effects=tuple(veh.get("effects", [])),
        effects_off=tuple(veh.get("effects_off", [])),
        wind_ned_m_s=tuple(float(x) for x in wind),
        turbulence=_num(veh, "turbulence", w, 0.0, 0.0, 50.0),
        seed=int(_num(veh, "seed", w, 0, 0, 2**32 - 1)),
        initial_soc=_num(veh, "initial_soc", w, lo=1e-3, hi=1.0) if "initial_soc" in veh else None,
        capacity_factor=_num(veh, "capacity_factor", w, 1.0, 1e-3, 10.0),
        r0_factor=_num(veh, "r0_factor", w, 1.0, 0.0, 100.0),
        params={str(k): _num(params, k, f"{w}.params") for k in params},
        effect_params={str(k): dict(v) for k, v in eparams.items()},
        gust_tau_s=_num(veh, "gust_tau_s", w, DEFAULT_GUST_TAU_S, 0.01, 3600.0),
        ambient_temperature_c=_num(veh, "ambient_temperature_c", w, DEFAULT_AMBIENT_C, -60.0, 70.0),
        battery_reporting=_choice(veh, "battery_reporting", w, BATTERY_REPORTING_MODES),
        pack=_pack(_table(veh, "pack", w), f"{w}.pack"),
        power_train=_power_train(_table(veh, "power_train", w), f"{w}.power_train"),
        sensors=_sensors(_table(veh, "sensors", w), f"{w}.sensors"),
    )
    steps = parse_steps(data.get("steps", []), f"{where}.steps")
    if not steps:
        raise ScenarioError(f"{where}: no [[steps]]")
    return Scenario(cfg, steps, source)


def load_scenario(path: str | Path) -> Scenario:
    p = Path(path)
    if not p.is_file():
        raise ScenarioError(f"scenario file not found: {p}")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: invalid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{p}: not UTF-8 text: {exc}") from exc
    return parse_scenario(data, str(p))


# ------------------------------------------------------------------------------------------------
class ScenarioPilot:
    """Flies the steps of a scenario through the VehicleLike API; ``update(t)`` once per runner tick."""

    def __init__(self, vehicle, steps, *, name: str = ""):
        self.v = vehicle
        self.name = name
        self._stack: list[list] = [[list(steps), 0, None]]  # [steps, index, repeat-args]
        self._active: dict | None = None
        self._t0 = 0.0
        self.done = False
        self.failsafe = False
        #: The flight is over (a failsafe took the vehicle, or the cutoff came in the takeoff): wait for the disarm.
        self._ending = False
        self.log: list[tuple[float, str]] = []
        self.leg_log: list[tuple[float, float, str]] = []  # (t_start, t_end, step description)

    def _note(self, t, text):
        self.log.append((t, text))
        log.info("[%s %.2f s] %s", self.name, t, text)

    def _next_step(self, t) -> dict | None:
        while self._stack:
            frame = self._stack[-1]
            steps, i, rep = frame
            if i < len(steps):
                frame[1] += 1
                st = steps[i]
                (kind, args), = st.items()
                if kind == "repeat":
                    self._stack.append([list(args["steps"]), 0, {"until": args["until"], "left": args["count"]}])
                    continue
                return st
            if rep is not None:
                snap = self.v.snapshot()
                again = (rep["until"] == "cutoff" and not snap.battery.cutoff_reached) or (
                    rep["left"] is not None and rep["left"] > 1)
                if rep["left"] is not None:
                    rep["left"] -= 1
                if again and snap.armed:
                    frame[1] = 0
                    continue
            self._stack.pop()
        return None

    def _begin(self, st: dict, t: float) -> None:
        (kind, args), = st.items()
        v = self.v
        self._active = st
        self._t0 = t
        self._note(t, f"step {kind} {args if kind != 'repeat' else ''}")
        if kind == "takeoff":
            if not v.snapshot().armed:
                r = v.arm()
                if r != CommandResult.ACCEPTED:
                    self._note(t, f"arm refused ({r.name}); scenario ends")
                    self.done = True
                    return
            self._target_alt = args["alt_m"]
            v.takeoff(args["alt_m"])
        elif kind == "goto":
            v.set_mission([MissionItem(0, 16, args["north_m"], args["east_m"], args["alt_m"],
                                       acceptance_radius_m=GOTO_ACCEPTANCE_M, speed_m_s=args["speed_m_s"])])
            v.start_mission(0)
        elif kind == "hover":
            # Already loitering at the last target (after takeoff or a goto): keep that point.
            if v.snapshot().mode != FlightMode.HOLD:
                v.hold()
        elif kind == "land":
            v.land()
        elif kind == "rtl":
            if v.return_to_launch() != CommandResult.ACCEPTED:
                v.land()

    def _finished(self, st: dict, t: float) -> bool:
        (kind, args), = st.items()
        s = self.v.snapshot()
        if kind == "takeoff":
            return s.mode == FlightMode.HOLD and abs(-s.pos_ned_m[2] - args["alt_m"]) < 0.5
        if kind == "goto":
            return s.mode == FlightMode.HOLD and s.mission_current >= s.mission_count
        if kind in ("hover", "wait"):
            return t - self._t0 >= args["s"]
        if kind in ("land", "rtl"):
            return not s.armed
        return True

    def _in_repeat_until_cutoff(self) -> bool:
        return any(fr[2] is not None and fr[2]["until"] == "cutoff" for fr in self._stack)

    def _end_flight(self, t: float, s) -> bool:
        """The flight is over: wait until the vehicle has landed and disarmed (the commander's landing: a
        disarm may leave LAND for another mode in the same tick, so the mode is not waited for), then stop."""
        if not s.armed:
            self._note(t, "disarmed after failsafe; scenario ends" if self.failsafe else "disarmed; scenario ends")
            if self._active is not None:
                self.leg_log.append((self._t0, t, str(self._active)))
                self._active = None
            self.done = True
        return self.done

    def _cutoff_in_takeoff(self, t: float, s) -> bool:
        """The cutoff came before the takeoff reached its altitude: no step after it can be flown (a repeat
        until the cutoff is over before it began), so the flight ends here: landed by the commander's cutoff
        failsafe, or by the pilot where the failsafe does not act (still on the ground)."""
        self._note(t, "battery cutoff during the takeoff: the flight ends")
        if s.mode not in (FlightMode.LAND, FlightMode.RTL):
            self.v.land()
        self._ending = True
        return self._end_flight(t, self.v.snapshot())

    def update(self, t: float) -> bool:
        if self.done:
            return True
        s = self.v.snapshot()
        if self._ending:
            return self._end_flight(t, s)
        if self._active is not None:
            (kind, _), = self._active.items()
            if kind == "takeoff" and s.battery.cutoff_reached and s.armed:
                return self._cutoff_in_takeoff(t, s)
            # A failsafe took the vehicle: let it finish, then stop.
            if kind not in ("land", "rtl") and s.mode in (FlightMode.LAND, FlightMode.RTL):
                if not self.failsafe:
                    self.failsafe = True
                    self._note(t, f"failsafe {s.mode.name} took over")
                self._ending = True
                return self._end_flight(t, s)
            if self._in_repeat_until_cutoff() and s.battery.cutoff_reached:
                # Leave the loop at once: pop to the frame below the repeat.
                while self._stack and not (self._stack[-1][2] is not None and self._stack[-1][2]["until"] == "cutoff"):
                    self._stack.pop()
                if self._stack:
                    self._stack.pop()
                self._note(t, "battery cutoff: leaving repeat")
                self.leg_log.append((self._t0, t, str(self._active)))
                self._active = None
            elif self._finished(self._active, t):
                self.leg_log.append((self._t0, t, str(self._active)))
                self._active = None
            else:
                return False
        st = self._next_step(t)
        if st is None:
            self._note(t, "scenario complete")
            self.done = True
            return True
        self._begin(st, t)
        return self.done


__all__ = [
    "MIN_STEP_ALT_M", "STEP_KINDS", "GOTO_ACCEPTANCE_M", "MAX_REPEAT_COUNT", "ScenarioError", "parse_steps",
    "VehicleConfig", "Scenario", "build_profile", "environment_of", "telemetry_of", "parse_scenario", "load_scenario",
    "ScenarioPilot",
]
