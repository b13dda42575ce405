"""The start-up warning of a Zenoh session reachable beyond loopback without TLS / access control.

Sessions that would bind beyond loopback are never opened here (zenoh.open is replaced): the warning is
decided from the configuration before the session opens. Loopback sessions are opened for real.
"""
from __future__ import annotations

import logging
import socket
from pathlib import Path

import pytest
import zenoh

from powersvc.adapters import zenoh_out as zo
from powersvc.config import ServiceConfig, ZenohOptions
from support import network

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
LOGGER = "powersvc.adapters.zenoh_out"


class _FakeSession:
    def close(self) -> None:
        pass


@pytest.fixture
def fresh(monkeypatch, caplog):
    """No warning given yet in this process; WARNING records of the module captured."""
    monkeypatch.setattr(zo, "_warned", set())
    caplog.set_level(logging.WARNING, logger=LOGGER)
    return caplog


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]


def _open_without_binding(monkeypatch, opts: ZenohOptions) -> None:
    monkeypatch.setattr(zo.zenoh, "open", lambda conf: _FakeSession())
    zo.open_session(opts).close()


def test_loopback_only_session_gives_no_warning(fresh):
    ep = f"tcp/127.0.0.1:{network.free_port(socket.SOCK_STREAM)}"
    out = zo.ZenohOutput(ZenohOptions(mode="peer", listen=(ep,), multicast_scouting=False))
    try:
        assert _warnings(fresh) == []
    finally:
        out.close()


def test_service_on_loopback_gives_no_warning(fresh):
    from powersvc.service import Service

    ep = f"tcp/127.0.0.1:{network.free_port(socket.SOCK_STREAM)}"
    udp = network.free_port(socket.SOCK_DGRAM)
    svc = Service(ServiceConfig(mavlink=f"udpin:127.0.0.1:{udp}", profile="generic-1500", mavlink_out=False,
                                zenoh=ZenohOptions(listen=(ep,), multicast_scouting=False)))
    try:
        assert _warnings(fresh) == []
    finally:
        svc.close()


def test_all_interfaces_without_tls_warns_once_in_one_line(fresh, monkeypatch):
    opts = ZenohOptions(mode="peer", listen=("tcp/0.0.0.0:7447",), multicast_scouting=False)
    _open_without_binding(monkeypatch, opts)
    _open_without_binding(monkeypatch, opts)               # a second session with the same finding: no repeat
    (line,) = _warnings(fresh)
    assert "\n" not in line
    assert "tcp/0.0.0.0:7447 without TLS" in line
    assert "no access control" in line and "powersvc/**" in line and "deploy/README.md" in line


def test_zenoh_default_peer_listens_on_every_interface(fresh, monkeypatch):
    """No listen endpoint given: zenoh 1.x's peer default is tcp/[::]:0, and multicast scouting is on."""
    _open_without_binding(monkeypatch, ZenohOptions())
    (line,) = _warnings(fresh)
    assert "tcp/[::]:0 without TLS" in line and "multicast scouting" in line


def test_json5_config_file_is_what_counts_and_flags_override_it(fresh, monkeypatch, tmp_path):
    f = tmp_path / "wide.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/0.0.0.0:7447"] },'
                 ' scouting: { multicast: { enabled: false } } }')
    _open_without_binding(monkeypatch, ZenohOptions(config_file=str(f)))
    assert len(_warnings(fresh)) == 1 and "tcp/0.0.0.0:7447" in _warnings(fresh)[0]
    fresh.clear()
    monkeypatch.setattr(zo, "_warned", set())
    _open_without_binding(monkeypatch, ZenohOptions(config_file=str(f), listen=("tcp/127.0.0.1:7447",)))
    assert _warnings(fresh) == []


@pytest.mark.parametrize("name, exposed", [
    ("router-tls-acl.json5", False),   # mTLS + access control
    ("client-tls.json5", False),       # a client of that router over TLS
    ("peer-loopback.json5", False),
    ("router-fleet.json5", True),      # tcp/0.0.0.0:7447, no TLS, no access control
])
def test_deploy_configs(name, exposed):
    conf = zenoh.Config.from_file(str(DEPLOY / name))
    assert bool(zo.exposure(conf)) is exposed


def test_access_control_and_tls_each_cover_their_part():
    def conf(**json5) -> zenoh.Config:
        c = zenoh.Config()
        for k, v in json5.items():
            c.insert_json5(k.replace("__", "/"), v)
        return c

    base = dict(scouting__multicast__enabled="false")
    # TLS without client certificates or access control: anyone may connect and publish.
    r = zo.exposure(conf(listen__endpoints='["tls/0.0.0.0:7448"]', **base))
    assert any("mTLS" in x for x in r) and any("access control" in x for x in r)
    # Access control without TLS: still in clear text on the network.
    r = zo.exposure(conf(listen__endpoints='["tcp/0.0.0.0:7447"]', access_control__enabled="true", **base))
    assert r == ["listens on tcp/0.0.0.0:7447 without TLS"]
    # A client of a router over plain TCP beyond loopback.
    r = zo.exposure(conf(mode='"client"', connect__endpoints='["tcp/192.0.2.1:7447"]', **base))
    assert r == ["connects to tcp/192.0.2.1:7447 without TLS"]
    # IPv6 loopback and a Unix socket stay on this machine.
    assert zo.exposure(conf(listen__endpoints='["tcp/[::1]:7447", "unixsock-stream//tmp/z.sock"]', **base)) == []
