"""Service configuration: precedence flags > file > defaults, validation with clear errors."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from powersvc.config import (DEFAULT_MAVLINK_URL, DEFAULT_RATE_HZ, ConfigError, ServiceConfig, ZenohOptions,
                             build_config, read_toml)


def write(tmp_path, text: str, name: str = "svc.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_defaults():
    c = build_config()
    assert c.mavlink == DEFAULT_MAVLINK_URL == "udpin:0.0.0.0:14580"
    assert c.rate_hz == DEFAULT_RATE_HZ and c.period_s == pytest.approx(1.0 / DEFAULT_RATE_HZ)
    assert c.profile is None and c.plan is None
    assert c.zenoh == ZenohOptions()
    assert c.origin["rate_hz"] == "default"


def test_precedence_flags_over_file_over_defaults(tmp_path):
    f = write(tmp_path, """
mavlink = "serial:/dev/ttyAMA0:921600"
profile = "f450"
rate_hz = 5
[zenoh]
mode = "client"
connect = ["tcp/192.0.2.1:7447", "tcp/192.0.2.2:7447"]
multicast_scouting = false
""")
    c = build_config({"rate_hz": 1.0, "zenoh": {"connect": ["tcp/127.0.0.1:7447"], "mode": None}}, file=f)
    assert c.mavlink == "serial:/dev/ttyAMA0:921600" and c.origin["mavlink"] == "file"
    assert c.profile == "f450"
    assert c.rate_hz == 1.0 and c.origin["rate_hz"] == "flag"
    # a repeatable flag replaces the file's list; an absent flag (None) keeps the file's value
    assert c.zenoh.connect == ("tcp/127.0.0.1:7447",)
    assert c.zenoh.mode == "client" and c.origin["zenoh.mode"] == "file"
    assert c.zenoh.multicast_scouting is False
    assert c.stale_after_s == ServiceConfig().stale_after_s and c.origin["stale_after_s"] == "default"
    # an empty list from argparse (flag not given) does not wipe the file's endpoints
    c2 = build_config({"zenoh": {"connect": []}}, file=f)
    assert len(c2.zenoh.connect) == 2


def test_relative_paths_resolve_against_the_file(tmp_path):
    sub = tmp_path / "etc"
    sub.mkdir()
    (sub / "m.plan").write_text("{}")
    (sub / "z.json5").write_text("{}")
    f = write(sub, 'plan = "m.plan"\nprofile = "profiles/x.toml"\n[zenoh]\nconfig = "z.json5"\n')
    c = build_config(file=f)
    assert c.plan == str(sub / "m.plan")
    assert c.zenoh.config_file == str(sub / "z.json5")
    assert c.profile == str(sub / "profiles/x.toml")
    assert read_toml(f)["plan"] == str(sub / "m.plan")


@pytest.mark.parametrize("text, match", [
    ("rate_hz = 0", "rate_hz must be in"),
    ("rate_hz = -2.0", "rate_hz must be in"),
    ("rate_hz = nan", "rate_hz must be in"),
    ("rate_hz = 500", "rate_hz must be in"),
    ('rate_hz = "fast"', "rate_hz must be int or float"),
    ("rate_hz = true", "rate_hz must be"),
    ("stale_after_s = 0", "stale_after_s must be > 0"),
    ("source_system = 0", "source_system must be a MAVLink system id"),
    ("source_system = 256", "source_system must be a MAVLink system id"),
    ('mavlink = "  "', "mavlink URL is empty"),
    ("rate = 3", "unknown key 'rate'.*did you mean 'rate_hz'"),
    ('log_level = "loud"', "log_level must be one of"),
    ('plan = "missing.plan"', "plan file not found"),
    ('mavlink_out = "yes"', "mavlink_out must be bool"),
    ('[zenoh]\nmode = "server"', "zenoh.mode must be one of peer, client, router"),
    ('[zenoh]\nconnect = ["127.0.0.1:7447"]', "must look like tcp/127.0.0.1:7447"),
    ('[zenoh]\nlisten = ["tcpx/127.0.0.1:7447"]', "unknown protocol 'tcpx'"),
    ('[zenoh]\nlisten = ["tcp/"]', "has no address"),
    ('[zenoh]\nconnect = 7447', "must be a list of endpoints"),
    ('[zenoh]\nmodes = "peer"', "unknown key 'zenoh.modes'.*did you mean 'mode'"),
    ('[zenoh]\nconfig = "other.toml"', "goes to --service-config"),
    ('[zenoh]\nconfig = "nope.json5"', "zenoh config file not found"),
    ('[zenoh]\nmulticast_scouting = 0', "multicast_scouting must be bool"),
    ("zenoh = 3", "'zenoh' must be a table"),
    ("rate_hz = = 2", "invalid TOML"),
])
def test_bad_file_values_name_the_key_and_the_file(tmp_path, text, match):
    f = write(tmp_path, text + "\n")
    with pytest.raises(ConfigError, match=match) as ei:
        build_config(file=f)
    assert str(f) in str(ei.value)


def test_bad_flags_name_the_command_line():
    with pytest.raises(ConfigError, match="command line: rate_hz must be in"):
        build_config({"rate_hz": 0.0})
    with pytest.raises(ConfigError, match="command line: unknown key 'bogus'"):
        build_config({"bogus": 1})
    with pytest.raises(ConfigError, match="zenoh.mode must be one of"):
        build_config({"zenoh": {"mode": "broker"}})


def test_missing_and_garbage_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        build_config(file=tmp_path / "absent.toml")
    g = tmp_path / "garbage.toml"
    g.write_bytes(b"\xff\xfe\x00garbage\x80")
    with pytest.raises(ConfigError, match="garbage.toml"):
        build_config(file=g)


def test_to_toml_dict_round_trip(tmp_path):
    import tomllib

    c = build_config({"profile": "f450", "rate_hz": 4.0,
                      "zenoh": {"mode": "client", "connect": ["tcp/127.0.0.1:7447"], "multicast_scouting": False}})
    d = c.to_toml_dict()
    # write it back as TOML by hand (no writer in the stdlib) and re-read it
    lines = []
    for k, v in d.items():
        if k != "zenoh":
            lines.append(f"{k} = {v!r}".replace("'", '"').replace("True", "true").replace("False", "false"))
    lines.append("[zenoh]")
    for k, v in d["zenoh"].items():
        lines.append(f"{k} = {v!r}".replace("'", '"').replace("True", "true").replace("False", "false"))
    f = write(tmp_path, "\n".join(lines) + "\n")
    assert tomllib.loads(f.read_text())["zenoh"]["mode"] == "client"
    c2 = build_config(file=f)
    assert c2 == c


def test_vehicle_and_trust_keys_from_file_and_flags(tmp_path):
    key = tmp_path / "mav.key"
    key.write_bytes(bytes(32))
    f = write(tmp_path, 'max_vehicles = 3\nevict_after_s = 30\nallow_sysids = [1, 7]\n'
                        'signing_key_file = "mav.key"\nstate_dir = "state"\n')
    c = build_config({"max_vehicles": 5}, file=f)
    assert c.max_vehicles == 5 and c.evict_after_s == 30.0 and c.allow_sysids == (1, 7)
    # relative paths in the file are the file's directory's
    assert Path(c.signing_key_file) == key.resolve() and Path(c.state_dir) == (tmp_path / "state").resolve()


@pytest.mark.parametrize("flags, msg", [
    ({"max_vehicles": 0}, "max_vehicles"),
    ({"max_vehicles": 256}, "max_vehicles"),
    ({"evict_after_s": 1.0}, "evict_after_s"),          # not beyond the 2 s stale flag
    ({"evict_after_s": math.inf}, "evict_after_s"),
    ({"allow_sysids": [0]}, "allow_sysids"),
    ({"allow_sysids": [True]}, "allow_sysids"),
    ({"signing_key_file": "/nonexistent/key"}, "signing key"),
])
def test_vehicle_and_trust_keys_rejected(flags, msg):
    with pytest.raises(ConfigError, match=msg):
        build_config(flags)


def test_state_dir_defaults_to_systemd_state_directory(monkeypatch):
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/powersvc:/var/lib/other")
    assert build_config({}).state_dir == "/var/lib/powersvc"
    assert build_config({"state_dir": ""}).state_dir is None  # --no-state
    monkeypatch.delenv("STATE_DIRECTORY")
    assert build_config({}).state_dir is None
