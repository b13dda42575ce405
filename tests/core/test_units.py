"""Unit conversions against hand-computed values."""
import math

import numpy as np
import pytest

from powersvc.core import units as u


def test_rpm_rad_s():
    assert float(u.rpm_to_rad_s(60.0)) == pytest.approx(2 * math.pi)
    assert float(u.rpm_to_rad_s(9549.296585513721)) == pytest.approx(1000.0)
    assert float(u.rad_s_to_rpm(math.pi)) == pytest.approx(30.0)
    x = np.array([0.0, 123.0, 8100.0])
    np.testing.assert_allclose(u.rad_s_to_rpm(u.rpm_to_rad_s(x)), x)


def test_kv_to_ke():
    # 960 rpm/V (seed 001) -> 1 / (960 * 2 pi / 60) = 0.0099472 V s/rad.
    assert u.kv_rpm_per_v_to_ke_v_s_rad(960.0) == pytest.approx(0.009947183943, rel=1e-9)
    # 1000 rpm/V -> 0.0095493 V s/rad (= N m/A).
    assert u.kv_rpm_per_v_to_ke_v_s_rad(1000.0) == pytest.approx(0.00954929658, rel=1e-9)
    with pytest.raises(ValueError):
        u.kv_rpm_per_v_to_ke_v_s_rad(0.0)
    with pytest.raises(ValueError):
        u.kv_rpm_per_v_to_ke_v_s_rad(-5.0)


def test_mah_ah():
    assert float(u.mah_to_ah(1500)) == 1.5
    assert float(u.ah_to_mah(0.25)) == 250.0


def test_energy():
    # MAVLink BATTERY_STATUS energy_consumed in hJ: 36 hJ = 3600 J = 1 Wh.
    assert float(u.hj_to_wh(36)) == pytest.approx(1.0)
    assert float(u.hj_to_wh(799)) == pytest.approx(22.194444, rel=1e-6)
    assert float(u.wh_to_hj(22.2)) == pytest.approx(799.2)
    assert float(u.wh_to_j(1.0)) == 3600.0 and float(u.j_to_wh(7200.0)) == 2.0


def test_mavlink_scaled_fields():
    assert float(u.cdeg_to_deg(4500)) == 45.0
    assert float(u.cdeg_to_deg(-18000)) == -180.0
    assert float(u.ca_to_a(1234)) == pytest.approx(12.34)   # current_battery, 10 mA units
    assert float(u.mv_to_v(16800)) == pytest.approx(16.8)    # voltages[] in mV
    assert float(u.degE7_to_deg(473977418)) == pytest.approx(47.3977418)


def test_nan_propagates():
    # Sentinels are turned into NaN by the adapters; the conversions must keep NaN as NaN.
    assert math.isnan(float(u.mv_to_v(np.nan)))
    assert math.isnan(float(u.ca_to_a(np.nan)))


def test_constants():
    assert u.STANDARD_GRAVITY_M_S2 == 9.80665
    assert u.S_PER_H == 3600.0
    assert float(u.deg_to_rad(180.0)) == pytest.approx(math.pi)
    assert float(u.rad_to_deg(math.pi / 2)) == pytest.approx(90.0)
