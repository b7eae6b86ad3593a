"""The policy's history buffer, as `singer.policy.history.HistoryBuffer` keeps it online.

A copy in numpy (that module imports the simulator's frames): the same float64 arithmetic in
the same order, so the 75 features are bit-identical for the same states, times and commands
(tests/deploy/test_history.py checks it against the original). Frame j, oldest first, the
newest being the current state, holds 15 values: dt (1), v world (3), v_j - v_{j-1} (3),
q_{j-1}^-1 q_j wxyz with w >= 0 (4), the command executed between j-1 and j (4). Before the
first state, every frame is the steady-flight start frame: dt = one control period, the
first velocity, zero delta v, identity rotation, the hover command.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from singer.deploy.errors import PilotError

FRAME_DIM = 15
STATE_DIM = 10
COMMAND_DIM = 4
VEL = slice(3, 6)
QUAT = slice(6, 10)
# The layout this port computes, named as the manifest names it (a manifest of another layout
# is refused rather than fed features the policy was not trained on).
FRAME_LAYOUT = (("dt_s", 1), ("velocity_world_mps", 3), ("delta_velocity_world_mps", 3),
                ("relative_quaternion_wxyz", 4), ("previous_command", 4))


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (wxyz), as singer.sim.frames.quat_mul."""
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


def check_vector(value, size: int, what: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (size,):
        raise PilotError(f"{what} must have shape ({size},), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise PilotError(f"{what} contains NaN or inf: {v}")
    return v


class HistoryBuffer:
    """Online history for one flight: `reset(state, t)` at the start, `push(t, state,
    executed_command)` after every control step, `features()` the (frames * 15,) float32."""

    def __init__(self, *, frames: int, nominal_dt: float, hover_command) -> None:
        # No defaults: the values come from the manifest, the training's own constants.
        if int(frames) < 1 or not nominal_dt > 0:
            raise PilotError(f"history needs frames >= 1 and nominal_dt > 0, got {frames}, {nominal_dt}")
        self.frames = int(frames)
        self.nominal_dt = float(nominal_dt)
        self.hover_command = check_vector(hover_command, COMMAND_DIM, "hover_command")
        self._frames: deque[np.ndarray] = deque(maxlen=self.frames)
        self._last_t: float | None = None
        self._last_state: np.ndarray | None = None

    @property
    def dim(self) -> int:
        return self.frames * FRAME_DIM

    @property
    def last_t(self) -> float | None:
        return self._last_t

    def _start_frame(self, state0: np.ndarray) -> np.ndarray:
        f = np.empty(FRAME_DIM)
        f[0] = self.nominal_dt
        f[1:4] = state0[VEL]
        f[4:7] = 0.0
        f[7:11] = (1.0, 0.0, 0.0, 0.0)
        f[11:15] = self.hover_command
        return f

    @staticmethod
    def _frame(t_prev: float, t: float, s_prev: np.ndarray, s: np.ndarray, cmd_prev: np.ndarray) -> np.ndarray:
        f = np.empty(FRAME_DIM)
        f[0] = t - t_prev
        f[1:4] = s[VEL]
        f[4:7] = s[VEL] - s_prev[VEL]
        rel = quat_mul(quat_conj(s_prev[QUAT]), s[QUAT])
        # q and -q are one rotation; the fixed sign is the one training used.
        f[7:11] = rel if rel[0] >= 0 else -rel
        f[11:15] = cmd_prev
        return f

    def reset(self, state, t: float = 0.0) -> None:
        s = check_vector(state, STATE_DIM, "state")
        start = self._start_frame(s)
        self._frames.clear()
        for _ in range(self.frames):
            self._frames.append(start)
        self._last_t = float(t)
        self._last_state = s

    def push(self, t: float, state, prev_command) -> None:
        """Add the state reached at time t after executing `prev_command` since the last state."""
        if self._last_state is None:
            raise RuntimeError("HistoryBuffer.push called before reset(state)")
        s = check_vector(state, STATE_DIM, "state")
        c = check_vector(prev_command, COMMAND_DIM, "prev_command")
        t = float(t)
        if not t > self._last_t:
            raise PilotError(f"time must increase: pushed t={t} after t={self._last_t}")
        self._frames.append(self._frame(self._last_t, t, self._last_state, s, c))
        self._last_t = t
        self._last_state = s

    def features(self) -> np.ndarray:
        if self._last_state is None:
            raise RuntimeError("HistoryBuffer.features called before reset(state)")
        return np.concatenate(list(self._frames)).astype(np.float32)
