"""Page update latency of ``powersvc overlay``: a record published on Zenoh to the page's DOM.

    python -m benchmarks --sections overlay --out /tmp/overlay.md

For 1 and 20 vehicles: this process publishes synthetic ``powersvc/prediction/v1`` records (2 Hz per
vehicle, the service's default rate, the vehicles' phases spread over the period) on a Zenoh peer listening
on loopback; ``powersvc overlay`` (a subprocess, as a user runs it) connects to it; the page is open in
Debian's headless Chromium (powersvc/overlay/headless.py). Each record's ``t_s`` is its publish time
(wall clock, s since the run's start), and the page logs, for every card it renders, the vehicle, the
``t_s`` shown and ``Date.now()`` after the DOM was written (``window.powersvcOverlay.renders``). Latency =
that time - the publish time, for the first render of each published record (same machine, same clock).
It covers Zenoh (loopback TCP), the overlay's store and view model, the WebSocket and the page's
JavaScript; not the paint that follows.
"""
from __future__ import annotations

import json
import logging
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PUBLISH_HZ", "RUN_S", "VEHICLE_COUNTS", "markdown_lines", "run", "synthetic_record"]

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parent.parent
#: The service's default publish rate (docs/service.md, ``--rate``).
PUBLISH_HZ = 2.0
VEHICLE_COUNTS = (1, 20)
#: Seconds of publishing per vehicle count (quick: a smoke run).
RUN_S = 20.0
QUICK_RUN_S = 5.0
_PAGE_TIMEOUT_S = 30.0


def synthetic_record(vehicle: str, t_s: float, left_s: float) -> dict[str, Any]:
    """A plausible powersvc/prediction/v1 record (docs/schema.md) for ``vehicle`` at ``t_s``."""
    band = {"p05": left_s - 60.0, "p50": left_s, "p95": left_s + 60.0}
    return {
        "schema": "powersvc/prediction/v1", "t_s": t_s, "predicted_from_t_s": t_s, "vehicle": vehicle,
        "converged": True, "stale": False, "soc": 0.6, "soc_sigma": 0.02, "energy_remaining_wh": 30.0,
        "power_w": {"measured": 150.0, "model": 148.0, "model_corrected": 149.0, "rotors": [37.0, 37.5, 36.8, 37.1]},
        "time_remaining_s": {"hover": band, "current": band, "recent": band, "mission": band, "return": band},
        "return": {"margin_s": left_s - 40.0, "margin_wh": 20.0},
        "mission": {"end_s": 300.0, "energy_left_wh": 10.0, "after_end_s": left_s - 300.0},
        "reasons": {}, "flags": [],
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_overlay(endpoint: str, http: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "powersvc", "overlay", "--port", str(http), "-e", endpoint,
                             "-l", "tcp/127.0.0.1:0", "--no-multicast-scouting"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _open(page, url: str) -> None:
    deadline = time.monotonic() + _PAGE_TIMEOUT_S
    while True:
        try:
            page.goto(url, timeout=3000)
            page.wait_for_function("document.getElementById('connection').dataset.state === 'open'", timeout=3000)
            return
        except Exception:  # noqa: BLE001 - the overlay is still starting (playwright's own error type)
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def _publish(session, n: int, run_s: float, epoch: float) -> dict[tuple[str, float], float]:
    """Publish for ``run_s``; (vehicle, t_s) -> publish unix time of every record."""
    from powersvc.adapters import zenoh_out as zo

    vehicles = [f"{k + 1}" for k in range(n)]
    enc = zo.json_encoding("powersvc/prediction/v1")
    pubs = {v: session.declare_publisher(zo.key(v, "prediction"), encoding=enc) for v in vehicles}
    period = 1.0 / PUBLISH_HZ
    sent: dict[tuple[str, float], float] = {}
    t0 = time.monotonic()
    k = 0
    try:
        while time.monotonic() - t0 < run_s:
            for i, v in enumerate(vehicles):
                due = t0 + k * period + i * period / n
                time.sleep(max(0.0, due - time.monotonic()))
                now = time.time()
                t_s = round(now - epoch, 6)
                pubs[v].put(zo.dumps(synthetic_record(v, t_s, 1200.0 - t_s)))
                sent[(v, t_s)] = now
            k += 1
    finally:
        for p in pubs.values():
            p.undeclare()
    return sent


def _one(page_factory, n: int, run_s: float) -> dict[str, Any]:
    from powersvc.adapters import zenoh_out as zo
    from powersvc.config import ZenohOptions

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    session = zo.open_session(ZenohOptions(mode="peer", listen=(endpoint,), multicast_scouting=False),
                              need_timestamps=False)
    proc = _start_overlay(endpoint, http := _free_port())
    try:
        with page_factory() as page:
            _open(page, f"http://127.0.0.1:{http}/")
            time.sleep(1.0)  # the overlay's Zenoh session meets the publisher's
            epoch = time.time()
            cpu0 = _cpu_s(proc.pid)
            sent = _publish(session, n, run_s, epoch)
            time.sleep(1.0)
            cpu_s = _cpu_s(proc.pid) - cpu0
            renders = page.evaluate("window.powersvcOverlay.renders")
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        session.close()
    out = _latencies(n, run_s, sent, renders)
    out["overlay_cpu_fraction"] = cpu_s / (run_s + 1.0)
    return out


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _latencies(n: int, run_s: float, sent: dict[tuple[str, float], float], renders: list) -> dict[str, Any]:
    first: dict[tuple[str, float], tuple[float, float, float]] = {}
    for vehicle, t_s, rendered_ms, received_ms, server_ms in renders:
        if t_s is not None:
            first.setdefault((vehicle, round(t_s, 6)),
                             (rendered_ms, received_ms, math.nan if server_ms is None else server_ms))
    keys = [k for k in sent if k in first]
    at = np.array([first[k] for k in keys]).reshape(-1, 3)  # rendered, received, server sent (unix ms)
    lat_ms = at[:, 0] - 1000.0 * np.array([sent[k] for k in keys])
    out: dict[str, Any] = {"vehicles": n, "published": len(sent), "rendered": int(lat_ms.size), "run_s": run_s}
    if lat_ms.size:
        hops = {"overlay": at[:, 2] - (at[:, 0] - lat_ms), "websocket": at[:, 1] - at[:, 2], "page": at[:, 0] - at[:, 1]}
        out.update(p50_ms=float(np.percentile(lat_ms, 50)), p99_ms=float(np.percentile(lat_ms, 99)),
                   max_ms=float(lat_ms.max()))
        for name, ms in hops.items():
            ms = ms[np.isfinite(ms)]
            out[f"{name}_p50_ms"] = float(np.percentile(ms, 50)) if ms.size else math.nan
            out[f"{name}_p99_ms"] = float(np.percentile(ms, 99)) if ms.size else math.nan
    return out


def run(quick: bool = False) -> dict[str, Any]:
    """Both vehicle counts; an ``error`` entry instead when the browser is missing."""
    from powersvc.overlay.headless import BrowserMissing, browser_available, chromium_page

    try:
        browser_available()
    except BrowserMissing as exc:
        return {"error": str(exc)}
    run_s = QUICK_RUN_S if quick else RUN_S
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load = " / ".join(f"{x:.1f}" for x in os.getloadavg())
    rows = [_one(chromium_page, n, run_s) for n in VEHICLE_COUNTS]
    for r in rows:
        log.info("overlay latency: %s", json.dumps(r))
    return {"rows": rows, "publish_hz": PUBLISH_HZ, "started": started, "load_at_start": load}


def markdown_lines(ov: dict[str, Any]) -> list[str]:
    L = ["## 5. Overlay: page update latency", ""]
    if "error" in ov:
        return L + [f"Not run: {ov['error']}", ""]
    L += ["`benchmarks/overlay_latency.py`: synthetic `powersvc/prediction/v1` records published on Zenoh "
          f"({ov['publish_hz']:g} Hz per vehicle, phases spread over the period) -> `powersvc overlay` (a subprocess, "
          "Zenoh peer on loopback TCP) -> WebSocket -> the page in Debian's headless Chromium. Latency = the time the "
          "page's script had written the card (`Date.now()`) - the record's publish time (wall clock of the same "
          "machine), first render of each record; the paint after it is not included. The hops: publish to the overlay server's "
          "WebSocket send (`sent_unix_ms` of the update), from there to the page's `onmessage`, and from there to the "
          "card written (the strip charts are redrawn apart, once a second, one at a time). "
          f"Run of {ov.get('started', '?')}, load average at its start {ov.get('load_at_start', '?')} on this "
          "machine's cores. The overlay itself needs a few per cent of a core and adds milliseconds (Zenoh + overlay "
          "column); what grows with 20 vehicles (40 records/s) is the hop from the server's send to the page's "
          "script, Chromium's own delivery (its network, browser and renderer processes, and a renderer main "
          "thread that lays out and paints after every update): on a machine this loaded each of those processes "
          "waits for a CPU, the more so the busier it is. Repeated runs of the 20-vehicle case on this shared "
          "machine varied by a factor of two or more.", "",
          "| vehicles | records published | rendered | p50 | p99 | max | Zenoh + overlay (p50 / p99) | "
          "WebSocket to the page's script | in the page | overlay process CPU |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in ov["rows"]:
        if "p50_ms" in r:
            hops = " | ".join(f"{r[f'{h}_p50_ms']:.1f} / {r[f'{h}_p99_ms']:.1f} ms" for h in ("overlay", "websocket", "page"))
            L.append(f"| {r['vehicles']} | {r['published']} | {r['rendered']} | **{r['p50_ms']:.1f} ms** | "
                     f"**{r['p99_ms']:.1f} ms** | {r['max_ms']:.1f} ms | {hops} | "
                     f"{100 * r['overlay_cpu_fraction']:.0f} % of a core |")
        else:
            L.append(f"| {r['vehicles']} | {r['published']} | 0 | — | — | — | — | — | — | — |")
    return L + [""]
