"""One prediction as a job: the scenarios built from the vehicle's present state, the battery
forward-model run over them, and the record finished from the run.

The engine captures everything a record needs at one instant (:class:`RecordContext`, the
:class:`ForwardModelInput`) into a :class:`PredictionJob`; the job is picklable, so the run may
happen in another process (a replay's workers) while the engine moves on:

    job = engine.prediction_job()
    record = job.finish(job.run(warm))     # what engine.prediction() returns right after a refresh()

Scenario building (docs/estimation.md "Prediction"): ``hover`` and ``current`` from the present
power demand (:class:`PowerDemand`), ``recent`` from the flight's recent mix (:class:`RecentMix`), ``mission`` through the remaining waypoints of the plan,
``return`` home by the plan's route or the engine's defaults (:class:`ReturnRoute`). A scenario that
cannot be built says why in the record's ``reasons``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from ..core.battery_limit import BatteryLimit
from ..core.endurance import PackThermal
from ..core.profile import BatteryParams
from . import predictor as pred
from .record import Band, OutputLimits, Prediction, checked

__all__ = [
    "POWER_MODEL_REL_SIGMA", "AT_HOME_LEG_S", "RECENT_MEASURED_FLAG", "ReturnRoute", "RecentMix", "PowerDemand", "Whereabouts", "ScenarioSet",
    "build_scenarios", "band_covariance", "ForwardModelInput", "ForwardRun", "BatteryFigures", "RecordContext",
    "PredictionJob",
]

#: Relative error of the power model that k_p's variance does not hold: k_p is learned from
#: samples whose model errors are correlated (one regime at a time), so its sigma shrinks far below
#: the regime-to-regime error of the model. 6 %: the discrepancy workflow's held-out floor on a
#: simulator flight with no missing effect (9.3 W RMS at ~160 W, docs/discrepancy.md). Added to the
#: k_p variance for the prediction bands only (the filter keeps its own).
POWER_MODEL_REL_SIGMA = 0.06
#: Duration of the one hover leg of a return from home on the ground (no leg to fly), s: the return
#: scenario keeps a leg, so its margin is the hover time left (a leg of zero length would be dropped).
AT_HOME_LEG_S = 1e-3
#: Index of k_p in the battery filter's state (battery_ekf.STATE_NAMES).
_KP = 4
#: Flag of a record whose ``recent`` power is the measured power's mix (no model power: e.g. battery telemetry only).
RECENT_MEASURED_FLAG = "recent_from_measured_power"


# ------------------------------------------------------------------ scenario building
@dataclass(frozen=True)
class ReturnRoute:
    """Where a return flies to and how fast: the mission plan's home, ground, return altitude and
    speeds, or the engine's defaults without a plan (``EngineConfig.return_route``)."""

    home_ned_m: tuple[float, float, float]
    #: Down coordinate of the ground at home (0 = home altitude).
    ground_down_m: float
    #: Return altitude above home, m (PX4 RTL_RETURN_ALT); NaN = return at the current altitude.
    return_alt_m: float
    cruise_speed_m_s: float
    climb_speed_m_s: float
    land_speed_m_s: float

    @classmethod
    def of_plan(cls, plan: pred.MissionPlan) -> "ReturnRoute":
        return cls(home_ned_m=plan.home_ned_m, ground_down_m=plan.ground_down_m, return_alt_m=plan.return_alt_m,
                   cruise_speed_m_s=plan.cruise_speed_m_s, climb_speed_m_s=plan.climb_speed_m_s,
                   land_speed_m_s=plan.land_speed_m_s)

    def legs(self, pos_ned_m: np.ndarray) -> pred.Legs:
        """The legs home from ``pos_ned_m``; one short hover leg when already home on the ground."""
        legs = pred.return_legs(pos_ned_m, home_ned_m=self.home_ned_m, ground_down_m=self.ground_down_m,
                                cruise_m_s=self.cruise_speed_m_s, climb_m_s=self.climb_speed_m_s,
                                land_m_s=self.land_speed_m_s, return_alt_m=self.return_alt_m)
        if len(legs.duration_s) == 0:
            legs = pred.Legs(np.array([AT_HOME_LEG_S]), np.zeros(1), np.zeros(1), np.zeros(1))
        return legs


@dataclass(frozen=True)
class RecentMix:
    """The ``recent`` scenario's power, in model watts: the mean of the model power's mix window, or
    (no model power) of the measured power's over k_p; its spread; or why it is unknown."""

    power_w: float = math.nan
    spread: pred.PowerSpread | None = None
    #: The mix's sustained peak in model watts, checked against the cutoff (NaN: steady, checked at the mean):
    #: the measured power's (``MixStats.peak_w``, what pulls the voltage down) over k_p, else the model power's.
    peak_w: float = math.nan
    #: ``RECENT_MEASURED_FLAG`` when the power is the measured mix's, else None.
    flag: str | None = None
    #: Why there is no ``recent`` (None: there is).
    reason: str | None = "no flight yet"

    @classmethod
    def of_windows(cls, model: pred.MixStats, measured: pred.MixStats, k_p: float,
                   min_s: float = pred.RECENT_MIN_S) -> "RecentMix":
        """The model power's mix once it covers ``min_s`` of flight, else the measured power's; the peak from
        the measured power's window where it has one."""
        peak_w = measured.peak_w / k_p if math.isfinite(measured.peak_w) and k_p > 0 else model.peak_w
        if model.span_s >= min_s and math.isfinite(model.mean_w):
            return cls(model.mean_w, model.spread(), peak_w, None, None)
        if measured.span_s >= min_s and measured.mean_w > 0 and k_p > 0:
            return cls(measured.mean_w / k_p, measured.spread(measured=True), peak_w, RECENT_MEASURED_FLAG, None)
        span = max(model.span_s, measured.span_s)
        return cls(reason=f"{span:.0f} s of flight in the recent mix, {min_s:.0f} s needed")


@dataclass(frozen=True)
class PowerDemand:
    """The power the scenarios assume now, in model watts (before k_p)."""

    #: Steady hover at the present altitude (``hover``, and a return's time after landing).
    hover_w: float
    #: The present maneuver continued (``current``, and after the mission ends).
    current_w: float
    #: Sustained peak of the recent flight, checked against the cutoff on ``current`` (NaN: steady).
    current_peak_w: float = math.nan
    #: How ``current_w`` was found when the model window was empty (a flag of the record), or None.
    fallback_flag: str | None = None
    #: The flight's recent mix (``recent``).
    recent: RecentMix = RecentMix()

    @classmethod
    def from_windows(cls, *, hover_w: float, model_window: pred.PowerWindow, measured_window: pred.PowerWindow,
                     peak_window: pred.PowerWindow, k_p: float, recent: RecentMix = RecentMix()) -> "PowerDemand":
        """``current``: the window mean of the maneuver-aware model power; without one the measured
        power / k_p, else hover power (flagged). The peak: the measured window's sustained peak / k_p."""
        cur_w, flag = model_window.mean_w, None
        if not math.isfinite(cur_w):
            m = measured_window.mean_w
            if math.isfinite(m) and m > 0:
                cur_w, flag = m / k_p, "current_from_measured_power"
            else:
                cur_w, flag = hover_w, "current_from_hover_power"
        peak_w = peak_window.sustained_peak_w() / k_p if len(peak_window) else math.nan
        return cls(hover_w=hover_w, current_w=cur_w, current_peak_w=peak_w, fallback_flag=flag, recent=recent)


@dataclass(frozen=True)
class Whereabouts:
    """Where the vehicle is: local NED position (NaN: unknown), altitude AMSL (for the air density)
    and the mission item being flown to (-1/None: unknown, all remaining)."""

    pos_ned_m: np.ndarray
    alt_amsl_m: float = math.nan
    mission_seq: int | None = -1

    @property
    def known(self) -> bool:
        return bool(np.all(np.isfinite(self.pos_ned_m)))


@dataclass(frozen=True)
class ScenarioSet:
    """The scenarios to run and why any of ``mission`` / ``return`` is missing."""

    scenarios: tuple[pred.Scenario, ...]
    reasons: Mapping[str, str]


def build_scenarios(demand: PowerDemand, where: Whereabouts, plan: pred.MissionPlan | None, route: ReturnRoute,
                    leg_power: pred.LegPowerCache) -> ScenarioSet:
    """hover, current, and (when they can be built) recent, mission and return; leg powers through ``leg_power``."""
    scenarios = [pred.Scenario("hover", np.zeros(0), np.zeros(0), demand.hover_w),
                 pred.Scenario("current", np.zeros(0), np.zeros(0), demand.current_w, demand.current_peak_w)]
    reasons: dict[str, str] = {}
    mix = demand.recent
    if mix.reason is None:
        # The mix's own sustained peak (its window's, not the present maneuver's: a dash does not set it).
        scenarios.append(pred.Scenario("recent", np.zeros(0), np.zeros(0), mix.power_w, mix.peak_w, spread=mix.spread))
    else:
        reasons["recent"] = mix.reason
    if plan is None:
        reasons["mission"] = "no mission"
    elif not where.known:
        reasons["mission"] = "position unknown"
    else:
        legs = pred.mission_legs(plan, where.pos_ned_m, where.mission_seq)
        if len(legs.duration_s) == 0:
            reasons["mission"] = "mission complete"
        else:
            pw = leg_power.power_w(legs, where.alt_amsl_m)
            scenarios.append(pred.Scenario("mission", legs.duration_s, pw, demand.current_w))
    if not where.known:
        reasons["return"] = "position unknown"
    else:
        legs = route.legs(where.pos_ned_m)
        scenarios.append(pred.Scenario("return", legs.duration_s, leg_power.power_w(legs, where.alt_amsl_m),
                                       demand.hover_w))
    return ScenarioSet(tuple(scenarios), reasons)


def band_covariance(P: np.ndarray, k_p: float) -> np.ndarray:
    """The filter covariance for the prediction bands: k_p's variance plus the power model's own
    error (``POWER_MODEL_REL_SIGMA``), which the filter's k_p does not hold."""
    P = np.array(P, dtype=float)
    P[_KP, _KP] += (POWER_MODEL_REL_SIGMA * k_p) ** 2
    return P


# ------------------------------------------------------------------ the run
@dataclass(frozen=True)
class ForwardModelInput:
    """What the battery forward model runs on: the filter mean and (band) covariance, the scenarios."""

    params: BatteryParams
    x: np.ndarray
    P: np.ndarray
    scenarios: tuple[pred.Scenario, ...]
    options: pred.RunOptions
    #: Engine time of the state (s): the warm start's clock.
    t_s: float
    #: The pack's temperature and R0(SoC, T) along the flight (None: R0 constant).
    thermal: PackThermal | None = None

    def run(self, warm: pred.WarmStart | None = None) -> "ForwardRun":
        results, _dt = pred.predict_scenarios(self.params, self.x, self.P, self.scenarios, options=self.options,
                                              warm=warm, t_s=self.t_s, thermal=self.thermal)
        return ForwardRun(results, self.t_s)


@dataclass(frozen=True)
class ForwardRun:
    """The results of one forward-model run, per scenario, and the engine time of the state it ran from."""

    results: Mapping[str, pred.ScenarioResult]
    t_s: float

    def without(self, names: tuple[str, ...]) -> "ForwardRun":
        """This run with the scenarios ``names`` taken out (no longer valid: another plan's)."""
        return ForwardRun({k: r for k, r in self.results.items() if k not in names}, self.t_s)


# ------------------------------------------------------------------ the record
@dataclass(frozen=True)
class BatteryFigures:
    """The battery filter's estimates at the job's instant."""

    converged: bool
    k_p: float
    soc: float
    soc_sigma: float
    capacity_ah: float
    capacity_sigma_ah: float
    r0_ohm: float
    #: The pack capacity was configured (else energy is unknown until the filter has converged).
    capacity_configured: bool


@dataclass(frozen=True)
class RecordContext:
    """Everything of the engine's state at one instant a record needs besides the forward model's
    figures (picklable: it travels with the job)."""

    t_s: float
    vehicle: str
    power_measured_w: float
    power_model_w: float
    rotor_power_w: tuple[float, ...]
    stale: bool
    limits: OutputLimits
    #: Why a figure is unknown, in the record's order (finish adds the forward model's).
    reasons: Mapping[str, str] = field(default_factory=dict)
    flags: tuple[str, ...] = ()
    #: None: no battery figures (no voltage yet, or a filter state that is not finite).
    battery: BatteryFigures | None = None
    #: The limits the forward model runs to (``endurance.configured_limits`` of the pack).
    battery_limits: tuple[BatteryLimit, ...] = ()


@dataclass(frozen=True)
class PredictionJob:
    """One record: its context and, unless there is nothing to run, the forward model's input."""

    context: RecordContext
    forward: ForwardModelInput | None = None

    @property
    def vehicle(self) -> str:
        return self.context.vehicle

    @property
    def t_s(self) -> float:
        """Engine time of the state the job was made from."""
        return self.context.t_s

    @property
    def needs_run(self) -> bool:
        return self.forward is not None

    def run(self, warm: pred.WarmStart | None = None) -> ForwardRun | None:
        """The forward-model run of this job (None: nothing to run)."""
        return self.forward.run(warm) if self.forward is not None else None

    def finish(self, run: ForwardRun | None = None) -> Prediction:
        """The record from a forward-model run: this job's, or an earlier one of the same vehicle
        (``run.t_s`` says from which state: ``predicted_from_t_s``). Only the scenarios this job has
        are reported (a mission completed since has none), and one the run lacks is unknown."""
        c = self.context
        common = dict(t_s=c.t_s, vehicle=c.vehicle, power_measured_w=c.power_measured_w,
                      power_model_w=c.power_model_w, rotor_power_w=c.rotor_power_w, stale=c.stale,
                      limits_configured=c.battery_limits)
        if self.forward is None or c.battery is None:
            return checked(Prediction(converged=False, soc=math.nan, soc_sigma=math.nan, energy_remaining_wh=math.nan,
                                      time_remaining_s={}, reasons=dict(c.reasons), flags=c.flags, **common), c.limits)
        if run is None:
            raise ValueError("a job with a forward model to run needs its run to finish")
        return self._finish_with(run, common)

    def _finish_with(self, run: ForwardRun, common: dict) -> Prediction:
        c, b = self.context, self.context.battery
        reasons, flags = dict(c.reasons), list(c.flags)
        names = {sc.name for sc in self.forward.scenarios}
        for name in names - run.results.keys():
            reasons[name] = "not computed yet (in the next prediction)"
        results = {k: r for k, r in run.results.items() if k in names}
        bands: dict[str, Band] = {}
        for name in ("hover", "current", "recent", "mission"):
            if name in results:
                bands[name] = results[name].time_to_cutoff
                if not bands[name].known and results[name].reason == "max_time":
                    reasons[name] = f"beyond the prediction horizon ({pred.MAX_HORIZON_S / 3600:.0f} h)"
        ret_s = ret_wh = math.nan
        if "return" in results:
            r = results["return"]
            bands["return"] = r.after_end_s
            ret_s, ret_wh = r.after_end_s.p50, r.energy_left_at_end_wh.p50
            if r.after_end_s.p05 < 0:
                flags.append("return_at_risk" if ret_s >= 0 else "return_infeasible")
        m_end = m_left = m_after = math.nan
        if "mission" in results:
            r = results["mission"]
            m_end, m_left, m_after = r.end_s, r.energy_left_at_end_wh.p50, r.after_end_s.p50
            if m_after < 0:
                flags.append("mission_infeasible")
        energy = results["current"].energy_to_cutoff_wh.p50
        if not b.capacity_configured and not b.converged:
            energy = math.nan
            reasons["energy_remaining_wh"] = "capacity not configured and not yet estimated"
        reasons.update(_limit_notes(c.battery_limits, b))
        return checked(Prediction(
            converged=b.converged, soc=b.soc, soc_sigma=b.soc_sigma, energy_remaining_wh=energy,
            time_remaining_s=bands, return_margin_s=ret_s, return_margin_wh=ret_wh,
            mission_end_s=m_end, mission_energy_left_wh=m_left, reasons=reasons, flags=tuple(flags),
            power_model_corrected_w=b.k_p * c.power_model_w, k_p=b.k_p, capacity_ah=b.capacity_ah,
            capacity_sigma_ah=b.capacity_sigma_ah, r0_ohm=b.r0_ohm, mission_after_end_s=m_after,
            predicted_from_t_s=run.t_s, limits_bound={k: r.limit for k, r in results.items()}, **common), c.limits)


def _limit_notes(configured: tuple[BatteryLimit, ...], b: BatteryFigures) -> dict[str, str]:
    """Why a configured limit is not known as well as the record's times suggest: an SoC limit while the
    SoC has not converged, an energy reserve while the capacity is neither configured nor estimated."""
    kinds = {lim.kind for lim in configured}
    out: dict[str, str] = {}
    if "soc" in kinds and not b.converged:
        out["limits.soc"] = (f"SoC not converged (sigma {b.soc_sigma:.3f}): the time to the SoC limit is as "
                             "uncertain as the SoC")
    if "energy_wh" in kinds and not b.capacity_configured and not b.converged:
        out["limits.energy_wh"] = "capacity not configured and not yet estimated: the time to the energy reserve is uncertain"
    return out
