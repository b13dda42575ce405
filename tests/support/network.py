"""Helpers shared by the loopback network tests (ports chosen at run time, polling, async streams)."""
from __future__ import annotations

import asyncio
import socket
import time


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that was free a moment ago (bind to 0, read, release)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout_s: float, step_s: float = 0.05) -> bool:
    """Poll ``cond()`` until true or ``timeout_s``; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


async def first(agen, cond, timeout_s: float):
    """The first item of an async stream satisfying ``cond`` (asyncio.TimeoutError after ``timeout_s``)."""
    async def run():
        async for v in agen:
            if cond(v):
                return v
    return await asyncio.wait_for(run(), timeout_s)


def tcp_listener(port: int) -> socket.socket:
    """A loopback TCP server socket (the vehicle side of a tcp: link), accept() times out after 5 s."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen(2)
    srv.settimeout(5.0)
    return srv
