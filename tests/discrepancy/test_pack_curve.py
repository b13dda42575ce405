"""``powersvc calibrate`` learns a pack's curve from a log that went low: synthetic discharges of truth
packs whose rest curves are published ones, not the profile's (the references: those curves, the
truth capacity and R0 put in), and the refusal of a log that did not go low enough.

Truth curves (per cell, SoC 0..1):
* LiPo: Analog Devices (Maxim) Application Note 4189, Table 1 (a Li-ion polymer cell, 10 % steps),
  against the profile's ``lipo`` table;
* Li-ion: the Panasonic NCR18650BF datasheet discharge curve (10 % steps, its long sloped tail to
  2.5 V), against the ``liion`` table.
"""
from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest

from powersvc.core import battery as bat
from powersvc.core.profile import load_profile
from powersvc.discrepancy.pack_curve import MAX_UNSEEN_SOC, NotLowEnough, PackLog, learn_pack_curve
from powersvc.cli import main
from support.pack_log import CurrentPlan, truth_discharge, write_battery_tlog

SOC_10 = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
AN4189_LIPO = (3.306, 3.687, 3.741, 3.775, 3.793, 3.821, 3.884, 3.945, 4.008, 4.086, 4.177)
NCR18650BF = (2.502, 3.146, 3.372, 3.449, 3.532, 3.602, 3.680, 3.764, 3.842, 3.936, 4.032)
#: 0.8 C cruise with 1.6 C dashes and 0.4 C slow legs of the nameplate's 4 Ah (generic-1500, 4S).
PLAN = CurrentPlan(cruise_a=12.8, dash_a=25.6, slow_a=6.4)


def nameplate(chemistry: str):
    prof = load_profile("generic-1500")
    return prof if chemistry == "lipo" else prof.replace("battery", chemistry="liion", cutoff_v_per_cell=3.0)


def truth_pack(prof, curve):
    """The pack the log comes from: its own curve, 90 % of the nameplate capacity, R0 +30 % rising
    2.5-fold at empty and doubling from 25 to 0 degC (Ea/R 2260 K), R1 +20 %."""
    b = prof.battery
    return dataclasses.replace(b, capacity_ah=0.9 * b.capacity_ah, ocv_soc=SOC_10, ocv_v_per_cell=curve,
                               r0_ohm=1.3 * b.r0_ohm, r0_low_soc_gain=1.5, r0_low_soc_scale=0.08,
                               r0_arrhenius_k=2260.0, rc_r1_ohm=1.2 * b.rc_r1_ohm)


@pytest.fixture(scope="module", params=["lipo", "liion"])
def learned(request):
    prof = nameplate(request.param)
    curve = AN4189_LIPO if request.param == "lipo" else NCR18650BF
    truth = truth_pack(prof, curve)
    plog = truth_discharge(truth, end_soc=0.06, plan=PLAN, seed=5)
    return request.param, prof, truth, curve, learn_pack_curve(prof, plog)


def test_the_rest_voltage_against_the_charge_drawn_is_the_truth_curve(learned):
    # The curve's raw points, OCV against the coulomb count, do not depend on the usable charge:
    # within 10 mV/cell of the truth on the median node, 20 mV/cell on every node.
    _, _, truth, curve, fit = learned
    q = np.array(fit.charge_nodes_ah)
    err = np.array(fit.ocv_nodes_v_per_cell) - np.interp(1.0 - q / truth.capacity_ah, SOC_10, curve)
    assert np.median(np.abs(err)) < 0.010 and np.max(np.abs(err)) < 0.020


def test_the_usable_charge_is_the_truths(learned):
    # The tail below the lowest rest voltage reached (SoC 0.06) comes from the profile's curve: the
    # LiPo table's tail sits within 2 % of AN4189's, the Li-ion table's within 6 % of the NCR18650BF's.
    chem, _, truth, _, fit = learned
    assert fit.capacity_ah == pytest.approx(truth.capacity_ah, rel=0.04 if chem == "lipo" else 0.07)
    assert fit.drawn_ah == pytest.approx(0.94 * truth.capacity_ah, rel=0.01)


def test_the_learned_curve_against_soc_is_the_truth_curve(learned):
    chem, _, _, curve, fit = learned
    soc = np.linspace(0.15 if chem == "lipo" else 0.25, 0.95, 15)
    err = np.interp(soc, fit.ocv_soc, fit.ocv_v_per_cell) - np.interp(soc, SOC_10, curve)
    assert np.max(np.abs(err)) < (0.025 if chem == "lipo" else 0.040)
    assert fit.ocv_soc[0] == 0.0 and fit.ocv_soc[-1] == 1.0 and np.all(np.diff(fit.ocv_v_per_cell) >= 0)


def test_r0_its_rise_near_empty_and_in_the_cold(learned):
    _, prof, truth, _, fit = learned
    got = fit.battery(prof.battery)
    # Compared in one state of the pack, the charge drawn (each pack's SoC of it: its own Q).
    for soc, temp_c, rel in ((0.5, 25.0, 0.05), (0.5, 5.0, 0.05), (0.08, 25.0, 0.15)):
        drawn_ah = (1.0 - soc) * truth.capacity_ah
        mine = float(bat.r0_ohm_at(got, 1.0 - drawn_ah / fit.capacity_ah, temp_c))
        assert mine == pytest.approx(float(bat.r0_ohm_at(truth, soc, temp_c)), rel=rel)
    assert fit.rc_tau_s == pytest.approx(truth.rc_r1_ohm * truth.rc_c1_f, rel=0.25)
    # The pack voltage under the measured current: within 50 mV RMS (4S) where the nameplate pack is 10x off.
    assert fit.voltage_rmse_after_v < 0.05 and fit.voltage_rmse_after_v < 0.1 * fit.voltage_rmse_before_v


def test_a_log_that_did_not_go_low_is_refused_saying_how_low_it_went():
    prof = nameplate("lipo")
    plog = truth_discharge(truth_pack(prof, AN4189_LIPO), end_soc=0.4, plan=PLAN, seed=6)
    with pytest.raises(NotLowEnough) as exc:
        learn_pack_curve(prof, plog)
    msg = str(exc.value)
    assert "\n" not in msg and "did not go low enough" in msg and "V/cell" in msg
    # How low: the rest voltage of truth SoC 0.4 (3.793 V/cell) and its SoC by the profile's curve.
    reached = float(re.search(r"reached ([0-9.]+) V/cell", msg).group(1))
    assert reached == pytest.approx(3.793, abs=0.015) and f"SoC {MAX_UNSEEN_SOC:.2f}" in msg


def test_calibrate_writes_the_learned_pack_into_the_profile(tmp_path, capsys):
    prof = nameplate("lipo")
    truth = truth_pack(prof, AN4189_LIPO)
    log, out, js = tmp_path / "pack.tlog", tmp_path / "learned.toml", tmp_path / "fit.json"
    # Warming from 5 to 20 degC: BATTERY_STATUS.temperature (cdegC) carries it to the fit.
    plog = truth_discharge(truth, end_soc=0.06, plan=PLAN, seed=7)
    write_battery_tlog(log, plog, prof.battery.cells_series)
    assert main(["calibrate", str(log), "--profile", "generic-1500", "--out", str(out), "--json", str(js)]) == 0
    printed = capsys.readouterr().out
    assert "battery telemetry only" in printed and "pack curve" in printed
    learned = load_profile(out).battery
    # The written profile is the fit (the reference for the fit itself is above) and it is the
    # truth's pack to the same tolerances.
    fit = json.loads(js.read_text())["pack_curve"]
    assert learned.ocv_soc == pytest.approx(fit["ocv_soc"], abs=1e-6)
    assert learned.capacity_ah == pytest.approx(fit["capacity_ah"], rel=1e-5)
    assert learned.capacity_ah == pytest.approx(truth.capacity_ah, rel=0.04)
    # 1 Hz BATTERY_STATUS in mV and cA: from SoC 0.2 up within 25 mV/cell.
    soc = np.linspace(0.2, 0.95, 16)
    assert np.interp(soc, learned.ocv_soc, learned.ocv_v_per_cell) == pytest.approx(
        np.interp(soc, SOC_10, AN4189_LIPO), abs=0.025)
    assert "learned by powersvc calibrate" in out.read_text()
    assert learned.r0_arrhenius_k == pytest.approx(truth.r0_arrhenius_k, rel=0.15)


def test_calibrate_refuses_a_log_that_did_not_go_low_in_one_line(tmp_path, capsys):
    prof = nameplate("lipo")
    log = tmp_path / "half.tlog"
    write_battery_tlog(log, truth_discharge(truth_pack(prof, AN4189_LIPO), end_soc=0.5, plan=PLAN, seed=8),
                       prof.battery.cells_series)
    assert main(["calibrate", str(log), "--profile", "generic-1500"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "did not go low enough" in err[0] and "V/cell" in err[0]


def test_a_sparse_log_with_the_autopilots_charge_counter():
    # BATTERY_STATUS every 12 s (as battery-only logs of real packs have it): the charge
    # drawn from the autopilot's counter (mAh), the curve within 25 mV/cell, the usable charge 4 %.
    prof = nameplate("lipo")
    truth = truth_pack(prof, AN4189_LIPO)
    full = truth_discharge(truth, end_soc=0.08, plan=PLAN, seed=9)
    k = np.flatnonzero(np.diff(np.floor(full.t_s / 12.0), prepend=-1.0) > 0)
    sparse = PackLog(full.t_s[k], full.voltage_v[k], full.current_a[k], full.temperature_c[k], full.consumed_ah[k])
    fit = learn_pack_curve(prof, sparse)
    q = np.array(fit.charge_nodes_ah)
    err = np.array(fit.ocv_nodes_v_per_cell) - np.interp(1.0 - q / truth.capacity_ah, SOC_10, AN4189_LIPO)
    assert np.max(np.abs(err)) < 0.025
    assert fit.capacity_ah == pytest.approx(truth.capacity_ah, rel=0.04)


def test_a_start_soc_that_leaves_too_little_span_is_refused():
    prof = nameplate("lipo")
    plog = truth_discharge(truth_pack(prof, AN4189_LIPO), end_soc=0.06, plan=PLAN, seed=10)
    with pytest.raises(ValueError, match="spans too little"):
        learn_pack_curve(prof, plog, start_soc=0.3)


def test_a_steady_cold_log_keeps_r0s_cold_rise_once():
    """A log at a steady 2 degC (span < MIN_TEMPERATURE_SPAN_C: k not learnable) is fitted at its own
    temperature; the written pack refers that R0 back to 25 degC with the k the filter assumes
    (R0_PRIOR_ARRHENIUS_K for a nameplate without one) and carries that k, so R0 at 2 degC is the truth's
    again (its rise neither lost nor counted twice) and the 25 degC value is below it by that factor."""
    from powersvc.estimation.battery_ekf import R0_PRIOR_ARRHENIUS_K
    prof = nameplate("lipo")
    assert prof.battery.r0_arrhenius_k == 0.0
    truth = truth_pack(prof, AN4189_LIPO)
    plog = truth_discharge(truth, end_soc=0.06, plan=PLAN, seed=9, temp_start_c=2.0, temp_end_c=2.0)
    fit = learn_pack_curve(prof, plog)
    assert fit.r0_arrhenius_k == R0_PRIOR_ARRHENIUS_K
    b = fit.battery(prof.battery)
    r0_cold = float(bat.r0_ohm_at(b, 0.5, 2.0))
    assert r0_cold == pytest.approx(float(bat.r0_ohm_at(truth, 0.5, 2.0)), rel=0.12)
    factor = np.exp(R0_PRIOR_ARRHENIUS_K * (1.0 / 275.15 - 1.0 / 298.15))
    assert fit.r0_ohm == pytest.approx(r0_cold / factor, rel=0.02)
