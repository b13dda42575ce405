"""PX4 baseline (docs/reference.md §7.1) against PX4's own defaults and formulas (src/lib/battery/battery.cpp,
module.yaml, the BAT_* parameters), on hand-computed battery-only streams."""
from __future__ import annotations

import dataclasses
import math

import pytest
from support.battery_stream import battery_samples, feed

from powersvc.core.battery_limit import BatteryLimit
from powersvc.core.profile import load_profile
from powersvc.estimation.baselines import PX4Baseline, PX4CoulombBaseline, PX4Params
from powersvc.samples import TelemetrySample

B = load_profile("f450").battery     # 4S LiPo, 1.5 Ah
N = 4
C_MAH = 1500.0
#: One 100 Hz update of a 50 s alpha filter: dt / (dt + tau) (PX4 AlphaFilter).
A1_50S = 0.01 / 50.01


def pack_v(v_cell):
    return N * v_cell


def test_defaults_are_px4s_with_the_true_pack():
    p = PX4Params.for_pack(B)
    # module.yaml: BAT1_V_EMPTY 3.6, BAT1_V_CHARGED 4.05, BAT1_R_INTERNAL -1 (online estimate);
    # BAT_LOW_THR 0.15, BAT_CRIT_THR 0.07, BAT_EMERGEN_THR 0.05, BAT_AVRG_CURRENT 15 A.
    assert (p.v_empty_v, p.v_charged_v, p.r_internal_ohm) == (3.6, 4.05, -1.0)
    assert (p.low_thr, p.crit_thr, p.emergen_thr, p.avrg_current_a) == (0.15, 0.07, 0.05, 15.0)
    assert (p.n_cells, p.capacity_mah, p.update_rate_hz) == (4, 1500.0, 100.0)
    assert PX4Params.for_pack(B, capacity_configured=False).capacity_mah == -1.0   # BAT1_CAPACITY default
    assert PX4Baseline(B).configuration_note == ""


def test_voltage_based_soc_is_linear_between_empty_and_charged_and_no_time_without_capacity():
    px4 = feed(PX4Baseline(B, capacity_configured=False), battery_samples(0.0, 5.0, 0.1, pack_v(3.825), 0.0))
    assert px4.soc == pytest.approx(0.5, abs=1e-9)   # 3.825 V is halfway from 3.6 to 4.05 V
    assert math.isnan(px4.time_remaining_s())
    assert math.isnan(px4.time_to_limit_s(BatteryLimit("soc", 0.15)))
    assert "BAT1_CAPACITY" in px4.configuration_note


def test_load_compensation_with_a_configured_internal_resistance():
    params = PX4Params(n_cells=N, r_internal_ohm=0.01)
    px4 = feed(PX4Baseline(B, params=params), battery_samples(0.0, 5.0, 0.1, pack_v(3.725), 10.0))
    assert px4.soc == pytest.approx(0.5, abs=1e-9)   # 3.725 V + 0.01 Ohm x 10 A = 3.825 V


def test_before_arming_the_average_current_is_bat_avrg_current():
    px4 = feed(PX4Baseline(B), battery_samples(0.0, 30.0, 0.1, pack_v(3.825), 3.0, armed=False))
    assert px4.i_avg_a == 15.0
    assert px4.time_remaining_s() == pytest.approx(px4.soc * C_MAH / 15000.0 * 3600.0, rel=1e-12)


@pytest.mark.parametrize("dt_s", [0.1, 1.0])
def test_average_current_is_px4s_50_s_filter_at_100_hz_whatever_the_telemetry_rate(dt_s):
    px4 = feed(PX4Baseline(B), battery_samples(0.0, 50.0, dt_s, pack_v(3.825), 10.0))
    # Reset to BAT_AVRG_CURRENT 15 A, then 5000 updates of 10 A: 10 + 5 (1 - a1)^5000 ~ 10 + 5 / e.
    assert px4.i_avg_a == pytest.approx(10.0 + 5.0 * (1.0 - A1_50S) ** 5000, rel=1e-9)
    assert px4.i_avg_a == pytest.approx(10.0 + 5.0 / math.e, rel=1e-3)


def test_estimate_initialises_two_seconds_after_connecting():
    px4 = PX4Baseline(B)
    feed(px4, battery_samples(0.0, 2.0, 0.1, pack_v(3.825), 0.0))
    assert not px4.initialized
    px4.update(TelemetrySample(t_s=2.1, voltage_v=pack_v(3.825), current_a=0.0))
    assert px4.initialized


def test_fusion_weight_is_per_px4_update_so_the_voltage_pulls_within_a_second():
    params = PX4Params(n_cells=N, capacity_mah=C_MAH, r_internal_ohm=0.0)
    px4 = feed(PX4Baseline(B, params=params), battery_samples(0.0, 3.0, 0.1, pack_v(4.05), 0.0))
    assert px4.soc == 1.0
    feed(px4, battery_samples(3.1, 13.0, 0.1, pack_v(3.825), 0.0))
    # w = 0.03 (1 - 0.5) = 0.015 per update at 100 Hz: a 0.67 s time constant, so after 10 s the fused SoC
    # is the voltage-based 0.5. (Applied per second instead, it would still read ~0.93.)
    assert px4.soc == pytest.approx(0.5, abs=1e-3)


def test_soc_is_capped_by_coulomb_counting_and_time_is_soc_capacity_over_average_current():
    params = PX4Params(n_cells=N, capacity_mah=C_MAH, r_internal_ohm=0.01)
    px4 = feed(PX4Baseline(B, params=params), battery_samples(0.0, 54.0, 0.1, pack_v(4.2), 10.0))
    # 4.2 V/cell is above BAT1_V_CHARGED: SoC_v = 1, weight 0; 10 A over 54 s = 150 mAh of 1500.
    assert px4.discharged_mah == pytest.approx(150.0, rel=1e-9)
    assert px4.soc == pytest.approx(0.9, rel=1e-9)
    i_avg = 10.0 + 5.0 * (1.0 - A1_50S) ** 5400
    assert px4.time_remaining_s() == pytest.approx(0.9 * C_MAH / (i_avg * 1e3) * 3600.0, rel=1e-9)


def test_negative_current_is_charge_and_minus_one_amp_is_invalid():
    px4 = feed(PX4Baseline(B), battery_samples(0.0, 18.0, 0.1, pack_v(3.825), -2.0))
    assert px4.discharged_mah == pytest.approx(-2.0 * 18.0 / 3.6, rel=1e-9)     # -10 mAh
    # The average filter takes max(I, 0) = 0: it decays from 15 A.
    assert px4.i_avg_a == pytest.approx(15.0 * (1.0 - A1_50S) ** 1800, rel=1e-9)
    invalid = feed(PX4Baseline(B), battery_samples(0.0, 5.0, 0.1, pack_v(3.825), -1.0))
    assert invalid.discharged_mah == 0.0


@pytest.mark.parametrize("soc,warning", [(0.5, "none"), (0.10, "low"), (0.06, "critical"), (0.04, "emergency")])
def test_warnings_follow_bat_thresholds(soc, warning):
    params = PX4Params(n_cells=N, r_internal_ohm=0.0)
    px4 = feed(PX4Baseline(B, params=params), battery_samples(0.0, 5.0, 0.1, pack_v(3.6 + 0.45 * soc), 0.0))
    assert px4.soc == pytest.approx(soc, abs=1e-9)
    assert px4.warning == warning


def test_rls_recovers_the_pack_resistance_and_compensates_the_sag():
    r_cell, ocv_cell = 0.02, 3.9

    def current(t):
        return 5.0 if int(t) % 2 == 0 else 25.0
    px4 = feed(PX4Baseline(B, capacity_configured=False),
               battery_samples(0.0, 60.0, 0.1, lambda t: pack_v(ocv_cell - r_cell * current(t)), current))
    assert px4.r_internal_ohm_per_cell == pytest.approx(r_cell, rel=0.05)
    assert px4.soc == pytest.approx((ocv_cell - 3.6) / 0.45, abs=0.02)


def test_a_disconnect_starts_the_charge_count_again():
    px4 = feed(PX4Baseline(B), battery_samples(0.0, 10.0, 0.1, pack_v(3.825), 10.0))
    assert px4.discharged_mah > 0.0
    px4.update(TelemetrySample(t_s=10.1, voltage_v=0.5, current_a=0.0))   # below 2.1 V: not connected
    assert px4.discharged_mah == 0.0 and not px4.connected
    feed(px4, battery_samples(10.2, 11.2, 0.1, pack_v(3.825), 10.0))
    # 11 updates of 0.1 s at 10 A, the first over the interval since the disconnected sample.
    assert px4.discharged_mah == pytest.approx(10.0 * 1.1 / 3.6, rel=1e-9)


def test_time_to_limit_runs_px4s_formula_to_the_limit():
    params = PX4Params(n_cells=N, capacity_mah=C_MAH, r_internal_ohm=0.01)
    px4 = feed(PX4Baseline(B, params=params), battery_samples(0.0, 54.0, 0.1, pack_v(4.2), 10.0))
    i_avg = 10.0 + 5.0 * (1.0 - A1_50S) ** 5400
    h = 3600.0 / i_avg            # s per Ah at the average current

    assert px4.time_to_limit_s(BatteryLimit("soc", 0.15)) == pytest.approx((0.9 - 0.15) * 1.5 * h, rel=1e-9)
    assert px4.time_to_limit_s(BatteryLimit("charge_ah", 0.3)) == pytest.approx((1.35 - 0.3) * h, rel=1e-9)
    # Linear OCV 3.6..4.05 V: E(s) = n C (3.6 s + 0.225 s^2) = 4 x 1.5 x (0.72 + 0.009) = 4.374 Wh at s = 0.2.
    assert px4.time_to_limit_s(BatteryLimit("energy_wh", 4.374)) == pytest.approx((0.9 - 0.2) * 1.5 * h, rel=1e-9)
    # 3.5 V loaded + 0.01 Ohm x I_avg at rest, on the same line.
    soc_at_v = (3.5 + 0.01 * i_avg - 3.6) / 0.45
    assert px4.time_to_limit_s(BatteryLimit("cell_voltage", 3.5)) == pytest.approx((0.9 - soc_at_v) * 1.5 * h,
                                                                                   rel=1e-9)
    assert px4.time_to_limit_s(BatteryLimit("soc", 0.95)) == 0.0          # already past it
    assert px4.time_to_limit_s(BatteryLimit("soc", 0.0)) == pytest.approx(px4.time_remaining_s(), rel=1e-12)


def test_default_voltages_on_a_liion_pack_are_labelled():
    liion = dataclasses.replace(B, chemistry="liion", cutoff_v_per_cell=3.0)
    assert "BAT1_V_EMPTY" in PX4Baseline(liion).configuration_note
    # A careful Li-ion user: PX4's LiPo points carried to the Li-ion table at the same charge. On the LiPo
    # table 3.6 V is SoC 0.05 x (3.6 - 3.27) / (3.61 - 3.27) and 4.05 V is 0.8 + 0.1 x 5 / 8; the Li-ion
    # table reads 2.75 + 0.45 x 0.33 / 0.34 = 3.1868 V and 3.98 + 0.1 x 5 / 8 = 4.0425 V there.
    p = PX4Params.for_pack(liion, pack_voltages=True)
    assert p.v_empty_v == pytest.approx(2.75 + 0.45 * 0.33 / 0.34, rel=1e-9)
    assert p.v_charged_v == pytest.approx(3.98 + 0.1 * 5.0 / 8.0, rel=1e-9)
    assert PX4Baseline(liion, params=p).configuration_note == ""
    lipo = PX4Params.for_pack(B, pack_voltages=True)
    assert (lipo.v_empty_v, lipo.v_charged_v) == pytest.approx((3.6, 4.05), rel=1e-12)
    told = PX4Baseline(B, params=PX4Params(n_cells=N, capacity_mah=1200.0))
    assert "1200 mAh for a 1500 mAh pack" in told.configuration_note


def test_a_clock_that_restarts_restarts_the_estimate():
    px4 = feed(PX4Baseline(B), battery_samples(100.0, 110.0, 0.1, pack_v(3.825), 10.0))
    feed(px4, battery_samples(0.0, 1.0, 0.1, pack_v(3.825), 10.0))
    assert px4.discharged_mah == pytest.approx(10.0 * 1.0 / 3.6, rel=1e-9)
    px4.update(TelemetrySample(t_s=0.95, voltage_v=pack_v(3.825), current_a=10.0))   # a small step back: ignored
    assert px4.discharged_mah == pytest.approx(10.0 * 1.0 / 3.6, rel=1e-9)


def test_coulomb_baseline_counts_down_from_px4s_boot_soc():
    params = PX4Params(n_cells=N, capacity_mah=C_MAH, r_internal_ohm=0.0)
    stream = battery_samples(0.0, 38.1, 0.1, pack_v(3.825), 10.0)
    cc = feed(PX4CoulombBaseline(B, params=params), stream)
    # Boot SoC from the voltage, 0.5; then 10 A from the initialisation (t = 2.1 s) to 38.1 s = 100 mAh.
    assert cc.soc_initial == pytest.approx(0.5, abs=1e-9)
    assert cc.soc == pytest.approx(0.5 - 100.0 / C_MAH, rel=1e-9)
    # PX4 itself keeps following the voltage: the fixed point of its update, SoC_v - d / (C w) with
    # d = 10 A x 10 ms = 1/36 mAh per update and w = 0.015.
    assert feed(PX4Baseline(B, params=params), stream).soc == pytest.approx(0.5 - (1.0 / 36.0) / C_MAH / 0.015,
                                                                          abs=1e-9)


def test_the_boot_reset_takes_the_raw_current_and_skips_an_unknown_one():
    # battery.cpp: resetInternalResistanceEstimation(_voltage_v, _current_a) while not yet initialized; the
    # cell-voltage filter restarts at V / n + R I with the current as measured (charging: negative).
    params = PX4Params(n_cells=N, r_internal_ohm=0.01)
    px4 = PX4Baseline(B, params=params)
    px4.update(TelemetrySample(t_s=0.0, voltage_v=pack_v(3.825), current_a=-2.0))
    assert px4.v_cell_filtered_v == pytest.approx(3.825 - 0.01 * 2.0, abs=1e-12)
    assert px4.rls.ocv_v == pytest.approx(pack_v(3.825), abs=1e-12)
    # An unknown current: no reset (the RLS keeps its updateParams() state), the filter starts at V / n.
    unknown = PX4Baseline(B, params=params)
    ocv0 = unknown.rls.ocv_v
    unknown.update(TelemetrySample(t_s=0.0, voltage_v=pack_v(3.825), current_a=math.nan))
    assert unknown.rls.ocv_v == ocv0 != pytest.approx(pack_v(3.825))
    assert unknown.v_cell_filtered_v == pytest.approx(3.825, abs=1e-12)
