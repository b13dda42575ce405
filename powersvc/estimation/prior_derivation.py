"""The estimator's priors, derived from published cell data that the benchmark does not use
(``prior_cells.toml`` beside this module; docs/estimation.md "Where the priors come from").

The constants live in the code that uses them (``ocv_learning``: the OCV correction's node sigmas, offset and
tilt; ``battery_ekf``: the R0 shape a profile without one gets; ``discrepancy.pack_curve``: how much of the
usable charge calibrate may take from the profile's curve), as literals; ``tests/estimation/
test_prior_derivation.py`` recomputes them here and asserts they match. The foreign suite's truth curves
(``benchmarks/foreign/ocv_curves.toml``) are held out: none of the cells here is among them.

* **OCV prior.** Each held-out curve minus its chemistry's table (``OCV_TABLES_V_PER_CELL``) is split the way
  the prior is built: a least-squares offset plus tilt about full charge over the plateau (``PLATEAU_SOC``),
  and what is left at the correction's nodes (the local part). The prior is zero-mean: each sigma is the upper
  ``PRIOR_SIGMA_CONFIDENCE`` confidence bound of a zero-mean Gaussian's sigma from the n curves (root mean
  square x sqrt(n / chi2_(1 - confidence)(n))), so that a few curves do not make the prior narrower than they
  allow; rounded up.
* **Unseen charge.** Calibrate takes the SoC below the lowest rest voltage a log reached from the profile's
  curve. At the table's SoC s, a held-out curve reaches the same voltage at s', so the usable charge read
  through the table is off by (s' - s) / (1 - s). ``MAX_UNSEEN_SOC`` is the largest s (in 0.05 steps) at which
  the root mean square of that over the curves is within ``CALIBRATE_CAPACITY_REL_TOLERANCE``.
* **R0 shape.** A fuel gauge's resistance table against charge and temperature: the Arrhenius temperature
  k = ln(R(0 C) / R(T_ref)) / (1/T_0 - 1/T_ref) over the plateau rows, and the gain g of the rise near empty
  R(s) = R_mid (1 + g exp(-s / scale)) fitted at room temperature over the charge a flight uses
  (s >= ``R0_RISE_MIN_SOC``); the median over the cells.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from ..core.profile import KELVIN_AT_0_C, OCV_TABLES_V_PER_CELL, R0_LOW_SOC_SCALE_DEFAULT
from .ocv_learning import OCV_NODES_SOC, PLATEAU_SOC

__all__ = [
    "PRIOR_CELLS_PATH", "PRIOR_SIGMA_CONFIDENCE", "CALIBRATE_CAPACITY_REL_TOLERANCE", "R0_RISE_MIN_SOC", "UNSEEN_SOC_STEP",
    "HeldOutCurve", "ResistanceTable", "PriorCells", "CurveDeviation", "OcvPrior", "R0Shape", "DerivedPriors",
    "load_prior_cells", "curve_deviation", "sigma_upper_bound", "derive_ocv_prior", "derive_max_unseen_soc", "arrhenius_k",
    "low_soc_gain", "derive_r0_shape", "derive_priors",
]

PRIOR_CELLS_PATH = Path(__file__).with_name("prior_cells.toml")
#: Confidence of the upper bound taken as a prior sigma from n curves (chi-square, n degrees of freedom): 90 %,
#: a one-sided bound at the usual 10 % level; with nine curves it is 1.47 x their root mean square.
PRIOR_SIGMA_CONFIDENCE = 0.9
#: The relative error of the usable charge that calibrate may take from the profile's curve: 5 %, the issue's
#: target for the median error of the time remaining (a capacity error passes into it one to one).
CALIBRATE_CAPACITY_REL_TOLERANCE = 0.05
#: Step of the candidate ``MAX_UNSEEN_SOC`` values (and its rounding, downwards).
UNSEEN_SOC_STEP = 0.05
#: Lowest SoC the rise near empty is fitted over: PX4's BAT_EMERGEN_THR default, 5 % (PX4 parameter
#: reference; below it the vehicle lands), the lowest charge a flight is planned to reach. The fuel-gauge
#: tables' last 1-2 % rise 5-1000 fold (they define their own 3.0 V empty there).
R0_RISE_MIN_SOC = 0.05
#: Rounding of the derived constants (priors rounded wide: sigmas up).
_SIGMA_STEP_V = 0.01
_TILT_STEP = 0.05
_K_STEP = 10.0
_GAIN_STEP = 0.05


@dataclass(frozen=True)
class HeldOutCurve:
    name: str
    chemistry: str
    soc: np.ndarray
    v_per_cell: np.ndarray


@dataclass(frozen=True)
class ResistanceTable:
    name: str
    soc: np.ndarray
    temperature_c: np.ndarray
    #: (len(soc), len(temperature_c)) resistance scale, percent.
    scale_percent: np.ndarray


@dataclass(frozen=True)
class PriorCells:
    curves: tuple[HeldOutCurve, ...]
    resistance: tuple[ResistanceTable, ...]


def load_prior_cells(path: Path = PRIOR_CELLS_PATH) -> PriorCells:
    """The held-out curves and resistance tables of ``path``."""
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    curves = tuple(HeldOutCurve(name, str(c["chemistry"]), np.asarray(c["soc"], dtype=float),
                                np.asarray(c["v_per_cell"], dtype=float)) for name, c in doc["curves"].items())
    tables = tuple(ResistanceTable(name, np.asarray(r["soc"], dtype=float), np.asarray(r["temperature_c"], dtype=float),
                                   np.asarray(r["scale_percent"], dtype=float)) for name, r in doc["resistance"].items())
    return PriorCells(curves, tables)


def _table(chemistry: str) -> tuple[np.ndarray, np.ndarray]:
    soc, v = OCV_TABLES_V_PER_CELL[chemistry]
    return np.asarray(soc, dtype=float), np.asarray(v, dtype=float)


@dataclass(frozen=True)
class CurveDeviation:
    """A held-out curve against its chemistry's table, in the parts of the prior (V per cell)."""

    offset_v: float
    #: Plateau slope relative to the table's, minus 1.
    tilt_rel: float
    #: The rest at ``OCV_NODES_SOC`` (NaN at nodes outside the curve's SoC range).
    local_v: np.ndarray


def curve_deviation(curve: HeldOutCurve) -> CurveDeviation:
    """Least-squares offset + tilt about full charge over the plateau, and the local rest at the nodes."""
    t_soc, t_v = _table(curve.chemistry)
    lo, hi = PLATEAU_SOC
    s = np.linspace(lo, hi, 51)
    d = np.interp(s, curve.soc, curve.v_per_cell) - np.interp(s, t_soc, t_v)
    a = np.column_stack([np.ones_like(s), 1.0 - s])
    (offset, tilt_v), *_ = np.linalg.lstsq(a, d, rcond=None)
    slope = (np.interp(hi, t_soc, t_v) - np.interp(lo, t_soc, t_v)) / (hi - lo)
    nodes = np.asarray(OCV_NODES_SOC, dtype=float)
    covered = (nodes >= curve.soc[0]) & (nodes <= curve.soc[-1])
    dn = np.interp(nodes, curve.soc, curve.v_per_cell) - np.interp(nodes, t_soc, t_v)
    local = np.where(covered, dn - offset - tilt_v * (1.0 - nodes), np.nan)
    # d = offset + tilt_v (1 - s): a curve steeper by r x slope sits r x slope x (1 - s) lower below full.
    return CurveDeviation(float(offset), float(-tilt_v / slope), local)


def _rms(x: np.ndarray, axis=None) -> np.ndarray:
    return np.sqrt(np.nanmean(np.square(x), axis=axis))


def sigma_upper_bound(x: np.ndarray, axis=None) -> np.ndarray:
    """Upper ``PRIOR_SIGMA_CONFIDENCE`` bound of the sigma of zero-mean samples ``x`` (NaN: missing)."""
    n = np.sum(np.isfinite(x), axis=axis)
    return _rms(x, axis=axis) * np.sqrt(n / chi2.ppf(1.0 - PRIOR_SIGMA_CONFIDENCE, n))


def _up(x, step: float):
    return np.round(np.ceil(np.asarray(x) / step - 1e-9) * step, 6)


@dataclass(frozen=True)
class OcvPrior:
    node_sigma_v_per_cell: tuple[float, ...]
    offset_sigma_v_per_cell: float
    tilt_rel_sigma: float


def derive_ocv_prior(curves: tuple[HeldOutCurve, ...]) -> OcvPrior:
    """The upper confidence bound of each part's sigma over the curves, rounded up (nodes and offset to 10 mV,
    tilt to 0.05)."""
    devs = [curve_deviation(c) for c in curves]
    local = np.vstack([d.local_v for d in devs])
    node = _up(sigma_upper_bound(local, axis=0), _SIGMA_STEP_V)
    offset = float(_up(sigma_upper_bound(np.array([d.offset_v for d in devs])), _SIGMA_STEP_V))
    tilt = float(_up(sigma_upper_bound(np.array([d.tilt_rel for d in devs])), _TILT_STEP))
    return OcvPrior(tuple(float(x) for x in node), offset, tilt)


def _unseen_error(curve: HeldOutCurve, soc: float) -> float:
    """(s' - s) / (1 - s): s' where the curve reaches the table's voltage at s."""
    t_soc, t_v = _table(curve.chemistry)
    v = float(np.interp(soc, t_soc, t_v))
    v_mono = np.maximum.accumulate(curve.v_per_cell)
    s_curve = float(np.interp(v, v_mono, curve.soc))
    return (s_curve - soc) / (1.0 - soc)


def derive_max_unseen_soc(curves: tuple[HeldOutCurve, ...],
                          rel_tolerance: float = CALIBRATE_CAPACITY_REL_TOLERANCE) -> float:
    """Largest SoC (a multiple of ``UNSEEN_SOC_STEP`` up to 0.5) at which the usable charge read through the
    table is within ``rel_tolerance`` (root mean square over the curves); 0 when none is."""
    steps = np.arange(1, int(round(0.5 / UNSEEN_SOC_STEP)) + 1) * UNSEEN_SOC_STEP
    ok = [float(s) for s in steps
          if float(_rms(np.array([_unseen_error(c, float(s)) for c in curves]))) <= rel_tolerance]
    return round(max(ok), 6) if ok else 0.0


def _column(table: ResistanceTable, temperature_c: float) -> np.ndarray:
    j = int(np.argmin(np.abs(table.temperature_c - temperature_c)))
    if abs(table.temperature_c[j] - temperature_c) > 5.0:
        raise ValueError(f"{table.name}: no column within 5 C of {temperature_c} C")
    return table.scale_percent[:, j]


def _room_column_c(table: ResistanceTable) -> float:
    """The table's room-temperature column (20 or 25 C)."""
    return float(table.temperature_c[np.argmin(np.abs(table.temperature_c - 25.0))])


def arrhenius_k(table: ResistanceTable) -> float:
    """Median over the plateau rows of ln(R(0 C) / R(room)) / (1/T_0 - 1/T_room), K."""
    t_ref = _room_column_c(table)
    lo, hi = PLATEAU_SOC
    rows = (table.soc >= lo) & (table.soc <= hi)
    ratio = _column(table, 0.0)[rows] / _column(table, t_ref)[rows]
    inv = 1.0 / KELVIN_AT_0_C - 1.0 / (KELVIN_AT_0_C + t_ref)
    return float(np.median(np.log(ratio) / inv))


def low_soc_gain(table: ResistanceTable, scale: float = R0_LOW_SOC_SCALE_DEFAULT) -> float:
    """g of R(s) = R_mid (1 + g exp(-s / scale)), least squares at room temperature over s >= R0_RISE_MIN_SOC."""
    r = _column(table, _room_column_c(table))
    keep = table.soc >= R0_RISE_MIN_SOC - 1e-9
    a = np.column_stack([np.ones(int(keep.sum())), np.exp(-table.soc[keep] / scale)])
    (r_mid, r_rise), *_ = np.linalg.lstsq(a, r[keep], rcond=None)
    return float(max(r_rise / r_mid, 0.0))


@dataclass(frozen=True)
class R0Shape:
    low_soc_gain: float
    arrhenius_k: float


def derive_r0_shape(tables: tuple[ResistanceTable, ...]) -> R0Shape:
    """Median over the tables, rounded (gain to 0.05, k to 10 K)."""
    g = float(np.median([low_soc_gain(t) for t in tables]))
    k = float(np.median([arrhenius_k(t) for t in tables]))
    return R0Shape(float(np.round(round(g / _GAIN_STEP) * _GAIN_STEP, 6)), float(round(k / _K_STEP) * _K_STEP))


@dataclass(frozen=True)
class DerivedPriors:
    ocv: OcvPrior
    max_unseen_soc: float
    r0: R0Shape


def derive_priors(cells: PriorCells | None = None) -> DerivedPriors:
    """Every derived prior constant from the held-out cells."""
    cells = load_prior_cells() if cells is None else cells
    return DerivedPriors(derive_ocv_prior(cells.curves), derive_max_unseen_soc(cells.curves),
                         derive_r0_shape(cells.resistance))
