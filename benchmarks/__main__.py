"""``python -m benchmarks``: accuracy, power-model and speed benchmarks -> docs/BENCHMARKS.md (+ docs/bench/*.png).

    python -m benchmarks                    # full run (~15-20 min on 2 cores; flights cached in .bench-cache/)
    python -m benchmarks --quick            # smoke run: 4 flights started at <= 30 % SoC, short speed runs
    python -m benchmarks --flights 01_hover_new --initial-soc 0.15 --sections accuracy --out /tmp/B.md
    python -m benchmarks --sections foreign --out /tmp/B.md   # the foreign suite alone (benchmarks/foreign)
    python -m benchmarks --sections overlay --out /tmp/O.md   # the overlay page's update latency (headless Chromium)
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import math
import os
import platform
import sys
import time
import warnings
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks import accuracy as acc  # noqa: E402

log = logging.getLogger("benchmarks")
SECTIONS = ("foreign", "accuracy", "reallog", "power", "speed", "overlay")
#: One colour per predictor in every panel.
COLORS = {"ours_current": "tab:blue", "ours_hover": "tab:orange", "ours_mission": "tab:cyan", "px4": "tab:green",
          "ardupilot": "tab:red", "linear_soc": "tab:purple"}

#: Targets of issue 6.
TARGET_RATIO_PX4 = 1.0 / 3.0      # our median error <= 1/3 of PX4's
TARGET_P95 = 0.10                 # our p95 error < 10 %
TARGET_REPLAY_RATIO = 0.5         # replay >= 50 % of raw pymavlink parse
TARGET_P99_MS = 5.0               # live p99 latency < 5 ms
TARGET_VEHICLES = 50              # >= 50 vehicles at 10 Hz per core
TARGET_SIM_RTF = 50.0             # simulator >= 50x real time
#: Issue 12: the good vehicle keeps its configured record rate under a 20 k/s flood; a record is one
#: period late at most once per window (counting the windows' ends), hence the 0.95.
TARGET_FLOOD_RATE_FRACTION = 0.95


def machine_info() -> dict[str, str]:
    import numpy as np

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        load = "unknown"
    return {"nproc": str(os.cpu_count()), "cpu": cpu, "python": platform.python_version(), "numpy": np.__version__,
            "platform": platform.platform(), "load_at_start": load}


def _pct(x: float, nd: int = 1) -> str:
    return f"{100 * x:.{nd}f} %" if x is not None and math.isfinite(x) else "—"


def _num(x: float, fmt: str = ".2f") -> str:
    return format(x, fmt) if x is not None and isinstance(x, (int, float)) and math.isfinite(x) else "—"


def _live_pooled(lv: dict) -> str:
    """p50/p99/max of a pooled live-latency result, with its runs."""
    runs = ", ".join(f"{x:.2f}" for x in lv.get("p99_runs_ms", [lv["p99_ms"]]))
    return (f"p50 **{lv['p50_ms']:.2f} ms**, p99 **{lv['p99_ms']:.2f} ms**, max {lv['max_ms']:.1f} ms over "
            f"{lv['matched']} records ({lv.get('runs', 1)} runs of {lv['duration_s']:.0f} s pooled; p99 of each "
            f"run: {runs} ms)")


def _met(ok: bool | None) -> str:
    return "—" if ok is None else ("**MET**" if ok else "**NOT MET**")


# ============================================================================================== plots
def plots(results, summary, out_dir: Path) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out_dir.mkdir(parents=True, exist_ok=True)
    pngs = {}
    ok = [r for r in results if not r.error and math.isfinite(r.cutoff_s)]
    pick = []
    for want in ("hover", "cruise", "mixed", "misconfigured"):
        for r in ok:
            if want in r.tags and r not in pick:
                pick.append(r)
                break
    pick = pick[:4]
    if pick:
        fig, axes = plt.subplots(len(pick), 1, figsize=(9, 2.8 * len(pick)), squeeze=False)
        for ax, r in zip(axes[:, 0], pick):
            for k in acc.PREDICTORS:
                if not acc.applicable(r, k):
                    continue
                p = r.pred[k]
                m = r.in_window & np.isfinite(p)
                if m.any():
                    ax.plot(r.t[m], 100 * np.abs(p[m] - r.true_s[m]) / r.true_s[m], label=acc.LABELS[k], lw=1,
                            color=COLORS[k])
            ax.set_title(f"{r.name}: {r.description}", fontsize=9)
            ax.set_ylabel("|error| / true, %")
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
        axes[-1, 0].set_xlabel("flight time, s")
        for ax in axes[:, 0]:
            ax.legend(fontsize=7, ncol=3)
        fig.tight_layout()
        p = out_dir / "error_over_time.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        pngs["error_over_time"] = p.name
    ov = summary["overall"]
    keys = [k for k in acc.PREDICTORS if ov[k]["n"] > 0]
    if keys:
        fig, ax = plt.subplots(figsize=(8, 3.5))
        x = np.arange(len(keys))
        ax.bar(x - 0.2, [100 * ov[k]["median"] for k in keys], 0.4, label="median")
        ax.bar(x + 0.2, [100 * ov[k]["p95"] for k in keys], 0.4, label="p95")
        ax.set_xticks(x, [acc.LABELS[k] for k in keys], rotation=20, fontsize=8)
        ax.set_ylabel("|error| / true remaining time, %")
        ax.set_yscale("log")
        ax.grid(True, axis="y", which="both", alpha=0.3)
        ax.legend()
        ax.set_title("Remaining-time error over the suite (pooled scored instants)", fontsize=9)
        fig.tight_layout()
        p = out_dir / "overall_error.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        pngs["overall_error"] = p.name
    return pngs


# ============================================================================================== markdown
def markdown(ctx: dict[str, Any]) -> str:
    m = ctx["machine"]
    L = ["# Benchmarks", "",
         f"Generated by `{ctx['command']}` on {ctx['date']} in {ctx['wall_s'] / 60:.1f} min.", "",
         f"Machine: {m['nproc']} cores, {m['cpu']}; Python {m['python']}, NumPy {m['numpy']}; {m['platform']}; "
         f"load average at start {m['load_at_start']} (a shared development machine: other engineers' test suites may "
         "have run at the same time, so the speed figures are lower bounds).", ""]
    if ctx.get("quick"):
        L += ["**Quick (smoke) run**: fewer flights, started at low SoC, short speed runs. The figures are not the "
              "benchmark; run `python -m benchmarks` for those.", ""]
    tg = ctx["targets"]
    L += ["## Targets", "", "| target | measured | status |", "|---|---|---|"]
    for row in tg:
        L.append(f"| {row[0]} | {row[1]} | {_met(row[2])} |")
    L.append("")

    # ---------------------------------------------------------------- foreign (the headline)
    if "foreign" in ctx:
        from benchmarks.foreign import report as foreign_report

        L += foreign_report.markdown_lines(ctx["foreign"], ctx.get("reallog", {}).get("energy_forecast"))

    # ---------------------------------------------------------------- accuracy (pipeline check)
    if "accuracy" in ctx:
        a = ctx["accuracy"]
        s = a["summary"]
        ov = s["overall"]
        gen = a["generate"]
        L += ["## 1b. Pipeline check: truth shares the estimator's model (not the headline)", "",
              "**What this measures**: the simulator's truth here is the estimator's own model (the same OCV table, "
              "RC pair, rotor model and effect code), so these figures check the pipeline (telemetry, replay, "
              "filter, forecast), not the prediction on a vehicle we did not model: section 1 does that. Rows "
              "marked *misconfigured* give the service and the baselines a capacity 20 % off on purpose; they are "
              "not a headline.", "",
              f"{len(a['flights'])} flights of `benchmarks/suite/*.toml`, each flown once by the built-in simulator "
              f"(lockstep; {len(gen['generated'])} generated in this run in {gen['wall_s']:.0f} s wall with "
              f"{ctx['workers']} workers, {len(gen['cached'])} from the cache `{ctx['cache_dir']}`), read back from "
              "the tlog with `open_log` and fed to every predictor (the same samples).", "",
              "Scoring: once per second of vehicle time, error = |predicted − true| / true with true = the truth "
              f"file's `cutoff_time_s` − t. Window: from takeoff + {acc.SKIP_START_S:.0f} s to cutoff − "
              f"{acc.SKIP_END_S:.0f} s, the same for every predictor. *Overall* pools every scored instant of every "
              "flight. Instants where a predictor has no estimate (NaN) are not scored; its availability is listed. "
              "The service and the baselines are told the nameplate pack (not the ageing) and, in the "
              "*misconfigured* flights, a capacity 20 % off; the service does not know the wind. `powersvc current` "
              "(the present maneuver continued) is the figure compared with the baselines; `hover` is reported for "
              "hover-heavy flights, `mission` where the mission is known (the scenario uploaded as a mission).", "",
              "### Overall", "",
              "| predictor | median | p95 | scored instants | flights | median error / ours |", "|---|---|---|---|---|---|"]
        for k in acc.PREDICTORS:
            o = ov[k]
            ratio = o.get("ratio_to_ours")
            L.append(f"| {acc.LABELS[k]} | {_pct(o['median'])} | {_pct(o['p95'])} | {o['n']} | {o['flights']} | "
                     f"{_num(ratio, '.1f') + ' x' if ratio is not None else ''} |")
        L += ["", f"Band coverage (`current` p05–p95 contains the truth): {_pct(s['coverage_current_pooled'])} of the "
              "scored instants (a calibrated 90 % band would cover 90 %).", ""]
        if "overall_error" in ctx.get("pngs", {}):
            L += [f"![overall](bench/{ctx['pngs']['overall_error']})", ""]
        L += ["### Per flight (median / p95 of the relative error)", "",
              "| flight | cutoff s | ours current | ours hover | ours mission | PX4 | ArduPilot | linear SoC | "
              "band cov. (current) |", "|---|---|---|---|---|---|---|---|---|"]
        for r in s["per_flight"]:
            if "error" in r:
                L.append(f"| {r['name']} | failed: {r['error']} | | | | | | | |")
                continue

            def cell(k):
                d = r["pred"].get(k)
                if d is None:
                    return ""
                av = "" if d["availability"] >= 0.999 else f" (avail. {_pct(d['availability'], 0)})"
                return f"{_pct(d['median'])} / {_pct(d['p95'])}{av}"
            mis = " — *misconfigured pack, not a headline*" if "misconfigured" in r.get("tags", []) else ""
            L.append(f"| {r['name']} ({r['description']}){mis} | {r['cutoff_s']:.0f} | {cell('ours_current')} | "
                     f"{cell('ours_hover')} | {cell('ours_mission')} | {cell('px4')} | {cell('ardupilot')} | "
                     f"{cell('linear_soc')} | {_pct(r['coverage_current'], 0)} |")
        notes = [(r["name"], n) for r in s["per_flight"] for n in r.get("notes", [])]
        if notes:
            L += ["", "Notes: " + "; ".join(f"{n}: {t}" for n, t in notes)]
        if gen["errors"]:
            L += ["", "Generation errors: " + "; ".join(f"{k}: {v}" for k, v in gen["errors"].items())]
        if "error_over_time" in ctx.get("pngs", {}):
            L += ["", f"![error over time](bench/{ctx['pngs']['error_over_time']})"]
        L += [""]
        if a.get("analysis"):
            L += ["### Reading", ""] + a["analysis"] + [""]

    # ---------------------------------------------------------------- real log
    if "reallog" in ctx:
        r = ctx["reallog"]
        L += ["## 2. The real PX4 log", "", f"`{r['path']}` (read-only, not copied)."]
        if "error" in r:
            L += ["", f"Failed: {r['error']}", ""]
        else:
            tr = r["ours_time_remaining_s"]
            L += ["", f"Profile: `{r['profile_command']}` (assumed: 8S from the log's BAT1_N_CELLS; ~580 W hover "
                  "draw at 29 V; mass 5.5 kg and 15\" props chosen so momentum theory with FoM 0.65 gives that power; "
                  "arm 0.35 m; capacity 10 Ah, but the engine runs with `capacity_configured=False` because PX4 was "
                  "not told one either, so the filter estimates it).", "",
                  f"* PX4's logged `time_remaining_s`: {r['px4_time_remaining_finite']} finite values of "
                  f"{r['samples']} samples. {r['px4_time_remaining_note']}",
                  f"* Ours (`current`, p50) in the air: first {_num(tr['first_in_air'], '.0f')} s, median "
                  f"{_num(tr['median_in_air'], '.0f')} s, last {_num(tr['last_in_air'], '.0f')} s; converged in "
                  f"{_pct(tr['converged_fraction_in_air'], 0)} of the in-air samples; capacity estimate "
                  f"{_num(r['ours_capacity_estimate_ah'])} Ah, k_p {_num(r['ours_k_p_final'])}. There is no truth "
                  "for the remaining time (the flight ends in a landing at ~14 % charge used by PX4's count, not at "
                  "the cutoff), so only the energy forecast below is scored.", "",
                  "Energy forecast over horizon H: predicted = `VehicleEngine.power_forecast_w(H)` × H "
                  "(benchmarks/power_forecast.py); measured = the log's ∫ V·I dt over [t, t + H]; in the air only. "
                  "Persistence = the measured mean power of the last W s × H, the strongest W (lowest median) of "
                  "the windows of `benchmarks.power_forecast.PERSISTENCE_WINDOWS_S`, at the same instants.", "",
                  "| H | instants | ours median | ours p95 | persistence median (window) | persistence p95 |",
                  "|---|---|---|---|---|---|"]
            for h, d in r["energy_forecast"].items():
                L.append(f"| {h} s | {d['n']} | {_pct(d['ours_median'], 2)} | {_pct(d['ours_p95'])} | "
                         f"{_pct(d['persistence_median'], 2)} ({d['persistence_window_s']:g} s) | "
                         f"{_pct(d['persistence_p95'])} |")
            lacks = r.get("capabilities_lacks", {})
            if lacks:
                L += ["", "What the log lacks (open_log's capabilities): " + "; ".join(
                    f"{k} ({v})" for k, v in sorted(lacks.items())) + "."]
            L += [""]

    # ---------------------------------------------------------------- power models
    if "power" in ctx:
        pmod = ctx["power"]
        L += ["## 3. Power-model accuracy (MAPE of modelled vs measured electrical power)", ""]
        if "error" in pmod:
            L += [f"Not run: {pmod['error']}", ""]
        else:
            L += [f"Calibration flights: {', '.join(pmod['calibration_flights'])}. Held-out test flights: "
                  f"{', '.join(pmod['test_flights'])}. Measured power = V·I from the tlog (10 Hz grid of "
                  "`FlightData.from_samples`, in the air). The maneuver-aware rotor model uses the full kinematics; "
                  "the others are steady-flight models evaluated on the horizontal ground speed and climb rate. "
                  "Calibration: `discrepancy.fit.calibrate` (rotor; momentum takes the calibrated profile's FoM), "
                  "least squares of the Liu and Zeng coefficients (see `benchmarks/power_models.py`).", "",
                  "| model | MAPE test (calibrated) | MAPE test (nominal profile) | MAPE on calibration flights | "
                  "test samples |", "|---|---|---|---|---|"]
            for row in pmod["rows"]:
                L.append(f"| {row['model']} | {_num(row['mape_test_pct'], '.1f')} % | "
                         f"{_num(row['mape_test_nominal_pct'], '.1f')} % | {_num(row['mape_calibration_pct'], '.1f')} % "
                         f"| {row['n_test_samples']} |")
            an = pmod["anchor"]
            L += ["", f"Published anchor, **a different dataset** (a delivery drone's field logs, not this simulator): "
                  f"Liu's model {an['liu_mape_pct']} % MAPE, a learned TCN {an['tcn_mape_pct']} % MAPE. Not comparable "
                  "figure for figure: our test data come from the same physics the rotor model implements, so its "
                  "low MAPE here says the replay pipeline and the calibration work, not that it beats a TCN on real "
                  "data.", ""]
            per = {row["model"]: row["per_flight"] for row in pmod["rows"]}
            names = pmod["test_flights"]
            L += ["Per test flight (calibrated), %:", "", "| model | " + " | ".join(names) + " |",
                  "|---|" + "---|" * len(names)]
            for mname, d in per.items():
                L.append(f"| {mname} | " + " | ".join(_num(d.get(n), '.1f') for n in names) + " |")
            if pmod.get("calibrated_params"):
                L += ["", "Calibrated rotor-model coefficients: " + ", ".join(
                    f"{p['param']} = {p['value']:.4g}" for p in pmod["calibrated_params"]) + "."]
            if pmod.get("calibration_notes"):
                L += ["Calibration notes: " + "; ".join(pmod["calibration_notes"]) + "."]
            L += [f"Liu fit: {', '.join(f'{k} = {v:.4g}' for k, v in pmod['liu_coefficients'].items())}. "
                  f"Zeng fit: {', '.join(f'{k} = {v:.4g}' for k, v in pmod['zeng_coefficients'].items())}.", ""]

    # ---------------------------------------------------------------- speed
    if "speed" in ctx:
        sp = ctx["speed"]
        L += ["## 4. Speed", "", f"Input tlog: `{Path(sp['tlog']).parent.name}` (a suite flight).", ""]
        rp = sp.get("replay", {})
        if "error" not in rp:
            dec = sp.get("replay_decode_only", {})
            L += [f"* Replay: `replay.replay_log` (what `powersvc replay` runs: open_log, the engine fed in blocks "
                  f"per record, a prediction record at 2 Hz of vehicle time, the summary) {rp['ours_samples_per_s']:.0f} "
                  f"samples/s = {rp['ours_messages_per_s']:.0f} tlog messages/s; pymavlink `recv_match` parse of the "
                  f"same tlog {rp['raw_messages_per_s']:.0f} messages/s; ratio **{rp['ratio']:.2f}** in one process, "
                  f"**{_num(rp.get('ratio_jobs2'))}** with `--jobs 2` (the records' battery forward model in a worker "
                  f"process: {_num(rp.get('ours_jobs2_messages_per_s'), '.0f')} messages/s; what `powersvc replay` does "
                  f"by default for a log of 10 min or more on 2+ cores); median of "
                  f"{rp['repeats']}. open_log alone (no engine): {_num(dec.get('messages_per_s'), '.0f')} messages/s "
                  "(it frames the whole file but decodes only the messages the decoder uses)."]
        else:
            L += [f"* Replay: failed ({rp['error']})"]
        lv = sp.get("live", {})
        if "p50_ms" in lv:
            L += [f"* Live latency, message to Zenoh publish, of the service loop itself (`Service.step` as "
                  f"`powersvc run` loops it: LiveSource on loopback UDP, engine, embedded Zenoh peer, records at "
                  f"the default {_num(lv.get('publish_hz'), '.0f')} Hz); a pymavlink sender at {lv['rate_hz']:.0f} Hz "
                  f"(bursts of 4 messages) and a Zenoh subscriber in a second process: {_live_pooled(lv)}. "
                  f"A record's latency runs from the send of the first datagram of the burst it reflects (its `t_s`) to the return of "
                  f"its Zenoh put. The forward model ran {lv.get('idle_runs', 0)} times in idle time and "
                  f"{lv.get('inline_runs', 0)} times on the publish path; one run took p50 "
                  f"{_num(lv.get('model_run_p50_ms'))} ms, p99 {_num(lv.get('model_run_p99_ms'))} ms (worst run), and its "
                  f"figures were {_num(lv.get('figures_age_p50_s'))} s (max {_num(lv.get('figures_age_max_s'))} s) "
                  f"of vehicle time older than the record (`predicted_from_t_s`). Sender to subscriber, end to "
                  f"end: p50 {_num(lv.get('subscriber_p50_ms'))} ms, p99 {_num(lv.get('subscriber_p99_ms'))} ms (worst run) "
                  f"({lv.get('subscriber_received', 0)} records)."]
        else:
            L += [f"* Live latency: {lv.get('error', 'no messages matched')}"]
        lf = sp.get("live_fleet", {})
        if "p50_ms" in lf:
            L += [f"* Live latency with {lf['vehicles']} vehicles on one link (system ids 1-{lf['vehicles']}, "
                  f"{lf['rate_hz']:.0f} Hz each, each burst sent up to {lf['jitter_ms']:.0f} ms after its tick, seeded "
                  f"uniform; otherwise as above): {_live_pooled(lf)}; "
                  f"{lf.get('idle_runs', 0)} forward-model runs in idle time, {lf.get('inline_runs', 0)} inline; figures "
                  f"{_num(lf.get('figures_age_p50_s'))} s (max {_num(lf.get('figures_age_max_s'))} s) older than the "
                  "record. The forward models of all vehicles run in this one thread: a burst that arrives "
                  "during another vehicle's run (2-4 ms) waits for it, so the tail grows with the number of "
                  "vehicles on the link (their runs keep the loop busy that fraction of the time)."]
        elif lf:
            L += [f"* Live latency, several vehicles: {lf.get('error', 'no records matched')}"]
        L += flood_lines(sp)
        fl = sp.get("fleet", {})
        if "n_at_10hz" in fl:
            L += [f"* Vehicles at 10 Hz per core: **{fl['n_at_10hz']}** (one vehicle costs "
                  f"{fl['per_vehicle_wall_ms_per_sim_s']:.1f} ms of wall per simulated second: 10 updates and 2 "
                  f"records, each a forward-model run and the record built from it, as the engine does in the "
                  f"service; engine cost only: MAVLink decoding, the JSON and the Zenoh puts come on top; verified: {fl['n_at_10hz']} vehicles took "
                  f"{fl['verified_wall_per_sim_s']:.2f} s per simulated second over {fl['sim_s']:.0f} s)."]
        sm = sp.get("sim", {})
        if "1" in sm:
            L += [f"* Simulator real-time factor (`benchmarks/sim_speed.py`, lockstep, faces on): 1 vehicle "
                  f"**{sm['1']['rtf_median']:.1f}x**, 10 vehicles {sm['10']['rtf_median']:.1f}x "
                  f"({10 * sm['10']['rtf_median']:.0f} vehicle-seconds per second); median of {len(sm['1']['runs'])}."]
        mc = sp.get("micro", {})
        if "ekf_step_us" in mc:
            L += [f"* One battery-EKF step: **{mc['ekf_step_us']:.0f} µs** (median of {mc['n_ekf']}); one engine "
                  f"update (kinematic filter + rotor model + EKF): {mc['engine_update_us']:.0f} µs; one prediction "
                  f"(4 scenarios × 11 sigma points): **{mc['prediction_ms']:.1f} ms** (median of {mc['n_pred']})."]
        L += [""]
        if sp.get("analysis"):
            L += sp["analysis"] + [""]
    if "overlay" in ctx:
        from benchmarks import overlay_latency

        L += overlay_latency.markdown_lines(ctx["overlay"])
    L += ["## Reproduce", "", "```", "make bench            # = .venv/bin/python -m benchmarks",
          "python -m benchmarks --quick   # smoke run", "```", "",
          "Flights are cached under `.bench-cache/` keyed by a hash of the scenario file and of the simulator/core "
          "code (`benchmarks/accuracy.py: code_version`); delete it to regenerate. See `benchmarks/README.md`.", ""]
    return "\n".join(L)


def flood_lines(sp: dict) -> list[str]:
    """Section 4's flood rows: record rate under foreign traffic, memory after many system ids."""
    L: list[str] = []
    fd = sp.get("flood", {})
    if "rows" in fd:
        r0 = fd["rows"][0]
        L += [f"* Flood (`benchmarks/speed.py: flood_runs`; `Service.step` looped as `powersvc run` does, LiveSource on "
              f"loopback UDP with the default limits, records at {r0['configured_hz']:g} Hz counted at the output, no "
              f"Zenoh): vehicle 1 sends its 10 Hz telemetry while system id 2 sends LOCAL_POSITION_NED datagrams "
              f"(each one parsed is a sample and an engine update) for {fd['duration_s']:.0f} s, both from a "
              "second process. Good vehicle's records during the flood:", "",
              "| foreign datagrams/s (asked / sent) | frames per datagram | good-vehicle records/s (not stale) | "
              "its telemetry span, s | dropped (by reason) | loop CPU (whole run) |", "|---|---|---|---|---|---|"]
        for r in fd["rows"]:
            drops = ", ".join(f"{k} {v}" for k, v in sorted(r["drops"].items())) or "none"
            L.append(f"| {r['flood_hz_asked']:.0f} / {r['flood_hz_sent']:.0f} | {r.get('frames_per_datagram', 1)} | "
                     f"**{r['good_record_hz']:.2f}** "
                     f"({r['good_fresh_record_hz']:.2f}) | {_num(r['good_t_s_span'], '.1f')} | {drops} | "
                     f"{_pct(r['loop_cpu_fraction'], 0)} |")
        L += [""]
    elif fd:
        L += [f"* Flood: {fd.get('error', 'not run')}"]
    mem = sp.get("memory_ids", {})
    if "default" in mem:
        d, a = mem["default"], mem["all"]
        L += [f"* Memory (`memory_runs`): RSS of `powersvc run` (no Zenoh) after {d['datagrams']} datagrams from "
              f"{d['pairs']} distinct (system id, component id) pairs over all {d['system_ids']} system ids: at the default "
              f"`--max-vehicles {d['max_vehicles']}`, {d['admitted']} admitted, {d['engines']} engines, RSS "
              f"{d['rss_before_kb'] / 1024:.0f} → **{d['rss_after_kb'] / 1024:.0f} MB** (+{d['rss_growth_kb'] / 1024:.1f} MB); "
              f"with `--max-vehicles {a['max_vehicles']}` (every id admitted), {a['admitted']} admitted, {a['engines']} "
              f"engines, RSS {a['rss_before_kb'] / 1024:.0f} → {a['rss_after_kb'] / 1024:.0f} MB "
              f"(+{a['rss_growth_kb'] / 1024:.1f} MB): the limit bounds what forged ids can take."]
    elif mem:
        L += [f"* Memory after many system ids: {mem.get('error', 'not run')}"]
    return L


# ============================================================================================== analysis
def accuracy_analysis(summary) -> list[str]:
    """Plain facts from the figures (where ours loses to a baseline, said so)."""
    out = []
    for r in summary["per_flight"]:
        if "error" in r:
            continue
        ours = r["pred"].get("ours_current", {}).get("median", math.nan)
        for k in ("px4", "ardupilot", "linear_soc"):
            b = r["pred"].get(k, {}).get("median", math.nan)
            if math.isfinite(ours) and math.isfinite(b) and b < ours:
                out.append(f"* {r['name']}: {acc.LABELS[k]} beats `powersvc current` (median {_pct(b)} vs "
                           f"{_pct(ours)}).")
    return out


def targets(ctx) -> list[tuple[str, str, bool | None]]:
    rows = list(ctx["foreign"]["targets"]) if "foreign" in ctx else []
    if "accuracy" in ctx:
        ov = ctx["accuracy"]["summary"]["overall"]
        ours, px4 = ov["ours_current"]["median"], ov["px4"]["median"]
        ok = math.isfinite(ours) and math.isfinite(px4) and ours <= TARGET_RATIO_PX4 * px4
        rows.append(("pipeline check (section 1b, not the headline): our median error <= 1/3 of PX4's (`current`, pooled)",
                     f"{_pct(ours)} vs PX4 {_pct(px4)} (1/{px4 / ours:.1f})" if ours > 0 else "—", ok))
        p95 = ov["ours_current"]["p95"]
        rows.append(("pipeline check (section 1b): our p95 error < 10 %", _pct(p95), math.isfinite(p95) and p95 < TARGET_P95))
    sp = ctx.get("speed", {})
    rp = sp.get("replay", {})
    rows.append(("replay >= 50 % of raw pymavlink parse (one process)", _num(rp.get("ratio")) if "ratio" in rp else "not run",
                 (rp["ratio"] >= TARGET_REPLAY_RATIO) if "ratio" in rp else None))
    rows.append(("replay >= 50 % of raw pymavlink parse (`--jobs 2`, the default for this log)", _num(rp.get("ratio_jobs2")) if "ratio_jobs2" in rp
                 else "not run", (rp["ratio_jobs2"] >= TARGET_REPLAY_RATIO) if "ratio_jobs2" in rp else None))
    lv = sp.get("live", {})
    rows.append(("live p99 latency < 5 ms (one vehicle: message → its record; the record's time figures from "
                 "the state one or two messages earlier)",
                 f"{lv['p99_ms']:.2f} ms (figures ≤ {_num(lv.get('figures_age_max_s'))} s older)" if "p99_ms" in lv
                 else "not run", (lv["p99_ms"] < TARGET_P99_MS) if "p99_ms" in lv else None))
    lf = sp.get("live_fleet", {})
    if "p99_ms" in lf:
        rows.append((f"the same, {lf['vehicles']} vehicles on one link at {lf['rate_hz']:.0f} Hz, arrivals jittered "
                     f"{lf['jitter_ms']:.0f} ms (not a stated target; a ground station's link)",
                     f"{lf['p99_ms']:.2f} ms", lf["p99_ms"] < TARGET_P99_MS))
    fd = [r for r in sp.get("flood", {}).get("rows", [])]
    top = min((r for r in fd if r["flood_hz_asked"] == max(x["flood_hz_asked"] for x in fd)),
              key=lambda r: r["good_record_hz"]) if fd else None
    rows.append(("good vehicle keeps its record rate under 20 k datagrams/s from another system id",
                 f"{top['good_record_hz']:.2f} Hz of {top['configured_hz']:g} Hz at {top['flood_hz_sent']:.0f}/s sent "
                 f"(the worse of 1 and 32 frames per datagram)"
                 if top else "not run",
                 (top["good_record_hz"] >= TARGET_FLOOD_RATE_FRACTION * top["configured_hz"]) if top else None))
    mem = sp.get("memory_ids", {}).get("default")
    rows.append(("memory after 10 000 distinct system/component ids bounded by --max-vehicles",
                 f"{mem['engines']} engines, +{mem['rss_growth_kb'] / 1024:.1f} MB" if mem else "not run",
                 (mem["engines"] <= mem["max_vehicles"]) if mem else None))
    fl = sp.get("fleet", {})
    rows.append((">= 50 vehicles at 10 Hz per core", str(fl.get("n_at_10hz", "not run")),
                 (fl["n_at_10hz"] >= TARGET_VEHICLES) if "n_at_10hz" in fl else None))
    sm = sp.get("sim", {})
    rows.append(("simulator >= 50x real time (1 vehicle)", f"{sm['1']['rtf_median']:.1f}x" if "1" in sm else "not run",
                 (sm["1"]["rtf_median"] >= TARGET_SIM_RTF) if "1" in sm else None))
    return rows


# ============================================================================================== main
def run_foreign(args, real_power: dict | None) -> dict[str, Any]:
    """Generate (cached, parallel), replay and score the foreign suite (benchmarks/foreign)."""
    from benchmarks.foreign import run as frun
    from benchmarks.foreign import scoring
    from benchmarks.foreign.truth import load_foreign

    flights = load_foreign(args.foreign_flights, initial_soc=args.initial_soc)
    if args.quick and not args.foreign_flights:
        flights = frun.quick_flights(flights)
    files, gen = acc.generate(flights, args.cache_dir, workers=args.workers)
    print(f"foreign flights: {len(gen['generated'])} generated, {len(gen['cached'])} cached ({gen['wall_s']:.0f} s)")
    t0 = time.perf_counter()
    results = frun.evaluate_all(flights, files, workers=args.workers, gen_errors=gen["errors"])
    summary = scoring.summarize(results)
    head = summary["overall"][summary["headline"]]
    print(f"foreign: {summary['headline_label']} median {_pct(head['median'])} p95 {_pct(head['p95'])}; "
          f"PX4 median {_pct(summary['overall']['px4']['median'])} (replay {time.perf_counter() - t0:.0f} s)")
    return {"flights": [f.name for f in flights], "generate": gen, "summary": summary,
            "targets": scoring.targets(summary, real_power), "eval_wall_s": time.perf_counter() - t0}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run: 4 flights at <= 30 %% SoC, short speed runs")
    ap.add_argument("--flights", nargs="+", default=None, help="suite flight names (file stems) to run")
    ap.add_argument("--initial-soc", type=float, default=None, help="override every flight's initial SoC")
    ap.add_argument("--foreign-flights", nargs="+", default=None,
                    help="foreign flight names (benchmarks/foreign/flights file stems); default all (--quick: 2)")
    ap.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=SECTIONS)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "BENCHMARKS.md")
    ap.add_argument("--cache-dir", type=Path, default=ROOT / ".bench-cache")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="also write the raw figures as JSON")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    warnings.simplefilter("ignore", RuntimeWarning)
    t0 = time.perf_counter()
    cmd = "python -m benchmarks" + (" " + " ".join(argv if argv is not None else sys.argv[1:])).rstrip()
    ctx: dict[str, Any] = {"machine": machine_info(), "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
                           "command": cmd.strip(), "quick": args.quick, "workers": args.workers,
                           "cache_dir": os.path.relpath(args.cache_dir, ROOT) if args.cache_dir.is_absolute() else
                           str(args.cache_dir)}
    need_flights = {"accuracy", "power", "speed"} & set(args.sections)
    flights, files = [], {}
    if need_flights:
        flights = acc.load_suite(args.flights, quick=args.quick, initial_soc=args.initial_soc)
        files, gen = acc.generate(flights, args.cache_dir, workers=args.workers)
        print(f"flights: {len(gen['generated'])} generated, {len(gen['cached'])} cached ({gen['wall_s']:.0f} s)")
    if "accuracy" in args.sections:
        results = acc.evaluate_all(flights, files, workers=args.workers)
        summary = acc.summarize(results)
        ctx["accuracy"] = {"flights": [f.name for f in flights], "generate": gen, "summary": summary,
                           "analysis": accuracy_analysis(summary)}
        if not args.no_plots:
            ctx["pngs"] = plots(results, summary, args.out.parent / "bench")
        ov = summary["overall"]
        print(f"accuracy: ours current median {_pct(ov['ours_current']['median'])} p95 {_pct(ov['ours_current']['p95'])}"
              f"; PX4 median {_pct(ov['px4']['median'])}")
    if "reallog" in args.sections:
        ctx["reallog"] = acc.real_log(args.cache_dir)
        ctx["reallog"].pop("series", None)
        print("real log: done")
    if "foreign" in args.sections:
        ctx["foreign"] = run_foreign(args, ctx.get("reallog", {}).get("energy_forecast"))
    if "power" in args.sections:
        from benchmarks import power_models

        ctx["power"] = power_models.run(flights, files)
        print("power models: done")
    if "speed" in args.sections:
        from benchmarks import speed

        cand = [f for f in flights if f.name in files and f.name.startswith("08_")] or \
               [f for f in flights if f.name in files]
        if cand:
            ctx["speed"] = speed.run(files[cand[0].name].tlog, acc.service_profile(cand[0]), quick=args.quick)
        print("speed: done")
    if "overlay" in args.sections:
        from benchmarks import overlay_latency

        ctx["overlay"] = overlay_latency.run(quick=args.quick)
        print("overlay: done")
    ctx["wall_s"] = time.perf_counter() - t0
    ctx["targets"] = targets(ctx)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(markdown(ctx), encoding="utf-8")
    if args.json:
        args.json.write_text(json.dumps(ctx, indent=1, default=str, allow_nan=True))
    print(f"wrote {args.out}")
    for name, measured, ok in ctx["targets"]:
        print(f"  {name}: {measured} -> {'MET' if ok else ('NOT MET' if ok is not None else '-')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "ROOT", "SECTIONS", "COLORS", "TARGET_RATIO_PX4", "TARGET_P95", "TARGET_REPLAY_RATIO", "TARGET_P99_MS",
    "TARGET_VEHICLES", "TARGET_SIM_RTF", "TARGET_FLOOD_RATE_FRACTION", "machine_info", "plots", "markdown",
    "flood_lines", "accuracy_analysis", "targets", "run_foreign", "build_parser", "main"
]
