"""The learned pack state as a typed, versioned, immutable record, and what of it a restart may restore.

Pure numerics and plain Python (no file or network I/O): ``powersvc.adapters.state_store`` writes and
reads these records as JSON files, ``powersvc.adapters.zenoh_out`` publishes them on
``powersvc/<v>/pack_state``; both hand them to ``VehicleEngine.offer_pack_state`` which decides with
the telemetry (docs/service.md, "Pack state across restarts").

What the battery filter learns is its state vector and covariance (``battery_ekf.STATE_NAMES``):
SoC, the RC polarisation voltage V_rc, the ohmic resistance R0, the capacity Q and the power-model
correction k_p; and the pack's own OCV curve once the pack fitter has taken one (``ocv_soc`` /
``ocv_v_per_cell``, per cell; empty while the filter runs on the profile's curve). Schema
``powersvc/pack_state/v2`` adds the curve; a ``v1`` record (no curve) still loads, as one on the
profile's curve.

Restore policy (``RestoreKind``), decided in the engine at the vehicle's first plausible voltage:

* ``full``: the saved state is at most ``PACK_STATE_MAX_AGE_S`` old, the battery serials (where MAVLink
  gives them) do not differ, and the first voltage fits the saved state carried over the gap (the
  engine's reboot gate, ``REBOOT_VOLTAGE_GATE_SIGMA``): same pack mid-flight, everything restored.
* ``prior``: otherwise (older state, or a voltage that does not fit: a new or recharged pack) the SoC
  comes from the new voltage as on a first start, and only what belongs to what is known to be the same
  thing comes back, as a prior with a floored sigma: k_p (the airframe's, not the pack's) whenever the
  vehicle and profile match, capacity and R0 only when the battery serial matches. The learned curve
  comes back with a ``full`` restore only (its SoC is on that curve).
* ``none``: a record of another vehicle, profile or pack configuration (cells, chemistry, nominal
  capacity), or of another battery serial with nothing else to take.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from ..core.profile import ProfileError, validate_ocv_curve
from .battery_ekf import DIM_X, STATE_NAMES

__all__ = [
    "PACK_STATE_SCHEMA", "PACK_STATE_SCHEMAS_READ", "PACK_STATE_MAX_AGE_S", "PRIOR_CAPACITY_REL_SIGMA_FLOOR", "PRIOR_R0_REL_SIGMA_FLOOR",
    "PRIOR_KP_REL_SIGMA_FLOOR", "NOMINAL_CAPACITY_REL_TOL", "PackStateError", "RestoreKind", "PackState",
    "identity_mismatch", "serials_differ", "serials_match", "newest", "PriorFromState", "prior_from_state",
]

PACK_STATE_SCHEMA = "powersvc/pack_state/v2"
#: Earlier schemas that still load (fields are only added: v1 has no learned curve).
PACK_STATE_SCHEMAS_READ = ("powersvc/pack_state/v1", PACK_STATE_SCHEMA)

#: Longest age (s, wall clock) of a saved state restored in full (SoC included). A service restart
#: (systemd Restart=on-failure, RestartSec=2 in deploy/powersvc.service, ~3 s to import) or a companion
#: reboot (30-90 s on a Raspberry Pi) fits; landing, swapping and recharging a pack does not (a charge
#: takes ~1 h at 1C). Older states are priors only.
PACK_STATE_MAX_AGE_S = 300.0
#: Floors of the prior sigmas taken from an older state or another pack, relative to the value:
#: capacity 5 % (capacity fade is a few % per ten cycles and one flight's estimate scatters by a few %,
#: battery_ekf.CONVERGED_CAPACITY_REL_SIGMA is the looser convergence bound); R0 30 % (R0 of a LiPo
#: rises by about half from 25 to 10 degC, Plett 2015 ch. 2, and the day's temperature is unknown);
#: k_p 10 % (payload, wind and air density change between flights; docs/reference.md §6).
PRIOR_CAPACITY_REL_SIGMA_FLOOR = 0.05
PRIOR_R0_REL_SIGMA_FLOOR = 0.30
PRIOR_KP_REL_SIGMA_FLOOR = 0.10
#: Relative tolerance of the nominal capacity of the pack configuration (TOML round trip).
NOMINAL_CAPACITY_REL_TOL = 1e-6


class PackStateError(ValueError):
    """A pack-state record that is not one (wrong schema, missing or malformed field)."""


class RestoreKind:
    FULL = "full"
    PRIOR = "prior"
    NONE = "none"


def _finite(x: Any, name: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise PackStateError(f"{name}: expected a number, got {type(x).__name__}")
    f = float(x)
    if not math.isfinite(f):
        raise PackStateError(f"{name}: not finite")
    return f


def _num_or_nan(x: Any, name: str) -> float:
    return math.nan if x is None else _finite(x, name)


def _json_num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class PackState:
    """One vehicle's learned pack state at one instant (schema ``powersvc/pack_state/v2``)."""

    vehicle: str
    #: Profile name and the pack configuration it describes: a record of another one is not restored.
    profile: str
    cells_series: int
    chemistry: str
    nominal_capacity_ah: float
    #: Battery serial number where MAVLink gives one (SMART_BATTERY_INFO), None when unknown.
    battery_serial: str | None
    #: When it was taken: UNIX time (s, the saving machine's clock), the engine time (records' ``t_s``)
    #: and the vehicle's boot clock of the last sample.
    saved_unix_s: float
    t_s: float
    vehicle_t_s: float
    #: The autopilot's charge counter then (Ah, NaN when not reported): bridges a restart's gap.
    consumed_ah: float
    #: The last measured current (A, NaN unknown): held over a gap the counter cannot bridge.
    last_current_a: float
    #: Seconds of current-carrying data the filter has seen (its convergence condition).
    loaded_s: float
    #: State vector (order ``STATE_NAMES``) and its covariance.
    x: tuple[float, ...]
    P: tuple[tuple[float, ...], ...]
    #: The learned OCV curve the filter ran on (SoC 0..1 ascending, V per cell); empty: the profile's.
    ocv_soc: tuple[float, ...] = ()
    ocv_v_per_cell: tuple[float, ...] = ()

    # ------------------------------------------------------------------ accessors
    def value(self, name: str) -> float:
        return self.x[STATE_NAMES.index(name)]

    def sigma(self, name: str) -> float:
        i = STATE_NAMES.index(name)
        return math.sqrt(max(self.P[i][i], 0.0))

    @property
    def soc(self) -> float:
        return self.value("soc")

    @property
    def capacity_ah(self) -> float:
        return self.value("capacity_ah")

    @property
    def r0_ohm(self) -> float:
        return self.value("r0_ohm")

    @property
    def k_p(self) -> float:
        return self.value("k_p")

    # ------------------------------------------------------------------ JSON-ready form
    def to_json(self) -> dict[str, Any]:
        """The record as JSON types (unknown numbers as None)."""
        return {
            "schema": PACK_STATE_SCHEMA,
            "vehicle": self.vehicle,
            "profile": self.profile,
            "cells_series": self.cells_series,
            "chemistry": self.chemistry,
            "nominal_capacity_ah": self.nominal_capacity_ah,
            "battery_serial": self.battery_serial,
            "saved_unix_s": self.saved_unix_s,
            "t_s": _json_num(self.t_s),
            "vehicle_t_s": _json_num(self.vehicle_t_s),
            "consumed_ah": _json_num(self.consumed_ah),
            "last_current_a": _json_num(self.last_current_a),
            "loaded_s": self.loaded_s,
            "state_names": list(STATE_NAMES),
            "x": list(self.x),
            "sigma": [self.sigma(n) for n in STATE_NAMES],
            "covariance": [list(row) for row in self.P],
            "ocv_soc": list(self.ocv_soc),
            "ocv_v_per_cell": list(self.ocv_v_per_cell),
        }

    @classmethod
    def from_json(cls, d: Any) -> "PackState":
        """Parse and check a record; ``PackStateError`` says what is wrong."""
        if not isinstance(d, Mapping):
            raise PackStateError(f"not a JSON object ({type(d).__name__})")
        if d.get("schema") not in PACK_STATE_SCHEMAS_READ:
            raise PackStateError(f"schema {d.get('schema')!r} is not one of {list(PACK_STATE_SCHEMAS_READ)!r}")
        for k in ("vehicle", "profile", "chemistry"):
            if not isinstance(d.get(k), str) or not d[k]:
                raise PackStateError(f"{k}: expected a non-empty string")
        serial = d.get("battery_serial")
        if serial is not None and (not isinstance(serial, str) or not serial):
            raise PackStateError("battery_serial: expected a non-empty string or null")
        cells = d.get("cells_series")
        if isinstance(cells, bool) or not isinstance(cells, int) or cells < 1:
            raise PackStateError("cells_series: expected a positive integer")
        if list(d.get("state_names", ())) != list(STATE_NAMES):
            raise PackStateError(f"state_names {d.get('state_names')!r} are not {list(STATE_NAMES)!r}")
        xs = d.get("x")
        cov = d.get("covariance")
        if not isinstance(xs, list) or len(xs) != DIM_X:
            raise PackStateError(f"x: expected {DIM_X} numbers")
        if not isinstance(cov, list) or len(cov) != DIM_X or not all(isinstance(r, list) and len(r) == DIM_X
                                                                      for r in cov):
            raise PackStateError(f"covariance: expected a {DIM_X}x{DIM_X} matrix")
        x = tuple(_finite(v, f"x[{i}]") for i, v in enumerate(xs))
        P = np.array([[_finite(v, "covariance") for v in row] for row in cov])
        if not np.allclose(P, P.T, rtol=1e-9, atol=1e-15) or np.any(np.diag(P) < 0):
            raise PackStateError("covariance: not symmetric with a non-negative diagonal")
        st = cls(vehicle=d["vehicle"], profile=d["profile"], cells_series=cells, chemistry=d["chemistry"],
                 nominal_capacity_ah=_finite(d.get("nominal_capacity_ah"), "nominal_capacity_ah"),
                 battery_serial=serial, saved_unix_s=_finite(d.get("saved_unix_s"), "saved_unix_s"),
                 t_s=_num_or_nan(d.get("t_s"), "t_s"), vehicle_t_s=_num_or_nan(d.get("vehicle_t_s"), "vehicle_t_s"),
                 consumed_ah=_num_or_nan(d.get("consumed_ah"), "consumed_ah"),
                 last_current_a=_num_or_nan(d.get("last_current_a"), "last_current_a"),
                 loaded_s=_finite(d.get("loaded_s", 0.0), "loaded_s"), x=x,
                 P=tuple(tuple(float(v) for v in row) for row in P), **_curve_of(d))
        if not (st.capacity_ah > 0 and st.r0_ohm >= 0 and st.k_p > 0):
            raise PackStateError("capacity, R0 or k_p out of range")
        return st


def _curve_of(d: Mapping) -> dict[str, tuple[float, ...]]:
    """The record's learned curve (absent in v1, empty: the profile's), checked as a profile's curve is."""
    soc, v = d.get("ocv_soc") or [], d.get("ocv_v_per_cell") or []
    if not isinstance(soc, list) or not isinstance(v, list):
        raise PackStateError("ocv_soc / ocv_v_per_cell: expected two lists of numbers")
    if not soc and not v:
        return {}
    try:
        curve = validate_ocv_curve(soc, v, where="pack_state")
    except ProfileError as exc:
        raise PackStateError(str(exc)) from exc
    return {"ocv_soc": curve[0], "ocv_v_per_cell": curve[1]}


# ---------------------------------------------------------------------------------------------
def identity_mismatch(state: PackState, *, vehicle: str, profile: str, cells_series: int, chemistry: str,
                      nominal_capacity_ah: float) -> str | None:
    """Why ``state`` is not a record of this vehicle and pack configuration (None: it is)."""
    if state.vehicle != vehicle:
        return f"of vehicle {state.vehicle!r}, not {vehicle!r}"
    if state.profile != profile:
        return f"of profile {state.profile!r}, not {profile!r}"
    if state.cells_series != cells_series or state.chemistry != chemistry:
        return f"of a {state.cells_series}S {state.chemistry} pack, not {cells_series}S {chemistry}"
    if not math.isclose(state.nominal_capacity_ah, nominal_capacity_ah, rel_tol=NOMINAL_CAPACITY_REL_TOL):
        return f"of a {state.nominal_capacity_ah:g} Ah pack, not {nominal_capacity_ah:g} Ah"
    return None


def serials_differ(a: str | None, b: str | None) -> bool:
    return a is not None and b is not None and a != b


def serials_match(a: str | None, b: str | None) -> bool:
    return a is not None and b is not None and a == b


def newest(states: Iterable[PackState], battery_serial: str | None = None) -> PackState | None:
    """The restore candidate among several records: the newest of the given battery serial, else the
    newest of all."""
    states = list(states)
    same = [s for s in states if serials_match(s.battery_serial, battery_serial)]
    pool = same or states
    return max(pool, key=lambda s: s.saved_unix_s) if pool else None


@dataclass(frozen=True)
class PriorFromState:
    """Mean and 1-sigma of the parameters a ``prior`` restore takes (None: not taken)."""

    capacity_ah: tuple[float, float] | None
    r0_ohm: tuple[float, float] | None
    k_p: tuple[float, float] | None


def prior_from_state(state: PackState, *, same_battery: bool) -> PriorFromState:
    """The parameters of ``state`` a new estimate may start from (see the module docstring)."""
    def floored(name: str, rel_floor: float) -> tuple[float, float]:
        v = state.value(name)
        return v, max(state.sigma(name), rel_floor * abs(v))

    kp = floored("k_p", PRIOR_KP_REL_SIGMA_FLOOR)
    if not same_battery:
        return PriorFromState(None, None, kp)
    return PriorFromState(floored("capacity_ah", PRIOR_CAPACITY_REL_SIGMA_FLOOR),
                          floored("r0_ohm", PRIOR_R0_REL_SIGMA_FLOOR), kp)
