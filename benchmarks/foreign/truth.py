"""A foreign flight file -> what the service is told (the nameplate profile of ``powersvc profile new`` and the
configured limit) and what the simulator flies (the nameplate perturbed by the flight's draws).

Every draw reaches the simulator as a parameter of its one physics (powersvc/core, through the truth knobs of
sim/vehicle_truth.py, the Environment and the face's TelemetryConfig); :func:`applied_perturbations` says how,
and the report prints it.
"""
from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks import accuracy as acc
from benchmarks.foreign.catalog import AIRFRAMES_PATH, CURVES_PATH, Airframe, load_airframes, load_curves
from benchmarks.foreign.draws import FLIGHTS_DIR, AeroDraw, FlightDraw, PackDraw, SensorDraw, WindDraw

__all__ = [
    "ESC_LOW_THROTTLE", "PACK_SPECIFIC_ENERGY_WH_KG", "CELL_SPECIFIC_HEAT_J_KG_K", "BATTERY_REPORTING", "BATTERY_ONLY_STATUS_PERIOD_S", "BATTERY_ONLY_RATES_HZ",
    "BATTERY_ONLY_MESSAGES", "load_flight", "ForeignFlight", "load_foreign",
    "R0_LOW_SOC_AT", "R0_MID_SOC", "nameplate_profile_text", "nameplate_profile", "r0_shape", "pack_truth",
    "power_train_truth", "truth_profile", "truth_environment", "truth_telemetry", "applied_perturbations",
]

#: The throttle (rotor speed / maximum speed, docs/physics.md) at which the draws' low-load ESC/motor
#: efficiency is given (draws.py); the efficiency is linear from there to full throttle. 0.2: the lowest
#: throttle a multirotor flies at, just above ArduPilot's MOT_SPIN_MIN default 0.15 (the minimum in-flight
#: output; AP_MotorsMulticopter parameters), below hover (MOT_THST_HOVER default 0.35).
ESC_LOW_THROTTLE = 0.2
#: Pack mass from its energy: LiPo / Li-ion drone packs hold 150-250 Wh/kg (e.g. Tattu, Molicel P42A pack
#: datasheets); 180 Wh/kg.
PACK_SPECIFIC_ENERGY_WH_KG = 180.0
#: Specific heat of Li-ion / LiPo cells, ~1 J/(g K) (Maleki et al., J. Electrochem. Soc. 146, 947 (1999)).
CELL_SPECIFIC_HEAT_J_KG_K = 1000.0
#: What the face reports as battery_remaining: PX4's own estimate (sim/battery_reporting.py), as a real PX4
#: vehicle sends it, never the truth.
BATTERY_REPORTING = "px4"
#: SoC points of the drawn R0 ratio near empty (draws.R0_LOW_SOC_FACTOR_RANGE: R0 at 5 % over R0 at 50 %).
R0_LOW_SOC_AT = 0.05
R0_MID_SOC = 0.5
#: What a smart-battery log carries (the battery-only set): HEARTBEAT, and BATTERY_STATUS every ~12 s
#: (the issue's real packs), every other stream off.
BATTERY_ONLY_STATUS_PERIOD_S = 12.0


def _battery_only_rates() -> dict[str, float]:
    from sim.telemetry_streams import DEFAULT_RATES_HZ

    rates = {k: 0.0 for k in DEFAULT_RATES_HZ}
    rates.update(HEARTBEAT=1.0, BATTERY_STATUS=1.0 / BATTERY_ONLY_STATUS_PERIOD_S)
    return rates


BATTERY_ONLY_RATES_HZ = _battery_only_rates()
#: The battery-only tlog keeps these records only (the face's event messages, STATUSTEXT, MISSION_CURRENT, dropped).
BATTERY_ONLY_MESSAGES = ("HEARTBEAT", "BATTERY_STATUS")


def load_flight(path: Path) -> tuple[FlightDraw, str]:
    """The draws of one flight file (steps validated by sim.scenario.parse_steps) and its text."""
    from sim.scenario import parse_steps

    text = Path(path).read_text(encoding="utf-8")
    d = tomllib.loads(text)
    f, w = d["foreign"], d["wind"]
    fd = FlightDraw(str(f["name"]), str(f["set"]), str(f["airframe"]), int(f["seed"]), str(f["mission"]),
                    PackDraw(**{k: v for k, v in d["pack"].items()}), AeroDraw(**d["aero"]), SensorDraw(**d["sensors"]),
                    WindDraw(tuple(float(x) for x in w["wind_ned_m_s"]), float(w["turbulence_m_s"]),
                             float(w["gust_tau_s"])),
                    parse_steps(d["steps"], f"{path}.steps"), float(f.get("soc_limit", math.nan)))
    if fd.set not in ("full", "battery_only"):
        raise ValueError(f"{path}: [foreign] set must be 'full' or 'battery_only', got {fd.set!r}")
    return fd, text


def nameplate_profile_text(af: Airframe) -> str:
    """Exactly what `powersvc profile new` prints for the airframe (the same function behind the CLI)."""
    from powersvc.core.profile_new import generate_profile_toml

    return generate_profile_toml(mass_kg=af.mass_kg, rotors=af.rotors, rotor_radius_m=af.rotor_radius_m,
                                 arm_m=af.arm_m, cells=af.cells, capacity_ah=af.capacity_ah,
                                 chemistry=af.chemistry, name=af.name)


def nameplate_profile(af: Airframe):
    from powersvc.core.profile_new import check_profile_text

    return check_profile_text(nameplate_profile_text(af))


def r0_shape(pk: PackDraw) -> dict[str, float]:
    """The draws' R0 ratios as the coefficients of powersvc.core.battery.r0_ohm_at (the one formula):
    R0(0.05)/R0(0.5) = r0_low_soc_factor at the default scale (``R0_LOW_SOC_SCALE_DEFAULT``, passed on
    explicitly), R0(0 C)/R0(25 C) = r0_cold_factor_0c."""
    from powersvc.core.profile import KELVIN_AT_0_C, R0_LOW_SOC_SCALE_DEFAULT, R0_REFERENCE_C

    scale = R0_LOW_SOC_SCALE_DEFAULT
    a, b = math.exp(-R0_LOW_SOC_AT / scale), math.exp(-R0_MID_SOC / scale)
    f = pk.r0_low_soc_factor
    gain = (f - 1.0) / (a - f * b)
    inv = 1.0 / KELVIN_AT_0_C - 1.0 / (R0_REFERENCE_C + KELVIN_AT_0_C)
    return {"r0_low_soc_gain": gain, "r0_low_soc_scale": scale, "r0_arrhenius_k": math.log(pk.r0_cold_factor_0c) / inv}


def pack_truth(fd: FlightDraw, nameplate):
    """[vehicle.pack] of the flight: the published curve, the R0 shape, the pack's heat capacity (from its
    nameplate energy) and its loss to the air."""
    from sim.vehicle_truth import PackTruth

    c = load_curves()[fd.pack.curve]
    b = nameplate.battery
    mass_kg = b.nominal_energy_wh * fd.pack.capacity_factor / PACK_SPECIFIC_ENERGY_WH_KG
    return PackTruth(ocv_soc=c.soc, ocv_v_per_cell=c.v_per_cell, **r0_shape(fd.pack),
                     thermal_mass_j_k=mass_kg * CELL_SPECIFIC_HEAT_J_KG_K,
                     thermal_conductance_w_k=fd.pack.thermal_conductance_w_k)


def power_train_truth(ae: AeroDraw):
    """[vehicle.power_train]: the ESC x motor efficiency line from 20 % to full throttle, the coefficient factors."""
    from sim.vehicle_truth import PowerTrainTruth

    return PowerTrainTruth(esc_efficiency_throttle=(ESC_LOW_THROTTLE, 1.0),
                           esc_efficiency=(ae.esc_efficiency_low, ae.esc_efficiency_full),
                           thrust_coeff_factor=ae.thrust_factor, torque_coeff_factor=ae.torque_factor,
                           drag_factor=ae.drag_factor)


def truth_profile(fd: FlightDraw, nameplate) -> Any:
    """The nameplate moved by the draws, through the simulator's truth knobs (sim.vehicle_truth)."""
    from sim.vehicle_truth import apply_pack, apply_power_train

    pk, b = fd.pack, nameplate.battery
    changes: dict[str, Any] = {"capacity_ah": b.capacity_ah * pk.capacity_factor,
                               "reserve_ah": b.reserve_ah * pk.capacity_factor, "r0_ohm": b.r0_ohm * pk.r0_factor}
    if math.isfinite(pk.truth_cutoff_v_per_cell):
        changes["cutoff_v_per_cell"] = pk.truth_cutoff_v_per_cell
    p = apply_power_train(apply_pack(nameplate.replace("battery", **changes), pack_truth(fd, nameplate)),
                          power_train_truth(fd.aero))
    if p.effects.is_on("induced"):
        # C_P of the prop scales with k_M; the induced-power factor is what reproduces C_P (profile_new.py).
        kappa = float(p.effects.get("induced", "induced_power_factor"))
        p = p.with_effects(None, induced={"induced_power_factor": kappa * fd.aero.torque_factor})
    return p


def truth_environment(fd: FlightDraw):
    """The air: mean wind, gusts and their correlation time, the ambient temperature (the pack soaked at it)."""
    from sim.vehicle import Environment

    w = fd.wind
    return Environment(w.wind_ned_m_s, w.turbulence_m_s, gust_tau_s=w.gust_tau_s,
                       ambient_temperature_c=fd.pack.temperature_c)


def truth_telemetry(fd: FlightDraw, truth, battery_only: bool):
    """What the face reports: the power module's gain and offsets, PX4's own battery estimate (configured with
    the true pack) as battery_remaining, and for the battery-only set only the smart-battery streams."""
    from sim.telemetry_streams import NoiseConfig, TelemetryConfig
    from sim.vehicle_truth import SensorErrors, apply_sensors

    se = fd.sensors
    noise = apply_sensors(NoiseConfig(), SensorErrors(se.current_gain, se.current_offset_a, se.voltage_offset_v))
    return TelemetryConfig(rates_hz=BATTERY_ONLY_RATES_HZ if battery_only else None, noise=noise,
                           battery_reporting=BATTERY_REPORTING, battery=truth.battery)


def applied_perturbations(fd: FlightDraw) -> dict[str, str]:
    """What the truth carries (each through a parameter of the one physics: sim.vehicle_truth)."""
    del fd
    return {"OCV curve": "the published curve ([vehicle.pack] ocv_soc / ocv_v_per_cell)",
            "capacity, R0": "x the drawn factors", "R0 near empty and in the cold": "battery.r0_ohm_at coefficients",
            "pack temperature": "soaked at the drawn ambient, heated by its losses, cooled to the air; reported in "
                                "BATTERY_STATUS",
            "rotor thrust/torque, drag": "x the drawn factors (torque also scales the induced-power factor)",
            "ESC x motor efficiency": "linear in throttle from 20 % to full",
            "current sensor": "gain and offset", "voltage sensor": "offset", "wind": "mean, gusts, gust time",
            "battery_remaining": "PX4's estimate (battery_reporting = px4)"}


def _data_version() -> str:
    h = hashlib.sha256()
    for p in (CURVES_PATH, AIRFRAMES_PATH, Path(__file__)):
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class ForeignFlight:
    """One flight file of the foreign suite (implements :class:`benchmarks.accuracy.Flyable`)."""

    name: str
    path: Path
    text: str
    draw: FlightDraw
    initial_soc: float | None = None  # override (quick / smoke runs); None = the draw's

    @property
    def airframe(self) -> Airframe:
        return load_airframes()[self.draw.airframe]

    @property
    def battery_only(self) -> bool:
        return self.draw.set == "battery_only"

    @property
    def key(self) -> str:
        h = hashlib.sha256()
        for part in (self.text, repr(self.initial_soc), acc.code_version(), _data_version()):
            h.update(part.encode())
        return f"{self.name}-{h.hexdigest()[:16]}"

    def nameplate(self):
        return nameplate_profile(self.airframe)

    def fly_spec(self) -> acc.FlySpec:
        fd = self.draw
        soc = fd.pack.initial_soc if self.initial_soc is None else self.initial_soc
        truth = truth_profile(fd, self.nameplate())
        return acc.FlySpec(fd.name, truth, fd.steps, fd.seed, truth_environment(fd),
                           truth_telemetry(fd, truth, self.battery_only), soc, {"COM_LOW_BAT_ACT": 0.0},
                           BATTERY_ONLY_MESSAGES if self.battery_only else None)


def load_foreign(names: list[str] | None = None, *, initial_soc: float | None = None,
                 flights_dir: Path = FLIGHTS_DIR, sets: tuple[str, ...] = ("full", "battery_only")) -> list[ForeignFlight]:
    out = []
    for p in sorted(Path(flights_dir).glob("*.toml")):
        if names and p.stem not in names:
            continue
        fd, text = load_flight(p)
        if fd.set in sets:
            out.append(ForeignFlight(fd.name, p, text, fd, initial_soc))
    if names:
        missing = set(names) - {f.name for f in out}
        if missing:
            raise ValueError(f"unknown foreign flight(s): {', '.join(sorted(missing))}")
    return out
