"""The `powersvc` power/endurance/profile/effects subcommands, run as a user would (subprocess)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from powersvc.core import endurance as en
from powersvc.core import literature as lit
from powersvc.core.effects import CATALOG
from powersvc.core.profile import load_profile, shipped_profile_names

DOC = Path(__file__).resolve().parents[2] / "docs" / "physics.md"


def run(*args, module="powersvc.cli"):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=60)


def run_json(*args):
    r = run(*args, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.parametrize("model, speed, climb", [("momentum", 0.0, 0.0), ("zeng", 10.0, 0.0), ("rotor", 5.0, 1.0), ("liu", 0.0, 4.14)])
def test_power_json_equals_library(model, speed, climb):
    prof = {"momentum": "f450", "zeng": "zeng-default", "rotor": "generic-1500", "liu": "dji-air2"}[model]
    rep = run_json("power", "--profile", prof, "--model", model, "--speed", str(speed), "--climb", str(climb))
    ref = lit.get_model(load_profile(prof), model).power(speed, climb)
    assert rep["profile"] == prof and rep["model"] == model
    assert rep["inputs"] == {"speed_h_m_s": speed, "climb_m_s": climb}
    assert rep["total_power_w"] == pytest.approx(float(ref["total_power_w"]), rel=1e-12)
    for k in rep["terms"]:
        assert rep[k] == pytest.approx(float(ref[k]), rel=1e-12, abs=1e-12)
        assert rep["units"][k] == "W"
    assert set(rep["terms"]) == {k for k in ref if k not in ("total_power_w", "rotor_power_w")}
    if model == "rotor":
        np.testing.assert_allclose(rep["rotor_power_w"], ref["rotor_power_w"], rtol=1e-12)
        assert len(rep["rotor_power_w"]) == 4
    else:
        assert "rotor_power_w" not in rep
    # The seed reference values through the CLI.
    if model == "momentum":
        assert rep["total_power_w"] == pytest.approx(137.46, rel=0.005)
    if model == "zeng":
        assert rep["total_power_w"] == pytest.approx(126.03, rel=0.005)
    if model == "liu":
        assert rep["total_power_w"] == pytest.approx(186.18, rel=0.005)


def test_endurance_json_equals_library():
    rep = run_json("endurance", "--profile", "f450", "--model", "momentum")
    p = load_profile("f450")
    s = en.endurance(p, "momentum")
    assert rep["flight_time_ideal_s"] == pytest.approx(581.4, rel=0.005)  # seed 001: 9.69 min
    assert rep["flight_time_ideal_s"] == pytest.approx(s.flight_time_ideal_s, rel=1e-12)
    assert rep["flight_time_to_cutoff_s"] == pytest.approx(s.flight_time_to_cutoff_s, rel=1e-12)
    assert rep["reason"] == s.reason == "cutoff_voltage"
    assert rep["flight_time_to_cutoff_s"] < rep["flight_time_ideal_s"]
    assert rep["units"]["flight_time_ideal_s"] == "s"


def test_human_output_has_units():
    r = run("power", "--profile", "f450", "--model", "momentum")
    assert r.returncode == 0 and "137.46" in r.stdout and " W" in r.stdout
    r = run("endurance", "--profile", "f450", "--model", "momentum")
    assert r.returncode == 0 and "9.69 min" in r.stdout and "cutoff_voltage" in r.stdout


def test_profile_new_show_list(tmp_path):
    r = run("profile", "new", "--mass-kg", "2.2", "--rotors", "6", "--rotor-radius-m", "0.1", "--arm-m", "0.3",
            "--cells", "6", "--capacity-ah", "5", "--chemistry", "liion", "--name", "hexa-test")
    assert r.returncode == 0, r.stderr
    path = tmp_path / "hexa.toml"
    path.write_text(r.stdout, encoding="utf-8")
    p = load_profile(path)
    assert p.name == "hexa-test" and p.n_rotors == 6 and p.battery.chemistry == "liion"
    hover = lit.get_model(p, "rotor").maneuver(0.0, 0.0)
    assert np.all(hover.rotors.omega_rad_s < p.rotor.max_speed_rad_s)
    # show resolves and round-trips; list names every shipped profile.
    r = run("profile", "show", str(path))
    assert r.returncode == 0
    again = tmp_path / "again.toml"
    again.write_text(r.stdout, encoding="utf-8")
    assert load_profile(again).battery == p.battery
    lst = run_json("profile", "list")
    assert [x["name"] for x in lst] == shipped_profile_names()


def test_effects_listing():
    items = run_json("effects", "--profile", "f450")
    assert [x["id"] for x in items] == list(CATALOG)
    on = {x["id"] for x in items if x["on"]}
    assert on == set(load_profile("f450").effects.enabled)
    r = run("effects")
    assert r.returncode == 0 and all(eid in r.stdout for eid in CATALOG)


def test_docs_list_the_catalog():
    from powersvc.cli_power import catalog_markdown

    doc = DOC.read_text(encoding="utf-8")
    for eid in CATALOG:
        assert f"`{eid}`" in doc, eid
    # The table is generated (`powersvc effects --markdown`) and kept verbatim in the doc.
    assert catalog_markdown() in doc
    r = run("effects", "--markdown")
    assert r.returncode == 0 and r.stdout == catalog_markdown()


@pytest.mark.parametrize(
    "args, needle",
    [
        (["power", "--profile", "no-such-vehicle"], "unknown profile"),
        (["power", "--profile", "f450", "--speed", "nan"], "finite"),
        (["power", "--profile", "f450", "--speed", "-3"], ">= 0"),
        (["power", "--profile", "seed-microquad", "--model", "momentum"], "figure of merit"),
        (["endurance", "--profile", "f450", "--dt", "0"], "--dt"),
        (["profile", "show", "/nonexistent/x.toml"], "not found"),
        (["profile", "new", "--mass-kg", "1", "--rotors", "3", "--rotor-radius-m", "0.1", "--arm-m", "0.2",
          "--cells", "3", "--capacity-ah", "2"], "even number"),
        (["profile", "new", "--mass-kg", "inf", "--rotors", "4", "--rotor-radius-m", "0.1", "--arm-m", "0.2",
          "--cells", "3", "--capacity-ah", "2"], "--mass-kg"),
    ],
)
def test_bad_input_one_line_exit_2(args, needle):
    r = run(*args)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert needle in lines[0] and "Traceback" not in r.stderr
    assert r.stdout == ""


def test_invalid_profile_file_exit_2(tmp_path):
    from importlib import resources

    src = resources.files("powersvc.core.profiles").joinpath("f450.toml").read_text(encoding="utf-8")
    bad = tmp_path / "neg.toml"
    bad.write_text(src.replace("mass_kg = 1.762", "mass_kg = -1.762"), encoding="utf-8")
    r = run("power", "--profile", str(bad))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "mass_kg" in r.stderr
    for name, data in (("garbage.toml", b"\x00\x01 not toml [[["), ("binary.toml", b"\xff\xfe\x00garbage"),
                       ("truncated.toml", src.encode()[:300])):
        f = tmp_path / name
        f.write_bytes(data)
        r = run("profile", "show", str(f))
        assert r.returncode == 2, name
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, (name, r.stderr)


def test_argparse_errors_exit_2_and_module_entry():
    r = run("power", "--profile", "f450", "--model", "magic")
    assert r.returncode == 2 and "invalid choice" in r.stderr and "Traceback" not in r.stderr
    r = run("power")
    assert r.returncode == 2 and "--profile" in r.stderr
    r = run("power", "--profile", "f450", "--model", "momentum", "--json", module="powersvc")
    assert r.returncode == 0 and json.loads(r.stdout)["total_power_w"] == pytest.approx(137.46, rel=0.005)
