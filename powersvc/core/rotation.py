"""Rotations, vectorised. Quaternions are (w, x, y, z), body FRD -> world NED (Hamilton)."""
from __future__ import annotations

import numpy as np

__all__ = [
    "quat_to_dcm", "dcm_to_quat", "euler_zyx_to_dcm", "dcm_to_euler_zyx", "quat_multiply", "rotate_to_body",
    "rotate_to_world",
]


def quat_to_dcm(q_wxyz):
    """Rotation matrix R (world_from_body) for quaternions (..., 4)."""
    q = np.asarray(q_wxyz, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def dcm_to_quat(r):
    """Inverse of :func:`quat_to_dcm` (Shepperd's method, w >= 0)."""
    r = np.asarray(r, dtype=float)
    tr = np.trace(r, axis1=-2, axis2=-1)
    cand = np.stack([
        tr,
        r[..., 0, 0],
        r[..., 1, 1],
        r[..., 2, 2],
    ], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(r.shape[:-2] + (4,))
    # Branch-free enough for our sizes: compute all four and pick.
    with np.errstate(invalid="ignore", divide="ignore"):
        s0 = np.sqrt(np.maximum(1 + tr, 1e-300)) * 2
        q0 = np.stack([0.25 * s0, (r[..., 2, 1] - r[..., 1, 2]) / s0, (r[..., 0, 2] - r[..., 2, 0]) / s0, (r[..., 1, 0] - r[..., 0, 1]) / s0], -1)
        s1 = np.sqrt(np.maximum(1 + r[..., 0, 0] - r[..., 1, 1] - r[..., 2, 2], 1e-300)) * 2
        q1 = np.stack([(r[..., 2, 1] - r[..., 1, 2]) / s1, 0.25 * s1, (r[..., 0, 1] + r[..., 1, 0]) / s1, (r[..., 0, 2] + r[..., 2, 0]) / s1], -1)
        s2 = np.sqrt(np.maximum(1 - r[..., 0, 0] + r[..., 1, 1] - r[..., 2, 2], 1e-300)) * 2
        q2 = np.stack([(r[..., 0, 2] - r[..., 2, 0]) / s2, (r[..., 0, 1] + r[..., 1, 0]) / s2, 0.25 * s2, (r[..., 1, 2] + r[..., 2, 1]) / s2], -1)
        s3 = np.sqrt(np.maximum(1 - r[..., 0, 0] - r[..., 1, 1] + r[..., 2, 2], 1e-300)) * 2
        q3 = np.stack([(r[..., 1, 0] - r[..., 0, 1]) / s3, (r[..., 0, 2] + r[..., 2, 0]) / s3, (r[..., 1, 2] + r[..., 2, 1]) / s3, 0.25 * s3], -1)
    allq = np.stack([q0, q1, q2, q3], axis=-2)
    q = np.take_along_axis(allq, k[..., None, None], axis=-2)[..., 0, :]
    q = np.where(q[..., :1] < 0, -q, q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def euler_zyx_to_dcm(roll_rad, pitch_rad, yaw_rad):
    """Aerospace Z-Y-X (yaw, pitch, roll) Euler angles, as MAVLink ATTITUDE, -> world_from_body."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    r = np.empty(np.broadcast(cr, cp, cy).shape + (3, 3))
    r[..., 0, 0] = cp * cy
    r[..., 0, 1] = sr * sp * cy - cr * sy
    r[..., 0, 2] = cr * sp * cy + sr * sy
    r[..., 1, 0] = cp * sy
    r[..., 1, 1] = sr * sp * sy + cr * cy
    r[..., 1, 2] = cr * sp * sy - sr * cy
    r[..., 2, 0] = -sp
    r[..., 2, 1] = sr * cp
    r[..., 2, 2] = cr * cp
    return r


def dcm_to_euler_zyx(r):
    """world_from_body -> (roll, pitch, yaw) rad."""
    r = np.asarray(r, dtype=float)
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    pitch = -np.arcsin(np.clip(r[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return roll, pitch, yaw


def quat_multiply(a, b):
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ], axis=-1)


def rotate_to_body(r_world_from_body, v_world):
    """v_body = R^T v_world for stacks of matrices and vectors."""
    return np.einsum("...ji,...j->...i", r_world_from_body, v_world)


def rotate_to_world(r_world_from_body, v_body):
    return np.einsum("...ij,...j->...i", r_world_from_body, v_body)
