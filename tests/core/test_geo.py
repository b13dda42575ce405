"""The flat-earth geodetic <-> NED conversion (powersvc.core.geo)."""
import math

import numpy as np

from powersvc.core.geo import EARTH_RADIUS_M, geodetic_to_ned, ned_to_geodetic

HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL default home


def test_one_degree_of_latitude_is_an_arc_of_the_px4_sphere():
    n, e, d = geodetic_to_ned(HOME[0] + 1.0, HOME[1], HOME[2], *HOME)
    # pi R / 180 with R = 6371 km (PX4 CONSTANTS_RADIUS_OF_EARTH): 111194.93 m
    assert math.isclose(float(n), 111194.93, rel_tol=1e-6)
    assert float(e) == 0.0 and float(d) == 0.0


def test_east_shrinks_with_the_cosine_of_latitude():
    _, e, _ = geodetic_to_ned(HOME[0], HOME[1] + 1.0, HOME[2], *HOME)
    assert math.isclose(float(e), math.radians(1.0) * EARTH_RADIUS_M * math.cos(math.radians(HOME[0])), rel_tol=1e-12)


def test_round_trip_and_altitude_sign():
    rng = np.random.default_rng(3)
    ned = rng.uniform(-2000, 2000, size=(100, 3))
    lat, lon, alt = ned_to_geodetic(ned[:, 0], ned[:, 1], ned[:, 2], *HOME)
    np.testing.assert_allclose(alt, HOME[2] - ned[:, 2])  # down is minus up
    back = np.stack(geodetic_to_ned(lat, lon, alt, *HOME), axis=-1)
    np.testing.assert_allclose(back, ned, atol=1e-6)
