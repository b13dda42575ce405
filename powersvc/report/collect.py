"""``ReportCollector``: gathers a replay's records and the log's own flight state, then writes the report."""
from __future__ import annotations

import importlib.util
import math
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

from powersvc.prediction.record import Prediction
from powersvc.report.series import RecordSeries, SampleSeries, VehicleReport
from powersvc.samples import TelemetrySample

if TYPE_CHECKING:  # the replay imports the engine and the log readers; the collector needs only the type
    from powersvc.replay import ReplaySummary

__all__ = ["ReportCollector", "ReportError"]


class ReportError(Exception):
    """The report cannot be written (matplotlib missing, the folder not writable); one line."""


def _require_matplotlib() -> None:
    if importlib.util.find_spec("matplotlib") is None:
        raise ReportError("--report needs matplotlib, which is not installed: pip install 'powersvc[plots]'")


def _file_chunk(vehicle: str) -> str:
    """A vehicle id as a safe file-name part."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", vehicle) or "vehicle"


class ReportCollector:
    """A replay output and sample observer; ``write(summary)`` writes the report into ``out_dir``."""

    def __init__(self, out_dir: str | Path, *, title: str | None = None) -> None:
        self.out_dir = Path(out_dir)
        self.title = title
        self._records: dict[str, list[dict[str, Any]]] = {}
        self._samples: dict[str, SampleSeries] = {}

    @classmethod
    def for_replay(cls, out_dir: str | Path, *, title: str | None = None) -> "ReportCollector":
        """A collector whose report can be written: matplotlib importable, ``out_dir`` a writable folder."""
        _require_matplotlib()
        out = Path(out_dir)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ReportError(f"cannot write the report to {out}: {exc.strerror or exc}") from exc
        return cls(out, title=title)

    def observe(self, sample: TelemetrySample) -> None:
        if math.isfinite(sample.t_s):
            s = self._samples.setdefault(sample.vehicle, SampleSeries())
            s.add(float(sample.t_s), sample.segment, sample.in_air, sample.armed)

    def publish(self, prediction: Prediction) -> None:
        rec = prediction.to_json()
        self._records.setdefault(str(rec["vehicle"]), []).append(rec)

    def close(self) -> None:
        """Nothing held open (the files are written by ``write``)."""

    def vehicle_reports(self) -> list[VehicleReport]:
        return [VehicleReport(v, RecordSeries.of(recs), self._samples.get(v, SampleSeries()).landing())
                for v, recs in self._records.items()]

    def write(self, summary: "ReplaySummary") -> Path:
        """Write the figures, the series, ``report.json`` and ``index.md``; returns the index's path.
        ``summary``: the ``ReplaySummary`` (its path names the report, its lines close it)."""
        from powersvc.report import figures as fg
        from powersvc.report import index as ix

        title = self.title or Path(summary.path).name
        reports = self.vehicle_reports()
        plots = {"time_left": fg.plot_time_left, "power": fg.plot_power, "soc": fg.plot_soc, "flags": fg.plot_flags}
        figures: dict[str, ix.FigureSet] = {}
        files: list[Path] = []
        try:
            for rep in reports:
                chunk = _file_chunk(rep.vehicle)
                figures[rep.vehicle] = {k: plot(rep, self.out_dir / f"{k}_{chunk}.png") for k, plot in plots.items()}
                files += [*figures[rep.vehicle].values(), ix.write_series_csv(self.out_dir / f"series_{chunk}.csv", rep)]
            files.append(ix.write_json(self.out_dir / "report.json", title, reports, files, self.out_dir))
            return ix.write_index(self.out_dir, title, reports, figures, summary.lines())
        except OSError as exc:
            raise ReportError(f"cannot write the report to {self.out_dir}: {exc.strerror or exc}") from exc
