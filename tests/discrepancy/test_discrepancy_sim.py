"""Discrepancy workflow on simulator flights: one short scenario per hidden effect, flown by
``powersim --scenario`` (lockstep), its .tlog read back with ``open_log``.

The simulator integrates rotor speeds, motor currents, the battery and a PX4-like controller,
so the model never matches it exactly; a null flight must still report nothing.

All flights are generated once per session, in parallel subprocesses (each ~100 s of sim time).
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from powersvc.adapters.logs import open_log
from powersvc.core.profile import load_profile
from powersvc.discrepancy.flight import FlightData
from powersvc.discrepancy.report import analyse

REPO = Path(__file__).resolve().parents[2]
BASE = load_profile("generic-1500")

#: The flight (a second low hover before landing puts ground effect in both the fit and the
#: held-out blocks): low hover at 0.2 m (ground effect), climb, hover, fast
#: legs north / east / back (heading follows the track in the simulator), hover, land.
STEPS = """
[[steps]]
takeoff = { alt_m = 1.0 }
[[steps]]
goto = { north_m = 0, east_m = 0, alt_m = 0.2 }
[[steps]]
hover = { s = 12 }
[[steps]]
goto = { north_m = 0, east_m = 0, alt_m = 10 }
[[steps]]
hover = { s = 8 }
[[steps]]
goto = { north_m = 80, east_m = 0, alt_m = 10, speed_m_s = 12 }
[[steps]]
goto = { north_m = 80, east_m = 60, alt_m = 10, speed_m_s = 12 }
[[steps]]
goto = { north_m = 0, east_m = 0, alt_m = 20, speed_m_s = 12 }
[[steps]]
hover = { s = 6 }
[[steps]]
goto = { north_m = 0, east_m = 0, alt_m = 0.2 }
[[steps]]
hover = { s = 12 }
[[steps]]
land = {}
"""

#: name -> ([vehicle] TOML lines of the truth, model profile (effects switched off), expected id,
#: expected coefficient). Expected values are the ones we put into the truth.
CASES = {
    "null": ("", BASE, None, None),
    "avionics_load": ("avionics_w = 20.0", BASE.with_effects(enabled=[e for e in BASE.effects.enabled if e != "avionics_load"]),
                      "avionics_load", 20.0),
    "payload_mass": ("payload_kg = 0.4", BASE, "payload_mass", 0.4),
    "wind": ("wind_ned_m_s = [3.0, -2.0, 0.0]", BASE, "wind", (3.0, -2.0)),
    "parasite_drag": ("[vehicle.effect_params.parasite_drag]\ndrag_area_m2 = 0.06",
                      BASE.with_effects(enabled=[e for e in BASE.effects.enabled if e != "parasite_drag"]), "parasite_drag", 0.06),
    "motor_copper_loss": ("", BASE.with_effects(enabled=[e for e in BASE.effects.enabled if e != "motor_copper_loss"]),
                          "motor_copper_loss", 1.0),
    # The low hover is at 0.2 m (z/R = 1.6). Cheeseman-Bennett with c = 1 is then 2.5 % of the induced
    # power (~3 W, under the ~9 W noise floor of a 12 s hover); the truth uses c = 3, in the range
    # measured for whole quadrotors, whose rotors interact near the ground (Sanchez-Cuevas et al.,
    # ICUAS 2017: 2-3x the single-rotor gain below z/R = 2).
    "ground_effect": ('effects = ["ground_effect"]\n[vehicle.effect_params.ground_effect]\ncoefficient = 3.0', BASE,
                      "ground_effect", 3.0),
    # Robustness: the same with wind turbulence on (sensor noise is on in every flight: powersim's defaults).
    "turbulent_null": ("turbulence = 1.0", BASE, None, None),
    "turbulent_payload_mass": ("payload_kg = 0.4\nturbulence = 1.0", BASE, "payload_mass", 0.4),
    "turbulent_parasite_drag": ("turbulence = 1.0\n[vehicle.effect_params.parasite_drag]\ndrag_area_m2 = 0.06",
                                BASE.with_effects(enabled=[e for e in BASE.effects.enabled if e != "parasite_drag"]),
                                "parasite_drag", 0.06),
}
#: Two hidden effects at once (avionics 20 W: ~22 W held-out RMSE alone; drag area +0.06 m^2: ~14 W,
#: only on the fast legs): both named, the larger first. (Payload + avionics is not used: on a
#: hover-and-cruise flight a heavier vehicle and a constant load are nearly collinear; the fit
#: takes the pair as 0.51 kg of payload. docs/discrepancy.md says so.)
TWO = ("avionics_w = 20.0\n[vehicle.effect_params.parasite_drag]\ndrag_area_m2 = 0.06",
       BASE.with_effects(enabled=[e for e in BASE.effects.enabled if e not in ("avionics_load", "parasite_drag")]),
       ["avionics_load", "parasite_drag"])
ALL_FLIGHTS = {**{k: v[0] for k, v in CASES.items()}, "two_effects": TWO[0]}



#: Turbulence adds power noise on every leg: the turbulent flights fly the fast legs three times
#: (same evidence per leg, more legs), so that the checks keep the same thresholds.
_LEGS = """
[[steps]]
goto = { north_m = 80, east_m = 0, alt_m = 10, speed_m_s = 12 }
[[steps]]
goto = { north_m = 80, east_m = 60, alt_m = 10, speed_m_s = 12 }
[[steps]]
goto = { north_m = 0, east_m = 0, alt_m = 10, speed_m_s = 12 }
"""
STEPS_TURBULENT = STEPS.replace("[[steps]]\nhover = { s = 6 }", _LEGS * 3 + "[[steps]]\nhover = { s = 6 }", 1)


def _scenario(extra: str, steps: str = STEPS) -> str:
    # top-level vehicle keys first, then any [vehicle.effect_params.*] sub-tables
    return f'[vehicle]\nprofile = "generic-1500"\nseed = 1\n{extra}\n{steps}'


@pytest.fixture(scope="session")
def sim_flights(tmp_path_factory):
    """name -> tlog path as powersim wrote it; flown in parallel, once per session."""
    d = tmp_path_factory.mktemp("simflights")
    procs = {}
    try:
        for name, extra in ALL_FLIGHTS.items():
            sc = d / f"{name}.toml"
            sc.write_text(_scenario(extra, STEPS_TURBULENT if name.startswith("turbulent") else STEPS), encoding="utf-8")
            cmd = [sys.executable, "-m", "sim.cli", "--scenario", str(sc), "--tlog", str(d / f"{name}.tlog"),
                   "--truth", str(d / f"{name}.npz"), "--seed", "1"]
            procs[name] = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                           env={**os.environ, "PYTHONPATH": str(REPO)})
        out = {}
        for name, p in procs.items():
            so, se = p.communicate(timeout=300)
            if p.returncode != 0:
                pytest.fail(f"powersim {name} failed ({p.returncode}): {se.decode()[-2000:]}")
            out[name] = d / f"{name}.tlog"
        return out
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.fixture(scope="session")
def sim_reports(sim_flights):
    reps = {}
    for name, tlog in sim_flights.items():
        fd = FlightData.from_samples(open_log(tlog), source=tlog.name)
        model = TWO[1] if name == "two_effects" else CASES[name][1]
        reps[name] = (analyse(model, fd), fd)
    return reps


def test_sim_tlog_is_readable_as_written(sim_flights):
    raw = sim_flights["null"]
    assert sum(1 for _ in open_log(raw)) > 100


@pytest.mark.parametrize("name", ["null", "turbulent_null"])
def test_sim_null_flight_finds_nothing(sim_reports, name):
    rep, fd = sim_reports[name]
    assert fd.valid.sum() > 500
    assert rep.data["effects_found"] == []
    assert rep.data["conclusion"] == "no missing effect found"


def test_sim_two_hidden_effects_named_in_order_of_size(sim_reports):
    rep, _ = sim_reports["two_effects"]
    assert [f["id"] for f in rep.data["effects_found"] if f["kind"] == "missing"] == TWO[2]


def _excess(rmse_w: float, floor_w: float) -> float:
    """The part of an RMSE above the simulator/model floor (the null flight's held-out RMSE:
    rotor spin-up and controller transients that no catalog effect describes)."""
    return math.sqrt(max(rmse_w**2 - floor_w**2, 0.0))


@pytest.mark.parametrize("name", [n for n in CASES if CASES[n][2] is not None])
def test_sim_names_the_hidden_effect(sim_reports, name):
    rep, _ = sim_reports[name]
    _, _, eid, expected = CASES[name]
    found = rep.data["effects_found"]
    assert found and found[0]["id"] == eid, [f["id"] for f in found]
    assert [f["id"] for f in found if f["kind"] == "missing"] == [eid]
    f = found[0]
    floor = sim_reports["turbulent_null" if name.startswith("turbulent") else "null"][0].data["gap"]["before"]["rmse_w"]
    before, after = _excess(f["heldout_rmse_before_w"], floor), _excess(f["heldout_rmse_after_w"], floor)
    lo = np.atleast_1d(f["ci_low"])
    assert after <= 0.5 * before
    # Gusts the model cannot see bias the fit (drag area 0.075 for 0.06 in this flight): looser there.
    rtol = 0.3 if name.startswith("turbulent") else 0.25
    np.testing.assert_allclose(np.atleast_1d(f["coefficient"]), np.atleast_1d(expected), rtol=rtol)
