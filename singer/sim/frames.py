"""Frames, state layout and rotation helpers shared by the simulator, expert and policy.

World frame: z-up (x, y horizontal, gravity (0, 0, -9.81)). Body frame: x forward, y left,
z up; collective thrust pushes along body +z. Quaternions are (w, x, y, z), body -> world,
unit norm. The camera sits `CAMERA_OFFSET_BODY` from the body origin and looks along body +x;
its image axes are u = right (body -y) and v = down (body -z).

State (10): p (3, m), v (3, m/s), q (4, wxyz). Command (4): normalized collective thrust
in [0, 1] and body rates (rad/s) in [-5, 5].
"""

from __future__ import annotations

import numpy as np

GRAVITY = 9.81
STATE_DIM = 10
INPUT_DIM = 4
POS = slice(0, 3)
VEL = slice(3, 6)
QUAT = slice(6, 10)

MASS_KG = 1.144
THRUST_N = 6.90 * 4  # force_normalized * rotors: full-scale collective thrust
HOVER_THRUST = MASS_KG * GRAVITY / THRUST_N
THRUST_BOUNDS = (0.0, 1.0)
RATE_BOUND = 5.0

SIM_HZ = 100
CONTROL_HZ = 20
STEPS_PER_COMMAND = SIM_HZ // CONTROL_HZ

# 640x360 intrinsics of the reference camera; scaled to the configured resolution.
CAMERA_WIDTH = 640
CAMERA_HEIGHT = 360
CAMERA_FX = 462.956
CAMERA_FY = 463.002
CAMERA_CX = 323.076
CAMERA_CY = 181.184
CAMERA_OFFSET_BODY = np.array([0.10, 0.0, 0.0])

# Camera axes (x right, y down, z forward) expressed in the body frame, as columns.
BODY_FROM_CAMERA = np.array(
    [[0.0, 0.0, 1.0],
     [-1.0, 0.0, 0.0],
     [0.0, -1.0, 0.0]]
)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of unit quaternions (..., 4) in wxyz order, body -> world."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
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


def rot_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (wxyz, w >= 0) of a rotation matrix (3, 3)."""
    r = np.asarray(r, dtype=np.float64)
    t = np.trace(r)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = np.array([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s])
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = np.array([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s])
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = np.array([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s])
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def yaw_to_quat(yaw: np.ndarray | float) -> np.ndarray:
    """Level attitude facing `yaw` (rad, about world +z; 0 = facing world +x)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=-1)


def quat_to_yaw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (wxyz)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def camera_pose(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World position of the camera and its rotation (world <- camera, columns = camera axes)."""
    r_wb = quat_to_rot(state[QUAT])
    return state[POS] + r_wb @ CAMERA_OFFSET_BODY, r_wb @ BODY_FROM_CAMERA


def hover_state(position, yaw: float = 0.0) -> np.ndarray:
    x = np.zeros(STATE_DIM)
    x[POS] = position
    x[QUAT] = yaw_to_quat(yaw)
    return x
