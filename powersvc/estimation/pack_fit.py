"""The pack fitter: what the pack's charge and OCV curve are, from (charge drawn, OCV) points of the flight.

The battery filter hands over, per sample, the charge drawn since it started (its coulomb count, Ah) and the
OCV it sees (terminal voltage plus its IR drop and polarisation: ``V + R0 f I + V_rc``). The points are
averaged in bins of charge (``BIN_CAPACITY_FRACTION`` of the prior capacity). The model of them:

    OCV_i / n = base(s_i) + sum_k c_k phi_k(s_i) + e_i,    s_i = SoC_0 - C_i / Q

with ``base`` the profile's curve, ``c`` the correction at the nodes of ``ocv_learning`` with its Gaussian prior
(offset, tilt and local parts: the spread of published curves of one chemistry), ``e_i`` the point's error
(``POINT_MODEL_SIGMA_V_PER_CELL`` beside the averaged voltage noise). ``c`` enters linearly, so for each
(SoC_0, Q) the best correction and its residual cost come in closed form (the profile likelihood in the node
basis, a K x K system); (SoC_0, Q) is a grid under its prior (the first voltage's SoC and the configured capacity, with
their sigmas). The posterior over the grid gives the capacity, the present SoC and their covariance without a
linearisation that could lock onto one explanation early: on the plateau a steeper curve and a smaller pack
look alike and the posterior stays as wide as the prior; the knee near empty, which no smooth correction
makes, narrows it (docs/estimation.md "Learned pack").

Whether the pack has a curve of its own at all is judged too: the evidence (marginal likelihood) of "the base
curve itself, up to hysteresis" (the prior scaled by ``OWN_CURVE_PRIOR_SCALE``) against "the base curve plus a
correction from the prior" (``PackFit.own_curve_probability``, equal prior odds: model selection by the evidence,
which pays for the correction's freedom). On a pack that follows its profile's curve the first wins (a correction
would be paid for and buy nothing), and the battery filter keeps its own estimate, which on that premise learns
the capacity on the plateau already. The fit carries the moments under the hypothesis it did not pick as well
(``PackFit.alternative``): the band mixes the two by their probabilities (``learned_pack``), so a hypothesis the
evidence has not ruled out still widens it.

The first voltage's SoC (the prior of SoC_0) is read on the base curve; under a curve of the pack's own it is
known only to the curve prior's sigma at that SoC over the curve's slope there, which widens the SoC_0 prior
(and grid) accordingly: a pack whose curve sits 0.1 V below the table starts 0.1-0.2 higher in SoC than the
table says.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..core.profile import BatteryParams
from .ocv_learning import OWN_CURVE_PRIOR_SCALE, OcvCorrection, hat_matrix

__all__ = [
    "BIN_CAPACITY_FRACTION", "PRIOR_OWN_CURVE_PROBABILITY", "MIN_SOC0_SLOPE_V_PER_CELL", "SOC0_SLOPE_WINDOW_SOC", "POINT_MODEL_SIGMA_V_PER_CELL", "POINT_NOISE_SIGMA_V_PER_CELL", "MIN_FIT_BINS",
    "CAPACITY_GRID_REL", "SOC0_GRID_SIGMAS", "SOC0_GRID_MAX_HALF_WIDTH", "SOC0_GRID_POINTS", "FINE_GRID_POINTS",
    "FINE_GRID_HALF_STEPS", "FINE_GRID_MIN_WEIGHT", "SOC0_SIGMA_FLOOR", "PackFit", "PackFitter",
]

#: Width of a charge bin, relative to the prior capacity: 2 % (50 bins over a full discharge).
BIN_CAPACITY_FRACTION = 0.02
#: Model error of one bin's OCV, V per cell: rest-curve hysteresis ~10 mV/cell (Plett 2015 ch. 2.7) and what
#: the filter's R0 and V_rc leave in ``V + R0 I + V_rc`` (10 % of a 0.1 V/cell IR drop).
POINT_MODEL_SIGMA_V_PER_CELL = 0.012
#: White voltage noise of one sample, V per cell (the filter's, battery_ekf.VOLTAGE_SIGMA_V_PER_CELL).
POINT_NOISE_SIGMA_V_PER_CELL = 0.012
#: Prior probability of "a curve of the pack's own" against "the base curve itself": even odds (the base curve is
#: a chemistry's typical table, which a pack of that chemistry may or may not follow).
PRIOR_OWN_CURVE_PROBABILITY = 0.5
#: Bins below which the fit is the prior.
MIN_FIT_BINS = 3
#: Floor of the base curve's slope where the first voltage's SoC is read, V per cell per unit SoC (the flattest
#: stretch of the LiPo table, 0.2 V/unit: learned_pack.MIN_END_SLOPE_V_PER_CELL), so a flat stretch does not
#: make the SoC_0 prior unbounded (the grid's half width bounds it anyway).
MIN_SOC0_SLOPE_V_PER_CELL = 0.2
#: The slope there is the mean over +- this SoC (the SoC read is not known to better than that).
SOC0_SLOPE_WINDOW_SOC = 0.05
#: Capacity grid, relative to its centre (the filter's present capacity): 1/1.6 to 1.6 in 2.1 % steps,
#: log-spaced (the configured prior's +-20 % at 1 sigma twice over, and a pack one size off).
CAPACITY_GRID_REL = np.geomspace(1.0 / 1.6, 1.6, 45)
#: SoC_0 grid: its centre (the filter's present SoC carried back by the charge drawn) +- this many prior
#: sigmas, at most ``SOC0_GRID_MAX_HALF_WIDTH``, in this many points (clipped to [0, 1]).
SOC0_GRID_SIGMAS = 3.0
SOC0_GRID_MAX_HALF_WIDTH = 0.2
SOC0_GRID_POINTS = 15
#: The fine grid around the coarse grid's most likely point: this many points per axis over +- this many coarse
#: steps; its moments are used when the coarse posterior puts at least ``FINE_GRID_MIN_WEIGHT`` on one point
#: (narrower than the coarse grid: a SoC_0 step of 0.03 is 10 mV on the LiPo plateau, as much as hysteresis).
FINE_GRID_POINTS = 13
FINE_GRID_HALF_STEPS = 1.5
#: 0.3: the coarse posterior is then concentrated (a spread one puts at most 1/15 on a point along SoC_0 and
#: less along Q; a third means a peak a step wide at most), so the fine grid around it is where the mass is.
FINE_GRID_MIN_WEIGHT = 0.3
#: Floor of the SoC_0 prior sigma: the filter's SoC sigma can collapse to ~0 on a long rest; 1e-3 (0.1 % of
#: SoC, ~0.4 mV on the LiPo plateau, far below hysteresis) keeps the grid's width and its Gaussian finite.
SOC0_SIGMA_FLOOR = 1e-3


@dataclass(frozen=True)
class PackFit:
    """The posterior: present SoC and capacity (mean and 2x2 covariance, order SoC, Q), the correction of the
    curve at its nodes (posterior mean and covariance, V per cell) and how many bins it rests on."""

    soc: float
    capacity_ah: float
    cov_soc_q: np.ndarray
    correction_v_per_cell: np.ndarray
    correction_cov: np.ndarray
    bins: int
    #: Posterior probability that the pack's curve is its own, not the base curve (``PRIOR_OWN_CURVE_PROBABILITY``
    #: before the fit has points).
    own_curve_probability: float = 0.0
    #: True when the moments are the own curve's (the more likely hypothesis; never before the fit has points).
    own_curve: bool = False
    #: The charge drawn the fit is at, Ah (its ``soc`` is the SoC then).
    charge_ah: float = 0.0
    #: The moments under the hypothesis not picked (the pack's own curve when the base curve is the more likely,
    #: and the other way; None before the fit has points): what the band mixes in with its probability.
    alternative: "PackFit | None" = None


class PackFitter:
    """Bins of (charge drawn, OCV) and the grid posterior over (SoC_0, Q) with the curve's correction integrated out."""

    def __init__(self, params: BatteryParams, *, soc0: float, soc0_sigma: float, q0_ah: float, q0_sigma_ah: float):
        self.curve = OcvCorrection.for_params(params)
        self.soc0 = float(soc0)
        self.soc0_sigma = math.hypot(max(float(soc0_sigma), SOC0_SIGMA_FLOOR), self.curve.soc_sigma_of_curve(
            self.soc0, SOC0_SLOPE_WINDOW_SOC, MIN_SOC0_SLOPE_V_PER_CELL))
        self.q0_ah, self.q0_sigma_ah = float(q0_ah), float(q0_sigma_ah)
        self.bin_ah = BIN_CAPACITY_FRACTION * self.q0_ah
        self._sum_c: dict[int, float] = {}
        self._sum_v: dict[int, float] = {}
        self._sum_var: dict[int, float] = {}
        self._n: dict[int, int] = {}
        prior = self.curve.prior_covariance()
        self._prior_c_inv = np.linalg.inv(prior)
        self._prior_c_logdet = float(np.linalg.slogdet(prior)[1])

    def add(self, charge_ah: float, ocv_v: float, ocv_var_v2: float = 0.0) -> None:
        """One sample: charge drawn since the start (Ah), the OCV seen then (pack volts) and the variance of that
        OCV from the filter's uncertain R0 and V_rc (pack V^2; correlated over a bin: averaged, not divided)."""
        if not (math.isfinite(charge_ah) and math.isfinite(ocv_v) and math.isfinite(ocv_var_v2)):
            return
        k = int(math.floor(charge_ah / self.bin_ah))
        self._sum_c[k] = self._sum_c.get(k, 0.0) + charge_ah
        self._sum_v[k] = self._sum_v.get(k, 0.0) + ocv_v / self.curve.cells
        self._sum_var[k] = self._sum_var.get(k, 0.0) + ocv_var_v2 / self.curve.cells**2
        self._n[k] = self._n.get(k, 0) + 1

    @property
    def bins(self) -> int:
        return len(self._n)

    def _points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        keys = sorted(self._n)
        n = np.array([self._n[k] for k in keys], dtype=float)
        c = np.array([self._sum_c[k] for k in keys]) / n
        v = np.array([self._sum_v[k] for k in keys]) / n
        var = (POINT_MODEL_SIGMA_V_PER_CELL**2 + POINT_NOISE_SIGMA_V_PER_CELL**2 / n
               + np.array([self._sum_var[k] for k in keys]) / n)
        return c, v, var

    def _grid(self, soc0: float, q_ah: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(SoC_0, Q) of every point of the coarse grid around (``soc0``, ``q_ah``), flattened, and its SoC_0 step."""
        half = min(SOC0_GRID_SIGMAS * self.soc0_sigma, SOC0_GRID_MAX_HALF_WIDTH)
        lo, hi = max(soc0 - half, 0.0), min(soc0 + half, 1.0)
        s0, q = np.meshgrid(np.linspace(lo, hi, SOC0_GRID_POINTS), q_ah * CAPACITY_GRID_REL, indexing="ij")
        return s0.ravel(), q.ravel(), (hi - lo) / (SOC0_GRID_POINTS - 1)

    def _log_prior(self, s0: np.ndarray, q: np.ndarray) -> np.ndarray:
        return -0.5 * (((s0 - self.soc0) / self.soc0_sigma) ** 2 + ((q - self.q0_ah) / self.q0_sigma_ah) ** 2)

    def fit(self, charge_now_ah: float, soc_now: float, q_ah: float) -> PackFit:
        """The posterior with the present charge drawn ``charge_now_ah`` (the prior alone below ``MIN_FIT_BINS``),
        on a grid around the filter's present SoC and capacity (``soc_now``, ``q_ah``)."""
        s0, q, ds = self._grid(min(max(soc_now + charge_now_ah / q_ah, 0.0), 1.0), q_ah)
        logp = self._log_prior(s0, q)
        if self.bins < MIN_FIT_BINS:  # the prior: the base curve (its scaled prior), the pack's own beside it
            c_mean = np.zeros((len(q), self.curve.size))
            prior = np.linalg.inv(self._prior_c_inv)
            p = PRIOR_OWN_CURVE_PROBABILITY
            return dataclasses.replace(
                _moments(s0, q, logp, charge_now_ah, c_mean, prior * OWN_CURVE_PRIOR_SCALE**2, self.bins, p),
                alternative=_moments(s0, q, logp, charge_now_ah, c_mean, prior, self.bins, p))
        m = self._marginal(s0, q)
        own = _own_curve_probability(logp, m)
        picked, other = (m.own, m.table) if own >= 0.5 else (m.table, m.own)  # the more likely hypothesis first
        alternative = _moments(s0, q, logp - 0.5 * other.quad, charge_now_ah, other.c_mean,
                               np.linalg.inv(other.a[int(np.argmax(logp - 0.5 * other.quad))]), self.bins, own)
        logp = logp - 0.5 * picked.quad
        best = int(np.argmax(logp))
        w = np.exp(logp - logp[best])
        if w[best] / w.sum() >= FINE_GRID_MIN_WEIGHT:
            k = np.linspace(-FINE_GRID_HALF_STEPS, FINE_GRID_HALF_STEPS, FINE_GRID_POINTS)
            ratio = CAPACITY_GRID_REL[1] / CAPACITY_GRID_REL[0]
            fs, fq = np.meshgrid(np.clip(s0[best] + k * ds, 0.0, 1.0), q[best] * ratio**k, indexing="ij")
            s0, q = fs.ravel(), fq.ravel()
            m = self._marginal(s0, q)
            picked = m.own if own >= 0.5 else m.table
            logp = self._log_prior(s0, q) - 0.5 * picked.quad
        fit = _moments(s0, q, logp, charge_now_ah, picked.c_mean, np.linalg.inv(picked.a[int(np.argmax(logp))]),
                       self.bins, own)
        return dataclasses.replace(fit, alternative=dataclasses.replace(alternative, own_curve=own < 0.5),
                                   own_curve=own >= 0.5)

    def _marginal(self, s0: np.ndarray, q: np.ndarray) -> "_Likelihoods":
        """The likelihoods of the bins at every grid point (constants common to all dropped)."""
        c, v, var = self._points()
        s = s0[:, None] - c[None, :] / q[:, None]                                  # (G, n)
        base = np.interp(s, self.curve.grid_soc, self.curve.base_on_grid_v)
        r = v[None, :] - base
        phi = hat_matrix(self.curve.nodes_soc, s.ravel()).reshape(s.shape + (self.curve.size,))
        # Points beyond empty (s < 0) have no curve to explain them: the held end value leaves them as residuals.
        dinv = 1.0 / var
        phi_w = np.swapaxes(phi, 1, 2) * dinv                                      # (G, K, n), batched BLAS below
        gram = phi_w @ phi
        b = (phi_w @ r[:, :, None])[:, :, 0]
        chi2 = (r * r) @ dinv
        own = _Gaussian.of(self._prior_c_inv, self._prior_c_logdet, gram, b, chi2)
        # The profile's curve itself, up to hysteresis: the prior scaled by OWN_CURVE_PRIOR_SCALE.
        k = OWN_CURVE_PRIOR_SCALE
        table = _Gaussian.of(self._prior_c_inv / k**2, self._prior_c_logdet + 2.0 * self.curve.size * math.log(k),
                             gram, b, chi2)
        return _Likelihoods(own=own, table=table)


@dataclass(frozen=True)
class _Gaussian:
    """The correction's posterior at every grid point under one prior: the residual and prior quadratic form at
    its mean, the marginal log likelihood, its mean and precision."""

    quad: np.ndarray
    marginal_ll: np.ndarray
    c_mean: np.ndarray
    a: np.ndarray

    @classmethod
    def of(cls, prior_inv: np.ndarray, prior_logdet: float, gram: np.ndarray, b: np.ndarray, chi2: np.ndarray):
        a = prior_inv[None] + gram
        c_mean = np.linalg.solve(a, b[:, :, None])[:, :, 0]
        quad = chi2 - np.sum(b * c_mean, axis=1)
        logdet_a = 2.0 * np.sum(np.log(np.diagonal(np.linalg.cholesky(a), axis1=1, axis2=2)), axis=1)
        return cls(quad, -0.5 * (quad + logdet_a + prior_logdet), c_mean, a)


@dataclass(frozen=True)
class _Likelihoods:
    """The correction's posterior at every grid point under the two hypotheses: a curve of the pack's own (the
    prior of ``ocv_learning``) and the base curve up to hysteresis (that prior scaled by OWN_CURVE_PRIOR_SCALE)."""

    own: "_Gaussian"
    table: "_Gaussian"


def _moments(s0: np.ndarray, q: np.ndarray, logp: np.ndarray, charge_now_ah: float, c_mean: np.ndarray,
             c_cov_best: np.ndarray, bins: int, own: float) -> PackFit:
    """The fit from a grid posterior: the present SoC and capacity (mean, covariance) and the correction (the
    posterior mean; the covariance at the most likely point plus the spread of the means over the grid)."""
    w = np.exp(logp - logp.max())
    w /= w.sum()
    soc_now = s0 - charge_now_ah / q
    mean = np.array([w @ soc_now, w @ q])
    d = np.stack([soc_now - mean[0], q - mean[1]])
    c_bar = w @ c_mean
    dc = c_mean - c_bar
    return PackFit(soc=float(mean[0]), capacity_ah=float(mean[1]), cov_soc_q=(d * w) @ d.T,
                   correction_v_per_cell=c_bar, correction_cov=c_cov_best + (dc.T * w) @ dc, bins=bins,
                   own_curve_probability=own, charge_ah=float(charge_now_ah))


def _log_sum_exp(x: np.ndarray) -> float:
    m = float(np.max(x))
    return m + math.log(float(np.sum(np.exp(x - m))))


def _own_curve_probability(log_prior: np.ndarray, m: _Likelihoods) -> float:
    """Posterior probability that the pack has a curve of its own (the correction's prior) rather than the base
    curve itself, at the prior odds ``PRIOR_OWN_CURVE_PROBABILITY``: the evidence of each, summed over the (SoC_0, Q) grid. Within each hypothesis
    (SoC_0, Q) are judged by the profile likelihood: the marginal one's Occam factor, right to
    compare the two hypotheses, would favour the capacity under which the points span the least of the curve
    (fewer nodes to pay for), a large one, even on the curve itself."""
    e_own = _log_sum_exp(log_prior + m.own.marginal_ll)
    e_table = _log_sum_exp(log_prior + m.table.marginal_ll)
    log_odds = e_table - e_own + math.log((1.0 - PRIOR_OWN_CURVE_PROBABILITY) / PRIOR_OWN_CURVE_PROBABILITY)
    return float(1.0 / (1.0 + math.exp(min(max(log_odds, -700.0), 700.0))))
