"""Per-vehicle engine: typed samples in, records out. Pure numerics (no MAVLink, no Zenoh).

One way in, one way to refresh the forward model, one way out:

* ``update(sample)`` (``update_many`` for a block) runs the cheap part at the sample rate:
  kinematic filter -> maneuver-aware rotor model power -> battery EKF (voltage + power
  pseudo-measurement) -> power windows.
* ``refresh()`` runs the expensive part, the battery forward model (sigma-point propagation of the
  scenarios through the battery model, ``prediction/job.py``), on the present state and keeps it.
* ``prediction()`` is the record of the present state (time, SoC, power, flags) with the time
  figures of the kept run (``predicted_from_t_s`` says from which state). The live service refreshes
  when its link is idle, so that a record goes out within a few milliseconds of the message it
  reflects (``run_is_current()`` tells it whether the next record needs a run). An engine nobody
  refreshes runs the model itself at most ``rate_hz`` times per second of vehicle time.

``prediction_job()`` is the same record as a picklable ``PredictionJob`` whose forward model may run
in another process (a replay's workers): ``job.finish(job.run(warm))``. ``power()`` and ``state()``
are the typed power and state records (``prediction/record.py``).

Robustness:

* NaN fields are unknown: each stage skips what it lacks (see the kinematic filter and the EKF).
* Every sample is checked against the physical ranges of ``core.limits`` on the way in
  (``samples.validated_sample``): a non-finite or absurd field is unknown, never integrated, and
  counted by field in ``drops`` (reported in the state record). A sample without a usable time is
  dropped (counted).
* Clock segments: a new segment of the source (``sample.segment`` changed: the MAVLink decoder saw
  a reboot or a clock jump; for a source that does not track segments, ``segment`` None, the same
  detector ``samples.SegmentClock`` runs here) resets the kinematic filter; the battery filter is
  kept when the voltage is continuous with its prediction (same pack: |innovation| <
  ``REBOOT_VOLTAGE_GATE_SIGMA`` sigma), else re-initialised (a pack swap). The gap between segments
  is unknown and not integrated: the engine clock (``t_s`` of the records: seconds since the first
  sample, without the gaps between segments) continues from where it was, monotonically.
* Outputs: a published figure outside its plausible range (``OutputLimits``: model power beyond
  what the profile's motors can draw, SoC, times, energies) is unknown with a reason and the flag
  ``implausible_output``, never a number like 1e100 W.
* Stale: no sample for ``stale_after_s`` of wall-clock time marks the record ``stale``.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .config import ServiceConfig
from .core import endurance, limits
from .core import rotor_model as rm
from .core.limits import DropCounter
from .core.profile import Profile
from .core.units import S_PER_H
from .estimation import pack_state as ps
from .estimation.battery_ekf import KP, MAX_GAP_S, BatteryEKF
from .estimation.learned_pack import LearnedPack, learned_pack
from .estimation.kinematics import KinematicEstimate, KinematicFilter, states_from_rows
from .prediction import power_forecast as pf
from .prediction import predictor as pred
from .prediction.job import (POWER_MODEL_REL_SIGMA, BatteryFigures, ForwardModelInput, ForwardRun, PowerDemand,
                             PredictionJob, RecentMix, RecordContext, ReturnRoute, Whereabouts, band_covariance,
                             build_scenarios)
from .prediction.record import (KinematicsState, OutputLimits, PackRestore, PowerRecord, Prediction, RotorPower,
                                StateRecord, checked_power)
from . import samples as samples_mod  # its REBOOT_BACKSTEP_S, CLOCK_JUMP_S: the one clock detector's bounds
from .samples import SegmentClock, TelemetrySample, validated_sample

__all__ = ["REBOOT_VOLTAGE_GATE_SIGMA", "PACK_MIN_V_PER_CELL", "PACK_FULL_MARGIN", "KP_AIRBORNE_SETTLE_S",
           "KP_MIN_HOVER_POWER_FRACTION", "KP_TAKEOFF_MAX_S", "POWER_MODEL_REL_SIGMA", "EngineConfig", "PredictionJob",
           "VehicleEngine"]

log = logging.getLogger(__name__)

#: Voltage continuity gate across a reboot, in innovation sigmas (same pack: small innovation).
REBOOT_VOLTAGE_GATE_SIGMA = 5.0
#: Terminal voltages a pack of the profile's cell count can show: from 2.5 V/cell (below any
#: cutoff, deep sag under load; LiPo/Li-ion datasheet absolute minimum) to 3 % above full charge
#: (sensor tolerance). Outside, the profile does not describe this pack (wrong cell count).
PACK_MIN_V_PER_CELL = 2.5
#: The power correction k_p learns only from a vehicle carrying its weight: airborne for this long
#: (PX4 spools up ~1 s and ramps the takeoff thrust over ~1-3 s; during both the thrust is not m g
#: and the rotor model, which assumes it is, would teach k_p a spool-up ratio).
KP_AIRBORNE_SETTLE_S = 5.0
#: Without a landed state (some logs), hover-like measured power marks a vehicle carrying itself:
#: at least this fraction of the model's hover power. With one, the vehicle carries itself once it has drawn
#: such a power since the land detector said airborne: a land detector can say so while the vehicle still
#: spools up on the ground (the real PX4 log: airborne at 20 W, 13 s before it draws its 570 W hover power).
KP_MIN_HOVER_POWER_FRACTION = 0.6
#: ... or once airborne this long without (a profile whose hover power is more than 1 / 0.6 of the true one
#: must still learn k_p): any takeoff is over by then (PX4's takeoff: ~5 s, KP_AIRBORNE_SETTLE_S; a pilot's
#: slow manual one in the real PX4 log: 13 s).
KP_TAKEOFF_MAX_S = 30.0
#: Pack voltage above full charge the profile still describes: 3 % (sensor tolerance, see PACK_MIN_V_PER_CELL).
PACK_FULL_MARGIN = 1.03


@dataclass(frozen=True)
class EngineConfig:
    """The engine's settings (validated on construction; the service's come from its
    ``ServiceConfig``: ``EngineConfig.of_service``)."""

    #: Maximum prediction recompute rate, Hz of vehicle time (the service publishes at 2 Hz).
    rate_hz: float = 2.0
    #: Wall-clock silence after which the record is stale, s.
    stale_after_s: float = 2.0
    #: Capacity prior when not configured, Ah (None: from the airframe mass, see battery_ekf.capacity_prior).
    capacity_prior_ah: float | None = None
    current_window_s: float = pred.CURRENT_WINDOW_S
    #: The return's speeds, altitude and home without a mission plan (a plan brings its own).
    cruise_speed_m_s: float = pred.DEFAULT_CRUISE_M_S
    climb_speed_m_s: float = pred.DEFAULT_CLIMB_M_S
    land_speed_m_s: float = pred.DEFAULT_LAND_M_S
    return_alt_m: float = math.nan
    home_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Fixed prediction time step, s (None: adaptive, ~predictor.TARGET_STEPS steps per run).
    prediction_dt_s: float | None = None

    def __post_init__(self) -> None:
        positive = {"rate_hz": self.rate_hz, "current_window_s": self.current_window_s,
                    "cruise_speed_m_s": self.cruise_speed_m_s, "climb_speed_m_s": self.climb_speed_m_s,
                    "land_speed_m_s": self.land_speed_m_s}
        if self.capacity_prior_ah is not None:
            positive["capacity_prior_ah"] = self.capacity_prior_ah
        if self.prediction_dt_s is not None:
            positive["prediction_dt_s"] = self.prediction_dt_s
        for name, v in positive.items():
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"EngineConfig.{name} must be finite and > 0, got {v!r}")
        if not self.stale_after_s >= 0:
            raise ValueError(f"EngineConfig.stale_after_s must be >= 0, got {self.stale_after_s!r}")
        if len(self.home_ned_m) != 3 or not all(math.isfinite(c) for c in self.home_ned_m):
            raise ValueError(f"EngineConfig.home_ned_m must be three finite coordinates, got {self.home_ned_m!r}")

    @classmethod
    def of_service(cls, config: ServiceConfig) -> "EngineConfig":
        """The service's engine settings: its record rate and stale time, the rest at their defaults."""
        return cls(rate_hz=config.rate_hz, stale_after_s=config.stale_after_s)

    def return_route(self) -> ReturnRoute:
        """The return without a mission plan: to ``home_ned_m`` (its ground) at these speeds."""
        return ReturnRoute(home_ned_m=self.home_ned_m, ground_down_m=self.home_ned_m[2], return_alt_m=self.return_alt_m,
                           cruise_speed_m_s=self.cruise_speed_m_s, climb_speed_m_s=self.climb_speed_m_s,
                           land_speed_m_s=self.land_speed_m_s)


def _no_kinematics(sample: TelemetrySample) -> bool:
    """The sample carries no velocity, attitude or body rates: battery telemetry only."""
    return not (np.isfinite(sample.vel_ned_m_s).any() or np.isfinite(sample.q_wxyz).any()
                or np.isfinite(sample.rates_frd_rad_s).any())


def _tuple(x, n=None) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    return a if n is None or a.shape == (n,) else np.full(n, np.nan)


#: One sample through the clock and the kinematic filter: engine time, the sample, the filter's
#: estimate (None: the kinematics repeated those of the previous sample), on the ground.
_KinematicStep = tuple[float, TelemetrySample, KinematicEstimate | None, bool]

#: Hover as a steady leg (no speed, no climb, heading north) for the leg-power cache.
_HOVER_LEG = pred.Legs(np.ones(1), np.zeros(1), np.zeros(1), np.zeros(1))


def _band_covariance(pack: LearnedPack, demand: PowerDemand) -> np.ndarray:
    """The learned pack's covariance for the bands: k_p's variance plus the power model's error; on measured
    power (battery telemetry only: no model, k_p unlearned) the demand is the measured power itself, its error
    that of a model (``POWER_MODEL_REL_SIGMA``) and not k_p's prior."""
    P = np.array(pack.P, dtype=float)
    if demand.fallback_flag == "current_from_measured_power":
        P[KP, :] = 0.0
        P[:, KP] = 0.0
        return band_covariance(P, float(pack.x[KP]))
    return band_covariance(P, float(pack.x[KP]))


class VehicleEngine:
    def __init__(self, profile: Profile, *, vehicle: str = "1", capacity_configured: bool = True,
                 config: EngineConfig | None = None):
        self.profile = profile
        self.vehicle = str(vehicle)
        self.capacity_configured = capacity_configured
        self.config = config if config is not None else EngineConfig()
        eff = profile.effects
        r0_scale = eff.get("battery_resistance", "r0_scale") if eff.is_on("battery_resistance") else 1.0
        self.ekf = BatteryEKF(profile.battery, capacity_configured=capacity_configured,
                              capacity_prior_ah=self.config.capacity_prior_ah, mass_kg=profile.total_mass_kg,
                              r0_scale=r0_scale)
        self.kin = KinematicFilter(g_m_s2=profile.airframe.g_m_s2)
        self.model_window = pred.PowerWindow(self.config.current_window_s)
        self.peak_window = pred.PowerWindow(pred.PEAK_WINDOW_S)
        self.measured_window = pred.PowerWindow(self.config.current_window_s)
        #: The flight's recent mix (``recent``): model power, and measured power for a link without kinematics.
        self.model_mix = pred.MixWindow()
        #: The present power of the power forecast (the vehicle carrying its weight only).
        self.present_power = pf.PresentPower(self.config.current_window_s)
        self.measured_mix = pred.MixWindow()
        self.plan: pred.MissionPlan | None = None
        self._segment_log = limits.LogThrottle()  # a sender can repeat clock steps at will
        self.counters = {"samples": 0, "dropped_no_time": 0, "reboots": 0, "clock_jumps": 0, "battery_reinit": 0,
                         "model_fallback": 0, "voltage_implausible": 0}
        #: Sample fields refused on the way in (non-finite / outside their physical range), by field.
        self.drops = DropCounter(f"vehicle {self.vehicle} engine")
        #: Plausible ranges of the published figures.
        self.output_limits = OutputLimits.for_profile(profile)
        #: The limits the forward model runs to, said in every record.
        self._battery_limits = endurance.configured_limits(profile.battery)
        self._segment_clock = SegmentClock()   # for sources that do not track segments (segment None)
        self._source_segment: int | None = None
        bp = profile.battery
        self._pack_v_range = (PACK_MIN_V_PER_CELL * bp.cells_series, PACK_FULL_MARGIN * bp.full_voltage_v)
        self._implausible_v = math.nan
        self._airborne_since = math.nan
        self._hover_power_seen = False     # hover-like measured power since the land detector said airborne
        self._in_air = False               # the last sample's landed state said airborne
        self._last_kin_key = None
        self._last_battery_t = math.nan
        self._last_on_ground = None
        self._t0_vehicle = math.nan
        self._t_offset = 0.0
        self._t_last_vehicle = math.nan
        self._t_engine = math.nan
        self._wall_last = math.nan
        self._last: TelemetrySample | None = None
        self._last_kin_flags: frozenset[str] = frozenset()
        self._model_w = math.nan
        self._rotor_w = np.zeros(0)
        self._rotor_current_a = np.zeros(0)
        self._rotor_voltage_v = np.zeros(0)
        self._rotor_omega = np.zeros(0)
        self._saturated = False
        self._model_source = "none"
        self._cache: Prediction | None = None   # the record of the engine's own runs (no refresh(): at rate_hz)
        self._cache_t = -math.inf
        self._leg_power = pred.LegPowerCache(profile)
        self._warm = pred.WarmStart()
        self._warned_nonfinite = False
        self._run: ForwardRun | None = None  # the kept run of the last refresh() (None: none, or nothing to run)
        self._run_t = math.nan             # engine time of the state it ran from (NaN: no refresh() kept)
        self._state_gen = 0                # +1 per sample consumed, reboot, mission change
        self._run_gen = -1                 # _state_gen of the state the kept run is from
        self._record_gen = -1              # _state_gen of the last record (prediction())
        self._run_job: PredictionJob | None = None  # the job of the kept run (on the state _run_gen)
        # Pack state across restarts (offer_pack_state): the candidate waits for the first plausible voltage.
        self._pack_candidate: ps.PackState | None = None
        self._pack_candidate_age_s = math.nan
        self._pack_same_boot = False       # the first sample's clock went on from the candidate's
        self._battery_serial: str | None = None
        self._battery_vehicle_t = math.nan  # vehicle clock of the battery filter's last step (export)
        #: What the last restore took (pack_state.RestoreKind) and why.
        self.pack_restore = ps.RestoreKind.NONE
        self.pack_restore_reason = "no saved state offered"

    # ------------------------------------------------------------------ input
    @property
    def t_s(self) -> float:
        """Engine time: seconds since the first sample, monotonic across reboots."""
        return self._t_engine

    def set_mission(self, plan: pred.MissionPlan | None) -> None:
        self.plan = plan
        self._cache = None
        if self._run is not None:
            # another plan's: "not computed yet" until the next run (the return legs use the plan's home,
            # ground, return altitude and speeds too)
            self._run = self._run.without(("mission", "return"))
        self._state_gen += 1                # and the kept run is no longer on the present state

    def _new_segment(self, sample: TelemetrySample, t_vehicle: float) -> str | None:
        """The clock segment decision for this sample, made once: ``"reboot"`` (clock back),
        ``"jump"`` (clock ahead) or None. A source that tracks segments has decided already
        (``sample.segment``); for one that does not, the shared detector decides here."""
        seg = sample.segment
        if seg is None:
            return self._segment_clock.observe(t_vehicle)
        prev, self._source_segment = self._source_segment, seg
        if prev is None or seg == prev:
            return None
        return "reboot" if t_vehicle < self._t_last_vehicle else "jump"

    def _engine_time(self, t_vehicle: float, new_segment: bool) -> float:
        """Map the vehicle clock to engine time: monotonic, and continuous across segments."""
        if not math.isfinite(self._t0_vehicle):
            self._t0_vehicle = t_vehicle
            self._t_last_vehicle = t_vehicle
            if self._same_boot_as_candidate(t_vehicle):
                # The vehicle clock goes on from the saved state's: so does the engine clock (t_s).
                c = self._pack_candidate
                self._pack_same_boot = True
                self._t0_vehicle, self._t_offset = c.vehicle_t_s, c.t_s
                return (t_vehicle - c.vehicle_t_s) + c.t_s
            return 0.0
        if new_segment and self._pack_candidate is not None and not self._pack_same_boot \
                and self._same_boot_as_candidate(t_vehicle):
            # The first samples were on another clock (the receive clock of a first untimed message,
            # before the vehicle's time was known); this one goes on from the saved state's clock.
            c = self._pack_candidate
            self._pack_same_boot = True
            self._t0_vehicle, self._t_offset = c.vehicle_t_s, c.t_s
            self._t_last_vehicle = t_vehicle
            return max((t_vehicle - c.vehicle_t_s) + c.t_s, self._t_engine)
        if new_segment:
            # Continue the engine clock from where it was (gap unknown: assume none).
            self._t_offset = self._t_engine - (t_vehicle - self._t0_vehicle)
        self._t_last_vehicle = max(t_vehicle, self._t_last_vehicle) if not new_segment else t_vehicle
        t = (t_vehicle - self._t0_vehicle) + self._t_offset
        # Small backward jitter: hold the clock.
        return max(t, self._t_engine)

    def update(self, sample: TelemetrySample) -> None:
        """Consume one sample (compute only; no I/O)."""
        self.update_many((sample,))

    def update_many(self, samples: Sequence[TelemetrySample]) -> None:
        """Consume samples in order; the same result as ``update`` on each, but the rotor model
        runs once for the whole block (vectorised over samples). Replay and a service that polls
        several samples at once use it."""
        block: list[_KinematicStep] = []
        for sample in samples:
            valid = validated_sample(sample, self.drops)
            if valid is None:  # no usable time (counted in drops too)
                self.counters["dropped_no_time"] += 1
                continue
            sample = valid
            t_v = float(sample.t_s)
            kind = self._new_segment(sample, t_v)
            if block and kind is not None:
                # The segment's battery decision reads the battery filter: bring it up to this sample first.
                self._finish_block(block)
                block = []
            block.append(self._update_kinematics(sample, t_v, kind))
        if block:
            self._finish_block(block)

    def _update_kinematics(self, sample: TelemetrySample, t_v: float,
                           segment_kind: str | None) -> _KinematicStep:
        """Clock, segment handling and the kinematic filter of one sample; the model comes after."""
        self.counters["samples"] += 1
        step = t_v - self._t_last_vehicle if math.isfinite(self._t_last_vehicle) else 0.0
        rebooted = segment_kind is not None and math.isfinite(self._t0_vehicle)
        t = self._engine_time(t_v, rebooted)
        if rebooted:
            v = float(sample.voltage_v)
            i = float(sample.current_a)
            self.counters["reboots" if segment_kind == "reboot" else "clock_jumps"] += 1
            self.kin.reset()
            self.model_window.clear()
            self.peak_window.clear()
            self.measured_window.clear()
            self.model_mix.clear()
            self.present_power.clear()
            self.measured_mix.clear()
            keep = False
            if self.ekf.initialized and math.isfinite(v) and math.isfinite(i):
                keep = self._voltage_continuous(v, i)
            elif self.ekf.initialized:
                keep = True  # nothing says the pack changed; the next voltage is gated anyway
            held = self._segment_log.ready("segment")
            if held is not None:
                log.warning("vehicle %s: new clock segment (%s, vehicle clock %+.1f s, not integrated); battery filter "
                            "%s%s", self.vehicle, segment_kind, step, "kept" if keep else "re-initialised",
                            f" ({held} more segments since the last line)" if held else "")
            if not keep:
                self.ekf.reset()
                self.counters["battery_reinit"] += 1
            self._cache = None
            self._run, self._run_t = None, math.nan  # a run on the old pack / clock segment is no figure for this one
        self._t_engine = t
        self._state_gen += 1
        self._wall_last = time.monotonic()
        self._last = sample

        # A sample emitted by a battery message carries the kinematics of the last position message
        # unchanged: fusing them again would count one measurement twice, and the model power of the
        # same state is the one already computed. Only new kinematics go through the filter and model.
        kin_key = (sample.vel_ned_m_s, sample.rates_frd_rad_s, sample.q_wxyz, sample.acc_ned_m_s2)
        on_ground = sample.armed is False or sample.in_air is False
        repeated = kin_key == self._last_kin_key and not rebooted and on_ground == self._last_on_ground
        self._last_kin_key, self._last_on_ground = kin_key, on_ground
        est = None
        if not repeated:
            est = self.kin.update(t, sample.vel_ned_m_s, sample.rates_frd_rad_s, sample.q_wxyz,
                                  acc_ned_m_s2=sample.acc_ned_m_s2, height_agl_m=sample.height_agl_m,
                                  alt_amsl_m=sample.alt_amsl_m)
        return t, sample, est, on_ground

    def _finish_block(self, block: list[_KinematicStep]) -> None:
        """Rotor model of every new kinematic state of the block in one call, then the battery
        filter and the windows sample by sample."""
        rows = [est.row for _t, _s, est, on_ground in block if est is not None and not on_ground and est.row is not None]
        mp = rm.maneuver_power(self.profile, states_from_rows(rows)) if rows else None
        j = 0
        for t, sample, est, on_ground in block:
            if est is not None:
                self._last_kin_flags = est.flags
                if on_ground:
                    # Disarmed or landed: the rotor model's thrust = weight does not hold; no model power.
                    self._set_model_none("on_ground")
                elif est.row is not None:
                    r = mp.rotors
                    self._model_w = float(mp.total_power_w[j])
                    self._rotor_w = r.electrical_power_w[j]
                    self._rotor_current_a = r.current_a[j]
                    self._rotor_voltage_v = r.voltage_v[j]
                    self._rotor_omega = r.omega_rad_s[j]
                    self._saturated = bool(mp.saturated[j].any())
                    self._model_source = "maneuver"
                    j += 1
                elif _no_kinematics(sample):
                    # Battery telemetry only (no velocity, attitude or rates): no model power; the scenarios run
                    # on the measured power and k_p learns nothing from a hover guess.
                    self._set_model_none("no_kinematics")
                else:
                    # No velocity: the acceleration is unknown; steady hover power, flagged.
                    self.counters["model_fallback"] += 1
                    self._model_w = self._hover_model_w(sample.alt_amsl_m)
                    n = self.profile.n_rotors
                    self._rotor_w = np.full(n, self._model_w / n)
                    self._rotor_current_a = self._rotor_voltage_v = self._rotor_omega = np.full(n, np.nan)
                    self._saturated = False
                    self._model_source = "steady_state_fallback"
            self._after_model(t, sample, float(sample.voltage_v), float(sample.current_a))

    def _after_model(self, t: float, sample: TelemetrySample, v: float, i: float) -> None:
        """The battery side of one sample, after its model power: the voltage's plausibility, whether
        the vehicle carries its weight, the battery filter step, the power windows."""
        v = self._plausible_voltage(v)
        carrying = self._carrying_weight(t, sample, v * i)
        self._battery_step(t, sample, v, i, carrying)
        self.model_window.add(t, self._model_w)
        # Peaks from the measured power (what pulls the voltage down; the model's derived accelerations
        # are noisier), once the vehicle carries itself (no spool-up transients), in model watts.
        self.peak_window.add(t, float(sample.voltage_v) * i if carrying else math.nan)
        self.measured_window.add(t, float(sample.voltage_v) * i)  # measured V*I holds whatever the profile
        # The mix of the maneuver model only: a hover stand-in (no velocity) is no model of the maneuvers
        # flown, so a link without kinematics takes the measured power's mix.
        maneuver_w = self._model_w if self._model_source == "maneuver" else math.nan
        self.model_mix.add(t, maneuver_w, carrying)
        self.present_power.add(t, float(sample.voltage_v) * i, carrying)
        self.measured_mix.add(t, float(sample.voltage_v) * i, carrying)

    def _plausible_voltage(self, v: float) -> float:
        """``v``, or NaN when it is not a voltage this pack can have: kept out of the filter (unknown,
        not wrong), counted, and said why once."""
        if math.isfinite(v) and not self._pack_v_range[0] <= v <= self._pack_v_range[1]:
            if self.counters["voltage_implausible"] == 0:
                log.warning("vehicle %s: %.2f V outside %.1f-%.1f V of the profile's %dS %s pack: wrong profile?",
                            self.vehicle, v, *self._pack_v_range, self.profile.battery.cells_series,
                            self.profile.battery.chemistry)
            self.counters["voltage_implausible"] += 1
            self._implausible_v = v
            return math.nan
        return v

    def _carrying_weight(self, t: float, sample: TelemetrySample, power_w: float) -> bool:
        """The vehicle carries its weight (k_p may learn): airborne for ``KP_AIRBORNE_SETTLE_S`` and drawing
        hover-like power (``KP_MIN_HOVER_POWER_FRACTION``) since, or airborne for ``KP_TAKEOFF_MAX_S``;
        without a landed state, drawing hover-like power."""
        hover_like = math.isfinite(power_w) and \
            power_w >= KP_MIN_HOVER_POWER_FRACTION * self._hover_model_w(sample.alt_amsl_m)
        self._in_air = sample.in_air is True
        if sample.in_air is True:
            if not math.isfinite(self._airborne_since):
                self._airborne_since = t
            self._hover_power_seen = self._hover_power_seen or hover_like
        else:
            self._airborne_since = math.nan
            self._hover_power_seen = False
        if sample.in_air is None:
            return hover_like
        airborne_s = t - self._airborne_since
        return sample.in_air is True and airborne_s >= KP_AIRBORNE_SETTLE_S and \
            (self._hover_power_seen or airborne_s >= KP_TAKEOFF_MAX_S)

    def _battery_step(self, t: float, sample: TelemetrySample, v: float, i: float, carrying: bool) -> None:
        """One battery filter step (or the restore of an offered pack state) per battery measurement:
        one repeated by a sample of another message is fused once (the filter would otherwise count it
        as several independent measurements and grow overconfident)."""
        bt = float(sample.battery_t_s)
        self._note_battery_serial(sample.battery_serial)
        if not (math.isfinite(bt) and bt == self._last_battery_t):
            taken = False
            if self._pack_candidate is not None and math.isfinite(v) and not self.ekf.initialized:
                # A saved state is decided from the second sample on (the first waits): the first may be
                # on the receive clock (its message had no time), and the clock segment that follows tells.
                taken = self.counters["samples"] < 2 or self._restore_pack(t, sample, v, i)
            if not taken:
                self.ekf.step(t, v, i, self._model_w if carrying else math.nan, sample.battery_temperature_c)
            self._battery_vehicle_t = float(sample.t_s)  # the vehicle clock of the filter's last step
        self._last_battery_t = bt

    def _set_model_none(self, why: str) -> None:
        self._model_w = math.nan
        n = self.profile.n_rotors
        self._rotor_w = self._rotor_current_a = self._rotor_voltage_v = self._rotor_omega = np.full(n, np.nan)
        self._saturated = False
        self._model_source = why

    def _hover_model_w(self, alt_amsl_m: float) -> float:
        # The steady hover leg through the leg-power cache (1 m of altitude resolution, computed at
        # the quantised altitude): climbs and descents revisit the same few altitudes.
        alt = float(alt_amsl_m) if math.isfinite(alt_amsl_m) else math.nan
        return float(self._leg_power.power_w(_HOVER_LEG, alt)[0])

    # ------------------------------------------------------------------ output
    def _stale(self) -> bool:
        return math.isfinite(self._wall_last) and (time.monotonic() - self._wall_last) > self.config.stale_after_s

    def refresh(self) -> None:
        """Run the battery forward model on the present state now and keep its results for the
        records that follow (``prediction()``). The live service calls it when its link is idle;
        ``refresh()`` then ``prediction()`` is a record computed on its own state."""
        job = self.prediction_job()
        self._run_t, self._run_gen = self._t_engine, self._state_gen
        self._run = job.run(self._warm)  # None: nothing to run (no battery data)
        self._run_job = job              # the record of this state needs no second job

    def prediction(self) -> Prediction:
        """The record of the present state (t_s, SoC, measured and model power, flags).

        Its forward-model figures (time remaining, energy remaining, return, mission) come from the
        last ``refresh()``, which may be from an earlier state (``predicted_from_t_s`` says which);
        without a usable one (none kept, or one on an earlier state that ``predicted_from_t_s`` could
        not tell from this one) the model runs first and that run is kept. An engine nobody refreshes
        (no ``refresh()`` since the start or the last clock segment) runs the model itself, at most
        ``rate_hz`` times per second of vehicle time, and gives the same record in between."""
        stale = self._stale()
        p = self._record_from_run(stale) if math.isfinite(self._run_t) else self._record_at_rate(stale)
        self._record_gen = self._state_gen
        return p

    def _present_job(self, stale: bool) -> PredictionJob:
        """The job of the present state: the kept run's when that is on this state (a ``refresh()``
        just before: the same job), else a new one."""
        job = self._run_job
        if job is None or self._run_gen != self._state_gen:
            return self.prediction_job(stale)
        if job.context.stale != stale:
            return dataclasses.replace(job, context=dataclasses.replace(job.context, stale=stale))
        return job

    def _record_from_run(self, stale: bool) -> Prediction:
        job = self._present_job(stale)
        if not job.needs_run:
            return job.finish()
        if self._run is None or (self._run_gen != self._state_gen and not self._run_t < job.t_s):
            # no run, or one on an earlier state that predicted_from_t_s could not tell from this one
            self._run, self._run_t, self._run_gen, self._run_job = job.run(self._warm), job.t_s, self._state_gen, job
        return job.finish(self._run)

    def _record_at_rate(self, stale: bool) -> Prediction:
        c = self._cache
        if c is not None and math.isfinite(self._t_engine) and self._t_engine - self._cache_t < 1.0 / self.config.rate_hz:
            return c if c.stale == stale else dataclasses.replace(c, stale=stale)
        job = self.prediction_job(stale)
        self._cache, self._cache_t = job.finish(job.run(self._warm)), self._t_engine
        return self._cache

    # ------------------------------------------------------------------ the kept run
    @property
    def state_gen(self) -> int:
        """Generation of the present state: +1 per sample consumed and per mission change (engine time
        alone cannot tell states apart: a battery message carries no time of its own)."""
        return self._state_gen

    @property
    def run_gen(self) -> int:
        """``state_gen`` of the state the kept run is from (-1: none)."""
        return self._run_gen if math.isfinite(self._run_t) else -1

    def run_is_current(self) -> bool:
        """Whether the next record needs no run of its own: the kept run was made since the last
        record (``prediction()``) on an earlier state it can be told from, or on the present state."""
        g = self.run_gen
        return g >= 0 and (g == self._state_gen or (g > self._record_gen and self._run_t < self._t_engine))

    # ------------------------------------------------------------------ the job of a record
    def prediction_job(self, stale: bool | None = None) -> PredictionJob:
        """The record of the present state up to the battery forward model, everything it needs
        captured now (the engine may move on meanwhile: a replay runs the jobs in other processes):
        ``job.finish(job.run(warm))`` is the record ``refresh()`` then ``prediction()`` would give."""
        if stale is None:
            stale = self._stale()
        reasons, flags = self._power_notes()
        context = RecordContext(
            t_s=self._t_engine, vehicle=self.vehicle, power_measured_w=self._measured_w(), power_model_w=self._model_w,
            rotor_power_w=tuple(float(x) for x in self._rotor_w), stale=stale, limits=self.output_limits,
            battery_limits=self._battery_limits)
        ekf = self.ekf
        if not ekf.initialized:
            return PredictionJob(self._no_battery_context(context, reasons, flags))
        flags.extend(self._battery_flags())
        x, P = ekf.x, ekf.P
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            return PredictionJob(self._filter_not_finite_context(context, reasons, flags))
        self._warned_nonfinite = False
        kp = float(x[KP])
        s = self._last
        where = Whereabouts(np.asarray(s.pos_ned_m, dtype=float) if s is not None else np.full(3, np.nan),
                            alt_amsl_m=s.alt_amsl_m if s is not None else math.nan,
                            mission_seq=s.mission_seq if s is not None else -1)
        recent = RecentMix.of_windows(self.model_mix.stats(), self.measured_mix.stats(), kp)
        demand = PowerDemand.from_windows(hover_w=self._hover_model_w(where.alt_amsl_m), model_window=self.model_window,
                                          measured_window=self.measured_window, peak_window=self.peak_window, k_p=kp,
                                          recent=recent)
        flags.extend(f for f in (demand.fallback_flag, recent.flag) if f is not None)
        route = ReturnRoute.of_plan(self.plan) if self.plan is not None else self.config.return_route()
        built = build_scenarios(demand, where, self.plan, route, self._leg_power)
        reasons.update(built.reasons)
        battery = BatteryFigures(converged=ekf.converged, k_p=kp, soc=ekf.soc, soc_sigma=ekf.soc_sigma,
                                 capacity_ah=ekf.capacity_ah, capacity_sigma_ah=ekf.sigma(3), r0_ohm=ekf.r0_ohm,
                                 capacity_configured=self.capacity_configured)
        pack = learned_pack(ekf, kp * demand.current_w)
        forward = ForwardModelInput(pack.params, pack.x, _band_covariance(pack, demand), built.scenarios,
                                    pred.RunOptions(dt_s=self.config.prediction_dt_s), self._t_engine, pack.thermal)
        return PredictionJob(dataclasses.replace(context, reasons=reasons, flags=tuple(flags), battery=battery), forward)

    def _measured_w(self) -> float:
        return self._last.power_w if self._last is not None else math.nan

    def _power_notes(self) -> tuple[dict[str, str], list[str]]:
        """Reasons and flags of the power figures and the kinematics, in the record's order."""
        reasons: dict[str, str] = {}
        flags: list[str] = []
        if not math.isfinite(self._measured_w()):
            reasons["power_w.measured"] = "no voltage or current reported"
        if not math.isfinite(self._model_w):
            reasons["power_w.model"] = self._model_source if self._model_source != "none" else "no sample yet"
        if self._model_source == "steady_state_fallback":
            flags.append("model_power_from_hover_no_velocity")
        if self._saturated:
            flags.append("rotor_saturation")
        flags.extend(sorted(f"kinematics:{f}" for f in self._last_kin_flags))
        return reasons, flags

    def _battery_flags(self) -> list[str]:
        flags = [] if self.ekf.converged else ["not_converged"]
        if self.pack_restore == ps.RestoreKind.FULL:
            flags.append("pack_state_restored")
        elif self.pack_restore == ps.RestoreKind.PRIOR:
            flags.append("pack_prior_restored")
        if not self.capacity_configured:
            flags.append("capacity_estimated")
        return flags

    def _no_battery_context(self, context: RecordContext, reasons: dict[str, str], flags: list[str]) -> RecordContext:
        """No battery voltage yet (or none this pack can have): no SoC, no time remaining, and why."""
        reasons["time_remaining_s"] = "no battery voltage yet"
        if math.isfinite(self._implausible_v):
            lo, hi = self._pack_v_range
            b = self.profile.battery
            reasons["time_remaining_s"] = (f"voltage {self._implausible_v:.1f} V does not fit the profile's "
                                           f"{b.cells_series}S {b.chemistry} pack ({lo:.1f}-{hi:.1f} V): "
                                           "wrong profile or cell count")
            flags.append("pack_voltage_mismatch")
        return dataclasses.replace(context, reasons=reasons, flags=tuple(flags + ["not_converged"]))

    def _filter_not_finite_context(self, context: RecordContext, reasons: dict[str, str],
                                   flags: list[str]) -> RecordContext:
        """A numerical failure of the battery filter: no prediction from it (unknown, not a made-up time)."""
        if not self._warned_nonfinite:
            log.warning("vehicle %s: battery filter state is not finite; no time remaining until it recovers",
                        self.vehicle)
            self._warned_nonfinite = True
        reasons["time_remaining_s"] = "battery filter state is not finite"
        flags = flags + ["filter_not_finite"] + [f for f in ("not_converged",) if f not in flags]
        return dataclasses.replace(context, reasons=reasons, flags=tuple(flags))

    # ------------------------------------------------------------------ power forecast
    def power_forecast_w(self, horizon_s: float) -> float:
        """Forecast of the mean electrical power (W) over the next ``horizon_s`` seconds
        (``prediction/power_forecast.py``, docs/estimation.md "The power forecast"): the present power
        (``power_level_w``) relaxing to the power of the flight's recent mix (``recent_power_w``) with the
        time constant of one maneuver (``predictor.mean_reverting_power_w``); in the takeoff transient, the
        hover power about to be drawn; on the ground, the measured power. NaN while nothing is known."""
        h = float(horizon_s)
        if self.present_power.known:
            return pred.mean_reverting_power_w(self.present_power.level_w(), self.recent_power_w(), h)
        if self._in_air:
            # Airborne, not yet carrying its weight: the takeoff transient, to the hover power (k_p: its prior,
            # or what it has learned), from the last measured power.
            hover_w = self.ekf.k_p * self._hover_model_w(self._last.alt_amsl_m if self._last else math.nan)
            now_w = self._measured_w()
            return pred.mean_reverting_power_w(now_w if math.isfinite(now_w) else hover_w, hover_w, h,
                                               pf.TAKEOFF_TRANSIENT_S)
        return self.power_level_w()

    def power_level_w(self) -> float:
        """The electrical power now (W): while the vehicle carries its weight, the measured power averaged
        over the longest window without a level change (``prediction/power_forecast.PresentPower``); else
        the measured mean of the ``current`` window; without either, k_p times the model power (NaN: none)."""
        if self.present_power.known:
            return self.present_power.level_w()
        meas_w = self.measured_window.mean_w
        if math.isfinite(meas_w):
            return meas_w
        return self.ekf.k_p * self._model_w

    def recent_power_w(self) -> float:
        """The electrical power of the ``recent`` scenario (W): k_p times the model power's mix, or the
        measured power's mix (NaN until the mix window holds ``predictor.RECENT_MIN_S`` of flight)."""
        kp = self.ekf.k_p if self.ekf.initialized else 1.0
        mix = RecentMix.of_windows(self.model_mix.stats(), self.measured_mix.stats(), kp)
        return kp * mix.power_w if mix.reason is None else math.nan

    # ------------------------------------------------------------------ power and state records
    def power(self) -> PowerRecord:
        """Measured vs model power, per rotor, with ESC telemetry side by side where reported."""
        s = self._last
        n = self.profile.n_rotors
        esc_i = _tuple(s.esc_current_a, n) if s is not None and len(s.esc_current_a) == n else np.full(n, np.nan)
        esc_v = _tuple(s.esc_voltage_v, n) if s is not None and len(s.esc_voltage_v) == n else np.full(n, np.nan)
        esc_rpm = _tuple(s.esc_rpm, n) if s is not None and len(s.esc_rpm) == n else np.full(n, np.nan)

        def at(a: np.ndarray, k: int) -> float:
            return float(a[k]) if k < len(a) else math.nan

        rotors = tuple(RotorPower(
            index=k, model_w=at(self._rotor_w, k), model_current_a=at(self._rotor_current_a, k),
            model_voltage_v=at(self._rotor_voltage_v, k), model_omega_rad_s=at(self._rotor_omega, k),
            esc_current_a=float(esc_i[k]), esc_voltage_v=float(esc_v[k]), esc_power_w=float(esc_i[k] * esc_v[k]),
            esc_rpm=float(esc_rpm[k])) for k in range(n))
        kp = self.ekf.k_p
        return checked_power(PowerRecord(
            t_s=self._t_engine, vehicle=self.vehicle, measured_w=self._measured_w(), model_w=self._model_w,
            model_corrected_w=kp * self._model_w, k_p=kp, model_source=self._model_source,
            window_model_w=self.model_window.mean_w, window_measured_w=self.measured_window.mean_w,
            rotors=rotors), self.output_limits)

    def state(self) -> StateRecord:
        """Filter state, covariance, sigmas and counters."""
        kin = KinematicsState(vel_ned_m_s=tuple(self.kin.vel_ned_m_s.tolist()),
                              acc_ned_m_s2=tuple(self.kin.acc_ned_m_s2.tolist()),
                              flags=tuple(sorted(self._last_kin_flags)), resets=self.kin.resets)
        return StateRecord(t_s=self._t_engine, vehicle=self.vehicle, battery=self.ekf.snapshot(), kinematics=kin,
                           counters=dict(self.counters), drops=dict(self.drops.counts),
                           pack_state=PackRestore(self.pack_restore, self.pack_restore_reason),
                           mission_waypoints=None if self.plan is None else len(self.plan.waypoints))

    # ------------------------------------------------------------------ pack state across restarts
    def _voltage_continuous(self, voltage_v: float, current_a: float) -> bool:
        """The voltage fits the battery filter's prediction of it (|innovation| below
        ``REBOOT_VOLTAGE_GATE_SIGMA`` of its sigma): the same pack. Used across reboots and restores."""
        innov = self.ekf.innovation_v(voltage_v, current_a)
        return abs(innov) < REBOOT_VOLTAGE_GATE_SIGMA * self.ekf.innovation_sigma_v(current_a)

    def offer_pack_state(self, state: ps.PackState, *, age_s: float) -> bool:
        """A saved pack state (``age_s`` old, wall clock) to restore from, before the first sample.
        Refused at once (False, logged) when it is of another vehicle or pack configuration; else
        kept until the first plausible voltage decides what it restores (pack_state module docstring)."""
        b = self.profile.battery
        why = ps.identity_mismatch(state, vehicle=self.vehicle, profile=self.profile.name,
                                   cells_series=b.cells_series, chemistry=b.chemistry,
                                   nominal_capacity_ah=b.capacity_ah)
        if why is None and math.isfinite(self._t0_vehicle):
            why = "offered after the first sample"
        if why is not None:
            log.warning("vehicle %s: saved pack state ignored: %s", self.vehicle, why)
            self.pack_restore_reason = f"saved state ignored: {why}"
            return False
        self._pack_candidate, self._pack_candidate_age_s = state, float(age_s)
        self.pack_restore_reason = "saved state offered, waiting for the first voltage"
        return True

    def _same_boot_as_candidate(self, t_vehicle: float) -> bool:
        """The first sample's vehicle clock went on from the candidate's: not back (a reboot), and not
        ahead of the wall-clock age by more than the segment detector's jump bound (``CLOCK_JUMP_S``):
        a later boot with a longer uptime, or a time that is not the vehicle's, is another clock."""
        c = self._pack_candidate
        if c is None or not self._pack_candidate_age_s <= ps.PACK_STATE_MAX_AGE_S:
            return False
        ahead_s = t_vehicle - c.vehicle_t_s
        return (math.isfinite(c.t_s) and -samples_mod.REBOOT_BACKSTEP_S <= ahead_s
                <= self._pack_candidate_age_s + samples_mod.CLOCK_JUMP_S)

    def _restore_gap(self, c: ps.PackState, t: float, sample: TelemetrySample) -> tuple[float, float]:
        """The gap since the saved state (s) and the mean current over it (A, NaN: unknown). Same boot:
        the vehicle clock's gap and the autopilot's charge counter; else the wall-clock age, load unknown."""
        if not self._pack_same_boot:
            return max(self._pack_candidate_age_s, 0.0), math.nan
        gap = max(t - c.t_s, 0.0)
        dq_ah = float(sample.consumed_ah) - c.consumed_ah
        ok = gap > 0 and math.isfinite(dq_ah) and dq_ah >= 0   # a counter that went back was reset: unknown
        return gap, (dq_ah * S_PER_H / gap if ok else math.nan)

    def _restore_pack(self, t: float, sample: TelemetrySample, v: float, i: float) -> bool:
        """Decide on the offered pack state at the first plausible voltage. Returns True when the
        battery filter took this sample already (a fresh initialisation under restored priors)."""
        c, age = self._pack_candidate, self._pack_candidate_age_s
        self._pack_candidate = None
        serial = sample.battery_serial
        gap, i_gap = self._restore_gap(c, t, sample)
        if ps.serials_differ(c.battery_serial, serial):
            why = f"battery serial {serial!r}, the saved state's is {c.battery_serial!r}"
        elif not age <= ps.PACK_STATE_MAX_AGE_S:
            why = f"saved {age:.0f} s ago (more than {ps.PACK_STATE_MAX_AGE_S:.0f} s)"
        elif not gap <= MAX_GAP_S:  # a vehicle clock far ahead: another boot taken for this one
            why = f"{gap:.0f} s of vehicle clock since the saved state (more than {MAX_GAP_S:.0f} s)"
        elif not math.isfinite(i):
            why = "no current to check the voltage against"
        else:
            self.ekf.import_state(c.x, c.P, t_s=t - gap, last_current_a=c.last_current_a, loaded_s=c.loaded_s)
            if c.ocv_soc:  # the state's SoC is on the pack's learned curve: the voltage is checked on it too
                self.ekf.set_curve(c.ocv_soc, c.ocv_v_per_cell)
            self.ekf.bridge_gap(t, i_gap)
            if self._voltage_continuous(v, i):
                self.pack_restore = ps.RestoreKind.FULL
                self.pack_restore_reason = (f"same pack: {v:.2f} V fits the saved state after {gap:.0f} s "
                                            f"({'charge counter' if math.isfinite(i_gap) else 'load unknown'})")
                self._battery_serial = self._battery_serial or c.battery_serial
                self.counters["pack_state_restores"] = self.counters.get("pack_state_restores", 0) + 1
                log.info("vehicle %s: pack state restored (saved %.0f s ago): SoC %.3f, capacity %.3f Ah, "
                         "R0 %.4f ohm", self.vehicle, age, self.ekf.soc, self.ekf.capacity_ah, self.ekf.r0_ohm)
                return False
            predicted = v - self.ekf.innovation_v(v, i)
            why = f"{v:.2f} V does not fit the saved state's {predicted:.2f} V (another or recharged pack)"
            self.ekf.reset()
        self.ekf.step(t, v, i, temperature_c=sample.battery_temperature_c)  # initialised from this voltage, as on a first start
        prior = ps.prior_from_state(c, same_battery=ps.serials_match(c.battery_serial, serial))
        self.ekf.apply_prior(capacity_ah=prior.capacity_ah, r0_ohm=prior.r0_ohm, k_p=prior.k_p)
        taken = [n for n, p in (("capacity", prior.capacity_ah), ("R0", prior.r0_ohm), ("k_p", prior.k_p)) if p]
        self.pack_restore = ps.RestoreKind.PRIOR if taken else ps.RestoreKind.NONE
        self.pack_restore_reason = f"{why}; SoC from the voltage, prior of the saved state: {', '.join(taken) or 'none'}"
        log.warning("vehicle %s: saved pack state not restored in full: %s", self.vehicle, self.pack_restore_reason)
        return True

    def _note_battery_serial(self, serial: str | None) -> None:
        """A battery serial that changes is another pack: the battery filter starts again."""
        if serial is None or serial == self._battery_serial:
            return
        if self._battery_serial is not None and self.ekf.initialized:
            log.warning("vehicle %s: battery serial %r -> %r: another pack, battery filter re-initialised",
                        self.vehicle, self._battery_serial, serial)
            self.ekf.reset()
            self.counters["battery_reinit"] += 1
            self.pack_restore = ps.RestoreKind.NONE
            self.pack_restore_reason = "battery serial changed"
        self._battery_serial = serial

    def export_pack_state(self, *, unix_s: float) -> ps.PackState | None:
        """The learned pack state now, for a later restart (None before the battery filter started).
        ``unix_s``: the wall clock (UNIX time) to stamp it with (the service's clock; this module has none)."""
        e = self.ekf.export_state()
        if e is None or not (np.all(np.isfinite(e["x"])) and np.all(np.isfinite(e["P"]))):
            return None  # nothing learned yet, or a numerical failure that must not outlive a restart
        s = self._last
        b = self.profile.battery
        curve = self.ekf.learned_curve or ((), ())
        return ps.PackState(vehicle=self.vehicle, profile=self.profile.name, cells_series=b.cells_series,
                            chemistry=b.chemistry, nominal_capacity_ah=b.capacity_ah,
                            battery_serial=self._battery_serial, saved_unix_s=float(unix_s), t_s=e["t_s"],
                            vehicle_t_s=self._battery_vehicle_t, consumed_ah=float(s.consumed_ah) if s is not None else math.nan,
                            last_current_a=e["last_current_a"], loaded_s=e["loaded_s"], x=e["x"], P=e["P"],
                            ocv_soc=curve[0], ocv_v_per_cell=curve[1])
