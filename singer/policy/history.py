"""The policy's short-term history: the last `HISTORY_FRAMES` control steps, 15 values each.

Frame j (oldest first, the newest frame is the current state) holds
    dt          t_j - t_{j-1}                               (1)
    v           v_j, world frame                            (3)
    delta v     v_j - v_{j-1}                               (3)
    rel. quat   q_{j-1}^-1 * q_j, wxyz, sign with w >= 0     (4)
    prev. cmd   the command executed between j-1 and j      (4)
so 5 x 15 = 75 values (`HISTORY_DIM`), float32, flattened frame by frame.

Before the episode start there is no past. Every frame that would need a state from before
the first one is filled as if the drone had been flying steadily: dt = one control period,
v = the first velocity, delta v = 0, identity rotation, hover command. The same rule is
used online (`HistoryBuffer`, what the runtime wrapper keeps) and offline
(`history_features`, what the augment and DAgger stages compute from a logged trajectory):
both call `_frame` on the same float64 values, so they give bit-identical features.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from singer.sim.frames import CONTROL_HZ, HOVER_THRUST, INPUT_DIM, QUAT, STATE_DIM, VEL, quat_conj, quat_mul

HISTORY_FRAMES = 5
FRAME_DIM = 15
HISTORY_DIM = HISTORY_FRAMES * FRAME_DIM  # 75
NOMINAL_DT = 1.0 / CONTROL_HZ
HOVER_COMMAND = np.array([HOVER_THRUST, 0.0, 0.0, 0.0])


def _check_vector(value, size: int, what: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (size,):
        raise ValueError(f"{what} must have shape ({size},), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{what} contains NaN or inf: {v}")
    return v


def _check_state(state, what: str = "state") -> np.ndarray:
    return _check_vector(state, STATE_DIM, what)


def _check_command(command, what: str = "prev_command") -> np.ndarray:
    return _check_vector(command, INPUT_DIM, what)


def _start_frame(state0: np.ndarray) -> np.ndarray:
    """The frame used for every slot at or before the first state (steady flight assumed)."""
    f = np.empty(FRAME_DIM)
    f[0] = NOMINAL_DT
    f[1:4] = state0[VEL]
    f[4:7] = 0.0
    f[7:11] = (1.0, 0.0, 0.0, 0.0)
    f[11:15] = HOVER_COMMAND
    return f


def _frame(t_prev: float, t: float, s_prev: np.ndarray, s: np.ndarray, cmd_prev: np.ndarray) -> np.ndarray:
    f = np.empty(FRAME_DIM)
    f[0] = t - t_prev
    f[1:4] = s[VEL]
    f[4:7] = s[VEL] - s_prev[VEL]
    rel = quat_mul(quat_conj(s_prev[QUAT]), s[QUAT])
    # q and -q are the same rotation; a fixed sign keeps the feature continuous.
    f[7:11] = rel if rel[0] >= 0 else -rel
    f[11:15] = cmd_prev
    return f


def history_features(times, states, commands, index: int) -> np.ndarray:
    """History features (75,) float32 at step `index` of a logged trajectory.

    times (T,) s, states (T, 10), commands (T, 4): commands[k] is the command *executed*
    at step k (between states k and k+1), so the features at `index` use commands up to
    index - 1 and never the command being predicted. Only commands[:index] are read, so
    a (T-1, 4) array (no command after the last state) is accepted too.
    """
    times = np.asarray(times, dtype=np.float64)
    states = np.asarray(states, dtype=np.float64)
    commands = np.asarray(commands, dtype=np.float64)
    if times.ndim != 1 or states.shape != (times.shape[0], STATE_DIM):
        raise ValueError(f"times must be (T,) and states (T, {STATE_DIM}); got {times.shape} and {states.shape}")
    if commands.ndim != 2 or commands.shape[1] != INPUT_DIM:
        raise ValueError(f"commands must be (T, {INPUT_DIM}), got {commands.shape}")
    n = times.shape[0]
    if not 0 <= index < n:
        raise ValueError(f"index {index} out of range for a trajectory of {n} states")
    if commands.shape[0] < index:
        raise ValueError(f"commands has {commands.shape[0]} rows; step {index} needs at least {index}")
    start = _start_frame(_check_state(states[0], "states[0]"))
    frames = []
    for j in range(index - HISTORY_FRAMES + 1, index + 1):
        if j <= 0:
            frames.append(start)
        else:
            frames.append(_frame(times[j - 1], times[j], states[j - 1], states[j], commands[j - 1]))
    return np.concatenate(frames).astype(np.float32)


def history_features_all(times, states, commands) -> np.ndarray:
    """`history_features` for every step of a trajectory: (T, 75) float32."""
    n = np.asarray(times).shape[0]
    return np.stack([history_features(times, states, commands, i) for i in range(n)]) if n else np.zeros((0, HISTORY_DIM), np.float32)


class HistoryBuffer:
    """Online history for one episode: `reset` at the start, `push` after every control step."""

    def __init__(self) -> None:
        self._frames: deque[np.ndarray] = deque(maxlen=HISTORY_FRAMES)
        self._last_t: float | None = None
        self._last_state: np.ndarray | None = None

    def reset(self, state, t: float = 0.0) -> None:
        s = _check_state(state)
        start = _start_frame(s)
        self._frames.clear()
        for _ in range(HISTORY_FRAMES):
            self._frames.append(start)
        self._last_t = float(t)
        self._last_state = s

    def push(self, t: float, state, prev_command) -> None:
        """Add the state reached at time t after executing `prev_command` since the last state."""
        if self._last_state is None:
            raise RuntimeError("HistoryBuffer.push called before reset(state)")
        s = _check_state(state)
        c = _check_command(prev_command)
        t = float(t)
        if not t > self._last_t:
            raise ValueError(f"time must increase: pushed t={t} after t={self._last_t}")
        self._frames.append(_frame(self._last_t, t, self._last_state, s, c))
        self._last_t = t
        self._last_state = s

    def features(self) -> np.ndarray:
        if self._last_state is None:
            raise RuntimeError("HistoryBuffer.features called before reset(state)")
        return np.concatenate(list(self._frames)).astype(np.float32)
