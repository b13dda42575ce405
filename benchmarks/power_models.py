"""Power-model accuracy: MAPE of modelled vs measured electrical power on held-out simulated flights.

Data: the suite flights marked ``[bench] power_set = "calibrate"`` / ``"test"`` (all generic-1500 without payload
or extra avionics, so one airframe and one set of coefficients), read back from their tlogs with open_log and
resampled to 10 Hz with :meth:`FlightData.from_samples`. Measured power = the tlog's V * I (sensor noise included).
Samples: valid kinematics and power, not on the ground (the discrepancy package's own fit mask).

Models:

* ``rotor (maneuver-aware)``: :func:`rotor_model.maneuver_power` on the flight's full kinematics (velocity,
  acceleration, attitude, rates), as the engine uses it; calibrated with :func:`powersvc.discrepancy.fit.calibrate`
  (power coefficients of the profile's own effects; battery not fitted) on the calibration flights concatenated.
* ``rotor (steady)``, ``liu``, ``zeng``, ``momentum``: :func:`literature.get_model` evaluated on the flight's
  horizontal ground speed and climb rate (the steady-flight inputs these models take). rotor/momentum take the
  calibrated profile; Liu and Zeng get their coefficients by least squares on the calibration samples
  (scipy least_squares, starting from the coefficients derived from the profile; Liu: c2, k1, c3, c4, c6 free,
  c1 and k2 kept at the derived values because c1 T^1.5 and c2 T^1.5 are collinear; Zeng: P0, Pi, v0 and the drag
  area free, U_tip derived).

"nominal" columns use the profile as shipped (no calibration) for every model.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import warnings
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: Published anchor (different dataset: a delivery drone, not our simulator): Liu et al.'s model at 12.7 % MAPE
#: and a learned TCN at 9.1 % MAPE on the same delivery-drone dataset.
PUBLISHED_ANCHOR = {"liu_mape_pct": 12.7, "tcn_mape_pct": 9.1}


def _flightdata(tlog):
    from powersvc.adapters.logs import open_log
    from powersvc.discrepancy.flight import FlightData

    src = open_log(tlog)
    return FlightData.from_samples(src, source=str(tlog))


def _concat(fds):
    """One FlightData of several flights (times shifted so the grid stays increasing)."""
    from powersvc.discrepancy.flight import FlightData

    fields = ("t_s", "vel_ned_m_s", "acc_ned_m_s2", "r_world_from_body", "rates_frd_rad_s", "ang_acc_frd_rad_s2",
              "height_agl_m", "alt_amsl_m", "voltage_v", "current_a", "in_air")
    parts = {f: [] for f in fields}
    off = 0.0
    for fd in fds:
        for f in fields:
            v = getattr(fd, f)
            parts[f].append(v - fd.t_s[0] + off if f == "t_s" else v)
        off += float(fd.t_s[-1] - fd.t_s[0]) + 100.0
    kw = {f: np.concatenate(v) for f, v in parts.items()}
    return FlightData(**kw, notes=(), source="calibration flights")


def _mask(profile, fd):
    from powersvc.discrepancy.fit import fit_mask_for, regimes_for

    m = fit_mask_for(fd, regimes_for(profile, fd))
    return m & (fd.power_w > 1.0)


def _mape(pred, meas) -> float:
    ok = np.isfinite(pred) & np.isfinite(meas) & (meas > 0)
    return float(np.mean(np.abs(pred[ok] - meas[ok]) / meas[ok]) * 100.0) if ok.any() else math.nan


def _fit_liu(profile, fds_masks):
    from scipy.optimize import least_squares

    from powersvc.core import literature as lit

    base = lit.get_model(profile, "liu")
    v = np.concatenate([fd.speed_h_m_s[m] for fd, m in fds_masks])
    vz = np.concatenate([fd.climb_m_s[m] for fd, m in fds_masks])
    meas = np.concatenate([fd.power_w[m] for fd, m in fds_masks])
    names = ("c2", "k1", "c3", "c4_kg_m", "c6")
    x0 = np.array([getattr(base, n) for n in names], dtype=float)
    scale = np.where(np.abs(x0) > 1e-6, x0, 1e-3)

    def model(x):
        return dataclasses.replace(base, **{n: float(val) for n, val in zip(names, x * scale)})

    def resid(x):
        with np.errstate(invalid="ignore", over="ignore"):
            r = model(x).power(v, vz)["total_power_w"] - meas
        return np.where(np.isfinite(r), r, 1e3)

    # Bounded to 1/50..50 x the derived value (sign kept): without bounds a hover-dominated calibration set lets
    # the unconstrained forward-flight terms run off to values that explode on the test flights.
    res = least_squares(resid, np.ones_like(x0), bounds=(np.full(len(x0), 0.02), np.full(len(x0), 50.0)),
                        method="trf")
    return model(res.x), dict(zip(names, (res.x * scale).tolist()))


def _fit_zeng(profile, fds_masks):
    from scipy.optimize import least_squares

    from powersvc.core import literature as lit

    base = lit.get_model(profile, "zeng")
    v = np.concatenate([fd.speed_h_m_s[m] for fd, m in fds_masks])
    vz = np.concatenate([fd.climb_m_s[m] for fd, m in fds_masks])
    meas = np.concatenate([fd.power_w[m] for fd, m in fds_masks])
    names = ("p0_w", "pi_w", "v0_m_s", "drag_area_m2")
    x0 = np.array([getattr(base, n) for n in names], dtype=float)
    scale = np.maximum(np.abs(x0), 1e-3)

    def model(x):
        return dataclasses.replace(base, **{n: float(val) for n, val in zip(names, x * scale)})

    def resid(x):
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            r = model(x).power(v, vz)["total_power_w"] - meas
        return np.where(np.isfinite(r), r, 1e3)

    res = least_squares(resid, np.ones_like(x0), bounds=(np.full(4, 0.05), np.full(4, 20.0)), method="trf")
    return model(res.x), dict(zip(names, (res.x * scale).tolist()))


def run(flights, files) -> dict[str, Any]:
    """flights: BenchFlight list; files: name -> FlightFiles."""
    from powersvc.core import literature as lit
    from powersvc.discrepancy.fit import calibrate, model_power_w

    from .accuracy import service_profile

    cal = [f for f in flights if f.power_set == "calibrate" and f.name in files]
    test = [f for f in flights if f.power_set == "test" and f.name in files]
    out: dict[str, Any] = {"calibration_flights": [f.name for f in cal], "test_flights": [f.name for f in test],
                           "anchor": PUBLISHED_ANCHOR}
    if not cal or not test:
        out["error"] = "need at least one calibration and one test flight (power_set in the suite TOMLs)"
        return out
    profile = service_profile(cal[0])
    warnings.simplefilter("ignore", RuntimeWarning)
    cal_fds = [_flightdata(files[f.name].tlog) for f in cal]
    test_fds = [_flightdata(files[f.name].tlog) for f in test]
    cal_masks = [_mask(profile, fd) for fd in cal_fds]
    test_masks = [_mask(profile, fd) for fd in test_fds]
    big = _concat(cal_fds)
    cres = calibrate(profile, big, fit_battery=False)
    prof_cal = cres.profile
    out["calibrated_params"] = cres.power.table() if cres.power is not None else []
    out["calibration_notes"] = list(cres.notes)
    liu_fit, liu_coeffs = _fit_liu(profile, list(zip(cal_fds, cal_masks)))
    zeng_fit, zeng_coeffs = _fit_zeng(profile, list(zip(cal_fds, cal_masks)))
    out["liu_coefficients"] = liu_coeffs
    out["zeng_coefficients"] = zeng_coeffs

    def steady(model):
        return lambda fd: model.power(fd.speed_h_m_s, fd.climb_m_s)["total_power_w"]

    models_cal = {
        "rotor (maneuver-aware)": lambda fd: model_power_w(prof_cal, fd),
        "rotor (steady)": steady(lit.get_model(prof_cal, "rotor")),
        "liu": steady(liu_fit),
        "zeng": steady(zeng_fit),
        "momentum": steady(lit.get_model(prof_cal, "momentum")),
    }
    models_nom = {
        "rotor (maneuver-aware)": lambda fd: model_power_w(profile, fd),
        "rotor (steady)": steady(lit.get_model(profile, "rotor")),
        "liu": steady(lit.get_model(profile, "liu")),
        "zeng": steady(lit.get_model(profile, "zeng")),
        "momentum": steady(lit.get_model(profile, "momentum")),
    }
    rows = []
    for name in models_cal:
        per = {}
        preds_c, preds_n, meas_all = [], [], []
        for f, fd, m in zip(test, test_fds, test_masks):
            with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
                pc = np.asarray(models_cal[name](fd), dtype=float).reshape(-1)[m]
                pn = np.asarray(models_nom[name](fd), dtype=float).reshape(-1)[m]
            meas = fd.power_w[m]
            per[f.name] = _mape(pc, meas)
            preds_c.append(pc)
            preds_n.append(pn)
            meas_all.append(meas)
        meas = np.concatenate(meas_all)
        cal_in = []
        for fd, m in zip(cal_fds, cal_masks):
            with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
                cal_in.append((np.asarray(models_cal[name](fd), dtype=float).reshape(-1)[m], fd.power_w[m]))
        rows.append({"model": name, "mape_test_pct": _mape(np.concatenate(preds_c), meas),
                     "mape_test_nominal_pct": _mape(np.concatenate(preds_n), meas),
                     "mape_calibration_pct": _mape(np.concatenate([c[0] for c in cal_in]),
                                                   np.concatenate([c[1] for c in cal_in])),
                     "per_flight": per, "n_test_samples": int(len(meas))})
    out["rows"] = rows
    return out


__all__ = [
    "PUBLISHED_ANCHOR", "run"
]
