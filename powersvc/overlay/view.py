"""Records -> the page's per-vehicle view model (pure: no Zenoh, no web server, no clock of its own).

:func:`vehicle_view` turns the latest ``powersvc/prediction/v1`` and ``powersvc/power/v1`` records of one
vehicle (docs/schema.md) plus what the overlay itself knows (when the record arrived, whether the
vehicle's liveliness token is there) into a :class:`VehicleView`: the figures a pilot glances at, each
a number or *unknown with its reason* (never 0), the alerts with their level, and the vehicle's status.
:func:`fleet_order` sorts the views worst first. The page (static/overlay.js) only renders what this
module decided; docs/overlay.md says what each state means.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

__all__ = [
    "BAT_CRIT_THR", "BAT_LOW_THR", "HEADLINE_FALLBACK", "HEADLINE_SCENARIO", "OVERLAY_STALE_AFTER_S",
    "SATURATION_SPEED_FRACTION", "SCENARIO_LABELS", "Alert", "BandView", "Figure", "HistoryPoint", "Level",
    "RotorView", "ScenarioView", "VehicleInputs", "VehicleView", "fleet_order", "history_point", "vehicle_view",
]

#: The scenario a ground station should display (docs/schema.md, "Which scenario a ground station
#: should display"): ``recent``; before it is known (``RECENT_MIN_S`` of air time past the climb), ``current``.
HEADLINE_SCENARIO = "recent"
HEADLINE_FALLBACK = "current"
#: Labels on the page, in the order shown beside the headline.
SCENARIO_LABELS: dict[str, str] = {
    "recent": "keep flying", "current": "this maneuver", "hover": "hover", "mission": "mission",
    "return": "after return",
}
#: PX4's low / critical battery thresholds by SoC (docs/reference.md §7.1: BAT_LOW_THR 0.15,
#: BAT_CRIT_THR 0.07): the page warns at the same SoC the autopilot would.
BAT_LOW_THR = 0.15
BAT_CRIT_THR = 0.07
#: No record for this long (wall clock) and the overlay calls the vehicle stale itself: ten publish
#: periods at the service's default 2 Hz (docs/service.md, ``--rate``), longer than the service's own
#: ``--stale-after-s`` (2 s), so a stopped *service* (or link to it) is told from stopped telemetry.
OVERLAY_STALE_AFTER_S = 5.0
#: A rotor whose model speed is within this fraction of the profile's ``max_speed_rad_s`` is drawn
#: saturated when the record has the ``rotor_saturation`` flag (the model clips thrust at T_max,
#: powersvc/core/rotor_model.py, so a saturated rotor sits at its top speed, or at zero thrust).
SATURATION_SPEED_FRACTION = 0.995
_UNKNOWN = "unknown (the record gives no reason)"


class Level(str, enum.Enum):
    """A vehicle's (or an alert's) state, worst first; the page colours by it."""

    DANGER = "danger"
    STALE = "stale"
    WARNING = "warning"
    CAUTION = "caution"
    OK = "ok"
    GONE = "gone"

    @property
    def rank(self) -> int:
        return list(Level).index(self)


@dataclass(frozen=True)
class Figure:
    """A number, or ``None`` with the reason it is unknown."""

    value: float | None
    reason: str | None = None

    @property
    def known(self) -> bool:
        return self.value is not None


@dataclass(frozen=True)
class BandView:
    p05: float | None
    p50: float | None
    p95: float | None
    reason: str | None = None

    @property
    def known(self) -> bool:
        return self.p50 is not None


@dataclass(frozen=True)
class ScenarioView:
    name: str
    label: str
    band: BandView


@dataclass(frozen=True)
class RotorView:
    index: int
    power_w: Figure
    saturated: bool


@dataclass(frozen=True)
class Alert:
    level: Level
    code: str
    text: str


@dataclass(frozen=True)
class HistoryPoint:
    """One point of the strip chart: the headline's band at the record's vehicle time."""

    t_s: float
    scenario: str
    p05: float | None
    p50: float | None
    p95: float | None


@dataclass(frozen=True)
class VehicleInputs:
    """Everything the view of one vehicle is made from."""

    vehicle: str
    prediction: Mapping[str, Any] | None
    power: Mapping[str, Any] | None = None
    #: Wall-clock seconds since the last prediction record arrived (None: none yet).
    age_s: float | None = None
    #: The vehicle's liveliness token: True present, False withdrawn, None not watched / not seen.
    alive: bool | None = None
    #: The profile's ``rotor.max_speed_rad_s`` (None: profile not known to the overlay).
    max_rotor_speed_rad_s: float | None = None
    stale_after_s: float = OVERLAY_STALE_AFTER_S


@dataclass(frozen=True)
class VehicleView:
    vehicle: str
    level: Level
    status_text: str
    alerts: tuple[Alert, ...]
    headline: ScenarioView
    headline_note: str | None
    scenarios: tuple[ScenarioView, ...]
    return_margin_s: Figure
    return_margin_wh: Figure
    soc: Figure
    soc_sigma: Figure
    energy_wh: Figure
    power_measured_w: Figure
    power_model_w: Figure
    power_model_corrected_w: Figure
    rotors: tuple[RotorView, ...]
    t_s: float | None
    age_s: float | None
    stale: bool
    stale_reason: str | None
    converged: bool
    flags: tuple[str, ...] = field(default_factory=tuple)

    @property
    def sort_key(self) -> tuple:
        left = self.headline.band.p50
        return (self.level.rank, math.inf if left is None else left, self.vehicle)


# ------------------------------------------------------------------------------------------------
def _num(x: Any) -> float | None:
    """A finite JSON number or None (a NaN or a string that slipped in is unknown too)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return None
    return float(x) if math.isfinite(x) else None


#: Key of the reason for every figure of a vehicle that has sent no prediction record yet.
_NO_RECORD = "*"


def _reason(reasons: Mapping[str, str], *paths: str) -> str:
    for p in (*paths, _NO_RECORD):
        if p in reasons:
            return str(reasons[p])
    return _UNKNOWN


def _figure(value: Any, reasons: Mapping[str, str], *paths: str) -> Figure:
    v = _num(value)
    return Figure(v) if v is not None else Figure(None, _reason(reasons, *paths))


def _band(rec: Mapping[str, Any], name: str, reasons: Mapping[str, str]) -> BandView:
    b = (rec.get("time_remaining_s") or {}).get(name) or {}
    p05, p50, p95 = (_num(b.get(k)) for k in ("p05", "p50", "p95"))
    why = None if p50 is not None else _reason(reasons, f"time_remaining_s.{name}", name)
    return BandView(p05, p50, p95, why)


def _scenario(rec: Mapping[str, Any], name: str, reasons: Mapping[str, str]) -> ScenarioView:
    return ScenarioView(name, SCENARIO_LABELS[name], _band(rec, name, reasons))


def _headline(rec: Mapping[str, Any], reasons: Mapping[str, str]) -> tuple[ScenarioView, str | None]:
    main = _scenario(rec, HEADLINE_SCENARIO, reasons)
    if main.band.known:
        return main, None
    fallback = _scenario(rec, HEADLINE_FALLBACK, reasons)
    if fallback.band.known:
        return fallback, f"{SCENARIO_LABELS[HEADLINE_SCENARIO]} not known yet: {main.band.reason}"
    return main, None


def _rotors(rec: Mapping[str, Any], power: Mapping[str, Any] | None, inp: VehicleInputs) -> tuple[RotorView, ...]:
    reasons = rec.get("reasons") or {}
    flagged = "rotor_saturation" in (rec.get("flags") or ())
    speeds = [_num(r.get("model_omega_rad_s")) for r in (power or {}).get("rotors") or () if isinstance(r, dict)]
    out = []
    for i, w in enumerate((rec.get("power_w") or {}).get("rotors") or ()):
        speed = speeds[i] if i < len(speeds) else None
        if not flagged:
            saturated = False
        elif inp.max_rotor_speed_rad_s is None or speed is None:
            saturated = True  # the record says some rotor is saturated; which one is not known here
        else:
            saturated = speed >= SATURATION_SPEED_FRACTION * inp.max_rotor_speed_rad_s or speed <= 0.0
        out.append(RotorView(i, _figure(w, reasons, f"power_w.rotors.{i}", "power_w.model"), saturated))
    return tuple(out)


def _return_alerts(rec: Mapping[str, Any], flags: set[str]) -> list[Alert]:
    margin = _num((rec.get("return") or {}).get("margin_s"))
    if "return_infeasible" in flags or (margin is not None and margin < 0):
        text = "RETURN NOT POSSIBLE" + (f" (short by {-margin:.0f} s)" if margin is not None and margin < 0 else "")
        return [Alert(Level.DANGER, "return_infeasible", text)]
    if "return_at_risk" in flags:
        return [Alert(Level.WARNING, "return_at_risk", "RETURN AT RISK (the 5 % case does not make it home)")]
    return []


def _battery_alerts(rec: Mapping[str, Any], flags: set[str]) -> list[Alert]:
    out = []
    soc = _num(rec.get("soc"))
    if soc is not None and soc < BAT_CRIT_THR:
        out.append(Alert(Level.DANGER, "battery_critical", f"CRITICAL BATTERY ({soc * 100:.0f} %)"))
    elif soc is not None and soc < BAT_LOW_THR:
        out.append(Alert(Level.WARNING, "battery_low", f"LOW BATTERY ({soc * 100:.0f} %)"))
    if "mission_infeasible" in flags:
        out.append(Alert(Level.WARNING, "mission_infeasible", "MISSION NOT POSSIBLE on this charge"))
    if "pack_voltage_mismatch" in flags:
        out.append(Alert(Level.WARNING, "pack_voltage_mismatch", "pack voltage does not fit the profile"))
    if "rotor_saturation" in flags:
        out.append(Alert(Level.WARNING, "rotor_saturation", "ROTOR SATURATION"))
    return out


def _quality_alerts(rec: Mapping[str, Any], flags: set[str]) -> list[Alert]:
    out = []
    if not rec.get("converged", False):
        reason = (rec.get("reasons") or {}).get("converged")
        out.append(Alert(Level.CAUTION, "not_converged",
                         "NOT CONVERGED: battery filter still learning" + (f" ({reason})" if reason else "")))
    if "filter_not_finite" in flags:
        out.append(Alert(Level.CAUTION, "filter_not_finite", "battery filter failed numerically: no times"))
    if "implausible_output" in flags:
        out.append(Alert(Level.CAUTION, "implausible_output", "an implausible figure was withheld"))
    return out


def _staleness(rec: Mapping[str, Any] | None, inp: VehicleInputs) -> tuple[Level | None, str | None]:
    """GONE/STALE with its reason, or (None, None) when the record is current."""
    flags = set((rec or {}).get("flags") or ())
    reasons = (rec or {}).get("reasons") or {}
    if "gone" in flags:
        return Level.GONE, f"gone: {reasons.get('gone', 'evicted by the service')}"
    if inp.age_s is not None and inp.age_s > inp.stale_after_s:
        return Level.STALE, (f"no record for {inp.age_s:.0f} s (more than {inp.stale_after_s:g} s): the service "
                             "or the link to it stopped")
    if inp.alive is False:
        return Level.STALE, f"the service stopped serving vehicle {inp.vehicle} (liveliness token withdrawn)"
    if (rec or {}).get("stale"):
        return Level.STALE, "telemetry stopped: the service marks its records stale (the numbers are the last ones)"
    return None, None


def _status(alerts: list[Alert], stale_level: Level | None, stale_reason: str | None) -> tuple[Level, str]:
    """A stale (or gone) vehicle is that first: its figures, alerts included, are the last ones known."""
    if stale_level is not None:
        return stale_level, ("GONE" if stale_level is Level.GONE else "STALE") + f": {stale_reason}"
    if not alerts:
        return Level.OK, "OK"
    return alerts[0].level, alerts[0].text


def vehicle_view(inp: VehicleInputs) -> VehicleView:
    """The view of one vehicle (see the module docstring)."""
    rec: Mapping[str, Any] = inp.prediction or {}
    reasons = {str(k): str(v) for k, v in (rec.get("reasons") or {}).items()}
    flags = set(rec.get("flags") or ())
    if inp.prediction is None:  # only the liveliness token (or a power record) so far
        reasons[_NO_RECORD] = "no prediction record yet"
        alerts = [Alert(Level.CAUTION, "no_record", "WAITING for the first prediction record")]
    else:
        alerts = sorted(_return_alerts(rec, flags) + _battery_alerts(rec, flags) + _quality_alerts(rec, flags),
                        key=lambda a: a.level.rank)
    stale_level, stale_reason = _staleness(inp.prediction, inp)
    level, status_text = _status(alerts, stale_level, stale_reason)
    headline, note = _headline(rec, reasons)
    pw = rec.get("power_w") or {}
    ret = rec.get("return") or {}
    return VehicleView(
        vehicle=inp.vehicle, level=level, status_text=status_text, alerts=tuple(alerts), headline=headline,
        headline_note=note, scenarios=tuple(_scenario(rec, n, reasons) for n in SCENARIO_LABELS),
        return_margin_s=_figure(ret.get("margin_s"), reasons, "return.margin_s", "return"),
        return_margin_wh=_figure(ret.get("margin_wh"), reasons, "return.margin_wh", "return"),
        soc=_figure(rec.get("soc"), reasons, "soc"), soc_sigma=_figure(rec.get("soc_sigma"), reasons, "soc_sigma", "soc"),
        energy_wh=_figure(rec.get("energy_remaining_wh"), reasons, "energy_remaining_wh"),
        power_measured_w=_figure(pw.get("measured"), reasons, "power_w.measured"),
        power_model_w=_figure(pw.get("model"), reasons, "power_w.model"),
        power_model_corrected_w=_figure(pw.get("model_corrected"), reasons, "power_w.model_corrected", "power_w.model"),
        rotors=_rotors(rec, inp.power, inp), t_s=_num(rec.get("t_s")), age_s=inp.age_s,
        stale=stale_level is not None, stale_reason=stale_reason, converged=bool(rec.get("converged", False)),
        flags=tuple(sorted(flags)))


def history_point(view: VehicleView) -> HistoryPoint | None:
    """The strip-chart point of a view (None without a vehicle time or a known headline)."""
    b = view.headline.band
    if view.t_s is None or not b.known or view.level is Level.GONE:
        return None
    return HistoryPoint(view.t_s, view.headline.name, b.p05, b.p50, b.p95)


def fleet_order(views: Iterable[VehicleView]) -> list[VehicleView]:
    """Worst first: by level (danger, stale, warning, caution, ok, gone), then least time left, then id."""
    return sorted(views, key=lambda v: v.sort_key)
