"""The log replay: a flight log through one engine per vehicle, faster than real time.

``replay_log(path, profile, ...)`` reads the log (``open_log``), feeds each vehicle's samples to its
``VehicleEngine`` in blocks and makes a record every ``1/rate_hz`` s of log time; the records go to
``outputs`` (e.g. ``JsonlWriter``, the ``--out`` file) and Zenoh. ``jobs`` > 1: the forward model of
the records runs in worker processes (``replay_workers``), records in the same order with the same
content. Returns a ``ReplaySummary`` (the log's own energy, the final records, what was refused).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

import numpy as np

from powersvc.adapters import logs as log_files
from powersvc.adapters.logs import LogSource
from powersvc.config import LimitOverrides
from powersvc.core import units
from powersvc.core.profile import Profile
from powersvc.engine import EngineConfig, VehicleEngine
from powersvc.outputs import Publisher, RecordOutput
from powersvc.prediction import predictor as pred
from powersvc.prediction.record import Prediction
from powersvc.replay_workers import PredictionWorkerError, PredictionWorkers
from powersvc.samples import TelemetrySample
from powersvc.vehicle_state import VehicleState

__all__ = [
    "AUTO_JOBS_MIN_LOG_S", "DRAIN_EVERY_JOBS", "ENERGY_MAX_GAP_S", "ESC_FIELDS", "JsonlWriter", "MAX_JOBS_IN_FLIGHT",
    "MAX_LISTED_ERRORS", "PredictionWorkerError", "REPLAY_UNREAD_FIELDS", "ReplayOptions", "ReplaySummary",
    "SampleObserver", "energy_integral_wh", "replay_log",
]

#: Largest gap between two samples the replay energy integral bridges (s); longer gaps are reported.
ENERGY_MAX_GAP_S = 2.0

#: Read errors listed one by one in the replay summary (the rest are counted).
MAX_LISTED_ERRORS = 5
#: Sample fields the replay's engine and prediction records never read: a .tlog replay leaves the
#: messages that carry only these undecoded (IMU specific force, servo outputs, airspeed).
REPLAY_UNREAD_FIELDS = frozenset({"accel_frd_m_s2", "motor_outputs", "airspeed_m_s"})
ESC_FIELDS = frozenset({"esc_rpm", "esc_voltage_v", "esc_current_a"})
#: Automatic --jobs: a worker process for logs at least this long (on 2+ cores). Starting it costs
#: ~1 s (the server imports numpy, scipy, filterpy); a 10 min log has 1200 records (~2.4 s of
#: forward model at ~2 ms each), so from there the worker gains more than it costs.
AUTO_JOBS_MIN_LOG_S = 600.0
#: Records waiting for their worker in a parallel replay (memory bound: ~2 KB each). While the
#: workers start (~1 s: the server imports numpy, scipy, filterpy) the reader goes on and queues.
MAX_JOBS_IN_FLIGHT = 4096
#: Finished records are collected when this many are waiting (a pipe poll per record would cost
#: ~0.1 ms each; the order and content do not depend on it).
DRAIN_EVERY_JOBS = 8


class JsonlWriter:
    """Prediction records, one JSON object per line (the replay ``--out`` file)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._f = open(self.path, "w", encoding="utf-8")
        self.n_written = 0

    def publish(self, prediction: Prediction) -> None:
        self._f.write(json.dumps(prediction.to_json(), separators=(",", ":"), allow_nan=False) + "\n")
        self.n_written += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


@runtime_checkable
class SampleObserver(Protocol):
    """Sees every sample of the log in file order, before the engine does (e.g. the ``--report``
    collector: the log's own armed/landed state and V*I)."""

    def observe(self, sample: TelemetrySample) -> None:
        """One sample of the log."""


@dataclass
class ReplaySummary:
    path: str
    fmt: str
    n_samples: int = 0
    n_predictions: int = 0
    vehicles: list[str] = field(default_factory=list)
    duration_s: float = math.nan
    #: Energy drawn according to the log's own voltage x current (trapezoid), Wh; NaN when unusable.
    energy_used_wh: float = math.nan
    energy_note: str = ""
    #: The autopilot's own charge counter at the end, Ah (NaN if the log has none).
    consumed_ah_log: float = math.nan
    final: dict[str, Any] = field(default_factory=dict)    # vehicle -> last prediction record
    lacks: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    n_errors: int = 0
    #: The first read errors (where reading skipped or stopped, and why), at most MAX_LISTED_ERRORS.
    errors: list[str] = field(default_factory=list)
    #: Bytes the reader skipped to resynchronise past corruption.
    skipped_bytes: int = 0
    #: Values and rows refused by the reader's range and time checks, by reason.
    dropped: dict[str, int] = field(default_factory=dict)
    wall_s: float = math.nan
    #: Processes used: 1, or 1 + the prediction workers (``--jobs``).
    jobs: int = 1

    @property
    def usable(self) -> bool:
        return self.n_samples > 0 and self.n_predictions > 0

    def lines(self) -> list[str]:
        def f(x, fmt="{:.1f}"):
            return "unknown" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)

        out = [f"log: {self.path} ({self.fmt}), {self.n_samples} samples, {self.n_errors} read errors",
               f"duration: {f(self.duration_s)} s (replayed in {f(self.wall_s)} s wall, {self.jobs} process"
               f"{'es' if self.jobs > 1 else ''})",
               f"energy used (log V*I): {f(self.energy_used_wh, '{:.2f}')} Wh"
               + (f"  [{self.energy_note}]" if self.energy_note else "")]
        if math.isfinite(self.consumed_ah_log):
            out.append(f"charge used (autopilot counter): {self.consumed_ah_log * 1000.0:.0f} mAh")
        out.append(f"predictions: {self.n_predictions}")
        for veh, rec in self.final.items():
            tr = rec.get("time_remaining_s", {})

            def band(k):
                b = tr.get(k, {})
                return f"{f(b.get('p50'), '{:.0f}')} s [{f(b.get('p05'), '{:.0f}')}, {f(b.get('p95'), '{:.0f}')}]"

            out.append(f"final {veh}: t={f(rec.get('t_s'))} s soc={f(rec.get('soc'), '{:.3f}')} "
                       f"hover {band('hover')} current {band('current')} recent {band('recent')} mission {band('mission')}"
                       f"{' flags: ' + ', '.join(rec.get('flags', [])) if rec.get('flags') else ''}")
        if self.lacks:
            out.append("the log lacked:")
            out += [f"  {k}: {v}" for k, v in sorted(self.lacks.items())]
        out += [f"note: {n}" for n in self.notes]
        if self.skipped_bytes:
            out.append(f"skipped {self.skipped_bytes} bad bytes (resynchronised past corruption)")
        if self.dropped:
            out.append("dropped by the range and time checks: "
                       + ", ".join(f"{k} x{v}" for k, v in sorted(self.dropped.items())))
        out += [f"read error: {e}" for e in self.errors]
        if self.n_errors > len(self.errors):
            out.append(f"read error: ... {self.n_errors - len(self.errors)} more")
        return out

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["usable"] = self.usable
        from powersvc.adapters.zenoh_out import to_jsonable

        return to_jsonable(d)


def energy_integral_wh(t_s: np.ndarray, power_w: np.ndarray, *, max_gap_s: float = ENERGY_MAX_GAP_S
                       ) -> tuple[float, float]:
    """Trapezoid integral of power over time, Wh, over finite samples; gaps > max_gap_s are not bridged.

    Returns (energy_wh, seconds of gaps skipped)."""
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(power_w, dtype=float)
    ok = np.isfinite(t) & np.isfinite(p)
    t, p = t[ok], p[ok]
    if t.size < 2:
        return math.nan, 0.0
    order = np.argsort(t, kind="stable")
    t, p = t[order], p[order]
    dt = np.diff(t)
    bridge = dt <= max_gap_s
    e_j = float(np.sum(0.5 * (p[1:] + p[:-1]) * dt * bridge))
    return float(units.j_to_wh(e_j)), float(np.sum(dt[~bridge]))


@dataclass(frozen=True)
class ReplayOptions:
    """How a log is replayed (the ``powersvc replay`` flags; docs/service.md "Replay").

    ``speed`` None = as fast as possible, N = N x real time (``sleep`` waits for the log's time).
    ``jobs`` > 1 (as fast as possible only): the battery forward model of the records runs in
    ``jobs - 1`` worker processes while this one reads the log and updates the engines; records
    come out in the same order with the same content. ``jobs=None``: automatic, 2 for a log of at
    least ``AUTO_JOBS_MIN_LOG_S`` on a machine with 2 or more cores, else 1 (starting a worker costs
    ~1 s); if the worker cannot start or dies, the records are computed here (with a warning). The
    workers import the caller's ``__main__`` module (multiprocessing's rule): a script calling
    ``replay_log`` with ``jobs`` != 1 needs the ``if __name__ == "__main__":`` guard; the ``powersvc``
    command has it.
    """

    rate_hz: float = 2.0
    speed: float | None = None
    capacity_configured: bool = True
    plan: pred.MissionPlan | None = None
    progress: bool = False
    jobs: int | None = 1
    sleep: Callable[[float], None] = time.sleep
    #: The limits the remaining time runs to, over the profile's (``--cutoff-v-per-cell``,
    #: ``--reserve-soc``, ``--reserve-wh``, ``--reserve-ah``; docs/service.md "Limits").
    limits: LimitOverrides = LimitOverrides()


def replay_log(path: str | Path, profile: Profile, options: ReplayOptions = ReplayOptions(), *,
               outputs: Sequence[RecordOutput] = (), zenoh_output: Publisher | None = None,
               observers: Sequence[SampleObserver] = ()) -> ReplaySummary:
    """Replay a log through one engine per vehicle; predictions at ``options.rate_hz`` of log time.

    ``outputs``: objects with ``publish(prediction)`` (e.g. JsonlWriter); ``zenoh_output``: a
    ``ZenohOutput`` (records, power and state per vehicle); ``observers``: see every sample
    (``SampleObserver``). Raises ``LogError`` when the file cannot be read at all,
    ``PredictionWorkerError`` when a worker fails (``options.jobs`` > 1).
    """
    return _LogReplay(path, profile, options, outputs=outputs, zenoh_output=zenoh_output,
                      observers=observers).run()


@dataclass
class _Pacing:
    """Replay at ``speed`` x real time: each sample waits until its log time is due on the wall clock."""

    speed: float
    wall0_s: float
    sleep: Callable[[float], None]
    t_first_s: float = math.nan

    def restart(self, t_s: float) -> None:
        """A new clock segment: paced on from now (a forged far-future time must not hold the replay)."""
        if math.isfinite(self.t_first_s):
            self.t_first_s = t_s - (time.monotonic() - self.wall0_s) * self.speed

    def wait_until(self, t_s: float) -> None:
        if not math.isfinite(self.t_first_s):
            # paced from the first timed sample (opening the log and the Zenoh session took time already)
            self.t_first_s, self.wall0_s = t_s, time.monotonic()
        ahead = self.wall0_s + (t_s - self.t_first_s) / self.speed - time.monotonic()
        if ahead > 0:
            self.sleep(ahead)


@dataclass
class _LogEnergy:
    """What the log itself says about the energy used: V*I samples and the autopilot's charge counter."""

    t_s: list[float] = field(default_factory=list)
    power_w: list[float] = field(default_factory=list)
    consumed_ah: float = math.nan

    def add(self, s: TelemetrySample) -> None:
        if math.isfinite(s.voltage_v) and math.isfinite(s.current_a) and math.isfinite(s.t_s):
            self.t_s.append(s.t_s)
            self.power_w.append(s.voltage_v * s.current_a)
        if math.isfinite(s.consumed_ah):
            self.consumed_ah = s.consumed_ah

    def summarise(self, summary: ReplaySummary, lacks: dict[str, str]) -> None:
        summary.consumed_ah_log = self.consumed_ah
        if "current_a" in lacks:
            summary.energy_note = f"current unusable: {lacks['current_a']}"
        elif "voltage_v" in lacks:
            summary.energy_note = f"voltage unusable: {lacks['voltage_v']}"
        else:
            e_wh, gaps = energy_integral_wh(np.array(self.t_s), np.array(self.power_w))
            summary.energy_used_wh = e_wh
            if not math.isfinite(e_wh):
                summary.energy_note = "fewer than two samples with both voltage and current"
            elif gaps > 0:
                summary.energy_note = f"{gaps:.1f} s of gaps > {ENERGY_MAX_GAP_S:g} s without V*I not integrated"


class _RecordQueue:
    """The records in file order: computed here at once, or (with workers) as jobs whose oldest is
    finished and emitted first."""

    def __init__(self, pool: PredictionWorkers | None, emit: Callable[[VehicleState, Prediction, Any], None]) -> None:
        self.pool = pool
        self._emit = emit
        self._inflight: deque = deque()  # (vehicle, job, extras, worker index or None: finished here)

    def put(self, v: VehicleState, extras: Any) -> None:
        """The vehicle's record at its engine's current state (``extras``: its power and state records)."""
        if self.pool is None:
            # Computed at its instant (refresh): the engine's own rate limit counts engine time,
            # which jitters against the due instants and would repeat the previous record.
            v.engine.refresh()
            self._emit(v, v.engine.prediction(), extras)
            return
        job = v.engine.prediction_job()
        if len(self._inflight) >= DRAIN_EVERY_JOBS:  # collect in batches: a pipe poll per record costs
            self.drain(block_until=len(self._inflight) >= MAX_JOBS_IN_FLIGHT)
        k = self.pool.submit(job) if job.needs_run else None
        self._inflight.append((v, job, extras, k))

    def drain(self, *, block_until: bool, everything: bool = False) -> None:
        """Emit the finished records (``block_until``: wait for the oldest; ``everything``: for all)."""
        q, pool = self._inflight, self.pool
        while q and (everything or block_until or q[0][3] is None or pool.ready(q[0][3])):
            v, job, extras, k = q.popleft()
            self._emit(v, job.finish() if k is None else pool.result(k, job), extras)
            block_until = False

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()


class _LogReplay:
    """One replay (``replay_log``): the log's samples, one ``VehicleState`` per vehicle (the live
    service's per-vehicle state), a record every ``1/rate_hz`` s of each vehicle's log time."""

    def __init__(self, path: str | Path, profile: Profile, options: ReplayOptions, *, outputs: Sequence[RecordOutput],
                 zenoh_output: Publisher | None, observers: Sequence[SampleObserver] = ()) -> None:
        self.wall0_s = time.monotonic()
        self.observers = tuple(observers)
        # The replay's limits over the profile's (ProfileError when they do not fit the pack).
        self.profile, self.options = options.limits.apply(profile), options
        self.outputs, self.zenoh_output = tuple(outputs), zenoh_output
        # Fields neither the engine nor the records read (ESC telemetry: the Zenoh power record does).
        skip = REPLAY_UNREAD_FIELDS | (ESC_FIELDS if zenoh_output is None else frozenset())
        self.src: LogSource = log_files.open_log(str(path), skip_fields=skip, chemistry=self.profile.battery.chemistry)
        self.summary = ReplaySummary(path=str(path), fmt=type(self.src).__name__)
        self.period_s = 1.0 / options.rate_hz
        self.vehicles: dict[str, VehicleState] = {}
        self.energy = _LogEnergy()
        self.pacing = _Pacing(options.speed, self.wall0_s, options.sleep) if options.speed is not None else None
        self.bar = self._progress_bar(path) if options.progress else None
        self.engine_config = EngineConfig(rate_hz=options.rate_hz)
        self.records = _RecordQueue(self._worker_pool(), self._emit)

    def _progress_bar(self, path: str | Path):
        from tqdm import tqdm

        return tqdm(total=self.src.length, unit="sample", desc=Path(path).name, leave=False, dynamic_ncols=True)

    def _worker_pool(self) -> PredictionWorkers | None:
        """The prediction workers of ``options.jobs`` (automatic when None); None: records computed here."""
        jobs = self.options.jobs
        auto = jobs is None
        if auto:
            jobs = 2 if (os.cpu_count() or 1) >= 2 and self.src.duration_s >= AUTO_JOBS_MIN_LOG_S else 1
        pool = PredictionWorkers(jobs - 1, fallback=auto) if jobs > 1 and self.options.speed is None else None
        self.summary.jobs = jobs if pool is not None else 1
        return pool

    def _vehicle(self, vehicle: str) -> VehicleState:
        v = self.vehicles.get(vehicle)
        if v is None:
            eng = VehicleEngine(self.profile, vehicle=vehicle, capacity_configured=self.options.capacity_configured,
                                config=self.engine_config)
            if self.options.plan is not None:
                eng.set_mission(self.options.plan)
            # the first record at the vehicle's first timed sample
            v = self.vehicles[vehicle] = VehicleState(vehicle, eng, outputs=list(self.outputs), next_publish=math.nan)
            if self.zenoh_output is not None:
                v.zenoh = self.zenoh_output.for_vehicle(vehicle, profile=self.profile)
                v.outputs.append(v.zenoh)
            self.summary.vehicles.append(vehicle)
        return v

    def _emit(self, v: VehicleState, p: Prediction, extras: Any) -> None:
        v.publish_record(p)
        if extras is not None:
            v.publish_power_state(*extras)
        self.summary.n_predictions += 1  # (summary.final: the forced last record of each vehicle, below)

    def _record_due(self, v: VehicleState, t_s: float) -> bool:
        """Whether the vehicle's record is due at log time ``t_s``; if so, the next one is scheduled
        one period on (from the due instant: no drift; after a gap of more than a period, from now)."""
        due = v.next_publish if math.isfinite(v.next_publish) else t_s
        if t_s < due:
            return False
        v.next_publish = due + self.period_s if t_s - due < self.period_s else t_s + self.period_s
        return True

    def _take(self, s: TelemetrySample) -> None:
        """One sample of the log: to its vehicle's block, and the vehicle's record when it is due."""
        self.summary.n_samples += 1
        for o in self.observers:
            o.observe(s)
        if self.bar is not None:
            self.bar.update(1)
        v = self._vehicle(s.vehicle)
        timed = math.isfinite(s.t_s)
        if timed and v.enter_segment(s.segment):
            # A new clock segment (reboot, forged or corrupted time): the vehicle's schedule and the
            # pacing restart on its clock (a forged far-future time must not hold both forever).
            v.next_publish = math.nan
            if self.pacing is not None:
                self.pacing.restart(s.t_s)
        if self.pacing is not None and timed:
            self.pacing.wait_until(s.t_s)
        # Samples wait until the vehicle's next record is due, then go through the engine as one
        # block (same result as one by one, the rotor model vectorised over the block).
        v.pending.append(s)
        if self.pacing is not None:
            v.engine.update_many(v.pending)
            v.pending.clear()
        self.energy.add(s)
        if timed and self._record_due(v, s.t_s):
            v.engine.update_many(v.pending)
            v.pending.clear()
            extras = (v.engine.power().as_dict(), v.engine.state().as_dict()) if v.zenoh is not None else None
            self.records.put(v, extras)

    def run(self) -> ReplaySummary:
        try:
            while batch := self.src.poll():
                for s in batch:
                    self._take(s)
            self.records.drain(block_until=True, everything=True)
        finally:
            if self.bar is not None:
                self.bar.close()
            self.records.close()
        # the last state of the log gets a final record (the summary's "final predictions")
        for veh, v in self.vehicles.items():
            v.engine.update_many(v.pending)
            v.engine.refresh()
            self.summary.final[veh] = v.engine.prediction().to_json()
        self._summarise_source()
        self.energy.summarise(self.summary, self.summary.lacks)
        self.summary.wall_s = time.monotonic() - self.wall0_s
        self.src.close()
        return self.summary

    def _summarise_source(self) -> None:
        """What the reader said about the log: what it lacked, its errors, what it skipped and refused."""
        src, summary = self.src, self.summary
        caps = src.capabilities
        summary.lacks = dict(caps.lacks)
        summary.notes = list(caps.notes)
        summary.n_errors = len(src.errors)
        summary.errors = [e.reason for e in src.errors[:MAX_LISTED_ERRORS]]
        summary.skipped_bytes = int(src.skipped_bytes)
        summary.dropped = dict(src.drops.counts)
        for v in self.vehicles.values():  # what the engine's own checks refused after the reader's
            for k, n in v.engine.drops.counts.items():
                summary.dropped[f"engine: {k}"] = summary.dropped.get(f"engine: {k}", 0) + n
        duration = float(src.duration_s)
        # A span is never negative; one that is not known is said so, not made up.
        summary.duration_s = duration if math.isfinite(duration) and duration >= 0.0 else math.nan
        if not math.isfinite(summary.duration_s):
            summary.notes.append("duration unknown: no record time in the log passed the time checks")
