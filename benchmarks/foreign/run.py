"""Foreign suite: generate (cached, parallel), replay through the service and the baselines, build per-flight results.

The service (``VehicleEngine``) is given the nameplate profile of ``powersvc profile new`` and the mission
(the flight's steps, unrolled as in :func:`benchmarks.accuracy.mission_plan_of_steps`); nothing of the draws.
The autopilot baselines are configured as a careful user would: the pack's cell count and its TRUE capacity
(label x the drawn capacity factor), BAT1_V_EMPTY/BAT1_V_CHARGED on the chemistry's curve (PX4's defaults on
LiPo; coulomb counting and linear SoC too), the autopilots' defaults otherwise. Two extra PX4 rows are
misconfigured (``MISCONFIGURED``: labelled, never the headline or a target's reference): PX4's LiPo voltage
defaults on every pack, and PX4 told the label capacity (with the pack's voltages: only the capacity is off). Every baseline is asked the
service's question: ``time_to_limit_s`` of the configured limit (the nameplate's cutoff per cell, or the SoC
limit of the battery-only set), by the autopilot's own model.

Truth: flights to the cutoff end at the truth vehicle's ``cutoff_time_s`` (its loaded voltage at the nameplate's
cutoff per cell, filtered as PX4 does: sim/dynamics.py). Battery-only packs end when the TRUE state of charge
reaches the configured SoC limit (``[foreign] soc_limit``).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import multiprocessing as mp
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import accuracy as acc
from benchmarks.foreign.draws import FlightDraw
from benchmarks.foreign.truth import ForeignFlight, applied_perturbations

__all__ = [
    "QUICK_FLIGHTS", "QUICK_INITIAL_SOC", "OURS", "BASELINE_KEYS", "PREDICTORS", "LABELS", "MISCONFIGURED",
    "ForeignResult", "service_engine", "foreign_baselines", "configured_limit", "soc_limit_time_s",
    "evaluate",
    "evaluate_all", "quick_flights",
]

log = logging.getLogger(__name__)

#: Smoke path (tests, --quick): one flight to the cutoff and one battery-only pack, started nearly empty.
QUICK_FLIGHTS = ("f01_1.5kg-4s-lipo_mild", "b102_1.5kg-4s-lipo_mild")
QUICK_INITIAL_SOC = 0.3

OURS = {"ours_recent": "recent", "ours_current": "current", "ours_hover": "hover", "ours_mission": "mission"}
BASELINE_KEYS = ("px4", "px4_lipo_voltages", "px4_label_capacity", "ardupilot", "px4_coulomb", "linear_soc")
PREDICTORS = tuple(OURS) + BASELINE_KEYS
LABELS = {"ours_recent": "powersvc recent", "ours_current": "powersvc current", "ours_hover": "powersvc hover",
          "ours_mission": "powersvc mission", "px4": "PX4 (true capacity, pack's empty/charged voltages)",
          "px4_lipo_voltages": "PX4 with its LiPo voltage defaults (misconfigured on Li-ion/LiHV)",
          "px4_label_capacity": "PX4 told the label capacity (misconfigured)", "ardupilot": "ArduPilot (true capacity)",
          "px4_coulomb": "PX4-style coulomb counting", "linear_soc": "linear SoC"}
#: Rows weakened by a misconfiguration: reported, never a headline or a target's reference.
MISCONFIGURED = ("px4_lipo_voltages", "px4_label_capacity")


@dataclass
class ForeignResult:
    name: str
    set: str
    draw: FlightDraw
    end_s: float           # truth: the cutoff (full set) or the time the true SoC reached the limit (battery-only)
    takeoff_s: float
    t: np.ndarray
    true_s: np.ndarray
    pred: dict[str, np.ndarray]
    bands: dict[str, tuple[np.ndarray, np.ndarray]]
    in_window: np.ndarray
    #: Per sample: measured power and our power forecast per horizon (benchmarks.power_forecast).
    forecast: Any
    true_soc_at_end: float = math.nan
    eval_wall_s: float = 0.0
    notes: list[str] = field(default_factory=list)
    applied: dict[str, str] = field(default_factory=dict)
    error: str = ""

    @property
    def flight_frac(self) -> np.ndarray:
        """Fraction of the flight (takeoff -> end) at each scored instant."""
        return (self.t - self.takeoff_s) / (self.end_s - self.takeoff_s)


def service_engine(flight: ForeignFlight):
    """The engine the service runs for this flight: the nameplate profile. Battery-only packs are scored on the time
    to a SoC limit, so the service is configured as a pilot who lands on charge would be: that SoC limit, and the
    loaded cell-voltage limit at the pack's hard floor the truth flies on to (not a higher one that would end the
    prediction first and answer another question)."""
    from powersvc.engine import VehicleEngine

    prof = flight.nameplate()
    if flight.battery_only:
        floor = flight.draw.pack.truth_cutoff_v_per_cell
        prof = prof.replace("battery", reserve_soc=flight.draw.soc_limit,
                            cutoff_v_per_cell=floor if math.isfinite(floor) else prof.battery.cutoff_v_per_cell)
    eng = VehicleEngine(prof, vehicle=flight.name)
    if not flight.battery_only:
        eng.set_mission(acc.mission_plan_of_steps(flight.draw.steps))
    return eng, prof


def foreign_baselines(flight: ForeignFlight, nameplate_battery) -> dict[str, Any]:
    """The baselines with the pack's true capacity and cell count. The headline PX4 is configured as a careful user
    would: true capacity and cells, BAT1_V_EMPTY/BAT1_V_CHARGED moved to the chemistry's curve (identical to PX4's
    defaults on LiPo). Labelled rows beside it: PX4's LiPo voltage defaults, and PX4 told the label capacity."""
    from powersvc.estimation import baselines as bl

    true_battery = dataclasses.replace(nameplate_battery,
                                       capacity_ah=nameplate_battery.capacity_ah * flight.draw.pack.capacity_factor)
    label = (f"told the label capacity {nameplate_battery.capacity_ah:g} Ah for a pack of "
             f"{true_battery.capacity_ah:.2f} Ah")
    careful = bl.PX4Params.for_pack(true_battery, pack_voltages=True)
    careful_label = bl.PX4Params.for_pack(nameplate_battery, pack_voltages=True)
    return {"px4": bl.PX4Baseline(true_battery, params=careful),
            "px4_lipo_voltages": bl.PX4Baseline(true_battery),
            "px4_label_capacity": bl.PX4Baseline(nameplate_battery, params=careful_label, configuration_note=label),
            "ardupilot": bl.ArduPilotBaseline(true_battery),
            "px4_coulomb": bl.PX4CoulombBaseline(true_battery, params=careful),
            "linear_soc": bl.LinearSoCBaseline(true_battery, params=careful)}


def configured_limit(flight: ForeignFlight, nameplate_battery):
    """The limit the service is configured with and every predictor is asked about: the nameplate's loaded
    cell voltage, or (battery-only) the SoC limit."""
    from powersvc.core.battery_limit import BatteryLimit

    if flight.battery_only:
        return BatteryLimit("soc", flight.draw.soc_limit)
    return BatteryLimit("cell_voltage", nameplate_battery.cutoff_v_per_cell)


def soc_limit_time_s(truth_t: np.ndarray, truth_soc: np.ndarray, limit: float) -> float:
    """First time the true SoC is at or below the limit (linear between truth samples), NaN if never."""
    below = np.nonzero(truth_soc <= limit)[0]
    if len(below) == 0:
        return math.nan
    j = int(below[0])
    if j == 0:
        return float(truth_t[0])
    s0, s1 = truth_soc[j - 1], truth_soc[j]
    return float(truth_t[j - 1] + (truth_t[j] - truth_t[j - 1]) * (s0 - limit) / (s0 - s1))


def _truth_end(flight: ForeignFlight, files: acc.FlightFiles) -> tuple[float, float, float, list[str]]:
    """(end time, takeoff, true SoC at the end, notes) from the truth file."""
    from sim.truth import load_truth

    arr, meta = load_truth(files.truth)
    takeoff = float(meta.get("takeoff_time_s") or 0.0)
    notes = []
    if flight.battery_only:
        end = soc_limit_time_s(arr["t_s"], arr["battery_soc"], flight.draw.soc_limit)
        if not math.isfinite(end):
            notes.append(f"the true SoC never reached {flight.draw.soc_limit:g}: not scored")
    else:
        end = float(meta["cutoff_time_s"]) if meta.get("cutoff_time_s") is not None else math.nan
        if not math.isfinite(end):
            notes.append("no cutoff reached: flight not scored")
    soc_end = float(np.interp(end, arr["t_s"], arr["battery_soc"])) if math.isfinite(end) else math.nan
    return end, takeoff, soc_end, notes


def evaluate(flight: ForeignFlight, files: acc.FlightFiles) -> ForeignResult:
    t0 = time.perf_counter()
    end, takeoff, soc_end, notes = _truth_end(flight, files)
    eng, prof = service_engine(flight)
    baselines = foreign_baselines(flight, prof.battery)
    limit = configured_limit(flight, prof.battery)
    seq_of = None if flight.battery_only else acc._mission_seq_fn(files.legs)
    tr = acc.replay(files.tlog, eng, baselines, seq_of, answer=lambda b: b.time_to_limit_s(limit))
    # A log without a boot clock (HEARTBEAT + BATTERY_STATUS only) is timed by its tlog records: the face's fixed
    # epoch + simulation time (acc.TLOG_EPOCH_S); the truth is in simulation time.
    offset = acc.TLOG_EPOCH_S if len(tr.t) and float(np.nanmedian(tr.t)) > acc.TLOG_EPOCH_S / 2 else 0.0
    t = tr.t - offset
    pred = {k: tr.bands[sc][:, 1] for k, sc in OURS.items()}
    pred.update(tr.baselines)
    for k in PREDICTORS:
        pred.setdefault(k, np.full(len(t), np.nan))
    bands = {k: (tr.bands[sc][:, 0], tr.bands[sc][:, 2]) for k, sc in OURS.items()}
    win = (t >= takeoff + acc.SKIP_START_S) & (t <= end - acc.SKIP_END_S)
    forecast = dataclasses.replace(tr.forecast, t_s=tr.forecast.t_s - offset)
    return ForeignResult(flight.name, flight.draw.set, flight.draw, end, takeoff, t, end - t, pred, bands, win,
                         forecast, soc_end, time.perf_counter() - t0, notes + tr.notes,
                         applied_perturbations(flight.draw))


def _failed(flight: ForeignFlight, err: str) -> ForeignResult:
    from benchmarks.power_forecast import ForecastSeries

    z = np.zeros(0)
    return ForeignResult(flight.name, flight.draw.set, flight.draw, math.nan, math.nan, z, z,
                         {k: z for k in PREDICTORS}, {k: (z, z) for k in OURS}, z.astype(bool),
                         ForecastSeries(z, z, z.astype(bool), {h: z for h in acc.ENERGY_HORIZONS_S}), error=err)


def _eval_worker(args) -> ForeignResult:
    flight, files = args
    logging.basicConfig(level=logging.WARNING)
    warnings.simplefilter("ignore", RuntimeWarning)
    try:
        return evaluate(flight, files)
    except Exception as exc:  # reported per flight in the output, the other flights go on
        log.exception("evaluating %s failed", flight.name)
        return _failed(flight, f"{type(exc).__name__}: {exc}")


def evaluate_all(flights: list[ForeignFlight], files: dict[str, acc.FlightFiles], workers: int = 2,
                 gen_errors: dict[str, str] | None = None) -> list[ForeignResult]:
    jobs = [(f, files[f.name]) for f in flights if f.name in files]
    out = [_failed(f, (gen_errors or {}).get(f.name, "not generated")) for f in flights if f.name not in files]
    if jobs:
        ctx = mp.get_context("fork" if hasattr(os, "fork") else "spawn")
        with ctx.Pool(min(workers, len(jobs))) as pool:
            out += pool.map(_eval_worker, jobs)
    order = {f.name: i for i, f in enumerate(flights)}
    return sorted(out, key=lambda r: order[r.name])


def quick_flights(flights: list[ForeignFlight]) -> list[ForeignFlight]:
    """The smoke subset, started at QUICK_INITIAL_SOC."""
    return [dataclasses.replace(f, initial_soc=QUICK_INITIAL_SOC) for f in flights if f.name in QUICK_FLIGHTS]
