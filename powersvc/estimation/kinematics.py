"""Kinematic pre-filter: noisy velocity / rates / attitude -> a smooth KinematicState for the
maneuver-aware rotor model.

The rotor model needs the acceleration (translational and angular) that produced the thrust and
moments. Telemetry gives velocity (NED) and body rates; differentiating them sample by sample
would amplify noise into the power estimate. One linear Kalman filter (filterpy, 12 states: two
decoupled groups) with a constant-acceleration model per axis (white jerk) gives velocity +
acceleration and rate + angular acceleration with a bounded bandwidth. Its output per sample is a
:class:`KinematicRow`; :func:`states_from_rows` turns a block of rows into the rotor model's input
with one vectorised attitude computation.

Missing data stays missing: without a velocity the acceleration is unknown (``kin`` is None and
the caller falls back to steady-state power, flagged); without rates the moment terms use zero
rate (flagged); without a quaternion the attitude comes from differential flatness (the body
-z axis along the required force, flagged). Time jumps (dt < 0 or > ``MAX_DT_S``) reset both
filters and are flagged. Inputs outside their physical range (``core.limits``: velocity, rates,
acceleration; a quaternion that is no rotation) are refused as missing (counted in ``refused``,
flagged ``input_refused``); a non-finite time refuses the whole step (the state is not touched).
"""
from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from filterpy.kalman import update as kf_update

from ..core import limits
from ..core.rotation import quat_to_dcm
from ..core.rotor_model import KinematicState, attitude_for_thrust_direction
from ..samples import unit_quaternion

__all__ = [
    "VEL", "ACC", "RATE", "ANG_ACC", "MAX_DT_S", "VEL_JERK_PSD", "VEL_MEAS_SIGMA_M_S", "ACC_MEAS_SIGMA_M_S2",
    "RATE_JERK_PSD", "RATE_MEAS_SIGMA_RAD_S", "ACC_INIT_SIGMA", "ANG_ACC_INIT_SIGMA", "KinematicRow",
    "states_from_rows", "KinematicEstimate", "KinematicFilter",
]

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


def _ca_matrices(dt: float, q_vel: float, q_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """F and Q of the 12-state filter: two groups (velocity, rates) of three independent
    [x, x_dot] white-jerk axes each; state order (v0..v2, a0..a2, w0..w2, wd0..wd2)."""
    eye = np.eye(3)
    F1 = np.block([[eye, dt * eye], [np.zeros((3, 3)), eye]])
    q11 = dt**3 / 3.0
    q12 = dt**2 / 2.0
    Q1 = np.block([[q11 * eye, q12 * eye], [q12 * eye, dt * eye]])
    z = np.zeros((6, 6))
    return np.block([[F1, z], [z, F1]]), np.block([[q_vel * Q1, z], [z, q_rate * Q1]])


#: State slices of the 12-state filter.
VEL, ACC, RATE, ANG_ACC = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
_GROUP_SIGMA = {"vel": (VEL_MEAS_SIGMA_M_S, ACC_INIT_SIGMA), "rate": (RATE_MEAS_SIGMA_RAD_S, ANG_ACC_INIT_SIGMA)}
_H_ROWS = {"vel": np.hstack([np.eye(3), np.zeros((3, 9))]),
           "rate": np.hstack([np.zeros((3, 6)), np.eye(3), np.zeros((3, 3))]),
           "acc": np.hstack([np.zeros((3, 3)), np.eye(3), np.zeros((3, 6))])}
_H_BOTH = np.vstack([_H_ROWS["vel"], _H_ROWS["rate"]])
_R = {"vel": np.eye(3) * VEL_MEAS_SIGMA_M_S**2, "rate": np.eye(3) * RATE_MEAS_SIGMA_RAD_S**2,
      "acc": np.eye(3) * ACC_MEAS_SIGMA_M_S2**2}
_R_BOTH = np.diag([VEL_MEAS_SIGMA_M_S**2] * 3 + [RATE_MEAS_SIGMA_RAD_S**2] * 3)


def _finite(v) -> bool:
    return v is not None and all(map(math.isfinite, v))


@dataclass(frozen=True)
class KinematicRow:
    """Filter output of one sample, before it becomes a KinematicState (see :func:`states_from_rows`)."""

    vel_ned_m_s: tuple
    acc_ned_m_s2: tuple
    rates_frd_rad_s: tuple
    ang_acc_frd_rad_s2: tuple
    #: Attitude quaternion (w, x, y, z) or None: the attitude then comes from differential flatness.
    q_wxyz: tuple | None
    height_agl_m: float
    alt_amsl_m: float
    g_m_s2: float


def states_from_rows(rows: list[KinematicRow]) -> KinematicState:
    """One KinematicState of N samples (the rotor model's input), built with one vectorised
    attitude computation. ``t_s`` stays None: every row is its own steady instant (the filter has
    already estimated the accelerations), the model must not differentiate across them."""
    n = len(rows)
    vel = np.array([r.vel_ned_m_s for r in rows], dtype=float).reshape(n, 3)
    acc = np.array([r.acc_ned_m_s2 for r in rows], dtype=float).reshape(n, 3)
    has_q = np.array([r.q_wxyz is not None for r in rows])
    R = np.empty((n, 3, 3))
    if has_q.any():
        R[has_q] = quat_to_dcm(np.array([r.q_wxyz for r in rows if r.q_wxyz is not None], dtype=float))
    if not has_q.all():
        # Differential flatness: thrust axis along the required force, heading north.
        g = np.array([[0.0, 0.0, r.g_m_s2] for r in rows])[~has_q]
        R[~has_q] = attitude_for_thrust_direction(acc[~has_q] - g, 0.0)
    return KinematicState(
        vel_ned_m_s=vel, acc_ned_m_s2=acc, r_world_from_body=R,
        rates_frd_rad_s=np.array([r.rates_frd_rad_s for r in rows], dtype=float).reshape(n, 3),
        ang_acc_frd_rad_s2=np.array([r.ang_acc_frd_rad_s2 for r in rows], dtype=float).reshape(n, 3),
        height_agl_m=np.array([r.height_agl_m for r in rows], dtype=float),
        alt_amsl_m=np.array([r.alt_amsl_m for r in rows], dtype=float), t_s=None)


@dataclass(frozen=True)
class KinematicEstimate:
    """Result of one filter step."""

    t_s: float
    #: The filter's output of this sample; None when the velocity is unknown.
    row: KinematicRow | None
    #: Why something is approximated or unknown (e.g. ``no_velocity``, ``attitude_from_flatness``, ``reset``).
    flags: frozenset[str]
    #: 1-sigma of the acceleration estimate, m/s^2 (NaN when unknown).
    acc_sigma_m_s2: float = math.nan

    @functools.cached_property
    def kin(self) -> KinematicState | None:
        """This sample as a KinematicState, shapes (1, 3) / (1, 3, 3); None when the velocity is unknown."""
        return None if self.row is None else states_from_rows([self.row])


class KinematicFilter:
    """Constant-acceleration KF (filterpy, 12 states) for velocity (NED) and body rates (FRD)."""

    def __init__(self, *, g_m_s2: float = 9.80665):
        self.g_m_s2 = g_m_s2
        self.resets = 0
        #: Inputs refused (non-finite time, or a vector outside its physical range).
        self.refused = 0
        self._reset()

    def _reset(self) -> None:
        self._kf = KalmanFilter(dim_x=12, dim_z=6)
        self._kf.H = _H_BOTH
        self._kf.R = _R_BOTH
        self._kf.P = np.diag([VEL_MEAS_SIGMA_M_S**2] * 3 + [ACC_INIT_SIGMA**2] * 3
                             + [RATE_MEAS_SIGMA_RAD_S**2] * 3 + [ANG_ACC_INIT_SIGMA**2] * 3)
        self._init = {"vel": False, "rate": False}
        self._t_last = math.nan
        self._mats: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def reset(self) -> None:
        self.resets += 1
        self._reset()

    def _predict(self, dt: float) -> None:
        # Telemetry arrives at a few fixed rates: caching F/Q by dt avoids rebuilding them.
        key = round(dt, 4)
        mats = self._mats.get(key)
        if mats is None:
            if len(self._mats) > 64:
                self._mats.clear()
            mats = self._mats[key] = _ca_matrices(dt, VEL_JERK_PSD, RATE_JERK_PSD)
        self._kf.predict(F=mats[0], Q=mats[1])

    def _start(self, group: str, value) -> None:
        """First measurement of a group: its state from it, its covariance from the priors, no cross terms."""
        sl = VEL if group == "vel" else RATE
        i0 = sl.start
        x = self._kf.x
        x[i0:i0 + 6, 0] = list(value) + [0.0] * 3
        meas, deriv = _GROUP_SIGMA[group]
        P = self._kf.P
        P[i0:i0 + 6, :] = 0.0
        P[:, i0:i0 + 6] = 0.0
        P[i0:i0 + 6, i0:i0 + 6] = np.diag([meas**2] * 3 + [deriv**2] * 3)
        self._init[group] = True

    def _update_part(self, part: str, z) -> None:
        # A three-row measurement of the 12 states: filterpy's functional update (Joseph form), since
        # the filter object's update expects its full six-row measurement.
        kf = self._kf
        kf.x, kf.P = kf_update(kf.x, kf.P, np.asarray(z, dtype=float)[:, None], _R[part], _H_ROWS[part])

    def _admit(self, v, rng: limits.Range, flags: set[str]):
        """``v`` when missing or every known component finite within ``rng``; else None (refused).
        A NaN component makes the vector missing (``_finite``), as before; inf or an absurd value
        is refused."""
        if v is None:
            return v
        lo, hi = rng.lo, rng.hi
        for c in v:
            if not lo <= c <= hi and c == c:  # known and outside (inf is outside the finite bounds)
                break
        else:
            return v
        self.refused += 1
        flags.add("input_refused")
        return None

    @property
    def vel_ned_m_s(self) -> np.ndarray:
        return self._kf.x[VEL, 0].copy() if self._init["vel"] else np.full(3, np.nan)

    @property
    def acc_ned_m_s2(self) -> np.ndarray:
        return self._kf.x[ACC, 0].copy() if self._init["vel"] else np.full(3, np.nan)

    def update(self, t_s: float, vel_ned_m_s, rates_frd_rad_s=None, q_wxyz=None, *, acc_ned_m_s2=None,
               height_agl_m: float = math.nan, alt_amsl_m: float = math.nan) -> KinematicEstimate:
        flags: set[str] = set()
        t_s = float(t_s)
        if not math.isfinite(t_s):
            self.refused += 1
            return KinematicEstimate(t_s, None, frozenset({"input_refused", "no_velocity"}))
        vel_ned_m_s = self._admit(vel_ned_m_s, limits.VELOCITY_M_S, flags)
        rates_frd_rad_s = self._admit(rates_frd_rad_s, limits.BODY_RATE_RAD_S, flags)
        acc_ned_m_s2 = self._admit(acc_ned_m_s2, limits.ACCEL_M_S2, flags)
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
        init = self._init
        kf = self._kf
        if (init["vel"] or init["rate"]) and dt > 0.0:
            self._predict(dt)

        vel_ok, rates_ok = _finite(vel_ned_m_s), _finite(rates_frd_rad_s)
        new_vel = vel_ok and not init["vel"]
        new_rate = rates_ok and not init["rate"]
        if new_vel:
            self._start("vel", vel_ned_m_s)
        if new_rate:
            self._start("rate", rates_frd_rad_s)
        fuse_vel = vel_ok and not new_vel
        fuse_rate = rates_ok and not new_rate
        if fuse_vel and fuse_rate:
            kf.update(np.concatenate([np.asarray(vel_ned_m_s, dtype=float), np.asarray(rates_frd_rad_s, dtype=float)]))
        elif fuse_vel:
            self._update_part("vel", vel_ned_m_s)
        elif fuse_rate:
            self._update_part("rate", rates_frd_rad_s)
        if not vel_ok and init["vel"]:
            flags.add("velocity_missing_predicted")
        if init["vel"] and _finite(acc_ned_m_s2):
            self._update_part("acc", acc_ned_m_s2)

        if not init["vel"]:
            flags.add("no_velocity")
            return KinematicEstimate(t_s, None, frozenset(flags))

        x = kf.x[:, 0].tolist()
        P = kf.P
        acc_sigma = math.sqrt(max((P[3, 3] + P[4, 4] + P[5, 5]) / 3.0, 0.0))
        if init["rate"]:
            w, wd = tuple(x[6:9]), tuple(x[9:12])
        else:
            flags.add("no_rates")
            w = wd = (0.0, 0.0, 0.0)
        q = unit_quaternion(q_wxyz) if _finite(q_wxyz) else None
        if q is None and _finite(q_wxyz):
            self.refused += 1
            flags.add("input_refused")
        if q is None:
            flags.add("attitude_from_flatness")
        row = KinematicRow(tuple(x[0:3]), tuple(x[3:6]), w, wd, q, float(height_agl_m), float(alt_amsl_m), self.g_m_s2)
        return KinematicEstimate(t_s, row, frozenset(flags), acc_sigma)
