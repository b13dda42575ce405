"""Validation at the MAVLink edge: every field the decoder reads is range-checked, what fails is
dropped (the message or the field) and counted, and nothing non-finite or absurd reaches a sample.

The reproducers of issue 12 (ATTITUDE roll = inf, rollspeed / LOCAL_POSITION_NED.vx = 1e38) are
here; the same frames through the UDP socket into a running service are in
tests/service/test_live_service_fuzz.py.
"""
from __future__ import annotations

import math
from struct import error as struct_error

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters.mavlink_decode import mavlink
from powersvc.core import limits
from powersvc.core.limits import DropCounter
from powersvc.samples import TelemetrySample, validated_sample
from support.mavlink_strategies import ANY_USED_MESSAGE


def _mav(sysid: int = 1):
    m = md.new_mavlink()
    m.srcSystem, m.srcComponent = sysid, 1
    return m


class Link:
    """Encode -> bytes -> decode (float fields pass through float32, as on a real link) -> decoder."""

    def __init__(self) -> None:
        self.tx = _mav()
        self.rx = md.new_mavlink()
        self.dec = md.MavlinkDecoder()
        self.t = 100.0

    def send(self, msg) -> TelemetrySample | None:
        self.t += 0.01
        return self.dec.decode(self.rx.decode(bytearray(msg.pack(self.tx))), self.t)

    def lpn(self, boot_ms: int, vx: float = 1.0) -> TelemetrySample | None:
        return self.send(self.tx.local_position_ned_encode(boot_ms, 1.0, 2.0, -3.0, vx, 0.0, 0.0))


@pytest.fixture
def link() -> Link:
    return Link()


def test_attitude_with_inf_roll_is_dropped_whole_and_keeps_the_last_attitude(link):
    link.send(link.tx.attitude_encode(1000, 0.0, 0.0, math.pi / 2, 0.1, 0.0, 0.0))
    good = link.lpn(1010)
    # the reproducer: attitude_encode(1000, inf, 0, 0, 0, 0, 0)
    assert link.send(link.tx.attitude_encode(1020, math.inf, 0.0, 0.0, 0.0, 0.0, 0.0)) is None
    s = link.lpn(1030)
    assert s.q_wxyz == good.q_wxyz and s.rates_frd_rad_s == good.rates_frd_rad_s  # not reset to garbage
    # yaw pi/2 about down: q = (cos 45 deg, 0, 0, sin 45 deg)
    assert s.q_wxyz == pytest.approx((math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)))
    assert link.dec.drops.counts == {"ATTITUDE.angle": 1}


def test_euler_conversion_never_raises_on_non_finite_angles():
    for bad in ((math.inf, 0.0, 0.0), (0.0, -math.inf, 0.0), (0.0, 0.0, math.nan)):
        q = md.euler_zyx_to_quat_wxyz(*bad)
        assert all(math.isnan(c) for c in q)


def test_huge_rate_and_velocity_are_refused(link):
    link.send(link.tx.attitude_encode(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    link.send(link.tx.attitude_encode(1010, 0.0, 0.0, 0.0, 1e38, 0.0, 0.0))   # rollspeed 1e38
    assert link.lpn(1020, vx=1e38) is None                 # the emitting message itself is refused
    s = link.lpn(1030, vx=2.0)
    assert s.vel_ned_m_s == (2.0, 0.0, 0.0) and s.rates_frd_rad_s == (0.0, 0.0, 0.0)
    assert link.dec.drops.counts == {"ATTITUDE.rate": 1, "LOCAL_POSITION_NED.velocity": 1}
    assert link.dec.assemblers[1].n_dropped == 2


def test_a_dropped_message_does_not_move_the_clock(link):
    """Its time is not observed: a forged far-future time in a refused message starts no segment."""
    link.lpn(1000)
    link.send(link.tx.local_position_ned_encode(2**32 - 2, 1.0, 0.0, 0.0, math.nan, math.inf, 0.0))
    s = link.lpn(1100)
    assert s.segment == 0 and s.t_s == pytest.approx(1.1)


def test_quaternion_is_renormalised_within_slack_and_refused_beyond(link):
    link.send(link.tx.attitude_quaternion_encode(1000, 1.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    s = link.lpn(1010)
    assert s.q_wxyz == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-12)
    link.send(link.tx.attitude_quaternion_encode(1020, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    link.send(link.tx.attitude_quaternion_encode(1030, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert link.lpn(1040).q_wxyz == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-12)
    assert link.dec.drops.counts == {"ATTITUDE_QUATERNION.q": 2}


def test_battery_status_absurd_voltage_is_dropped_and_a_bad_counter_alone_is_unknown(link):
    # ten cells at 65534 mV = 655 V: beyond any pack (VOLTAGE_V.hi = 80 V)
    link.send(link.tx.battery_status_encode(0, 0, 0, 2500, [65534] * 10, 1000, 100, 50, 80, 0))
    assert link.dec.drops.counts == {"BATTERY_STATUS.voltage": 1}
    # 4S at 3.9 V/cell, 10 A, but a consumed counter of 2e9 mAh (2e6 Ah > CONSUMED_AH.hi)
    s = link.send(link.tx.battery_status_encode(0, 0, 0, 2500, [3900] * 4 + [65535] * 6, 1000,
                                                2_000_000_000, 50, 80, 0))
    assert s.voltage_v == pytest.approx(15.6) and s.current_a == pytest.approx(10.0)
    assert math.isnan(s.consumed_ah) and s.consumed_wh == pytest.approx(50 * 100 / 3600)
    assert link.dec.drops.counts["BATTERY_STATUS.current_consumed"] == 1


def test_sys_status_remaining_beyond_100_percent_is_unknown(link):
    s = link.send(link.tx.sys_status_encode(0, 0, 0, 500, 16000, 1200, 120, 0, 0, 0, 0, 0, 0))
    assert s.voltage_v == pytest.approx(16.0) and math.isnan(s.autopilot_remaining)
    assert link.dec.drops.counts == {"SYS_STATUS.battery_remaining": 1}


def test_global_position_out_of_range_is_dropped(link):
    link.send(link.tx.global_position_int_encode(1000, 950_000_000, 85_000_000, 488_000, 10_000, 0, 0, 0, 0))
    link.send(link.tx.global_position_int_encode(1010, 473_977_420, 85_455_940, -2_000_000_000, 10_000, 0, 0, 0, 0))
    link.send(link.tx.global_position_int_encode(1020, 473_977_420, 85_455_940, 488_000, 10_000, 30000, 0, 0, 0))
    s = link.lpn(1030)
    assert math.isnan(s.lat_deg) and math.isnan(s.alt_amsl_m)
    assert link.dec.drops.counts == {"GLOBAL_POSITION_INT.lat_lon": 1, "GLOBAL_POSITION_INT.alt": 1,
                                     "GLOBAL_POSITION_INT.velocity": 1}


def test_imu_esc_servo_and_airspeed_checks(link):
    link.send(link.tx.highres_imu_encode(1_000_000, math.inf, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    link.send(link.tx.scaled_imu_encode(1010, 32767, 0, -1000, 0, 0, 0, 0, 0, 0))   # 32.8 g > 16 g range
    # one ESC reports 655.35 A (uint16 cA max): that ESC's current alone is unknown
    link.send(link.tx.esc_telemetry_1_to_4_encode([30, 30, 30, 30], [1480, 1480, 1480, 1480],
                                                  [800, 65535, 800, 800], [5000] * 4, [0] * 4, [0] * 4))
    link.send(link.tx.servo_output_raw_encode(1_020_000, 0, 1500, 5000, 1500, 1500, 0, 0, 0, 0))
    link.send(link.tx.vfr_hud_encode(math.nan, 0.0, 0, 50, 0.0, 0.0))
    s = link.lpn(1040)
    assert all(math.isnan(c) for c in s.accel_frd_m_s2)
    assert s.esc_current_a[0] == pytest.approx(8.0) and math.isnan(s.esc_current_a[1])
    assert s.motor_outputs[0] == pytest.approx(0.5) and math.isnan(s.motor_outputs[1])
    assert math.isnan(s.airspeed_m_s)
    assert link.dec.drops.counts == {"HIGHRES_IMU.acc": 1, "SCALED_IMU.acc": 1, "ESC_TELEMETRY.current": 1,
                                     "SERVO_OUTPUT_RAW.pwm": 1, "VFR_HUD.airspeed": 1}


def test_drops_are_logged_once_per_reason_not_per_message(link, caplog):
    with caplog.at_level("WARNING", logger="powersvc.core.limits"):
        for k in range(500):
            link.send(link.tx.attitude_encode(1000 + k, math.inf, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert link.dec.drops.counts == {"ATTITUDE.angle": 500}
    assert len(caplog.records) <= 2


# ---------------------------------------------------------------------------- property: every field
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(ANY_USED_MESSAGE, min_size=1, max_size=30))
def test_no_sample_carries_a_non_finite_or_absurd_value(msgs):
    """Any sequence of any used messages with any field values (through bytes, as on the wire):
    the decoder never raises, and every sample it emits is already valid (the engine's own check
    finds nothing to refuse in it). A valid LOCAL_POSITION_NED after each message emits the state
    that message left."""
    link = Link()
    samples = []
    for k, m in enumerate(msgs):
        try:
            buf = m.pack(link.tx)
        except (struct_error, OverflowError, ValueError):
            continue  # pymavlink cannot encode it: it cannot come off a wire either
        for s in (link.dec.decode(link.rx.decode(bytearray(buf)), link.t), link.lpn(1000 + 10 * k)):
            link.t += 0.01
            if s is not None:
                samples.append(s)
    assert samples
    probe = DropCounter("probe")
    for s in samples:
        assert validated_sample(s, probe) is s, probe.counts
        assert math.isfinite(s.t_s) and limits.finite_in(s.t_s, limits.VEHICLE_TIME_S)



def test_input_ranges_are_finite():
    """The decoder's plain compares refuse inf because every input range has finite bounds."""
    ranges = {n: r for n, r in vars(limits).items() if isinstance(r, limits.Range) and not n.startswith("OUTPUT_")}
    assert ranges and all(math.isfinite(r.lo) and math.isfinite(r.hi) for r in ranges.values())
