"""Time parameterization of a planned path into the MPC's reference (SINGER's convention).

A cubic spline through the path's nodes (chord-length parameterized), flown at constant
speed along its arc length, sampled at the control rate. Yaw blends from the velocity
heading at the start to facing the target at the end with progress weight
w = ln(1 + (e - 1) s), so the camera turns toward the object as the drone arrives. Roll and
pitch are zero in the reference. A hover pad at the end holds the final pose.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import CubicSpline

from singer.expert.reference import Reference
from singer.sim.frames import CONTROL_HZ, HOVER_THRUST, RATE_BOUND, STATE_DIM, yaw_to_quat

SPEED = 1.0
HOVER_S = 2.0
_ARC_STEP = 0.005  # m between arc-length quadrature points


def time_parameterize(path, target_centroid, *, speed: float = SPEED, rate_hz: float = CONTROL_HZ,
                      hover_s: float = HOVER_S) -> Reference:
    """Reference for flying `path` (K, 3) at `speed` m/s, sampled at `rate_hz`, ending with
    `hover_s` seconds at the last node facing `target_centroid` (3,).

    The moving part has N + 1 samples with N = ceil(length / (speed * dt)); its speed is
    length / (N dt) <= `speed`, so the last moving sample lands exactly on the path's end.
    Quaternions come from the unwrapped yaw, so consecutive ones never flip sign; the first
    has w >= 0. Reference inputs are hover thrust and the yaw rate (body z rate, level
    attitude), clipped to the rate bound."""
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3:
        raise ValueError(f"path must be (K, 3), got shape {path.shape}")
    if not np.all(np.isfinite(path)):
        raise ValueError("path contains NaN or infinite values")
    if not (speed > 0 and rate_hz > 0 and hover_s >= 0):
        raise ValueError(f"speed and rate_hz must be positive and hover_s >= 0, got {speed}, {rate_hz}, {hover_s}")
    centroid = np.asarray(target_centroid, dtype=np.float64).reshape(3)
    chords = np.linalg.norm(np.diff(path, axis=0), axis=1)
    nodes = path[np.concatenate([[True], chords > 1e-9])]
    if nodes.shape[0] < 2:
        raise ValueError("path has zero length: it needs at least two distinct nodes")
    u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(nodes, axis=0), axis=1))])
    spline = CubicSpline(u, nodes, axis=0)
    velocity_spline = spline.derivative()

    # Arc length s(u) by trapezoidal quadrature of |P'(u)|, inverted by interpolation.
    u_fine = np.linspace(0.0, u[-1], max(int(math.ceil(u[-1] / _ARC_STEP)), 200) + 1)
    rate_fine = np.linalg.norm(velocity_spline(u_fine), axis=1)
    s_fine = np.concatenate([[0.0], np.cumsum(0.5 * (rate_fine[1:] + rate_fine[:-1]) * np.diff(u_fine))])
    length = float(s_fine[-1])
    dt = 1.0 / rate_hz
    n = max(int(math.ceil(length / (speed * dt) - 1e-9)), 1)
    flown_speed = length / (n * dt)
    progress = np.arange(n + 1) / n
    u_k = np.interp(progress * length, s_fine, u_fine)
    positions = spline(u_k)
    positions[0], positions[-1] = nodes[0], nodes[-1]
    tangents = velocity_spline(u_k)
    tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-12)
    velocities = tangents * flown_speed

    facing = np.arctan2(centroid[1] - positions[:, 1], centroid[0] - positions[:, 0])
    heading = _velocity_heading(velocities, fallback=facing[0])
    weight = np.log1p((math.e - 1.0) * progress)
    yaw = heading + weight * _wrap(facing - heading)  # shortest arc between the two

    hover = int(round(hover_s * rate_hz))
    yaw = np.unwrap(np.concatenate([yaw, np.full(hover, facing[-1])]))
    yaw -= 2 * np.pi * np.round(yaw[0] / (2 * np.pi))  # first yaw in [-pi, pi]: w >= 0
    total = n + 1 + hover
    t = np.arange(total) * dt
    x = np.zeros((total, STATE_DIM))
    x[: n + 1, 0:3] = positions
    x[n + 1:, 0:3] = positions[-1]
    x[: n + 1, 3:6] = velocities
    x[:, 6:10] = yaw_to_quat(yaw)
    yaw_rate = np.clip(np.gradient(yaw, dt), -RATE_BOUND, RATE_BOUND) if total > 1 else np.zeros(total)
    yaw_rate[n + 1:] = 0.0
    u_ref = np.zeros((total, 4))
    u_ref[:, 0] = HOVER_THRUST
    u_ref[:, 3] = yaw_rate
    return Reference(t=t, x=x, u=u_ref)


def reference_clearance(reference: Reference, field) -> float:
    """Smallest clearance (m) of the reference's sampled positions in `field`; the spline can
    bulge away from the checked straight edges, so callers drop references below a margin."""
    return float(np.min(field.clearance(reference.x[:, 0:3])))


def _velocity_heading(velocities, fallback):
    # Vertical segments have no heading of their own: keep the last horizontal one.
    horizontal = np.linalg.norm(velocities[:, :2], axis=1)
    heading = np.arctan2(velocities[:, 1], velocities[:, 0])
    last = float(fallback)
    valid = horizontal > 1e-3 * np.maximum(np.linalg.norm(velocities, axis=1), 1e-12)
    if valid.any():
        last = float(heading[np.argmax(valid)])
    for i in range(heading.shape[0]):
        if valid[i]:
            last = heading[i]
        else:
            heading[i] = last
    return heading


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi
