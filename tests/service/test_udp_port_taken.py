"""A second ``powersvc run`` on a UDP port already bound fails with one line (exit code 2) instead of
sharing the port silently (pymavlink binds udpin with SO_REUSEADDR)."""
from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from powersvc.adapters.live import LinkInUseError, LiveSource
from support.network import wait_for

PROFILE = "generic-1500"


def _bound(port: int) -> bool:
    """Whether some socket holds 127.0.0.1:port (a bind without SO_REUSEADDR fails then)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def test_second_run_on_a_taken_port_is_one_line_exit_2(free_udp_port, tmp_path):
    argv = [sys.executable, "-m", "powersvc", "run", "--mavlink", f"udpin:127.0.0.1:{free_udp_port}",
            "--profile", PROFILE, "--no-zenoh", "--no-mavlink-out"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(tmp_path / "first.err", "w") as first_err:
        first = subprocess.Popen(argv + ["--duration", "60"], stdout=subprocess.DEVNULL, stderr=first_err, env=env)
    try:
        assert wait_for(lambda: _bound(free_udp_port) or first.poll() is not None, 30.0)
        assert first.poll() is None, (tmp_path / "first.err").read_text()
        r = subprocess.run(argv + ["--duration", "5"], capture_output=True, text=True, timeout=60, env=env)
        assert r.returncode == 2
        err = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert "Traceback" not in r.stderr and len(err) == 1, r.stderr
        assert "already in use" in err[0] and str(free_udp_port) in err[0]
        assert first.poll() is None  # the first instance runs on
    finally:
        first.terminate()
        try:
            first.wait(10)
        except subprocess.TimeoutExpired:
            first.kill()
            first.wait(5)


def test_port_shared_with_reuseaddr_is_refused_both_ways(free_udp_port):
    # Another program holding the port with SO_REUSEADDR (as pymavlink, MAVProxy do): refused.
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    other.bind(("127.0.0.1", free_udp_port))
    try:
        with pytest.raises(LinkInUseError, match="already in use"):
            LiveSource(f"udpin:127.0.0.1:{free_udp_port}")
    finally:
        other.close()
    # Ours bound first: a later socket asking for SO_REUSEADDR cannot share the port with it.
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}")
    late = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    late.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        with pytest.raises(OSError):
            late.bind(("127.0.0.1", free_udp_port))
    finally:
        late.close()
        src.close()
    src2 = LiveSource(f"udpin:127.0.0.1:{free_udp_port}")  # closed: free again at once (UDP has no TIME_WAIT)
    src2.close()
