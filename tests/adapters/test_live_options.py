"""LiveOptions: the live link's options as one frozen record, from the service configuration or by field."""
from __future__ import annotations

import dataclasses

import pytest

from powersvc.adapters.live import VEHICLE_MAX_FRAMES_S, LiveOptions, LiveSource
from powersvc.config import ServiceConfig


def test_options_from_the_service_configuration():
    cfg = ServiceConfig(source_system=200, dialect="ardupilotmega", stale_after_s=3.5, max_vehicles=4,
                        evict_after_s=30.0, allow_sysids=(1, 7))
    opts = LiveOptions.from_service_config(cfg, signing_key=b"k" * 32, quota_scale=10.0)
    assert opts == LiveOptions(source_system=200, stale_after_s=3.5, max_vehicles=4, evict_after_s=30.0,
                               allow_sysids=frozenset({1, 7}), quota_scale=10.0, signing_key=b"k" * 32)
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.max_vehicles = 5  # type: ignore[misc]


def test_source_takes_options_and_field_overrides(free_udp_port):
    opts = dataclasses.replace(LiveOptions(max_vehicles=3, allow_sysids=[2, 5]), stale_after_s=7.0, quota_scale=2.0)
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}", opts)
    try:
        assert (src.max_vehicles, src.allow_sysids, src.stale_after_s) == (3, frozenset({2, 5}), 7.0)
        assert src.options.quota_scale == 2.0 and src.quota_frames_s == 2.0 * VEHICLE_MAX_FRAMES_S
    finally:
        src.close()
    with pytest.raises(TypeError):
        LiveOptions(no_such_option=1)
