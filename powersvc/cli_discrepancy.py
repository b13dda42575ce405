"""``powersvc calibrate`` and ``powersvc discrepancy`` (docs/discrepancy.md).

    powersvc calibrate LOG --profile P [--out P2.toml] [--json FILE]
    powersvc discrepancy LOG --profile P [--out DIR] [--apply]
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
from importlib import resources
from pathlib import Path

from powersvc.cli import UsageError
from powersvc.core.profile import PROFILE_PACKAGE, Profile, load_profile, shipped_profile_names

log = logging.getLogger(__name__)


def configure(name: str, parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="flight log (.tlog, .ulg, .bin) read with powersvc.adapters.logs.open_log, "
                                    "or a steady-state table .csv (docs/discrepancy.md)")
    parser.add_argument("--profile", required=True, help="shipped profile name or path to a profile TOML")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="resampling rate (default 10 Hz)")
    if name == "calibrate":
        parser.add_argument("--out", help="write the calibrated profile TOML here (default: print the fit only)")
        parser.add_argument("--json", help="write the fit as JSON here")
        parser.add_argument("--no-battery", action="store_true", help="do not fit the battery to the voltage")
        parser.set_defaults(func=run_calibrate)
    else:
        parser.add_argument("--out", default="discrepancy-out", help="output directory (default ./discrepancy-out)")
        parser.add_argument("--apply", action="store_true",
                            help="also update the profile file in place (a .bak copy is kept); only for a profile path")
        parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
        parser.add_argument("--recalibrate", action="store_true",
                            help="re-fit the profile's own coefficients after each effect found (use when the profile "
                                 "was calibrated on this same flight)")
        parser.set_defaults(func=run_discrepancy)


def profile_text_and_path(arg: str) -> tuple[Profile, str, Path | None]:
    """The profile, its TOML text, and its file path (None for a shipped profile)."""
    prof = load_profile(arg)
    p = Path(arg)
    if arg.endswith(".toml") or p.exists():
        return prof, p.read_text(encoding="utf-8"), p
    return prof, resources.files(PROFILE_PACKAGE).joinpath(f"{arg}.toml").read_text(encoding="utf-8"), None


def load_flight(path: str, rate_hz: float, profile: Profile | None = None):
    from powersvc.adapters.logs import LogError, open_log
    from powersvc.discrepancy.flight import FlightData, steady_table_flight

    if path.lower().endswith(".csv"):
        # a steady-state table (docs/reference.md §6 format, docs/discrepancy.md)
        try:
            text = Path(path).read_text(encoding="utf-8")
            return steady_table_flight(text, profile, source=Path(path).name), []
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise UsageError(f"{path}: {exc}") from exc
    try:
        src = open_log(path)
    except LogError as exc:
        raise UsageError(str(exc)) from exc
    try:
        fd = FlightData.from_samples(src, rate_hz=rate_hz, source=Path(path).name)
    except ValueError as exc:
        raise UsageError(f"{path}: {exc}") from exc
    notes = [f"{path}: {e.reason}" for e in src.errors]
    if not fd.valid.any():
        raise UsageError(f"{path}: no sample has all the kinematics and V*I the model needs; unknown in "
                         f"{missing_summary(fd)}")
    return fd, notes


def missing_summary(fd) -> str:
    """How many grid samples lack each model input (why a flight cannot be used)."""
    import numpy as np

    chans = {
        "horizontal velocity": ~np.all(np.isfinite(fd.vel_ned_m_s[:, :2]), axis=1),
        "vertical velocity": ~np.isfinite(fd.vel_ned_m_s[:, 2]),
        "acceleration (derived)": ~np.all(np.isfinite(fd.acc_ned_m_s2), axis=1),
        "attitude": ~np.all(np.isfinite(fd.r_world_from_body.reshape(fd.n, 9)), axis=1),
        "body rates": ~np.all(np.isfinite(fd.rates_frd_rad_s), axis=1),
        "voltage": ~np.isfinite(fd.voltage_v),
        "current": ~np.isfinite(fd.current_a),
    }
    return ", ".join(f"{k} {int(v.sum())}/{fd.n}" for k, v in chans.items() if v.any())


def run_calibrate(args) -> int:
    from powersvc.discrepancy.fit import calibrate
    from powersvc.discrepancy.report import profile_text_with, write_profile

    prof, text, _ = profile_text_and_path(args.profile)
    fd, notes = load_flight(args.log, args.rate_hz, prof)
    res = calibrate(prof, fd, fit_battery=not args.no_battery)
    b, a = res.quality_before, res.quality_after
    print(f"calibrate {args.log} with {prof.name}: {a['n']} airborne samples")
    print(f"  before: RMSE {b['rmse_w']:.2f} W  MAPE {b['mape_pct']:.2f} %  R^2 {b['r2']:.4f}")
    print(f"  after:  RMSE {a['rmse_w']:.2f} W  MAPE {a['mape_pct']:.2f} %  R^2 {a['r2']:.4f}")
    fitted: dict[str, str] = {}
    rows = res.power.table() if res.power else []
    if res.power:
        print(f"  n_eff {res.power.n_eff:.0f} (rho1 {res.power.rho1:.2f}); 95 % CI")
    for r in rows:
        print(f"  {r['param']:<42} {r['value']:>11.5g}  [{r['ci_low']:.5g}, {r['ci_high']:.5g}]" + ("  (at bound)" if r["at_bound"] else ""))
        base = r["param"].split("[")[0]
        fitted[base] = f"calibrated: 95% CI [{r['ci_low']:.4g}, {r['ci_high']:.4g}]"
    if res.battery:
        bt = res.battery
        print(f"  battery voltage RMSE {bt['voltage_rmse_before_v']:.3f} -> {bt['voltage_rmse_after_v']:.3f} V")
        for r in bt["params"]:
            print(f"  battery.{r['param']:<34} {r['value']:>11.5g}  [{r['ci_low']:.5g}, {r['ci_high']:.5g}]")
            key = "effects.battery_resistance.r0_scale" if r["param"] == "r0_scale" else f"battery.{r['param']}"
            fitted[key.removeprefix("effects.")] = f"calibrated: 95% CI [{r['ci_low']:.4g}, {r['ci_high']:.4g}]"
    for n in res.notes + notes:
        print(f"  note: {n}")
    if args.json:
        out = {"before": b, "after": a, "params": rows, "battery": res.battery, "notes": res.notes + notes,
               "n_eff": res.power.n_eff if res.power else None}
        Path(args.json).write_text(json.dumps(out, indent=2, default=float) + "\n", encoding="utf-8")
    if args.out:
        new_text = profile_text_with(text, prof, res.profile, "calibrated by powersvc calibrate", fitted)
        write_profile(Path(args.out), new_text, res.profile)
        print(f"  wrote {args.out}")
    return 0


def run_discrepancy(args) -> int:
    from powersvc.discrepancy.report import analyse, profile_text_with, write_outputs, write_profile

    prof, text, path = profile_text_and_path(args.profile)
    if args.apply and path is None:
        raise UsageError(f"--apply refuses to modify the shipped profile {args.profile!r} "
                         f"(one of {', '.join(shipped_profile_names())}); copy it to a file and pass its path")
    fd, notes = load_flight(args.log, args.rate_hz, prof)
    rep = analyse(prof, fd, recalibrate=args.recalibrate)
    rep.data["notes"].extend(notes)
    out_dir = Path(args.out)
    paths = write_outputs(rep, fd, out_dir, plots=not args.no_plots)
    fitted = {}
    for e in rep.data["effects_found"]:
        for p in e["params"]:
            fitted[p.split("[")[0]] = (f"found by powersvc discrepancy: 95% CI [{_s(e['ci_low'])}, {_s(e['ci_high'])}], "
                                       f"delta BIC {e['delta_bic']:.0f}")
    new_text = profile_text_with(text, prof, rep.profile_after, "updated by powersvc discrepancy", fitted)
    stem = path.stem if path is not None else args.profile
    prof_out = out_dir / f"{stem}.discrepancy.toml"
    write_profile(prof_out, new_text, rep.profile_after)
    d = rep.data
    print(f"discrepancy {args.log} vs {prof.name}: {d['conclusion']}")
    for e in d["effects_found"]:
        print(f"  {e['id']:<20} {_s(e['coefficient'])}  CI [{_s(e['ci_low'])}, {_s(e['ci_high'])}]  dBIC {e['delta_bic']:.1f}  "
              f"held-out RMSE {e['heldout_rmse_before_w']:.2f} -> {e['heldout_rmse_after_w']:.2f} W  (runner-up {e['runner_up']})")
    g = d["gap"]
    print(f"  held-out gap: RMSE {g['before']['rmse_w']:.2f} -> {g['after']['rmse_w']:.2f} W, "
          f"MAPE {g['before']['mape_pct']:.2f} -> {g['after']['mape_pct']:.2f} %")
    sig = [r["regime"] for r in d["regimes"] if r["significant"]]
    print(f"  significant regimes before: {', '.join(sig) or 'none'}")
    print(f"  wrote {paths['markdown']}, {paths['json']}, {prof_out}")
    if args.apply and path is not None:
        if d["effects_found"]:
            bak = path.with_name(path.name + ".bak")
            shutil.copy2(path, bak)
            write_profile(path, new_text, rep.profile_after)
            print(f"  applied to {path} (backup {bak})")
        else:
            print(f"  --apply: nothing found, {path} left unchanged")
    return 0


def _s(v) -> str:
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"
    return f"{float(v):.4g}"


__all__ = [
    "configure", "profile_text_and_path", "load_flight", "missing_summary", "run_calibrate", "run_discrepancy"
]
