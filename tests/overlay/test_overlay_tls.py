"""The overlay behind the production Zenoh setup of deploy/: the TLS + access-control router
(router-tls-acl.json5), a companion publishing vehicle 1, and the overlay as the ground's client
(client-tls.json5 with the ground certificate, given with -c as deploy/README.md says)."""
from __future__ import annotations

import json
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest
import zenoh

from powersvc.adapters import zenoh_out as zo
from powersvc.config import ZenohOptions
from powersvc.overlay.run import start_overlay
from powersvc.prediction.record import Band, Prediction
from support import network

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def _ground_config(tmp: Path, certs: Path, port: int) -> Path:
    """client-tls.json5 with the ground's certificate pair and the router's test port: what an operator writes."""
    text = (DEPLOY / "zenoh" / "client-tls.json5").read_text(encoding="utf-8")
    text = (text.replace("/etc/powersvc/certs/ca.pem", str(certs / "ca.pem"))
            .replace("/etc/powersvc/certs/companion.pem", str(certs / "gcs.pem"))
            .replace("/etc/powersvc/certs/companion.key", str(certs / "gcs.key"))
            .replace("tls/localhost:7448", f"tls/localhost:{port}"))
    out = tmp / "client-tls-gcs.json5"
    out.write_text(text, encoding="utf-8")
    return out


def _router(certs: Path, port: int) -> zenoh.Session:
    c = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router-tls-acl.json5"))
    c.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    for key, name in (("root_ca_certificate", "ca.pem"), ("listen_certificate", "router.pem"),
                      ("listen_private_key", "router.key")):
        c.insert_json5(f"transport/link/tls/{key}", json.dumps(str(certs / name)))
    return zenoh.open(c)


def test_overlay_as_the_grounds_tls_client(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl not available")
    certs = tmp_path / "certs"
    subprocess.run(["sh", str(DEPLOY / "tls" / "gen-certs.sh"), str(certs), "1"], check=True, capture_output=True,
                   timeout=60)
    port = network.free_port()
    router = _router(certs, port)
    companion_conf = _ground_config(tmp_path, certs, port).read_text().replace(str(certs / "gcs."), str(certs / "companion."))
    (tmp_path / "client-tls-companion.json5").write_text(companion_conf)
    companion = zo.ZenohOutput(ZenohOptions(config_file=str(tmp_path / "client-tls-companion.json5")))
    overlay = None
    try:
        from powersvc.core.profile import load_profile

        pub = companion.for_vehicle("1", profile=load_profile("generic-1500"))
        overlay = start_overlay(ZenohOptions(config_file=str(_ground_config(tmp_path, certs, port))), port=0)

        def shown():
            pub.publish(Prediction(t_s=time.monotonic(), vehicle="1", converged=True, soc=0.8, soc_sigma=0.02,
                                   energy_remaining_wh=40.0, power_measured_w=180.0, power_model_w=175.0,
                                   rotor_power_w=(44.0, 43.5, 44.2, 43.3),
                                   time_remaining_s={"recent": Band(650.0, 700.0, 760.0)}))
            with urllib.request.urlopen(overlay.url + "api/fleet", timeout=2) as r:
                fleet = json.load(r)
            return [v["headline"]["band"]["p50"] for v in fleet["vehicles"] if v["vehicle"] == "1"] == [700.0]

        assert network.wait_for(shown, 20.0, 0.3)
        # the profile queryable answers the ground through the router (the rotors' top speed, for saturation)
        # generic-1500's rotor.max_speed_rad_s (powersvc/core/profiles/generic-1500.toml)
        assert network.wait_for(lambda: overlay.fleet.max_rotor_speed("1") == 850.0, 10.0, 0.2)
    finally:
        if overlay is not None:
            overlay.close()
        companion.close()
        router.close()
