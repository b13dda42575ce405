"""Calibration and effect search: fit catalog coefficients to one flight.

Every fit is ``scipy.optimize.least_squares`` on measured minus model electrical power (W),
bounded by the catalog's ``ParamSpec`` lo/hi. Confidence intervals come from the Jacobian at
the optimum, scaled by the residual variance and by n / n_eff, where
n_eff = n (1 - rho1)/(1 + rho1) accounts for the lag-1 autocorrelation rho1 of the residual
(a 10 Hz power residual is far from white; without this the intervals would be too narrow).

Effect search (:func:`search_effects`): on a *fit* part of the flight (alternate blocks of
``BLOCK_S``, so every regime lands in both parts) every candidate — each catalog effect the
profile lacks, and the coefficients of each effect it has — is fitted (jointly with the
effects found in earlier rounds); candidates are ranked by BIC = n_eff ln(RSS/n) + k ln(n_eff);
a re-fit of an existing coefficient also pays a prior penalty (``PRIOR_REL_SD``);
the winner is kept only if it passes all three named thresholds (``MIN_DELTA_BIC``,
``MIN_HELDOUT_GAIN`` and ``MIN_HELDOUT_LR`` on the held-out part, and a CI excluding the null value). Repeat until
nothing passes.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ..core import battery as bat
from ..core import effects as fx
from ..core import rotor_model as rm
from ..core.profile import Profile
from .flight import FlightData
from .regimes import Regimes, classify, effective_n, lag1_autocorrelation

log = logging.getLogger(__name__)

#: 95 % two-sided normal quantile for the confidence intervals.
CI_Z = 1.959964
#: Kass & Raftery (1995): delta BIC > 10 is "very strong" evidence.
MIN_DELTA_BIC = 10.0
#: The winner must cut the held-out RMSE by at least this fraction: below 1 % a term is not
#: worth carrying even when it is real.
MIN_HELDOUT_GAIN = 0.01
#: ...and the held-out evidence must be as strong as the fit's: the Gaussian log-likelihood ratio
#: on the held-out part, n_eff ln(SSE_before / SSE_after) (n_eff of the held-out residuals), above
#: the same "very strong" 10 (nothing is fitted there, so no penalty). A relative-RMSE threshold
#: alone misses effects confined to one regime (ground effect in a low hover: a few % of the
#: flight's RMSE) and passes diffuse noise-fitting on long flights; the likelihood ratio does neither.
MIN_HELDOUT_LR = 10.0
#: Alternating fit/held-out block length. 20 s holds several manoeuvres of a typical mission;
#: shortened for short flights so each part has >= MIN_BLOCKS_PER_PART blocks.
BLOCK_S = 20.0
MIN_BLOCKS_PER_PART = 3
#: Wind components are bounded here (catalog spec is unbounded): beyond 25 m/s a multirotor cannot hold position.
WIND_BOUND_M_S = 25.0
#: A winner whose delta BIC beats the runner-up's by less than this is reported as ambiguous
#: with it (Kass & Raftery 1995: a BIC difference < 2 is "not worth more than a bare mention").
AMBIGUOUS_DELTA_BIC = 2.0
#: Rounds of the effect search (each adds one effect).
MAX_ROUNDS = 4
#: Parameters the search/calibration never fits: shapes of a term rather than its size, and
#: switches. (advance_ratio_coeff and solidity change blade_profile's shape, not its size.)
NOT_FITTED = {("blade_profile", "advance_ratio_coeff"), ("blade_profile", "solidity")}
#: Effects that cannot be added as a candidate: alternatives to the induced/rotor-drag pair that
#: ``build_effect_config`` requires exactly one of; battery_resistance acts on voltage, not power.
NOT_CANDIDATES = {"induced", "rotor_drag_torque", "battery_resistance"}
#: Typical size of each parameter (x_scale for the optimiser; also the start offset from the null).
PARAM_SCALE = {
    ("induced", "induced_power_factor"): 0.2,
    ("blade_profile", "cd0"): 0.01,
    ("parasite_drag", "drag_area_m2"): 0.03,
    ("ground_effect", "coefficient"): 1.0,
    ("wind", "wind_ned_m_s"): 3.0,
    ("payload_mass", "payload_kg"): 0.3,
    ("avionics_load", "power_w"): 10.0,
    ("motor_copper_loss", "resistance_scale"): 0.5,
    ("battery_resistance", "r0_scale"): 0.5,
}
#: A re-fit of a coefficient the profile already has is scored with a Gaussian prior centred
#: on the profile's value, sd = PRIOR_REL_SD x max(|value|, typical scale): the profile's
#: coefficients come from datasheets/literature/calibration, known to ~25 % (e.g. cd0 "typical
#: 0.01-0.02", Leishman 2006). Without it a re-fit (cd0 doubling) can mimic a missing constant
#: load as well as the load itself; with it, an implausible move of a known coefficient costs
#: -2 ln prior = ((x - x0)/sd)^2 BIC units.
PRIOR_REL_SD = 0.25
#: Capacity is fitted from the voltage only when the flight drew at least this fraction of it
#: (below, the OCV drop is within the OCV-table uncertainty and capacity is not identifiable).
CAPACITY_FIT_MIN_FRACTION = 0.15


@dataclass(frozen=True)
class FreeParam:
    effect_id: str
    name: str
    index: int | None  # component of a tuple parameter (wind north/east)
    lo: float
    hi: float
    null: float        # value that means "no effect" (or the current value for a refit)
    scale: float

    @property
    def key(self) -> str:
        return f"{self.effect_id}.{self.name}" + ("" if self.index is None else f"[{self.index}]")


def effect_params(profile: Profile, effect_id: str, *, refit: bool) -> list[FreeParam]:
    """Free parameters of one effect. ``refit``: the null is the profile's current value."""
    spec = fx.CATALOG[effect_id]
    out = []
    for pname, ps in spec.params.items():
        if (effect_id, pname) in NOT_FITTED:
            continue
        cur = profile.effects.get(effect_id, pname)
        scale = PARAM_SCALE.get((effect_id, pname), 1.0)
        if isinstance(ps.default, tuple):
            # wind: north and east only (a vertical wind is indistinguishable from a climb-rate bias)
            for i in (0, 1):
                null = float(cur[i]) if refit else 0.0
                out.append(FreeParam(effect_id, pname, i, -WIND_BOUND_M_S, WIND_BOUND_M_S, null, scale))
        else:
            null = float(cur) if refit else _null_value(effect_id, pname, ps)
            out.append(FreeParam(effect_id, pname, None, float(ps.lo), float(ps.hi), null, scale))
    return out


def _null_value(effect_id, pname, ps) -> float:
    # Multiplicative coefficients whose "absent" value is 0 (ground-effect scale, copper-loss
    # scale); additive ones too (payload, avionics, drag area, cd0).
    return float(min(max(0.0, ps.lo), ps.hi))


def apply_params(profile: Profile, params: list[FreeParam], x, enable=()) -> Profile:
    """Profile with ``enable`` switched on and the free parameters set to ``x``."""
    upd: dict[str, dict] = {}
    for p, v in zip(params, x):
        d = upd.setdefault(p.effect_id, {})
        if p.index is None:
            d[p.name] = float(v)
        else:
            cur = list(d.get(p.name, profile.effects.get(p.effect_id, p.name)))
            cur[p.index] = float(v)
            d[p.name] = tuple(cur)
    enabled = list(profile.effects.enabled) + [e for e in enable if not profile.effects.is_on(e)]
    return profile.with_effects(enabled=enabled, **upd)


def model_power_w(profile: Profile, fd: FlightData, kin: rm.KinematicState | None = None) -> np.ndarray:
    """Model electrical power on the flight's own trajectory; NaN where the kinematics are unknown."""
    kin = fd.kinematic_state() if kin is None else kin
    if fd.trim_yaw_rad is not None:
        kin = fd.trimmed_state(profile)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        p = rm.maneuver_power(profile, kin).total_power_w
    return np.where(fd.kinematics_valid, p, np.nan)


def hover_power_w(profile: Profile) -> float:
    """Model power in steady hover out of ground effect at sea level."""
    return float(rm.maneuver_power(profile, rm.steady_state(profile, 0.0, 0.0)).total_power_w)


def regimes_for(profile: Profile, fd: FlightData) -> Regimes:
    return classify(fd, profile.rotor.radius_m, hover_power_w(profile))


def fit_mask_for(fd: FlightData, regimes: Regimes | None = None) -> np.ndarray:
    """Samples used to fit power: valid, and not on the ground (the model has no ground-contact
    state: on the ground the motors idle and do not carry the weight)."""
    m = fd.valid.copy()
    if regimes is not None:
        m &= regimes.primary != "ground_idle"
    return m


def interleaved_blocks(fd: FlightData, block_s: float = BLOCK_S) -> tuple[np.ndarray, np.ndarray, float]:
    """(fit part, held-out part, block length): alternate blocks of ``block_s`` (even -> fit)."""
    dur = float(fd.t_s[-1] - fd.t_s[0]) if fd.n > 1 else 0.0
    b = min(block_s, max(dur / (2 * MIN_BLOCKS_PER_PART), 2 * fd.dt_s if fd.n > 1 else 1.0))
    k = np.floor((fd.t_s - fd.t_s[0]) / b).astype(int)
    fit = (k % 2) == 0
    return fit, ~fit, b


# --------------------------------------------------------------------------------------------
@dataclass
class FitResult:
    params: list[FreeParam]
    x: np.ndarray
    stderr: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    profile: Profile
    predicted_w: np.ndarray
    rss_w2: float
    n: int
    n_eff: float
    rho1: float
    rmse_w: float
    mape_pct: float
    r2: float
    success: bool
    message: str
    enable: tuple[str, ...] = ()

    def table(self) -> list[dict]:
        return [
            {"param": p.key, "value": float(v), "stderr": float(s), "ci_low": float(lo), "ci_high": float(hi),
             "bound_lo": p.lo, "bound_hi": p.hi, "at_bound": bool(np.isclose(v, p.lo) or np.isclose(v, p.hi))}
            for p, v, s, lo, hi in zip(self.params, self.x, self.stderr, self.ci_low, self.ci_high)
        ]


def quality(measured, predicted, mask) -> dict:
    """RMSE [W], MAPE [%], R^2 and bias [W] on ``mask``."""
    m = mask & np.isfinite(measured) & np.isfinite(predicted)
    if not m.any():
        return {"n": 0, "rmse_w": math.nan, "mape_pct": math.nan, "r2": math.nan, "bias_w": math.nan}
    r = measured[m] - predicted[m]
    ss_tot = float(np.sum((measured[m] - measured[m].mean()) ** 2))
    return {
        "n": int(m.sum()),
        "rmse_w": float(np.sqrt(np.mean(r * r))),
        "mape_pct": float(np.mean(np.abs(r) / np.maximum(np.abs(measured[m]), 1e-9)) * 100.0),
        "r2": float(1.0 - np.sum(r * r) / ss_tot) if ss_tot > 0 else math.nan,
        "bias_w": float(r.mean()),
    }


def _start_point(params: list[FreeParam], x0) -> np.ndarray:
    """The optimiser's start: ``x0``, or the nulls moved off a bound (a null at a bound has a one-sided
    finite-difference Jacobian)."""
    if x0 is None:
        lo = np.array([p.lo for p in params])
        scale = np.array([p.scale for p in params])
        x0 = np.array([p.null for p in params], dtype=float)
        x0 = x0 + np.where(x0 - lo < 0.1 * scale, 0.1 * scale, 0.0)
    return x0


def _best_least_squares(resid, starts: list, params: list[FreeParam]):
    """``least_squares`` from every start inside the bounds; the lowest cost wins (the first on a tie)."""
    lo = np.array([p.lo for p in params])
    hi = np.array([p.hi for p in params])
    scale = np.array([p.scale for p in params])
    best = None
    for start in starts:
        start = np.clip(np.asarray(start, dtype=float), lo + 1e-9 * scale, hi - 1e-9 * scale)
        res = least_squares(resid, start, bounds=(lo, hi), x_scale=scale, method="trf", xtol=1e-8, ftol=1e-10, max_nfev=200)
        if best is None or res.cost < best.cost:
            best = res
    return best


def _parameter_stderr(res, n_grid: int, mask: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """Standard errors of the optimum (Jacobian covariance scaled by n / n_eff, see the module doc), with
    n_eff, rho1 and the RSS of the residual ``res.fun`` on ``mask``."""
    r = res.fun
    n = len(r)
    k = len(res.x)
    r_grid = np.full(n_grid, np.nan)
    r_grid[mask] = r
    rho1 = lag1_autocorrelation(r_grid)
    n_eff = effective_n(r_grid)
    rss = float(r @ r)
    s2 = rss / max(n - k, 1)
    J = res.jac
    cov = np.linalg.pinv(J.T @ J) * s2 * (n / n_eff)
    return np.sqrt(np.maximum(np.diag(cov), 0.0)), n_eff, rho1, rss


def fit_params(profile: Profile, fd: FlightData, params: list[FreeParam], mask: np.ndarray, *, enable=(),
               x0=None, kin=None, starts: list | None = None) -> FitResult:
    """Least-squares fit of ``params`` (with ``enable`` switched on) to measured power on ``mask``, from ``x0``
    (default: the nulls) and any further ``starts``."""
    kin = fd.kinematic_state() if kin is None else kin
    meas = fd.power_w
    m = mask & np.isfinite(meas) & fd.kinematics_valid

    def resid(x):
        prof = apply_params(profile, params, x, enable)
        return (meas - model_power_w(prof, fd, kin))[m]

    res = _best_least_squares(resid, [_start_point(params, x0)] + list(starts or []), params)
    se, n_eff, rho1, rss = _parameter_stderr(res, fd.n, m)
    prof = apply_params(profile, params, res.x, enable)
    pred = model_power_w(prof, fd, kin)
    q = quality(meas, pred, m)
    return FitResult(params, res.x, se, res.x - CI_Z * se, res.x + CI_Z * se, prof, pred, rss, len(res.fun), n_eff,
                     rho1, q["rmse_w"], q["mape_pct"], q["r2"], bool(res.success), str(res.message), tuple(enable))


# --------------------------------------------------------------------------------------------
def calibratable_params(profile: Profile) -> list[FreeParam]:
    """Coefficients of the power terms the profile already has on."""
    out: list[FreeParam] = []
    for eid in profile.effects.enabled:
        if eid == "battery_resistance":
            continue
        out.extend(effect_params(profile, eid, refit=True))
    return out


@dataclass
class CalibrationResult:
    power: FitResult | None
    battery: dict | None
    profile: Profile
    quality_before: dict
    quality_after: dict
    notes: list[str] = field(default_factory=list)


def calibrate(profile: Profile, fd: FlightData, *, fit_battery: bool = True) -> CalibrationResult:
    """Fit the coefficients of the terms the profile has on to one flight (power; then the
    battery's R0 scale, and capacity when identifiable, from the voltage)."""
    regimes = regimes_for(profile, fd)
    mask = fit_mask_for(fd, regimes)
    notes: list[str] = []
    kin = fd.kinematic_state()
    before = quality(fd.power_w, model_power_w(profile, fd, kin), mask)
    params = calibratable_params(profile)
    power_fit = None
    prof = profile
    if params and mask.sum() > 2 * len(params):
        x0 = np.array([p.null for p in params])
        power_fit = fit_params(profile, fd, params, mask, x0=x0, kin=kin)
        prof = power_fit.profile
        for row in power_fit.table():
            if row["at_bound"]:
                notes.append(f"{row['param']} ended at a bound ({row['value']:.4g}): the flight does not constrain it well")
    else:
        notes.append("no power coefficients to fit (no effect with coefficients on, or too few valid samples)")
    after = quality(fd.power_w, model_power_w(prof, fd, kin), mask)
    bfit = None
    if fit_battery:
        bfit, prof, bnotes = calibrate_battery(prof, fd)
        notes.extend(bnotes)
    return CalibrationResult(power_fit, bfit, prof, before, after, notes)


def predict_voltage_v(profile: Profile, fd: FlightData, soc0: float | None = None) -> np.ndarray:
    """Terminal voltage of the profile's battery driven by the *measured* current (NaN where the
    current is unknown; the charge integral bridges such gaps by linear interpolation)."""
    cur = np.asarray(fd.current_a, dtype=float)
    ok = np.isfinite(cur)
    if ok.sum() < 2:
        return np.full(fd.n, np.nan)
    cur_f = np.interp(fd.t_s, fd.t_s[ok], cur[ok])
    b = profile.battery
    if soc0 is None:
        soc0 = initial_soc_from_voltage(profile, fd)
    state = bat.initial_state(b, soc0)
    out = np.empty(fd.n)
    dts = np.diff(fd.t_s, append=fd.t_s[-1])
    for i in range(fd.n):
        state, v = bat.step_current(b, state, cur_f[i], float(dts[i]), effects=profile.effects)
        out[i] = float(v)
    return np.where(ok, out, np.nan)


def initial_soc_from_voltage(profile: Profile, fd: FlightData) -> float:
    """SoC whose OCV matches the first known voltage plus the R0 drop at its current."""
    v = fd.voltage_v
    ok = np.isfinite(v)
    if not ok.any():
        return float(profile.battery.initial_soc)
    i = int(np.flatnonzero(ok)[0])
    c = fd.current_a[i] if np.isfinite(fd.current_a[i]) else 0.0
    ocv = v[i] + profile.battery.r0_ohm * c
    soc_t, v_t = profile.battery.ocv_table
    return float(np.clip(np.interp(ocv, v_t, soc_t), 0.0, 1.0))


def calibrate_battery(profile: Profile, fd: FlightData):
    """Fit initial SoC, R0 scale (if battery_resistance is on) and capacity (if identifiable)
    to the measured voltage under the measured current. Returns (table or None, profile, notes)."""
    notes: list[str] = []
    v = fd.voltage_v
    ok = np.isfinite(v) & np.isfinite(fd.current_a)
    if ok.sum() < 20:
        return None, profile, ["battery: too few samples with voltage and current; not fitted"]
    drawn_ah = float(np.trapezoid(np.nan_to_num(fd.current_a), fd.t_s) / 3600.0)
    fit_cap = drawn_ah > CAPACITY_FIT_MIN_FRACTION * profile.battery.capacity_ah
    if not fit_cap:
        notes.append(f"battery capacity not fitted: the flight drew {drawn_ah:.3f} Ah, < {CAPACITY_FIT_MIN_FRACTION:.0%} "
                     f"of {profile.battery.capacity_ah} Ah")
    r0_on = profile.effects.is_on("battery_resistance")
    names = ["initial_soc"] + (["r0_scale"] if r0_on else []) + (["capacity_ah"] if fit_cap else [])
    x0 = [initial_soc_from_voltage(profile, fd)] + ([profile.effects.get("battery_resistance", "r0_scale")] if r0_on else []) \
        + ([profile.battery.capacity_ah] if fit_cap else [])
    lo = [0.0] + ([0.0] if r0_on else []) + ([0.1 * profile.battery.capacity_ah] if fit_cap else [])
    hi = [1.0] + ([20.0] if r0_on else []) + ([10.0 * profile.battery.capacity_ah] if fit_cap else [])

    def build(x):
        d = dict(zip(names, x))
        p = profile
        if r0_on:
            p = p.with_effects(battery_resistance={"r0_scale": float(d["r0_scale"])})
        if fit_cap:
            p = p.replace("battery", capacity_ah=float(d["capacity_ah"]))
        return p, float(d["initial_soc"])

    def resid(x):
        p, s0 = build(x)
        return (v - predict_voltage_v(p, fd, s0))[ok]

    x0 = np.clip(x0, np.array(lo) + 1e-6, np.array(hi) - 1e-6)
    res = least_squares(resid, x0, bounds=(lo, hi), method="trf", max_nfev=60)
    r = res.fun
    r_grid = np.full(fd.n, np.nan)
    r_grid[ok] = r
    n, n_eff = len(r), effective_n(r_grid)
    s2 = float(r @ r) / max(n - len(names), 1)
    cov = np.linalg.pinv(res.jac.T @ res.jac) * s2 * n / n_eff
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    prof, _ = build(res.x)
    for nm, x, a, b in zip(names, res.x, lo, hi):
        if np.isclose(x, a) or np.isclose(x, b):
            notes.append(f"battery {nm} ended at a bound ({x:.4g}): the voltage does not constrain it")
    v0 = predict_voltage_v(profile, fd)
    table = {
        "params": [{"param": nm, "value": float(x), "stderr": float(s), "ci_low": float(x - CI_Z * s), "ci_high": float(x + CI_Z * s)}
                   for nm, x, s in zip(names, res.x, se)],
        "voltage_rmse_before_v": float(np.sqrt(np.nanmean((v - v0)[ok] ** 2))),
        "voltage_rmse_after_v": float(np.sqrt(np.mean(r * r))),
        "n": n, "n_eff": n_eff, "drawn_ah": drawn_ah,
    }
    return table, prof, notes


# --------------------------------------------------------------------------------------------
@dataclass
class Candidate:
    id: str
    kind: str                 # "missing" (effect switched on) or "refit" (coefficient of an effect it has)
    params: list[FreeParam]   # the candidate's own parameters
    fit: FitResult | None = None
    delta_bic: float = math.nan
    heldout_rmse_before_w: float = math.nan
    heldout_rmse_after_w: float = math.nan
    excludes_null: bool = False
    significant: bool = False
    prior_penalty: float = 0.0
    heldout_lr: float = 0.0

    def summary(self) -> dict:
        k = len(self.params)
        have = self.fit is not None and k > 0  # a switch-only effect (climb_power, air_density) has no coefficient
        x = self.fit.x[len(self.fit.x) - k:] if have else []
        lo = self.fit.ci_low[len(self.fit.x) - k:] if have else []
        hi = self.fit.ci_high[len(self.fit.x) - k:] if have else []
        one = k == 1
        return {
            "id": self.id,
            "kind": self.kind,
            "params": [p.key for p in self.params],
            "coefficient": float(x[0]) if one else [float(v) for v in x],
            "ci_low": float(lo[0]) if one else [float(v) for v in lo],
            "ci_high": float(hi[0]) if one else [float(v) for v in hi],
            "null_value": self.params[0].null if one else [p.null for p in self.params],
            "delta_bic": float(self.delta_bic),
            "heldout_rmse_before_w": float(self.heldout_rmse_before_w),
            "heldout_rmse_after_w": float(self.heldout_rmse_after_w),
            "heldout_gain": float(1 - self.heldout_rmse_after_w / self.heldout_rmse_before_w) if self.heldout_rmse_before_w > 0 else math.nan,
            "heldout_lr": float(self.heldout_lr),
            "excludes_null": bool(self.excludes_null),
            "prior_penalty": float(self.prior_penalty),
            "significant": bool(self.significant),
        }


def candidates_for(profile: Profile, exclude=()) -> list[Candidate]:
    out = []
    for eid, spec in fx.CATALOG.items():
        if eid in exclude or eid in NOT_CANDIDATES:
            continue
        if profile.effects.is_on(eid):
            ps = effect_params(profile, eid, refit=True)
            if ps:
                out.append(Candidate(eid, "refit", ps))
        else:
            ps = effect_params(profile, eid, refit=False)
            out.append(Candidate(eid, "missing", ps))
    return out


def heldout_likelihood_ratio(meas, pred_before, pred_after, mask) -> float:
    """Held-out evidence for the new prediction (see ``MIN_HELDOUT_LR``)."""
    m = mask & np.isfinite(meas) & np.isfinite(pred_before) & np.isfinite(pred_after)
    rb, ra = meas[m] - pred_before[m], meas[m] - pred_after[m]
    sse_b, sse_a = float(rb @ rb), float(ra @ ra)
    if ra.size < 3 or sse_a <= 0 or sse_b <= 0:
        return 0.0
    return float(effective_n(ra) * math.log(sse_b / sse_a))


@dataclass
class SearchResult:
    profile_before: Profile
    profile_after: Profile
    found: list[dict]
    rounds: list[dict]
    fit_mask: np.ndarray
    heldout_mask: np.ndarray
    block_s: float
    regimes: Regimes


@dataclass(frozen=True)
class _SearchData:
    """What every round of the search evaluates on: the flight, its kinematics and the two parts."""

    fd: FlightData
    kin: rm.KinematicState
    meas: np.ndarray
    fit_m: np.ndarray
    hold_m: np.ndarray


@dataclass
class _SearchState:
    """The model as the search has grown it so far."""

    current: Profile
    found_params: list[FreeParam] = field(default_factory=list)
    found_x: np.ndarray = field(default_factory=lambda: np.zeros(0))
    enabled_extra: list[str] = field(default_factory=list)
    found: list[dict] = field(default_factory=list)
    rounds: list[dict] = field(default_factory=list)
    done_ids: set[str] = field(default_factory=set)


def _fit_candidate(data: _SearchData, st: _SearchState, c: Candidate, base_pred: np.ndarray,
                   hold_before: float) -> None:
    """Fit one candidate jointly with the effects found so far; its held-out figures and CI test."""
    params = st.found_params + c.params
    x0 = np.concatenate([st.found_x, [p.null for p in c.params]])
    own0 = np.array([p.null for p in c.params])
    lo = np.array([p.lo for p in c.params])
    sc = np.array([p.scale for p in c.params])
    own0 = own0 + np.where(own0 - lo < 0.1 * sc, 0.1 * sc, 0.0)
    x0[len(st.found_x):] = own0
    starts = []
    if c.id == "wind":  # power is not convex in the wind direction: try the four quadrants
        starts = [np.concatenate([st.found_x, [sn * 3.0, se * 3.0]]) for sn in (-1, 1) for se in (-1, 1)]
    enable = tuple(st.enabled_extra) + ((c.id,) if c.kind == "missing" else ())
    c.fit = fit_params(st.current, data.fd, params, data.fit_m, enable=enable, x0=x0, kin=data.kin, starts=starts)
    c.heldout_rmse_before_w = hold_before
    c.heldout_rmse_after_w = quality(data.meas, c.fit.predicted_w, data.hold_m)["rmse_w"]
    c.heldout_lr = heldout_likelihood_ratio(data.meas, base_pred, c.fit.predicted_w, data.hold_m)
    k = len(c.params)
    lo_ci, hi_ci = c.fit.ci_low[-k:], c.fit.ci_high[-k:]
    nulls = np.array([p.null for p in c.params])
    c.excludes_null = bool(np.any((lo_ci > nulls) | (hi_ci < nulls)))


def _score_candidates(cands: list[Candidate], rss0: float, n: int, n_eff: float) -> None:
    """delta BIC against the round's base model (with the prior penalty of a re-fit) and significance."""
    bic0 = n_eff * math.log(max(rss0, 1e-300) / n)
    for c in cands:
        bic = n_eff * math.log(max(c.fit.rss_w2, 1e-300) / n) + len(c.params) * math.log(n_eff)
        if c.kind == "refit":
            own = c.fit.x[-len(c.params):]
            sd = np.array([PRIOR_REL_SD * max(abs(p.null), p.scale) for p in c.params])
            x_prior = np.array([p.null for p in c.params])
            c.prior_penalty = float(np.sum(((own - x_prior) / sd) ** 2))
            bic += c.prior_penalty
        c.delta_bic = bic0 - bic
        gain = 1 - c.heldout_rmse_after_w / c.heldout_rmse_before_w if c.heldout_rmse_before_w > 0 else 0.0
        c.significant = bool(c.delta_bic > MIN_DELTA_BIC and gain > MIN_HELDOUT_GAIN
                             and c.heldout_lr > MIN_HELDOUT_LR and c.excludes_null)


def _rank_candidates(cands: list[Candidate]) -> None:
    """Sort by delta BIC, the winner first. Candidates the fit part cannot tell apart (within MIN_DELTA_BIC,
    i.e. not "very strong" evidence against them) compete on the held-out evidence, which saw none of the
    fitting."""
    cands.sort(key=lambda c: -c.delta_bic)
    close = [c for c in cands if cands[0].delta_bic - c.delta_bic < MIN_DELTA_BIC]
    best_held = max(close, key=lambda c: c.heldout_lr)
    cands.remove(best_held)
    cands.insert(0, best_held)


def _found_entry(cands: list[Candidate]) -> dict:
    """The report entry of an accepted winner ``cands[0]``, with its runner-up."""
    win = cands[0]
    entry = win.summary()
    entry["runner_up"] = cands[1].id if len(cands) > 1 else None
    entry["runner_up_delta_bic"] = float(cands[1].delta_bic) if len(cands) > 1 else None
    entry["ambiguous_with"] = (cands[1].id if len(cands) > 1 and win.delta_bic - cands[1].delta_bic < AMBIGUOUS_DELTA_BIC
                               else None)
    return entry


def _accept(data: _SearchData, st: _SearchState, cands: list[Candidate], recalibrate: bool) -> None:
    """Add the winner ``cands[0]`` to the model (and re-fit every coefficient when ``recalibrate``)."""
    win = cands[0]
    st.found.append(_found_entry(cands))
    st.done_ids.add(win.id)
    st.found_params = st.found_params + win.params
    st.found_x = win.fit.x.copy()
    if win.kind == "missing":
        st.enabled_extra.append(win.id)
    st.current = win.fit.profile
    joint = win.fit
    if recalibrate:
        own = [p for p in calibratable_params(st.current) if p.key not in {q.key for q in st.found_params}]
        allp = st.found_params + own
        x0 = np.concatenate([st.found_x, [p.null for p in own]])
        joint = fit_params(st.current, data.fd, allp, data.fit_m, x0=x0, kin=data.kin)
        st.current = joint.profile
        st.found_x = joint.x[:len(st.found_params)].copy()
    _update_found_coefficients(st.found, joint)


def _update_found_coefficients(found: list[dict], joint: FitResult) -> None:
    """Coefficients found earlier were refitted jointly with the winner: update their entries."""
    off = 0
    for e in found:
        k = len(e["params"])
        xs, los, his = joint.x[off:off + k], joint.ci_low[off:off + k], joint.ci_high[off:off + k]
        e["coefficient"] = float(xs[0]) if k == 1 else [float(v) for v in xs]
        e["ci_low"] = float(los[0]) if k == 1 else [float(v) for v in los]
        e["ci_high"] = float(his[0]) if k == 1 else [float(v) for v in his]
        off += k


def _search_round(data: _SearchData, st: _SearchState, rnd: int, candidate_ids) -> list[Candidate] | None:
    """One round: fit, score and rank every candidate and record the round; None when there is none."""
    base_pred = model_power_w(st.current, data.fd, data.kin)
    r0 = (data.meas - base_pred)[data.fit_m]
    rss0 = float(r0 @ r0)
    n = len(r0)
    hold_before = quality(data.meas, base_pred, data.hold_m)["rmse_w"]
    cands = [c for c in candidates_for(st.current, exclude=st.done_ids)
             if candidate_ids is None or c.id in candidate_ids]
    for c in cands:
        _fit_candidate(data, st, c, base_pred, hold_before)
    if not cands:
        return None
    best = min(cands, key=lambda c: c.fit.rss_w2)
    n_eff = best.fit.n_eff  # noise after the best explanation sets the effective sample size
    _score_candidates(cands, rss0, n, n_eff)
    _rank_candidates(cands)
    win = cands[0]
    st.rounds.append({
        "round": rnd + 1,
        "n_fit": n, "n_eff": n_eff, "rho1": best.fit.rho1,
        "winner": win.summary(),
        "runner_up": cands[1].summary() if len(cands) > 1 else None,
        "candidates": [c.summary() for c in cands],
    })
    log.info("round %d: winner %s dBIC %.1f held-out %.2f -> %.2f W significant=%s", rnd + 1, win.id, win.delta_bic,
             win.heldout_rmse_before_w, win.heldout_rmse_after_w, win.significant)
    return cands


def search_effects(profile: Profile, fd: FlightData, *, block_s: float = BLOCK_S, max_rounds: int = MAX_ROUNDS,
                   candidate_ids=None, recalibrate: bool = False) -> SearchResult:
    """Name the missing effects one at a time (see the module doc).

    ``recalibrate``: after each accepted effect, re-fit every coefficient of the model (the
    profile's own terms and the effects found) on the fit part before the next round. Use it
    when the profile was calibrated on this same flight: the calibration bent its coefficients
    to absorb the then-missing effect, and without a re-fit the next round would name whatever
    undoes that bend (a 10 g "payload") instead of nothing."""
    regimes = regimes_for(profile, fd)
    use = fit_mask_for(fd, regimes)
    fit_part, hold_part, b = interleaved_blocks(fd, block_s)
    data = _SearchData(fd, fd.kinematic_state(), fd.power_w, use & fit_part, use & hold_part)
    st = _SearchState(profile)
    for rnd in range(max_rounds):
        cands = _search_round(data, st, rnd, candidate_ids)
        if cands is None or not cands[0].significant:
            break
        _accept(data, st, cands, recalibrate)
    return SearchResult(profile, st.current, st.found, st.rounds, data.fit_m, data.hold_m, b, regimes)


__all__ = [
    "CI_Z", "MIN_DELTA_BIC", "MIN_HELDOUT_GAIN", "MIN_HELDOUT_LR", "BLOCK_S", "MIN_BLOCKS_PER_PART",
    "WIND_BOUND_M_S", "AMBIGUOUS_DELTA_BIC", "MAX_ROUNDS", "NOT_FITTED", "NOT_CANDIDATES", "PARAM_SCALE",
    "PRIOR_REL_SD", "CAPACITY_FIT_MIN_FRACTION", "FreeParam", "effect_params", "apply_params", "model_power_w",
    "hover_power_w", "regimes_for", "fit_mask_for", "interleaved_blocks", "FitResult", "quality", "fit_params",
    "calibratable_params", "CalibrationResult", "calibrate", "predict_voltage_v", "initial_soc_from_voltage",
    "calibrate_battery", "Candidate", "candidates_for", "heldout_likelihood_ratio", "SearchResult", "search_effects"
]
