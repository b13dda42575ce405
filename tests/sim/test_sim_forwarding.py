"""Forwarding between the face's outputs (sim/mavlink_face.py, docs/sim_mavlink.md "Forwarding"), the rule PX4
applies between its MAVLink instances with MAV_x_FORWARD (src/modules/mavlink/mavlink_main.cpp
``forward_message``): what one link receives from another system or component, unless it is addressed to this
vehicle's autopilot alone, goes out unchanged on every other link with forwarding on, never back.

Two pymavlink clients on loopback ports chosen by the kernel stand for a companion (1/191, on link A) and a GCS
(255/190, on link B); the face runs in lockstep in the test thread (loopback UDP delivers synchronously).
"""
from __future__ import annotations

import numpy as np
import pytest

from sim.mavlink_face import MavlinkFace, NoiseConfig, Output, TelemetryConfig
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from support.fake_vehicle import FakeVehicle

DT = 0.02
#: The companion component powersvc uses (common.xml MAV_COMP_ID_ONBOARD_COMPUTER is 191).
COMPANION = (1, mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER)
GCS = (255, mavlink2.MAV_COMP_ID_MISSIONPLANNER)
KEY = bytes(range(32))


class TwoLinks:
    """A face with two outputs and a client on each; ``rx[name]`` holds every message a client received."""

    def __init__(self, forward_a: bool = True, forward_b: bool = True):
        self.clients = {
            "a": mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=COMPANION[0],
                                            source_component=COMPANION[1], dialect="ardupilotmega"),
            "b": mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=GCS[0], source_component=GCS[1],
                                            dialect="ardupilotmega"),
        }
        outs = [Output(f"udpout:127.0.0.1:{self.clients['a'].port.getsockname()[1]}", forward=forward_a),
                Output(f"udpout:127.0.0.1:{self.clients['b'].port.getsockname()[1]}", forward=forward_b)]
        self.face = MavlinkFace(FakeVehicle(), outs, rng=np.random.default_rng(5),
                                telemetry=TelemetryConfig(None, NoiseConfig.zero()))
        self.t = 0.0
        self.rx: dict[str, list] = {"a": [], "b": []}
        self.run(0.1)  # the first heartbeat lets both udpin clients learn the face's address

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds / DT))):
            self.face.vehicle.step(DT)
            self.t += DT
            self.face.service(self.t)
            for name, client in self.clients.items():
                while (m := client.recv_msg()) is not None:
                    self.rx[name].append(m)

    def received(self, name: str, mtype: str, src: tuple[int, int]) -> list:
        return [m for m in self.rx[name] if m.get_type() == mtype
                and (m.get_srcSystem(), m.get_srcComponent()) == src]

    def close(self) -> None:
        self.face.close()
        for c in self.clients.values():
            c.close()


@pytest.fixture
def links():
    r = TwoLinks()
    yield r
    r.close()


def test_a_companion_value_is_forwarded_unchanged_to_the_other_link_and_not_echoed(links):
    sent = links.clients["a"].mav.named_value_float_encode(1234, b"PSV_SOC", 0.5)
    raw = sent.pack(links.clients["a"].mav)
    links.clients["a"].write(raw)
    links.run(0.1)
    got = links.received("b", "NAMED_VALUE_FLOAT", COMPANION)
    assert len(got) == 1
    assert bytes(got[0].get_msgbuf()) == raw          # the same bytes: source, sequence as the companion sent them
    assert got[0].name == "PSV_SOC" and got[0].value == pytest.approx(0.5)
    assert links.received("a", "NAMED_VALUE_FLOAT", COMPANION) == []    # never back to the link it came from
    assert links.face.stats["forwarded"] == 1


def test_a_signed_packet_keeps_its_signature():
    r = TwoLinks()
    try:
        r.clients["a"].setup_signing(KEY, sign_outgoing=True)
        hb = r.clients["a"].mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                                 mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE)
        raw = hb.pack(r.clients["a"].mav)
        r.clients["a"].write(raw)
        r.run(0.1)
        got = r.received("b", "HEARTBEAT", COMPANION)
        assert len(got) == 1
        buf = bytes(got[0].get_msgbuf())
        assert buf[2] & mavlink2.MAVLINK_IFLAG_SIGNED            # incompat flag: signed
        # header (with the start byte) + payload + crc + the 13-byte signature (link id, timestamp, signature)
        assert len(buf) == mavlink2.HEADER_LEN_V2 + buf[1] + 2 + mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
        assert buf == raw
    finally:
        r.close()


def test_a_command_for_this_autopilot_is_handled_not_forwarded(links):
    links.clients["a"].mav.command_long_send(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE,
                                             0, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    links.run(0.1)
    assert links.received("a", "COMMAND_ACK", (1, 1))                   # the face answered on link A
    assert links.received("b", "COMMAND_LONG", COMPANION) == []
    assert links.face.stats["forwarded"] == 0


def test_a_command_for_another_component_or_system_is_forwarded(links):
    # a camera (component 100) or another vehicle may sit behind the other link
    links.clients["b"].mav.command_long_send(1, 100, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0)
    links.clients["b"].mav.command_long_send(2, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0)
    links.run(0.1)
    fwd = links.received("a", "COMMAND_LONG", GCS)
    assert sorted((m.target_system, m.target_component) for m in fwd) == [(1, 100), (2, 1)]


def test_a_set_mode_for_this_system_is_forwarded_and_handled(links):
    # SET_MODE has a system target only: PX4 reads the missing component as 0 (broadcast) and forwards it
    links.clients["b"].mav.set_mode_send(1, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4 << 16 | 3 << 24)
    links.run(0.1)
    assert [m.target_system for m in links.received("a", "SET_MODE", GCS)] == [1]


def test_the_vehicles_own_messages_are_not_forwarded(links):
    # a packet from 1/1 (this autopilot) coming back on link A, e.g. a router echoing it, is not passed on
    own = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    links.clients["a"].write(own.statustext_encode(mavlink2.MAV_SEVERITY_INFO, b"echoed back", 0, 0).pack(own))
    links.run(0.1)
    assert not [m for m in links.received("b", "STATUSTEXT", (1, 1)) if m.text == "echoed back"]
    assert links.face.stats["forwarded"] == 0


@pytest.mark.parametrize("forward_a, forward_b", [(True, False), (False, True)])
def test_forwarding_needs_both_links_on(forward_a, forward_b):
    r = TwoLinks(forward_a, forward_b)
    try:
        r.clients["a"].mav.named_value_float_send(1234, b"PSV_SOC", 0.5)
        r.run(0.1)
        assert r.received("b", "NAMED_VALUE_FLOAT", COMPANION) == []
        assert r.received("b", "HEARTBEAT", (1, 1))    # the vehicle's own streams still go out on B
    finally:
        r.close()
