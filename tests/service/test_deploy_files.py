"""deploy/: the production service config loads and is the protected setup; the systemd unit keeps state and
does not restart-loop on a configuration error such as a missing serial device."""
from __future__ import annotations

import configparser
from pathlib import Path

from powersvc.adapters import zenoh_out as zo
from powersvc.config import build_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
ETC = "/etc/powersvc/"


def _unit() -> configparser.ConfigParser:
    # systemd allows repeated keys (DeviceAllow=): keep the parser from refusing them
    p = configparser.ConfigParser(strict=False, interpolation=None)
    p.optionxform = str
    p.read(DEPLOY / "powersvc.service")
    return p


def test_production_config_is_signed_and_its_zenoh_session_is_protected(tmp_path):
    """deploy/powersvc.toml with its /etc/powersvc files in a temporary directory: it validates, sets a signing
    key, and its Zenoh session (client-tls.json5 plus the file's connect) gives no exposure warning."""
    (tmp_path / "mavlink.key").write_text("ab" * 32 + "\n")
    (tmp_path / "client-tls.json5").write_text((DEPLOY / "zenoh" / "client-tls.json5").read_text())
    toml = tmp_path / "powersvc.toml"
    toml.write_text((DEPLOY / "powersvc.toml").read_text().replace(ETC, f"{tmp_path}/"))
    cfg = build_config({}, file=toml)
    assert Path(cfg.signing_key_file) == tmp_path / "mavlink.key"
    assert cfg.mavlink.startswith("/dev/") and cfg.zenoh.mode is None
    assert zo.exposure(zo.zenoh_config(cfg.zenoh)) == []
    assert cfg.zenoh.connect and all(e.startswith("tls/") for e in cfg.zenoh.connect)


def test_unit_keeps_state_and_does_not_restart_on_exit_2():
    u = _unit()
    svc = u["Service"]
    assert svc["StateDirectory"] == "powersvc"
    # exit 2 = bad configuration, e.g. a missing serial device (tests/service/test_serial_link.py): no restart
    assert svc["Restart"] == "on-failure" and svc["RestartPreventExitStatus"] == "2"
    # a crash loop is bounded: StartLimitBurst starts within StartLimitIntervalSec, RestartSec apart
    burst, interval_s, restart_s = int(u["Unit"]["StartLimitBurst"]), float(u["Unit"]["StartLimitIntervalSec"]), \
        float(svc["RestartSec"])
    assert burst * restart_s < interval_s
