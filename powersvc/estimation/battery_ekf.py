"""Battery state estimator: an extended Kalman filter (filterpy) per vehicle.

State ``x`` (column, shape (5, 1)), index constants below:

=======  ==========================================  =========================
index    quantity                                    process model
=======  ==========================================  =========================
SOC      state of charge of the full pack, 0..1      coulomb counting, input I
VRC      RC polarisation voltage V_rc, V             first-order RC, input I
R0       ohmic internal resistance, ohm              random walk
Q        capacity (SoC 0..1 spans it), Ah            random walk
KP       power-model correction k_p = P_el / P_model random walk
=======  ==========================================  =========================

Measurements, each gated on its own and the accepted ones applied in one update:

* terminal voltage ``V = OCV(SoC) - V_rc - R0 f(SoC, T) I`` (Plett 2015, ch. 2; docs/reference.md §5), with
  ``f`` the shape of ``battery.r0_ohm_at`` (R0 rising near empty and in the cold; the profile's coefficients, or
  the typical pack's where it gives none: :func:`r0_shape_params`) at the measured temperature, so the R0 state
  is the resistance at the reference conditions; OCV the profile's curve until the pack fitter
  (``pack_fit``) has learned the pack's own (:meth:`BatteryEKF.take_pack_fit`);
* pseudo-measurement of the electrical power ``V I = k_p P_model`` when the rotor model has a power.

Capacity is observable through the OCV slope: the coulomb count moves the SoC by ``dAh / Q`` and the
voltage tells how far the OCV actually moved. So the filter works without a configured capacity,
from a wide prior (see :func:`capacity_prior`).

Robustness: NaN measurements are skipped (never treated as 0); a non-finite or out-of-range input
(``core.limits``: voltage, current, model power; a non-finite time) is refused and counted
(``stats.refused``), never integrated; a gap longer than ``MAX_GAP_S`` is not integrated either
(``stats.gaps_not_integrated``: the time is re-anchored and the SoC uncertainty widened); innovations whose squared
Mahalanobis distance exceeds ``CHI2_GATE_1DOF`` are rejected and counted; after
``MAX_CONSECUTIVE_REJECTIONS`` in a row the filter is assumed to be wrong rather than the sensor
and the covariance is inflated (then the measurement is used). Covariance update in Joseph form
(filterpy's ``ExtendedKalmanFilter.update``), then symmetrised with eigenvalues floored in
scaled coordinates so ``P`` stays symmetric positive definite.

Convergence (``converged``): sigma_SoC < ``CONVERGED_SOC_SIGMA`` and at least
``CONVERGED_MIN_LOADED_S`` of current-carrying data (|I| > ``LOADED_CURRENT_C`` C) and relative
capacity sigma < ``CONVERGED_CAPACITY_REL_SIGMA``. The loaded-time condition exists because at rest
R0, V_rc and k_p are unobservable and the SoC is only as good as the OCV table.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from ..core import battery, limits
from ..core.profile import NOMINAL_V_PER_CELL, BatteryParams
from ..core.units import S_PER_H
from .ocv_learning import OcvCorrection
from .pack_fit import MIN_FIT_BINS, PackFit, PackFitter

__all__ = [
    "SOC", "VRC", "R0", "Q", "KP", "STATE_NAMES", "DIM_X", "CHI2_GATE_1DOF", "MAX_CONSECUTIVE_REJECTIONS",
    "REJECTION_INFLATION", "VOLTAGE_SIGMA_V_PER_CELL", "CURRENT_SIGMA_A", "CURRENT_SCALE_SIGMA",
    "POWER_REL_SIGMA", "POWER_MIN_MODEL_W", "SOC_RW_PER_SQRT_S", "VRC_RW_V_PER_SQRT_S_PER_CELL",
    "R0_REL_RW_PER_SQRT_S", "Q_REL_RW_PER_SQRT_S", "KP_RW_PER_SQRT_S", "CAPACITY_CONFIGURED_REL_SIGMA",
    "CAPACITY_UNCONFIGURED_REL_SIGMA", "R0_PRIOR_REL_SIGMA", "R0_PUBLISHED_LOW_SOC_GAIN", "R0_PUBLISHED_ARRHENIUS_K", "R0_PRIOR_LOW_SOC_GAIN", "R0_PRIOR_ARRHENIUS_K", "VRC_PRIOR_SIGMA_V_PER_CELL", "KP_PRIOR",
    "KP_PRIOR_SIGMA", "SOC_REST_SIGMA", "SOC_LOADED_SIGMA", "REST_CURRENT_C", "LOADED_CURRENT_C",
    "PACK_FIT_INTERVAL_S", "CONVERGED_SOC_SIGMA", "CONVERGED_MIN_LOADED_S", "CONVERGED_CAPACITY_REL_SIGMA", "MAX_DT_S", "MAX_GAP_S",
    "TYPICAL_PACK_WH_PER_KG", "TYPICAL_BATTERY_MASS_FRACTION", "Q_MIN_REL", "EIG_FLOOR_SCALED",
    "r0_shape_params", "capacity_prior", "EKFStats", "BatteryEKF",
]

log = logging.getLogger(__name__)

SOC, VRC, R0, Q, KP = range(5)
STATE_NAMES = ("soc", "v_rc_v", "r0_ohm", "capacity_ah", "k_p")
DIM_X = 5

#: Chi-square 99.9 % quantile for 1 degree of freedom (scipy.stats.chi2.ppf(0.999, 1) = 10.828):
#: a healthy filter rejects 1 sample in 1000.
CHI2_GATE_1DOF = 10.828
#: Consecutive rejections after which the filter (not the sensor) is presumed wrong: 5 s at 10 Hz.
MAX_CONSECUTIVE_REJECTIONS = 50
#: Covariance inflation factor applied then.
REJECTION_INFLATION = 10.0

#: Terminal-voltage noise per series cell, V: ADC noise + OCV-table/hysteresis mismatch (LiPo
#: hysteresis ~10 mV/cell, Plett 2015 ch. 2.7; PX4 BAT_V_DIV quantisation ~5 mV/cell).
VOLTAGE_SIGMA_V_PER_CELL = 0.012
#: Current-sensor noise, A (white part; power modules read ~0.1-0.3 A noise on 4S-6S packs).
CURRENT_SIGMA_A = 0.2
#: Relative scale uncertainty of the current sensor, modelled as white process noise on the
#: coulomb count (a power module calibrated to ~3 %, PX4 BAT1_A_PER_V).
CURRENT_SCALE_SIGMA = 0.03
#: Power pseudo-measurement noise relative to the model power: the model is evaluated on
#: filtered kinematics; single samples scatter ~10 % in maneuvers (docs/reference.md §6, pitch back vs fwd).
POWER_REL_SIGMA = 0.10
#: Minimum model power for the k_p update, W (below: on the ground / idle, ratio meaningless).
POWER_MIN_MODEL_W = 1.0

# Random walks, per sqrt(s), relative to the prior where the unit is a parameter's own scale.
#: SoC random-walk floor (accounts for unmodelled self-discharge/bias), 1/sqrt(s).
SOC_RW_PER_SQRT_S = 2e-5
#: Polarisation voltage random walk, V/sqrt(s), per cell.
VRC_RW_V_PER_SQRT_S_PER_CELL = 5e-4
#: R0 relative random walk. R0 rises ~30 % from full to empty over a flight, which this allows
#: (0.2 %/sqrt(s) -> 5 % per 10 min as 1 sigma, more when the data pull). A looser walk shortens the
#: filter's memory until the current variation inside it is mostly sensor noise, and the
#: errors-in-variables attenuation then biases R0 (and through it the SoC) low: at 0.2 A current
#: noise, 1 %/sqrt(s) gave -5 % on R0 and -0.016 on SoC on a step-load test, 0.2 %/sqrt(s) -1 % / -0.005.
R0_REL_RW_PER_SQRT_S = 0.002
#: Capacity relative random walk: effectively constant within a flight, nonzero so the filter never locks.
Q_REL_RW_PER_SQRT_S = 1e-4
#: k_p random walk: air density/wind/payload change the model error slowly.
KP_RW_PER_SQRT_S = 2e-3

#: Priors (1 sigma).
#: Configured capacity, relative 1 sigma: 0.20. The configured value is the nameplate (or a user's entry),
#: not the pack's present capacity. Capacity fade to 80 % of rated is the usual end-of-life criterion
#: (cycle life is commonly rated "to 80 %" in LiPo/Li-ion datasheets; Plett 2016, BMS vol. II ch. 4: SOH
#: by capacity fade), so a pack near the end of its service life is an ordinary case, at 1 sigma, and one
#: flown past it (or configured one pack size off, e.g. 4000 vs 5000 mAh) within 2 sigma. The former 10 %
#: put end of life at 2 sigma: on a half-charged pack (flat OCV, so the coulomb count needs minutes to
#: outweigh the prior) the estimate stayed near the nameplate for ~4 min and the time remaining of an
#: 80 % pack was predicted ~20 % long.
CAPACITY_CONFIGURED_REL_SIGMA = 0.20
CAPACITY_UNCONFIGURED_REL_SIGMA = 0.5  # see capacity_prior
R0_PRIOR_REL_SIGMA = 0.5
#: Shape of R0(SoC, T) of published cells that the benchmark does not use (``prior_derivation``,
#: ``prior_cells.toml``: the Qualcomm MSM rbatt_sf tables of a Palladium 1500 mAh and a QRD 4.2 V 1300 mAh
#: cell; docs/estimation.md "Where the priors come from"), the median of the two:
#: - the rise near empty, R0 (1 + g exp(-SoC / 0.1)), fitted at room temperature down to SoC 0.05
#:   (PX4's BAT_EMERGEN_THR): g = 0.10 and 0.35, so 0.25 (1.15 x at 5 %, 1.09 x at 10 %);
#: - the Arrhenius temperature k from R0 at 0 degC over 20/25 degC on the plateau: 3000 K and 2320 K, so
#:   2660 K (R0 x 2.3 from 25 to 0 degC).
R0_PUBLISHED_LOW_SOC_GAIN = 0.25
R0_PUBLISHED_ARRHENIUS_K = 2660.0
#: What the filter assumes for a coefficient the profile does not give (``r0_shape_params``). The cold: the
#: published k. The rise near empty: none while it is not a learned state. A fixed rise biases R0 on a pack
#: without one, and through the flat plateau the SoC (the published 0.25 on a pack with none: remaining
#: charge 13 % off at half charge, tests/estimation/test_aged_pack_capacity.py; 0.25 is the prior mean for
#: a learned rise).
R0_PRIOR_LOW_SOC_GAIN = 0.0
R0_PRIOR_ARRHENIUS_K = R0_PUBLISHED_ARRHENIUS_K
VRC_PRIOR_SIGMA_V_PER_CELL = 0.02
KP_PRIOR = 1.0
KP_PRIOR_SIGMA = 0.25
#: SoC prior sigma from a rest voltage (OCV table mismatch + incomplete relaxation), and from a loaded one.
SOC_REST_SIGMA = 0.04
SOC_LOADED_SIGMA = 0.12
#: |I| below which the pack is considered at rest, in C (capacity per hour): 0.05 C (Plett: C/20 ~ OCV).
REST_CURRENT_C = 0.05
#: Loaded means |I| > 0.5 C: the IR drop is then >= 10x the voltage noise.
LOADED_CURRENT_C = 0.5

#: Vehicle time between two fits of the pack (``pack_fit``), s: the fit moves with the charge drawn (a bin is
#: 2 % of the capacity, ~36 s at 2 C), so one every 10 s follows it with a few fits per bin.
PACK_FIT_INTERVAL_S = 10.0

CONVERGED_SOC_SIGMA = 0.03
CONVERGED_MIN_LOADED_S = 20.0
CONVERGED_CAPACITY_REL_SIGMA = 0.15

#: Longest time step integrated as one step, s. A longer gap is integrated in such steps with the
#: held current.
MAX_DT_S = 5.0
#: Longest gap integrated at all, s: one hour, longer than a multirotor flight on one pack, so the
#: held current no longer describes what happened in between; it also bounds the work of one step
#: (720 predictions). A longer gap is not integrated: the time is re-anchored and the SoC variance
#: widened by the loaded-SoC prior (``SOC_LOADED_SIGMA``), for the voltage to re-pin it.
MAX_GAP_S = 3600.0
#: Typical LiPo pack specific energy, Wh/kg (hobby LiPo 130-180 Wh/kg), and the battery mass fraction
#: of a multirotor's take-off mass (20-35 %; DJI Air 2: 0.18 kg of 0.57 kg = 0.32): used only for the
#: capacity prior when none is configured.
TYPICAL_PACK_WH_PER_KG = 150.0
TYPICAL_BATTERY_MASS_FRACTION = 0.25
#: Minimum capacity the state may take, relative to the prior (keeps 1/Q finite).
Q_MIN_REL = 0.05
#: Eigenvalue floor of the scaled covariance D^-1 P D^-1.
EIG_FLOOR_SCALED = 1e-12


def r0_shape_params(params: BatteryParams) -> BatteryParams:
    """``params`` with the shape of R0(SoC, T) the filter assumes: each coefficient the profile gives, and for
    each it leaves at 0 (the default: not given) the typical pack's, ``R0_PRIOR_LOW_SOC_GAIN`` for the rise near
    empty, ``R0_PRIOR_ARRHENIUS_K`` for the cold, each on its own (a profile that gives a rise but no
    temperature dependence still gets the cold's)."""
    gain = params.r0_low_soc_gain if params.r0_low_soc_gain != 0.0 else R0_PRIOR_LOW_SOC_GAIN
    k = params.r0_arrhenius_k if params.r0_arrhenius_k != 0.0 else R0_PRIOR_ARRHENIUS_K
    if gain == params.r0_low_soc_gain and k == params.r0_arrhenius_k:
        return params
    return dataclasses.replace(params, r0_low_soc_gain=gain, r0_arrhenius_k=k)


def capacity_prior(params: BatteryParams, *, capacity_configured: bool, mass_kg: float | None = None,
                      prior_ah: float | None = None) -> tuple[float, float]:
    """Prior mean and 1-sigma of the capacity.

    Configured: the configured value, 20 % sigma (ageing to the 80 % end of life at 1 sigma). Not
    configured: ``prior_ah`` if given, else ``mass * fraction * specific energy / nominal voltage``
    (wide: 50 % sigma).
    """
    if capacity_configured:
        return params.capacity_ah, CAPACITY_CONFIGURED_REL_SIGMA * params.capacity_ah
    if prior_ah is None or not math.isfinite(prior_ah) or prior_ah <= 0:
        if mass_kg is None or not math.isfinite(mass_kg):
            raise ValueError("capacity not configured: need prior_ah or mass_kg for a capacity prior")
        v_nom = NOMINAL_V_PER_CELL[params.chemistry] * params.cells_series
        prior_ah = mass_kg * TYPICAL_BATTERY_MASS_FRACTION * TYPICAL_PACK_WH_PER_KG / v_nom
    return float(prior_ah), CAPACITY_UNCONFIGURED_REL_SIGMA * float(prior_ah)


@dataclass
class EKFStats:
    updates_voltage: int = 0
    updates_power: int = 0
    rejected_voltage: int = 0
    rejected_power: int = 0
    skipped_nan: int = 0
    inflations: int = 0
    eig_floor_hits: int = 0
    loaded_s: float = 0.0
    last_nis_voltage: float = math.nan
    #: Inputs refused (non-finite or outside their physical range) and gaps not integrated.
    refused: int = 0
    gaps_not_integrated: int = 0
    extra: dict = field(default_factory=dict)


class _EKF(ExtendedKalmanFilter):
    """filterpy EKF with the coulomb-counting process model as ``predict_x``."""

    def __init__(self, owner: "BatteryEKF"):
        super().__init__(dim_x=DIM_X, dim_z=1)
        self._owner = owner

    def predict_x(self, u=0):
        dt, current_a = u
        x = self.x
        q_ah = x[Q, 0]
        x[SOC, 0] -= current_a * dt / (S_PER_H * q_ah)
        a = math.exp(-dt / self._owner.tau_rc_s) if self._owner.tau_rc_s > 0 else 0.0
        x[VRC, 0] = a * x[VRC, 0] + self._owner.r1_ohm * (1.0 - a) * current_a


class BatteryEKF:
    """One vehicle's battery filter.

    ``step(t_s, voltage_v, current_a, power_model_w)`` predicts to ``t_s`` with the measured current
    and applies the available measurements. The filter initialises itself on the first finite voltage.
    """

    def __init__(self, params: BatteryParams, *, capacity_configured: bool = True, capacity_prior_ah: float | None = None,
                 mass_kg: float | None = None, r0_scale: float = 1.0):
        self.params = params
        self._profile_params = params
        self.capacity_configured = capacity_configured
        self.q0_ah, self.q0_sigma_ah = capacity_prior(params, capacity_configured=capacity_configured,
                                                          mass_kg=mass_kg, prior_ah=capacity_prior_ah)
        self.r0_prior_ohm = max(params.r0_ohm * r0_scale, 1e-4)
        self.r1_ohm = params.rc_r1_ohm
        self.tau_rc_s = params.rc_r1_ohm * params.rc_c1_f
        n = params.cells_series
        self.voltage_sigma_v = VOLTAGE_SIGMA_V_PER_CELL * n
        self._r0_unit = dataclasses.replace(r0_shape_params(params), r0_ohm=1.0)  # r0_ohm_at of it: the shape alone
        #: Last measured pack temperature, degC (NaN: unknown, the reference temperature of r0_ohm_at).
        self.temperature_c = math.nan
        #: Lowest pack temperature measured, degC (NaN: none): the air's, for a pack soaked at it before the
        #: flight (in flight it runs above the air; a pack warm from the charger cools towards it).
        self.temperature_min_c = math.nan
        self._scale = np.array([1.0, 0.05 * n, self.r0_prior_ohm, self.q0_ah, 1.0])
        # Inverse OCV on a fine grid of the same OCV function the measurement model uses.
        self._soc_grid = np.linspace(0.0, 1.0, 2001)
        self._ocv_grid = np.asarray(battery.ocv_v(params, self._soc_grid), dtype=float)
        self.kf = _EKF(self)
        self.stats = EKFStats()
        self.initialized = False
        self.t_s = math.nan
        self._last_current_a = math.nan
        self._consecutive_rej = 0
        self._consecutive_rej_power = 0
        #: The pack fitter (started with the filter) and its last fit; the charge drawn since the start, Ah.
        self.fitter: PackFitter | None = None
        self.fit: PackFit | None = None
        #: The last fit the filter took (its curve is the measurement model's), None while the profile's curve fits.
        self.taken_fit: PackFit | None = None
        self.charge_ah = 0.0
        self._fit_t_s = math.nan
        #: The profile's curve and its correction nodes (the learned curve is base + correction).
        self.curve = OcvCorrection.for_params(params)

    # ------------------------------------------------------------------ accessors
    @property
    def x(self) -> np.ndarray:
        """State vector (5,) copy, order ``STATE_NAMES``."""
        return self.kf.x[:, 0].copy()

    @property
    def P(self) -> np.ndarray:
        return self.kf.P.copy()

    @property
    def soc(self) -> float:
        return float(self.kf.x[SOC, 0]) if self.initialized else math.nan

    @property
    def v_rc_v(self) -> float:
        return float(self.kf.x[VRC, 0]) if self.initialized else math.nan

    @property
    def r0_ohm(self) -> float:
        return float(self.kf.x[R0, 0]) if self.initialized else math.nan

    @property
    def capacity_ah(self) -> float:
        return float(self.kf.x[Q, 0]) if self.initialized else math.nan

    @property
    def k_p(self) -> float:
        return float(self.kf.x[KP, 0]) if self.initialized else math.nan

    def r0_shape(self, soc, temperature_c: float | None = None):
        """``battery.r0_ohm_at`` over its reference value at ``soc`` and the temperature (default: the last
        measured one): the factor the R0 state is multiplied by."""
        t = self.temperature_c if temperature_c is None else temperature_c
        return battery.r0_ohm_at(self._r0_unit, soc, t)

    def set_curve(self, ocv_soc: tuple[float, ...], ocv_v_per_cell: tuple[float, ...]) -> None:
        """Take a learned OCV curve (per cell) as the measurement model's from now on."""
        self.params = dataclasses.replace(self.params, ocv_soc=ocv_soc, ocv_v_per_cell=ocv_v_per_cell)
        self._ocv_grid = np.maximum.accumulate(np.asarray(battery.ocv_v(self.params, self._soc_grid), dtype=float))

    @property
    def learned_curve(self) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        """The OCV curve (per cell) the measurement model runs on when it is not the profile's (a taken fit's or
        a restored one), else None: what a saved pack state keeps (``pack_state``)."""
        p, q = self.params, self._profile_params
        if p.ocv_soc == q.ocv_soc and p.ocv_v_per_cell == q.ocv_v_per_cell:
            return None
        return p.ocv_soc, p.ocv_v_per_cell

    def take_pack_fit(self, soc: float, capacity_ah: float, cov_soc_q: np.ndarray) -> None:
        """Take the pack fitter's SoC and capacity (mean, 2x2 covariance) as the filter's: their cross-covariances
        with the other states are dropped (the fit is from other information: the charge count and the curve)."""
        if not self.initialized:
            return
        x, P = self.kf.x, self.kf.P
        x[SOC, 0], x[Q, 0] = soc, capacity_ah
        for i in (SOC, Q):
            P[i, :] = 0.0
            P[:, i] = 0.0
        P[np.ix_((SOC, Q), (SOC, Q))] = cov_soc_q
        self._clamp()
        self._condition()

    def sigma(self, i: int) -> float:
        return float(math.sqrt(max(self.kf.P[i, i], 0.0))) if self.initialized else math.nan

    @property
    def soc_sigma(self) -> float:
        return self.sigma(SOC)

    @property
    def converged(self) -> bool:
        if not self.initialized:
            return False
        return (
            self.soc_sigma < CONVERGED_SOC_SIGMA
            and self.stats.loaded_s >= CONVERGED_MIN_LOADED_S
            and self.sigma(Q) / self.capacity_ah < CONVERGED_CAPACITY_REL_SIGMA
        )

    def ocv_v(self, soc=None) -> float:
        return float(battery.ocv_v(self.params, self.soc if soc is None else soc))

    def snapshot(self) -> dict:
        """State, sigmas, covariance and counters as plain Python (JSON-ready apart from NaN)."""
        out: dict = {"initialized": self.initialized, "t_s": self.t_s, "converged": self.converged}
        for i, name in enumerate(STATE_NAMES):
            out[name] = float(self.kf.x[i, 0]) if self.initialized else math.nan
            out[name + "_sigma"] = self.sigma(i)
        out["covariance"] = self.kf.P.tolist() if self.initialized else None
        out["state_names"] = list(STATE_NAMES)
        out["capacity_configured"] = self.capacity_configured
        s = self.stats
        out["stats"] = {
            "updates_voltage": s.updates_voltage, "updates_power": s.updates_power,
            "rejected_voltage": s.rejected_voltage, "rejected_power": s.rejected_power,
            "skipped_nan": s.skipped_nan, "inflations": s.inflations, "eig_floor_hits": s.eig_floor_hits,
            "loaded_s": s.loaded_s, "last_nis_voltage": s.last_nis_voltage,
            "refused": s.refused, "gaps_not_integrated": s.gaps_not_integrated,
        }
        return out

    # ------------------------------------------------------------------ initialisation
    def soc_from_voltage(self, voltage_v: float, current_a: float = 0.0, r0_ohm: float | None = None) -> float:
        """Inverse OCV of the voltage corrected by the IR drop (rest voltage when I ~ 0)."""
        r0 = self.r0_prior_ohm * float(self.r0_shape(0.5)) if r0_ohm is None else r0_ohm
        v_ocv = voltage_v + r0 * (current_a if math.isfinite(current_a) else 0.0)
        return float(np.interp(v_ocv, self._ocv_grid, self._soc_grid))

    def initialize(self, t_s: float, voltage_v: float, current_a: float = math.nan) -> None:
        at_rest = math.isfinite(current_a) and abs(current_a) < REST_CURRENT_C * self.q0_ah
        soc0 = self.soc_from_voltage(voltage_v, current_a)
        sig_soc = SOC_REST_SIGMA if at_rest else SOC_LOADED_SIGMA
        # Where the OCV curve is flat the voltage pins the SoC poorly: sigma_v / slope.
        slope = float(battery.docv_dsoc_v(self.params, soc0))
        if slope > 0:
            sig_soc = max(sig_soc, min(0.3, 2.0 * self.voltage_sigma_v / slope))
        n = self.params.cells_series
        self.kf.x = np.array([[soc0], [0.0], [self.r0_prior_ohm], [self.q0_ah], [KP_PRIOR]])
        self.kf.P = np.diag([
            sig_soc**2,
            (VRC_PRIOR_SIGMA_V_PER_CELL * n) ** 2,
            (R0_PRIOR_REL_SIGMA * self.r0_prior_ohm) ** 2,
            self.q0_sigma_ah**2,
            KP_PRIOR_SIGMA**2,
        ])
        self.kf.R = np.array([[self.voltage_sigma_v**2]])
        self.initialized = True
        self.t_s = float(t_s)
        self._last_current_a = current_a
        self._start_fitter(soc0, sig_soc)
        log.info("battery EKF init: V=%.3f I=%.2f -> SoC %.3f +- %.3f (%s), Q prior %.3f +- %.3f Ah",
                 voltage_v, current_a, soc0, sig_soc, "rest" if at_rest else "loaded", self.q0_ah, self.q0_sigma_ah)

    # ------------------------------------------------------------------ export / import (pack state)
    def export_state(self) -> dict | None:
        """What a restart needs to go on: state, covariance (symmetrised), time, last current and the
        loaded time of the convergence test. None before initialisation."""
        if not self.initialized:
            return None
        P = 0.5 * (self.kf.P + self.kf.P.T)
        return {"x": tuple(float(v) for v in self.kf.x[:, 0]), "P": tuple(tuple(float(v) for v in r) for r in P),
                "t_s": self.t_s, "last_current_a": self._last_current_a, "loaded_s": self.stats.loaded_s}

    def import_state(self, x, P, *, t_s: float, last_current_a: float = math.nan, loaded_s: float = 0.0) -> None:
        """Take a saved state as the filter's own, at filter time ``t_s`` (see ``bridge_gap``)."""
        x = np.asarray(x, dtype=float).reshape(DIM_X, 1)
        P = np.asarray(P, dtype=float).reshape(DIM_X, DIM_X)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            raise ValueError("imported battery state is not finite")
        self.reset()
        self.kf.x = x.copy()
        self.kf.P = 0.5 * (P + P.T)
        self.kf.R = np.array([[self.voltage_sigma_v**2]])
        self._clamp()
        self._condition()
        self.initialized = True
        self.t_s = float(t_s)
        self._last_current_a = float(last_current_a)
        self.stats.loaded_s = float(loaded_s)
        self._start_fitter(float(self.kf.x[SOC, 0]), self.sigma(SOC))

    def bridge_gap(self, t_s: float, mean_current_a: float = math.nan) -> None:
        """Predict over a gap without samples up to ``t_s``: with the mean current over it when known
        (an autopilot charge counter), else the held last current with the unknown-load noise of
        ``predict``. Pieces of at most ``MAX_DT_S``, as ``step`` does."""
        remaining = float(t_s) - self.t_s
        while remaining > 1e-9:
            h = min(remaining, MAX_DT_S)
            self.predict(h, mean_current_a)
            remaining -= h
        self.t_s = max(self.t_s, float(t_s))
        if math.isfinite(mean_current_a):
            self._last_current_a = float(mean_current_a)

    def apply_prior(self, *, capacity_ah: tuple[float, float] | None = None,
                    r0_ohm: tuple[float, float] | None = None, k_p: tuple[float, float] | None = None) -> None:
        """Replace the priors of the freshly initialised filter by (mean, sigma) pairs from an earlier
        estimate (cross-covariances zero, as in ``initialize``)."""
        if not self.initialized:
            raise RuntimeError("apply_prior needs an initialised filter")
        for idx, pr in ((Q, capacity_ah), (R0, r0_ohm), (KP, k_p)):
            if pr is None:
                continue
            mean, sig = float(pr[0]), float(pr[1])
            if not (math.isfinite(mean) and math.isfinite(sig) and sig > 0):
                continue
            self.kf.x[idx, 0] = mean
            self.kf.P[idx, :] = 0.0
            self.kf.P[:, idx] = 0.0
            self.kf.P[idx, idx] = sig * sig
        self._clamp()

    def _start_fitter(self, soc0: float, soc0_sigma: float) -> None:
        """A new pack fitter from the present SoC (mean, sigma) and capacity prior; the charge count from 0."""
        self._use_profile_curve()
        q, q_sig = float(self.kf.x[Q, 0]), self.sigma(Q)
        self.fitter = PackFitter(self.params, soc0=soc0, soc0_sigma=soc0_sigma, q0_ah=q, q0_sigma_ah=q_sig)
        self.fit = None
        self.charge_ah = 0.0
        self._fit_t_s = self.t_s

    def _learn(self, voltage_v: float, current_a: float) -> None:
        """Hand the sample's OCV (V + R0 f I + V_rc) to the fitter; every ``PACK_FIT_INTERVAL_S`` take the fit:
        its SoC and capacity, and its curve as the measurement model's."""
        if self.fitter is None or not (math.isfinite(voltage_v) and math.isfinite(current_a)):
            return
        shape = float(self.r0_shape(self.kf.x[SOC, 0]))
        var = (self.sigma(R0) * shape * current_a) ** 2 + self.kf.P[VRC, VRC]
        self.fitter.add(self.charge_ah, voltage_v + float(self.kf.x[R0, 0]) * shape * current_a + float(self.kf.x[VRC, 0]),
                        var)
        if not self.t_s - self._fit_t_s >= PACK_FIT_INTERVAL_S:
            return
        self._fit_t_s = self.t_s
        self.take_fit(self.fitter.fit(self.charge_ah, float(self.kf.x[SOC, 0]), float(self.kf.x[Q, 0])))

    def take_fit(self, fit: PackFit) -> None:
        """A fit of the pack fitter, by the hypothesis its evidence favours: the pack's own curve (its curve, SoC and
        capacity taken) or the profile's (the filter's own estimate on it; after an own curve, the profile's curve
        back with the fit's SoC and capacity on it)."""
        self.fit = fit
        if fit.bins < MIN_FIT_BINS:
            return
        if not fit.own_curve:
            if self.taken_fit is not None:
                # The evidence no longer favours the pack's own curve: back to the profile's, with the fitter's SoC
                # and capacity on it (not the own curve's, which the filter ran on so far).
                self._use_profile_curve()
                self.take_pack_fit(fit.soc, fit.capacity_ah, fit.cov_soc_q)
            # The pack follows the profile's curve: the filter's own estimate (on it, at the sample rate).
            return
        self.taken_fit = fit
        table = np.maximum.accumulate(self.curve.table_v_per_cell(fit.correction_v_per_cell))
        self.set_curve(tuple(float(s) for s in self.curve.grid_soc), tuple(float(v) for v in table))
        self.take_pack_fit(fit.soc, fit.capacity_ah, fit.cov_soc_q)

    def _use_profile_curve(self) -> None:
        """The profile's curve as the measurement model's again; no fit taken."""
        self.params = self._profile_params
        self._ocv_grid = np.asarray(battery.ocv_v(self.params, self._soc_grid), dtype=float)
        self.taken_fit = None

    def reset(self) -> None:
        self.initialized = False
        self.t_s = math.nan
        self.stats = EKFStats()
        self._consecutive_rej = 0
        self._consecutive_rej_power = 0

    # ------------------------------------------------------------------ filter steps
    def predict(self, dt_s: float, current_a: float) -> None:
        """Coulomb counting with the measured current (held last value if NaN, with extra noise)."""
        if not (dt_s > 0):
            return
        if math.isfinite(current_a):
            i_a = current_a
            i_sigma = math.hypot(CURRENT_SIGMA_A, CURRENT_SCALE_SIGMA * current_a)
        elif math.isfinite(self._last_current_a):
            # Unknown load: hold the last current, uncertainty of half of it (+1 A).
            i_a = self._last_current_a
            i_sigma = 0.5 * abs(i_a) + 1.0
        else:
            i_a = 0.0
            i_sigma = 1.0 + 0.5 * self.q0_ah  # 0.5 C: unknown load, generous
        x = self.kf.x
        q_ah = x[Q, 0]
        F = np.eye(DIM_X)
        F[SOC, Q] = i_a * dt_s / (S_PER_H * q_ah * q_ah)
        a = math.exp(-dt_s / self.tau_rc_s) if self.tau_rc_s > 0 else 0.0
        F[VRC, VRC] = a
        # Process noise: current noise integrated over dt enters SoC and V_rc (correlated), plus random walks.
        g = np.zeros(DIM_X)
        g[SOC] = -dt_s / (S_PER_H * q_ah)
        g[VRC] = self.r1_ohm * (1.0 - a)
        Qn = np.outer(g, g) * i_sigma**2
        n = self.params.cells_series
        Qn[SOC, SOC] += SOC_RW_PER_SQRT_S**2 * dt_s
        Qn[VRC, VRC] += (VRC_RW_V_PER_SQRT_S_PER_CELL * n) ** 2 * dt_s
        Qn[R0, R0] += (R0_REL_RW_PER_SQRT_S * self.r0_prior_ohm) ** 2 * dt_s
        Qn[Q, Q] += (Q_REL_RW_PER_SQRT_S * self.q0_ah) ** 2 * dt_s
        Qn[KP, KP] += KP_RW_PER_SQRT_S**2 * dt_s
        self.kf.F = F
        self.kf.Q = Qn
        self.kf.predict(u=(dt_s, i_a))
        self.charge_ah += i_a * dt_s / S_PER_H
        self._clamp()
        if math.isfinite(current_a) and abs(current_a) > LOADED_CURRENT_C * self.q0_ah:
            self.stats.loaded_s += dt_s

    def _gate(self, kind: str, y: float, H: np.ndarray, r: float) -> bool:
        """Mahalanobis gate of one scalar innovation (marginal). True = use it."""
        s = float(H @ self.kf.P @ H) + r
        nis = y * y / s
        if kind == "voltage":
            self.stats.last_nis_voltage = nis
        if nis <= CHI2_GATE_1DOF:
            if kind == "voltage":
                self._consecutive_rej = 0
            else:
                self._consecutive_rej_power = 0
            return True
        if kind != "voltage":
            self.stats.rejected_power += 1
            self._consecutive_rej_power += 1
            if self._consecutive_rej_power < MAX_CONSECUTIVE_REJECTIONS:
                return False
            # k_p is wrong, not the power: widen its variance alone (SoC etc. are not in question) and accept.
            log.warning("battery EKF: %d consecutive power rejections, inflating the k_p variance",
                        self._consecutive_rej_power)
            self.kf.P[KP, :] *= math.sqrt(REJECTION_INFLATION)
            self.kf.P[:, KP] *= math.sqrt(REJECTION_INFLATION)
            self.stats.inflations += 1
            self._consecutive_rej_power = 0
            return True
        self.stats.rejected_voltage += 1
        self._consecutive_rej += 1
        if self._consecutive_rej < MAX_CONSECUTIVE_REJECTIONS:
            return False
        # The filter is wrong, not the sensor: widen and accept.
        log.warning("battery EKF: %d consecutive voltage rejections, inflating covariance", self._consecutive_rej)
        self.kf.P = self.kf.P * REJECTION_INFLATION
        self.stats.inflations += 1
        self._consecutive_rej = 0
        return True

    def _apply(self, rows: list) -> None:
        """One filterpy update (Joseph form) with the accepted rows (z, h, H, r), then clamp and condition."""
        if not rows:
            return
        z = np.array([[row[0]] for row in rows])
        hx = np.array([[row[1]] for row in rows])
        Hm = np.array([row[2] for row in rows])
        R = np.diag([row[3] for row in rows])
        # Column shapes (m, 1): filterpy adds K @ y to the (5, 1) state.
        self.kf.update(z, lambda _x: Hm, lambda _x: hx, R=R)
        self._clamp()
        self._condition()

    def _voltage_row(self, voltage_v: float, current_a: float):
        if not (math.isfinite(voltage_v) and math.isfinite(current_a)):
            self.stats.skipped_nan += 1
            return None
        h, H, r0_eff = self._voltage_model(current_a)
        # Current-sensor noise enters the voltage prediction through R0 I.
        r = self.voltage_sigma_v**2 + (r0_eff * CURRENT_SIGMA_A) ** 2
        if not self._gate("voltage", voltage_v - h, H, r):
            return None
        self.stats.updates_voltage += 1
        return (voltage_v, h, H, r)

    def _voltage_model(self, current_a: float) -> tuple[float, np.ndarray, float]:
        """Predicted terminal voltage, its Jacobian (DIM_X,) and the effective R0 at the present state. (The
        Jacobian leaves out d f / d SoC of the resistance shape: small beside the OCV slope.)"""
        x = self.kf.x[:, 0]
        soc = x[SOC]
        shape = float(self.r0_shape(soc))
        h = float(battery.ocv_v(self.params, soc)) - x[VRC] - x[R0] * shape * current_a
        H = np.zeros(DIM_X)
        H[SOC] = float(battery.docv_dsoc_v(self.params, soc))
        H[VRC] = -1.0
        H[R0] = -shape * current_a
        return float(h), H, float(x[R0] * shape)

    @property
    def r0_effective_ohm(self) -> float:
        """R0 at the present SoC and temperature (NaN before initialisation)."""
        return float(self.kf.x[R0, 0] * self.r0_shape(self.kf.x[SOC, 0])) if self.initialized else math.nan

    def _power_row(self, power_measured_w: float, power_model_w: float):
        if not (math.isfinite(power_measured_w) and math.isfinite(power_model_w)) or power_model_w < POWER_MIN_MODEL_W:
            self.stats.skipped_nan += 1
            return None
        H = np.zeros(DIM_X)
        H[KP] = power_model_w
        h = self.kf.x[KP, 0] * power_model_w
        r = (POWER_REL_SIGMA * power_model_w) ** 2
        if not self._gate("power", power_measured_w - h, H, r):
            return None
        self.stats.updates_power += 1
        return (power_measured_w, h, H, r)

    def update_voltage(self, voltage_v: float, current_a: float) -> bool:
        """Terminal-voltage update alone (gated). True when applied."""
        row = self._voltage_row(voltage_v, current_a)
        self._apply([row] if row else [])
        return row is not None

    def update_power(self, power_measured_w: float, power_model_w: float) -> bool:
        """Power pseudo-measurement update alone (gated). True when applied."""
        row = self._power_row(power_measured_w, power_model_w)
        self._apply([row] if row else [])
        return row is not None

    def step(self, t_s: float, voltage_v: float, current_a: float, power_model_w: float = math.nan,
             temperature_c: float = math.nan) -> None:
        """Predict to ``t_s`` and update with what is known. Time not advancing: updates only.

        Both measurements are gated one by one against the predicted state and the accepted ones
        are applied in one update (the same result as sequential scalar updates, since their
        noises are independent, at half the cost). A non-finite time refuses the step; a
        non-finite or out-of-range input is unknown (refused, counted).
        """
        if not math.isfinite(t_s):
            self.stats.refused += 1
            return
        voltage_v = self._admit(voltage_v, limits.VOLTAGE_V)
        current_a = self._admit(current_a, limits.CURRENT_A)
        power_model_w = self._admit(power_model_w, limits.OUTPUT_MEASURED_POWER_W)
        temperature_c = self._admit(temperature_c, limits.BATTERY_TEMPERATURE_C)
        if math.isfinite(temperature_c):
            self.temperature_c = float(temperature_c)
            self.temperature_min_c = min(self.temperature_c, self.temperature_min_c) \
                if math.isfinite(self.temperature_min_c) else self.temperature_c
        if not self.initialized:
            if math.isfinite(voltage_v):
                self.initialize(t_s, voltage_v, current_a)
            return
        dt = float(t_s) - self.t_s
        if dt > MAX_GAP_S:
            log.warning("battery EKF: %.0f s gap not integrated (longer than %.0f s); SoC uncertainty widened",
                        dt, MAX_GAP_S)
            self.stats.gaps_not_integrated += 1
            self.kf.P[SOC, SOC] += SOC_LOADED_SIGMA**2
            self.t_s = float(t_s)
        elif dt > 0:
            remaining = dt
            # Zero-order hold of the previous current over (t_prev, t]: that is how the charge was
            # drawn (a sample reports the current flowing from then on). Long gaps are integrated in
            # pieces so V_rc's exponential and the noise stay consistent.
            i_hold = self._last_current_a if math.isfinite(self._last_current_a) else current_a
            while remaining > 1e-9:
                h = min(remaining, MAX_DT_S)
                self.predict(h, i_hold)
                remaining -= h
            self.t_s = float(t_s)
        elif dt < 0:
            # Time went backwards (caller decides about reboots): re-anchor, no prediction.
            log.info("battery EKF: time went backwards by %.3f s; re-anchored", -dt)
            self.t_s = float(t_s)
        if math.isfinite(current_a):
            self._last_current_a = current_a
        rows = [self._voltage_row(voltage_v, current_a)]
        if math.isfinite(voltage_v) and math.isfinite(current_a):
            rows.append(self._power_row(voltage_v * current_a, power_model_w))
        self._apply([r for r in rows if r is not None])
        if rows[0] is not None:
            self._learn(voltage_v, current_a)

    def _admit(self, x: float, rng: limits.Range) -> float:
        """``x`` when unknown (NaN) or finite within ``rng``; else NaN, counted as refused."""
        if x != x or limits.finite_in(x, rng):
            return x
        self.stats.refused += 1
        return math.nan

    def innovation_v(self, voltage_v: float, current_a: float) -> float:
        """Measured minus predicted terminal voltage (for continuity checks)."""
        if not self.initialized:
            return math.nan
        return float(voltage_v - self._voltage_model(current_a)[0])

    def innovation_sigma_v(self, current_a: float) -> float:
        H = self._voltage_model(current_a)[1]
        return float(math.sqrt(H @ self.kf.P @ H + self.voltage_sigma_v**2))

    # ------------------------------------------------------------------ numerics
    def _clamp(self) -> None:
        x = self.kf.x
        x[Q, 0] = max(x[Q, 0], Q_MIN_REL * self.q0_ah)
        x[R0, 0] = max(x[R0, 0], 0.0)
        x[KP, 0] = max(x[KP, 0], 0.05)
        # SoC may leave [0, 1] slightly (table ends), never wildly.
        x[SOC, 0] = min(max(x[SOC, 0], -0.2), 1.2)

    def _condition(self) -> None:
        """Symmetrise and floor the eigenvalues of P in scaled coordinates."""
        P = 0.5 * (self.kf.P + self.kf.P.T)
        d = self._scale
        Ps = P / np.outer(d, d)
        w, V = np.linalg.eigh(Ps)
        if w[0] < EIG_FLOOR_SCALED:
            self.stats.eig_floor_hits += 1
            w = np.maximum(w, EIG_FLOOR_SCALED)
            Ps = (V * w) @ V.T
            P = 0.5 * (Ps + Ps.T) * np.outer(d, d)
        self.kf.P = P
