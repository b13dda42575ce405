"""Accuracy benchmark: remaining flight time of powersvc vs the autopilot baselines on simulated flights
flown to the battery cutoff, and on the real PX4 log.

Pipeline (one flight):

1. **Generate** (once, cached): the simulator flies the suite scenario in lockstep (as fast as possible) with the
   MAVLink face writing a ``.tlog`` and the truth recorder a ``.npz``; the scenario pilot's step log is kept so the
   benchmark can say which mission item was being flown (see *mission* below).
2. **Replay**: the SAME telemetry, read back from the tlog with :func:`powersvc.adapters.logs.open_log` (what a
   real service would see: sensor noise, 5 Hz battery, MAVLink quantisation), is fed to :class:`VehicleEngine`
   and to the three baselines of :mod:`powersvc.estimation.baselines`.
3. **Score**: once per second of vehicle time, every predictor's remaining time is compared with the truth
   ``cutoff_time_s - t``. Window: from takeoff + ``SKIP_START_S`` to cutoff - ``SKIP_END_S``, the same for every
   predictor. Error ``|pred - true| / true``.

What the service is told (its profile): the scenario's airframe with the *known* configuration (payload,
avionics load, effects) but not the environment (wind) and not the pack's ageing (capacity_factor / r0_factor);
the configured capacity is the nameplate one times ``[bench] told_capacity_factor`` (1 unless the scenario
models a misconfiguration). The baselines get the same capacity.

Mission (``[bench] mission_known = true``): the scenario's steps after the takeoff, with the repeat loop unrolled,
become the engine's :class:`MissionPlan` (hover = a hold at the previous waypoint), as if the whole flight had been
uploaded as one mission. The scenario pilot flies every goto as its own one-item mission, so the tlog's
MISSION_CURRENT is 0/1; the benchmark replaces ``mission_seq`` by the index of the step the pilot was flying at
that time (what MISSION_CURRENT would say for the uploaded mission).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import multiprocessing as mp
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parent.parent
SUITE_DIR = Path(__file__).resolve().parent / "suite"
#: ../shared/flightdata next to the repository (read-only, never copied into it).
REAL_ULOG = ROOT.parent / "shared" / "flightdata" / "px4_quadrotor_local.ulg"

#: Scoring window: skip the first 60 s after takeoff (every estimator needs load to converge; the brief's rule)
#: and the last 30 s before the cutoff (there the relative error of any estimate is dominated by 1-2 s of timing;
#: a pilot has landed by then anyway).
SKIP_START_S = 60.0
SKIP_END_S = 30.0
#: Scoring instants: one per second of vehicle time.
SCORE_PERIOD_S = 1.0
#: Horizons of the energy forecast, s (issue 14: at least as good as persistence over 10 s, better over 60 s).
ENERGY_HORIZONS_S = (10.0, 30.0, 60.0)
#: The face writes tlog records at UNIX time = this epoch + simulation time: a fixed epoch
#: (2024-01-01T00:00:00Z) keeps the cached flights byte-identical from run to run.
TLOG_EPOCH_S = 1_704_067_200.0
#: Unrolled mission length: laps are added until the plan holds this much nominal flight time (longer than any
#: suite flight), so the mission never "ends" before the cutoff.
MISSION_UNROLL_S = 4000.0
#: Quick mode: start every flight at most this charged (shorter flights for a smoke run).
QUICK_MAX_SOC = 0.3
QUICK_FLIGHTS = ("01_hover_new", "04_cruise_fast", "09_mixed_aged_half", "10_misconf_cap_high")
#: Version tag of the generator/evaluator; part of the cache key.
BENCH_VERSION = "1"
#: Files whose content determines the generated flights (the simulator, the core physics and profiles).
_CODE_GLOBS = ("sim/*.py", "powersvc/core/*.py", "powersvc/core/profiles/*.toml", "powersvc/adapters/*.py")

PREDICTORS = ("ours_current", "ours_hover", "ours_mission", "px4", "ardupilot", "linear_soc")
LABELS = {"ours_current": "powersvc current", "ours_hover": "powersvc hover", "ours_mission": "powersvc mission",
          "px4": "PX4 baseline", "ardupilot": "ArduPilot-style", "linear_soc": "linear SoC extrapolation"}


# ================================================================================================ suite
@dataclass(frozen=True)
class BenchFlight:
    name: str
    path: Path
    description: str
    tags: tuple[str, ...]
    mission_known: bool
    told_capacity_factor: float
    power_set: str            # "calibrate", "test" or "" (not used by the power-model benchmark)
    initial_soc: float | None  # override (quick mode / smoke test); None = the scenario's
    text: str

    @property
    def key(self) -> str:
        h = hashlib.sha256()
        h.update(self.text.encode())
        h.update(repr(self.initial_soc).encode())
        h.update(code_version().encode())
        return f"{self.name}-{h.hexdigest()[:16]}"

    def fly_spec(self) -> "FlySpec":
        return fly_spec_of(self)


class Flyable(Protocol):
    """What :func:`generate` flies: a name, a cache key (changes whenever the flight would) and its FlySpec."""

    name: str

    @property
    def key(self) -> str: ...

    def fly_spec(self) -> "FlySpec": ...


_CODE_VERSION: str | None = None


def code_version() -> str:
    """Hash of the code that generates a flight (cache key), plus BENCH_VERSION."""
    global _CODE_VERSION
    if _CODE_VERSION is None:
        h = hashlib.sha256(BENCH_VERSION.encode())
        for pat in _CODE_GLOBS:
            for p in sorted(ROOT.glob(pat)):
                h.update(p.name.encode())
                h.update(p.read_bytes())
        _CODE_VERSION = h.hexdigest()[:16]
    return _CODE_VERSION


def load_suite(names: list[str] | None = None, *, quick: bool = False, initial_soc: float | None = None,
               suite_dir: Path = SUITE_DIR) -> list[BenchFlight]:
    import tomllib

    out = []
    for p in sorted(Path(suite_dir).glob("*.toml")):
        name = p.stem
        if names and name not in names:
            continue
        if not names and quick and name not in QUICK_FLIGHTS:
            continue
        text = p.read_text(encoding="utf-8")
        data = tomllib.loads(text)
        b = data.get("bench", {})
        soc = initial_soc
        if soc is None and quick:
            soc = min(float(data.get("vehicle", {}).get("initial_soc", 1.0)), QUICK_MAX_SOC)
        out.append(BenchFlight(name, p, str(b.get("description", name)), tuple(b.get("tags", ())),
                               bool(b.get("mission_known", False)), float(b.get("told_capacity_factor", 1.0)),
                               str(b.get("power_set", "")), soc, text))
    if names:
        missing = set(names) - {f.name for f in out}
        if missing:
            raise ValueError(f"unknown suite flight(s): {', '.join(sorted(missing))}")
    return out


def scenario_of(flight: BenchFlight):
    from sim.scenario import load_scenario

    sc = load_scenario(flight.path)
    if flight.initial_soc is not None:
        sc = dataclasses.replace(sc, vehicle=dataclasses.replace(sc.vehicle, initial_soc=flight.initial_soc))
    return sc


# ============================================================================================ generate
@dataclass(frozen=True)
class FlightFiles:
    name: str
    tlog: Path
    truth: Path
    legs: Path
    gen_wall_s: float = math.nan
    sim_s: float = math.nan


@dataclass(frozen=True)
class FlySpec:
    """Everything one simulated flight needs: the truth profile, the mission steps, the air (sim.vehicle.Environment)
    and what the MAVLink face reports (sim.telemetry_streams.TelemetryConfig: stream rates, noise, biases)."""

    name: str
    profile: Any  # powersvc.core.profile.Profile: the truth the simulator flies
    steps: tuple[dict, ...]
    seed: int
    environment: Any  # sim.vehicle.Environment
    telemetry: Any  # sim.telemetry_streams.TelemetryConfig
    initial_soc: float | None = None
    params: dict[str, float] = field(default_factory=dict)
    #: Message types the written tlog keeps (None: all): a log reduced to what a smart battery records.
    keep_messages: tuple[str, ...] | None = None


def reduce_tlog(path: Path, keep: tuple[str, ...]) -> int:
    """Rewrite a tlog with only the records of the given message types (timestamps unchanged); returns the
    number of records kept."""
    import struct

    from pymavlink import mavutil

    src = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = bytearray()
    n = 0
    while (m := src.recv_match()) is not None:
        if m.get_type() in keep:
            out += struct.pack(">Q", int(round(m._timestamp * 1e6))) + m.get_msgbuf()
            n += 1
    src.close()
    Path(path).write_bytes(bytes(out))
    return n


def fly_spec_of(flight: BenchFlight) -> FlySpec:
    """The suite scenario as a FlySpec (its [vehicle] table through sim.scenario.build_profile)."""
    from sim.scenario import build_profile, environment_of, telemetry_of

    sc = scenario_of(flight)
    cfg = sc.vehicle
    profile = build_profile(cfg)
    return FlySpec(flight.name, profile, sc.steps, cfg.seed, environment_of(cfg), telemetry_of(cfg, profile),
                   cfg.initial_soc, dict(cfg.params))


def fly(spec: FlySpec, out_dir: Path) -> FlightFiles:
    """Fly one spec in lockstep, write tlog, truth and the pilot's step log."""
    from sim.cli import SCENARIO_MAX_S
    from sim.mavlink_face import MavlinkFace, TlogOutput
    from sim.runner import Pacing, Runner
    from sim.scenario import ScenarioPilot
    from sim.truth import TruthRecorder
    from sim.vehicle import SimVehicle

    v = SimVehicle(spec.profile, sysid=1, seed=spec.seed, environment=spec.environment, initial_soc=spec.initial_soc,
                   params=spec.params)
    out_dir.mkdir(parents=True, exist_ok=True)
    tlog = out_dir / "flight.tlog"
    holder: list[Runner] = []
    face = MavlinkFace(v, [], sysid=1, telemetry=spec.telemetry, tlog=TlogOutput(str(tlog), TLOG_EPOCH_S),
                       rng=np.random.default_rng(spec.seed + 1000), clock=lambda: holder[0].t_s)
    truth = TruthRecorder(v)
    pilot = ScenarioPilot(v, spec.steps, name=spec.name)
    runner = Runner([v], [face], pacing=Pacing("lockstep"), pilots=[pilot], truths=[truth],
                    duration_s=SCENARIO_MAX_S)
    holder.append(runner)
    t0 = time.perf_counter()
    try:
        runner.run()
    finally:
        face.close()
        truth.record()
    wall = time.perf_counter() - t0
    if spec.keep_messages is not None:
        reduce_tlog(tlog, spec.keep_messages)
    truth_path = truth.save(out_dir / "truth.npz")
    legs = out_dir / "legs.json"
    legs.write_text(json.dumps({"leg_log": pilot.leg_log, "log": pilot.log, "gen_wall_s": wall, "sim_s": runner.t_s}))
    if v.cutoff_time_s is None:
        log.warning("%s: the flight ended without reaching the cutoff", spec.name)
    return FlightFiles(spec.name, tlog, truth_path, legs, wall, runner.t_s)


def _files_in(d: Path, name: str) -> FlightFiles | None:
    tl, tr, lg = d / "flight.tlog", d / "truth.npz", d / "legs.json"
    if tl.is_file() and tr.is_file() and lg.is_file():
        meta = json.loads(lg.read_text())
        return FlightFiles(name, tl, tr, lg, meta.get("gen_wall_s", math.nan), meta.get("sim_s", math.nan))
    return None


def _gen_worker(args) -> tuple[str, FlightFiles | None, str]:
    flight, cache_dir = args
    logging.basicConfig(level=logging.WARNING)
    warnings.simplefilter("ignore", RuntimeWarning)
    d = Path(cache_dir) / flight.key
    try:
        return flight.name, fly(flight.fly_spec(), d), ""
    except Exception as exc:  # reported in the benchmark output, the other flights go on
        log.exception("generating %s failed", flight.name)
        return flight.name, None, f"{type(exc).__name__}: {exc}"


def generate(flights: list[Flyable], cache_dir: Path, workers: int = 2) -> tuple[dict[str, FlightFiles], dict]:
    """Generated files per flight (cached by scenario + code hash); info: which were cached, errors, wall."""
    cache_dir = Path(cache_dir)
    have: dict[str, FlightFiles] = {}
    todo = []
    for f in flights:
        ff = _files_in(cache_dir / f.key, f.name)
        if ff is not None:
            have[f.name] = ff
        else:
            todo.append(f)
    info = {"cached": sorted(have), "generated": [], "errors": {}, "wall_s": 0.0}
    t0 = time.perf_counter()
    if todo:
        log.info("generating %d flight(s) with %d worker(s)", len(todo), workers)
        ctx = mp.get_context("fork" if hasattr(os, "fork") else "spawn")
        with ctx.Pool(min(workers, len(todo))) as pool:
            for name, ff, err in pool.imap_unordered(_gen_worker, [(f, str(cache_dir)) for f in todo]):
                if ff is None:
                    info["errors"][name] = err
                else:
                    have[name] = ff
                    info["generated"].append(name)
                    log.info("generated %s: %.0f s simulated in %.1f s wall", name, ff.sim_s, ff.gen_wall_s)
    info["wall_s"] = time.perf_counter() - t0
    return have, info


# ============================================================================================ service side
def service_profile(flight: BenchFlight):
    """The profile the service and baselines are told (module docstring)."""
    from sim.scenario import build_profile
    from sim.vehicle_truth import PackTruth, PowerTrainTruth

    cfg = scenario_of(flight).vehicle
    known = dataclasses.replace(cfg, wind_ned_m_s=(0.0, 0.0, 0.0), turbulence=0.0, capacity_factor=1.0, r0_factor=1.0,
                                pack=PackTruth(), power_train=PowerTrainTruth())
    prof = build_profile(known)
    if flight.told_capacity_factor != 1.0:
        b = prof.battery
        prof = prof.replace("battery", capacity_ah=b.capacity_ah * flight.told_capacity_factor,
                            reserve_ah=b.reserve_ah * flight.told_capacity_factor)
    return prof


def mission_plan(flight: BenchFlight):
    """The scenario's steps as the engine's MissionPlan (see :func:`mission_plan_of_steps`)."""
    return mission_plan_of_steps(scenario_of(flight).steps)


def mission_plan_of_steps(steps: tuple[dict, ...]):
    """MissionPlan of scenario steps: the repeat loop unrolled to MISSION_UNROLL_S, hovers as holds."""
    from powersvc.prediction.predictor import MissionPlan, Waypoint

    wps: list[Waypoint] = []
    pos = (0.0, 0.0, 0.0)
    est_s = 0.0

    def add(st):
        nonlocal pos, est_s
        (kind, a), = st.items()
        if kind == "takeoff":
            pos = (pos[0], pos[1], -a["alt_m"])
            return False
        if kind == "goto":
            new = (a["north_m"], a["east_m"], -a["alt_m"])
            spd = a["speed_m_s"]
            d = math.dist(pos, new)
            est_s += d / (spd if math.isfinite(spd) else 5.0) + 5.0
            wps.append(Waypoint(new, spd))
            pos = new
            return True
        if kind in ("hover", "wait"):
            wps.append(Waypoint(pos, math.nan, a["s"]))
            est_s += a["s"]
            return True
        return False  # land / rtl: the flight ends at the cutoff, not in the plan

    for st in steps:
        (kind, a), = st.items()
        if kind == "repeat":
            laps = 0
            while est_s < MISSION_UNROLL_S and (a["count"] is None or laps < a["count"]):
                before = est_s
                for inner in a["steps"]:
                    add(inner)
                laps += 1
                if est_s <= before:
                    break
        else:
            add(st)
    return MissionPlan(tuple(wps), land_at_end=False)


def _mission_seq_fn(legs_json: Path):
    """t -> index of the plan item being flown (pilot step log; the takeoff step maps to item 0)."""
    d = json.loads(legs_json.read_text())
    starts = np.array([row[0] for row in d["leg_log"]], dtype=float)
    if len(starts) == 0:
        return lambda t: -1

    def seq(t: float) -> int:
        j = int(np.searchsorted(starts, t, side="right")) - 1
        return max(j - 1, 0)  # leg_log[0] is the takeoff
    return seq


# ============================================================================================ evaluate
@dataclass
class FlightResult:
    name: str
    description: str
    tags: tuple[str, ...]
    cutoff_s: float
    takeoff_s: float
    t: np.ndarray
    true_s: np.ndarray
    pred: dict[str, np.ndarray]
    band_current: tuple[np.ndarray, np.ndarray]
    band_hover: tuple[np.ndarray, np.ndarray]
    band_mission: tuple[np.ndarray, np.ndarray]
    in_window: np.ndarray
    eval_wall_s: float
    n_samples: int
    n_messages: int
    notes: list[str] = field(default_factory=list)
    error: str = ""


#: Scenarios of time_remaining_s the replay records (a scenario the engine does not emit stays NaN).
SCENARIOS = ("current", "hover", "mission", "recent")


@dataclass
class ReplayTrace:
    """What a replay of one log through the engine and the baselines gives, once per SCORE_PERIOD_S."""

    t: np.ndarray
    #: scenario -> (n, 3) array of p05, p50, p95 (NaN where the engine gave none).
    bands: dict[str, np.ndarray]
    #: baseline name -> its time_remaining_s (or what ``answer`` asked of it).
    baselines: dict[str, np.ndarray]
    #: Per sample: measured V*I and the engine's power forecast per horizon (energy scoring).
    forecast: Any  # benchmarks.power_forecast.ForecastSeries
    n_samples: int
    n_messages: int
    notes: list[str] = field(default_factory=list)


def _band_row(p) -> list[float]:
    row = []
    for k in SCENARIOS:
        b = p.time_remaining_s.get(k)
        row += [b.p05, b.p50, b.p95] if b is not None else [math.nan] * 3
    return row


def replay(tlog: Path, engine, baselines: dict[str, Any], seq_of=None, answer=None) -> ReplayTrace:
    """Feed every sample of the log to the engine and the baselines; record once per SCORE_PERIOD_S.

    ``seq_of`` maps t -> mission item (see :func:`_mission_seq_fn`); ``answer(baseline)`` is what is asked of
    each baseline (default its ``time_remaining_s()``)."""
    from powersvc.adapters.logs import open_log

    ask = answer or (lambda b: b.time_remaining_s())
    src = open_log(tlog)
    rows: list[list[float]] = []
    samples: list[tuple[float, ...]] = []
    n = 0
    next_t = -math.inf
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        for s in src:
            n += 1
            if seq_of is not None:
                s = dataclasses.replace(s, mission_seq=seq_of(s.t_s))
            engine.update(s)
            for b in baselines.values():
                b.update(s)
            samples.append((s.t_s, s.voltage_v * s.current_a, float(s.in_air is True),
                            *(engine.power_forecast_w(h) for h in ENERGY_HORIZONS_S)))
            if s.t_s >= next_t:
                next_t = s.t_s + SCORE_PERIOD_S
                p = engine.prediction()
                rows.append([s.t_s, *_band_row(p), *(ask(b) for b in baselines.values())])
        n_warn = sum(1 for w in caught if issubclass(w.category, RuntimeWarning))
    notes = []
    if n_warn:
        notes.append(f"{n_warn} numpy RuntimeWarnings (overflow/invalid) during replay, from: "
                     + ", ".join(sorted({os.path.basename(w.filename) for w in caught})))
    k = 1 + 3 * len(SCENARIOS)
    a = np.array(rows, dtype=float).reshape(-1, k + len(baselines))
    return ReplayTrace(a[:, 0], {sc: a[:, 1 + 3 * i:4 + 3 * i] for i, sc in enumerate(SCENARIOS)},
                       {name: a[:, k + j] for j, name in enumerate(baselines)}, _forecast_series(samples), n,
                       src.n_messages, notes)


def _forecast_series(samples: list[tuple[float, ...]]):
    """Rows (t, V*I, in air, forecast per ENERGY_HORIZONS_S) -> a ForecastSeries."""
    from benchmarks.power_forecast import ForecastSeries

    st = np.array(samples, dtype=float).reshape(-1, 3 + len(ENERGY_HORIZONS_S))
    return ForecastSeries(st[:, 0], st[:, 1], st[:, 2] > 0, {h: st[:, 3 + i] for i, h in enumerate(ENERGY_HORIZONS_S)})


def evaluate(flight: BenchFlight, files: FlightFiles) -> FlightResult:
    from powersvc.engine import VehicleEngine
    from powersvc.estimation.baselines import ArduPilotBaseline, LinearSoCBaseline, PX4Baseline
    from sim.truth import load_truth

    t_start = time.perf_counter()
    _arr, meta = load_truth(files.truth)
    cutoff = meta.get("cutoff_time_s")
    takeoff = meta.get("takeoff_time_s") or 0.0
    prof = service_profile(flight)
    eng = VehicleEngine(prof, vehicle=flight.name)
    plan = mission_plan(flight) if flight.mission_known else None
    if plan is not None:
        eng.set_mission(plan)
    baselines = {"px4": PX4Baseline(prof.battery), "ardupilot": ArduPilotBaseline(prof.battery),
                 "linear_soc": LinearSoCBaseline(prof.battery)}
    tr = replay(files.tlog, eng, baselines, _mission_seq_fn(files.legs) if plan is not None else None)
    notes = list(tr.notes)
    t = tr.t
    if cutoff is None:
        notes.append("no cutoff reached: flight not scored")
        cutoff = math.nan
    true_s = cutoff - t
    win = (t >= takeoff + SKIP_START_S) & (t <= cutoff - SKIP_END_S)
    cur, hov, mis = tr.bands["current"], tr.bands["hover"], tr.bands["mission"]
    pred = {"ours_current": cur[:, 1], "ours_hover": hov[:, 1], "ours_mission": mis[:, 1], **tr.baselines}
    if plan is None:
        pred["ours_mission"] = np.full(len(t), np.nan)
    return FlightResult(flight.name, flight.description, flight.tags, float(cutoff), float(takeoff), t, true_s, pred,
                        (cur[:, 0], cur[:, 2]), (hov[:, 0], hov[:, 2]), (mis[:, 0], mis[:, 2]), win,
                        time.perf_counter() - t_start, tr.n_samples, tr.n_messages, notes)


def _eval_worker(args):
    flight, files = args
    logging.basicConfig(level=logging.WARNING)
    try:
        return evaluate(flight, files)
    except Exception as exc:  # reported per flight in the output
        log.exception("evaluating %s failed", flight.name)
        return FlightResult(flight.name, flight.description, flight.tags, math.nan, math.nan, np.zeros(0),
                            np.zeros(0), {k: np.zeros(0) for k in PREDICTORS}, (np.zeros(0),) * 2, (np.zeros(0),) * 2,
                            (np.zeros(0),) * 2, np.zeros(0, bool), 0.0, 0, 0, [], f"{type(exc).__name__}: {exc}")


def evaluate_all(flights: list[BenchFlight], files: dict[str, FlightFiles], workers: int = 2) -> list[FlightResult]:
    jobs = [(f, files[f.name]) for f in flights if f.name in files]
    if not jobs:
        return []
    ctx = mp.get_context("fork" if hasattr(os, "fork") else "spawn")
    with ctx.Pool(min(workers, len(jobs))) as pool:
        out = pool.map(_eval_worker, jobs)
    return out


# ============================================================================================ metrics
def rel_errors(res: FlightResult, key: str) -> np.ndarray:
    """|pred - true| / true at the scored instants where the predictor has an estimate."""
    p = res.pred[key]
    m = res.in_window & np.isfinite(p) & (res.true_s > 0)
    return np.abs(p[m] - res.true_s[m]) / res.true_s[m]


def availability(res: FlightResult, key: str) -> float:
    n = int(res.in_window.sum())
    return float(np.isfinite(res.pred[key][res.in_window]).sum() / n) if n else math.nan


def coverage(res: FlightResult, band: tuple[np.ndarray, np.ndarray]) -> float:
    lo, hi = band
    m = res.in_window & np.isfinite(lo) & np.isfinite(hi)
    if not m.any():
        return math.nan
    tr = res.true_s[m]
    return float(np.mean((tr >= lo[m]) & (tr <= hi[m])))


def _stats(e: np.ndarray) -> tuple[float, float]:
    return (float(np.median(e)), float(np.percentile(e, 95))) if len(e) else (math.nan, math.nan)


def applicable(res: FlightResult, key: str) -> bool:
    if key == "ours_hover":
        return "hover" in res.tags
    if key == "ours_mission":
        return bool(np.isfinite(res.pred[key]).any())
    return True


def summarize(results: list[FlightResult]) -> dict[str, Any]:
    per_flight = []
    pooled: dict[str, list[np.ndarray]] = {k: [] for k in PREDICTORS}
    for r in results:
        if r.error or not math.isfinite(r.cutoff_s):
            per_flight.append({"name": r.name, "error": r.error or "; ".join(r.notes)})
            continue
        row = {"name": r.name, "description": r.description, "tags": list(r.tags), "cutoff_s": r.cutoff_s,
               "scored_instants": int(r.in_window.sum()), "eval_wall_s": r.eval_wall_s, "notes": r.notes,
               "coverage_current": coverage(r, r.band_current),
               "coverage_hover": coverage(r, r.band_hover) if "hover" in r.tags else math.nan,
               "coverage_mission": coverage(r, r.band_mission), "pred": {}}
        for k in PREDICTORS:
            if not applicable(r, k):
                continue
            e = rel_errors(r, k)
            med, p95 = _stats(e)
            row["pred"][k] = {"median": med, "p95": p95, "availability": availability(r, k)}
            pooled[k].append(e)
        per_flight.append(row)
    overall = {}
    for k, es in pooled.items():
        e = np.concatenate(es) if es else np.zeros(0)
        med, p95 = _stats(e)
        overall[k] = {"median": med, "p95": p95, "n": int(len(e)), "flights": len(es)}
    ours = overall["ours_current"]["median"]
    for k in ("px4", "ardupilot", "linear_soc"):
        overall[k]["ratio_to_ours"] = overall[k]["median"] / ours if ours > 0 else math.nan
        overall[k]["ratio_p95_to_ours"] = overall[k]["p95"] / overall["ours_current"]["p95"] \
            if overall["ours_current"]["p95"] > 0 else math.nan
    cov = [c for r in per_flight for c in [r.get("coverage_current", math.nan)] if math.isfinite(c)]
    # pooled band coverage
    hits = tot = 0
    for r in results:
        if r.error or not math.isfinite(r.cutoff_s):
            continue
        lo, hi = r.band_current
        m = r.in_window & np.isfinite(lo) & np.isfinite(hi)
        hits += int(((r.true_s[m] >= lo[m]) & (r.true_s[m] <= hi[m])).sum())
        tot += int(m.sum())
    return {"per_flight": per_flight, "overall": overall,
            "coverage_current_pooled": hits / tot if tot else math.nan,
            "coverage_current_flights": cov}


# ============================================================================================ real log
def real_log(cache_dir: Path) -> dict[str, Any]:
    """The real PX4 ULog: PX4's logged time_remaining_s beside ours; energy forecast error over 10 s / 30 s."""
    import subprocess
    import sys

    from powersvc.adapters.logs import open_log
    from powersvc.core.profile import load_profile
    from powersvc.engine import VehicleEngine

    out: dict[str, Any] = {"path": "../shared/flightdata/" + REAL_ULOG.name}  # as docs name it: relative to the repository
    if not REAL_ULOG.is_file():
        out["error"] = "log not found"
        return out
    # Vehicle assumptions (the log has BAT1_N_CELLS 8 and a hover draw of ~580 W at 29 V): 8S, ~5.5 kg, 15" props.
    # Momentum theory: (m g)^1.5 / sqrt(2 rho A) / FoM with A = 4 pi 0.19^2, FoM 0.65 gives ~580 W at 5.5 kg.
    args = dict(mass_kg=5.5, rotors=4, rotor_radius_m=0.19, arm_m=0.35, cells=8, capacity_ah=10.0)
    out["profile_args"] = args
    cmd = [sys.executable, "-m", "powersvc", "profile", "new", "--name", "px4-8s-assumed"] + \
        [x for k, v in args.items() for x in (f"--{k.replace('_', '-')}", str(v))]
    out["profile_command"] = "powersvc profile new --name px4-8s-assumed " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in args.items())
    prof_path = Path(cache_dir) / "px4-8s-assumed.toml"
    prof_path.parent.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    if r.returncode != 0:
        out["error"] = f"powersvc profile new failed: {r.stderr.strip()[:300]}"
        return out
    prof_path.write_text(r.stdout)
    prof = load_profile(str(prof_path))
    src = open_log(REAL_ULOG)
    samples = list(src)
    out["samples"] = len(samples)
    out["capabilities_lacks"] = dict(src.capabilities.lacks)
    # BAT1_CAPACITY is -1 in this log: the capacity is not configured; ours estimates it (capacity_configured=False).
    eng = VehicleEngine(prof, vehicle="px4-log", capacity_configured=False)
    rows = []
    forecasts: list[tuple[float, ...]] = []
    for s in samples:
        eng.update(s)
        p = eng.prediction()
        cur = p.time_remaining_s.get("current")
        forecasts.append((s.t_s, s.voltage_v * s.current_a, float(s.in_air is True),
                          *(eng.power_forecast_w(h) for h in ENERGY_HORIZONS_S)))
        rows.append((s.t_s, s.voltage_v * s.current_a, s.autopilot_time_remaining_s,
                     cur.p50 if cur is not None else math.nan,
                     1.0 if (s.in_air is True) else 0.0, float(p.converged)))
    a = np.array(rows, dtype=float)
    t, pw, px4_tr, ours_tr, in_air, conv = a.T
    out["px4_time_remaining_finite"] = int(np.isfinite(px4_tr).sum())
    out["px4_time_remaining_note"] = ("NaN throughout: PX4 reports no time_remaining_s when BAT1_CAPACITY is not "
                                      "configured (-1 in this log)") if not np.isfinite(px4_tr).any() else ""
    air = in_air > 0
    out["in_air_s"] = float(np.sum(np.diff(t)[air[:-1]])) if len(t) > 1 else 0.0
    tr_air = ours_tr[air & np.isfinite(ours_tr)]
    out["ours_time_remaining_s"] = {
        "first_in_air": float(tr_air[0]) if len(tr_air) else math.nan,
        "median_in_air": float(np.median(tr_air)) if len(tr_air) else math.nan,
        "last_in_air": float(tr_air[-1]) if len(tr_air) else math.nan,
        "converged_fraction_in_air": float(np.mean(conv[air])) if air.any() else math.nan,
    }
    out["ours_capacity_estimate_ah"] = float(eng.ekf.capacity_ah)
    out["ours_k_p_final"] = float(eng.ekf.k_p)
    # Energy forecast: engine.power_forecast_w(H) x H and persistence x H vs the log's V*I integral.
    from benchmarks.power_forecast import score_forecasts

    horizons = {f"{sc.horizon_s:.0f}": dataclasses.asdict(sc) for sc in score_forecasts(_forecast_series(forecasts))}
    out["energy_forecast"] = horizons
    out["series"] = {"t": t.tolist(), "ours": ours_tr.tolist(), "px4": px4_tr.tolist()}
    return out


__all__ = [
    "ROOT", "SUITE_DIR", "REAL_ULOG", "SKIP_START_S", "SKIP_END_S", "SCORE_PERIOD_S", "TLOG_EPOCH_S",
    "MISSION_UNROLL_S", "QUICK_MAX_SOC", "QUICK_FLIGHTS", "BENCH_VERSION", "PREDICTORS", "LABELS", "BenchFlight", "Flyable",
    "code_version", "load_suite", "scenario_of", "FlightFiles", "FlySpec", "reduce_tlog", "fly_spec_of", "fly", "generate", "service_profile", "mission_plan", "mission_plan_of_steps",
    "FlightResult", "SCENARIOS", "ReplayTrace", "replay", "evaluate", "evaluate_all", "rel_errors", "availability", "coverage", "applicable", "summarize",
    "ENERGY_HORIZONS_S", "real_log"
]
