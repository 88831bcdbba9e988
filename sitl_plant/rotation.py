"""Attitude helpers on plain floats: quaternion [w, x, y, z] body->NED, Euler ZYX, rotation matrices.

Written on floats (not numpy) because the plant calls them at the physics rate on single vectors, where
numpy's per-call overhead dominates.
"""

from __future__ import annotations

import math


def quat_from_euler_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float, float]:
    """Quaternion [w, x, y, z] (body->NED) of the ZYX Euler angles (yaw, then pitch, then roll)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_zyx_from_quat(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of a unit quaternion [w, x, y, z] body->NED; pitch clamped at +-pi/2."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(1.0 if s > 1.0 else -1.0 if s < -1.0 else s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def rotation_body2ned(w: float, x: float, y: float, z: float) -> tuple[tuple[float, float, float], ...]:
    """R_body2ned (rows) of a unit quaternion [w, x, y, z]."""
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def body_rates_from_euler_rates(
    roll_rad: float, pitch_rad: float, roll_dot: float, pitch_dot: float, yaw_dot: float
) -> tuple[float, float, float]:
    """Body rates (p, q, r) in rad/s from ZYX Euler angle rates (the standard kinematic map)."""
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    sp, cp = math.sin(pitch_rad), math.cos(pitch_rad)
    return (
        roll_dot - sp * yaw_dot,
        cr * pitch_dot + sr * cp * yaw_dot,
        -sr * pitch_dot + cr * cp * yaw_dot,
    )


def euler_rates_from_body_rates(
    roll_rad: float, pitch_rad: float, p: float, q: float, r: float
) -> tuple[float, float, float]:
    """ZYX Euler angle rates (roll_dot, pitch_dot, yaw_dot) from body rates; singular at pitch = +-pi/2."""
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    cp, tp = math.cos(pitch_rad), math.tan(pitch_rad)
    return (
        p + (q * sr + r * cr) * tp,
        q * cr - r * sr,
        (q * sr + r * cr) / cp,
    )
