"""The report's PNG figures (matplotlib's object API on the Agg canvas: no pyplot, no display)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from powersvc.report.series import SCENARIOS, VehicleReport

__all__ = ["FIGURE_DPI", "FIGURE_WIDTH_IN", "plot_flags", "plot_power", "plot_soc", "plot_time_left"]

#: Figure size and resolution: readable on a laptop screen and in a Markdown viewer (about 1300 px wide).
FIGURE_WIDTH_IN = 13.0
FIGURE_DPI = 100
#: PNG metadata left out so that the same flight gives the same file (no version or date in it).
_PNG_METADATA = {"Software": None}


def _figure(rows: int, height_in: float):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(FIGURE_WIDTH_IN, height_in), dpi=FIGURE_DPI, layout="constrained")
    return fig, fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]


def _landing_line(ax, rep: VehicleReport) -> None:
    if rep.landing.t_s is not None:
        ax.axvline(rep.landing.t_s, color="0.3", linestyle=":", linewidth=1.0, label=f"{rep.landing.source}")


def _save(fig, path: Path) -> Path:
    fig.savefig(path, format="png", metadata=_PNG_METADATA)
    return path


def plot_time_left(rep: VehicleReport, path: Path) -> Path:
    """One panel per scenario: p50 and the p05-p95 band against the true time to landing."""
    r = rep.records
    fig, axes = _figure(len(SCENARIOS), 2.2 * len(SCENARIOS))
    true_left = rep.true_left_s
    for ax, k in zip(axes, SCENARIOS):
        b = r.bands[k]
        ax.fill_between(r.t_s, b.p05, b.p95, color="tab:blue", alpha=0.25, linewidth=0, label="p05-p95")
        ax.plot(r.t_s, b.p50, color="tab:blue", linewidth=1.2, label="predicted p50")
        ax.plot(r.t_s, true_left, color="black", linestyle="--", linewidth=1.2, label="true time to landing")
        _landing_line(ax, rep)
        ax.set_ylabel(f"{k}\ntime left [s]")
        if not b.known:
            ax.text(0.5, 0.5, f"{k}: unknown throughout (null in every record)", transform=ax.transAxes,
                    ha="center", va="center", color="tab:red")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize="small")
    axes[0].set_title(f"vehicle {rep.vehicle}: predicted time left per scenario against the true time to landing")
    axes[-1].set_xlabel("flight log time t_s [s]")
    return _save(fig, path)


def plot_power(rep: VehicleReport, path: Path) -> Path:
    """Measured electrical power against the model's (and the model times the learned correction)."""
    r = rep.records
    fig, (ax,) = _figure(1, 3.5)
    ax.plot(r.t_s, r.measured_w, color="black", linewidth=1.0, label="measured V*I")
    ax.plot(r.t_s, r.model_w, color="tab:orange", linewidth=1.0, label="model")
    ax.plot(r.t_s, r.model_corrected_w, color="tab:green", linewidth=1.0, label="model x k_p (what is predicted)")
    _landing_line(ax, rep)
    ax.set(xlabel="flight log time t_s [s]", ylabel="power [W]", title=f"vehicle {rep.vehicle}: measured vs model power")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


def plot_soc(rep: VehicleReport, path: Path) -> Path:
    """The filter's state of charge with its one-sigma band."""
    r = rep.records
    fig, (ax,) = _figure(1, 3.0)
    ax.fill_between(r.t_s, r.soc - r.soc_sigma, r.soc + r.soc_sigma, color="tab:purple", alpha=0.25, linewidth=0,
                    label="± 1 sigma")
    ax.plot(r.t_s, r.soc, color="tab:purple", linewidth=1.2, label="SoC")
    _landing_line(ax, rep)
    ax.set(xlabel="flight log time t_s [s]", ylabel="state of charge", title=f"vehicle {rep.vehicle}: state of charge")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


def plot_flags(rep: VehicleReport, path: Path) -> Path:
    """A row per flag, a mark at every record that carries it."""
    r = rep.records
    names = r.flag_names()
    fig, (ax,) = _figure(1, max(1.6, 0.35 * len(names) + 1.0))
    for row, name in enumerate(names):
        t = np.array([t for t, fl in zip(r.t_s, r.flags) if name in fl])
        ax.scatter(t, np.full(t.shape, row), marker="|", s=80, color="tab:red" if name == "stale" else "tab:gray")
    ax.set_yticks(range(len(names)), names)
    if not names:
        ax.text(0.5, 0.5, "no flags in any record", transform=ax.transAxes, ha="center", va="center")
        ax.set_yticks([])
    _landing_line(ax, rep)
    ax.set(xlabel="flight log time t_s [s]", title=f"vehicle {rep.vehicle}: flags over time")
    ax.set_xlim(np.nanmin(r.t_s) if r.t_s.size else 0.0, np.nanmax(r.t_s) if r.t_s.size else 1.0)
    ax.grid(alpha=0.3, axis="x")
    return _save(fig, path)
