"""Cascaded multirotor flight controller, PX4-like.

position P -> velocity PID (integrator limits, anti-windup, velocity/acceleration limits) -> thrust
vector with tilt limit -> attitude (quaternion error, P) -> body-rate PID -> wrench -> allocation
(``rotor_model.allocation_for``; rotor speeds via ``rotor_model.omega_from_thrust``) with saturation
handling that keeps collective thrust first, roll/pitch second and gives up yaw first.

Starting point: seed 000's PD controller (docs/reference.md §1): ``u1 = m g + m r3_ddot_cmd`` and the
small-angle attitude command from ``r_ddot_cmd = r_ddot_des + k_d (r_dot_des - r_dot) + k_p (r_des - r)``.
Here the same structure is split into PX4's cascade (position P feeding a velocity PID is that PD with
k_d = K_v and k_p = K_v K_p) and the small-angle map is replaced by the exact thrust-vector attitude
(``u1`` along body -z, differential flatness) so large tilts and any yaw work.

Gains: the outer loops are in acceleration units (mass-independent) with PX4's defaults
(MPC_XY_P 0.95, MPC_XY_VEL_P_ACC 1.8, I 0.4, D 0.2; MPC_Z_P 1, MPC_Z_VEL_P_ACC 4, I 2; MC_*_P 6.5/2.8).
The inner loops are in angular acceleration and multiplied by the profile's inertia, so the same
bandwidth applies to a 0.57 kg quad and a 193 kg octocopter. The rate-loop bandwidth is bounded by the
rotor lag: K_rate tau <= 0.5 keeps ~60 deg phase margin for L(s) = K / (s (tau s + 1)).

All state is plain floats (it runs in the simulator's hot loop); the allocation uses numpy (n rotors).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from powersvc.core import rotor_model as rm
from powersvc.core.profile import Profile

from .attitude import dcm_cols_to_quat, yaw_of_quat

#: PX4 v1.15 defaults (docs.px4.io parameter reference).
MPC_XY_P = 0.95
MPC_Z_P = 1.0
MPC_XY_VEL_P_ACC = 1.8
MPC_XY_VEL_I_ACC = 0.4
MPC_XY_VEL_D_ACC = 0.2
MPC_Z_VEL_P_ACC = 4.0
MPC_Z_VEL_I_ACC = 2.0
MPC_ACC_HOR = 3.0          # m/s^2, horizontal acceleration of the setpoint in AUTO
MPC_ACC_UP_MAX = 4.0
MPC_ACC_DOWN_MAX = 3.0
MC_ROLL_P = 6.5
MC_YAW_P = 2.8
MC_ROLLRATE_MAX_RAD_S = math.radians(220.0)
MC_YAWRATE_MAX_RAD_S = math.radians(200.0)
#: Rotor-lag bound on the rate-loop gain (see module doc) and an absolute cap (PX4-like ~20 rad/s).
RATE_GAIN_TAU_PRODUCT = 0.5
RATE_GAIN_MAX = 20.0
RATE_I_FRACTION = 0.5      # K_i = 0.5 K_p (1/s): slow trim of moment offsets
RATE_INT_LIMIT = 2.0       # rad/s^2 equivalent
#: Fraction of the static maximum thrust kept for attitude control (PX4 MPC_THR_MAX 1 minus headroom).
COLLECTIVE_MAX_FRACTION = 0.9
#: Minimum collective in flight, fraction of weight (PX4 MPC_THR_MIN 0.12 of full throttle; ours of weight).
COLLECTIVE_MIN_FRACTION = 0.1
#: Armed idle rotor speed, fraction of max (PX4 airmode off, PWM_MAIN_MIN ~ 10-15 % throttle).
IDLE_SPEED_FRACTION = 0.15
#: Use this fraction of the acceleration limit for the braking curve (margin for the lag of the loops).
BRAKE_FRACTION = 0.7


@dataclass
class Setpoint:
    """What the commander wants. ``pos`` None per axis = velocity control on that axis."""

    pos_n: float | None = None
    pos_e: float | None = None
    pos_d: float | None = None
    vel_n: float = 0.0
    vel_e: float = 0.0
    vel_d: float = 0.0
    yaw_rad: float | None = None
    speed_xy_max: float = 12.0
    speed_up_max: float = 3.0
    speed_dn_max: float = 1.5
    #: Speed kept at the target (m/s) so that a pass-through waypoint is not approached asymptotically.
    speed_ff_floor: float = 0.0


def _clamp(x, lo, hi):
    return lo if x < lo else hi if x > hi else x


class Controller:
    def __init__(self, profile: Profile, rho_kg_m3: float = 1.225):
        self.profile = profile
        self.mass_kg = float(profile.total_mass_kg)
        self.g = float(profile.airframe.g_m_s2)
        self.inertia = profile.airframe.inertia.tolist()
        self.tilt_max = math.radians(profile.airframe.max_tilt_deg)
        self.alloc = rm.allocation_for(profile)
        self.pinv = self.alloc.pinv
        self._pinv_cols = [self.pinv[:, k].tolist() for k in range(4)]
        n = profile.n_rotors
        self.n = n
        self.t_max_each = profile.rotor.max_thrust_n
        self.collective_max = COLLECTIVE_MAX_FRACTION * n * self.t_max_each
        self.omega_idle = IDLE_SPEED_FRACTION * profile.rotor.max_speed_rad_s
        tau = profile.rotor.time_constant_s
        self.k_rate = min(RATE_GAIN_TAU_PRODUCT / tau, RATE_GAIN_MAX)
        self.k_rate_i = RATE_I_FRACTION * self.k_rate
        self.k_att = min(self.k_rate / 3.0, MC_ROLL_P)
        self.k_att_yaw = min(self.k_att, MC_YAW_P)
        self.rho = rho_kg_m3
        # Yaw actuator: the body feels spin (Q(omega) + J omega_dot). The allocation assumes the slow drag
        # torque (k_M/k_F per newton); a speed step of d_omega through the rotor lag also gives an immediate
        # J d_omega / tau. Against the 2 k_M omega d_omega of the drag torque that is J / (2 tau k_M omega):
        # ~5x on a 450 quad, ~26x on the 1.4 m octocopter rotors, which makes a plain rate loop ring at the
        # control rate. Scale the yaw moment so the high-frequency gain is the designed one; the rate
        # integrator restores the DC gain.
        w_hover = math.sqrt(self.mass_kg * self.g / n / profile.rotor.thrust_coeff_n_s2)
        amp = profile.rotor.inertia_kg_m2 / (2.0 * tau * profile.rotor.torque_coeff_n_m_s2 * w_hover)
        self.yaw_moment_scale = 1.0 / max(1.0, amp)
        self.reset()

    def reset(self) -> None:
        """Zero every integrator and the setpoint ramps (on the ground, at arming)."""
        self.vi = [0.0, 0.0, 0.0]
        self.ri = [0.0, 0.0, 0.0]
        self.v_sp_prev = None
        self.q_sp = None
        self.thrust_sp_n = 0.0
        self.rate_sp = [0.0, 0.0, 0.0]
        self.yaw_hold = None
        self.omega_cmd = [0.0] * self.n
        self.saturated = False

    # ----------------------------------------------------------------------------------------
    def update_position(self, dt: float, sp: Setpoint, pos, vel, acc, q) -> None:
        """Outer loops (PX4 runs them at the estimator rate, ~50-100 Hz): position -> velocity -> acceleration
        setpoint -> thrust vector and attitude setpoint."""
        vn, ve, vd = self._velocity_setpoint(sp, pos)
        vn, ve, vd = self._limit_velocity_change(vn, ve, vd, dt)
        an, ae, tz = self._acceleration_setpoint(vn, ve, vd, vel, acc, dt)
        self._attitude_setpoint(sp, an, ae, tz, q)

    def _velocity_setpoint(self, sp: Setpoint, pos) -> tuple[float, float, float]:
        """Position P -> velocity setpoint (NED), limited by the speed limits and the braking curve."""
        vn = sp.vel_n + (MPC_XY_P * (sp.pos_n - pos[0]) if sp.pos_n is not None else 0.0)
        ve = sp.vel_e + (MPC_XY_P * (sp.pos_e - pos[1]) if sp.pos_e is not None else 0.0)
        vd = sp.vel_d + (MPC_Z_P * (sp.pos_d - pos[2]) if sp.pos_d is not None else 0.0)
        # Braking curve: never faster than what the acceleration limit can stop within the distance
        # left (PX4's trajectory generator does this with jerk limits; first order here).
        vmax_xy = sp.speed_xy_max
        if sp.pos_n is not None and sp.pos_e is not None:
            dist = math.hypot(sp.pos_n - pos[0], sp.pos_e - pos[1])
            vmax_xy = min(vmax_xy, math.sqrt(2.0 * BRAKE_FRACTION * MPC_ACC_HOR * dist) + sp.speed_ff_floor)
        up_max, dn_max = sp.speed_up_max, sp.speed_dn_max
        if sp.pos_d is not None:
            dz = sp.pos_d - pos[2]
            if dz < 0:
                up_max = min(up_max, math.sqrt(2.0 * BRAKE_FRACTION * MPC_ACC_DOWN_MAX * -dz))
            else:
                dn_max = min(dn_max, math.sqrt(2.0 * BRAKE_FRACTION * MPC_ACC_UP_MAX * dz))
        sxy = math.hypot(vn, ve)
        if sxy > vmax_xy > 0:
            s = vmax_xy / sxy
            vn *= s
            ve *= s
        return vn, ve, _clamp(vd, -up_max, dn_max)

    def _limit_velocity_change(self, vn: float, ve: float, vd: float, dt: float) -> tuple[float, float, float]:
        """Acceleration limit on the velocity setpoint (PX4's trajectory generator, first order here)."""
        if self.v_sp_prev is not None:
            pn, pe, pd = self.v_sp_prev
            dn, de = vn - pn, ve - pe
            dxy = math.hypot(dn, de)
            lim = MPC_ACC_HOR * dt
            if dxy > lim:
                dn *= lim / dxy
                de *= lim / dxy
            dd = _clamp(vd - pd, -MPC_ACC_UP_MAX * dt, MPC_ACC_DOWN_MAX * dt)
            vn, ve, vd = pn + dn, pe + de, pd + dd
        self.v_sp_prev = (vn, ve, vd)
        return vn, ve, vd

    def _acceleration_setpoint(self, vn: float, ve: float, vd: float, vel, acc, dt: float
                               ) -> tuple[float, float, float]:
        """Velocity PID -> thrust per unit mass (north, east, down: a - g) within the tilt and collective limits,
        with anti-windup."""
        g = self.g
        # Velocity PID -> acceleration setpoint (D on the measured acceleration, as PX4).
        en, ee, ed = vn - vel[0], ve - vel[1], vd - vel[2]
        vi = self.vi
        an = MPC_XY_VEL_P_ACC * en + vi[0] - MPC_XY_VEL_D_ACC * acc[0]
        ae = MPC_XY_VEL_P_ACC * ee + vi[1] - MPC_XY_VEL_D_ACC * acc[1]
        ad = MPC_Z_VEL_P_ACC * ed + vi[2] - 0.0 * acc[2]
        # Thrust vector per unit mass (NED): a - g.
        tz = ad - g
        tz_max = -COLLECTIVE_MIN_FRACTION * g            # at least some upward thrust
        tz_min = -self.collective_max / self.mass_kg     # at most the collective limit
        sat_z = tz > tz_max or tz < tz_min
        tz = _clamp(tz, tz_min, tz_max)
        # Tilt limit, then the collective limit; vertical has priority (PX4).
        h_max = -tz * math.tan(self.tilt_max)
        h2 = math.hypot(an, ae)
        room = math.sqrt(max((self.collective_max / self.mass_kg) ** 2 - tz * tz, 0.0))
        h_lim = min(h_max, room)
        sat_xy = h2 > h_lim
        if sat_xy:
            s = h_lim / h2
            an *= s
            ae *= s
        # Anti-windup: integrate only while the output is not saturated in the error's direction.
        int_xy_lim = g * math.tan(self.tilt_max)
        if not sat_xy:
            vi[0] = _clamp(vi[0] + MPC_XY_VEL_I_ACC * en * dt, -int_xy_lim, int_xy_lim)
            vi[1] = _clamp(vi[1] + MPC_XY_VEL_I_ACC * ee * dt, -int_xy_lim, int_xy_lim)
        if not sat_z or (tz >= tz_max and ed < 0) or (tz <= tz_min and ed > 0):
            vi[2] = _clamp(vi[2] + MPC_Z_VEL_I_ACC * ed * dt, -g, g)
        return an, ae, tz

    def _attitude_setpoint(self, sp: Setpoint, an: float, ae: float, tz: float, q) -> None:
        """Attitude setpoint from the thrust direction (body -z along the thrust) and the yaw (the setpoint's,
        else the heading held since it was last given)."""
        if sp.yaw_rad is not None:
            yaw = sp.yaw_rad
        else:
            if self.yaw_hold is None:
                self.yaw_hold = yaw_of_quat(*q)
            yaw = self.yaw_hold
        norm = math.sqrt(an * an + ae * ae + tz * tz)
        zb = (-an / norm, -ae / norm, -tz / norm)
        xc = (math.cos(yaw), math.sin(yaw), 0.0)
        yb = (zb[1] * xc[2] - zb[2] * xc[1], zb[2] * xc[0] - zb[0] * xc[2], zb[0] * xc[1] - zb[1] * xc[0])
        ny = math.sqrt(yb[0] ** 2 + yb[1] ** 2 + yb[2] ** 2)
        yb = (yb[0] / ny, yb[1] / ny, yb[2] / ny)
        xb = (yb[1] * zb[2] - yb[2] * zb[1], yb[2] * zb[0] - yb[0] * zb[2], yb[0] * zb[1] - yb[1] * zb[0])
        self.q_sp = dcm_cols_to_quat(xb, yb, zb)
        self.thrust_vec = (an * self.mass_kg, ae * self.mass_kg, tz * self.mass_kg)

    # ----------------------------------------------------------------------------------------
    def update_attitude_rate(self, dt: float, q, w_body, R) -> list[float]:
        """Inner loops and allocation; returns commanded rotor speeds (rad/s), a list (Dynamics.step
        takes lists or arrays)."""
        if self.q_sp is None:
            return self.omega_cmd
        # Collective: the thrust vector projected on the current body -z axis (PX4 does the same:
        # less thrust while the attitude is still far off).
        fx_, fy_, fz_ = self.thrust_vec
        t_coll = -(fx_ * R[2] + fy_ * R[5] + fz_ * R[8])
        lo = COLLECTIVE_MIN_FRACTION * self.mass_kg * self.g
        # _clamp written out in this 200 Hz loop (here and below).
        t_coll = lo if t_coll < lo else self.collective_max if t_coll > self.collective_max else t_coll
        # Attitude error q_e = q^-1 (x) q_sp, shortest way.
        w0, x0, y0, z0 = q
        w1, x1, y1, z1 = self.q_sp
        ew = w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1
        ex = w0 * x1 - x0 * w1 - y0 * z1 + z0 * y1
        ey = w0 * y1 + x0 * z1 - y0 * w1 - z0 * x1
        ez = w0 * z1 - x0 * y1 + y0 * x1 - z0 * w1
        if ew < 0:
            ex, ey, ez = -ex, -ey, -ez
        ka, ky = self.k_att, self.k_att_yaw
        rmax, ymax = MC_ROLLRATE_MAX_RAD_S, MC_YAWRATE_MAX_RAD_S
        r0, r1, r2 = 2.0 * ka * ex, 2.0 * ka * ey, 2.0 * ky * ez
        rs = (
            -rmax if r0 < -rmax else rmax if r0 > rmax else r0,
            -rmax if r1 < -rmax else rmax if r1 > rmax else r1,
            -ymax if r2 < -ymax else ymax if r2 > ymax else r2,
        )
        self.rate_sp = rs
        # Rate PI -> angular acceleration -> moments (I alpha + w x I w).
        kr, ki = self.k_rate, self.k_rate_i
        ri = self.ri
        p, q_, r = w_body
        e0, e1, e2 = rs[0] - p, rs[1] - q_, rs[2] - r
        a0, a1, a2 = kr * e0 + ri[0], kr * e1 + ri[1], kr * e2 + ri[2]
        if not self.saturated:
            lim = RATE_INT_LIMIT
            i0, i1, i2 = ri[0] + ki * e0 * dt, ri[1] + ki * e1 * dt, ri[2] + ki * e2 * dt
            ri[0] = -lim if i0 < -lim else lim if i0 > lim else i0
            ri[1] = -lim if i1 < -lim else lim if i1 > lim else i1
            ri[2] = -lim if i2 < -lim else lim if i2 > lim else i2
        (I00, I01, I02), (I10, I11, I12), (I20, I21, I22) = self.inertia
        iw0 = I00 * p + I01 * q_ + I02 * r
        iw1 = I10 * p + I11 * q_ + I12 * r
        iw2 = I20 * p + I21 * q_ + I22 * r
        mom = [
            I00 * a0 + I01 * a1 + I02 * a2 + (q_ * iw2 - r * iw1),
            I10 * a0 + I11 * a1 + I12 * a2 + (r * iw0 - p * iw2),
            (I20 * a0 + I21 * a1 + I22 * a2 + (p * iw1 - q_ * iw0)) * self.yaw_moment_scale,
        ]
        thrusts = self._allocate(t_coll, mom)
        idle = self.omega_idle
        # max(omega, idle) with np.maximum's NaN rule; plain floats (see allocate).
        self.omega_cmd = [w if (w >= idle or w != w) else idle
                          for w in rm.omega_from_thrust_floats(self.profile, thrusts, self.rho)]
        return self.omega_cmd

    def allocate(self, collective_n: float, moments) -> np.ndarray:
        """Per-rotor thrusts in [0, T_max] for the wrench; on saturation roll/pitch and then yaw are
        scaled down (collective first, PX4's mixer prioritises roll/pitch over yaw likewise)."""
        return np.array(self._allocate(collective_n, moments))

    def _allocate(self, collective_n: float, moments) -> list[float]:
        """:meth:`allocate` as a list. Plain floats: n <= 12 rotors, cheaper than numpy temporaries in the
        hot loop."""
        t_max = self.t_max_each
        c0, c1, c2, c3 = self._pinv_cols
        # _clamp(x, 0, t_max) written out (this runs at 200 Hz per rotor).
        base = [0.0 if x < 0.0 else t_max if x > t_max else x for x in [a * collective_n for a in c0]]
        m0, m1, m2 = moments
        d_rp = [a * m0 + b * m1 for a, b in zip(c1, c2)]
        s_rp = _max_scale(base, d_rp, t_max)
        t = [b + s_rp * d for b, d in zip(base, d_rp)]
        d_y = [a * m2 for a in c3]
        s_y = _max_scale(t, d_y, t_max)
        self.saturated = s_rp < 1.0 or s_y < 1.0
        return [0.0 if x < 0.0 else t_max if x > t_max else x for x in [b + s_y * d for b, d in zip(t, d_y)]]


def _max_scale(base, delta, t_max: float) -> float:
    """Largest s in [0, 1] with 0 <= base + s delta <= t_max for every rotor."""
    s = 1.0
    for b, d in zip(base, delta):
        if d > 0.0:
            lim = (t_max - b) / d
        elif d < 0.0:
            lim = -b / d
        else:
            continue
        if lim < s:
            s = lim
    return s if s > 0.0 else 0.0


__all__ = [
    "MPC_XY_P", "MPC_Z_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC", "MPC_Z_VEL_P_ACC",
    "MPC_Z_VEL_I_ACC", "MPC_ACC_HOR", "MPC_ACC_UP_MAX", "MPC_ACC_DOWN_MAX", "MC_ROLL_P", "MC_YAW_P",
    "MC_ROLLRATE_MAX_RAD_S", "MC_YAWRATE_MAX_RAD_S", "RATE_GAIN_TAU_PRODUCT", "RATE_GAIN_MAX", "RATE_I_FRACTION",
    "RATE_INT_LIMIT", "COLLECTIVE_MAX_FRACTION", "COLLECTIVE_MIN_FRACTION", "IDLE_SPEED_FRACTION", "BRAKE_FRACTION",
    "Setpoint", "Controller"
]
