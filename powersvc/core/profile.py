"""Vehicle profiles: immutable, validated parameter objects loaded from TOML.

A profile describes one airframe (mass, inertia, rotor geometry), its propulsion (rotor
aerodynamic coefficients, DC motor, ESC), its battery (equivalent circuit) and which terms of
the effect catalog (:mod:`powersvc.core.effects`) are switched on with which coefficients.
The simulator's truth and the estimator's model are both profiles; they differ only in what
is switched on and in the coefficients, never in formulas.

Frames: body FRD (x forward, y right, z down), world NED, as PX4. Rotor positions are body FRD
metres. A rotor's ``direction`` is its spin seen from above: ``ccw`` or ``cw``.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from . import effects as catalog
from .effects import EffectConfig
from .errors import ProfileError
from .units import STANDARD_GRAVITY_M_S2, kv_rpm_per_v_to_ke_v_s_rad

__all__ = [
    "ProfileError", "EffectConfig", "SCHEMA_VERSION", "PROFILE_PACKAGE", "OCV_TABLES_V_PER_CELL",
    "NOMINAL_V_PER_CELL", "CHEMISTRY_ALIASES", "KELVIN_AT_0_C", "R0_REFERENCE_C", "R0_LOW_SOC_SCALE_DEFAULT", "validate_ocv_curve", "validate_esc_curve", "Rotor", "Airframe", "RotorParams", "MotorParams",
    "BatteryParams", "Profile", "layout_rotors", "profile_from_dict", "shipped_profile_names", "load_profile",
]

SCHEMA_VERSION = 1
PROFILE_PACKAGE = "powersvc.core.profiles"


# --------------------------------------------------------------------------------------------
# OCV(SoC) tables per chemistry, volts per cell at rest, SoC ascending 0..1.
# LiPo: typical rest curve of a LiCoO2 polymer cell (3.27 V empty to 4.20 V full), as used by
# ArduPilot SITL's battery model (libraries/SITL/SIM_Battery.cpp, table of 11 points) and
# PX4's 3.5/4.05 V empty/full defaults bracketed by it.
# Li-ion: typical NMC 18650/21700 rest curve (2.75 V empty to 4.20 V full, e.g. Samsung
# INR21700-40T / Molicel P42A datasheet discharge at C/20).
# LiHV: high-voltage LiCoO2/graphite polymer cell charged to 4.35 V (nominal 3.80 V, discharge
# floor 3.0-3.3 V: the LiHV pack datasheets of Gens ace, Grepow and Tattu; docs/physics.md
# "Chemistries"). Same electrode pair as the LiPo row, so below half charge it follows the LiPo
# curve; the extra charge the higher end-of-charge voltage stores sits in the upper half, where the
# LiPo row's rise above its 50 % point (3.82 V) is stretched to reach 4.35 V at full.
OCV_TABLES_V_PER_CELL: Mapping[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "lipo": (
        (0.00, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.00),
        (3.27, 3.61, 3.69, 3.73, 3.77, 3.79, 3.82, 3.87, 3.93, 4.00, 4.08, 4.20),
    ),
    "liion": (
        (0.00, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.00),
        (2.75, 3.20, 3.35, 3.49, 3.58, 3.64, 3.71, 3.79, 3.88, 3.98, 4.08, 4.20),
    ),
    "lihv": (
        (0.00, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.00),
        (3.27, 3.61, 3.69, 3.73, 3.77, 3.79, 3.82, 3.89, 3.97, 4.07, 4.18, 4.35),
    ),
}
#: Nominal cell voltage used for rated pack energy (capacity x nominal voltage), as packs are labelled
#: (LiPo 3.7 V: seed 001 "1500 mAh at 14.8 V (22.2 Wh)" for 4S; Li-ion NMC 3.6 V, IEC 61960; LiHV 3.8 V,
#: the LiHV pack datasheets named above).
NOMINAL_V_PER_CELL = {"lipo": 3.7, "liion": 3.6, "lihv": 3.8}
CHEMISTRY_ALIASES = {"lipo": "lipo", "li-po": "lipo", "lipoly": "lipo", "liion": "liion", "li-ion": "liion",
                     "lihv": "lihv", "li-hv": "lihv", "lipo-hv": "lihv", "lipohv": "lihv", "hv-lipo": "lihv"}
#: 0 degC in kelvin (the Arrhenius factor of :func:`powersvc.core.battery.r0_ohm_at` works in kelvin).
KELVIN_AT_0_C = 273.15
#: Temperature at which ``BatteryParams.r0_ohm`` is given: 25 degC, the datasheet convention (IEC 61960).
R0_REFERENCE_C = 25.0
#: SoC over which R0's rise near empty decays (e-folding) when the profile gives none: 0.1, the last tenth
#: of the charge, where the fuel-gauge resistance tables of powersvc/estimation/prior_cells.toml rise.
R0_LOW_SOC_SCALE_DEFAULT = 0.1


def validate_ocv_curve(soc_points, v_per_cell, *, where: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """A rest curve as two float tuples, or ProfileError: the same length >= 2, finite, SoC strictly
    ascending from exactly 0 to exactly 1, OCV per cell positive and non-decreasing."""
    try:
        soc = tuple(float(x) for x in soc_points)
        v_cell = tuple(float(x) for x in v_per_cell)
    except (TypeError, ValueError) as exc:
        raise ProfileError(f"{where}.ocv_soc / ocv_v_per_cell: expected two lists of numbers ({exc})") from exc
    if len(soc) != len(v_cell) or len(soc) < 2:
        raise ProfileError(f"{where}.ocv_soc / ocv_v_per_cell: need two lists of the same length >= 2, "
                           f"got {len(soc)} and {len(v_cell)}")
    if not all(math.isfinite(x) for x in soc + v_cell):
        raise ProfileError(f"{where}.ocv_soc / ocv_v_per_cell: values must be finite")
    if soc[0] != 0.0 or soc[-1] != 1.0 or any(b <= a for a, b in zip(soc, soc[1:])):
        raise ProfileError(f"{where}.ocv_soc: must rise strictly from 0 to 1, got {list(soc)}")
    if v_cell[0] <= 0 or any(b < a for a, b in zip(v_cell, v_cell[1:])):
        raise ProfileError(f"{where}.ocv_v_per_cell: must be positive and non-decreasing, got {list(v_cell)}")
    return soc, v_cell


def validate_esc_curve(throttle, efficiency, *, where: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """An ESC/motor efficiency curve as two float tuples, or ProfileError: the same length >= 1, throttle
    strictly ascending in [0, 1], efficiency in (0, 1]."""
    try:
        x = tuple(float(v) for v in throttle)
        eta = tuple(float(v) for v in efficiency)
    except (TypeError, ValueError) as exc:
        raise ProfileError(f"{where}.esc_efficiency_throttle / esc_efficiency_curve: expected numbers ({exc})") from exc
    if len(x) != len(eta) or not x:
        raise ProfileError(f"{where}.esc_efficiency_throttle / esc_efficiency_curve: need two lists of the same "
                           f"length >= 1, got {len(x)} and {len(eta)}")
    if not all(math.isfinite(v) for v in x + eta):
        raise ProfileError(f"{where}.esc_efficiency_throttle / esc_efficiency_curve: values must be finite")
    if x[0] < 0 or x[-1] > 1 or any(b <= a for a, b in zip(x, x[1:])):
        raise ProfileError(f"{where}.esc_efficiency_throttle: must rise strictly within [0, 1], got {list(x)}")
    if any(not 0 < e <= 1 for e in eta):
        raise ProfileError(f"{where}.esc_efficiency_curve: each efficiency must be in (0, 1], got {list(eta)}")
    return x, eta


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Rotor:
    x_m: float
    y_m: float
    z_m: float
    #: +1 for counter-clockwise seen from above, -1 for clockwise.
    spin: int

    @property
    def position_frd_m(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.z_m])


@dataclass(frozen=True)
class Airframe:
    mass_kg: float
    inertia_kg_m2: tuple[tuple[float, float, float], ...]
    g_m_s2: float = STANDARD_GRAVITY_M_S2
    #: Maximum tilt the flight controller commands (simulator), PX4 MPC_TILTMAX_AIR default 45 deg.
    max_tilt_deg: float = 35.0

    @property
    def inertia(self) -> np.ndarray:
        return np.array(self.inertia_kg_m2, dtype=float)


@dataclass(frozen=True)
class RotorParams:
    """Propeller/rotor aerodynamics, identical for every rotor of the airframe."""

    radius_m: float
    #: Static thrust coefficient k_F: T = k_F w^2 at the reference density [N s^2/rad^2].
    thrust_coeff_n_s2: float
    #: Static drag-torque coefficient k_M: Q = k_M w^2 at the reference density [N m s^2/rad^2].
    torque_coeff_n_m_s2: float
    reference_density_kg_m3: float = 1.225
    #: Rotor + motor rotating inertia [kg m^2] (J of the DC motor model).
    inertia_kg_m2: float = 0.0
    max_speed_rad_s: float = math.inf
    #: First-order speed response of the ESC/motor (simulator) [s].
    time_constant_s: float = 0.02
    blades: int = 2
    chord_m: float = 0.0

    @property
    def disc_area_m2(self) -> float:
        return math.pi * self.radius_m**2

    @property
    def max_thrust_n(self) -> float:
        """Static thrust of one rotor at its maximum speed and the reference density."""
        return self.thrust_coeff_n_s2 * self.max_speed_rad_s**2

    @property
    def solidity(self) -> float:
        """Blade solidity sigma = N c / (pi R)."""
        return self.blades * self.chord_m / (math.pi * self.radius_m)


@dataclass(frozen=True)
class MotorParams:
    """Armature-controlled DC motor, V = R I + L dI/dt + Ke w, Kt I = J w' + B w + Q_load."""

    ke_v_s_rad: float
    resistance_ohm: float
    inductance_h: float = 0.0
    viscous_friction_n_m_s: float = 0.0
    no_load_current_a: float = 0.0
    esc_efficiency: float = 1.0
    #: ESC/motor efficiency that depends on throttle (docs/physics.md §3.1): throttle points (rotor speed
    #: over ``RotorParams.max_speed_rad_s``, strictly ascending in [0, 1]) and the efficiency at each (0, 1],
    #: interpolated linearly and held beyond the ends. Empty: the scalar ``esc_efficiency`` (the default).
    esc_efficiency_throttle: tuple[float, ...] = ()
    esc_efficiency_curve: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.esc_efficiency_throttle or self.esc_efficiency_curve:
            x, eta = validate_esc_curve(self.esc_efficiency_throttle, self.esc_efficiency_curve, where="motor")
            object.__setattr__(self, "esc_efficiency_throttle", x)
            object.__setattr__(self, "esc_efficiency_curve", eta)

    @property
    def kt_n_m_a(self) -> float:
        # SI units: torque constant equals back-EMF constant.
        return self.ke_v_s_rad


@dataclass(frozen=True)
class BatteryParams:
    chemistry: str
    cells_series: int
    capacity_ah: float
    r0_ohm: float
    rc_r1_ohm: float
    rc_c1_f: float
    cutoff_v_per_cell: float
    reserve_ah: float = 0.0
    cells_parallel: int = 1
    #: Initial state of charge of a simulated pack (0..1].
    initial_soc: float = 1.0
    #: The pack's own rest curve (per cell), replacing the chemistry's table everywhere when given:
    #: SoC points strictly ascending from 0 to 1 and the OCV per cell at each, non-decreasing
    #: (:func:`validate_ocv_curve`). Empty: the chemistry's table (``OCV_TABLES_V_PER_CELL``).
    ocv_soc: tuple[float, ...] = ()
    ocv_v_per_cell: tuple[float, ...] = ()
    #: R0 rise near empty, R0 (1 + gain exp(-SoC / scale)) (:func:`powersvc.core.battery.r0_ohm_at`,
    #: docs/physics.md "Resistance near empty and in the cold"). Gain 0: no rise (today's pack).
    r0_low_soc_gain: float = 0.0
    #: SoC over which the rise near empty decays (e-folding), 0..1.
    r0_low_soc_scale: float = R0_LOW_SOC_SCALE_DEFAULT
    #: Arrhenius activation temperature Ea / R [K] of R0: R0 x exp(k (1/T - 1/T_ref)). 0: no
    #: temperature dependence. ~2260 K doubles R0 from 25 degC to 0 degC (docs/physics.md).
    r0_arrhenius_k: float = 0.0
    #: Temperature at which ``r0_ohm`` holds [degC].
    r0_reference_c: float = R0_REFERENCE_C
    #: Heat capacity of the pack [J/K] (:func:`powersvc.core.battery.pack_temperature_rate_c_s`). inf: the
    #: pack's temperature does not change (isothermal, the default).
    thermal_mass_j_k: float = math.inf
    #: Heat conductance from the pack to the air [W/K] (convective cooling, h x area).
    thermal_conductance_w_k: float = 0.0

    #: The limits the remaining time runs to besides ``cutoff_v_per_cell`` (loaded V per cell) and
    #: ``reserve_ah`` (charge left, Ah): a critical SoC (0..1, PX4 BAT_CRIT_THR) and an energy reserve
    #: (Wh left at rest); 0 = not set. The first limit reached ends the flight
    #: (:mod:`powersvc.core.endurance.stop`, docs/service.md "Limits").
    reserve_soc: float = 0.0
    reserve_wh: float = 0.0

    def __post_init__(self) -> None:
        if self.ocv_soc or self.ocv_v_per_cell:
            soc, v_cell = validate_ocv_curve(self.ocv_soc, self.ocv_v_per_cell, where="battery")
            object.__setattr__(self, "ocv_soc", soc)
            object.__setattr__(self, "ocv_v_per_cell", v_cell)

    @property
    def ocv_curve_v_per_cell(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(SoC points, OCV per cell): the pack's own curve when given, else its chemistry's table.

        The one accessor of the rest curve: everything that needs OCV(SoC) reads it here."""
        if self.ocv_soc:
            return self.ocv_soc, self.ocv_v_per_cell
        return OCV_TABLES_V_PER_CELL[self.chemistry]

    @property
    def ocv_table(self) -> tuple[np.ndarray, np.ndarray]:
        soc, v_cell = self.ocv_curve_v_per_cell
        return np.asarray(soc), np.asarray(v_cell) * self.cells_series

    @property
    def full_voltage_v(self) -> float:
        return self.ocv_curve_v_per_cell[1][-1] * self.cells_series

    @property
    def cutoff_voltage_v(self) -> float:
        return self.cutoff_v_per_cell * self.cells_series

    @property
    def nominal_voltage_v(self) -> float:
        return NOMINAL_V_PER_CELL[self.chemistry] * self.cells_series

    @property
    def nominal_energy_wh(self) -> float:
        """Rated pack energy: capacity x nominal voltage (how packs are labelled)."""
        return self.capacity_ah * self.nominal_voltage_v

    @property
    def usable_energy_wh(self) -> float:
        """Rated energy above the reserve."""
        return self.usable_capacity_ah * self.nominal_voltage_v

    @property
    def usable_capacity_ah(self) -> float:
        return self.capacity_ah - self.reserve_ah


@dataclass(frozen=True)
class Profile:
    name: str
    description: str
    airframe: Airframe
    rotors: tuple[Rotor, ...]
    rotor: RotorParams
    motor: MotorParams
    battery: BatteryParams
    effects: EffectConfig
    #: Coefficients of the closed-form literature models, by model id (``liu``, ``zeng``, ...).
    literature: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    source: str = ""

    @property
    def n_rotors(self) -> int:
        return len(self.rotors)

    # Cached (read-only arrays): hot paths in the simulator and the rotor model ask for these each step.
    @functools.cached_property
    def rotor_positions_frd_m(self) -> np.ndarray:
        a = np.array([r.position_frd_m for r in self.rotors])
        a.flags.writeable = False
        return a

    @functools.cached_property
    def rotor_spins(self) -> np.ndarray:
        a = np.array([r.spin for r in self.rotors], dtype=float)
        a.flags.writeable = False
        return a

    @property
    def total_mass_kg(self) -> float:
        """Airframe mass plus the payload when the ``payload_mass`` effect is on."""
        extra = self.effects.get("payload_mass", "payload_kg") if self.effects.is_on("payload_mass") else 0.0
        return self.airframe.mass_kg + float(extra)

    def with_effects(self, enabled=None, **params) -> "Profile":
        """A copy with other effects switched on and/or other coefficients.

        ``params`` maps effect id -> {name: value}. Validated like a loaded profile.
        """
        new_enabled = tuple(self.effects.enabled if enabled is None else enabled)
        merged = {k: dict(v) for k, v in self.effects.params.items()}
        for eid, values in params.items():
            if eid not in merged:
                raise ProfileError(f"unknown effect id {eid!r}")
            merged[eid].update(values)
        cfg = catalog.build_effect_config(new_enabled, merged, where=self.name)
        return dataclasses.replace(self, effects=cfg)

    def replace(self, section: str | None = None, **changes) -> "Profile":
        """A copy with fields of one section (``airframe``, ``rotor``, ``motor``, ``battery``) changed."""
        if section is None:
            return dataclasses.replace(self, **changes)
        sub = dataclasses.replace(getattr(self, section), **changes)
        out = dataclasses.replace(self, **{section: sub})
        _validate(out)
        return out


# --------------------------------------------------------------------------------------------
# Layouts: rotor positions and spins generated from an arm length, PX4 numbering.
def layout_rotors(layout: str, arm_m: float) -> tuple[Rotor, ...]:
    """Standard geometries (PX4 airframe reference numbering, body FRD).

    quad_x: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW.
    quad_plus: 1 front CCW, 2 right CW, 3 rear CCW, 4 left CW (seed 000's plus, as 1 front,
    then clockwise seen from above).
    hexa_x / octo_x: rotors evenly spaced, starting front-right at half spacing, alternating spin.
    octo_i: as octo_x but with a rotor straight ahead (seed 003's Octo-I).
    """
    lay = layout.lower()
    if lay == "quad_x":
        angles_deg = [45.0, 225.0, 315.0, 135.0]
        spins = [1, 1, -1, -1]
    elif lay == "quad_plus":
        angles_deg = [0.0, 90.0, 180.0, 270.0]
        spins = [1, -1, 1, -1]
    elif lay in ("hexa_x", "hexa_plus", "octo_x", "octo_plus", "octo_i"):
        n = 6 if lay.startswith("hexa") else 8
        offset = 0.0 if lay in ("hexa_plus", "octo_plus", "octo_i") else 180.0 / n
        angles_deg = [offset + k * 360.0 / n for k in range(n)]
        spins = [1 if k % 2 == 0 else -1 for k in range(n)]
    else:
        raise ProfileError(f"unknown layout {layout!r} (quad_x, quad_plus, hexa_x, hexa_plus, octo_x, octo_plus, octo_i)")
    # Angle measured from body x towards body y (clockwise seen from above in FRD).
    return tuple(
        Rotor(arm_m * math.cos(math.radians(a)), arm_m * math.sin(math.radians(a)), 0.0, s)
        for a, s in zip(angles_deg, spins)
    )


# --------------------------------------------------------------------------------------------
_SPIN = {"ccw": 1, "cw": -1}
#: Fields whose "no limit" value is inf (TOML ``inf``).
_MAY_BE_INFINITE = frozenset({"max_speed_rad_s", "thermal_mass_j_k"})


def _req(tbl: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in tbl:
        raise ProfileError(f"{where}: missing field '{key}'")
    return tbl[key]


def _num(tbl: Mapping[str, Any], key: str, where: str, default=None, *, positive=False, nonneg=False) -> float:
    if key not in tbl:
        if default is None:
            raise ProfileError(f"{where}: missing field '{key}'")
        return float(default)
    v = tbl[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ProfileError(f"{where}.{key}: expected a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v) and not (key in _MAY_BE_INFINITE and v == math.inf):
        raise ProfileError(f"{where}.{key}: must be finite, got {v}")
    if positive and not v > 0:
        raise ProfileError(f"{where}.{key}: must be > 0, got {v}")
    if nonneg and v < 0:
        raise ProfileError(f"{where}.{key}: must be >= 0, got {v}")
    return v


def _inertia(tbl: Mapping[str, Any], where: str) -> tuple[tuple[float, float, float], ...]:
    if "inertia_diag_kg_m2" in tbl:
        d = tbl["inertia_diag_kg_m2"]
        if not (isinstance(d, list) and len(d) == 3):
            raise ProfileError(f"{where}.inertia_diag_kg_m2: expected 3 numbers")
        m = np.diag([float(x) for x in d])
    elif "inertia_kg_m2" in tbl:
        m = np.asarray(tbl["inertia_kg_m2"], dtype=float)
        if m.shape != (3, 3):
            raise ProfileError(f"{where}.inertia_kg_m2: expected a 3x3 matrix")
    else:
        raise ProfileError(f"{where}: missing field 'inertia_diag_kg_m2' (or 'inertia_kg_m2')")
    if not np.allclose(m, m.T):
        raise ProfileError(f"{where}: inertia matrix must be symmetric")
    if np.any(np.linalg.eigvalsh(m) <= 0):
        raise ProfileError(f"{where}: inertia matrix must be positive definite")
    return tuple(tuple(float(x) for x in row) for row in m)


def _airframe_from(af: Mapping[str, Any], where: str) -> Airframe:
    return Airframe(
        mass_kg=_num(af, "mass_kg", where, positive=True),
        inertia_kg_m2=_inertia(af, where),
        g_m_s2=_num(af, "g_m_s2", where, STANDARD_GRAVITY_M_S2, positive=True),
        max_tilt_deg=_num(af, "max_tilt_deg", where, 35.0, positive=True),
    )


def _rotors_from(geo: Mapping[str, Any], where: str) -> tuple[Rotor, ...]:
    """Rotor positions and spins: listed one by one (``[[geometry.rotors]]``) or a layout and an arm length."""
    if "rotors" in geo:
        rotors = []
        for i, r in enumerate(geo["rotors"]):
            w = f"{where}.rotors[{i}]"
            d = str(_req(r, "direction", w)).lower()
            if d not in _SPIN:
                raise ProfileError(f"{w}.direction: expected 'ccw' or 'cw', got {d!r}")
            rotors.append(Rotor(_num(r, "x_m", w), _num(r, "y_m", w), _num(r, "z_m", w, 0.0), _SPIN[d]))
        rotors = tuple(rotors)
    else:
        layout = str(_req(geo, "layout", where))
        rotors = layout_rotors(layout, _num(geo, "arm_m", where, positive=True))
    if len(rotors) < 3:
        raise ProfileError(f"{where}: need at least 3 rotors, got {len(rotors)}")
    return rotors


def _rotor_params_from(ro: Mapping[str, Any], w: str) -> RotorParams:
    return RotorParams(
        radius_m=_num(ro, "radius_m", w, positive=True),
        thrust_coeff_n_s2=_num(ro, "thrust_coeff_n_s2", w, positive=True),
        torque_coeff_n_m_s2=_num(ro, "torque_coeff_n_m_s2", w, positive=True),
        reference_density_kg_m3=_num(ro, "reference_density_kg_m3", w, 1.225, positive=True),
        inertia_kg_m2=_num(ro, "inertia_kg_m2", w, 0.0, nonneg=True),
        max_speed_rad_s=_num(ro, "max_speed_rad_s", w, math.inf, positive=True),
        time_constant_s=_num(ro, "time_constant_s", w, 0.02, positive=True),
        blades=int(_num(ro, "blades", w, 2, positive=True)),
        chord_m=_num(ro, "chord_m", w, 0.0, nonneg=True),
    )


def _motor_from(mo: Mapping[str, Any], w: str) -> MotorParams:
    if ("kv_rpm_per_v" in mo) == ("ke_v_s_rad" in mo):
        raise ProfileError(f"{w}: give exactly one of 'kv_rpm_per_v' or 'ke_v_s_rad'")
    ke = (
        kv_rpm_per_v_to_ke_v_s_rad(_num(mo, "kv_rpm_per_v", w, positive=True))
        if "kv_rpm_per_v" in mo
        else _num(mo, "ke_v_s_rad", w, positive=True)
    )
    esc = (_num_list(mo, "esc_efficiency_throttle", w), _num_list(mo, "esc_efficiency_curve", w))
    if esc[0] or esc[1]:
        esc = validate_esc_curve(*esc, where=w)
    return MotorParams(
        ke_v_s_rad=ke,
        resistance_ohm=_num(mo, "resistance_ohm", w, nonneg=True),
        inductance_h=_num(mo, "inductance_h", w, 0.0, nonneg=True),
        viscous_friction_n_m_s=_num(mo, "viscous_friction_n_m_s", w, 0.0, nonneg=True),
        no_load_current_a=_num(mo, "no_load_current_a", w, 0.0, nonneg=True),
        esc_efficiency=_num(mo, "esc_efficiency", w, 1.0, positive=True),
        esc_efficiency_throttle=esc[0],
        esc_efficiency_curve=esc[1],
    )


def _battery_from(ba: Mapping[str, Any], w: str) -> BatteryParams:
    chem = CHEMISTRY_ALIASES.get(str(ba.get("chemistry", "lipo")).lower())
    if chem is None:
        raise ProfileError(f"{w}.chemistry: expected one of {sorted(set(CHEMISTRY_ALIASES))}, got {ba.get('chemistry')!r}")
    curve = (_num_list(ba, "ocv_soc", w), _num_list(ba, "ocv_v_per_cell", w))
    if curve[0] or curve[1]:
        curve = validate_ocv_curve(*curve, where=w)
    return BatteryParams(
        chemistry=chem,
        cells_series=int(_num(ba, "cells_series", w, positive=True)),
        capacity_ah=_num(ba, "capacity_ah", w, positive=True),
        r0_ohm=_num(ba, "r0_ohm", w, nonneg=True),
        rc_r1_ohm=_num(ba, "rc_r1_ohm", w, 0.0, nonneg=True),
        rc_c1_f=_num(ba, "rc_c1_f", w, 1.0, positive=True),
        cutoff_v_per_cell=_num(ba, "cutoff_v_per_cell", w, positive=True),
        reserve_ah=_num(ba, "reserve_ah", w, 0.0, nonneg=True),
        cells_parallel=int(_num(ba, "cells_parallel", w, 1, positive=True)),
        initial_soc=_num(ba, "initial_soc", w, 1.0, positive=True),
        ocv_soc=curve[0],
        ocv_v_per_cell=curve[1],
        r0_low_soc_gain=_num(ba, "r0_low_soc_gain", w, 0.0, nonneg=True),
        r0_low_soc_scale=_num(ba, "r0_low_soc_scale", w, R0_LOW_SOC_SCALE_DEFAULT, positive=True),
        r0_arrhenius_k=_num(ba, "r0_arrhenius_k", w, 0.0, nonneg=True),
        r0_reference_c=_num(ba, "r0_reference_c", w, R0_REFERENCE_C),
        reserve_soc=_num(ba, "reserve_soc", w, 0.0, nonneg=True),
        reserve_wh=_num(ba, "reserve_wh", w, 0.0, nonneg=True),
        thermal_mass_j_k=_num(ba, "thermal_mass_j_k", w, math.inf, positive=True),
        thermal_conductance_w_k=_num(ba, "thermal_conductance_w_k", w, 0.0, nonneg=True),
    )


def _num_list(tbl: Mapping[str, Any], key: str, where: str) -> tuple[float, ...]:
    """An optional list of numbers (empty when absent); booleans and strings are errors."""
    v = tbl.get(key, [])
    if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise ProfileError(f"{where}.{key}: expected a list of numbers, got {v!r}")
    return tuple(float(x) for x in v)


def _effects_from(eff: Any, where: str) -> EffectConfig:
    """The ``[effects]`` table: the ids switched on and per-effect parameter tables (the catalog validates)."""
    if not isinstance(eff, dict):
        raise ProfileError(f"{where}: [effects] must be a table")
    enabled = eff.get("enabled", [])
    if not isinstance(enabled, list) or not all(isinstance(e, str) for e in enabled):
        raise ProfileError(f"{where}.effects.enabled: expected a list of effect ids")
    overrides = {k: v for k, v in eff.items() if k != "enabled"}
    return catalog.build_effect_config(tuple(enabled), overrides, where=f"{where}.effects")


def profile_from_dict(data: Mapping[str, Any], *, name: str | None = None, source: str = "") -> Profile:
    """Build and validate a profile from a parsed TOML document."""
    where = name or str(data.get("name", "profile"))
    ver = data.get("schema_version", SCHEMA_VERSION)
    if ver != SCHEMA_VERSION:
        raise ProfileError(f"{where}: schema_version {ver!r} not supported (expected {SCHEMA_VERSION})")
    for section in ("airframe", "geometry", "rotor", "motor", "battery"):
        if not isinstance(data.get(section), dict):
            raise ProfileError(f"{where}: missing section [{section}]")
    airframe = _airframe_from(data["airframe"], f"{where}.airframe")
    rotors = _rotors_from(data["geometry"], f"{where}.geometry")
    rotor = _rotor_params_from(data["rotor"], f"{where}.rotor")
    motor = _motor_from(data["motor"], f"{where}.motor")
    battery = _battery_from(data["battery"], f"{where}.battery")
    effects_cfg = _effects_from(data.get("effects", {}), where)
    lit = data.get("literature", {})
    literature = {str(k): {kk: float(vv) for kk, vv in v.items()} for k, v in lit.items()}
    prof = Profile(
        name=str(data.get("name", name or "profile")),
        description=str(data.get("description", "")),
        airframe=airframe,
        rotors=rotors,
        rotor=rotor,
        motor=motor,
        battery=battery,
        effects=effects_cfg,
        literature=literature,
        source=source,
    )
    _validate(prof)
    return prof


def _validate(p: Profile) -> None:
    """Cross-field physical consistency checks."""
    b = p.battery
    where = p.name
    if b.chemistry not in OCV_TABLES_V_PER_CELL:
        raise ProfileError(f"{where}.battery.chemistry: unknown {b.chemistry!r}")
    _, v_cell = b.ocv_curve_v_per_cell
    if b.cutoff_v_per_cell >= v_cell[-1]:
        whose = "its own OCV curve" if b.ocv_soc else b.chemistry
        raise ProfileError(
            f"{where}.battery.cutoff_v_per_cell: {b.cutoff_v_per_cell} V is not below the full-charge voltage "
            f"{v_cell[-1]} V of {whose}"
        )
    _validate_r0_shape(b, where)
    if b.cutoff_v_per_cell <= v_cell[0] * 0.8:
        raise ProfileError(f"{where}.battery.cutoff_v_per_cell: {b.cutoff_v_per_cell} V is implausibly low")
    _validate_limits(b, where)
    if not 0 < b.initial_soc <= 1:
        raise ProfileError(f"{where}.battery.initial_soc: must be in (0, 1], got {b.initial_soc}")
    if p.motor.esc_efficiency > 1:
        raise ProfileError(f"{where}.motor.esc_efficiency: must be <= 1, got {p.motor.esc_efficiency}")
    if p.motor.esc_efficiency_curve and not math.isfinite(p.rotor.max_speed_rad_s):
        raise ProfileError(f"{where}.motor.esc_efficiency_curve: throttle is rotor speed over "
                           "rotor.max_speed_rad_s, which must then be finite")
    pos = p.rotor_positions_frd_m
    if np.linalg.matrix_rank(np.vstack([np.ones(p.n_rotors), -pos[:, 1], pos[:, 0], p.rotor_spins])) < 4:
        raise ProfileError(f"{where}.geometry: rotor layout cannot control roll, pitch, yaw and thrust independently")
    # The vehicle must be able to hover: max static thrust above weight.
    t_max = p.rotor.max_thrust_n * p.n_rotors
    if t_max <= p.airframe.mass_kg * p.airframe.g_m_s2:
        raise ProfileError(f"{where}.rotor.max_speed_rad_s: maximum thrust {t_max:.1f} N cannot lift the airframe")


def _validate_r0_shape(b: BatteryParams, where: str) -> None:
    """The coefficients of R0(SoC, T): finite, gain and activation temperature >= 0, scale in (0, 1]."""
    for name in ("r0_low_soc_gain", "r0_low_soc_scale", "r0_arrhenius_k", "r0_reference_c"):
        if not math.isfinite(getattr(b, name)):
            raise ProfileError(f"{where}.battery.{name}: must be finite, got {getattr(b, name)}")
    if b.r0_low_soc_gain < 0:
        raise ProfileError(f"{where}.battery.r0_low_soc_gain: must be >= 0, got {b.r0_low_soc_gain}")
    if not 0 < b.r0_low_soc_scale <= 1:
        raise ProfileError(f"{where}.battery.r0_low_soc_scale: must be in (0, 1], got {b.r0_low_soc_scale}")
    if b.r0_arrhenius_k < 0:
        raise ProfileError(f"{where}.battery.r0_arrhenius_k: must be >= 0 K, got {b.r0_arrhenius_k}")
    if b.r0_reference_c <= -KELVIN_AT_0_C:
        raise ProfileError(f"{where}.battery.r0_reference_c: below absolute zero: {b.r0_reference_c}")
    if not b.thermal_mass_j_k > 0:
        raise ProfileError(f"{where}.battery.thermal_mass_j_k: must be > 0 (inf: isothermal), got {b.thermal_mass_j_k}")
    if not (math.isfinite(b.thermal_conductance_w_k) and b.thermal_conductance_w_k >= 0):
        raise ProfileError(f"{where}.battery.thermal_conductance_w_k: must be finite and >= 0, "
                           f"got {b.thermal_conductance_w_k}")


def _validate_limits(b: BatteryParams, where: str) -> None:
    """The reserves: each below the full pack (a reserve at or above it would end every flight at once)."""
    if b.reserve_ah >= b.capacity_ah:
        raise ProfileError(f"{where}.battery.reserve_ah: reserve {b.reserve_ah} Ah is not below capacity {b.capacity_ah} Ah")
    if not 0 <= b.reserve_soc < 1:
        raise ProfileError(f"{where}.battery.reserve_soc: must be in [0, 1), got {b.reserve_soc}")
    full_wh = float(np.trapezoid(b.ocv_table[1], b.ocv_table[0])) * b.capacity_ah
    if not 0 <= b.reserve_wh < full_wh:
        raise ProfileError(f"{where}.battery.reserve_wh: reserve {b.reserve_wh} Wh is not below the full pack's "
                           f"{full_wh:.1f} Wh")


# --------------------------------------------------------------------------------------------
def shipped_profile_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(PROFILE_PACKAGE).iterdir() if p.name.endswith(".toml"))


def load_profile(name_or_path: str | Path) -> Profile:
    """Load a profile by shipped name (``f450``) or by path to a TOML file."""
    s = str(name_or_path)
    path = Path(s)
    if s.endswith(".toml") or path.exists():
        if not path.is_file():
            raise ProfileError(f"profile file not found: {s}")
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise ProfileError(f"{s}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
        except OSError as exc:
            raise ProfileError(f"{s}: cannot read: {exc.strerror}") from exc
        src = str(path)
    else:
        res = resources.files(PROFILE_PACKAGE).joinpath(f"{s}.toml")
        if not res.is_file():
            raise ProfileError(f"unknown profile {s!r}; shipped profiles: {', '.join(shipped_profile_names())}")
        text = res.read_text(encoding="utf-8")
        src = f"{PROFILE_PACKAGE}/{s}.toml"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{src}: invalid TOML: {exc}") from exc
    return profile_from_dict(data, name=data.get("name", path.stem), source=src)
