"""The simulation loop: steps every vehicle's physics, services the faces and pilots, records truth.

Loop (one tick = ``tick_s`` of simulation time, default 20 ms = 50 Hz, the highest default stream rate
of the MAVLink face is 20 Hz so every stream is sent on time)::

    t = 0
    while not stopped and t < duration and not (pilots and all pilots done):
        for v in vehicles: v.step(tick_s)          # physics at its own rate inside (400 Hz default)
        t += tick_s
        for f in faces: f.service(t)               # MAVLink in/out, streams due by simulation time
        for p in pilots: p.update(t)               # scenario steps through the VehicleLike API
        for r in truths: r.maybe_record(t)         # ground truth at its own rate
        pace(t)                                    # realtime / speedup only

Modes: ``realtime`` (sleep so that sim time = wall time), ``speedup`` (sim time = N x wall time),
``lockstep`` (no sleeping: as fast as possible; every timestamp the faces send is simulation time, so a
client sees a consistent, faster clock). When the loop falls behind in realtime/speedup it does not try
to catch up by skipping physics: it runs late and logs it once.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Sequence

from .dynamics import Dynamics, process_blocks
from .vehicle import SimVehicle

log = logging.getLogger(__name__)

MODES = ("realtime", "speedup", "lockstep")
DEFAULT_TICK_S = 0.02
#: Report being late once the loop is this far behind the wall-clock target [s].
LATE_WARN_S = 0.5


@dataclass(frozen=True)
class Pacing:
    """How simulation time follows wall time (see the module doc): ``mode`` realtime, speedup (``speedup`` x real
    time) or lockstep (no sleeping), with the wall ``clock`` and ``sleep`` it paces by."""

    mode: str = "lockstep"
    speedup: float = 1.0
    clock: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not (math.isfinite(self.speedup) and self.speedup > 0):
            raise ValueError(f"speedup must be > 0, got {self.speedup!r}")


class Runner:
    def __init__(self, vehicles: Sequence, faces: Sequence = (), *, pacing: Pacing = Pacing(),
                 tick_s: float = DEFAULT_TICK_S, pilots: Sequence = (), truths: Sequence = (),
                 duration_s: float | None = None):
        if not (math.isfinite(tick_s) and tick_s > 0):
            raise ValueError(f"tick_s must be > 0, got {tick_s!r}")
        if duration_s is not None and not (duration_s > 0):
            raise ValueError(f"duration must be > 0, got {duration_s!r}")
        self.vehicles = list(vehicles)
        self.faces = list(faces)
        self.pilots = list(pilots)
        self.truths = list(truths)
        self.mode = pacing.mode
        self.speed = 1.0 if pacing.mode == "realtime" else float(pacing.speedup)
        self.tick_s = float(tick_s)
        self.duration_s = duration_s
        self.t_s = 0.0
        self.ticks = 0
        self._clock = pacing.clock
        self._sleep = pacing.sleep
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.wall_s = 0.0
        self.error: BaseException | None = None
        # A swarm of simulated vehicles evaluates its power blocks in one vectorised call per tick (same
        # results, sim.dynamics.process_blocks); a tick of whole blocks keeps the feedback timing unchanged.
        self._swarm = self._batched_swarm()

    def _batched_swarm(self) -> list[Dynamics]:
        """The vehicles' dynamics, set to defer their power blocks to one call per tick, when there are several
        simulated vehicles and a tick holds whole power blocks of each; else none (each evaluates its own)."""
        if not (len(self.vehicles) > 1 and all(isinstance(v, SimVehicle) for v in self.vehicles)):
            return []
        dyns = [v.dyn for v in self.vehicles]
        steps = self.tick_s / dyns[0].dt_s
        if not all(abs(self.tick_s / d.dt_s / d.power_every - round(steps / d.power_every)) < 1e-6
                   and round(steps / d.power_every) >= 1 for d in dyns):
            return []
        reps: list = []
        for d in dyns:
            d.defer_power = True
            # Group equal profiles (each SimVehicle loads its own copy): one core call per group.
            for key, prof in reps:
                if prof == d.profile:
                    d.swarm_key = key
                    break
            else:
                reps.append((d.swarm_key, d.profile))
        return dyns

    def sim_clock(self) -> float:
        """Simulation time, for faces that need a clock in lockstep."""
        return self.t_s

    def stop(self) -> None:
        self._stop.set()

    @property
    def finished(self) -> bool:
        if self.duration_s is not None and self.t_s >= self.duration_s - 1e-9:
            return True
        return bool(self.pilots) and all(p.done for p in self.pilots)

    def tick(self) -> None:
        dt = self.tick_s
        for v in self.vehicles:
            v.step(dt)
        if self._swarm:
            process_blocks(self._swarm)
        self.ticks += 1
        self.t_s = self.ticks * dt
        t = self.t_s
        for f in self.faces:
            f.service(t)
        for p in self.pilots:
            p.update(t)
        for r in self.truths:
            r.maybe_record(t)

    def run(self) -> float:
        """Run until stopped, the duration is reached or every pilot is done. Returns sim time."""
        w0 = self._clock()
        late_reported = False
        for r in self.truths:
            r.maybe_record(self.t_s)
        while not self._stop.is_set() and not self.finished:
            self.tick()
            if self.mode != "lockstep":
                target = w0 + self.t_s / self.speed
                ahead = target - self._clock()
                if ahead > 0:
                    self._sleep(ahead)
                elif -ahead > LATE_WARN_S and not late_reported:
                    late_reported = True
                    log.warning("simulation runs %.2f s behind %s x real time", -ahead, self.speed)
        self.wall_s = self._clock() - w0
        return self.t_s

    def start(self) -> threading.Thread:
        """Run in a background thread (tests drive a client in the foreground)."""
        def _target():
            try:
                self.run()
            except BaseException as exc:  # reported to the joining thread, not swallowed
                self.error = exc
                log.exception("runner failed")
        self._thread = threading.Thread(target=_target, name="powersim-runner", daemon=True)
        self._thread.start()
        return self._thread

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)
        if self.error is not None:
            raise self.error

    @property
    def real_time_factor(self) -> float:
        return self.t_s / self.wall_s if self.wall_s > 0 else math.nan


def offset_url(url: str, index: int, *, keep_ports=(14550,)) -> str:
    """Per-vehicle output URL as PX4 SITL multi-vehicle does: instance i uses port + i (14540 + i for the
    offboard/MAVSDK link, 14580 + i ...); the GCS port 14550 is shared by every instance (QGC tells the
    vehicles apart by system id)."""
    if index == 0:
        return url
    head, sep, port = url.rpartition(":")
    if not sep or not port.isdigit() or int(port) in keep_ports:
        return url
    return f"{head}:{int(port) + index}"


__all__ = [
    "MODES", "DEFAULT_TICK_S", "LATE_WARN_S", "Pacing", "Runner", "offset_url"
]
