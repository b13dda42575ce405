"""The report's ``index.md``, ``series_<vehicle>.csv`` and ``report.json`` (text, no plotting here)."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from powersvc.report.series import SCENARIOS, VehicleReport

__all__ = ["CHECKPOINT_FRACTIONS", "FigureSet", "write_index", "write_json", "write_series_csv"]

#: Where in the flight (fraction of the time from the first record to the landing) the index's table
#: compares the prediction with the true time to landing.
CHECKPOINT_FRACTIONS = (0.25, 0.5, 0.75, 0.9)

FigureSet = dict[str, Path]   # figure kind ("time_left", "power", "soc", "flags") -> PNG file


def _fmt(x: float, spec: str = "{:.0f}") -> str:
    return "unknown" if x is None or not math.isfinite(x) else spec.format(x)


def _checkpoint_rows(rep: VehicleReport) -> list[str]:
    """Markdown rows: at each checkpoint, the true time to landing and each scenario's p50 [p05, p95]."""
    r, true_left = rep.records, rep.true_left_s
    if rep.landing.t_s is None or r.t_s.size == 0:
        return []
    rows = []
    t0 = float(r.t_s[0])
    for frac in CHECKPOINT_FRACTIONS:
        i = int(np.argmin(np.abs(r.t_s - (t0 + frac * (rep.landing.t_s - t0)))))
        cells = [f"{frac:.0%}", _fmt(r.t_s[i]), _fmt(true_left[i])]
        for k in SCENARIOS:
            b = r.bands[k]
            cells.append(f"{_fmt(b.p50[i])} [{_fmt(b.p05[i])}, {_fmt(b.p95[i])}]")
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def _landing_text(rep: VehicleReport) -> str:
    ld = rep.landing
    if ld.t_s is None:
        return f"landing time unknown ({ld.reason}): no true-time line"
    how = "the log's landed detector" if ld.source == "landed" else "the log's disarm (no landed detector)"
    return f"landed at t = {ld.t_s:.1f} s ({how})"


def _vehicle_section(rep: VehicleReport, figures: FigureSet, out_dir: Path) -> list[str]:
    lines = [f"## Vehicle {rep.vehicle}", "", f"{len(rep.records.t_s)} records; {_landing_text(rep)}.", ""]
    rows = _checkpoint_rows(rep)
    if rows:
        lines += ["Predicted time left (p50 [p05, p95], s) against the true time to landing, through the flight:", "",
                  "| flight | t_s | true time to landing | " + " | ".join(SCENARIOS) + " |",
                  "|---" * (3 + len(SCENARIOS)) + "|", *rows, ""]
    captions = {"time_left": "Predicted time left per scenario against the true time to landing",
                "power": "Measured against model power", "soc": "State of charge", "flags": "Flags over time"}
    for kind, path in figures.items():
        lines += [f"### {captions[kind]}", "", f"![{captions[kind]}]({path.relative_to(out_dir).as_posix()})", ""]
    return lines


def write_index(out_dir: Path, title: str, reports: Sequence[VehicleReport], figures: dict[str, FigureSet],
                summary_lines: Sequence[str]) -> Path:
    """``index.md``: what the report is, per vehicle the checkpoint table and the figures, the replay summary."""
    lines = [f"# Replay report: {title}", "",
             "Written by `powersvc replay --report`. The true time to landing is the log's own: the time from "
             "each record to the end of the flight (the landed detector, else the disarm). A flight that landed "
             "with charge left ends before its battery limit, so there a prediction above the line is expected; "
             "for a flight flown to the battery cutoff the two should meet.", ""]
    for rep in reports:
        lines += _vehicle_section(rep, figures[rep.vehicle], out_dir)
    lines += ["## Replay summary", "", "```", *summary_lines, "```", ""]
    path = out_dir / "index.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def write_series_csv(path: Path, rep: VehicleReport) -> Path:
    """The plotted numbers, one row per record (empty cell = unknown)."""
    r = rep.records
    cols: dict[str, np.ndarray] = {"t_s": r.t_s, "true_time_to_landing_s": rep.true_left_s}
    for k in SCENARIOS:
        for q in ("p05", "p50", "p95"):
            cols[f"{k}_{q}_s"] = getattr(r.bands[k], q)
    cols |= {"measured_w": r.measured_w, "model_w": r.model_w, "model_corrected_w": r.model_corrected_w,
             "soc": r.soc, "soc_sigma": r.soc_sigma}
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow([*cols, "flags"])
        for i in range(len(r.t_s)):
            w.writerow([f"{c[i]:.6g}" if math.isfinite(c[i]) else "" for c in cols.values()] + [" ".join(r.flags[i])])
    return path


def write_json(path: Path, title: str, reports: Sequence[VehicleReport], files: Sequence[Path], out_dir: Path) -> Path:
    """``report.json``: the landing time of each vehicle and the files written."""
    doc: dict[str, Any] = {
        "title": title,
        "vehicles": {rep.vehicle: {"landing_t_s": rep.landing.t_s, "landing_source": rep.landing.source,
                                   "landing_reason": rep.landing.reason or None, "n_records": int(len(rep.records.t_s))}
                     for rep in reports},
        "files": sorted(p.relative_to(out_dir).as_posix() for p in files),
    }
    path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return path
