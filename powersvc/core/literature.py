"""Closed-form power models from the literature behind one interface, plus the rotor model.

Every model maps steady flight (horizontal airspeed ``speed_h_m_s`` >= 0, climb rate
``climb_m_s``, up positive) to the total electrical/shaft power and its terms, vectorised
(arguments broadcast). Keys: ``total_power_w`` and one ``<term>_w`` key per term, named after
the effect-catalog id the term corresponds to (``induced_w``, ``blade_profile_w``,
``parasite_drag_w``, ``climb_power_w``, ...), so the terms of different models line up. The terms
of each model sum to its total. The rotor model also returns ``rotor_power_w`` (..., n_rotors).

* ``liu``      Liu et al. 2017 (ICUAS), coefficients of seed 000 (docs/reference.md §2).
* ``zeng``     Zeng & Zhang 2017 rotary-wing energy model (seed 002, docs/reference.md §3).
* ``momentum`` Momentum theory with a figure of merit (seed 001, docs/reference.md §4), Glauert
  in forward flight.
* ``rotor``    The maneuver-aware per-rotor model (:mod:`powersvc.core.rotor_model`) in trimmed
  steady flight.

When a profile has no ``[literature.<id>]`` coefficients, they are derived from its rotor
parameters so that every model reproduces the profile's own rotor model in hover (see
:func:`derived_rotor_coefficients` and docs/physics.md).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Mapping, Protocol, runtime_checkable

import numpy as np

from . import effects as fx
from . import rotor_model as rm
from .profile import Profile, ProfileError

__all__ = [
    "ZENG_IDLE_POWER_FRACTION", "MODEL_IDS", "ModelUnavailable", "LiteratureModel", "RotorCoefficients",
    "derived_rotor_coefficients", "Liu2017", "ZengZhang", "MomentumTheory", "RotorModel", "get_model",
]

#: Zeng & Zhang's descent term m g v_z may cancel at most this much of the level-flight power at
#: the same horizontal speed: below it the motors sit at idle and power does not fall further
#: (seed 002: "descent bounded below, motors idle"). 0.15 is ArduPilot's MOT_SPIN_MIN default,
#: the lowest throttle the motors are held at while flying (taken here as a power fraction).
ZENG_IDLE_POWER_FRACTION = 0.15

MODEL_IDS = ("rotor", "liu", "zeng", "momentum")
log = logging.getLogger(__name__)


class ModelUnavailable(ProfileError):
    """A model cannot be built for a profile (coefficients missing and not derivable)."""


@runtime_checkable
class LiteratureModel(Protocol):
    id: str
    #: Term keys of the output (besides ``total_power_w``), summing to the total.
    terms: tuple[str, ...]

    def power(self, speed_h_m_s, climb_m_s) -> dict[str, np.ndarray]: ...


def _inputs(speed_h_m_s, climb_m_s):
    v, vz = np.broadcast_arrays(np.asarray(speed_h_m_s, dtype=float), np.asarray(climb_m_s, dtype=float))
    return v, vz


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RotorCoefficients:
    """Hover quantities of a profile's rotors from which closed-form coefficients follow."""

    weight_n: float
    rho_kg_m3: float
    total_disc_area_m2: float
    #: Hover rotor speed and tip speed.
    omega_hover_rad_s: float
    u_tip_m_s: float
    #: Ideal (momentum) hover power W^1.5 / sqrt(2 rho A).
    ideal_hover_power_w: float
    #: Hover shaft power split into induced and blade-profile parts, as the rotor model has it.
    induced_hover_power_w: float
    profile_hover_power_w: float
    induced_power_factor: float
    hover_induced_velocity_m_s: float
    drag_area_m2: float
    advance_ratio_coeff: float

    @property
    def figure_of_merit(self) -> float:
        return self.ideal_hover_power_w / (self.induced_hover_power_w + self.profile_hover_power_w)


def derived_rotor_coefficients(profile: Profile) -> RotorCoefficients:
    """Hover power split of the profile's rotor model (static, reference density, total mass).

    * ``induced`` on: induced = kappa x ideal, profile = blade-profile power if that term is on.
    * ``rotor_drag_torque`` on: the static shaft power n k_M w_h^3 is split into induced
      (kappa x ideal, kappa the catalog's induced factor) and profile (the rest, >= 0).
    Parasite drag area is the ``parasite_drag`` coefficient when that term is on, else 0.
    """
    eff = profile.effects
    rp = profile.rotor
    n = profile.n_rotors
    rho = rp.reference_density_kg_m3
    weight = profile.total_mass_kg * profile.airframe.g_m_s2
    area = n * rp.disc_area_m2
    t_rotor = weight / n
    omega = math.sqrt(t_rotor / rp.thrust_coeff_n_s2)
    ideal = weight**1.5 / math.sqrt(2.0 * rho * area)
    kappa = float(eff.get("induced", "induced_power_factor"))
    solidity = eff.get("blade_profile", "solidity") or rp.solidity
    cd0 = eff.get("blade_profile", "cd0")
    k_mu = eff.get("blade_profile", "advance_ratio_coeff")
    if eff.is_on("rotor_drag_torque"):
        static = n * rp.torque_coeff_n_m_s2 * omega**3
        induced = min(kappa * ideal, static)
        prof = static - induced
        kappa = induced / ideal
    else:
        induced = kappa * ideal
        prof = (
            n * float(fx.blade_profile_power_w(rho, rp.disc_area_m2, rp.radius_m, solidity, cd0, k_mu, omega, 0.0))
            if eff.is_on("blade_profile") else 0.0
        )
    return RotorCoefficients(
        weight_n=weight,
        rho_kg_m3=rho,
        total_disc_area_m2=area,
        omega_hover_rad_s=omega,
        u_tip_m_s=omega * rp.radius_m,
        ideal_hover_power_w=ideal,
        induced_hover_power_w=induced,
        profile_hover_power_w=prof,
        induced_power_factor=kappa,
        hover_induced_velocity_m_s=math.sqrt(weight / (2.0 * rho * area)),
        drag_area_m2=float(eff.get("parasite_drag", "drag_area_m2")) if eff.is_on("parasite_drag") else 0.0,
        advance_ratio_coeff=float(k_mu),
    )


def _coeff(table: Mapping[str, float], key: str, model: str, profile: Profile) -> float:
    if key not in table:
        raise ModelUnavailable(f"{profile.name}: [literature.{model}] lacks '{key}'")
    v = float(table[key])
    if not math.isfinite(v):
        raise ModelUnavailable(f"{profile.name}: [literature.{model}].{key} must be finite, got {v}")
    return v


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Liu2017:
    """Liu et al. 2017, "A power consumption model for multirotor small unmanned aircraft systems".

    T      = sqrt((m g - c5 (V cos a)^2)^2 + (c6 V^2)^2)
    P_ind  = c1 T^1.5 + k1 T [v_z/2 + sqrt((v_z/2)^2 + T/k2^2) - sqrt(T)/k2]
    P_pro  = c2 T^1.5 + c3 (V cos a)^2 T^0.5
    P_par  = c4 V^3

    The induced term is anchored at hover on c1 (seed 000: P_hover = (c1 + c2)(m g)^1.5, with c1
    fitted separately from k1/k2) and takes the climb/descent increment from k1, k2; it is
    continuous in v_z and equals c1 T^1.5 in level flight, as in the seed's forward-flight form.
    Note seed 000's fitted c4, c5 are negative: outside the fitted range (V > ~12 m/s) the
    forward-flight power falls, which the seed's measured rows contradict (docs/reference.md §6).
    """

    mass_kg: float
    g_m_s2: float
    k1: float
    k2_kg_m_0_25: float
    c1: float
    c2: float
    c3: float
    c4_kg_m: float
    c5_n_s_m: float
    c6: float
    alpha_rad: float = 0.0
    id: str = "liu"
    terms: tuple[str, ...] = ("induced_w", "blade_profile_w", "parasite_drag_w")

    @classmethod
    def from_profile(cls, p: Profile) -> "Liu2017":
        lit = p.literature.get("liu")
        mass, g = p.total_mass_kg, p.airframe.g_m_s2
        if lit is not None:
            return cls(
                mass, g, _coeff(lit, "k1", "liu", p), _coeff(lit, "k2_kg_m_0_25", "liu", p), _coeff(lit, "c1", "liu", p),
                _coeff(lit, "c2", "liu", p), float(lit.get("c3", 0.0)), float(lit.get("c4_kg_m", 0.0)),
                float(lit.get("c5_n_s_m", 0.0)), float(lit.get("c6", 0.0)), float(lit.get("alpha_rad", 0.0)),
            )
        # Physics: k1 = kappa, T/k2^2 = v_h^2 -> k2 = sqrt(2 rho A), c1 = k1/k2, c2 T^1.5 = hover
        # profile power (both ~ w^3), c3 from its advance-ratio term (mu^2 = V^2 n k_F / (T R^2)),
        # c4 = c6 = 1/2 rho CdA (drag power; drag tilts the thrust), c5 = 0 (no body lift).
        rc = derived_rotor_coefficients(p)
        k2 = math.sqrt(2.0 * rc.rho_kg_m3 * rc.total_disc_area_m2)
        c2 = rc.profile_hover_power_w / rc.weight_n**1.5
        c3 = c2 * rc.advance_ratio_coeff * p.n_rotors * p.rotor.thrust_coeff_n_s2 / p.rotor.radius_m**2
        half_rho_cda = 0.5 * rc.rho_kg_m3 * rc.drag_area_m2
        return cls(mass, g, rc.induced_power_factor, k2, rc.induced_power_factor / k2, c2, c3, half_rho_cda, 0.0, half_rho_cda)

    def thrust_n(self, speed_h_m_s):
        v = np.asarray(speed_h_m_s, dtype=float)
        vc = v * math.cos(self.alpha_rad)
        return np.sqrt((self.mass_kg * self.g_m_s2 - self.c5_n_s_m * vc**2) ** 2 + (self.c6 * v**2) ** 2)

    def power(self, speed_h_m_s, climb_m_s) -> dict[str, np.ndarray]:
        v, vz = _inputs(speed_h_m_s, climb_m_s)
        t = self.thrust_n(v)
        vc = v * math.cos(self.alpha_rad)
        half = vz / 2.0
        p_ind = self.c1 * t**1.5 + self.k1 * t * (half + np.sqrt(half**2 + t / self.k2_kg_m_0_25**2) - np.sqrt(t) / self.k2_kg_m_0_25)
        p_pro = self.c2 * t**1.5 + self.c3 * vc**2 * np.sqrt(t)
        p_par = self.c4_kg_m * v**3
        return {"total_power_w": p_ind + p_pro + p_par, "induced_w": p_ind, "blade_profile_w": p_pro, "parasite_drag_w": p_par}


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ZengZhang:
    """Zeng & Zhang 2017 rotary-wing energy model (seed 002), with a climb term.

    P = P0 (1 + 3 v^2/U_tip^2) + Pi (sqrt(1 + v^4/(4 v0^4)) - v^2/(2 v0^2))^0.5 + 1/2 d0 rho s A v^3
        + max(m g v_z, -(1 - f_idle) P_level)

    with P_level the first three terms and f_idle = ZENG_IDLE_POWER_FRACTION: in descent the motors
    cannot go below idle, so power never drops below f_idle x P_level.
    """

    p0_w: float
    pi_w: float
    u_tip_m_s: float
    v0_m_s: float
    #: d0 s A, the fuselage drag area.
    drag_area_m2: float
    rho_kg_m3: float
    mass_kg: float
    g_m_s2: float
    advance_ratio_coeff: float = 3.0
    idle_fraction: float = ZENG_IDLE_POWER_FRACTION
    id: str = "zeng"
    terms: tuple[str, ...] = ("blade_profile_w", "induced_w", "parasite_drag_w", "climb_power_w")

    @classmethod
    def from_profile(cls, p: Profile) -> "ZengZhang":
        lit = p.literature.get("zeng")
        mass, g = p.total_mass_kg, p.airframe.g_m_s2
        if lit is not None:
            d0, s, a = (_coeff(lit, k, "zeng", p) for k in ("d0", "solidity", "disc_area_m2"))
            # Pi = (1 + k) W^1.5 / sqrt(2 rho A) and v0 = sqrt(W / (2 rho A)) are defined at a weight
            # (Zeng & Zhang's definitions of P_i and v_0): scale them from the coefficients' reference mass (default the
            # airframe mass) to the flying mass (payload). P0 and U_tip belong to the fixed rotor speed.
            w_ratio = mass / float(lit.get("mass_kg", p.airframe.mass_kg))
            return cls(
                _coeff(lit, "p0_w", "zeng", p), _coeff(lit, "pi_w", "zeng", p) * w_ratio**1.5, _coeff(lit, "u_tip_m_s", "zeng", p),
                _coeff(lit, "v0_m_s", "zeng", p) * w_ratio**0.5, d0 * s * a,
                float(lit.get("rho_kg_m3", p.rotor.reference_density_kg_m3)), mass, g, float(lit.get("advance_ratio_coeff", 3.0)),
            )
        # Physics (Zeng & Zhang's own definitions): P0 = hover blade-profile power, Pi = hover
        # induced power, v0 = hover induced velocity sqrt(W / (2 rho A)), U_tip = Omega_h R,
        # d0 s A = the body drag area.
        rc = derived_rotor_coefficients(p)
        if rc.u_tip_m_s <= 0:
            raise ModelUnavailable(f"{p.name}: cannot derive Zeng & Zhang U_tip from the rotor parameters")
        return cls(rc.profile_hover_power_w, rc.induced_hover_power_w, rc.u_tip_m_s, rc.hover_induced_velocity_m_s,
                   rc.drag_area_m2, rc.rho_kg_m3, mass, g, rc.advance_ratio_coeff)

    def power(self, speed_h_m_s, climb_m_s) -> dict[str, np.ndarray]:
        v, vz = _inputs(speed_h_m_s, climb_m_s)
        blade = self.p0_w * (1.0 + self.advance_ratio_coeff * v**2 / self.u_tip_m_s**2)
        r = v**2 / (2.0 * self.v0_m_s**2)
        # sqrt(1 + r^2) - r, written as 1/(sqrt(1 + r^2) + r) to avoid cancellation at high speed.
        induced = self.pi_w * np.sqrt(1.0 / (np.sqrt(1.0 + r * r) + r))
        parasite = 0.5 * self.rho_kg_m3 * self.drag_area_m2 * v**3
        level = blade + induced + parasite
        climb = np.maximum(self.mass_kg * self.g_m_s2 * vz, -(1.0 - self.idle_fraction) * level)
        return {"total_power_w": level + climb, "blade_profile_w": blade, "induced_w": induced,
                "parasite_drag_w": parasite, "climb_power_w": climb}


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MomentumTheory:
    """Momentum theory with a figure of merit (seed 001), Glauert's induced velocity in forward flight.

    Thrust balances weight and (if the profile has ``parasite_drag``) body drag; each of n rotors
    carries T/n on its disc A = pi R^2, tilted with the thrust. Per rotor
    P = T (v_i + V_perp) / FoM, v_i from :func:`powersvc.core.effects.induced_velocity_m_s` with
    the in-plane and axial components of the airspeed; in hover T^1.5 / sqrt(2 rho A) / FoM and in
    vertical climb T (v_c/2 + sqrt((v_c/2)^2 + v_h^2)) / FoM. Per-rotor power is floored at
    rotor_model.MIN_SHAFT_POWER_W (no regeneration).
    """

    mass_kg: float
    g_m_s2: float
    n_rotors: int
    disc_area_m2: float
    rho_kg_m3: float
    figure_of_merit: float
    drag_area_m2: float = 0.0
    id: str = "momentum"
    terms: tuple[str, ...] = ("induced_w", "climb_power_w")

    @classmethod
    def from_profile(cls, p: Profile) -> "MomentumTheory":
        lit = p.literature.get("momentum", {})
        rho = float(lit.get("density_kg_m3", p.rotor.reference_density_kg_m3))
        if "figure_of_merit" in lit:
            fom = _coeff(lit, "figure_of_merit", "momentum", p)
        else:
            # FoM = ideal / actual hover shaft power of the profile's rotor model (its definition).
            fom = derived_rotor_coefficients(p).figure_of_merit
        if not 0 < fom <= 1:
            raise ModelUnavailable(
                f"{p.name}: figure of merit {fom:.4g} is not in (0, 1] (derived from the rotor parameters unless "
                "[literature.momentum] figure_of_merit is given); the momentum model does not apply"
            )
        cda = float(p.effects.get("parasite_drag", "drag_area_m2")) if p.effects.is_on("parasite_drag") else 0.0
        return cls(p.total_mass_kg, p.airframe.g_m_s2, p.n_rotors, p.rotor.disc_area_m2, rho, fom, cda)

    def power(self, speed_h_m_s, climb_m_s) -> dict[str, np.ndarray]:
        v, vz = _inputs(speed_h_m_s, climb_m_s)
        speed = np.hypot(v, vz)
        drag = 0.5 * self.rho_kg_m3 * self.drag_area_m2 * speed  # times the velocity component
        # Required rotor force (horizontal forward, vertical up) = weight + drag (against motion).
        fx_ = drag * v
        fz = self.mass_kg * self.g_m_s2 + drag * vz
        thrust = np.hypot(fx_, fz)
        ux, uz = fx_ / thrust, fz / thrust
        v_perp = v * ux + vz * uz           # along the thrust axis: air flows down through the disc
        v_par = np.abs(v * uz - vz * ux)    # in the disc plane
        t_rotor = thrust / self.n_rotors
        vi = fx.induced_velocity_m_s(t_rotor, self.rho_kg_m3, self.disc_area_m2, v_par, v_perp)
        induced = self.n_rotors * t_rotor * vi / self.figure_of_merit
        axial = self.n_rotors * t_rotor * v_perp / self.figure_of_merit
        raw = induced + axial
        floor = self.n_rotors * rm.MIN_SHAFT_POWER_W
        # The floor acts on the axial (climb) part: in fast descent the windmilling rotor gets no credit.
        axial = np.where(raw < floor, floor - induced, axial)
        return {"total_power_w": induced + axial, "induced_w": induced, "climb_power_w": axial}


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RotorModel:
    """The maneuver-aware per-rotor model in trimmed steady flight (rotor_model.steady_state)."""

    profile: Profile
    id: str = "rotor"

    @property
    def terms(self) -> tuple[str, ...]:
        out = self.power(0.0, 0.0)
        return tuple(k for k in out if k not in ("total_power_w", "rotor_power_w"))

    @classmethod
    def from_profile(cls, p: Profile) -> "RotorModel":
        return cls(p)

    def maneuver(self, speed_h_m_s, climb_m_s) -> rm.ManeuverPower:
        v, vz = _inputs(speed_h_m_s, climb_m_s)
        return rm.maneuver_power(self.profile, rm.steady_state(self.profile, v, vz))

    def power(self, speed_h_m_s, climb_m_s) -> dict[str, np.ndarray]:
        mp = self.maneuver(speed_h_m_s, climb_m_s)
        out = {"total_power_w": mp.total_power_w}
        for k, val in mp.terms_w.items():
            out[f"{k}_w"] = val
        # Shaft power floored at idle is not in any aero term: book it so the terms sum to the total.
        shaft = mp.rotors.shaft_power_w.sum(axis=-1)
        aero = sum(mp.rotors.shaft_terms_w.values()) if mp.rotors.shaft_terms_w else 0.0
        out["idle_floor_w"] = shaft - (aero.sum(axis=-1) if np.ndim(aero) else aero)
        out["rotor_power_w"] = mp.rotors.electrical_power_w
        return out


_MODELS = {"rotor": RotorModel, "liu": Liu2017, "zeng": ZengZhang, "momentum": MomentumTheory}


def get_model(profile: Profile, model_id: str) -> LiteratureModel:
    """Model ``model_id`` (one of MODEL_IDS) for ``profile``."""
    try:
        cls = _MODELS[model_id]
    except KeyError:
        raise ModelUnavailable(f"unknown model {model_id!r}; known: {', '.join(MODEL_IDS)}") from None
    if model_id != "rotor" and model_id not in profile.literature:
        log.debug("%s: no [literature.%s]; coefficients derived from the rotor parameters", profile.name, model_id)
    model = cls.from_profile(profile)
    log.debug("model %s for %s: %r", model_id, profile.name, model if model_id != "rotor" else "rotor_model")
    return model
