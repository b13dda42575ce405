"""The pack's own OCV curve, learned: the profile's curve (its own ``ocv_soc``/``ocv_v_per_cell``, else its
chemistry's table) plus a correction at a few SoC nodes, which the pack fitter (``pack_fit``) learns.

    OCV(SoC) = n_cells * (base(SoC) + sum_k c_k phi_k(SoC))

``phi_k`` are the hat functions of the nodes ``OCV_NODES_SOC`` (linear interpolation between the node
values, held at the ends), so the learned curve is piecewise linear on the union of the base table's
breakpoints and the nodes: :meth:`OcvCorrection.table` is exact, and a ``BatteryParams`` with that table as
``ocv_soc``/``ocv_v_per_cell`` is the learned pack's curve everywhere the core reads one.

Prior of the correction (volts per cell, docs/estimation.md "Learned pack"): zero mean, a node sigma that
grows towards empty, where published curves of one chemistry differ most, and a squared-exponential
correlation between nodes (``OCV_CORRELATION_SOC``), so what the voltage shows at one SoC carries, in part,
to the SoC just below it that the flight has not reached yet.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.profile import BatteryParams

__all__ = [
    "OCV_NODES_SOC", "OCV_NODE_SIGMA_V_PER_CELL", "OCV_CORRELATION_SOC", "OCV_OFFSET_SIGMA_V_PER_CELL", "OCV_TILT_REL_SIGMA", "PLATEAU_SOC",
    "OWN_CURVE_PRIOR_SCALE", "TABLE_GRID_STEP_SOC", "base_curve", "hat_matrix", "OcvCorrection",
]

#: SoC nodes of the correction: dense near empty (where the curves bend and differ, and where the end of
#: the flight is decided) and near full (the first few percent of a charge fall fast on some cells), every
#: 0.1 on the plateau.
OCV_NODES_SOC = (0.0, 0.03, 0.06, 0.10, 0.15, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 0.95, 1.0)
#: Prior 1-sigma of the local part of the correction at each node, V per cell: derived from published rest
#: curves that the benchmark does not use (``prior_derivation``, ``prior_cells.toml``: four LiPo, three LiHV,
#: two Li-ion 18650 cells from fuel-gauge tables and a cell measurement; docs/estimation.md "Where the priors
#: come from"). Each curve minus its chemistry's table, less its offset and tilt over the plateau; at each
#: node the 90 % upper confidence bound of the sigma of those rests (``PRIOR_SIGMA_CONFIDENCE``), rounded up
#: to 10 mV: 0.28 V at empty (the knee: fuel gauges put empty at 3.0-3.3 V), 0.01-0.03 V on the plateau,
#: 0.06-0.11 V near full (Li-ion cells topping at 4.12-4.18 V).
OCV_NODE_SIGMA_V_PER_CELL = (0.28, 0.13, 0.08, 0.05, 0.03, 0.03, 0.01, 0.02, 0.02, 0.01, 0.02, 0.03, 0.06, 0.10, 0.11)
#: Correlation length of the local part, in SoC: curves bend over 10-20 % of SoC.
OCV_CORRELATION_SOC = 0.1
#: Prior 1-sigma of an offset of the whole curve, V per cell (``prior_derivation``: the held-out curves' plateau
#: offsets from their tables, -0.03..+0.14 V, root mean square 0.055 V, its 90 % upper bound, up to 10 mV).
OCV_OFFSET_SIGMA_V_PER_CELL = 0.09
#: Prior 1-sigma of a tilt of the whole curve about full charge, relative to the base curve's mean slope between
#: 20 and 70 % SoC (its plateau): the held-out curves' relative plateau slopes against their tables (-7 % ..
#: +29 %, root mean square 13 %; its 90 % upper bound, up to 0.05; ``prior_derivation``). A steeper curve and a
#: smaller pack look alike on the plateau, so this sets how much the plateau says about the capacity; the knee
#: near empty, which no smooth correction makes, says more.
OCV_TILT_REL_SIGMA = 0.2
#: The plateau over which the base curve's mean slope is taken.
PLATEAU_SOC = (0.2, 0.7)
#: Scale of the whole prior when the profile gives the pack's own curve (``ocv_soc``: measured, or learned by
#: ``powersvc calibrate`` from a log of the pack) rather than its chemistry's table: what is left to learn is
#: hysteresis and ageing, ~10 mV per cell (Plett 2015 ch. 2.7): a quarter of the prior (its offset's 0.09 V
#: becomes 22 mV, its plateau's 0.01-0.03 V 3-8 mV).
OWN_CURVE_PRIOR_SCALE = 0.25
#: Spacing of the fine grid added to the learned table (the table is exact anyway; the grid keeps it
#: readable for a ground station and the calibrate output).
TABLE_GRID_STEP_SOC = 0.05


def base_curve(params: BatteryParams) -> tuple[np.ndarray, np.ndarray]:
    """The curve the profile gives (SoC ascending, V per cell), as arrays: its own table when it has one, else
    the chemistry's (the one accessor, ``BatteryParams.ocv_curve_v_per_cell``)."""
    soc, v = params.ocv_curve_v_per_cell
    return np.asarray(soc, dtype=float), np.asarray(v, dtype=float)


def hat_matrix(nodes: np.ndarray, soc: np.ndarray) -> np.ndarray:
    """(len(soc), K) values of the hat functions of ``nodes`` at ``soc`` (held at the ends)."""
    s = np.clip(np.asarray(soc, dtype=float), nodes[0], nodes[-1])
    j = np.clip(np.searchsorted(nodes, s, side="right") - 1, 0, len(nodes) - 2)
    f = (s - nodes[j]) / (nodes[j + 1] - nodes[j])
    out = np.zeros((s.size, len(nodes)))
    rows = np.arange(s.size)
    out[rows, j] = 1.0 - f
    out[rows, j + 1] += f
    return out


@dataclass(frozen=True)
class OcvCorrection:
    """The base curve, the correction nodes and the fine table the learned curve lives on."""

    cells: int
    nodes_soc: np.ndarray
    #: The learned curve's breakpoints (union of the base table's, the nodes and a fine grid) ...
    grid_soc: np.ndarray
    #: ... the base curve there (V per cell) and the hat functions there, (G, K).
    base_on_grid_v: np.ndarray
    basis_on_grid: np.ndarray
    #: Scale of the prior: 1 on a chemistry's table, ``OWN_CURVE_PRIOR_SCALE`` on the pack's own curve.
    prior_scale: float = 1.0

    @classmethod
    def for_params(cls, params: BatteryParams) -> "OcvCorrection":
        b_soc, b_v = base_curve(params)
        nodes = np.asarray(OCV_NODES_SOC, dtype=float)
        fine = np.linspace(0.0, 1.0, int(round(1.0 / TABLE_GRID_STEP_SOC)) + 1)
        grid = np.unique(np.round(np.concatenate([b_soc, nodes, fine]), 9))
        scale = OWN_CURVE_PRIOR_SCALE if params.ocv_soc else 1.0
        return cls(int(params.cells_series), nodes, grid, np.interp(grid, b_soc, b_v), hat_matrix(nodes, grid), scale)

    @property
    def plateau_slope_v_per_cell(self) -> float:
        """Mean slope of the base curve over ``PLATEAU_SOC``, V per cell per unit SoC."""
        lo, hi = PLATEAU_SOC
        v = np.interp([lo, hi], self.grid_soc, self.base_on_grid_v)
        return float((v[1] - v[0]) / (hi - lo))

    @property
    def size(self) -> int:
        return len(self.nodes_soc)

    def prior_covariance(self) -> np.ndarray:
        """(K, K) prior covariance of the node corrections, (V per cell)^2."""
        sig = np.asarray(OCV_NODE_SIGMA_V_PER_CELL, dtype=float)
        d = self.nodes_soc[:, None] - self.nodes_soc[None, :]
        below_full = 1.0 - self.nodes_soc
        tilt = OCV_TILT_REL_SIGMA * self.plateau_slope_v_per_cell
        return self.prior_scale**2 * (OCV_OFFSET_SIGMA_V_PER_CELL**2 + tilt**2 * np.outer(below_full, below_full)
                                      + np.outer(sig, sig) * np.exp(-0.5 * (d / OCV_CORRELATION_SOC) ** 2))

    def soc_sigma_of_curve(self, soc: float, window_soc: float, min_slope_v_per_cell: float) -> float:
        """1-sigma of the SoC read from a voltage on the base curve at ``soc`` when the pack's curve is its own: the
        prior's sigma of the curve there over the base curve's mean slope within +- ``window_soc`` (at least
        ``min_slope_v_per_cell``)."""
        row = self.basis(soc)
        lo, hi = max(soc - window_soc, 0.0), min(soc + window_soc, 1.0)
        v = np.interp([lo, hi], self.grid_soc, self.base_on_grid_v)
        slope = max(float((v[1] - v[0]) / max(hi - lo, 1e-9)), min_slope_v_per_cell)
        return float(math.sqrt(max(float(row @ self.prior_covariance() @ row), 0.0)) / slope)

    def basis(self, soc: float) -> np.ndarray:
        """(K,) hat-function values at ``soc``."""
        return hat_matrix(self.nodes_soc, np.array([soc]))[0]

    def table_v_per_cell(self, corr_v_per_cell: np.ndarray) -> np.ndarray:
        """The learned curve at ``grid_soc``, V per cell."""
        return self.base_on_grid_v + self.basis_on_grid @ np.asarray(corr_v_per_cell, dtype=float)
