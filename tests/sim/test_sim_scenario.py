"""Scenario files, the scenario pilot, the runner, the truth file and the powersim CLI."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from powersvc.core.profile import ProfileError
from sim import cli
from sim.runner import Pacing, Runner, offset_url
from sim.scenario import ScenarioError, VehicleConfig, build_profile, load_scenario, parse_scenario
from sim.truth import load_truth

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

SCENARIOS = Path(cli.__file__).resolve().parent / "scenarios"


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


# ---------------------------------------------------------------------------------------------- parsing
def test_shipped_scenarios_parse():
    files = sorted(SCENARIOS.glob("*.toml"))
    assert len(files) >= 3
    for f in files:
        sc = load_scenario(f)
        assert sc.steps
        build_profile(sc.vehicle)


@pytest.mark.parametrize("text, fragment", [
    ("[[steps]]\nfly = {}\n", "unknown step"),
    ("[[steps]]\ngoto = { north_m = 1, east_m = 2 }\n", "alt_m"),
    ("[[steps]]\nhover = { s = -1 }\n", "hover.s"),
    ("[[steps]]\nrepeat = { until = \"forever\", steps = [ { hover = { s = 1 } } ] }\n", "until"),
    ("[[steps]]\nrepeat = { until = \"cutoff\", steps = [] }\n", "empty"),
    ("[vehicle]\nwind_ned_m_s = [1, 2]\n[[steps]]\nland = {}\n", "wind_ned_m_s"),
    ("[vehicle]\ncolour = \"red\"\n[[steps]]\nland = {}\n", "unknown key"),
    ("[vehicle]\nprofile = \"f450\"\n", "no [[steps]]"),
    ("[[steps]\n", "invalid TOML"),
])
def test_bad_scenarios_name_the_problem(tmp_path, text, fragment):
    with pytest.raises(ScenarioError, match=None) as exc:
        load_scenario(_write(tmp_path, text))
    assert fragment in str(exc.value)


def test_garbage_and_missing_scenario_files(tmp_path):
    p = tmp_path / "g.toml"
    p.write_bytes(b"\xff\xfe\x00garbage\x9c")
    with pytest.raises(ScenarioError):
        load_scenario(p)
    with pytest.raises(ScenarioError):
        load_scenario(tmp_path / "missing.toml")


def test_vehicle_config_builds_the_profile():
    base = build_profile(VehicleConfig(profile="generic-1500"))
    prof = build_profile(VehicleConfig(profile="generic-1500", payload_kg=0.5, avionics_w=12.0,
                                       effects=("ground_effect",), effects_off=("blade_profile",),
                                       capacity_factor=0.8, r0_factor=2.0))
    assert prof.total_mass_kg == pytest.approx(base.total_mass_kg + 0.5)
    assert prof.effects.is_on("ground_effect") and not prof.effects.is_on("blade_profile")
    assert prof.effects.get("avionics_load", "power_w") == 12.0
    assert prof.battery.capacity_ah == pytest.approx(0.8 * base.battery.capacity_ah)
    assert prof.battery.r0_ohm == pytest.approx(2.0 * base.battery.r0_ohm)
    with pytest.raises(ProfileError):
        build_profile(VehicleConfig(effects=("warp_drive",)))
    with pytest.raises(ProfileError):
        build_profile(VehicleConfig(capacity_factor=0.0))


def test_offset_url_follows_px4_multi_vehicle_ports():
    assert offset_url("udpout:127.0.0.1:14540", 0) == "udpout:127.0.0.1:14540"
    assert offset_url("udpout:127.0.0.1:14540", 3) == "udpout:127.0.0.1:14543"
    assert offset_url("udpout:127.0.0.1:14550", 3) == "udpout:127.0.0.1:14550"  # GCS port shared
    assert offset_url("tcpin:0.0.0.0:5760", 1) == "tcpin:0.0.0.0:5761"


def test_runner_rejects_bad_arguments():
    with pytest.raises(ValueError):
        Runner([], pacing=Pacing(mode="warp"))
    with pytest.raises(ValueError):
        Runner([], pacing=Pacing(speedup=0.0))
    with pytest.raises(ValueError):
        Runner([], tick_s=math.nan)


# ---------------------------------------------------------------------------------------------- flying
@pytest.fixture(scope="module")
def cutoff_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("cutoff")
    truth, tlog = d / "truth.npz", d / "flight.tlog"
    rc = cli.main(["--scenario", str(SCENARIOS / "fly_to_cutoff.toml"), "--truth", str(truth), "--tlog", str(tlog)])
    return rc, truth, tlog


def test_scenario_to_cutoff_ends_landed_and_disarmed(cutoff_run):
    rc, truth, _ = cutoff_run
    assert rc == 0
    arrs, meta = load_truth(truth)
    assert meta["profile"] == "generic-1500"
    t_cut, t_land = meta["cutoff_time_s"], meta["landing_time_s"]
    assert t_cut is not None and t_land is not None
    # Emergency landing from 10 m starts at the cutoff: at most ~10 m / 0.7 m/s + detection.
    assert 0 < t_land - t_cut < 10.0 / 0.7 + 5.0
    assert not bool(arrs["armed"][-1])
    assert int(arrs["landed_state"][-1]) == 1
    assert arrs["pos_ned_m"][-1, 2] == 0.0
    # The cutoff in the file is where the low-passed terminal voltage crossed the cutoff voltage.
    # (PX4 filters the battery voltage with ~1 s; a takeoff current spike dips below the cutoff briefly.)
    t, volts = arrs["t_s"], arrs["battery_voltage_v"]
    filt = np.empty_like(volts)
    filt[0] = volts[0]
    for k in range(1, len(volts)):
        a = (t[k] - t[k - 1]) / (1.0 + (t[k] - t[k - 1]))
        filt[k] = filt[k - 1] + a * (volts[k] - filt[k - 1])
    cutoff_v = 4 * 3.5  # generic-1500: 4S, cutoff_v_per_cell 3.5
    t_cross = t[int(np.argmax(filt <= cutoff_v))]
    assert t_cross == pytest.approx(t_cut, abs=0.3)
    assert volts.min() < cutoff_v  # the raw voltage does go below: why the filter matters
    # Truth fields present with the right shapes.
    n = len(arrs["t_s"])
    for k, shape in (("pos_ned_m", (n, 3)), ("q_wxyz", (n, 4)), ("omega_rad_s", (n, 4)), ("thrust_n", (n, 4)),
                     ("rotor_power_w", (n, 4)), ("battery_ocv_v", (n,)), ("effect_induced_w", (n,))):
        assert arrs[k].shape == shape, k
    assert np.all(np.diff(arrs["t_s"]) > 0)
    # Energy bookkeeping over the whole flight.
    assert arrs["battery_consumed_wh"][-1] == pytest.approx(meta["energy_integral_wh"], rel=0.005)


def test_cutoff_during_the_takeoff_ends_the_flight_landed_and_disarmed(tmp_path):
    # generic-1500 (4S, 3.5 V/cell cutoff) at 7 % charge: it arms (above BAT_EMERGEN_THR) but reaches the cutoff in the
    # climb to 60 m (40 s at MPC_TKO_SPEED 1.5 m/s). The repeat until the cutoff cannot be flown; the pilot ends the
    # flight there, well within the duration, instead of waiting for a takeoff that never completes.
    sc = _write(tmp_path, "[vehicle]\nprofile = \"generic-1500\"\ninitial_soc = 0.07\n[[steps]]\ntakeoff = { alt_m = 60 }\n"
                          "[[steps]]\nrepeat = { until = \"cutoff\", steps = [ { hover = { s = 10 } } ] }\n"
                          "[[steps]]\nland = {}\n")
    truth = tmp_path / "t.npz"
    assert cli.main(["--scenario", str(sc), "--truth", str(truth), "--duration", "300"]) == 0
    arrs, meta = load_truth(truth)
    t_cut, t_land = meta["cutoff_time_s"], meta["landing_time_s"]
    assert t_cut is not None and t_land is not None and t_cut < t_land
    alt_at_cut = -float(arrs["pos_ned_m"][int(np.searchsorted(arrs["t_s"], t_cut)), 2])
    assert 0.5 < alt_at_cut < 55.0                     # in the climb, short of the takeoff altitude
    assert arrs["t_s"][-1] < 150.0                      # ended after the landing, not at the duration
    assert not bool(arrs["armed"][-1]) and int(arrs["landed_state"][-1]) == 1
    assert float(np.max(-arrs["pos_ned_m"][:, 2])) < 60.0


def test_scenario_tlog_has_px4_heartbeats(cutoff_run):
    from pymavlink import mavutil

    _, _, tlog = cutoff_run
    assert tlog.stat().st_size > 1000
    m = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    types = set()
    for _ in range(2000):
        msg = m.recv_match()
        if msg is None:
            break
        types.add(msg.get_type())
    assert {"HEARTBEAT", "BATTERY_STATUS", "GLOBAL_POSITION_INT"} <= types


def test_two_vehicles_in_one_process(tmp_path, capsys):
    sc = _write(tmp_path, "[vehicle]\nprofile = \"f450\"\n[[steps]]\ntakeoff = { alt_m = 3 }\n"
                          "[[steps]]\nhover = { s = 2 }\n[[steps]]\nland = {}\n")
    truth = tmp_path / "t.npz"
    assert cli.main(["--scenario", str(sc), "--vehicles", "2", "--truth", str(truth)]) == 0
    out = capsys.readouterr().out
    assert "vehicle 1:" in out and "vehicle 2:" in out
    a1, m1 = load_truth(tmp_path / "t_1.npz")
    a2, m2 = load_truth(tmp_path / "t_2.npz")
    assert (m1["sysid"], m2["sysid"]) == (1, 2)
    assert m1["seed"] != m2["seed"]
    assert not a1["armed"][-1] and not a2["armed"][-1]


@pytest.mark.parametrize("argv", [
    ["--wind", "1,2"], ["--wind", "a,b,c"], ["--turbulence", "-1"], ["--effect", "warp_drive"],
    ["--vehicles", "0"], ["--initial-soc", "1.5"], ["--speedup", "0"], ["--speedup", "2", "--lockstep"],
    ["--profile", "no-such-profile", "--duration", "1"], ["--scenario", "/nonexistent.toml"], ["--bogus"],
])
def test_cli_bad_arguments_exit_2_with_one_line(argv, capsys):
    try:
        rc = cli.main(argv)
    except SystemExit as exc:
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("powersim: error:")


def test_cli_help_shows_defaults(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "default: generic-1500" in out and "--lockstep" in out and "--truth" in out
