"""The catalog of physical effect terms: one implementation each, shared by the simulator
(as truth) and the estimator (as its model).

Each term has a stable id, its parameters (with units, defaults and bounds for fitting), its
formula and its source. A profile's ``[effects]`` table lists the ids that are on and may
override parameters: ``[effects.parasite_drag] drag_area_m2 = 0.03``.

All functions are vectorised: arguments broadcast with numpy; rotor arrays have the rotor
index last.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from .errors import ProfileError

__all__ = [
    "ISA_RHO0_KG_M3", "ISA_T0_K", "ISA_LAPSE_K_M", "ISA_DENSITY_EXPONENT", "GROUND_EFFECT_MIN_HEIGHT_RADII",
    "INDUCED_NEWTON_ITERATIONS", "ParamSpec", "EffectSpec", "CATALOG", "EFFECT_IDS", "EffectConfig",
    "build_effect_config", "air_density_kg_m3", "air_velocity", "air_velocity_xyz", "parasite_drag_force_n",
    "parasite_drag_force_xyz_n", "parasite_drag_force_and_speed", "hover_induced_velocity_m_s",
    "induced_velocity_m_s", "INDUCED_FLOAT_MAX_ELEMENTS", "ground_effect_factor", "blade_profile_power_w",
    "blade_profile_power_from_coeff_w", "payload_mass_kg",
]

# ISA troposphere (ICAO Doc 7488): sea-level density, lapse rate, exponent g/(R L) - 1.
ISA_RHO0_KG_M3 = 1.225
ISA_T0_K = 288.15
ISA_LAPSE_K_M = 0.0065
ISA_DENSITY_EXPONENT = 4.2558797
# Cheeseman & Bennett (1955) ground-effect model is fitted for z/R >= 0.5; below that we hold it.
GROUND_EFFECT_MIN_HEIGHT_RADII = 0.5
# Newton iterations for Glauert's induced-velocity equation from the starting point below:
# 5 give |residual| < 3e-9 v_h^2 over T, V_par <= 30 m/s, V_perp/v_h in (-1.5, +inf) (checked on 4e5 draws).
INDUCED_NEWTON_ITERATIONS = 5

# 0-d float64 operands for the array paths: numpy converts a Python float operand on every call, which is a
# third of an operation's cost on a few elements; a 0-d array gives the same float64 numbers cheaper.
_ZERO, _ONE, _TWO, _MINUS_HALF = (np.array(x) for x in (0.0, 1.0, 2.0, -0.5))
_ISA_LAPSE_0D, _ISA_T0_0D = (np.array(x) for x in (ISA_LAPSE_K_M, ISA_T0_K))
_RATIO_MIN_0D = np.array(0.1)  # lowest density ratio kept (the clip of air_density_kg_m3)


@dataclass(frozen=True)
class ParamSpec:
    default: Any
    unit: str
    doc: str
    lo: float = -np.inf
    hi: float = np.inf


@dataclass(frozen=True)
class EffectSpec:
    id: str
    kind: str  # "aero", "force", "mass", "electrical", "battery", "environment"
    summary: str
    formula: str
    source: str
    params: Mapping[str, ParamSpec]


def _spec(id, kind, summary, formula, source, **params):
    return EffectSpec(id, kind, summary, formula, source, MappingProxyType(params))


CATALOG: Mapping[str, EffectSpec] = MappingProxyType({
    s.id: s
    for s in (
        _spec(
            "rotor_drag_torque", "aero",
            "Static rotor drag torque from the load-cell coefficient.",
            "Q_i = k_M (rho/rho_ref) w_i^2 ; P_shaft_i = Q_i w_i",
            "seed 000 (M = k_M w^2), seed 001 (d w^2, load-cell test)",
        ),
        _spec(
            "induced", "aero",
            "Induced power from momentum theory in hover, climb and forward flight (Glauert).",
            "v_h = sqrt(T/(2 rho A)); v_i solves v_i = v_h^2 / sqrt(V_par^2 + (V_perp + v_i)^2); P = kappa T v_i",
            "Leishman, Principles of Helicopter Aerodynamics (2006) eqs. 2.14, 5.10; seed 001 (T^1.5/sqrt(2 rho A))",
            induced_power_factor=ParamSpec(1.15, "1", "kappa: non-ideal induced losses (1/FoM of the induced part)", 1.0, 2.5),
        ),
        _spec(
            "blade_profile", "aero",
            "Blade profile drag power with the advance-ratio term.",
            "P = (sigma c_d0 / 8) rho A (w R)^3 (1 + k_mu mu^2), mu = V_par / (w R)",
            "Leishman (2006) eq. 5.41; Zeng & Zhang 2017 / seed 002 (k_mu = 3)",
            cd0=ParamSpec(0.012, "1", "blade section profile drag coefficient", 0.0, 0.2),
            advance_ratio_coeff=ParamSpec(3.0, "1", "k_mu; 3 (Bramwell, Zeng) to 4.65 (Leishman)", 0.0, 6.0),
            solidity=ParamSpec(0.0, "1", "rotor solidity; 0 = from rotor blades*chord/(pi R)", 0.0, 0.5),
        ),
        _spec(
            "climb_power", "aero",
            "Work done by the thrust on the air moving through the disc (climb, and the tilted disc against drag).",
            "P = T V_perp, V_perp = inflow along the rotor axis (positive when the air flows down through the disc)",
            "Leishman (2006) eq. 2.55 (P = T (V_c + v_i)); the T V_perp part",
        ),
        _spec(
            "parasite_drag", "force",
            "Fuselage drag force against the airspeed; its power appears as T V_perp of the tilted discs.",
            "F = -1/2 rho CdA |v_air| v_air ; P_par = -F . v_air = 1/2 rho CdA |v_air|^3",
            "Liu et al. 2017 (c4 V^3); Zeng & Zhang 2017 (1/2 d0 rho s A V^3)",
            drag_area_m2=ParamSpec(0.02, "m^2", "drag area Cd*A of the body", 0.0, 5.0),
        ),
        _spec(
            "ground_effect", "aero",
            "Reduced induced velocity near the ground.",
            "v_i,IGE = v_i (1 - c (R/(4 z))^2 / (1 + (V/v_i)^2)), z >= 0.5 R",
            "Cheeseman & Bennett, ARC R&M 3021 (1955); Leishman (2006) eq. 13.38",
            coefficient=ParamSpec(1.0, "1", "c, scale of the Cheeseman-Bennett term", 0.0, 10.0),
        ),
        _spec(
            "wind", "environment",
            "Air velocity differs from ground velocity by the wind.",
            "v_air = v_ground - v_wind (NED)",
            "Beard & McLain, Small Unmanned Aircraft (2012) eq. 2.6",
            wind_ned_m_s=ParamSpec((0.0, 0.0, 0.0), "m/s", "wind velocity, NED (direction the air moves to)"),
        ),
        _spec(
            "payload_mass", "mass",
            "Extra mass carried.",
            "m = m_airframe + m_payload",
            "Liu et al. 2017 (power ~ (m g)^1.5)",
            payload_kg=ParamSpec(0.0, "kg", "payload mass", 0.0, 100.0),
        ),
        _spec(
            "avionics_load", "electrical",
            "Constant electrical load besides the motors (flight controller, companion computer, radio, camera).",
            "P = P_avionics",
            "seed 002 (P_compute + P_comm)",
            power_w=ParamSpec(0.0, "W", "constant electrical load", 0.0, 5000.0),
        ),
        _spec(
            "motor_copper_loss", "electrical",
            "Resistive loss in the motor windings and ESC.",
            "P = R_a I^2 (and L_a I dI/dt) of V = R_a I + L_a dI/dt + K w",
            "seed 000 (armature-controlled DC motor), seed 001 (R = 0.117 ohm)",
            resistance_scale=ParamSpec(1.0, "1", "multiplies the profile's motor.resistance_ohm", 0.0, 20.0),
        ),
        _spec(
            "battery_resistance", "battery",
            "Internal resistance and RC polarisation of the pack: the terminal voltage sags under load.",
            "V = OCV(SoC) - V_rc - R0 I ; dV_rc/dt = I/C1 - V_rc/(R1 C1)",
            "Plett, Battery Management Systems vol. 1 (2015) ch. 2; seed 003 (V = E0 - R i)",
            r0_scale=ParamSpec(1.0, "1", "multiplies battery.r0_ohm", 0.0, 20.0),
        ),
        _spec(
            "air_density", "environment",
            "Air density from altitude (ISA troposphere) instead of the reference density.",
            "rho = rho_ref (1 - L h / T0)^4.2559",
            "ICAO Standard Atmosphere (Doc 7488)",
        ),
    )
})

EFFECT_IDS = tuple(CATALOG)


@dataclass(frozen=True)
class EffectConfig:
    """Which catalog terms are on, and the coefficients of every term (on or off)."""

    enabled: tuple[str, ...]
    #: id -> {parameter name -> value}; filled with the catalog defaults for every effect.
    params: Mapping[str, Mapping[str, Any]]

    def is_on(self, effect_id: str) -> bool:
        return effect_id in self.enabled

    def get(self, effect_id: str, name: str) -> Any:
        return self.params[effect_id][name]


def build_effect_config(enabled, overrides: Mapping[str, Mapping[str, Any]], *, where: str = "effects"):
    """Validate ids and parameters and fill in catalog defaults."""
    enabled = tuple(dict.fromkeys(enabled))  # keep order, drop duplicates
    for eid in enabled:
        if eid not in CATALOG:
            raise ProfileError(f"{where}: unknown effect id {eid!r}; known: {', '.join(EFFECT_IDS)}")
    if ("induced" in enabled) == ("rotor_drag_torque" in enabled):
        raise ProfileError(
            f"{where}: exactly one of 'induced' (momentum theory) or 'rotor_drag_torque' (static k_M) "
            "must be on to give the rotors a shaft power"
        )
    params: dict[str, dict[str, Any]] = {}
    for eid, spec in CATALOG.items():
        given = dict(overrides.get(eid, {}))
        if not isinstance(overrides.get(eid, {}), Mapping):
            raise ProfileError(f"{where}.{eid}: must be a table")
        out: dict[str, Any] = {}
        for pname, ps in spec.params.items():
            v = given.pop(pname, ps.default)
            if isinstance(ps.default, tuple):
                v = tuple(float(x) for x in v)
                if len(v) != len(ps.default) or not all(np.isfinite(v)):
                    raise ProfileError(f"{where}.{eid}.{pname}: expected {len(ps.default)} finite numbers")
            else:
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ProfileError(f"{where}.{eid}.{pname}: expected a number, got {v!r}")
                v = float(v)
                if not (ps.lo <= v <= ps.hi):
                    raise ProfileError(f"{where}.{eid}.{pname}: {v} outside [{ps.lo}, {ps.hi}] {ps.unit}")
            out[pname] = v
        if given:
            raise ProfileError(f"{where}.{eid}: unknown parameter(s) {', '.join(sorted(given))}")
        params[eid] = MappingProxyType(out)
    for eid in overrides:
        if eid not in CATALOG:
            raise ProfileError(f"{where}: unknown effect table [{eid}]; known: {', '.join(EFFECT_IDS)}")
    return EffectConfig(enabled=enabled, params=MappingProxyType(params))


# ============================================================================================
# Term implementations (pure functions). Every caller (simulator, rotor model, estimator,
# discrepancy fitting) goes through these.

def air_density_kg_m3(alt_amsl_m, rho_ref_kg_m3: float = ISA_RHO0_KG_M3, on: bool = True):
    """``air_density``: ISA density at altitude, scaled so that sea level gives ``rho_ref``.

    Unknown altitude (NaN) falls back to the reference density: density changes < 1 %/100 m,
    so assuming the reference is a bounded error, unlike NaN power.
    """
    alt = np.asarray(alt_amsl_m, dtype=float)
    if not on:
        return np.full(alt.shape, rho_ref_kg_m3)
    # NaN -> 0 m (np.where, not np.nan_to_num: the same numbers, a few us less per call; +-inf give the
    # same clipped/overflowed density either way).
    alt = np.where(np.isnan(alt), _ZERO, alt)
    ratio = np.maximum(_ONE - _ISA_LAPSE_0D * alt / _ISA_T0_0D, _RATIO_MIN_0D)
    # A Python-float exponent: with a 0-d one numpy takes its array power loop for scalar input too, which
    # differs from the scalar pow in the last bit for some altitudes.
    return rho_ref_kg_m3 * ratio**ISA_DENSITY_EXPONENT


def air_velocity(vel_ned_m_s, wind_ned_m_s, on: bool = True):
    """``wind``: air-relative velocity (NED)."""
    v = np.asarray(vel_ned_m_s, dtype=float)
    return v - np.asarray(wind_ned_m_s, dtype=float) if on else v


def air_velocity_xyz(vx: float, vy: float, vz: float, wind_ned_m_s) -> tuple[float, float, float]:
    """:func:`air_velocity` (on) of one vector given as floats (the simulator's 400 Hz loop, where numpy's
    per-call cost on three numbers exceeds the arithmetic). Same arithmetic, same numbers."""
    wx, wy, wz = wind_ned_m_s
    return (vx - wx, vy - wy, vz - wz)


def _drag_coefficient(rho, drag_area_m2, speed, minus_half=-0.5):
    """-1/2 rho CdA |v|: the parasite drag force is this times v_air (floats or arrays; the array path
    passes -1/2 as a 0-d array, the same number)."""
    return minus_half * rho * drag_area_m2 * speed


def parasite_drag_force_n(rho, drag_area_m2, v_air_m_s):
    """``parasite_drag``: body drag force (same frame as ``v_air``)."""
    return parasite_drag_force_and_speed(rho, drag_area_m2, v_air_m_s)[0]


def parasite_drag_force_xyz_n(rho: float, drag_area_m2: float, vx: float, vy: float, vz: float) -> tuple[float, float, float]:
    """:func:`parasite_drag_force_n` of one air velocity given as floats (the simulator's 400 Hz loop);
    the same formula (:func:`_drag_coefficient`) and the same rounding, without numpy's per-call cost."""
    k = _drag_coefficient(rho, drag_area_m2, math.sqrt(vx * vx + vy * vy + vz * vz))
    return (k * vx, k * vy, k * vz)


def parasite_drag_force_and_speed(rho, drag_area_m2, v_air_m_s):
    """:func:`parasite_drag_force_n` and the airspeed |v_air| (..., ) it used."""
    v = np.asarray(v_air_m_s, dtype=float)
    speed = np.sqrt(np.add.reduce(v * v, axis=-1))  # = np.linalg.norm(v, axis=-1), fewer calls
    return _drag_coefficient(np.asarray(rho)[..., None], drag_area_m2, speed[..., None], _MINUS_HALF) * v, speed


def hover_induced_velocity_m_s(thrust_n, rho, disc_area_m2):
    return np.sqrt(np.maximum(thrust_n, _ZERO) / (_TWO * rho * disc_area_m2))


def induced_velocity_m_s(thrust_n, rho, disc_area_m2, v_par_m_s, v_perp_m_s):
    """Glauert's induced velocity of a rotor with in-plane airspeed ``v_par`` and axial
    inflow ``v_perp`` (positive when the air flows down through the disc, i.e. climbing).

    Solved by Newton's method on f(v) = v^2 (V_par^2 + (V_perp + v)^2) - v_h^4 from the
    hover value plus the descent rate; the branch is the physical one for climb, forward
    flight and moderate descent (|V_perp| < 2 v_h, where multirotors operate).
    """
    vh = hover_induced_velocity_m_s(thrust_n, rho, disc_area_m2)
    vpar2 = np.square(v_par_m_s, dtype=float)
    vperp = np.asarray(v_perp_m_s, dtype=float)
    vh2 = np.square(vh)
    vh4 = np.square(vh2)
    if vh.size <= INDUCED_FLOAT_MAX_ELEMENTS and vh.shape == vpar2.shape == vperp.shape:
        try:
            out = _induced_floats(vh.ravel().tolist(), vh2.ravel().tolist(), vh4.ravel().tolist(),
                                  vpar2.ravel().tolist(), vperp.ravel().tolist())
            return np.array(out, dtype=float).reshape(vh.shape)
        except (ZeroDivisionError, ValueError, OverflowError):
            pass  # an underflowed v_h^2 or the like: numpy's inf/NaN semantics below decide
    return _induced_array(vh, vh2, vh4, vpar2, vperp)


def _induced_array(vh, vh2, vh4, vpar2, vperp):
    """:func:`induced_velocity_m_s` on arrays (any shape that broadcasts)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(vperp >= 0.0, _glauert_start_climb(vperp, vpar2, vh2, np.sqrt),
                     _glauert_start_descent(vperp, vpar2, vh2, np.sqrt))
        # Array operands (zero) instead of Python scalars: the same numbers, less per-call cost.
        zero = np.zeros(np.shape(v))
        for _ in range(INDUCED_NEWTON_ITERATIONS):
            f, df = _glauert_residual(v, vperp, vpar2, vh4)
            v = np.maximum(v - np.where(df > zero, f / df, zero), zero)
    return np.where(vh > 0, v, 0.0)


# Glauert's equation is evaluated either on arrays (any batch; the helpers below) or, for a handful of rotor
# samples, element by element on Python floats (_induced_floats; one telemetry sample has n_rotors
# elements, where numpy's ~0.3 us per call is most of the cost). Both are IEEE double with the same
# operations in the same order, so they give the same numbers (tests/core/test_rotor_model_speed.py checks them
# bit for bit).
#: Largest element count evaluated on floats: ~0.7 us per element against ~40 us per array evaluation
#: (measured on the 2-core CI machine), so one telemetry sample of any airframe and the simulator's
#: 8-step blocks of up to 6 rotors.
INDUCED_FLOAT_MAX_ELEMENTS = 48


def _glauert_start_climb(vperp, vpar2, vh2, sqrt):
    """Start for V_perp >= 0: one fixed-point step from the exact axial-climb solution."""
    v_axial = sqrt(0.25 * vperp * vperp + vh2) - 0.5 * vperp
    s = vperp + v_axial
    return vh2 / sqrt(vpar2 + s * s)


def _glauert_start_descent(vperp, vpar2, vh2, sqrt):
    """Start in descent: the forward-flight value plus the descent rate weighted by how much the
    in-plane flow dominates."""
    return vh2 / sqrt(vpar2 + vh2) - vperp * vh2 / (vh2 + vpar2)


def _glauert_residual(v, vperp, vpar2, vh4):
    """f(v) = v^2 (V_par^2 + (V_perp + v)^2) - v_h^4 and f'(v) = 2 v (q + v s) (2 v as v + v: exact)."""
    s = vperp + v
    q = vpar2 + s * s
    return v * v * q - vh4, (v + v) * (q + v * s)


def _induced_floats(vh_s, vh2_s, vh4_s, vpar2_s, vperp_s) -> list[float]:
    """:func:`induced_velocity_m_s` element by element on floats (raises where numpy would give inf/NaN).

    _glauert_start_climb / _glauert_start_descent / _glauert_residual are written out here: a function call
    per element and iteration would be half of this loop's cost. tests/core/test_rotor_model_speed.py holds this
    path and the array path to the same bits."""
    sqrt = math.sqrt
    out = []
    for vh, vh2, vh4, vpar2, vperp in zip(vh_s, vh2_s, vh4_s, vpar2_s, vperp_s):
        if not vh > 0.0:
            out.append(0.0)
            continue
        if vperp >= 0.0:
            s = vperp + (sqrt(0.25 * vperp * vperp + vh2) - 0.5 * vperp)
            v = vh2 / sqrt(vpar2 + s * s)
        else:
            v = vh2 / sqrt(vpar2 + vh2) - vperp * vh2 / (vh2 + vpar2)
        for _ in range(INDUCED_NEWTON_ITERATIONS):
            s = vperp + v
            q = vpar2 + s * s
            df = (v + v) * (q + v * s)
            if df > 0.0:  # as np.where(df > 0, f / df, 0)
                v = v - (v * v * q - vh4) / df
            if v < 0.0:  # as np.maximum(v, 0): NaN stays NaN
                v = 0.0
        out.append(v)
    return out


def ground_effect_factor(height_m, rotor_radius_m, v_air_speed_m_s, v_induced_m_s, coefficient: float = 1.0):
    """``ground_effect``: multiplier (<= 1) on the induced velocity at constant thrust.

    Unknown height (NaN) gives 1: no ground effect can be claimed without a height.
    """
    z = np.maximum(np.asarray(height_m, dtype=float), GROUND_EFFECT_MIN_HEIGHT_RADII * rotor_radius_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        speed_ratio2 = np.where(v_induced_m_s > 0, (np.asarray(v_air_speed_m_s) / v_induced_m_s) ** 2, 0.0)
    term = coefficient * (rotor_radius_m / (4.0 * z)) ** 2 / (1.0 + speed_ratio2)
    out = 1.0 - term
    return np.where(np.isfinite(out), np.clip(out, 0.0, 1.0), 1.0)


def blade_profile_power_w(rho, disc_area_m2, rotor_radius_m, solidity, cd0, advance_ratio_coeff, omega_rad_s, v_par_m_s):
    """``blade_profile``: profile power of one rotor at speed ``omega``."""
    return blade_profile_power_from_coeff_w(rho, disc_area_m2, rotor_radius_m, solidity * cd0 / 8.0, advance_ratio_coeff,
                                            omega_rad_s, v_par_m_s)


def blade_profile_power_from_coeff_w(rho, disc_area_m2, rotor_radius_m, coeff, advance_ratio_coeff, omega_rad_s, v_par_m_s):
    """:func:`blade_profile_power_w` with its leading factor ``coeff`` = sigma c_d0 / 8 computed once."""
    tip = np.abs(omega_rad_s) * rotor_radius_m
    v_par = np.asarray(v_par_m_s)
    if v_par.shape == tip.shape:
        # Divide only where the rotor turns (no 0/0 to silence; cheaper than errstate + where).
        mu = np.divide(v_par, tip, out=np.zeros(tip.shape), where=tip > _ZERO)
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            mu = np.where(tip > 0, v_par / tip, 0.0)
    return coeff * rho * disc_area_m2 * tip**3 * (_ONE + advance_ratio_coeff * mu * mu)


def payload_mass_kg(base_mass_kg, payload_kg, on: bool = True):
    """``payload_mass``."""
    return base_mass_kg + (payload_kg if on else 0.0)
