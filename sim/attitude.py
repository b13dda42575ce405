"""Attitude arithmetic on plain floats for the simulator's per-step code (a quaternion is (w, x, y, z), body FRD
-> world NED, Hamilton, as :mod:`powersvc.core.rotation`, whose array forms these are: on 3-vectors numpy's per-call
cost would exceed the arithmetic)."""
from __future__ import annotations

import math


def quat_to_rows(w, x, y, z):
    """Rotation matrix world_from_body as nine floats (row-major), unit quaternion assumed."""
    return (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )


def yaw_of_quat(w, x, y, z) -> float:
    """Heading (ZYX yaw, rad) of a unit quaternion."""
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_to_euler(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad, ZYX, of a unit quaternion."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    return (roll, pitch, yaw_of_quat(w, x, y, z))


def euler_to_quat(e) -> tuple[float, float, float, float]:
    """Unit quaternion of ZYX Euler angles (roll, pitch, yaw) in rad."""
    cr, sr = math.cos(e[0] / 2), math.sin(e[0] / 2)
    cp, sp = math.cos(e[1] / 2), math.sin(e[1] / 2)
    cy, sy = math.cos(e[2] / 2), math.sin(e[2] / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def dcm_cols_to_quat(xb, yb, zb):
    """Quaternion (w, x, y, z) of the rotation whose columns are xb, yb, zb (Shepperd)."""
    r00, r10, r20 = xb
    r01, r11, r21 = yb
    r02, r12, r22 = zb
    tr = r00 + r11 + r22
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        return (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    if r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2
        out = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2
        out = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2
        out = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    return out if out[0] >= 0 else tuple(-c for c in out)


__all__ = ["quat_to_rows", "yaw_of_quat", "quat_to_euler", "euler_to_quat", "dcm_cols_to_quat"]
