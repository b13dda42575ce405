"""The estimator's priors come from published cells the benchmark does not use, and the constants in the code
are what ``prior_derivation`` computes from them (docs/estimation.md "Where the priors come from")."""
from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from powersvc.discrepancy import pack_curve
from powersvc.estimation import battery_ekf, ocv_learning
from powersvc.estimation.prior_derivation import (HeldOutCurve, ResistanceTable, arrhenius_k, curve_deviation,
                                                  derive_max_unseen_soc, derive_priors, load_prior_cells,
                                                  low_soc_gain)

FOREIGN_CURVES = Path(__file__).resolve().parents[2] / "benchmarks" / "foreign" / "ocv_curves.toml"


@pytest.fixture(scope="module")
def derived():
    return derive_priors()


def test_ocv_prior_constants_are_the_derived_ones(derived):
    assert ocv_learning.OCV_NODE_SIGMA_V_PER_CELL == pytest.approx(derived.ocv.node_sigma_v_per_cell, abs=1e-9)
    assert ocv_learning.OCV_OFFSET_SIGMA_V_PER_CELL == pytest.approx(derived.ocv.offset_sigma_v_per_cell, abs=1e-9)
    assert ocv_learning.OCV_TILT_REL_SIGMA == pytest.approx(derived.ocv.tilt_rel_sigma, abs=1e-9)


def test_r0_prior_and_unseen_charge_are_the_derived_ones(derived):
    assert battery_ekf.R0_PUBLISHED_LOW_SOC_GAIN == pytest.approx(derived.r0.low_soc_gain, abs=1e-9)
    assert battery_ekf.R0_PUBLISHED_ARRHENIUS_K == pytest.approx(derived.r0.arrhenius_k, abs=1e-6)
    assert battery_ekf.R0_PRIOR_ARRHENIUS_K == battery_ekf.R0_PUBLISHED_ARRHENIUS_K
    assert pack_curve.MAX_UNSEEN_SOC == pytest.approx(derived.max_unseen_soc, abs=1e-9)


def test_held_out_cells_are_not_the_suites_truth():
    """No held-out curve is (or is a sampling of) a truth curve of the foreign suite."""
    with open(FOREIGN_CURVES, "rb") as f:
        truth = tomllib.load(f)
    cells = load_prior_cells()
    for c in cells.curves:
        for name, t in truth.items():
            s = np.linspace(max(c.soc[0], 0.1), 0.9, 17)
            gap = np.abs(np.interp(s, c.soc, c.v_per_cell) - np.interp(s, t["soc"], t["v_per_cell"]))
            assert gap.max() > 0.01, f"{c.name} repeats the suite's {name}"
    assert {c.chemistry for c in cells.curves} == {"lipo", "lihv", "liion"}
    for chem, n_min in (("lipo", 3), ("lihv", 3), ("liion", 2)):
        assert sum(c.chemistry == chem for c in cells.curves) >= n_min


def test_curve_deviation_recovers_a_hand_made_offset_and_tilt():
    """The table itself shifted by 50 mV and tilted 20 % steeper about full: offset, tilt, no local rest."""
    from powersvc.core.profile import OCV_TABLES_V_PER_CELL
    soc, v = (np.asarray(x, dtype=float) for x in OCV_TABLES_V_PER_CELL["lipo"])
    slope = (np.interp(0.7, soc, v) - np.interp(0.2, soc, v)) / 0.5
    d = curve_deviation(HeldOutCurve("made", "lipo", soc, v + 0.05 - 0.2 * slope * (1.0 - soc)))
    assert d.offset_v == pytest.approx(0.05, abs=1e-9)
    assert d.tilt_rel == pytest.approx(0.2, abs=1e-9)
    assert np.nanmax(np.abs(d.local_v)) == pytest.approx(0.0, abs=1e-9)


def test_arrhenius_and_rise_on_hand_worked_tables():
    """R doubling from 25 to 0 degC is k = ln 2 / (1/273.15 - 1/298.15) = 2258 K; a table built as
    100 (1 + 0.4 exp(-s / 0.1)) gives g = 0.4."""
    soc = np.array([0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.8, 1.0])
    rise = 100.0 * (1.0 + 0.4 * np.exp(-soc / 0.1))
    table = ResistanceTable("made", soc, np.array([0.0, 25.0]), np.column_stack([2.0 * rise, rise]))
    assert arrhenius_k(table) == pytest.approx(np.log(2.0) / (1 / 273.15 - 1 / 298.15), rel=1e-9)
    assert low_soc_gain(table) == pytest.approx(0.4, rel=1e-9)


def test_unseen_charge_on_the_table_itself_is_exact():
    """Curves equal to the tables read the charge exactly: every step is within tolerance (0.5)."""
    from powersvc.core.profile import OCV_TABLES_V_PER_CELL
    same = tuple(HeldOutCurve(ch, ch, np.asarray(s, dtype=float), np.asarray(v, dtype=float))
                 for ch, (s, v) in OCV_TABLES_V_PER_CELL.items())
    assert derive_max_unseen_soc(same) == pytest.approx(0.5)
