"""Flight regimes: where in the flight the model and the measurement disagree.

Every sample gets one *primary* regime (for colouring plots) and may also belong to
overlapping *flag* regimes (accelerating, turning, near_ground). Thresholds are named
constants; their reasons are in the comments.

Primary regimes, in order of precedence:

* ``ground_idle``   on the ground: height below ``GROUND_HEIGHT_M`` and speed below
  ``HOVER_SPEED_M_S``, or the source says not in air, or (given the model's hover power) the
  measured power is too low to carry the weight (``IDLE_POWER_FRACTION``,
  ``SPOOL_POWER_FRACTION``). The model has no ground-contact state, so these are not fitted.
* ``takeoff`` / ``landing``  climbing / descending while below ``TAKEOFF_HEIGHT_M``.
* ``climb`` / ``descent``  vertical speed beyond ``VERTICAL_SPEED_M_S``, horizontal speed below
  the cruise band.
* ``hover``          horizontal speed below ``HOVER_SPEED_M_S``.
* ``cruise_<band>_<dir>``  by horizontal speed band (``SPEED_BANDS_M_S``) and by the direction
  of the ground velocity in the body frame (fore/aft/left/right: +-45 deg sectors around body
  x/y). Without a wind estimate the ground velocity is the best guess of the air velocity the
  rotors see, so "fore" means "the vehicle flies the way its nose points".

Flags: ``accelerating`` (|horizontal acceleration| > ``ACCEL_M_S2``), ``turning`` (|yaw rate| >
``TURN_RATE_DEG_S``), ``near_ground`` (height < ``NEAR_GROUND_DIAMETERS`` rotor diameters, the
range where Cheeseman-Bennett ground effect is > 1 % of induced velocity).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .flight import FlightData, runs

#: Below this height and still: on the ground (landing gear + estimator height noise ~0.1 m).
GROUND_HEIGHT_M = 0.08
#: Measured power below this fraction of the model's hover power: the motors are not carrying
#: the weight (on the ground, spooling up, or stopped after landing while the land detector
#: still says airborne). In the air a multirotor draws >= ~90 % of hover power even descending
#: (seed 000: descend 3 m/s 136.8 W vs hover 145.3 W), so 30 % is far from any flight state.
IDLE_POWER_FRACTION = 0.3
#: Low (below TAKEOFF_HEIGHT_M), not climbing or descending, and below this fraction of hover
#: power: the weight is partly on the landing gear (spool-up before lift-off, settling after
#: touch-down). Ground effect lowers hover power by < 20 % even at z = R/2 (Cheeseman-Bennett
#: with c = 1: induced velocity x 0.75, induced power ~75 % of the total), so 70 % is below it.
SPOOL_POWER_FRACTION = 0.7
#: Horizontal speed below which the vehicle hovers (position-hold jitter is < 0.5 m/s).
HOVER_SPEED_M_S = 1.0
#: Vertical speed that counts as climbing/descending (PX4 MPC_Z_VEL_MAX_UP default 3 m/s; hold jitter < 0.3).
VERTICAL_SPEED_M_S = 0.5
#: Climb/descent below this height is takeoff/landing (PX4 MIS_TAKEOFF_ALT default 2.5 m).
TAKEOFF_HEIGHT_M = 2.5
#: Horizontal speed bands (m/s): slow below 5, medium 5-10, fast above (multirotor cruise 5-15 m/s).
SPEED_BANDS_M_S = ((HOVER_SPEED_M_S, 5.0, "slow"), (5.0, 10.0, "medium"), (10.0, math.inf, "fast"))
#: Horizontal acceleration flag; the inertial force is then > 15 % of the weight.
ACCEL_M_S2 = 1.5
#: Yaw-rate flag (deg/s); PX4 MPC_YAWRAUTO_MAX default 45 deg/s, hold jitter < 5.
TURN_RATE_DEG_S = 15.0
#: Ground effect: (R/4z)^2 > 1 % for z < 2.5 R, i.e. ~1.25 diameters; 2 diameters is a safe margin.
NEAR_GROUND_DIAMETERS = 2.0
#: A regime bias is significant when |bias| > this many standard errors (using n_eff) ...
SIGNIFICANCE_SE = 2.0
#: ... and larger than this fraction of the regime's mean measured power (5 %: below the
#: few-percent scatter a calibrated model shows between flights, seed 000 table).
SIGNIFICANCE_FRACTION = 0.05
#: Regimes with fewer samples are not reported (1 s at 10 Hz).
MIN_REGIME_SAMPLES = 10

FLAGS = ("accelerating", "turning", "near_ground")


@dataclass(frozen=True)
class Regimes:
    primary: np.ndarray              # (N,) str label
    flags: dict[str, np.ndarray]     # flag -> (N,) bool

    def masks(self) -> dict[str, np.ndarray]:
        out = {lab: self.primary == lab for lab in dict.fromkeys(self.primary.tolist())}
        out.update({k: v for k, v in self.flags.items() if v.any()})
        return out


def classify(fd: FlightData, rotor_radius_m: float, hover_power_w: float | None = None) -> Regimes:
    """Primary regime and flags of every sample. ``hover_power_w`` (the model's hover power)
    enables the idle-power rule for ``ground_idle`` (``IDLE_POWER_FRACTION``)."""
    vh = fd.speed_h_m_s
    vz = fd.climb_m_s
    h = fd.height_agl_m
    v_b = fd.vel_frd_m_s
    n = fd.n
    lab = np.full(n, "unknown", dtype=object)
    known = np.isfinite(vh) & np.isfinite(vz)
    with np.errstate(invalid="ignore"):
        grounded = known & (np.nan_to_num(h, nan=np.inf) < GROUND_HEIGHT_M) & (vh < HOVER_SPEED_M_S) & (np.abs(vz) < VERTICAL_SPEED_M_S)
        low = np.nan_to_num(h, nan=np.inf) < TAKEOFF_HEIGHT_M
        if fd.in_air is not None:
            grounded |= fd.in_air == 0.0
        if hover_power_w is not None and math.isfinite(hover_power_w):
            grounded |= fd.power_w < IDLE_POWER_FRACTION * hover_power_w
            grounded |= (known & low & (np.abs(vz) < VERTICAL_SPEED_M_S) & (vh < HOVER_SPEED_M_S)
                         & (fd.power_w < SPOOL_POWER_FRACTION * hover_power_w))
        low = np.nan_to_num(h, nan=np.inf) < TAKEOFF_HEIGHT_M
        climbing = vz > VERTICAL_SPEED_M_S
        descending = vz < -VERTICAL_SPEED_M_S
        slow = vh < HOVER_SPEED_M_S
        lab[known & slow] = "hover"
        ang = np.degrees(np.arctan2(v_b[:, 1], v_b[:, 0]))  # 0 = fore, 90 = right
        direction = np.where(np.abs(ang) <= 45, "fore", np.where(np.abs(ang) >= 135, "aft", np.where(ang > 0, "right", "left")))
        for lo, hi, band in SPEED_BANDS_M_S:
            m = known & (vh >= lo) & (vh < hi)
            lab[m] = np.char.add(f"cruise_{band}_", direction[m].astype(str)).astype(object)
        lab[known & climbing & (vh < SPEED_BANDS_M_S[0][1])] = "climb"
        lab[known & descending & (vh < SPEED_BANDS_M_S[0][1])] = "descent"
        lab[known & climbing & low] = "takeoff"
        lab[known & descending & low] = "landing"
        lab[grounded] = "ground_idle"
        acc_h = np.hypot(fd.acc_ned_m_s2[:, 0], fd.acc_ned_m_s2[:, 1])
        yaw_rate = np.degrees(np.abs(_yaw_rate(fd)))
        flags = {
            "accelerating": acc_h > ACCEL_M_S2,
            "turning": yaw_rate > TURN_RATE_DEG_S,
            "near_ground": (h < NEAR_GROUND_DIAMETERS * 2 * rotor_radius_m) & ~grounded,
        }
    return Regimes(lab.astype(str), flags)


def _yaw_rate(fd: FlightData) -> np.ndarray:
    """World yaw rate from body rates: psi_dot = (q sin(phi) + r cos(phi)) / cos(theta)."""
    R = fd.r_world_from_body
    phi = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    theta = -np.arcsin(np.clip(R[:, 2, 0], -1, 1))
    q, r = fd.rates_frd_rad_s[:, 1], fd.rates_frd_rad_s[:, 2]
    return (q * np.sin(phi) + r * np.cos(phi)) / np.cos(theta)


def lag1_autocorrelation(x: np.ndarray) -> float:
    """rho1 of a residual series, using only consecutive pairs where both are finite."""
    x = np.asarray(x, dtype=float)
    if len(x) < 3:
        return 0.0
    a, b = x[:-1], x[1:]
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3:
        return 0.0
    mu = np.nanmean(x)
    a, b = a[ok] - mu, b[ok] - mu
    den = math.sqrt(float(np.dot(a, a) * np.dot(b, b)))
    return float(np.dot(a, b) / den) if den > 0 else 0.0


#: rho1 is clipped here so n_eff stays >= n/199 (a residual that is a pure random walk would give 0).
MAX_RHO1 = 0.99


def effective_n(resid: np.ndarray) -> float:
    """n_eff = n (1 - rho1)/(1 + rho1), rho1 the lag-1 autocorrelation (AR(1) variance inflation,
    e.g. Wilks, Statistical Methods in the Atmospheric Sciences, eq. 5.12); rho1 < 0 counts as 0."""
    r = np.asarray(resid, dtype=float)
    n = int(np.isfinite(r).sum())
    rho = min(max(lag1_autocorrelation(r), 0.0), MAX_RHO1)
    return max(1.0, n * (1 - rho) / (1 + rho))


def regime_stats(fd: FlightData, regimes: Regimes, resid_w: np.ndarray, measured_w: np.ndarray, use: np.ndarray) -> list[dict]:
    """Bias, RMSE, standard error and significance per regime, with time ranges."""
    out = []
    for name, m in regimes.masks().items():
        m = m & use & np.isfinite(resid_w)
        n = int(m.sum())
        if n < MIN_REGIME_SAMPLES:
            continue
        r = resid_w[m]
        bias = float(r.mean())
        sd = float(r.std(ddof=1)) if n > 1 else math.nan
        # n_eff from the regime's residual on the uniform grid (gaps between runs break pairs)
        r_grid = np.where(m, resid_w, np.nan)
        n_eff = effective_n(r_grid)
        se = sd / math.sqrt(n_eff) if n_eff > 0 else math.nan
        mean_p = float(np.mean(measured_w[m]))
        sig = bool(abs(bias) > SIGNIFICANCE_SE * se and abs(bias) > SIGNIFICANCE_FRACTION * abs(mean_p))
        ranges = [[float(fd.t_s[a]), float(fd.t_s[b - 1])] for a, b in runs(m)]
        out.append({
            "regime": name,
            "n": n,
            "n_eff": round(n_eff, 1),
            "duration_s": round(n * fd.dt_s, 2),
            "mean_measured_w": round(mean_p, 3),
            "bias_w": round(bias, 3),
            "rmse_w": round(float(np.sqrt(np.mean(r * r))), 3),
            "mape_pct": round(float(np.mean(np.abs(r) / np.maximum(np.abs(measured_w[m]), 1e-9))) * 100, 3),
            "se_w": round(se, 3),
            "significant": sig,
            "time_ranges_s": ranges[:50],
            "n_time_ranges": len(ranges),
        })
    out.sort(key=lambda d: (not d["significant"], -abs(d["bias_w"])))
    return out


__all__ = [
    "GROUND_HEIGHT_M", "IDLE_POWER_FRACTION", "SPOOL_POWER_FRACTION", "HOVER_SPEED_M_S", "VERTICAL_SPEED_M_S",
    "TAKEOFF_HEIGHT_M", "SPEED_BANDS_M_S", "ACCEL_M_S2", "TURN_RATE_DEG_S", "NEAR_GROUND_DIAMETERS",
    "SIGNIFICANCE_SE", "SIGNIFICANCE_FRACTION", "MIN_REGIME_SAMPLES", "FLAGS", "Regimes", "classify",
    "lag1_autocorrelation", "MAX_RHO1", "effective_n", "regime_stats"
]
