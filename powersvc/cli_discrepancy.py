"""``powersvc calibrate`` and ``powersvc discrepancy`` (docs/discrepancy.md).

    powersvc calibrate LOG --profile P [--out P2.toml] [--json FILE] [--pack-curve] [--start-soc F]
    powersvc discrepancy LOG --profile P [--out DIR] [--apply]

``calibrate`` fits the power coefficients when the log has the kinematics, and learns the pack's curve
(its OCV against SoC, usable charge, R0 and its rise, RC pair) when the log went low
(:mod:`powersvc.discrepancy.pack_curve`); a log with battery telemetry only gives the pack alone.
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
        parser.add_argument("--pack-curve", action="store_true",
                            help="require the pack's curve: refuse (exit 2) when the log did not go low enough "
                                 "(default: learned when it did; a log without kinematics always requires it)")
        parser.add_argument("--start-soc", type=_start_soc, default=1.0, metavar="F",
                            help="state of charge at the log's start, for the pack's curve (default 1: the flight "
                                 "starts on a freshly charged pack)")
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


def _start_soc(text: str) -> float:
    """A state of charge in (0, 1]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 < v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a state of charge in (0, 1], got {text!r}")
    return v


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
        src = open_log(path, chemistry=profile.battery.chemistry if profile is not None else None)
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


def _read_samples(path: str) -> tuple[list, list[str]]:
    """Every sample of a log, and the reader's notes (UsageError when it cannot be read)."""
    from powersvc.adapters.logs import LogError, open_log

    try:
        src = open_log(path)
        samples = list(src)
    except LogError as exc:
        raise UsageError(str(exc)) from exc
    return samples, [f"{path}: {e.reason}" for e in src.errors]


def _flight_of(samples: list, rate_hz: float, source: str):
    """The flight for the power fit, or None when no sample has the kinematics and V*I it needs."""
    from powersvc.discrepancy.flight import FlightData

    try:
        fd = FlightData.from_samples(samples, rate_hz=rate_hz, source=source)
    except ValueError:
        return None
    return fd if fd.valid.any() else None


def _learn_pack(prof: Profile, samples: list, args, has_flight: bool):
    """The pack's curve from the log (None: not learned, with a note). UsageError when it is required:
    ``--pack-curve``, or a log without the kinematics of a power fit."""
    from powersvc.discrepancy.pack_curve import NotLowEnough, PackLog, learn_pack_curve

    try:
        return learn_pack_curve(prof, PackLog.from_samples(samples, source=Path(args.log).name),
                                start_soc=args.start_soc), []
    except (NotLowEnough, ValueError) as exc:
        if not has_flight:
            raise UsageError(f"{exc} (and no sample has the kinematics of a power fit)") from exc
        if args.pack_curve:
            raise UsageError(str(exc)) from exc
        return None, [f"pack curve not learned: {exc}"]


def _print_pack(fit, fitted: dict[str, str]) -> None:
    k = "not learned" if fit.r0_arrhenius_k is None else f"{fit.r0_arrhenius_k:.0f} K"
    print(f"  pack curve: {fit.drawn_ah:.3f} Ah drawn down to {fit.lowest_v_per_cell:.3f} V/cell at rest, "
          f"SoC {fit.lowest_soc:.3f} ({len(fit.ocv_soc)} curve points)")
    print(f"  battery.capacity_ah {fit.capacity_ah:11.5g}  (usable, SoC 1 to 0)")
    print(f"  battery.r0_ohm      {fit.r0_ohm:11.5g}  rise near empty: gain {fit.r0_low_soc_gain:.3g}, "
          f"scale {fit.r0_low_soc_scale:.3g}; Arrhenius {k}")
    print(f"  battery.rc_r1_ohm   {fit.rc_r1_ohm:11.5g}  tau {fit.rc_tau_s:.1f} s")
    print(f"  battery voltage RMSE {fit.voltage_rmse_before_v:.3f} -> {fit.voltage_rmse_after_v:.3f} V (pack curve)")
    note = f"learned by powersvc calibrate down to SoC {fit.lowest_soc:.2f}"
    for key in ("capacity_ah", "r0_ohm", "rc_r1_ohm", "rc_c1_f", "ocv_soc", "ocv_v_per_cell", "r0_low_soc_gain",
                "r0_low_soc_scale", "r0_arrhenius_k"):
        fitted[f"battery.{key}"] = note


def _print_power(res, fitted: dict[str, str]) -> None:
    b, a = res.quality_before, res.quality_after
    print(f"  {a['n']} airborne samples")
    print(f"  before: RMSE {b['rmse_w']:.2f} W  MAPE {b['mape_pct']:.2f} %  R^2 {b['r2']:.4f}")
    print(f"  after:  RMSE {a['rmse_w']:.2f} W  MAPE {a['mape_pct']:.2f} %  R^2 {a['r2']:.4f}")
    rows = res.power.table() if res.power else []
    if res.power:
        print(f"  n_eff {res.power.n_eff:.0f} (rho1 {res.power.rho1:.2f}); 95 % CI")
    for r in rows:
        print(f"  {r['param']:<42} {r['value']:>11.5g}  [{r['ci_low']:.5g}, {r['ci_high']:.5g}]" + ("  (at bound)" if r["at_bound"] else ""))
        fitted[r["param"].split("[")[0]] = f"calibrated: 95% CI [{r['ci_low']:.4g}, {r['ci_high']:.4g}]"
    if res.battery:
        bt = res.battery
        print(f"  battery voltage RMSE {bt['voltage_rmse_before_v']:.3f} -> {bt['voltage_rmse_after_v']:.3f} V")
        for r in bt["params"]:
            print(f"  battery.{r['param']:<34} {r['value']:>11.5g}  [{r['ci_low']:.5g}, {r['ci_high']:.5g}]")
            key = "effects.battery_resistance.r0_scale" if r["param"] == "r0_scale" else f"battery.{r['param']}"
            fitted[key.removeprefix("effects.")] = f"calibrated: 95% CI [{r['ci_low']:.4g}, {r['ci_high']:.4g}]"


def _with_pack(prof: Profile, fit) -> Profile:
    """``prof`` with the learned pack (R0 over the ``battery_resistance`` scale the profile applies)."""
    scale = prof.effects.get("battery_resistance", "r0_scale") if prof.effects.is_on("battery_resistance") else 1.0
    b = fit.battery(prof.battery, r0_scale=scale)
    from powersvc.discrepancy.report import BATTERY_KEYS

    return prof.replace("battery", **{k: getattr(b, k) for k in BATTERY_KEYS})


def run_calibrate(args) -> int:
    import dataclasses

    from powersvc.discrepancy.fit import calibrate
    from powersvc.discrepancy.report import profile_text_with, write_profile

    prof, text, _ = profile_text_and_path(args.profile)
    if args.log.lower().endswith(".csv"):
        fd, notes, samples = load_flight(args.log, args.rate_hz, prof)[0], [], None
    else:
        samples, notes = _read_samples(args.log)
        fd = _flight_of(samples, args.rate_hz, Path(args.log).name)
    pack = None
    if samples is not None and not args.no_battery:
        pack, pack_notes = _learn_pack(prof, samples, args, has_flight=fd is not None)
        notes += pack_notes
    elif fd is None:
        raise UsageError(f"{args.log}: no kinematics for the power fit and --no-battery: nothing to calibrate")
    print(f"calibrate {args.log} with {prof.name}:")
    fitted: dict[str, str] = {}
    res = calibrate(prof, fd, fit_battery=not args.no_battery and pack is None) if fd is not None else None
    if res is not None:
        _print_power(res, fitted)
    else:
        print("  battery telemetry only (no kinematics): power coefficients not fitted")
    new = res.profile if res is not None else prof
    if pack is not None:
        _print_pack(pack, fitted)
        new = _with_pack(new, pack)
    for n in (res.notes if res is not None else []) + notes + (list(pack.notes) if pack is not None else []):
        print(f"  note: {n}")
    if args.json:
        out = {"before": res.quality_before if res else None, "after": res.quality_after if res else None,
               "params": res.power.table() if res and res.power else [], "battery": res.battery if res else None,
               "pack_curve": dataclasses.asdict(pack) if pack is not None else None,
               "notes": (res.notes if res else []) + notes, "n_eff": res.power.n_eff if res and res.power else None}
        Path(args.json).write_text(json.dumps(out, indent=2, default=float) + "\n", encoding="utf-8")
    if args.out:
        new_text = profile_text_with(text, prof, new, "calibrated by powersvc calibrate", fitted)
        write_profile(Path(args.out), new_text, new)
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
