"""The prediction record: the same on Zenoh, in replay output (.jsonl) and in tests.

Schema ``powersvc/prediction/v1`` (documented in docs/schema.md). Unknown values are ``None``
in JSON (NaN in Python), never 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

PREDICTION_SCHEMA = "powersvc/prediction/v1"
POWER_SCHEMA = "powersvc/power/v1"
STATE_SCHEMA = "powersvc/state/v1"
SCENARIOS = ("hover", "current", "mission", "return")


def _num(x: float | None) -> float | None:
    """NaN/inf -> None for JSON."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


@dataclass(frozen=True)
class Band:
    p05: float = math.nan
    p50: float = math.nan
    p95: float = math.nan

    def to_json(self) -> dict[str, float | None]:
        return {"p05": _num(self.p05), "p50": _num(self.p50), "p95": _num(self.p95)}

    @property
    def known(self) -> bool:
        return math.isfinite(self.p50)


UNKNOWN = Band()


@dataclass(frozen=True)
class Prediction:
    #: Seconds since the vehicle's first sample.
    t_s: float
    vehicle: str
    converged: bool
    soc: float
    soc_sigma: float
    energy_remaining_wh: float
    power_measured_w: float
    power_model_w: float
    rotor_power_w: tuple[float, ...]
    time_remaining_s: dict[str, Band]
    #: For ``return``: margin = available - needed, in s and Wh (NaN when unknown).
    return_margin_s: float = math.nan
    return_margin_wh: float = math.nan
    #: Mission: time until the mission ends, and what is left then.
    mission_end_s: float = math.nan
    mission_energy_left_wh: float = math.nan
    #: Why a value is unknown, e.g. {"mission": "no mission", "power_w.measured": "no current sensor"}.
    reasons: dict[str, str] = field(default_factory=dict)
    stale: bool = False
    #: Human-readable warnings (not converged, saturation, ...).
    flags: tuple[str, ...] = ()
    # --- added by the estimator (all unknown by default) ------------------------------------
    #: Model power corrected by the learned factor k_p (what the predictions assume now), W.
    power_model_corrected_w: float = math.nan
    #: Battery filter estimates: power-model correction, capacity, internal resistance.
    k_p: float = math.nan
    capacity_ah: float = math.nan
    capacity_sigma_ah: float = math.nan
    r0_ohm: float = math.nan
    #: Mission: time left (p50) at the ``current`` power after the mission ends.
    mission_after_end_s: float = math.nan
    #: ``t_s`` of the filter state the forward-model figures (time remaining, energy remaining,
    #: return, mission) were computed from: ``t_s`` itself, or (live service) up to a couple of
    #: telemetry intervals before it. NaN when there are no such figures.
    predicted_from_t_s: float = math.nan

    def to_json(self) -> dict[str, Any]:
        return {
            "schema": PREDICTION_SCHEMA,
            "t_s": _num(self.t_s),
            "predicted_from_t_s": _num(self.predicted_from_t_s),
            "vehicle": self.vehicle,
            "converged": bool(self.converged),
            "stale": bool(self.stale),
            "soc": _num(self.soc),
            "soc_sigma": _num(self.soc_sigma),
            "energy_remaining_wh": _num(self.energy_remaining_wh),
            "power_w": {
                "measured": _num(self.power_measured_w),
                "model": _num(self.power_model_w),
                "model_corrected": _num(self.power_model_corrected_w),
                "rotors": [_num(x) for x in self.rotor_power_w],
            },
            "time_remaining_s": {k: self.time_remaining_s.get(k, UNKNOWN).to_json() for k in SCENARIOS},
            "return": {"margin_s": _num(self.return_margin_s), "margin_wh": _num(self.return_margin_wh)},
            "mission": {"end_s": _num(self.mission_end_s), "energy_left_wh": _num(self.mission_energy_left_wh),
                        "after_end_s": _num(self.mission_after_end_s)},
            "battery": {"k_p": _num(self.k_p), "capacity_ah": _num(self.capacity_ah),
                        "capacity_sigma_ah": _num(self.capacity_sigma_ah), "r0_ohm": _num(self.r0_ohm)},
            "reasons": dict(self.reasons),
            "flags": list(self.flags),
        }
