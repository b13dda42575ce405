"""``powersvc replay --report DIR``: a self-contained report of a replayed flight.

PNG figures (matplotlib, the ``plots`` extra) and an ``index.md`` that shows them: the predicted time
left per scenario (p50 and the p05-p95 band) against the true time to landing (the log's own landing
or disarm time, :mod:`powersvc.report.landing`), measured against model power, the SoC, and the
flags over time; beside them ``series_<vehicle>.csv`` (the plotted numbers) and ``report.json``.

``ReportCollector`` is both a replay output (``publish(prediction)``) and a sample observer
(``observe(sample)``: the log's armed/landed state); ``write(summary)`` writes the files.
"""
from __future__ import annotations

from powersvc.report.collect import ReportCollector, ReportError
from powersvc.report.landing import Landing, landing_time, time_to_landing_s

__all__ = ["Landing", "ReportCollector", "ReportError", "landing_time", "time_to_landing_s"]
