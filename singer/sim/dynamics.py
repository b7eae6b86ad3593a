"""Quadrotor dynamics: the 10-D point-mass + attitude model of the facts file.

Conventions are those of `singer.sim.frames`: world z-up with gravity (0, 0, -9.81), body x
forward, y left, z up, thrust along body +z, quaternions wxyz body -> world. Input
u = (uf, wx, wy, wz): normalized collective thrust and body rates (rad/s).

    p' = v
    v' = g + (thrust_n * uf / mass) * R(q)[:, 2]
    q' = 0.5 * q (x) (0, w)          (body rates, Hamilton product)

Sign checks that follow (and are tested): positive wz yaws left (counter-clockwise seen
from above); positive wy tips the nose (+x) down, which tilts the thrust toward +x, so the
drone accelerates forward; positive wx rolls the left side (+y) up, tilting thrust toward -y.

`quad_rhs` is the single source of truth for the equations: it uses scalar arithmetic only,
so the same Python function is compiled by numba for the simulator and traced with CasADi
symbols by the MPC expert.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from singer.sim import frames


@dataclass(frozen=True)
class QuadParams:
    """Nominal mass and full-scale thrust, with the domain-randomization factors applied on top."""

    mass: float = frames.MASS_KG
    thrust_n: float = frames.THRUST_N
    mass_factor: float = 1.0
    thrust_factor: float = 1.0

    def __post_init__(self):
        for name in ("mass", "thrust_n", "mass_factor", "thrust_factor"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"QuadParams.{name} must be a positive finite number, got {value!r}")

    @property
    def effective_mass(self) -> float:
        return self.mass * self.mass_factor

    @property
    def effective_thrust(self) -> float:
        return self.thrust_n * self.thrust_factor

    @property
    def accel_per_thrust(self) -> float:
        """Acceleration (m/s^2) at uf = 1: the one number the equations need."""
        return self.effective_thrust / self.effective_mass

    @property
    def hover_thrust(self) -> float:
        return frames.GRAVITY / self.accel_per_thrust


def quad_rhs(px, py, pz, vx, vy, vz, qw, qx, qy, qz, uf, wx, wy, wz, accel_per_thrust, gravity):
    """State derivative as a 10-tuple; works on floats (numba) and on CasADi symbols alike."""
    a = accel_per_thrust * uf
    return (
        vx,
        vy,
        vz,
        a * 2.0 * (qx * qz + qw * qy),
        a * 2.0 * (qy * qz - qw * qx),
        a * (1.0 - 2.0 * (qx * qx + qy * qy)) - gravity,
        0.5 * (-wx * qx - wy * qy - wz * qz),
        0.5 * (wx * qw + wz * qy - wy * qz),
        0.5 * (wy * qw - wz * qx + wx * qz),
        0.5 * (wz * qw + wy * qx - wx * qy),
    )


_rhs_jit = numba.njit(cache=True, inline="always")(quad_rhs)


@numba.njit(cache=True)
def _rhs_into(x, u, k_a, disturbance, out):
    d = _rhs_jit(x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8], x[9],
                 u[0], u[1], u[2], u[3], k_a, frames.GRAVITY)
    for i in range(10):
        out[i] = d[i]
    out[3] += disturbance[0]
    out[4] += disturbance[1]
    out[5] += disturbance[2]


@numba.njit(cache=True)
def _rk4_hold(x0, u, dt, n, k_a, disturbances, renormalize):
    """n RK4 steps of length dt under a constant input; disturbances (n, 3) are added to v'."""
    x = x0.copy()
    k1 = np.empty(10)
    k2 = np.empty(10)
    k3 = np.empty(10)
    k4 = np.empty(10)
    tmp = np.empty(10)
    for s in range(n):
        dist = disturbances[s]
        _rhs_into(x, u, k_a, dist, k1)
        for i in range(10):
            tmp[i] = x[i] + 0.5 * dt * k1[i]
        _rhs_into(tmp, u, k_a, dist, k2)
        for i in range(10):
            tmp[i] = x[i] + 0.5 * dt * k2[i]
        _rhs_into(tmp, u, k_a, dist, k3)
        for i in range(10):
            tmp[i] = x[i] + dt * k3[i]
        _rhs_into(tmp, u, k_a, dist, k4)
        for i in range(10):
            x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        if renormalize:
            # RK4 does not preserve |q| exactly; keep it a rotation after every sub-step.
            norm = np.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9])
            for i in range(6, 10):
                x[i] /= norm
    return x


_NO_DISTURBANCE = np.zeros((64, 3))
THRUST_LOW, THRUST_HIGH = frames.THRUST_BOUNDS
RATE_BOUND = frames.RATE_BOUND


@numba.njit(cache=True)
def _all_finite(a):
    for value in a:
        if not np.isfinite(value):
            return False
    return True


@numba.njit(cache=True)
def _saturate_core(u):
    out = np.empty(4)
    out[0] = min(max(u[0], THRUST_LOW), THRUST_HIGH)
    for i in range(1, 4):
        out[i] = min(max(u[i], -RATE_BOUND), RATE_BOUND)
    return out


def _as_vector(v, size: int, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    if v.shape != (size,):
        raise ValueError(f"{what} must have shape ({size},), got {v.shape}")
    if not _all_finite(v):
        raise ValueError(f"{what} contains non-finite values: {v}")
    return v


def _as_state(x) -> np.ndarray:
    return _as_vector(x, frames.STATE_DIM, "state")


def _as_input(u) -> np.ndarray:
    return _as_vector(u, frames.INPUT_DIM, "command")


def derivative(x, u, params: QuadParams = QuadParams()) -> np.ndarray:
    """State derivative (10,) at state x under input u (no saturation applied)."""
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    return np.array(quad_rhs(*x, *u, params.accel_per_thrust, frames.GRAVITY), dtype=np.float64)


def rk4_step(x, u, dt: float, params: QuadParams = QuadParams()) -> np.ndarray:
    """One RK4 step of length dt (no saturation, no renormalization)."""
    x = _as_state(x)
    u = _as_input(u)
    return _rk4_hold(x, u, float(dt), 1, params.accel_per_thrust, _NO_DISTURBANCE, False)


def saturate(u) -> np.ndarray:
    """Clip a command to the actuator limits: thrust in [0, 1], body rates in [-5, 5] rad/s."""
    return _saturate_core(_as_input(u))


def step(x, u, params: QuadParams = QuadParams(), *, n: int = frames.STEPS_PER_COMMAND,
         dt: float = 1.0 / frames.SIM_HZ, model_noise_std: float = 0.0,
         rng: np.random.Generator | None = None) -> np.ndarray:
    """Advance one control period: saturate u, hold it for n RK4 steps of dt, renormalize q.

    model_noise_std (m/s^2) is the standard deviation of a white acceleration disturbance,
    drawn independently per axis for every sim step from `rng` (unmodelled aerodynamics).
    """
    x = _as_state(x)
    u = saturate(u)
    if n < 1:
        raise ValueError(f"step needs n >= 1 sim steps, got {n}")
    if model_noise_std < 0:
        raise ValueError(f"model_noise_std must be >= 0, got {model_noise_std}")
    if model_noise_std > 0:
        if rng is None:
            raise ValueError("model_noise_std > 0 needs an rng (np.random.Generator) for reproducibility")
        disturbances = rng.normal(0.0, model_noise_std, size=(n, 3))
    elif n <= _NO_DISTURBANCE.shape[0]:
        disturbances = _NO_DISTURBANCE
    else:
        disturbances = np.zeros((n, 3))
    return _rk4_hold(x, u, float(dt), int(n), params.accel_per_thrust, disturbances, True)
