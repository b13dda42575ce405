"""Shared test fixtures (keep minimal; others may add)."""
from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

pytest.register_assert_rewrite("support")  # the shared helpers' asserts report like the tests' own

from support import network  # noqa: E402

_REPO = Path(__file__).resolve().parents[1]
# The repository sits next to shared/ (here and in CI): ../shared/flightdata. Elsewhere, point
# POWERSVC_FLIGHTDATA at a copy.
_FLIGHTDATA_DIRS = [_REPO.parent / "shared" / "flightdata"]


def _flightdata(name: str) -> Path:
    env = os.environ.get("POWERSVC_FLIGHTDATA")
    for d in ([Path(env)] if env else []) + _FLIGHTDATA_DIRS:
        p = d / name
        if p.is_file():
            return p
    pytest.skip(f"flight log {name} not available")


@pytest.fixture(scope="session")
def ulog_path() -> Path:
    """Real PX4 ULog (read-only; never copy into the repo)."""
    return _flightdata("px4_quadrotor_local.ulg")


@pytest.fixture(scope="session")
def dataflash_path() -> Path:
    """Real ArduCopter DataFlash log (read-only; never copy into the repo)."""
    return _flightdata("arducopter_ms5611_spi.bin")


@pytest.fixture
def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    return network.free_port(socket.SOCK_DGRAM)


@pytest.fixture
def free_tcp_port() -> int:
    return network.free_port(socket.SOCK_STREAM)
