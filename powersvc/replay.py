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
from typing import Any, Callable, Sequence

import numpy as np

from powersvc.core import units
from powersvc.engine import EngineConfig
from powersvc.prediction import predictor as pred
from powersvc.prediction.record import Prediction
from powersvc.replay_workers import PredictionWorkerError, PredictionWorkers

__all__ = [
    "AUTO_JOBS_MIN_LOG_S", "DRAIN_EVERY_JOBS", "ENERGY_MAX_GAP_S", "ESC_FIELDS", "JsonlWriter", "MAX_JOBS_IN_FLIGHT",
    "MAX_LISTED_ERRORS", "PredictionWorkerError", "REPLAY_UNREAD_FIELDS", "ReplaySummary", "energy_integral_wh",
    "replay_log",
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
                       f"hover {band('hover')} current {band('current')} mission {band('mission')}"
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


def replay_log(path: str | Path, profile: Any, *, rate_hz: float = 2.0, outputs: Sequence[Any] = (),
               zenoh_output: Any = None, speed: float | None = None, capacity_configured: bool = True,
               plan: pred.MissionPlan | None = None, progress: bool = False,
               sleep: Callable[[float], None] = time.sleep, jobs: int | None = 1) -> ReplaySummary:
    """Replay a log through one engine per vehicle; predictions at ``rate_hz`` of log time.

    ``speed`` None = as fast as possible, N = N x real time. ``outputs``: objects with
    ``publish(prediction)`` (e.g. JsonlWriter). Raises ``LogError`` when the file cannot be read at all.
    ``jobs`` > 1 (as fast as possible only): the battery forward model of the records runs in
    ``jobs - 1`` worker processes while this one reads the log and updates the engines; records
    come out in the same order with the same content. ``jobs=None``: automatic, 2 for a log of at
    least ``AUTO_JOBS_MIN_LOG_S`` on a machine with 2 or more cores, else 1 (starting a worker costs
    ~1 s); if the worker cannot start or dies, the records are computed here (with a warning). The
    workers import the caller's ``__main__`` module (multiprocessing's rule): a script calling this
    with ``jobs`` != 1 needs the ``if __name__ == "__main__":`` guard; the ``powersvc`` command has it.
    """
    from powersvc.adapters.logs import open_log
    from powersvc.engine import VehicleEngine

    wall0 = time.monotonic()
    # Fields neither the engine nor the records read (ESC telemetry: the Zenoh power record does).
    skip = REPLAY_UNREAD_FIELDS | (ESC_FIELDS if zenoh_output is None else frozenset())
    src = open_log(str(path), skip_fields=skip)
    summary = ReplaySummary(path=str(path), fmt=type(src).__name__)
    period = 1.0 / rate_hz
    engines: dict[str, Any] = {}
    zpubs: dict[str, Any] = {}
    next_pub: dict[str, float] = {}
    last_t: dict[str, float] = {}
    segment_of: dict[str, int | None] = {}
    pending: dict[str, list] = {}
    t_list: list[float] = []
    p_list: list[float] = []
    consumed = math.nan
    t_first = math.nan
    bar = None
    if progress:
        from tqdm import tqdm

        total = len(src) if hasattr(src, "__len__") else None
        bar = tqdm(total=total, unit="sample", desc=Path(path).name, leave=False, dynamic_ncols=True)
    cfg = EngineConfig(rate_hz=rate_hz)

    def emit(vehicle: str, p: Prediction, extras) -> None:
        for out in outputs:
            out.publish(p)
        if extras is not None:
            zpubs[vehicle].publish(p)
            zpubs[vehicle].publish_power(extras[0])
            zpubs[vehicle].publish_state(extras[1])
        summary.n_predictions += 1  # (summary.final: the forced last record of each vehicle, below)

    # Records in file order: the oldest job is finished and emitted first.
    inflight: deque = deque()
    auto = jobs is None
    if auto:
        jobs = 2 if (os.cpu_count() or 1) >= 2 and src.duration_s >= AUTO_JOBS_MIN_LOG_S else 1
    pool = PredictionWorkers(jobs - 1, fallback=auto) if jobs > 1 and speed is None else None
    summary.jobs = jobs if pool is not None else 1

    def drain(*, block_until: bool, everything: bool = False) -> None:
        while inflight and (everything or block_until or inflight[0][3] is None or pool.ready(inflight[0][3])):
            vehicle, job, extras, k = inflight.popleft()
            emit(vehicle, job.finish() if k is None else pool.result(k, job), extras)
            block_until = False

    try:
        for s in src:
            summary.n_samples += 1
            if bar is not None:
                bar.update(1)
            eng = engines.get(s.vehicle)
            if eng is None:
                eng = engines[s.vehicle] = VehicleEngine(profile, vehicle=s.vehicle,
                                                         capacity_configured=capacity_configured, config=cfg)
                if plan is not None:
                    eng.set_mission(plan)
                if zenoh_output is not None:
                    zpubs[s.vehicle] = zenoh_output.for_vehicle(s.vehicle, profile=profile)
                summary.vehicles.append(s.vehicle)
            if math.isfinite(s.t_s) and segment_of.setdefault(s.vehicle, s.segment) != s.segment:
                # A new clock segment (reboot, forged or corrupted time): the vehicle's schedule and the
                # pacing restart on its clock (a forged far-future time must not hold both forever).
                segment_of[s.vehicle] = s.segment
                next_pub.pop(s.vehicle, None)
                if speed is not None and math.isfinite(t_first):
                    t_first = s.t_s - (time.monotonic() - wall0) * speed  # paced on from now
            if speed is not None and math.isfinite(s.t_s):
                if not math.isfinite(t_first):
                    t_first = s.t_s
                ahead = wall0 + (s.t_s - t_first) / speed - time.monotonic()
                if ahead > 0:
                    sleep(ahead)
            # Samples wait until the vehicle's next record is due, then go through the engine as one
            # block (same result as one by one, the rotor model vectorised over the block).
            block = pending.setdefault(s.vehicle, [])
            block.append(s)
            if speed is not None:
                eng.update_many(block)
                block.clear()
            if math.isfinite(s.voltage_v) and math.isfinite(s.current_a) and math.isfinite(s.t_s):
                t_list.append(s.t_s)
                p_list.append(s.voltage_v * s.current_a)
            if math.isfinite(s.consumed_ah):
                consumed = s.consumed_ah
            if math.isfinite(s.t_s):
                last_t[s.vehicle] = s.t_s
                due = next_pub.get(s.vehicle, s.t_s)
                if s.t_s >= due:
                    next_pub[s.vehicle] = due + period if s.t_s - due < period else s.t_s + period
                    eng.update_many(block)
                    block.clear()
                    extras = (eng.power().as_dict(), eng.state().as_dict()) if s.vehicle in zpubs else None
                    if pool is None:
                        # Computed at its instant (refresh): the engine's own rate limit counts engine time,
                        # which jitters against the due instants and would repeat the previous record.
                        eng.refresh()
                        emit(s.vehicle, eng.prediction(), extras)
                    else:
                        job = eng.prediction_job()
                        if len(inflight) >= DRAIN_EVERY_JOBS:  # collect in batches: a pipe poll per record costs
                            drain(block_until=len(inflight) >= MAX_JOBS_IN_FLIGHT)
                        inflight.append((s.vehicle, job, extras, pool.submit(job) if job.needs_run else None))
        drain(block_until=True, everything=True)
    finally:
        if bar is not None:
            bar.close()
        if pool is not None:
            pool.close()
    # the last state of the log gets a final record (the summary's "final predictions")
    for veh, eng in engines.items():
        eng.update_many(pending.get(veh, ()))
        eng.refresh()
        p = eng.prediction()
        summary.final[veh] = p.to_json()
    caps = src.capabilities
    summary.lacks = dict(caps.lacks)
    summary.notes = list(caps.notes)
    summary.n_errors = len(src.errors)
    summary.errors = [e.reason for e in src.errors[:MAX_LISTED_ERRORS]]
    summary.skipped_bytes = int(getattr(src, "skipped_bytes", 0))
    drops = getattr(src, "drops", None)
    summary.dropped = dict(drops.counts) if drops is not None else {}
    for eng in engines.values():  # what the engine's own checks refused after the reader's
        for k, v in getattr(getattr(eng, "drops", None), "counts", {}).items():
            summary.dropped[f"engine: {k}"] = summary.dropped.get(f"engine: {k}", 0) + v
    duration = float(src.duration_s)
    # A span is never negative; one that is not known is said so, not made up.
    summary.duration_s = duration if math.isfinite(duration) and duration >= 0.0 else math.nan
    if not math.isfinite(summary.duration_s):
        summary.notes.append("duration unknown: no record time in the log passed the time checks")
    summary.consumed_ah_log = consumed
    if "current_a" in caps.lacks:
        summary.energy_note = f"current unusable: {caps.lacks['current_a']}"
    elif "voltage_v" in caps.lacks:
        summary.energy_note = f"voltage unusable: {caps.lacks['voltage_v']}"
    else:
        e_wh, gaps = energy_integral_wh(np.array(t_list), np.array(p_list))
        summary.energy_used_wh = e_wh
        if not math.isfinite(e_wh):
            summary.energy_note = "fewer than two samples with both voltage and current"
        elif gaps > 0:
            summary.energy_note = f"{gaps:.1f} s of gaps > {ENERGY_MAX_GAP_S:g} s without V*I not integrated"
    summary.wall_s = time.monotonic() - wall0
    if hasattr(src, "close"):
        src.close()
    return summary
