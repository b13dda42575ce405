"""Our power forecast against persistence, as energy over a horizon: ``VehicleEngine.power_forecast_w(h)``
x h against the measured energy (the log's V I integrated) over [t, t + h], beside persistence; instants in
the air only, the same instants for every forecast.

Persistence is the measured mean power over the last W seconds, x h, for each W of ``PERSISTENCE_WINDOWS_S``
(the last sample to a minute); the comparison is with the strongest of them: per horizon and per place
(a log, or the pooled suite), the window with the lowest median error on the instants scored, chosen after
the fact (a choice in the baseline's favour, never in ours).

    python -m benchmarks.power_forecast                  # the real PX4 log (docs/BENCHMARKS.md section 2)
    python -m benchmarks.power_forecast --horizons 10 60 --log path/to/flight.ulg --profile f450

The real PX4 log's profile is the assumed one of ``accuracy.real_log`` (the same ``profile new`` arguments).
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from powersvc.core.profile import Profile, load_profile  # noqa: E402
from powersvc.core.profile_new import check_profile_text, generate_profile_toml  # noqa: E402
from powersvc.engine import VehicleEngine  # noqa: E402
from powersvc.samples import TelemetrySample  # noqa: E402

__all__ = ["DEFAULT_HORIZONS_S", "PERSISTENCE_WINDOWS_S", "REAL_LOG", "REAL_LOG_PROFILE_ARGS", "ForecastSeries",
           "ForecastErrors", "ForecastScore", "forecast_series", "measured_mean_w", "forecast_errors", "pooled_errors",
           "score_of", "score_forecasts", "real_log_profile", "main"]

log = logging.getLogger(__name__)

DEFAULT_HORIZONS_S = (10.0, 30.0, 60.0)
#: Windows of the persistence forecasts, s: the measured mean power over the last W s (0: the last sample,
#: the naive forecast of a power that moves as a random walk). 2 s: one maneuver's onset (engine's level
#: window); 5 s; 15 s: the ``current`` window (one maneuver cycle); 30 and 60 s: the mean of a mix of maneuvers,
#: the right persistence for a power that reverts to its mean. Which of them is strongest depends on the
#: horizon and the flight, so every one is scored and the strongest is the baseline.
PERSISTENCE_WINDOWS_S = (0.0, 2.0, 5.0, 15.0, 30.0, 60.0)
REAL_LOG = ROOT.parent / "shared" / "flightdata" / "px4_quadrotor_local.ulg"
#: benchmarks.accuracy.real_log's assumptions for the real PX4 log (8S, ~5.5 kg, 15" props).
REAL_LOG_PROFILE_ARGS = dict(mass_kg=5.5, rotors=4, rotor_radius_m=0.19, arm_m=0.35, cells=8, capacity_ah=10.0)


@dataclass(frozen=True)
class ForecastSeries:
    """Per sample: time, measured power, in the air, and per horizon our forecast of the mean power (W)."""

    t_s: np.ndarray
    power_w: np.ndarray
    in_air: np.ndarray
    ours_w: dict[float, np.ndarray]


@dataclass(frozen=True)
class ForecastErrors:
    """Relative energy errors over one horizon at the same instants: ours and each persistence window's."""

    horizon_s: float
    ours: np.ndarray
    persistence: dict[float, np.ndarray]

    @staticmethod
    def empty(horizon_s: float) -> "ForecastErrors":
        return ForecastErrors(horizon_s, np.zeros(0), {w: np.zeros(0) for w in PERSISTENCE_WINDOWS_S})


@dataclass(frozen=True)
class ForecastScore:
    """Relative error of the energy over one horizon (medians and p95, fractions): ours, and the strongest
    persistence (``persistence_window_s``, lowest median) with every window's median beside it."""

    horizon_s: float
    n: int
    ours_median: float
    ours_p95: float
    persistence_median: float
    persistence_p95: float
    persistence_window_s: float
    #: Median error of the persistence of each window (key: the window in s, as text).
    persistence_medians: dict[str, float]

    def row(self) -> str:
        return (f"| {self.horizon_s:.0f} s | {self.n} | {100 * self.ours_median:.2f} % | {100 * self.ours_p95:.1f} % | "
                f"{100 * self.persistence_median:.2f} % ({self.persistence_window_s:g} s) | "
                f"{100 * self.persistence_p95:.1f} % |")


def forecast_series(samples: Sequence[TelemetrySample], engine: VehicleEngine,
                    horizons_s: Sequence[float] = DEFAULT_HORIZONS_S) -> ForecastSeries:
    """Feed ``samples`` to ``engine``; after each, its forecast per horizon."""
    n = len(samples)
    ours = {h: np.full(n, np.nan) for h in horizons_s}
    t, pw, air = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, bool)
    for k, s in enumerate(samples):
        engine.update(s)
        t[k], pw[k], air[k] = s.t_s, s.voltage_v * s.current_a, s.in_air is True
        for h in horizons_s:
            ours[h][k] = engine.power_forecast_w(h)
    return ForecastSeries(t, pw, air, ours)


def _stats(e: np.ndarray) -> tuple[float, float]:
    a = np.asarray(e, dtype=float)
    return (float(np.median(a)), float(np.percentile(a, 95))) if a.size else (math.nan, math.nan)


def _energy(series: ForecastSeries) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times, powers, cumulative energy J) of the samples with a measured power (trapezoid rule)."""
    ok = np.isfinite(series.power_w) & np.isfinite(series.t_s)
    tt, pp = series.t_s[ok], series.power_w[ok]
    e_cum = np.concatenate([[0.0], np.cumsum(0.5 * (pp[1:] + pp[:-1]) * np.diff(tt))]) if len(tt) else np.zeros(0)
    return tt, pp, e_cum


def measured_mean_w(series: ForecastSeries, window_s: float) -> np.ndarray:
    """Per sample of ``series``: the measured mean power over the last ``window_s`` (time-weighted, the same
    integral as the truth's; shorter at the log's start), or the last measured power for a window of 0."""
    tt, pp, e_cum = _energy(series)
    t0 = series.t_s
    if len(tt) == 0:
        return np.full(len(t0), np.nan)
    j = np.searchsorted(tt, t0, side="right") - 1          # the last measured sample at or before t
    last = np.where(j >= 0, pp[np.clip(j, 0, None)], np.nan)
    if not window_s > 0:
        return last
    lo = np.maximum(t0 - window_s, tt[0])
    span = t0 - lo
    e = np.interp(t0, tt, e_cum) - np.interp(lo, tt, e_cum)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(span > 0, e / span, last)


def forecast_errors(series: ForecastSeries, horizon_s: float, mask: np.ndarray | None = None) -> ForecastErrors:
    """Relative energy errors over [t, t + H] (ours, and every persistence window's) at the same instants: in
    the air (and ``mask``), with our forecast and every persistence known and the horizon inside the log."""
    tt, _pp, e_cum = _energy(series)
    if len(tt) < 2:
        return ForecastErrors.empty(horizon_s)
    ours, h, t0 = series.ours_w[horizon_s], horizon_s, series.t_s
    pers = {w: measured_mean_w(series, w) for w in PERSISTENCE_WINDOWS_S}
    inside = series.in_air & np.isfinite(ours) & (t0 + h <= tt[-1])
    for p in pers.values():
        inside &= np.isfinite(p)
    if mask is not None:
        inside &= mask
    e = np.interp(t0 + h, tt, e_cum) - np.interp(t0, tt, e_cum)
    use = inside & (e > 0)

    def rel(p: np.ndarray) -> np.ndarray:
        return np.abs(p[use] * h - e[use]) / e[use]
    return ForecastErrors(horizon_s, rel(ours), {w: rel(p) for w, p in pers.items()})


def pooled_errors(errors: Sequence[ForecastErrors], horizon_s: float) -> ForecastErrors:
    """The errors of several logs over one horizon, pooled."""
    if not errors:
        return ForecastErrors.empty(horizon_s)
    return ForecastErrors(horizon_s, np.concatenate([e.ours for e in errors]),
                          {w: np.concatenate([e.persistence[w] for e in errors]) for w in PERSISTENCE_WINDOWS_S})


def score_of(errors: ForecastErrors) -> ForecastScore:
    """Medians and p95 of ``errors``: ours, and the persistence window with the lowest median."""
    medians = {w: _stats(e)[0] for w, e in errors.persistence.items()}
    finite = {w: m for w, m in medians.items() if math.isfinite(m)}
    best = min(finite, key=finite.get) if finite else PERSISTENCE_WINDOWS_S[0]
    return ForecastScore(errors.horizon_s, int(len(errors.ours)), *_stats(errors.ours),
                         *_stats(errors.persistence[best]), best, {f"{w:g}": m for w, m in medians.items()})


def score_forecasts(series: ForecastSeries, mask: np.ndarray | None = None) -> list[ForecastScore]:
    """Per horizon, the relative energy errors at every in-air instant (and ``mask``) with a horizon inside the log."""
    return [score_of(forecast_errors(series, h, mask)) for h in series.ours_w]


def real_log_profile() -> Profile:
    """The assumed profile of the real PX4 log (``powersvc profile new`` with REAL_LOG_PROFILE_ARGS)."""
    return check_profile_text(generate_profile_toml(name="px4-8s-assumed", **REAL_LOG_PROFILE_ARGS))


def main(argv: Sequence[str] | None = None) -> int:
    from powersvc.adapters.logs import open_log

    p = argparse.ArgumentParser(prog="python -m benchmarks.power_forecast", description=__doc__.split("\n\n")[0])
    p.add_argument("--log", type=Path, default=REAL_LOG, help="flight log (default: the real PX4 log)")
    p.add_argument("--profile", default=None, help="profile name or TOML (default: the real PX4 log's assumed one)")
    p.add_argument("--capacity-configured", action="store_true",
                   help="the pack capacity of the profile is configured (default: estimated, as PX4 was not told one)")
    p.add_argument("--horizons", type=float, nargs="+", default=list(DEFAULT_HORIZONS_S), help="horizons, s")
    args = p.parse_args(argv)
    if not args.log.is_file():
        p.error(f"log not found: {args.log}")
    prof = load_profile(args.profile) if args.profile else real_log_profile()
    eng = VehicleEngine(prof, vehicle="log", capacity_configured=args.capacity_configured)
    scores = score_forecasts(forecast_series(list(open_log(args.log)), eng, args.horizons))
    print(f"{args.log.name}: energy over H, engine.power_forecast_w(H) x H vs persistence (the strongest measured "
          f"mean over the last W s of {', '.join(f'{w:g}' for w in PERSISTENCE_WINDOWS_S)} s, x H)")
    print("| H | instants | ours median | ours p95 | persistence median (window) | persistence p95 |")
    print("|---|---|---|---|---|---|")
    for s in scores:
        print(s.row())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
