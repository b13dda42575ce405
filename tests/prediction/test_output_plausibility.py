"""What the engine refuses on the way in, and what a record may publish: a figure outside its
plausible range is null with a reason (never 1e100 W), and ``stale: true`` always comes with the
"stale" flag (docs/schema.md)."""
from __future__ import annotations

import dataclasses
import math

import pytest

from powersvc.adapters import mavlink_decode as md
from powersvc.core import limits
from powersvc.core.profile import load_profile
from powersvc.engine import VehicleEngine
from powersvc.prediction import predictor as pred
from powersvc.prediction.record import IMPLAUSIBLE_FLAG, Band, OutputLimits, Prediction, checked
from support import hover_stream as hs

PROFILE = "generic-1500"


def _hover_samples(n_ticks: int = 200):
    mav, rx, dec = hs.new_mav(), md.new_mavlink(), md.MavlinkDecoder()
    out = []
    for k in range(n_ticks):
        for m in hs.tick(mav, k):
            s = dec.decode(rx.decode(bytearray(m.pack(mav))), 1000.0 + k * hs.TICK_S)
            if s is not None:
                out.append(s)
    return out


@pytest.fixture(scope="module")
def hover_samples():
    return _hover_samples()


def _record(**kw) -> Prediction:
    base = dict(t_s=10.0, vehicle="1", converged=True, soc=0.7, soc_sigma=0.02, energy_remaining_wh=40.0,
                power_measured_w=170.0, power_model_w=168.0, rotor_power_w=(42.0,) * 4,
                time_remaining_s={"hover": Band(800.0, 900.0, 1000.0)})
    base.update(kw)
    return Prediction(**base)


# ---------------------------------------------------------------------------- stale
def test_stale_always_comes_with_its_flag_and_goes_with_it():
    p = _record(stale=True, flags=("not_converged",))
    assert p.flags == ("not_converged", "stale") and p.to_json()["flags"] == ["not_converged", "stale"]
    assert dataclasses.replace(p, stale=True).flags.count("stale") == 1
    assert "stale" not in dataclasses.replace(p, stale=False).flags
    assert "stale" in dataclasses.replace(_record(), stale=True).flags


def test_engine_stale_record_has_the_flag(hover_samples):
    e = VehicleEngine(load_profile(PROFILE))
    e.update_many(hover_samples)
    p = e.prediction_job(stale=True)
    p = p.finish(p.run())
    assert p.stale and "stale" in p.flags


def test_service_stale_record_has_the_flag():
    """The service marks a record stale when its source says so (the engine did not): the flag too."""
    from support.scripted import run_service  # the scripted link and clock of the schedule tests

    s = _hover_samples(50)
    arrival = [x.t_s - s[0].t_s for x in s]
    _svc, rec = run_service(s, arrival, extra_s=5.0)      # 5 s of silence after the last message
    stale = [p for _wall, p in rec.records if p.stale]
    assert stale and all("stale" in p.flags for p in stale)
    assert all("stale" not in p.flags for _wall, p in rec.records if not p.stale)


# ---------------------------------------------------------------------------- output plausibility
def test_implausible_figures_are_null_with_a_reason():
    lim = OutputLimits.for_profile(load_profile(PROFILE))
    p = checked(_record(power_model_w=1e100, soc=5.0, rotor_power_w=(42.0, 1e100, 42.0, 42.0),
                        time_remaining_s={"hover": Band(800.0, 1e12, 1e13), "current": Band(1.0, 2.0, 3.0)}), lim)
    j = p.to_json()
    assert j["power_w"]["model"] is None and j["soc"] is None
    assert j["power_w"]["rotors"] == [42.0, None, 42.0, 42.0]
    assert j["time_remaining_s"]["hover"] == {"p05": None, "p50": None, "p95": None}
    assert j["time_remaining_s"]["current"]["p50"] == 2.0
    for key in ("power_w.model", "soc", "power_w.rotors", "time_remaining_s.hover"):
        assert "implausible" in j["reasons"][key]
    assert IMPLAUSIBLE_FLAG in j["flags"]
    plain = _record()
    assert checked(plain, lim) is plain                   # a plausible record is left alone


def test_power_bound_is_what_the_motors_can_draw():
    prof = load_profile(PROFILE)
    lim = OutputLimits.for_profile(prof)
    stall_w = prof.battery.full_voltage_v ** 2 / prof.motor.resistance_ohm / prof.motor.esc_efficiency
    assert lim.rotor_power_w.hi == pytest.approx(limits.OUTPUT_POWER_MARGIN * stall_w)
    assert lim.model_power_w.hi == pytest.approx(prof.n_rotors * lim.rotor_power_w.hi)
    # the engine's own hover power is far inside it
    assert VehicleEngine(prof)._hover_model_w(488.0) < 0.05 * lim.model_power_w.hi


def test_time_range_holds_the_prediction_horizon():
    assert limits.OUTPUT_TIME_S.hi >= pred.MAX_HORIZON_S and limits.OUTPUT_TIME_S.lo <= -pred.MAX_HORIZON_S


def test_engine_never_publishes_an_absurd_model_power(hover_samples):
    e = VehicleEngine(load_profile(PROFILE))
    e.update_many(hover_samples)
    e._model_w = 1e100                                   # whatever went wrong upstream
    e.refresh()
    j = e.prediction().to_json()
    assert j["power_w"]["model"] is None and "implausible" in j["reasons"]["power_w.model"]
    pw = e.power()
    assert math.isnan(pw.model_w) and "model_w" in pw.reasons


# ---------------------------------------------------------------------------- engine input
def test_engine_refuses_absurd_inputs_and_counts_them(hover_samples):
    e = VehicleEngine(load_profile(PROFILE))
    bad = dataclasses.replace(hover_samples[0], voltage_v=1e38, current_a=math.inf,
                              vel_ned_m_s=(1e38, 0.0, 0.0), rates_frd_rad_s=(math.inf, 0.0, 0.0),
                              q_wxyz=(5.0, 0.0, 0.0, 0.0), esc_rpm=(1000.0, -5.0))
    e.update(bad)
    assert not e.ekf.initialized                         # 1e38 V did not initialise the battery filter
    st = e.state()
    assert st.drops == {"sample.voltage_v": 1, "sample.current_a": 1, "sample.vel_ned_m_s": 1,
                           "sample.rates_frd_rad_s": 1, "sample.q_wxyz": 1, "sample.esc_rpm": 1}
    e.update(dataclasses.replace(hover_samples[1], t_s=math.inf))
    assert e.counters["dropped_no_time"] == 1 and e.drops.counts["t_s"] == 1
    e.update_many(hover_samples[2:])
    e.refresh()
    j = e.prediction().to_json()
    assert 0.0 <= j["soc"] <= 1.0 and j["time_remaining_s"]["hover"]["p50"] > 300.0


def test_filters_refuse_what_reaches_them_directly():
    from powersvc.estimation.battery_ekf import BatteryEKF
    from powersvc.estimation.kinematics import KinematicFilter

    prof = load_profile(PROFILE)
    ekf = BatteryEKF(prof.battery)
    ekf.step(0.0, 1e38, 10.0)
    assert not ekf.initialized and ekf.stats.refused == 1
    ekf.step(0.1, 15.4, 11.0)
    soc = ekf.soc
    ekf.step(math.nan, 15.4, 11.0)
    ekf.step(0.2, 15.4, 1e38)
    assert ekf.stats.refused == 3 and ekf.soc == pytest.approx(soc, abs=1e-3)
    kin = KinematicFilter()
    est = kin.update(0.0, (1e38, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    assert est.row is None and "input_refused" in est.flags and kin.refused == 1


def test_replay_reports_what_the_engine_refused(monkeypatch, hover_samples):
    """A log reader that let absurd values through (here a stand-in for one): the replay finishes,
    its figures are sane, and its summary says what the engine refused."""
    from powersvc import replay
    from powersvc.adapters import logs
    from powersvc.adapters.source import SourceBase
    from powersvc.core.limits import DropCounter
    from powersvc.samples import SourceCapabilities

    plain = [dataclasses.replace(s, segment=None, vehicle="log") for s in hover_samples]
    plain[50] = dataclasses.replace(plain[50], vel_ned_m_s=(1e38, 0.0, 0.0))
    plain[60] = dataclasses.replace(plain[60], voltage_v=math.inf)

    class Reader(SourceBase):
        """A log reader's stand-in (a ``Source`` with a log's errors, span and capabilities)."""

        errors: list = []
        duration_s = plain[-1].t_s - plain[0].t_s
        capabilities = SourceCapabilities(name="stand-in")
        drops = DropCounter("stand-in")

        def __init__(self) -> None:
            self._left = list(plain)

        def poll(self, timeout_s: float = 0.0):
            out, self._left = self._left, []
            return out

    monkeypatch.setattr(logs, "open_log", lambda path, **kw: Reader())
    summary = replay.replay_log("stand-in.bin", load_profile(PROFILE), replay.ReplayOptions(jobs=1))
    assert summary.dropped["engine: sample.vel_ned_m_s"] == 1 and summary.dropped["engine: sample.voltage_v"] == 1
    final = summary.final["log"]
    assert 0.0 <= final["soc"] <= 1.0 and final["time_remaining_s"]["hover"]["p50"] > 300.0


def test_ideal_winding_profile_has_no_power_bound_but_still_refuses_non_finite():
    prof = load_profile(PROFILE).replace("motor", resistance_ohm=0.0)
    lim = OutputLimits.for_profile(prof)
    assert lim.model_power_w.hi == math.inf
    p = checked(_record(power_model_w=5e4, power_model_corrected_w=math.inf), lim)
    assert p.power_model_w == 5e4 and math.isnan(p.power_model_corrected_w)
