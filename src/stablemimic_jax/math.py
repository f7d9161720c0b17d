"""Rotation helpers, quaternions (w, x, y, z) as in MuJoCo: the one home of quaternion math.

The jnp forms are shared by the MJX environment and the plain-MuJoCo evaluation so both build
observations and rewards with the same code; the numpy forms (``np_*``, at the end) serve the
host-side code (motion conversion, evaluation metrics and pushes).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def quat_mul(a, b):
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conj(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_rotate(q, v):
    """Rotate vector v by unit quaternion q."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_rotate_inv(q, v):
    return quat_rotate(quat_conj(q), v)


def quat_to_mat(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rot6d(q):
    """First two columns of the rotation matrix, flattened row-major (BeyondMimic's 6D)."""
    m = quat_to_mat(q)
    return m[..., :, :2].reshape(m.shape[:-2] + (6,))


def yaw_of(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_from_yaw(yaw):
    h = 0.5 * yaw
    zero = jnp.zeros_like(h)
    return jnp.stack([jnp.cos(h), zero, zero, jnp.sin(h)], axis=-1)


def yaw_quat(q):
    return quat_from_yaw(yaw_of(q))


def quat_from_euler(roll, pitch, yaw):
    cr, sr = jnp.cos(roll * 0.5), jnp.sin(roll * 0.5)
    cp, sp = jnp.cos(pitch * 0.5), jnp.sin(pitch * 0.5)
    cy, sy = jnp.cos(yaw * 0.5), jnp.sin(yaw * 0.5)
    return jnp.stack([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ], axis=-1)


def quat_error_angle(a, b):
    """Rotation angle (rad) between unit quaternions a and b."""
    rel = quat_mul(quat_conj(a), b)
    return 2.0 * jnp.arctan2(jnp.linalg.norm(rel[..., 1:], axis=-1), jnp.abs(rel[..., 0]))


def normalize(q, eps=1e-9):
    return q / (jnp.linalg.norm(q, axis=-1, keepdims=True) + eps)


def projected_gravity(q):
    """World gravity direction (0, 0, -1) expressed in the body frame of q."""
    g = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0], dtype=q.dtype), q.shape[:-1] + (3,))
    return quat_rotate_inv(q, g)


# ====================================================================== numpy forms (host side: motion
# conversion, the plain-MuJoCo evaluator's metrics and pushes)

def np_quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def np_quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def np_quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of unit quaternions, shortest rotation."""
    q = np.where(q[..., :1] < 0.0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    small = s < 1e-12
    scale = np.where(small, 2.0 / q[..., :1], 2.0 * np.arctan2(s, q[..., :1]) / np.where(small, 1.0, s))
    return v * scale


def np_slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Spherical interpolation between unit quaternions (N, 4) with weights a (N,)."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[:, None] < 0.0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-8
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(near, a, np.sin(a * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def np_yaw_of(q: np.ndarray) -> np.ndarray:
    """Heading (yaw about world z) of (w, x, y, z) quaternions; the numpy form of `yaw_of`."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
