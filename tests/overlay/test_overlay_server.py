"""The overlay's web server without a browser: the page and its assets come from powersvc itself (no CDN),
the WebSocket pushes a snapshot and then updates, and a busy port is one line with exit code 2."""
from __future__ import annotations

import asyncio
import json
import re
import socket
import subprocess
import sys

import aiohttp

from powersvc.overlay.fleet import Fleet
from powersvc.overlay.server import STATIC_DIR, OverlayServer
from support.overlay_stack import REPO

PREDICTION = {
    "schema": "powersvc/prediction/v1", "t_s": 42.0, "vehicle": "7", "converged": True, "stale": False,
    "soc": 0.5, "soc_sigma": 0.02, "energy_remaining_wh": 20.0,
    "power_w": {"measured": 150.0, "model": 148.0, "rotors": [37.0, 37.0, 37.0, 37.0]},
    "time_remaining_s": {k: {"p05": 400.0, "p50": 450.0, "p95": 500.0} for k in
                         ("hover", "current", "recent", "mission", "return")},
    "return": {"margin_s": 300.0, "margin_wh": 10.0}, "mission": {"end_s": None, "energy_left_wh": None},
    "reasons": {}, "flags": [],
}


async def _exercise(server: OverlayServer, fleet: Fleet) -> dict:
    out = {}
    async with aiohttp.ClientSession() as http:
        async with http.get(server.url) as r:
            out["index"] = await r.text()
        for src in re.findall(r'(?:src|href)="(/static/[^"]+)"', out["index"]):
            async with http.get(server.url.rstrip("/") + src) as r:
                out.setdefault("assets", {})[src] = r.status
        async with http.ws_connect(server.url + "ws") as ws:
            out["snapshot"] = json.loads((await ws.receive(timeout=5)).data)
            server.notify(fleet.ingest("powersvc/7/prediction", None, dict(PREDICTION)))
            while True:
                msg = json.loads((await ws.receive(timeout=5)).data)
                if msg["type"] == "update" and msg["vehicles"]:
                    out["update"] = msg
                    break
        async with http.get(server.url + "api/fleet") as r:
            out["api"] = await r.json()
    return out


def test_page_assets_snapshot_and_update():
    fleet = Fleet()
    server = OverlayServer(fleet, "127.0.0.1", 0)
    server.start()
    try:
        got = asyncio.run(_exercise(server, fleet))
    finally:
        server.close()
    page = got["index"]
    assert "<template id=\"card-template\">" in page
    assert not re.search(r'(?:src|href)="(?:https?:)?//', page), "every asset must come from powersvc itself"
    assert got["assets"] and all(code == 200 for code in got["assets"].values()), got["assets"]
    assert "/static/vendor/uPlot.iife.min.js" in got["assets"]
    assert (STATIC_DIR / "vendor" / "uPlot.LICENSE").read_text().startswith("The MIT License")
    assert got["snapshot"] == {"type": "snapshot", "vehicles": [], "history": {}}
    upd = got["update"]
    assert upd["order"] == ["7"] and upd["vehicles"][0]["headline"]["band"]["p50"] == 450.0
    assert upd["points"]["7"][0]["t_s"] == 42.0
    assert got["api"]["vehicles"][0]["vehicle"] == "7"


def test_busy_port_is_one_line_and_exit_2():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        proc = subprocess.run([sys.executable, "-m", "powersvc", "overlay", "--port", str(port), "--duration", "1",
                               "-l", "tcp/127.0.0.1:0", "--no-multicast-scouting"],
                              cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and f"127.0.0.1:{port}" in lines[0], proc.stderr


def test_demo_prints_the_page_and_survives_a_busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        proc = subprocess.run([sys.executable, "-m", "powersvc", "demo", "--duration", "3", "--overlay-port", str(port)],
                              cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = re.search(r"^demo: the overlay page: http://127\.0\.0\.1:(\d+)/$", proc.stdout, re.M)
    assert m and int(m.group(1)) not in (0, port), proc.stdout[-2000:]
