"""Calibration (fit the coefficients the profile has) and the two CLI commands end to end on a
MAVLink .tlog written from a synthetic flight (read back with powersvc.adapters.logs.open_log)."""
from __future__ import annotations

import json
import math
import struct
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from powersvc.cli import main
from powersvc.core.profile import load_profile
from powersvc.core.rotation import dcm_to_quat
from powersvc.discrepancy.fit import (calibrate, calibrate_battery, model_power_w, predict_voltage_v, quality,
                                      search_effects)
from powersvc.discrepancy.flight import FlightData, synthetic_flight

BASE = load_profile("generic-1500")
BASE_TEXT = resources.files("powersvc.core.profiles").joinpath("generic-1500.toml").read_text(encoding="utf-8")


def off_by_ten_percent(p):
    """The model's base coefficients wrong by 10 % (the truth is the shipped profile)."""
    e = p.effects
    return p.with_effects(
        induced={"induced_power_factor": e.get("induced", "induced_power_factor") * 1.10},
        blade_profile={"cd0": e.get("blade_profile", "cd0") * 0.90},
        parasite_drag={"drag_area_m2": e.get("parasite_drag", "drag_area_m2") * 1.10},
        avionics_load={"power_w": e.get("avionics_load", "power_w") * 0.90},
    )


def test_calibrate_recovers_a_ten_percent_error():
    fd, _ = synthetic_flight(BASE, seed=31)
    model = off_by_ten_percent(BASE)
    res = calibrate(model, fd, fit_battery=False)
    assert res.quality_before["rmse_w"] > 5.0
    # after: at the 2 W measurement noise; R^2 near 1
    assert res.quality_after["rmse_w"] < 2.6
    # R^2 limited by the noise alone: 1 - sigma^2 / var(P); allow 1.5x the noise variance
    var_p = float(np.nanvar(fd.power_w))
    assert res.quality_after["r2"] > 1 - 1.5 * 2.0**2 / var_p
    got = {r["param"]: r for r in res.power.table()}
    kappa = got["induced.induced_power_factor"]
    assert kappa["value"] == pytest.approx(1.38, rel=0.03)
    assert got["parasite_drag.drag_area_m2"]["value"] == pytest.approx(0.04, rel=0.05)
    # the CIs are finite and ordered
    for r in got.values():
        assert r["ci_low"] <= r["value"] <= r["ci_high"] and math.isfinite(r["stderr"])


def test_calibrate_first_then_discrepancy_names_the_hidden_effect():
    truth = BASE.with_effects(enabled=list(BASE.effects.enabled) + ["ground_effect"])
    fd, _ = synthetic_flight(truth, seed=32)
    model = off_by_ten_percent(BASE)
    cal = calibrate(model, fd, fit_battery=False)
    # the calibration bent its coefficients to absorb the ground effect: re-fit them after it
    res = search_effects(cal.profile, fd, recalibrate=True)
    assert res.found[0]["id"] == "ground_effect"
    # later rounds may re-fit coefficients of terms the profile has; no other missing effect
    assert [f["id"] for f in res.found if f["kind"] == "missing"] == ["ground_effect"]
    # calibration already absorbed much of the gap, so compare the part above the 2 W power
    # noise (which no model can remove): it at least halves with ground effect + re-fits
    def excess(rmse):
        return math.sqrt(max(rmse**2 - 2.0**2, 0.0))
    after = quality(fd.power_w, model_power_w(res.profile_after, fd), res.heldout_mask)["rmse_w"]
    assert excess(after) <= 0.5 * excess(res.found[0]["heldout_rmse_before_w"])
    # the ground-effect coefficient after the re-fit is the hidden one (1.0)
    assert res.profile_after.effects.get("ground_effect", "coefficient") == pytest.approx(1.0, rel=0.2)


def test_battery_r0_scale_from_the_voltage():
    fd, _ = synthetic_flight(BASE, seed=33)
    truth = BASE.with_effects(battery_resistance={"r0_scale": 2.0})
    v_true = predict_voltage_v(truth, fd, soc0=0.9)
    rng = np.random.default_rng(7)
    fd2 = FlightData(**{**fd.__dict__, "voltage_v": v_true + rng.normal(0, 0.01, fd.n)})
    table, prof, notes = calibrate_battery(BASE, fd2)
    vals = {r["param"]: r for r in table["params"]}
    assert vals["r0_scale"]["value"] == pytest.approx(2.0, rel=0.05)
    assert vals["initial_soc"]["value"] == pytest.approx(0.9, abs=0.02)
    assert prof.effects.get("battery_resistance", "r0_scale") == pytest.approx(2.0, rel=0.05)
    assert table["voltage_rmse_after_v"] < 0.02 < table["voltage_rmse_before_v"]
    # the 245 s flight draws ~0.75 Ah (> 15 % of 4 Ah): the capacity is fitted too
    assert vals["capacity_ah"]["value"] == pytest.approx(4.0, rel=0.05)
    # the first 60 s draw < 15 %: capacity is not identifiable, and the notes say so
    short = fd2.subset(fd2.t_s < 60.0)
    table, _, notes = calibrate_battery(BASE, short)
    assert "capacity_ah" not in {r["param"] for r in table["params"]} and any("capacity" in n for n in notes)


# ------------------------------------------------------------------------------------------
# A .tlog from a synthetic flight (8-byte big-endian microsecond stamp + MAVLink 2 frame).
def write_tlog(path: Path, fd: FlightData) -> None:
    from powersvc.adapters.mavlink_decode import new_mavlink
    from pymavlink.dialects.v20 import ardupilotmega as ml

    mav = new_mavlink()
    mav.srcSystem, mav.srcComponent = 1, 1
    q = dcm_to_quat(fd.r_world_from_body)
    dt = np.diff(fd.t_s, prepend=fd.t_s[0])
    pos = np.cumsum(fd.vel_ned_m_s * dt[:, None], axis=0)
    pos[:, 2] = -fd.height_agl_m
    with open(path, "wb") as f:
        def put(t, msg):
            f.write(struct.pack(">Q", int(1.7e15 + t * 1e6)) + msg.pack(mav))

        for k in range(fd.n):
            t = float(fd.t_s[k])
            ms = int(round(t * 1000)) + 1000
            if k % 10 == 0:
                put(t, ml.MAVLink_heartbeat_message(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_PX4,
                                                    ml.MAV_MODE_FLAG_SAFETY_ARMED, 0, ml.MAV_STATE_ACTIVE, 3))
            put(t, ml.MAVLink_attitude_quaternion_message(ms, *map(float, q[k]), *map(float, fd.rates_frd_rad_s[k]), [0.0] * 4))
            put(t, ml.MAVLink_global_position_int_message(ms, 473977000, 85455000, int(fd.height_agl_m[k] * 1000),
                                                          int(fd.height_agl_m[k] * 1000), 0, 0, 0, 65535))
            put(t, ml.MAVLink_local_position_ned_message(ms, *map(float, pos[k]), *map(float, fd.vel_ned_m_s[k])))
            mv = [int(round(fd.voltage_v[k] * 1000))] + [65535] * 9
            put(t, ml.MAVLink_battery_status_message(0, 0, 0, 32767, mv, int(round(fd.current_a[k] * 100)), -1, -1, -1))


@pytest.fixture(scope="module")
def drag_tlog(tmp_path_factory):
    """A flight whose truth has 1.5x the profile's drag area and a 12 W extra avionics load
    (flown at sea level like synthetic_flight: AMSL altitude = height, for the air_density term)."""
    d = tmp_path_factory.mktemp("tlog")
    truth = BASE.with_effects(parasite_drag={"drag_area_m2": 0.06}, avionics_load={"power_w": 17.0})
    fd, _ = synthetic_flight(truth, seed=41)
    path = d / "synthetic.tlog"
    write_tlog(path, fd)
    prof_path = d / "my-quad.toml"
    prof_path.write_text(BASE_TEXT.replace('name = "generic-1500"', 'name = "my-quad"'), encoding="utf-8")
    return path, prof_path


def test_cli_calibrate_writes_a_commented_valid_profile(drag_tlog, tmp_path, capsys):
    log, prof = drag_tlog
    out = tmp_path / "cal.toml"
    js = tmp_path / "cal.json"
    assert main(["calibrate", str(log), "--profile", str(prof), "--out", str(out), "--json", str(js), "--no-battery"]) == 0
    text = out.read_text()
    # the author's comments survive; the fitted lines say so
    assert "# UIUC propeller database" in text and "# 450 mm motor-to-motor diagonal" in text
    assert "calibrated: 95% CI" in text
    p = load_profile(out)
    assert p.effects.get("parasite_drag", "drag_area_m2") == pytest.approx(0.06, rel=0.1)
    # avionics, cd0, kappa and copper are nearly collinear on one flight (each adds ~constant
    # power in hover): what must be right is the power they add up to, e.g. in hover at 10 m
    truth = BASE.with_effects(parasite_drag={"drag_area_m2": 0.06}, avionics_load={"power_w": 17.0})
    from powersvc.core import rotor_model as rm
    hover = [float(rm.maneuver_power(q, rm.steady_state(q, 0.0, 0.0, height_agl_m=10.0)).total_power_w) for q in (p, truth)]
    assert hover[0] == pytest.approx(hover[1], rel=0.02)
    # what was written is what was fitted
    d = json.loads(js.read_text())
    rows = {r["param"]: r["value"] for r in d["params"]}
    assert p.effects.get("avionics_load", "power_w") == pytest.approx(rows["avionics_load.power_w"], rel=1e-5)
    assert d["after"]["rmse_w"] < 0.5 * d["before"]["rmse_w"]
    assert "RMSE" in capsys.readouterr().out


def test_cli_discrepancy_apply_updates_the_file_with_backup(drag_tlog, tmp_path):
    log, prof0 = drag_tlog
    prof = tmp_path / "quad.toml"
    truth_text = prof0.read_text().replace('"parasite_drag", ', "")  # the model lacks drag
    prof.write_text(truth_text)
    out = tmp_path / "out"
    assert main(["discrepancy", str(log), "--profile", str(prof), "--out", str(out), "--apply"]) == 0
    d = json.loads((out / "discrepancy.json").read_text())
    ids = [e["id"] for e in d["effects_found"]]
    assert ids[0] == "parasite_drag"
    for k in ("id", "coefficient", "ci_low", "ci_high", "delta_bic", "heldout_rmse_before_w", "heldout_rmse_after_w"):
        assert k in d["effects_found"][0]
    assert d["gap"]["after"]["rmse_w"] < 0.5 * d["gap"]["before"]["rmse_w"]
    assert d["regimes"] and all("bias_w" in r and "time_ranges_s" in r for r in d["regimes"])
    for png in ("residual_by_regime.png", "power_before_after.png", "regimes.png"):
        assert (out / png).stat().st_size > 1000
    assert (out / "discrepancy.md").read_text().startswith("# Discrepancy report")
    assert (tmp_path / "quad.toml.bak").read_text() == truth_text
    updated = load_profile(prof)
    assert updated.effects.is_on("parasite_drag")
    assert updated.effects.get("parasite_drag", "drag_area_m2") == pytest.approx(0.06, rel=0.1)
    assert "found by powersvc discrepancy" in prof.read_text()
    assert (out / "quad.discrepancy.toml").exists()


def test_cli_apply_refuses_a_shipped_profile(tmp_path, capsys):
    assert main(["discrepancy", str(tmp_path / "x.tlog"), "--profile", "generic-1500", "--apply"]) == 2
    assert "shipped" in capsys.readouterr().err


def test_cli_garbage_log_is_a_usage_error(tmp_path, capsys):
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(bytes(range(256)) * 10)
    assert main(["calibrate", str(bad), "--profile", "generic-1500"]) == 2
    err = capsys.readouterr().err
    assert "error" in err and "Traceback" not in err


def test_real_px4_log_is_refused_with_the_missing_inputs(ulog_path, capsys):
    """The real PX4 log has v_xy_valid = 0 throughout (no GPS/flow): horizontal velocity is
    unknown, so no sample can be modelled; the CLI must say exactly that, not invent a hover."""
    assert main(["discrepancy", str(ulog_path), "--profile", "generic-1500", "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert "horizontal velocity 925/925" in err and "Traceback" not in err


def test_real_px4_log_flight_data_keeps_what_it_has(ulog_path):
    from powersvc.adapters.logs import open_log

    fd = FlightData.from_samples(open_log(ulog_path))
    assert fd.n == 925
    assert np.all(np.isnan(fd.vel_ned_m_s[:, :2]))          # unknown stays unknown
    assert np.isfinite(fd.vel_ned_m_s[:, 2]).mean() > 0.95  # vertical velocity is valid
    airborne = fd.power_w > 400
    # the log's README: 28.5-31.0 V, up to 22.4 A
    assert 28.0 < np.nanmin(fd.voltage_v) and np.nanmax(fd.voltage_v) < 31.5
    assert np.nanmax(fd.current_a) < 23.0 and airborne.sum() > 500
