"""FlightData: one flight as uniform numpy arrays, reconstructed from the log's own telemetry.

Built from any iterable of :class:`powersvc.samples.TelemetrySample` (a ``LogSource`` from
``powersvc.adapters.logs.open_log``, the simulator, a synthetic list). The samples are merged
snapshots at irregular times; we resample every channel onto one uniform grid by linear
interpolation, but only where that channel has a real sample within ``max_gap_s`` of the grid
point. Elsewhere the channel is NaN: gaps stay gaps, nothing is invented.

Acceleration and angular acceleration are *derived*: ``scipy.signal.savgol_filter`` (local
polynomial of order ``SAVGOL_POLYORDER`` over a ``SAVGOL_WINDOW_S`` window, ``deriv=1``) applied
to the resampled velocity / body rates, separately on every contiguous finite run that is at
least one window long. A run shorter than the window gives NaN derivatives. We do not use a
log's own acceleration field: the model must see the same smoothing on every source (log,
simulator, synthetic), and IMU specific force includes gravity and vibration.

Time going backwards (reboots, merged logs): samples whose time is below the running maximum
are dropped and counted in ``notes``; of samples within ``SAME_TIME_S`` of each other the later
(the more complete merged snapshot: two emitting messages in one cycle) is kept.
"""
from __future__ import annotations

import csv
import io
import logging
import math
from dataclasses import dataclass, replace
from typing import Iterable

import numpy as np
from scipy.signal import savgol_filter

from ..core import effects as fx
from ..core import rotor_model as rm
from ..core.rotation import quat_to_dcm, rotate_to_body
from ..core.rotor_model import KinematicState, attitude_for_thrust_direction
from ..samples import TelemetrySample

log = logging.getLogger(__name__)

#: Default resampling rate. 10 Hz is the velocity/position rate of PX4 logs and of our
#: simulator's LOCAL_POSITION_NED stream; faster would only interpolate.
DEFAULT_RATE_HZ = 10.0
#: A grid point further than this from a real sample of a channel is a gap (NaN). Two missed
#: 10 Hz / 5 Hz messages are tolerated (battery_status is 5 Hz in PX4 logs).
DEFAULT_MAX_GAP_S = 0.5
#: Savitzky-Golay window for the velocity derivative. 1 s spans a multirotor's translational
#: response (position-loop bandwidth ~1 Hz) while averaging 10 samples of velocity noise.
SAVGOL_WINDOW_S = 1.0
#: Two samples closer than this are one instant (MAVLink time_boot_ms has 1 ms resolution; a
#: message without its own time gets the log time shifted by an offset, off by < 1 ms).
SAME_TIME_S = 1e-3
#: Quadratic local fit: unbiased derivative for smooth manoeuvres, low noise gain.
SAVGOL_POLYORDER = 2


@dataclass(frozen=True)
class FlightData:
    """Uniformly sampled flight; every array has the sample axis first, NaN = unknown."""

    t_s: np.ndarray                 # (N,)
    vel_ned_m_s: np.ndarray         # (N, 3)
    acc_ned_m_s2: np.ndarray        # (N, 3) Savitzky-Golay derivative of vel_ned_m_s
    r_world_from_body: np.ndarray   # (N, 3, 3)
    rates_frd_rad_s: np.ndarray     # (N, 3)
    ang_acc_frd_rad_s2: np.ndarray  # (N, 3) Savitzky-Golay derivative of rates
    height_agl_m: np.ndarray        # (N,)
    alt_amsl_m: np.ndarray          # (N,)
    voltage_v: np.ndarray           # (N,)
    current_a: np.ndarray           # (N,)
    in_air: np.ndarray = None       # (N,) float 1/0/NaN (unknown)
    notes: tuple[str, ...] = ()
    source: str = ""
    #: Steady-state tables only: the heading of each row. The attitude is then not measured but
    #: the trim of whatever profile is evaluated (``trimmed_state``), so drag/wind change the tilt.
    trim_yaw_rad: np.ndarray | None = None

    # ---------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.t_s)

    @property
    def dt_s(self) -> float:
        return float(np.median(np.diff(self.t_s))) if self.n > 1 else math.nan

    @property
    def power_w(self) -> np.ndarray:
        """Measured electrical power V*I (NaN where either is unknown)."""
        return self.voltage_v * self.current_a

    @property
    def kinematics_valid(self) -> np.ndarray:
        """Samples where the model can be evaluated (all kinematic inputs known)."""
        ok = np.all(np.isfinite(self.vel_ned_m_s), axis=1) & np.all(np.isfinite(self.acc_ned_m_s2), axis=1)
        ok &= np.all(np.isfinite(self.r_world_from_body.reshape(self.n, 9)), axis=1)
        ok &= np.all(np.isfinite(self.rates_frd_rad_s), axis=1) & np.all(np.isfinite(self.ang_acc_frd_rad_s2), axis=1)
        return ok

    @property
    def valid(self) -> np.ndarray:
        """Samples usable for the discrepancy: kinematics and measured power known."""
        return self.kinematics_valid & np.isfinite(self.power_w)

    @property
    def speed_h_m_s(self) -> np.ndarray:
        return np.hypot(self.vel_ned_m_s[:, 0], self.vel_ned_m_s[:, 1])

    @property
    def climb_m_s(self) -> np.ndarray:
        """Vertical speed, up positive."""
        return -self.vel_ned_m_s[:, 2]

    @property
    def vel_frd_m_s(self) -> np.ndarray:
        return rotate_to_body(self.r_world_from_body, self.vel_ned_m_s)

    def kinematic_state(self) -> KinematicState:
        """The model input. Unknown samples are filled with a harmless hover state so the
        vectorised model runs; callers mask them out with :attr:`valid` (never use them)."""
        ok = self.kinematics_valid
        eye = np.broadcast_to(np.eye(3), (self.n, 3, 3))

        def fill(a, v=0.0):
            a = np.array(a, dtype=float)
            a[~ok] = v
            return a

        R = np.where(ok[:, None, None], np.nan_to_num(self.r_world_from_body), eye)
        return KinematicState(
            vel_ned_m_s=fill(self.vel_ned_m_s),
            acc_ned_m_s2=fill(self.acc_ned_m_s2),
            r_world_from_body=R,
            rates_frd_rad_s=fill(self.rates_frd_rad_s),
            ang_acc_frd_rad_s2=fill(self.ang_acc_frd_rad_s2),
            height_agl_m=self.height_agl_m,
            alt_amsl_m=np.where(np.isfinite(self.alt_amsl_m), self.alt_amsl_m, np.nan),
            t_s=self.t_s,
        )

    def trimmed_state(self, profile) -> KinematicState:
        """Kinematic state with the attitude trimmed for ``profile`` (steady tables)."""
        kin = self.kinematic_state()
        eff = profile.effects
        rho = rm.density_for(profile, np.zeros(self.n))
        f_req = profile.total_mass_kg * (self.acc_ned_m_s2 - np.array([0.0, 0.0, profile.airframe.g_m_s2]))
        if eff.is_on("parasite_drag"):
            v_air = fx.air_velocity(self.vel_ned_m_s, eff.get("wind", "wind_ned_m_s"), eff.is_on("wind"))
            f_req = f_req - fx.parasite_drag_force_n(rho, eff.get("parasite_drag", "drag_area_m2"), v_air)
        return replace(kin, r_world_from_body=attitude_for_thrust_direction(f_req, self.trim_yaw_rad), t_s=None)

    def subset(self, mask: np.ndarray) -> "FlightData":
        """Samples where ``mask`` is true (keeps the arrays; the grid is then not uniform)."""
        m = np.asarray(mask, dtype=bool)
        kw = {} if self.trim_yaw_rad is None else {"trim_yaw_rad": self.trim_yaw_rad[m]}
        for f in ("t_s", "vel_ned_m_s", "acc_ned_m_s2", "r_world_from_body", "rates_frd_rad_s", "ang_acc_frd_rad_s2",
                  "height_agl_m", "alt_amsl_m", "voltage_v", "current_a", "in_air"):
            kw[f] = getattr(self, f)[m]
        return replace(self, **kw)

    # ---------------------------------------------------------------------------------
    @classmethod
    def from_samples(
        cls,
        samples: Iterable[TelemetrySample],
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        max_gap_s: float = DEFAULT_MAX_GAP_S,
        savgol_window_s: float = SAVGOL_WINDOW_S,
        source: str = "",
    ) -> "FlightData":
        """Resample telemetry onto a uniform grid (see the module doc for gaps and derivatives)."""
        a, notes = _sample_rows(samples)
        t_raw = a[:, 0]
        dt = 1.0 / rate_hz
        rs = _Resampler(a, np.arange(t_raw[0], t_raw[-1] + 0.5 * dt, dt), max_gap_s)
        vel = rs.channel(_COL_VEL)
        _make_sign_continuous(a)
        R = _attitude_from_quaternions(rs.channel(_COL_Q), len(rs.grid))
        rates = rs.channel(_COL_RATES)
        height = rs.channel([_COL_HEIGHT])[:, 0]
        alt = rs.channel([_COL_ALT])[:, 0]
        volt = rs.channel([_COL_VOLTAGE])[:, 0]
        curr = rs.channel([_COL_CURRENT])[:, 0]
        in_air = rs.channel([_COL_IN_AIR])[:, 0]
        if np.all(~np.isfinite(height)):
            height = _height_from_local_position(rs.channel([_COL_POS_DOWN])[:, 0], notes)
        win = max(SAVGOL_POLYORDER + 2, int(round(savgol_window_s * rate_hz)) | 1)
        acc = _savgol_derivative(vel, win, dt)
        ang_acc = _savgol_derivative(rates, win, dt)
        fd = cls(rs.grid, vel, acc, R, rates, ang_acc, height, alt, volt, curr, in_air, tuple(notes), source)
        n_bad = int((~fd.valid).sum())
        if n_bad:
            fd = replace(fd, notes=fd.notes + (f"{n_bad} of {fd.n} grid samples lack a kinematic input or V*I (masked)",))
        return fd

    @classmethod
    def from_arrays(cls, arrays: "MeasuredArrays", *, savgol_window_s: float = SAVGOL_WINDOW_S,
                    source: str = "arrays") -> "FlightData":
        """From uniformly sampled arrays (synthetic data); derivatives as in :meth:`from_samples`."""
        t = np.asarray(arrays.t_s, dtype=float)
        dt = float(np.median(np.diff(t)))
        win = max(SAVGOL_POLYORDER + 2, int(round(savgol_window_s / dt)) | 1)
        vel = np.asarray(arrays.vel_ned_m_s, dtype=float)
        rates = np.asarray(arrays.rates_frd_rad_s, dtype=float)
        alt = np.zeros(len(t)) if arrays.alt_amsl_m is None else np.asarray(arrays.alt_amsl_m, dtype=float)
        return cls(t, vel, _savgol_derivative(vel, win, dt), np.asarray(arrays.r_world_from_body, dtype=float), rates,
                   _savgol_derivative(rates, win, dt), np.asarray(arrays.height_agl_m, dtype=float), alt,
                   np.asarray(arrays.voltage_v, dtype=float), np.asarray(arrays.current_a, dtype=float),
                   np.ones(len(t)), (), source)


@dataclass(frozen=True)
class MeasuredArrays:
    """One flight as uniformly sampled arrays (sample axis first), the input of :meth:`FlightData.from_arrays`."""

    t_s: np.ndarray                # (N,)
    vel_ned_m_s: np.ndarray        # (N, 3)
    r_world_from_body: np.ndarray  # (N, 3, 3)
    rates_frd_rad_s: np.ndarray    # (N, 3)
    height_agl_m: np.ndarray       # (N,)
    voltage_v: np.ndarray          # (N,)
    current_a: np.ndarray          # (N,)
    alt_amsl_m: np.ndarray | None = None  # (N,); None: 0


# Columns of the sample rows of from_samples (see _sample_rows).
_COL_VEL = [1, 2, 3]
_COL_Q = [4, 5, 6, 7]
_COL_RATES = [8, 9, 10]
_COL_HEIGHT, _COL_ALT, _COL_VOLTAGE, _COL_CURRENT, _COL_IN_AIR, _COL_POS_DOWN = 11, 12, 13, 14, 15, 16


def _sample_rows(samples: Iterable[TelemetrySample]) -> tuple[np.ndarray, list[str]]:
    """The samples as rows of floats in time order (columns ``_COL_*``, time first), with notes on what was
    dropped: times going backwards or not finite, and repeated time stamps (the later snapshot is kept)."""
    rows = []
    notes: list[str] = []
    t_max = -math.inf
    dropped = 0
    replaced = 0
    for s in samples:
        t = float(s.t_s)
        if not math.isfinite(t) or t < t_max:
            dropped += 1
            continue
        if t - t_max < SAME_TIME_S and rows:
            # Same time stamp twice (two emitting messages in one cycle): the later snapshot
            # is the more complete merge; keep it.
            rows.pop()
            replaced += 1
        t_max = t
        rows.append((
            t, *s.vel_ned_m_s, *s.q_wxyz, *s.rates_frd_rad_s, s.height_agl_m, s.alt_amsl_m,
            s.voltage_v, s.current_a, math.nan if s.in_air is None else float(s.in_air), s.pos_ned_m[2],
        ))
    if dropped:
        notes.append(f"dropped {dropped} samples whose time went backwards or was not finite")
        log.warning(notes[-1])
    if replaced:
        notes.append(f"{replaced} samples repeated a time stamp: the later snapshot was kept")
    if len(rows) < 2:
        raise ValueError(f"need at least 2 time-ordered samples, got {len(rows)}")
    return np.array(rows, dtype=float), notes


@dataclass(frozen=True)
class _Resampler:
    """Sample rows (time in column 0) interpolated onto a uniform grid, channel by channel."""

    rows: np.ndarray
    grid: np.ndarray
    max_gap_s: float

    def channel(self, cols) -> np.ndarray:
        """Interpolate columns onto the grid; NaN where no finite sample is within max_gap_s."""
        grid, t_raw, max_gap_s = self.grid, self.rows[:, 0], self.max_gap_s
        out = np.full((len(grid), len(cols)), np.nan)
        for j, c in enumerate(cols):
            y = self.rows[:, c]
            ok = np.isfinite(y)
            if ok.sum() < 2:
                continue
            tt, yy = t_raw[ok], y[ok]
            v = np.interp(grid, tt, yy)
            # distance from every grid point to the nearest real sample of this channel
            idx = np.clip(np.searchsorted(tt, grid), 1, len(tt) - 1)
            near = np.minimum(np.abs(grid - tt[idx - 1]), np.abs(tt[idx] - grid))
            # and the bracketing samples must not straddle a gap
            span = tt[idx] - tt[idx - 1]
            bad = (near > max_gap_s) | ((span > 2 * max_gap_s) & (grid > tt[0]) & (grid < tt[-1]))
            v[bad | (grid < tt[0] - max_gap_s) | (grid > tt[-1] + max_gap_s)] = np.nan
            out[:, j] = v
        return out


def _make_sign_continuous(rows: np.ndarray) -> None:
    """Flip the quaternion columns of the rows in place so consecutive known attitudes have a positive dot
    product (q and -q are one attitude; interpolating components needs the continuous sign)."""
    q = rows[:, _COL_Q[0]:_COL_Q[-1] + 1].copy()
    qok = np.all(np.isfinite(q), axis=1)
    if qok.any():
        qq = q[qok]
        flip = np.concatenate([[1.0], np.sign(np.einsum("ij,ij->i", qq[1:], qq[:-1]))])
        flip[flip == 0] = 1.0
        q[qok] = qq * np.cumprod(flip)[:, None]
        rows[:, _COL_Q[0]:_COL_Q[-1] + 1] = q


def _attitude_from_quaternions(qg: np.ndarray, n: int) -> np.ndarray:
    """Rotation matrices of the resampled quaternions; NaN where a component is unknown or the norm
    collapsed (components interpolated across a sign flip)."""
    qok_g = np.all(np.isfinite(qg), axis=1) & (np.linalg.norm(np.nan_to_num(qg), axis=1) > 0.5)
    R = np.full((n, 3, 3), np.nan)
    if qok_g.any():
        R[qok_g] = quat_to_dcm(qg[qok_g])
    return R


def _height_from_local_position(z: np.ndarray, notes: list[str]) -> np.ndarray:
    """No height above ground: the local-frame height above the first position (home), as PX4 does for
    landing detection without a rangefinder; noted. All NaN when the position is unknown too."""
    height = np.full(len(z), np.nan)
    if np.isfinite(z).any():
        z0 = z[np.isfinite(z)][0]
        height = -(z - z0)
        notes.append("height_agl_m from local position relative to the first sample (no rangefinder/home height)")
    return height


def _savgol_derivative(x: np.ndarray, window: int, dt: float) -> np.ndarray:
    """d/dt of (N, k) columns, by Savitzky-Golay on each finite run >= window; NaN elsewhere."""
    out = np.full_like(x, np.nan, dtype=float)
    ok = np.all(np.isfinite(x), axis=1)
    for start, stop in runs(ok):
        if stop - start >= window:
            out[start:stop] = savgol_filter(x[start:stop], window, SAVGOL_POLYORDER, deriv=1, delta=dt, axis=0, mode="interp")
    return out


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges where ``mask`` is true."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


# ------------------------------------------------------------------------------------------
# Synthetic flight for tests and demonstrations: an analytic trajectory flown by a "truth"
# profile. Kept here (not in tests) so docs and benchmarks can build the same flight.
@dataclass(frozen=True)
class Leg:
    """Move to (north, east, up) in ``duration_s`` (quintic, zero velocity/acceleration at
    both ends), then hold for ``hold_s``; ``yaw_deg`` is the heading reached at the end."""

    north_m: float
    east_m: float
    up_m: float
    duration_s: float
    hold_s: float = 0.0
    yaw_deg: float | None = None


def rich_legs() -> list[Leg]:
    """Hovers at several heights (incl. < 1 m), climbs/descents, fast legs in 4 body
    directions (the heading is kept north), accelerations and turns. ~245 s."""
    return [
        Leg(0, 0, 0.12, 3, 22),         # skim hover 12 cm (strong ground effect)
        Leg(0, 0, 0.30, 2, 20),         # low hover 30 cm
        Leg(0, 0, 0.7, 2, 12),
        Leg(0, 0, 10, 5, 12),           # climb, hover at 10 m
        Leg(0, 0, 30, 8, 8),            # fast climb
        Leg(120, 0, 30, 12, 4),         # fast forward (north, heading north)
        Leg(0, 0, 30, 12, 4),           # fast backward
        Leg(0, 90, 30, 10, 4),          # fast right (east)
        Leg(0, -20, 30, 10, 4),         # fast left
        Leg(0, -20, 30, 6, 6, yaw_deg=180),   # turn in place
        Leg(60, 30, 20, 12, 4, yaw_deg=90),   # diagonal, descending, turning
        Leg(0, 0, 20, 10, 4, yaw_deg=0),
        Leg(0, 0, 4, 6, 10),            # descent
        Leg(0, 0, 0.12, 6, 18),         # back to skim
        Leg(0, 0, 0.0, 3, 5),           # land
    ]


def _quintic(s):
    return 10 * s**3 - 15 * s**4 + 6 * s**5, (30 * s**2 - 60 * s**3 + 30 * s**4), (60 * s - 180 * s**2 + 120 * s**3)


def synthetic_trajectory(legs: list[Leg] | None = None, rate_hz: float = DEFAULT_RATE_HZ, start_up_m: float = 0.0):
    """Analytic position/velocity/acceleration (NED) and yaw of the leg sequence."""
    legs = rich_legs() if legs is None else legs
    dt = 1.0 / rate_hz
    segs = []
    p0 = np.array([0.0, 0.0, -start_up_m])
    yaw0 = 0.0
    t0 = 0.0
    for leg in legs:
        p1 = np.array([leg.north_m, leg.east_m, -leg.up_m])
        yaw1 = yaw0 if leg.yaw_deg is None else math.radians(leg.yaw_deg)
        segs.append((t0, leg.duration_s, p0, p1, yaw0, yaw1))
        t0 += leg.duration_s
        segs.append((t0, leg.hold_s, p1, p1, yaw1, yaw1))
        t0 += leg.hold_s
        p0, yaw0 = p1, yaw1
    t = np.arange(0.0, t0, dt)
    pos = np.zeros((len(t), 3))
    vel = np.zeros((len(t), 3))
    acc = np.zeros((len(t), 3))
    yaw = np.zeros(len(t))
    for ts, d, pa, pb, ya, yb in segs:
        m = (t >= ts) & (t < ts + d)
        if not m.any() or d <= 0:
            continue
        s = (t[m] - ts) / d
        f, fd, fdd = _quintic(s)
        pos[m] = pa + np.outer(f, pb - pa)
        vel[m] = np.outer(fd / d, pb - pa)
        acc[m] = np.outer(fdd / d**2, pb - pa)
        yaw[m] = ya + f * (yb - ya)
    return t, pos, vel, acc, yaw


@dataclass(frozen=True)
class MeasurementNoise:
    """1-sigma Gaussian noise added to what a synthetic flight "measures" (seeded, see synthetic_flight)."""

    power_noise_w: float = 2.0
    vel_noise_m_s: float = 0.03
    att_noise_rad: float = 0.003
    rate_noise_rad_s: float = 0.01


def synthetic_flight(truth_profile, *, legs: list[Leg] | None = None, rate_hz: float = DEFAULT_RATE_HZ,
                     seed: int = 0, noise: MeasurementNoise = MeasurementNoise(), voltage_v: float = 15.2):
    """A flight of ``truth_profile`` along the legs, measured with seeded Gaussian ``noise``.

    The attitude is what the truth vehicle needs (thrust along mass*(acc - g) minus the truth's
    drag against the truth's wind: differential flatness), so a model missing drag or wind sees
    the right tilt but the wrong force. Truth power comes from ``maneuver_power(truth, ...)`` on
    the noise-free trajectory; the noise is added afterwards to what is "measured".
    Returns (FlightData, truth_power_w).
    """
    rng = np.random.default_rng(seed)
    t, pos, vel, acc, yaw = synthetic_trajectory(legs, rate_hz)
    height = np.maximum(-pos[:, 2], 0.0)
    R = _flat_attitude(truth_profile, vel, acc, yaw)
    rates = body_rates_from_dcm(R, t)
    truth = rm.maneuver_power(truth_profile, KinematicState(vel, acc, R, rates, None, height, np.zeros(len(t)), t))
    p_true = truth.total_power_w
    # measured
    p_meas = p_true + rng.normal(0.0, noise.power_noise_w, len(t))
    v_meas = vel + rng.normal(0.0, noise.vel_noise_m_s, vel.shape)
    dR = _small_rotations(rng.normal(0.0, noise.att_noise_rad, (len(t), 3)))
    R_meas = R @ dR
    rates_meas = rates + rng.normal(0.0, noise.rate_noise_rad_s, rates.shape)
    volt = np.full(len(t), voltage_v)
    fd = FlightData.from_arrays(MeasuredArrays(t, v_meas, R_meas, rates_meas, height, volt, p_meas / volt),
                                source="synthetic")
    return fd, p_true


def _flat_attitude(truth_profile, vel: np.ndarray, acc: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """The attitude the truth vehicle flies the trajectory with (differential flatness: thrust along
    mass*(acc - g) minus the truth's drag against the truth's wind)."""
    eff = truth_profile.effects
    g = truth_profile.airframe.g_m_s2
    v_air = fx.air_velocity(vel, eff.get("wind", "wind_ned_m_s"), eff.is_on("wind"))
    rho = rm.density_for(truth_profile, np.zeros(len(vel)))
    f_req = truth_profile.total_mass_kg * (acc - np.array([0.0, 0.0, g]))
    if eff.is_on("parasite_drag"):
        f_req = f_req - fx.parasite_drag_force_n(rho, eff.get("parasite_drag", "drag_area_m2"), v_air)
    return attitude_for_thrust_direction(f_req, yaw)


def body_rates_from_dcm(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Body rates from an attitude history: vee(R^T dR/dt), central differences."""
    dR = np.gradient(R, t, axis=0)
    W = np.einsum("nji,njk->nik", R, dR)
    return np.stack([0.5 * (W[:, 2, 1] - W[:, 1, 2]), 0.5 * (W[:, 0, 2] - W[:, 2, 0]), 0.5 * (W[:, 1, 0] - W[:, 0, 1])], axis=1)


def _small_rotations(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues formula for rotation vectors (N, 3)."""
    th = np.linalg.norm(rotvec, axis=1)[:, None, None]
    k = rotvec / np.maximum(np.linalg.norm(rotvec, axis=1, keepdims=True), 1e-300)
    K = np.zeros((len(rotvec), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


__all__ = ["FlightData", "MeasuredArrays", "MeasurementNoise", "steady_table_flight", "Leg", "rich_legs", "synthetic_trajectory", "synthetic_flight", "body_rates_from_dcm", "runs",
           "DEFAULT_RATE_HZ", "DEFAULT_MAX_GAP_S", "SAVGOL_WINDOW_S", "SAVGOL_POLYORDER"]


# ------------------------------------------------------------------------------------------
# Steady-state table input (docs/reference.md §6 format): one row per steady manoeuvre.
#: Body direction of travel -> heading relative to the velocity (north): flying "aft" means the
#: nose points south while moving north.
_DIRECTION_YAW_RAD = {"fore": 0.0, "aft": math.pi, "right": -math.pi / 2, "left": math.pi / 2, "none": 0.0}
STEADY_COLUMNS = ("maneuver", "speed_h_m_s", "climb_m_s", "direction", "total_w")


def steady_table_flight(text: str, profile, *, source: str = "steady table") -> FlightData:
    """A FlightData from a CSV table of steady manoeuvres.

    Columns (header required): ``maneuver, speed_h_m_s, climb_m_s, direction, total_w`` and
    optionally ``yaw_rate_deg_s`` and ``height_agl_m``. ``direction`` is the body direction of
    travel (fore/aft/left/right, or none in hover/vertical flight). Each row becomes one sample
    at t = row index (s), so alternate rows are fit / held out. The attitude is the trim of the
    profile being evaluated (the table has no attitude; see ``trimmed_state``), acceleration is zero (steady), the power is
    ``total_w`` (voltage and current are not in the table: V = 1, I = P, flagged in notes).
    Rows with a non-numeric or missing value are skipped and counted in ``notes``.
    """

    rows = list(csv.DictReader(io.StringIO(text)))
    if not rows:
        raise ValueError(f"{source}: empty table")
    missing = [c for c in STEADY_COLUMNS if c not in rows[0]]
    if missing:
        raise ValueError(f"{source}: missing column(s) {', '.join(missing)}; need {', '.join(STEADY_COLUMNS)}")
    good = []
    skipped = 0
    for r in rows:
        try:
            vals = (float(r["speed_h_m_s"]), float(r["climb_m_s"]), float(r["total_w"]),
                    math.radians(float(r.get("yaw_rate_deg_s") or 0.0)), float(r.get("height_agl_m") or "nan"))
            d = (r["direction"] or "none").strip().lower()
            if d not in _DIRECTION_YAW_RAD or not all(math.isfinite(v) for v in vals[:4]):
                raise ValueError(d)
        except (TypeError, ValueError):
            skipped += 1
            continue
        good.append((r["maneuver"], *vals, d))
    if len(good) < 2:
        raise ValueError(f"{source}: fewer than 2 usable rows")
    n = len(good)
    speed = np.array([g[1] for g in good])
    climb = np.array([g[2] for g in good])
    power = np.array([g[3] for g in good])
    yaw_rate = np.array([g[4] for g in good])
    height = np.array([g[5] for g in good])
    yaw = np.array([_DIRECTION_YAW_RAD[g[6]] for g in good])
    # steady_state flies north with heading yaw; rotate so the velocity stays north and the body
    # sees it from the stated direction
    vel = np.stack([speed, np.zeros(n), -climb], axis=1)
    R = attitude_for_thrust_direction(np.broadcast_to(np.array([0.0, 0.0, -1.0]), (n, 3)), yaw)  # replaced by the trim
    rates = np.stack([np.zeros(n), np.zeros(n), yaw_rate], axis=1)
    notes = ["steady table: attitude is the profile's trim, acceleration 0; voltage/current not given (V = 1, I = P)"]
    if skipped:
        notes.append(f"skipped {skipped} row(s) with missing or non-numeric values")
    return FlightData(np.arange(n, dtype=float), vel, np.zeros((n, 3)), R, rates, np.zeros((n, 3)), height,
                      np.zeros(n), np.ones(n), power, np.ones(n), tuple(notes), source, trim_yaw_rad=yaw)
