"""The one flat-earth conversion between geodetic and local NED coordinates.

PX4's local frame is an azimuthal projection around its origin on a sphere of
CONSTANTS_RADIUS_OF_EARTH; near the origin (a few km) the equirectangular form below agrees with
it to centimetres, which covers a multirotor's working area. Vectorised (numpy broadcasting).
"""
from __future__ import annotations

import numpy as np

from . import units

__all__ = ["EARTH_RADIUS_M", "ned_to_geodetic", "geodetic_to_ned"]

#: PX4 src/lib/geo/geo.h CONSTANTS_RADIUS_OF_EARTH (m), the sphere PX4's map projection uses.
EARTH_RADIUS_M = 6371000.0


def ned_to_geodetic(north_m, east_m, down_m, origin_lat_deg, origin_lon_deg, origin_alt_amsl_m):
    """Local NED (m, around the origin) -> (lat_deg, lon_deg, alt_amsl_m)."""
    north_m, east_m, down_m = (np.asarray(v, dtype=float) for v in (north_m, east_m, down_m))
    cos_lat0 = np.cos(units.deg_to_rad(origin_lat_deg))
    lat = origin_lat_deg + units.rad_to_deg(north_m / EARTH_RADIUS_M)
    lon = origin_lon_deg + units.rad_to_deg(east_m / (EARTH_RADIUS_M * cos_lat0))
    return lat, lon, origin_alt_amsl_m - down_m


def geodetic_to_ned(lat_deg, lon_deg, alt_amsl_m, origin_lat_deg, origin_lon_deg, origin_alt_amsl_m):
    """Inverse of :func:`ned_to_geodetic`: -> (north_m, east_m, down_m)."""
    lat_deg, lon_deg, alt_amsl_m = (np.asarray(v, dtype=float) for v in (lat_deg, lon_deg, alt_amsl_m))
    cos_lat0 = np.cos(units.deg_to_rad(origin_lat_deg))
    north = units.deg_to_rad(lat_deg - origin_lat_deg) * EARTH_RADIUS_M
    east = units.deg_to_rad(lon_deg - origin_lon_deg) * EARTH_RADIUS_M * cos_lat0
    return north, east, origin_alt_amsl_m - alt_amsl_m
