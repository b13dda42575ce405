"""The overlay's end-to-end setting: simulator -> ``powersvc run`` -> ``powersvc overlay`` -> headless Chromium.

Every process on loopback with ports chosen at run time, Zenoh with multicast scouting off and explicit
endpoints; :meth:`Stack.close` stops each process it started. The browser is Debian's ``chromium``
(``/usr/bin/chromium``) driven by Playwright: ``powersvc.overlay.headless``. Used by tests/overlay and
scripts/overlay_screenshots.py.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from support import network
from support.processes import stop_process

__all__ = ["REPO", "Stack", "start_stack", "tiny_pack_profile"]

REPO = Path(__file__).resolve().parents[2]


@dataclass
class Stack:
    url: str
    endpoint: str
    log_dir: Path
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-1500:]}"
                         for p in sorted(self.log_dir.glob("*.err")))

    def stop(self, name: str) -> int | None:
        proc = self.procs.get(name)
        return None if proc is None else stop_process(proc)

    def close(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)


def _spawn(stack: Stack, name: str, argv: list[str]) -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    err = open(stack.log_dir / f"{name}.err", "w")
    stack.procs[name] = subprocess.Popen([sys.executable, *argv], cwd=REPO, stdout=subprocess.DEVNULL, stderr=err,
                                         env=env)
    err.close()


def tiny_pack_profile(tmp: Path, capacity_ah: float = 0.6) -> Path:
    """generic-1500 with a pack of ``capacity_ah`` (a TOML both the simulator and the service are given)."""
    text = (REPO / "powersvc/core/profiles/generic-1500.toml").read_text(encoding="utf-8")
    text = text.replace('name = "generic-1500"', 'name = "tiny-pack"').replace(
        "capacity_ah = 4.0", f"capacity_ah = {capacity_ah}")
    out = tmp / "tiny-pack.toml"
    out.write_text(text, encoding="utf-8")
    return out


def start_stack(tmp: Path, scenario: Path, *, profile: str = "generic-1500", speedup: float = 5.0,
                rate_hz: float = 4.0) -> Stack:
    """Service and overlay first (so nothing is missed), then the simulator flying ``scenario``."""
    udp = network.free_port(socket.SOCK_DGRAM)
    ztcp, http = network.free_port(), network.free_port()
    endpoint = f"tcp/127.0.0.1:{ztcp}"
    stack = Stack(url=f"http://127.0.0.1:{http}/", endpoint=endpoint, log_dir=tmp)
    try:
        _spawn(stack, "service", ["-m", "powersvc", "run", "--mavlink", f"udpin:127.0.0.1:{udp}", "--profile", profile,
                                  "--rate", str(rate_hz), "-l", endpoint, "--no-multicast-scouting", "--no-state"])
        _spawn(stack, "overlay", ["-m", "powersvc", "overlay", "--port", str(http), "-e", endpoint,
                                  "-l", "tcp/127.0.0.1:0", "--no-multicast-scouting"])
        _spawn(stack, "sim", ["-m", "sim.cli", "--profile", profile, "--scenario", str(scenario), "--speedup",
                              str(speedup), "--out", f"udpout:127.0.0.1:{udp}"])
    except BaseException:
        stack.close()
        raise
    return stack
