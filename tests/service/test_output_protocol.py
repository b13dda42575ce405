"""The output seams of the service and the replay (powersvc.outputs): the real Zenoh output and the
stand-ins the tests and benchmarks give the service implement them, so the service never probes."""
from __future__ import annotations

from benchmarks import speed
from powersvc.adapters.mavlink_out import CompanionOutput
from powersvc.adapters.zenoh_out import PackStateFeed, VehiclePublisher, ZenohOutput
from powersvc.outputs import PackStateFeed as PackStateFeedProtocol
from powersvc.outputs import Publisher, RecordOutput, VehicleOutput
from powersvc.replay import JsonlWriter
from support.scripted import Clock, Recorder
from support.udp_service import Outputs


def test_the_zenoh_output_implements_the_publisher_protocol():
    assert issubclass(ZenohOutput, Publisher)
    assert issubclass(VehiclePublisher, VehicleOutput)
    assert issubclass(PackStateFeed, PackStateFeedProtocol)


def test_record_outputs_implement_the_record_protocol():
    assert issubclass(JsonlWriter, RecordOutput) and issubclass(CompanionOutput, RecordOutput)


def test_the_stand_in_publishers_implement_the_protocol():
    rec = Recorder(Clock())
    assert isinstance(rec, Publisher) and isinstance(rec.for_vehicle("1"), VehicleOutput)
    outs = Outputs()
    assert isinstance(outs, Publisher) and isinstance(outs.for_vehicle("1"), VehicleOutput)
    assert rec.pack_state_feed() is None and outs.pack_state_feed() is None
    for cls in (speed._TimedOutput, speed._CountingOutput):
        assert issubclass(cls, Publisher)
    assert issubclass(speed._TimedPublisher, VehicleOutput) and issubclass(speed._CountingOutput, VehicleOutput)
