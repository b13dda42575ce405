"""Zenoh output on loopback: one listening peer, one connecting peer, multicast scouting off.

Checks the documented contract (docs/schema.md): keys, encoding naming the schema, the record
validating against the schema extracted from the document, the cached last sample for a late
joiner, the queryables and the liveliness token.
"""
from __future__ import annotations

import json
import math
import socket
import threading
import time
from pathlib import Path

import pytest

import zenoh  # noqa: E402  (a declared dependency: missing must fail, not skip)

from powersvc.adapters import zenoh_out as zo  # noqa: E402
from powersvc.config import ZenohOptions  # noqa: E402
from powersvc.core.profile import load_profile  # noqa: E402
from powersvc.prediction.record import PREDICTION_SCHEMA, Band, Prediction  # noqa: E402
from support import network
from support.schema import schemas_from_markdown, validate_json

DOCS = Path(__file__).resolve().parents[2] / "docs" / "schema.md"
#: Upper bound for an event to arrive on loopback; only a deadline for waiting, not an assertion on time.
WAIT_S = 10.0


def free_tcp_port() -> int:
    return network.free_port(socket.SOCK_STREAM)


def wait_for(cond, timeout_s: float = WAIT_S, step_s: float = 0.02) -> bool:
    return network.wait_for(cond, timeout_s, step_s)


def engine_records(vehicle: str = "7"):
    """(power, state) dicts (``as_dict``: what the service publishes) from a real VehicleEngine fed a steady
    hover (not hand-made dicts)."""
    from powersvc.engine import VehicleEngine
    from powersvc.samples import TelemetrySample

    eng = VehicleEngine(load_profile("generic-1500"), vehicle=vehicle)
    for i in range(30):
        eng.update(TelemetrySample(t_s=0.1 * i, vehicle=vehicle, voltage_v=16.2, current_a=12.0, vel_ned_m_s=(0, 0, 0),
                                   q_wxyz=(1.0, 0.0, 0.0, 0.0), armed=True, in_air=True))
    return eng.power().as_dict(), eng.state().as_dict()


def make_prediction(t_s: float = 12.5, vehicle: str = "1", **kw) -> Prediction:
    args = dict(
        t_s=t_s, vehicle=vehicle, converged=True, soc=0.8, soc_sigma=0.02, energy_remaining_wh=40.0,
        power_measured_w=180.0, power_model_w=175.0, rotor_power_w=(44.0, 43.5, 44.2, 43.3),
        time_remaining_s={"hover": Band(700.0, 760.0, 810.0), "current": Band(650.0, 700.0, 760.0)},
        reasons={"mission": "no mission", "return": "no home"},
    )
    args.update(kw)
    return Prediction(**args)


@pytest.fixture(scope="module")
def schemas():
    s = schemas_from_markdown(DOCS.read_text(encoding="utf-8"))
    assert {"powersvc/prediction/v1", "powersvc/power/v1", "powersvc/state/v1", "powersvc/profile/v1"} <= set(s)
    return s


@pytest.fixture()
def sessions():
    """(listening peer, connecting peer) on tcp/127.0.0.1:<free port>, scouting off; closed after."""
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    a = zo.open_session(ZenohOptions(mode="peer", listen=(ep,), multicast_scouting=False))
    b = zo.open_session(ZenohOptions(mode="peer", connect=(ep,), multicast_scouting=False))
    try:
        yield a, b, ep
    finally:
        for s in (b, a):
            s.close()


# ---------------------------------------------------------------------------------------------
def test_validator_rejects_what_it_should(schemas):
    sch = schemas["powersvc/prediction/v1"]
    good = make_prediction().to_json()
    assert validate_json(good, sch) == []
    bad = json.loads(json.dumps(good))
    bad["time_remaining_s"]["hover"]["p50"] = "760"
    del bad["flags"]
    bad["schema"] = "powersvc/prediction/v0"
    errs = validate_json(bad, sch)
    assert any("hover.p50" in e for e in errs)
    assert any("'flags'" in e for e in errs)
    assert any("schema" in e for e in errs)
    # a boolean is not a number, NaN is not JSON
    assert validate_json(True, {"type": "number"})
    assert validate_json(math.nan, {"type": ["number", "null"]})


def test_unknown_values_are_null_not_zero(schemas):
    p = make_prediction(soc=math.nan, energy_remaining_wh=math.inf, power_measured_w=math.nan)
    rec = p.to_json()
    assert rec["soc"] is None and rec["energy_remaining_wh"] is None and rec["power_w"]["measured"] is None
    assert rec["time_remaining_s"]["mission"] == {"p05": None, "p50": None, "p95": None}
    assert validate_json(rec, schemas[PREDICTION_SCHEMA]) == []
    # the power/state envelope maps NaN (and numpy NaN) to null too
    import numpy as np

    env = zo.envelope("powersvc/power/v1", "3", {"t_s": 1.0, "measured_w": np.float64("nan"), "model_w": 3.0,
                                                 "rotors": [{"index": 0, "model_w": np.float64("nan")}]})
    assert env["measured_w"] is None and env["rotors"][0]["model_w"] is None and env["vehicle"] == "3"
    assert validate_json(env, schemas["powersvc/power/v1"]) == []
    with pytest.raises(ValueError):
        zo.dumps({"x": math.nan})


@pytest.mark.parametrize("bad", ["", "a/b", "*", "1?x", "@adv", " 1"])
def test_vehicle_ids_that_would_change_the_key_are_refused(bad):
    with pytest.raises(ValueError):
        zo.key(bad, "prediction")


def test_schema_of_encoding():
    assert zo.schema_of_encoding("application/json;powersvc/prediction/v1") == "powersvc/prediction/v1"
    assert zo.schema_of_encoding("application/json") is None
    assert str(zo.json_encoding("powersvc/state/v1")) == "application/json;powersvc/state/v1"


def test_publish_subscribe_encoding_and_schema(sessions, schemas):
    a, b, _ = sessions
    got: list[zo.Received] = []
    sub = zo.subscribe(b, "powersvc/**", got.append)
    pub = zo.VehiclePublisher(a, "7", profile=load_profile("generic-1500"))
    try:
        # publish until the connecting peer sees it (the route may need a moment to establish)
        assert wait_for(lambda: (pub.publish(make_prediction(vehicle="7")), any(
            r.key == "powersvc/7/prediction" for r in got))[1])
        power, state = engine_records("7")
        pub.publish_power(power)
        pub.publish_state(state)
        assert wait_for(lambda: {r.key for r in got} >= {"powersvc/7/power", "powersvc/7/state"})
    finally:
        pub.close()
        sub.undeclare()
    by_key = {r.key: r for r in got}
    pred = by_key["powersvc/7/prediction"]
    assert pred.encoding == "application/json;powersvc/prediction/v1"
    assert pred.record["schema"] == pred.schema == PREDICTION_SCHEMA
    assert validate_json(pred.record, schemas[PREDICTION_SCHEMA]) == []
    assert pred.record["time_remaining_s"]["hover"]["p50"] == 760.0
    assert len(by_key["powersvc/7/power"].record["rotors"]) == 4
    assert by_key["powersvc/7/power"].record["measured_w"] == pytest.approx(16.2 * 12.0)
    for topic in ("power", "state"):
        r = by_key[f"powersvc/7/{topic}"]
        assert r.schema == f"powersvc/{topic}/v1" == r.record["schema"]
        assert validate_json(r.record, schemas[f"powersvc/{topic}/v1"]) == [], topic
    # no internal @adv keys leak into powersvc/**
    assert all("@" not in r.key for r in got)


def test_late_joiner_gets_cached_last_sample(sessions):
    a, b, _ = sessions
    pub = zo.VehiclePublisher(a, "1")
    try:
        for i in range(5):
            pub.publish(make_prediction(t_s=float(i)))
        got: list[zo.Received] = []
        sub = zo.subscribe(b, "powersvc/1/prediction", got.append)
        try:
            assert wait_for(lambda: len(got) >= 1), "late joiner received nothing"
            # the cache holds one sample: the late joiner sees the last one, not the first
            assert got[0].record["t_s"] == 4.0
            assert all(r.record["t_s"] == 4.0 for r in got)
        finally:
            sub.undeclare()
        # a plain (non-advanced) late subscriber gets nothing from history: what the docs say
        plain: list = []
        psub = zo.subscribe(b, "powersvc/1/prediction", plain.append, history=False)
        time.sleep(0.3)
        assert plain == []
        psub.undeclare()
    finally:
        pub.close()


def test_queryables_profile_and_latest_state(sessions, schemas):
    a, b, _ = sessions
    prof = load_profile("generic-1500")
    pub = zo.VehiclePublisher(a, "2", profile=prof)
    try:
        # before any state: an error reply, not an empty or zero record
        assert wait_for(lambda: zo.alive_vehicles(b, timeout_s=1.0) == ["2"])
        assert zo.query(b, "powersvc/2/state", timeout_s=2.0) == []
        replies = zo.query(b, "powersvc/2/profile", timeout_s=2.0)
        assert len(replies) == 1
        rec = replies[0].record
        assert replies[0].schema == "powersvc/profile/v1"
        assert validate_json(rec, schemas["powersvc/profile/v1"]) == []
        assert rec["profile"]["name"] == prof.name
        assert rec["derived"]["n_rotors"] == prof.n_rotors
        assert rec["profile"]["airframe"]["mass_kg"] == pytest.approx(prof.airframe.mass_kg)
        assert rec["derived"]["battery.usable_energy_wh"] == pytest.approx(prof.battery.usable_energy_wh)
        for k in (1, 2):
            pub.publish_state({"t_s": float(k), "battery": {"initialized": True, "converged": False,
                                                            "soc": 0.9 - 0.1 * k}})
        states = zo.query(b, "powersvc/2/state", timeout_s=2.0)
        assert [s.record["t_s"] for s in states] == [2.0]
        assert states[0].record["battery"]["soc"] == pytest.approx(0.7)
        assert validate_json(states[0].record, schemas["powersvc/state/v1"]) == []
        assert states[0].schema == "powersvc/state/v1"
    finally:
        pub.close()


def test_liveliness_token_appears_and_disappears(sessions):
    a, b, _ = sessions
    events: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on(k, alive):
        with lock:
            events.append((k, alive))

    ls = zo.watch_liveliness(b, "powersvc/*/alive", on)
    try:
        pub = zo.VehiclePublisher(a, "5")
        assert wait_for(lambda: ("powersvc/5/alive", True) in events)
        assert zo.alive_vehicles(b) == ["5"]
        pub.close()
        assert wait_for(lambda: ("powersvc/5/alive", False) in events)
        assert zo.alive_vehicles(b) == []
        pub.close()  # idempotent
        pub.publish(make_prediction())  # after close: a no-op, not a crash
    finally:
        ls.undeclare()


def test_zenoh_output_owns_session_and_vehicles():
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = zo.ZenohOutput(ZenohOptions(listen=(ep,), multicast_scouting=False),
                         profile_for=lambda v: load_profile("f450"))
    watcher = zo.open_session(ZenohOptions(connect=(ep,), multicast_scouting=False))
    try:
        p1 = out.for_vehicle("1")
        assert out.for_vehicle("1") is p1
        out.for_vehicle("2")
        assert wait_for(lambda: zo.alive_vehicles(watcher, timeout_s=1.0) == ["1", "2"])
        prof = zo.query(watcher, "powersvc/2/profile")
        assert prof[0].record["profile"]["name"] == load_profile("f450").name
        out.close()
        assert out.session.is_closed()
        assert wait_for(lambda: zo.alive_vehicles(watcher, timeout_s=1.0) == [])
    finally:
        out.close()
        watcher.close()


def test_bad_zenoh_options_give_clear_errors(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', this is not json5 ")
    with pytest.raises(zo.ZenohOutputError):
        zo.zenoh_config(ZenohOptions(config_file=str(bad)))
    # a port already taken by another listener: an error naming the problem, not a hang
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    first = zo.open_session(ZenohOptions(listen=(ep,), multicast_scouting=False))
    try:
        with pytest.raises(zo.ZenohOutputError, match="cannot open"):
            zo.open_session(ZenohOptions(listen=(ep,), multicast_scouting=False))
    finally:
        first.close()


def test_config_file_then_flags(tmp_path):
    """A -c JSON5 file is read, flags override it, timestamping is forced on for the cache."""
    f = tmp_path / "z.json5"
    f.write_text("{ mode: 'client', scouting: { multicast: { enabled: true } }, timestamping: { enabled: false } }")
    conf = zo.zenoh_config(ZenohOptions(config_file=str(f), mode="peer", multicast_scouting=False,
                                        listen=("tcp/127.0.0.1:0",)))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(conf.get_json("timestamping/enabled")) is True
    conf2 = zo.zenoh_config(ZenohOptions(config_file=str(f)))
    assert json.loads(conf2.get_json("mode")) == "client"


def test_late_joiner_through_a_router_in_client_mode():
    """The fleet layout: companion and ground tool are clients of a (Python) router."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = zo.open_session(ZenohOptions(mode="router", listen=(ep,), multicast_scouting=False))
    comp = zo.open_session(ZenohOptions(mode="client", connect=(ep,), multicast_scouting=False))
    ground = zo.open_session(ZenohOptions(mode="client", connect=(ep,), multicast_scouting=False))
    pub = zo.VehiclePublisher(comp, "1")
    try:
        pub.publish(make_prediction(t_s=1.0))
        pub.publish(make_prediction(t_s=2.0))
        got: list[zo.Received] = []
        sub = zo.subscribe(ground, "powersvc/**", got.append)
        assert wait_for(lambda: any(r.key == "powersvc/1/prediction" for r in got))
        assert [r.record["t_s"] for r in got if r.key == "powersvc/1/prediction"][0] == 2.0
        sub.undeclare()
    finally:
        pub.close()
        for s in (ground, comp, router):
            s.close()


def test_deploy_zenoh_configs_load():
    for f in sorted((Path(__file__).resolve().parents[2] / "deploy" / "zenoh").glob("*.json5")):
        zenoh.Config.from_file(str(f))  # raises on a key zenoh does not know


def test_tls_mtls_and_access_control_in_a_python_router(tmp_path):
    """deploy/zenoh/router-tls-acl.json5 + client-tls.json5 with certificates from deploy/tls/gen-certs.sh:
    companion-1 publishes vehicle 1, the ground (gcs-1) receives it; companion-1 cannot publish vehicle 2,
    the ground cannot spoof vehicle 1, and a client without a certificate is refused."""
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("openssl not available")
    deploy = Path(__file__).resolve().parents[2] / "deploy"
    certs = tmp_path / "certs"
    subprocess.run(["sh", str(deploy / "tls" / "gen-certs.sh"), str(certs), "1"], check=True,
                   capture_output=True, timeout=60)
    port = free_tcp_port()

    def conf(name: str, who: str) -> zenoh.Config:
        c = zenoh.Config.from_file(str(deploy / "zenoh" / name))
        c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
        if who == "router":
            c.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
            c.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(certs / "router.pem")))
            c.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(certs / "router.key")))
        else:
            c.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{port}"]))
            c.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(certs / f"{who}.pem")))
            c.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(certs / f"{who}.key")))
        c.insert_json5("timestamping/enabled", "true")
        return c

    opened = []
    try:
        router = zenoh.open(conf("router-tls-acl.json5", "router"))
        opened.append(router)
        comp = zenoh.open(conf("client-tls.json5", "companion"))
        opened.append(comp)
        ground = zenoh.open(conf("client-tls.json5", "gcs"))
        opened.append(ground)
        spoofer = zenoh.open(conf("client-tls.json5", "gcs"))
        opened.append(spoofer)
        got: list[zo.Received] = []
        alive: list[tuple[str, bool]] = []
        sub = zo.subscribe(ground, "powersvc/**", got.append)
        ls = zo.watch_liveliness(ground, "powersvc/*/alive", lambda k, a: alive.append((k, a)))
        pub1 = zo.VehiclePublisher(comp, "1")
        pub2 = zo.VehiclePublisher(comp, "2")  # declared, but the router must drop what it sends
        assert wait_for(lambda: ("powersvc/1/alive", True) in alive)
        assert wait_for(lambda: (pub1.publish(make_prediction(t_s=5.0)), pub2.publish(make_prediction(vehicle="2")),
                                 any(r.key == "powersvc/1/prediction" for r in got))[-1])
        spoofer.put("powersvc/1/prediction", json.dumps({"fake": True}))
        pub1.publish_state({"t_s": 6.0, "soc": 0.5})
        assert wait_for(lambda: any(r.key == "powersvc/1/state" for r in got))
        # the state query is answered through the router for the ground subject
        assert [r.record["t_s"] for r in zo.query(ground, "powersvc/1/state")] == [6.0]
        time.sleep(0.3)
        assert not any(r.key.startswith("powersvc/2/") for r in got), "companion-1 published as vehicle 2"
        assert ("powersvc/2/alive", True) not in alive
        assert not any(isinstance(r.record, dict) and r.record.get("fake") for r in got), "spoofed record delivered"
        pub1.close()
        pub2.close()
        assert wait_for(lambda: ("powersvc/1/alive", False) in alive)
        sub.undeclare()
        ls.undeclare()
        # no client certificate: refused at the handshake
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{port}"]))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
        with pytest.raises(zenoh.ZError):
            opened.append(zenoh.open(c))
    finally:
        for s in reversed(opened):
            s.close()
