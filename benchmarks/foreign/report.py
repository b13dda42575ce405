"""The foreign part of docs/BENCHMARKS.md (Markdown lines from :func:`benchmarks.foreign.scoring.summarize`)."""
from __future__ import annotations

import math
from typing import Any

from benchmarks import accuracy as acc
from benchmarks.foreign.catalog import load_airframes, load_curves
from benchmarks.foreign.run import LABELS, MISCONFIGURED, OURS, PREDICTORS
from benchmarks.foreign.scoring import FALSE_LOW_REMAINS_S, FALSE_LOW_SAYS_S, LAST_FRACTION, PHASES

__all__ = ["markdown_lines", "targets_table"]


def _p(x: float | None, nd: int = 1) -> str:
    return f"{100 * x:.{nd}f} %" if x is not None and math.isfinite(x) else "—"


def _met(ok: bool | None) -> str:
    return "not measured (no scored instants)" if ok is None else ("**MET**" if ok else "**NOT MET**")


def _label(k: str) -> str:
    return LABELS[k] + (" †" if k in MISCONFIGURED else "")


def targets_table(rows: list[tuple[str, str, bool | None]]) -> list[str]:
    out = ["| Must show (issue 14) | measured | status |", "|---|---|---|"]
    out += [f"| {w} | {m} | {_met(ok)} |" for w, m, ok in rows]
    return out + [""]


def _overall(s: dict[str, Any], keys: list[str]) -> list[str]:
    ov, px4 = s["overall"], s["overall"]["px4"]["median"]
    out = ["| predictor | median | p95 | common instants | flights | answers at | median / PX4's |",
           "|---|---|---|---|---|---|---|"]
    for k in keys:
        o = ov[k]
        ratio = o["median"] / px4 if px4 and math.isfinite(px4) and math.isfinite(o["median"]) else math.nan
        out.append(f"| {_label(k)} | {_p(o['median'])} | {_p(o['p95'])} | {o['n']} | {o['flights']} | "
                   f"{_p(o['answers'])} | " + (f"{ratio:.2f} |" if math.isfinite(ratio) else "— |"))
    return out + [""]


def _phases(s: dict[str, Any], keys: list[str]) -> list[str]:
    out = ["| predictor | " + " | ".join(PHASES) + " |", "|---|" + "---|" * len(PHASES)]
    for k in keys:
        out.append(f"| {_label(k)} | " + " | ".join(
            f"{_p(s['phases'][ph][k]['median'])} / {_p(s['phases'][ph][k]['p95'])}" for ph in PHASES) + " |")
    return out + [""]


def _draws_cell(d: dict[str, Any]) -> str:
    lo, hi = d["esc_efficiency"]
    return (f"{d['curve']}; C x{d['capacity_factor']:.2f}; R0 x{d['r0_factor']:.2f}; {d['temperature_c']:.0f} °C; "
            f"k_F x{d['thrust_factor']:.2f}, k_M x{d['torque_factor']:.2f}, CdA x{d['drag_factor']:.2f}; "
            f"ESC {lo:.2f}-{hi:.2f}; I x{d['current_gain']:.3f} {d['current_offset_a']:+.2f} A; "
            f"V {d['voltage_offset_v']:+.2f} V; wind {d['wind_m_s']:.1f} m/s, gusts {d['turbulence_m_s']:.1f}")


def _per_flight(s: dict[str, Any], keys: list[str], battery_only: bool) -> list[str]:
    head = ["flight", "end s", "common instants", "draws"] + [LABELS[k] for k in keys]
    head += ["true SoC at the limit"] if battery_only else ["band cov.", "last 20 %: median / false lows"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in s["per_flight"]:
        if (r["set"] == "battery_only") != battery_only:
            continue
        if "error" in r:
            out.append(f"| {r['name']} | failed: {r['error']} | | {_draws_cell(r['draws'])} |" + " |" * (len(head) - 4))
            continue
        cells = [f"{_p(r['pred'][k]['median'])} / {_p(r['pred'][k]['p95'])}" if r["pred"][k]["n"] else "—"
                 for k in keys]
        tail = [f"{r['true_soc_at_end']:.2f}"] if battery_only else [
            _p(r["coverage"], 0), f"{_p(r['last20']['median'])} / {r['last20']['false_lows_whole_flight']}"]
        out.append(f"| {r['name']} | {r['end_s']:.0f} | {r['common']} | {_draws_cell(r['draws'])} | "
                   + " | ".join(cells + tail) + " |")
    return out + [""]


def _power(pw: dict[str, Any], real: dict[str, Any] | None) -> list[str]:
    out = ["| where | H | instants | ours median | ours p95 | strongest persistence: median (window) | its p95 | "
           "persistence median by window |", "|---|---|---|---|---|---|---|---|"]
    for where, d in (("foreign suite", pw), ("real PX4 log", real or {})):
        for h, x in d.items():
            by = ", ".join(f"{w} s {_p(m, 2)}" for w, m in x["persistence_medians"].items())
            out.append(f"| {where} | {h} s | {x['n']} | {_p(x['ours_median'], 2)} | {_p(x['ours_p95'])} | "
                       f"{_p(x['persistence_median'], 2)} ({x['persistence_window_s']:g} s) | "
                       f"{_p(x['persistence_p95'])} | {by} |")
    return out + [""]


def _sources() -> list[str]:
    out = ["| curve | chemistry | cell | V/cell empty → full | source |", "|---|---|---|---|---|"]
    for c in load_curves().values():
        out.append(f"| `{c.name}` | {c.chemistry} | {c.cell} | {c.v_per_cell[0]:.3f} → {c.full_v_per_cell:.3f} | "
                   f"{c.source} |")
    out += ["", "| nameplate class | `powersvc profile new` arguments |", "|---|---|"]
    for af in load_airframes().values():
        out.append(f"| {af.name} ({af.description}) | `{' '.join(af.profile_new_args()[2:])}` |")
    return out + [""]


def markdown_lines(fx: dict[str, Any], real_power: dict[str, Any] | None) -> list[str]:
    """Section 1 of BENCHMARKS.md: the foreign suite, its targets first."""
    s, gen = fx["summary"], fx["generate"]
    keys = [k for k in PREDICTORS if s["overall"][k]["n"] or k in OURS]
    n_full = sum(1 for r in s["per_flight"] if r["set"] == "full")
    n_bo = len(s["per_flight"]) - n_full
    L = ["## 1. Remaining flight time on foreign vehicles (the headline)", "",
         f"Headline scenario: **{s['headline_label']}** (`recent` when the records carry it, else `current`).", ""]
    L += targets_table(fx["targets"])
    L += [f"{n_full} flights to the cutoff and {n_bo} battery-telemetry-only packs from `benchmarks/foreign/flights/*.toml` "
          f"(seeded draws, `python -m benchmarks.foreign.draws --seed 14`), flown by the simulator in lockstep "
          f"({len(gen['generated'])} generated in this run in {gen['wall_s']:.0f} s wall, {len(gen['cached'])} cached). "
          "**The service is told only the nameplate profile** (`powersvc profile new`, below) and the mission; the "
          "truth is that nameplate moved by the flight's draws (OCV curve from a published discharge curve, capacity "
          "±20 %, R0, rotor thrust/torque and drag coefficients ±15 %, ESC/motor efficiency, current-sensor gain and "
          "offset, voltage offset, wind and gusts). The autopilot baselines are configured with the pack's true "
          "capacity and cell count, PX4's BAT1_V_EMPTY/BAT1_V_CHARGED on the chemistry's curve, their defaults "
          "otherwise; † = a misconfigured row (PX4's LiPo voltages on every pack; the label capacity), never a "
          "headline. The predictors are compared on common instants: on each flight, the scored instants where every "
          "predictor that answers on that flight gives a figure (the intersection; `answers at` is the share of the "
          "scored instants where a predictor gives one, so one that withholds a figure shows).", "",
         "Scoring: once per second, |predicted − true| / true with true = the truth's end − t; from takeoff + "
         f"{acc.SKIP_START_S:.0f} s to end − {acc.SKIP_END_S:.0f} s; pooled over flights. End = the truth vehicle's "
         "cutoff (loaded voltage at the nameplate's cutoff per cell) or, battery-only, the time its TRUE SoC "
         f"reaches the configured SoC limit. False low: the headline p50 < {FALSE_LOW_SAYS_S:.0f} s while > "
         f"{FALSE_LOW_REMAINS_S:.0f} s remain. Last 20 %: t ≥ takeoff + {LAST_FRACTION:g} × (end − takeoff).", "",
         "### Overall (flights to the cutoff)", ""]
    L += _overall(s, keys)
    own = s["headline_own"]
    L += [f"On all of its own scored instants (n {own['n']}, not only the common ones), {s['headline_label']} has a "
          f"median of {_p(own['median'])} and a p95 of {_p(own['p95'])}; its band (p05–p95) contains the truth at "
          f"{_p(s['coverage'])} of them.", "", "### Per phase (median / p95; thirds of each flight from takeoff to the cutoff)", ""]
    L += _phases(s, keys)
    L += ["### Per flight (median / p95 of the relative error; the draws of each flight)", ""]
    L += _per_flight(s, keys, battery_only=False)
    L += ["### Battery telemetry only: time to the SoC limit", "",
          "HEARTBEAT and BATTERY_STATUS every 12 s (voltage, current, temperature, remaining), no kinematics; the "
          "packs flown on to near empty.", ""]
    L += _per_flight(s, keys, battery_only=True)
    L += ["### Power forecast (energy over H: forecast power × H vs ∫ V·I dt)", "",
          "Ours: `VehicleEngine.power_forecast_w(H)` (the present power relaxing to the recent mix's, "
          "docs/estimation.md); persistence: the measured mean power over the last W s, for each window W (0 = the "
          "last sample); the target compares with the strongest window (lowest median, chosen after the fact on the "
          "same instants, in the baseline's favour). Same instants for all (every sample in the air, from takeoff + "
          "60 s to the truth's end; the real log: every sample in the air). Medians compared unrounded.", ""]
    L += _power(s["power"], real_power)
    applied = next((r.get("applied") for r in s["per_flight"] if r.get("applied")), {})
    if applied:
        L += ["What the truth carries in this run: " + "; ".join(f"{k}: {v}" for k, v in applied.items()) + ".", ""]
    L += ["### Truth curves and nameplates", ""] + _sources()
    return L
