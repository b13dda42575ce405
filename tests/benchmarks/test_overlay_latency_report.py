"""benchmarks/overlay_latency.py's arithmetic and its section of BENCHMARKS.md (the run itself is `make bench`)."""
from __future__ import annotations

import pytest

from benchmarks import overlay_latency as ol
from support.schema import schemas_from_markdown, validate_json
from support.overlay_stack import REPO


def test_latency_is_the_first_render_after_the_publish():
    sent = {("1", 0.5): 1000.0, ("1", 1.0): 1000.5, ("2", 0.75): 1000.25}
    renders = [["1", 0.5, 1000_010.0, 1000_008.0, 1000_004.0],
               ["1", 0.5, 1001_000.0, 1000_999.0, 1000_998.0],  # a later tick: ignored
               ["1", 1.0, 1000_530.0, 1000_520.0, 1000_510.0],
               ["2", None, 1000_300.0, 1000_300.0, None]]  # no t_s: not a record
    r = ol._latencies(2, 1.0, sent, renders)
    assert (r["published"], r["rendered"]) == (3, 2)
    assert r["p50_ms"] == pytest.approx(20.0) and r["max_ms"] == pytest.approx(30.0)
    # the hops: publish -> server send 4 / 10 ms, -> onmessage 4 / 10 ms, -> card written 2 / 10 ms
    assert r["overlay_p50_ms"] == pytest.approx(7.0) and r["websocket_p50_ms"] == pytest.approx(7.0)
    assert r["page_p50_ms"] == pytest.approx(6.0)
    r["overlay_cpu_fraction"] = 0.05
    text = "\n".join(ol.markdown_lines({"rows": [r], "publish_hz": 2.0}))
    assert "| 2 | 3 | 2 | **20.0 ms** |" in text and "5 % of a core" in text
    assert "Not run: no browser" in "\n".join(ol.markdown_lines({"error": "no browser"}))


def test_the_synthetic_record_is_a_valid_prediction_record():
    schemas = schemas_from_markdown((REPO / "docs" / "schema.md").read_text(encoding="utf-8"))
    assert validate_json(ol.synthetic_record("3", 12.5, 600.0), schemas["powersvc/prediction/v1"]) == []
