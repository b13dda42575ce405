"""Kinematic pre-filter: noisy velocity / rates / attitude -> a smooth KinematicState for the
maneuver-aware rotor model.

The rotor model needs the acceleration (translational and angular) that produced the thrust and
moments. Telemetry gives velocity (NED) and body rates; differentiating them sample by sample
would amplify noise into the power estimate. Two small linear Kalman filters (filterpy) with a
constant-acceleration model per axis (white jerk) give velocity + acceleration and rate +
angular acceleration with a bounded bandwidth.

Missing data stays missing: without a velocity the acceleration is unknown (``kin`` is None and
the caller falls back to steady-state power, flagged); without rates the moment terms use zero
rate (flagged); without a quaternion the attitude comes from differential flatness (the body
-z axis along the required force, flagged). Time jumps (dt < 0 or > ``MAX_DT_S``) reset both
filters and are flagged.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from ..core.rotation import quat_to_dcm
from ..core.rotor_model import KinematicState, attitude_for_thrust_direction

log = logging.getLogger(__name__)

#: Longest gap bridged by prediction; beyond it the state is stale and the filters restart.
#: Telemetry streams at >= 4 Hz (MAVLink LOCAL_POSITION_NED / ATTITUDE defaults); 2 s is 8 lost samples.
MAX_DT_S = 2.0
#: White-jerk spectral density, (m/s^3)^2/Hz. PX4 limits the jerk of auto flight to MPC_JERK_AUTO
#: (4 m/s^3 default); q = 2^2 is the RMS-error optimum on a 4 s cosine ramp to 8 m/s at 0.05 m/s
#: velocity noise (q = 16: 0.26, q = 4: 0.19, q = 1: 0.20, q = 0.25: 0.26 m/s^2 RMS).
VEL_JERK_PSD = 4.0
#: Velocity measurement noise, m/s: GNSS/EKF2 velocity noise, PX4 EKF2_GPS_V_NOISE default 0.3 m/s
#: (the fused output is smoother; 0.15 is the typical LOCAL_POSITION_NED jitter).
VEL_MEAS_SIGMA_M_S = 0.15
#: Kinematic acceleration measurement noise when a source provides it, m/s^2.
ACC_MEAS_SIGMA_M_S2 = 0.5
#: Angular-jerk spectral density, (rad/s^3)^2/Hz: rate setpoint steps of ~3 rad/s^2 per 0.1 s.
RATE_JERK_PSD = 400.0
#: Gyro-rate noise as reported (filtered) by the autopilot, rad/s.
RATE_MEAS_SIGMA_RAD_S = 0.02
#: Initial uncertainty of an unobserved acceleration, m/s^2 and rad/s^2.
ACC_INIT_SIGMA = 3.0
ANG_ACC_INIT_SIGMA = 10.0


def _ca_matrices(dt: float, q_psd: float) -> tuple[np.ndarray, np.ndarray]:
    """F and Q of three independent [x, x_dot] white-jerk axes, state order (x0..x2, a0..a2)."""
    eye = np.eye(3)
    F = np.block([[eye, dt * eye], [np.zeros((3, 3)), eye]])
    q11 = dt**3 / 3.0
    q12 = dt**2 / 2.0
    Q = q_psd * np.block([[q11 * eye, q12 * eye], [q12 * eye, dt * eye]])
    return F, Q


def _make_kf(meas_sigma: float, init_deriv_sigma: float) -> KalmanFilter:
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf.R = np.eye(3) * meas_sigma**2
    kf.P = np.diag([meas_sigma**2] * 3 + [init_deriv_sigma**2] * 3)
    return kf


@dataclass(frozen=True)
class KinematicEstimate:
    """Result of one filter step."""

    t_s: float
    #: Kinematic state of this sample, shapes (1, 3) / (1, 3, 3); None when the velocity is unknown.
    kin: KinematicState | None
    #: Why something is approximated or unknown (e.g. ``no_velocity``, ``attitude_from_flatness``, ``reset``).
    flags: frozenset[str]
    #: 1-sigma of the acceleration estimate, m/s^2 (NaN when unknown).
    acc_sigma_m_s2: float = math.nan


def concat_states(states: list[KinematicState]) -> KinematicState:
    """One KinematicState of N per-sample states (each of length 1), for one vectorised model call.

    ``t_s`` stays None: every state is its own steady instant (the filter has already estimated
    the accelerations), the model must not differentiate across them.
    """
    def cat(name):
        parts = [getattr(k, name) for k in states]
        return None if any(p is None for p in parts) else np.concatenate(parts)

    return KinematicState(vel_ned_m_s=cat("vel_ned_m_s"), acc_ned_m_s2=cat("acc_ned_m_s2"),
                          r_world_from_body=cat("r_world_from_body"), rates_frd_rad_s=cat("rates_frd_rad_s"),
                          ang_acc_frd_rad_s2=cat("ang_acc_frd_rad_s2"), height_agl_m=cat("height_agl_m"),
                          alt_amsl_m=cat("alt_amsl_m"), t_s=None)


class KinematicFilter:
    """Constant-acceleration KF for velocity (NED) and body rates (FRD)."""

    def __init__(self, *, g_m_s2: float = 9.80665):
        self.g_m_s2 = g_m_s2
        self.resets = 0
        self._reset()

    def _reset(self) -> None:
        self._vel = _make_kf(VEL_MEAS_SIGMA_M_S, ACC_INIT_SIGMA)
        self._rate = _make_kf(RATE_MEAS_SIGMA_RAD_S, ANG_ACC_INIT_SIGMA)
        self._vel_init = False
        self._rate_init = False
        self._t_last = math.nan
        self._mats: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}

    def reset(self) -> None:
        self.resets += 1
        self._reset()

    def _predict(self, kf: KalmanFilter, dt: float, q_psd: float) -> None:
        # Telemetry arrives at a few fixed rates: caching F/Q by (dt, q) avoids rebuilding them.
        key = (round(dt, 4), q_psd)
        mats = self._mats.get(key)
        if mats is None:
            if len(self._mats) > 64:
                self._mats.clear()
            mats = self._mats[key] = _ca_matrices(dt, q_psd)
        kf.predict(F=mats[0], Q=mats[1])

    @property
    def vel_ned_m_s(self) -> np.ndarray:
        return self._vel.x[:3, 0].copy() if self._vel_init else np.full(3, np.nan)

    @property
    def acc_ned_m_s2(self) -> np.ndarray:
        return self._vel.x[3:, 0].copy() if self._vel_init else np.full(3, np.nan)

    def update(self, t_s: float, vel_ned_m_s, rates_frd_rad_s=None, q_wxyz=None, *, acc_ned_m_s2=None,
               height_agl_m: float = math.nan, alt_amsl_m: float = math.nan) -> KinematicEstimate:
        flags: set[str] = set()
        t_s = float(t_s)
        if math.isfinite(self._t_last):
            dt = t_s - self._t_last
            # dt == 0: two messages of one instant (a logger cycle emits BATTERY_STATUS and
            # LOCAL_POSITION_NED together) — fuse without predicting; backwards or a long gap resets.
            if not (0.0 <= dt <= MAX_DT_S):
                log.info("kinematic filter reset: dt = %.3f s", dt)
                self.reset()
                flags.add("reset")
                dt = math.nan
        else:
            dt = math.nan
        self._t_last = t_s

        vel = np.asarray(vel_ned_m_s if vel_ned_m_s is not None else (math.nan,) * 3, dtype=float)
        rates = np.asarray(rates_frd_rad_s if rates_frd_rad_s is not None else (math.nan,) * 3, dtype=float)
        acc_meas = np.asarray(acc_ned_m_s2 if acc_ned_m_s2 is not None else (math.nan,) * 3, dtype=float)

        # --- translational -----------------------------------------------------------------
        if self._vel_init and math.isfinite(dt) and dt > 0.0:
            self._predict(self._vel, dt, VEL_JERK_PSD)
        if np.all(np.isfinite(vel)):
            if not self._vel_init:
                self._vel.x = np.concatenate([vel, np.zeros(3)])[:, None]
                self._vel.P = np.diag([VEL_MEAS_SIGMA_M_S**2] * 3 + [ACC_INIT_SIGMA**2] * 3)
                self._vel_init = True
            else:
                self._vel.update(vel)
        elif self._vel_init:
            flags.add("velocity_missing_predicted")
        if self._vel_init and np.all(np.isfinite(acc_meas)):
            H = np.hstack([np.zeros((3, 3)), np.eye(3)])
            self._vel.update(acc_meas, R=np.eye(3) * ACC_MEAS_SIGMA_M_S2**2, H=H)

        # --- rotational --------------------------------------------------------------------
        if self._rate_init and math.isfinite(dt) and dt > 0.0:
            self._predict(self._rate, dt, RATE_JERK_PSD)
        if np.all(np.isfinite(rates)):
            if not self._rate_init:
                self._rate.x = np.concatenate([rates, np.zeros(3)])[:, None]
                self._rate.P = np.diag([RATE_MEAS_SIGMA_RAD_S**2] * 3 + [ANG_ACC_INIT_SIGMA**2] * 3)
                self._rate_init = True
            else:
                self._rate.update(rates)

        if not self._vel_init:
            flags.add("no_velocity")
            return KinematicEstimate(t_s, None, frozenset(flags))

        v = self._vel.x[:3, 0]
        a = self._vel.x[3:, 0]
        acc_sigma = float(math.sqrt(max(np.trace(self._vel.P[3:, 3:]) / 3.0, 0.0)))
        if self._rate_init:
            w = self._rate.x[:3, 0]
            wd = self._rate.x[3:, 0]
        else:
            flags.add("no_rates")
            w = np.zeros(3)
            wd = np.zeros(3)

        q = np.asarray(q_wxyz if q_wxyz is not None else (math.nan,) * 4, dtype=float)
        if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5:
            R = quat_to_dcm(q)
        else:
            # Differential flatness: thrust axis along the required force, heading north.
            flags.add("attitude_from_flatness")
            R = attitude_for_thrust_direction(a - np.array([0.0, 0.0, self.g_m_s2]), 0.0)
        kin = KinematicState(
            vel_ned_m_s=v[None, :].copy(),
            acc_ned_m_s2=a[None, :].copy(),
            r_world_from_body=np.asarray(R)[None, :, :],
            rates_frd_rad_s=w[None, :].copy(),
            ang_acc_frd_rad_s2=wd[None, :].copy(),
            height_agl_m=np.array([float(height_agl_m)]),
            alt_amsl_m=np.array([float(alt_amsl_m)]),
            t_s=None,
        )
        return KinematicEstimate(t_s, kin, frozenset(flags), acc_sigma)
