"""One flight toward a target: the episode API that expert rollouts, DAgger and evaluation share.

An episode starts at a given state, takes one command per control period (20 Hz; the
command is saturated and held for 5 RK4 steps of the dynamics), and reports after every
step whether the drone collided, how far it is from the target's centroid and whether the
target is in view. It ends

- on a collision (distance-field clearance < `collision_radius`, or leaving the bounds;
  checked at every control step, 5 cm apart at 1 m/s, far thinner than the 0.3 m band
  around a surface where clearance is below the radius);
- when the drone has settled at the goal: within `success_distance` of the centroid, the
  target in view and speed below `settle_speed` for `settle_steps` consecutive steps
  (default 1 s), because nothing that happens after a stable hover at the goal changes the
  paper's success criterion, and stopping saves rendering;
- when the target has been out of view for `out_of_sight_steps` consecutive steps (None,
  the default, never ends an episode for that);
- at `max_steps`.

Those rules decide the outcome. With `min_steps`, a flight whose outcome is decided (settled,
out of sight, at `max_steps`) flies on, unless it collides or the policy declares, until it has
flown `min_steps` steps: its per-state `trace()` then covers a horizon another judgement asks
for (`singer.learn.protocols`: the reference code's horizon may be longer than the settle, and a
drone settled inside 2 m may still have to come within a smaller radius). The outcome,
`final_distance` and `decided_step` stay those of the decision.

Outcome, from the final state (the paper: target in the final field of view and within 2 m):
"collision" if it collided; else "success" when the final state is within
`success_distance` of the centroid with the target in view; else "out_of_sight" when the
target is not in view (near or far); else "timeout" (in view but too far).

"Target in view": the centroid projects inside the image, in front of the camera, and the
straight line from the camera to the centroid is free of the scene. The line is sampled in
the distance field every `los_resolution` metres; a sample with clearance below
`los_clearance` is an occluder unless it lies within the target's own radius (the 95th
percentile distance of its Gaussians from the centroid) plus `occlusion_margin` of the
centroid. The distance field is used even when frames are rendered, so an outcome does not
depend on whether the episode rendered images.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numba
import numpy as np

from singer.sim import frames
from singer.sim.camera import Camera
from singer.sim.collision import clearance_jit
from singer.sim.dynamics import _NO_DISTURBANCE, QuadParams, _rk4_hold, _saturate_core
from singer.sim.scene import Scene, Target

OUTCOMES = ("success", "collision", "timeout", "out_of_sight")


@dataclass
class Observation:
    t: float                  # s since the start
    step: int                 # control steps taken so far
    state: np.ndarray         # (10,) what the policy may see: sensor noise on p and v
    true_state: np.ndarray    # (10,) the simulator's state
    frame: object | None      # singer.sim.render.Frame from the onboard camera, or None


@dataclass
class StepInfo:
    t: float
    step: int
    collision: bool
    distance: float           # m, drone position to the target centroid
    target_in_view: bool
    done: bool
    outcome: str | None       # set from the step that decides it (the one that ends the episode, unless it flies on)


@dataclass
class EpisodeLog:
    """Everything an episode did, for logging (row k of the per-step arrays = after step k)."""

    times: np.ndarray            # (T+1,) s
    states: np.ndarray           # (T+1, 10) true states, the start included
    observed_states: np.ndarray  # (T+1, 10) the noisy states the policy saw
    commands: np.ndarray         # (T, 4) commands as applied (saturated)
    distances: np.ndarray        # (T+1,) m
    in_view: np.ndarray          # (T+1,) bool
    collisions: np.ndarray       # (T+1,) bool
    speeds: np.ndarray           # (T+1,) m/s, as the settle rule saw them
    clearances: np.ndarray       # (T+1,) m, distance-field clearance (0 outside the bounds)
    out_of_bounds: np.ndarray    # (T+1,) bool


def target_radius(scene: Scene, target: Target, percentile: float = 95.0) -> float:
    """Size of the target object: a percentile of its Gaussians' distances from the centroid."""
    mask = np.asarray(scene.labels) == target.label_id
    if not np.any(mask):
        return 0.0
    d = np.linalg.norm(np.asarray(scene.means, dtype=np.float64)[mask] - np.asarray(target.centroid), axis=1)
    return float(np.percentile(d, percentile))


# ---------------------------------------------------------------------------- compiled step
# One compiled call advances B episodes: saturation, the RK4 hold, the collision test, the
# distance and the target-in-view test with its line of sight. An episode alone is a batch of
# one through the same code, so its outcome never depends on what it was batched with.
_OFFSET = frames.CAMERA_OFFSET_BODY.copy()
_BODY_FROM_CAMERA = frames.BODY_FROM_CAMERA.copy()


@numba.njit(cache=True)
def _judge(x, flat, fparams, centroid, exclusion, camera, radius, los_resolution, los_clearance):
    """(collision, distance to the centroid, target in view, clearance, out of bounds) at state
    x (10,). Collision: clearance below `radius`, or out of the bounds (clearance is 0 there).

    camera = (fx, fy, cx, cy, width, height, near). In view: the centroid projects inside the
    image in front of the camera, and the segment camera -> centroid, sampled every
    `los_resolution` up to `exclusion` short of the centroid, keeps `los_clearance` wherever
    it lies inside the bounds (bounds do not occlude)."""
    px, py, pz = x[0], x[1], x[2]
    clearance = clearance_jit(flat, fparams, px, py, pz)
    outside = not (fparams[0] <= px <= fparams[3] and fparams[1] <= py <= fparams[4] and fparams[2] <= pz <= fparams[5])
    collision = clearance < radius or outside
    dx0 = px - centroid[0]
    dy0 = py - centroid[1]
    dz0 = pz - centroid[2]
    distance = np.sqrt(dx0 * dx0 + dy0 * dy0 + dz0 * dz0)
    w, qx, qy, qz = x[6], x[7], x[8], x[9]
    r = np.empty((3, 3))
    r[0, 0] = 1 - 2 * (qy * qy + qz * qz)
    r[0, 1] = 2 * (qx * qy - w * qz)
    r[0, 2] = 2 * (qx * qz + w * qy)
    r[1, 0] = 2 * (qx * qy + w * qz)
    r[1, 1] = 1 - 2 * (qx * qx + qz * qz)
    r[1, 2] = 2 * (qy * qz - w * qx)
    r[2, 0] = 2 * (qx * qz - w * qy)
    r[2, 1] = 2 * (qy * qz + w * qx)
    r[2, 2] = 1 - 2 * (qx * qx + qy * qy)
    cam = np.empty(3)
    for i in range(3):
        cam[i] = x[i] + r[i, 0] * _OFFSET[0] + r[i, 1] * _OFFSET[1] + r[i, 2] * _OFFSET[2]
    offset = np.empty(3)
    for i in range(3):
        offset[i] = centroid[i] - cam[i]
    # camera coordinates: (R_wb B)^T offset = B^T (R_wb^T offset)
    body = np.empty(3)
    for j in range(3):
        body[j] = r[0, j] * offset[0] + r[1, j] * offset[1] + r[2, j] * offset[2]
    pc = np.empty(3)
    for j in range(3):
        pc[j] = _BODY_FROM_CAMERA[0, j] * body[0] + _BODY_FROM_CAMERA[1, j] * body[1] + _BODY_FROM_CAMERA[2, j] * body[2]
    if pc[2] <= camera[6]:
        return collision, distance, False, clearance, outside
    u = camera[0] * pc[0] / pc[2] + camera[2]
    v = camera[1] * pc[1] / pc[2] + camera[3]
    if not (0.0 <= u <= camera[4] - 1.0 and 0.0 <= v <= camera[5] - 1.0):
        return collision, distance, False, clearance, outside
    length = np.sqrt(offset[0] * offset[0] + offset[1] * offset[1] + offset[2] * offset[2])
    free_length = length - exclusion
    if free_length <= 0.0:
        return collision, distance, True, clearance, outside
    n = int(np.ceil(free_length / los_resolution)) + 1
    stop = free_length / length
    for k in range(n):
        s = stop * k / (n - 1) if n > 1 else 0.0
        sx = cam[0] + s * offset[0]
        sy = cam[1] + s * offset[1]
        sz = cam[2] + s * offset[2]
        if not (fparams[0] <= sx <= fparams[3] and fparams[1] <= sy <= fparams[4] and fparams[2] <= sz <= fparams[5]):
            continue
        if clearance_jit(flat, fparams, sx, sy, sz) < los_clearance:
            return collision, distance, False, clearance, outside
    return collision, distance, True, clearance, outside


@numba.njit(cache=True)
def _judge_rows(states, flat, fparams, centroids, exclusions, camera, radii, los_resolution, los_clearance,
                collision, distance, in_view, clearance, outside):
    for b in range(states.shape[0]):
        c, d, v, m, o = _judge(states[b], flat, fparams, centroids[b], exclusions[b], camera, radii[b],
                               los_resolution[b], los_clearance[b])
        collision[b] = c
        distance[b] = d
        in_view[b] = v
        clearance[b] = m
        outside[b] = o


@numba.njit(cache=True)
def _advance_rows(states, commands, accel, disturbances, dt, n_sub, flat, fparams, centroids, exclusions,
                  camera, radii, los_resolution, los_clearance, applied, out_states, collision, distance, in_view,
                  clearance, outside):
    """Saturate commands[b], hold it for n_sub RK4 steps of dt (disturbances[b] (n_sub, 3) on
    v'), renormalize q, then judge the new state; for every row b."""
    for b in range(states.shape[0]):
        u = _saturate_core(commands[b])
        applied[b] = u
        out_states[b] = _rk4_hold(states[b], u, dt, n_sub, accel[b], disturbances[b], True)
    _judge_rows(out_states, flat, fparams, centroids, exclusions, camera, radii, los_resolution, los_clearance,
                collision, distance, in_view, clearance, outside)


class Episode:
    """A drone flight toward `target` in `scene`; `observe()` then `step(u)` until `done`."""

    def __init__(self, scene: Scene, target: Target, start_state, *, field, camera: Camera,
                 renderer=None, params: QuadParams = QuadParams(), max_steps: int = 300,
                 rng: np.random.Generator | None = None, sensor_noise_std: float = 0.0,
                 model_noise_std: float = 0.0, success_distance: float = 2.0,
                 collision_radius: float = 0.15, out_of_sight_steps: int | None = None,
                 settle_steps: int | None = frames.CONTROL_HZ, settle_speed: float = 0.2,
                 occlusion_margin: float = 0.3, los_resolution: float = 0.05,
                 los_clearance: float = 0.05, min_steps: int = 0):
        start = np.array(start_state, dtype=np.float64).reshape(-1)  # a copy: the caller's array stays as it was
        if start.shape != (frames.STATE_DIM,) or not np.all(np.isfinite(start)):
            raise ValueError(f"start state must be 10 finite numbers (p, v, q wxyz), got {start_state!r}")
        qn = np.linalg.norm(start[frames.QUAT])
        if not 0.5 < qn < 2.0:
            raise ValueError(f"start quaternion {start[frames.QUAT].tolist()} is not (close to) unit length")
        start[frames.QUAT] /= qn
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        for name, value in (("sensor_noise_std", sensor_noise_std), ("model_noise_std", model_noise_std)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if (sensor_noise_std > 0 or model_noise_std > 0) and rng is None:
            raise ValueError("sensor or model noise needs an rng (np.random.Generator) for reproducibility")
        if not success_distance > 0:
            raise ValueError(f"success_distance must be positive, got {success_distance}")
        if out_of_sight_steps is not None and int(out_of_sight_steps) < 1:
            raise ValueError(f"out_of_sight_steps must be >= 1 or None, got {out_of_sight_steps}")
        if settle_steps is not None and int(settle_steps) < 1:
            raise ValueError(f"settle_steps must be >= 1 or None, got {settle_steps}")
        if int(min_steps) < 0:
            raise ValueError(f"min_steps must be >= 0, got {min_steps}")
        if renderer is not None and getattr(renderer, "camera", camera) != camera:
            raise ValueError("the renderer's camera differs from the episode's camera")

        self.scene = scene
        self.target = target
        self.field = field
        self.camera = camera
        self.renderer = renderer
        self.params = params
        self.max_steps = int(max_steps)
        self.min_steps = int(min_steps)
        self.rng = rng
        self.sensor_noise_std = float(sensor_noise_std)
        self.model_noise_std = float(model_noise_std)
        self.success_distance = float(success_distance)
        self.collision_radius = float(collision_radius)
        self.out_of_sight_steps = None if out_of_sight_steps is None else int(out_of_sight_steps)
        self.settle_steps = None if settle_steps is None else int(settle_steps)
        self.settle_speed = float(settle_speed)
        self.los_resolution = float(los_resolution)
        self.los_clearance = float(los_clearance)
        self.centroid = np.asarray(target.centroid, dtype=np.float64).reshape(3)
        self.exclusion_radius = target_radius(scene, target) + float(occlusion_margin)
        self.control_dt = 1.0 / frames.CONTROL_HZ

        self.step_count = 0
        self.done = False
        self.declared = False             # ended by the policy's own arrival declaration
        self.declared_step: int | None = None
        self._outcome: str | None = None
        self._decided_step: int | None = None
        self._decided_by: str | None = None   # collision | settled | out_of_sight | limit | declared
        self._ended_by: str | None = None     # the same, what ended the flight ("limit" after flying on)
        self._settled = 0
        self._unseen = 0
        self._frame = None
        self._frame_step = -1
        self._state = start
        self._states = [start.copy()]
        self._observed = [self._noisy(start)]
        self._commands: list[np.ndarray] = []
        collision, distance, in_view, clearance, outside = self._evaluate(start)
        self._distances = [distance]
        self._in_view = [in_view]
        self._collisions = [collision]
        self._speeds = [float(np.linalg.norm(start[frames.VEL]))]
        self._clearances = [clearance]
        self._outside = [outside]
        if collision:
            # A start inside an obstacle is an immediate collision, not an error: randomized
            # starts are sampled in bulk and each failure should be counted, not crash a batch.
            self._finish("collision", "collision")

    # ------------------------------------------------------------------ queries
    def _noisy(self, state: np.ndarray) -> np.ndarray:
        if self.sensor_noise_std <= 0:
            return state.copy()
        noisy = state.copy()
        noisy[:6] += self.rng.normal(0.0, self.sensor_noise_std, size=6)
        return noisy

    def target_in_view(self, state: np.ndarray) -> bool:
        return self._evaluate(np.asarray(state, dtype=np.float64))[2]

    def line_of_sight(self, cam_pos: np.ndarray) -> bool:
        """Whether the segment camera -> centroid is free of the scene outside the target (the
        same samples as the compiled test in `_judge`, here in numpy, for inspection)."""
        offset = self.centroid - cam_pos
        length = float(np.linalg.norm(offset))
        free_length = length - self.exclusion_radius
        if free_length <= 0:
            return True
        n = int(np.ceil(free_length / self.los_resolution)) + 1
        s = np.linspace(0.0, free_length / length, n)[:, None]
        samples = cam_pos + s * offset
        # Bounds do not occlude (the field reports 0 outside them): only scene points do.
        inside = self.field.in_bounds(samples)
        clearance = self.field.clearance(samples[inside])
        return bool(np.all(clearance >= self.los_clearance))

    def _camera_params(self) -> np.ndarray:
        c = self.camera
        return np.array([c.fx, c.fy, c.cx, c.cy, c.width, c.height, c.near], dtype=np.float64)

    def _evaluate(self, state: np.ndarray) -> tuple[bool, float, bool, float, bool]:
        """(collision, distance, in view, clearance, out of bounds) at `state`."""
        flat, fparams = self.field.kernel_arrays()
        collision = np.zeros(1, np.bool_)
        distance = np.zeros(1)
        in_view = np.zeros(1, np.bool_)
        clearance = np.zeros(1)
        outside = np.zeros(1, np.bool_)
        _judge_rows(np.ascontiguousarray(state, dtype=np.float64).reshape(1, -1), flat, fparams, self.centroid[None],
                    np.array([self.exclusion_radius]), self._camera_params(), np.array([self.collision_radius]),
                    np.array([self.los_resolution]), np.array([self.los_clearance]), collision, distance, in_view,
                    clearance, outside)
        return bool(collision[0]), float(distance[0]), bool(in_view[0]), float(clearance[0]), bool(outside[0])

    # ------------------------------------------------------------------ API
    @property
    def t(self) -> float:
        return self.step_count * self.control_dt

    @property
    def state(self) -> np.ndarray:
        return self._state.copy()

    def observe(self) -> Observation:
        """The current observation; the frame is rendered once per step, from the true state."""
        frame = None
        if self.renderer is not None:
            if self._frame_step != self.step_count:
                self._frame = self.renderer.render_state(self._state)
                self._frame_step = self.step_count
            frame = self._frame
        return Observation(t=self.t, step=self.step_count, state=self._observed[-1].copy(),
                           true_state=self._state.copy(), frame=frame)

    def step(self, u) -> StepInfo:
        """Apply command u (4,) for one control period (a batch of one: see `step_batch`)."""
        return step_batch([self], np.asarray(u, dtype=np.float64).reshape(1, -1))[0]

    def _model_disturbances(self, n: int) -> np.ndarray:
        if self.model_noise_std > 0:
            return self.rng.normal(0.0, self.model_noise_std, size=(n, 3))
        return np.zeros((n, 3))

    def _record(self, x: np.ndarray, u: np.ndarray, collision: bool, distance: float, in_view: bool,
                clearance: float, outside: bool) -> StepInfo:
        """Book the step the compiled kernel computed: logs, settle / sight counters, ending."""
        self._state = x
        self.step_count += 1
        self._states.append(x.copy())
        self._observed.append(self._noisy(x))
        self._commands.append(u)
        self._distances.append(distance)
        self._in_view.append(in_view)
        self._collisions.append(collision)
        self._clearances.append(clearance)
        self._outside.append(outside)

        at_goal = in_view and distance <= self.success_distance
        speed = float(np.linalg.norm(x[frames.VEL]))
        self._speeds.append(speed)
        self._settled = self._settled + 1 if (at_goal and speed < self.settle_speed) else 0
        self._unseen = 0 if in_view else self._unseen + 1
        if collision:
            # Also after the decision (flying on): the flight ends, the decided outcome stays.
            self._finish("collision", "collision")
        elif self._outcome is None:
            if self.settle_steps is not None and self._settled >= self.settle_steps:
                self._decide("success", "settled")
            elif self.out_of_sight_steps is not None and self._unseen >= self.out_of_sight_steps:
                self._decide("out_of_sight", "out_of_sight")
            elif self.step_count >= self.max_steps:
                self._decide(self._final_outcome(at_goal, in_view), "limit")
        if not self.done and self._outcome is not None and self.step_count >= self.min_steps:
            self._end(self._decided_by if self.step_count == self._decided_step else "limit")
        return StepInfo(t=self.t, step=self.step_count, collision=collision, distance=distance,
                        target_in_view=in_view, done=self.done, outcome=self._outcome)

    @staticmethod
    def _final_outcome(at_goal: bool, in_view: bool) -> str:
        if at_goal:
            return "success"
        return "timeout" if in_view else "out_of_sight"

    def _decide(self, outcome: str, by: str):
        """The outcome is decided (the first decision stands); the flight may still fly on."""
        if self._outcome is None:
            self._outcome, self._decided_by, self._decided_step = outcome, by, self.step_count

    def _end(self, by: str):
        self.done = True
        self._ended_by = by

    def _finish(self, outcome: str, by: str):
        self._decide(outcome, by)
        self._end(by)

    def declare_arrival(self) -> bool:
        """The policy says it is there: the episode ends now, judged as at its time limit
        (success when inside the success distance with the target in view). Returns whether
        the declaration was at the target. `declared` / `declared_step` record it. Once the
        outcome is decided (a flight flying on to `min_steps`), a declaration only ends the flight:
        `declared` stays False and it returns False."""
        if self.done:
            raise RuntimeError("declare_arrival on an episode that has ended")
        if self._outcome is not None:
            self._end("declared")
            return False
        at_target = bool(self._in_view[-1]) and self._distances[-1] <= self.success_distance
        self.declared = True
        self.declared_step = self.step_count
        self._finish(self._final_outcome(at_target, bool(self._in_view[-1])), "declared")
        return at_target

    @property
    def outcome(self) -> str | None:
        """One of OUTCOMES once the episode is done, else None."""
        return self._outcome

    @property
    def final_distance(self) -> float:
        """Distance at the state that decided the outcome (the last one, until decided)."""
        return self._distances[self._decided_step if self._decided_step is not None else -1]

    @property
    def decided_step(self) -> int | None:
        """The state (steps flown) at which the outcome was decided; None while undecided.
        Without `min_steps` it is the last state; flying on, the flight has more."""
        return self._decided_step

    @property
    def ended_by(self) -> str | None:
        """What ended the flight: collision | settled | out_of_sight | declared | limit (the step
        limit, or `min_steps` reached after the decision); None while it flies."""
        return self._ended_by

    @property
    def collided(self) -> bool:
        return self._outcome == "collision"

    def log(self) -> EpisodeLog:
        states = np.asarray(self._states)
        return EpisodeLog(
            times=np.arange(states.shape[0]) * self.control_dt,
            states=states,
            observed_states=np.asarray(self._observed),
            commands=np.asarray(self._commands).reshape(-1, frames.INPUT_DIM),
            distances=np.asarray(self._distances),
            in_view=np.asarray(self._in_view, dtype=bool),
            collisions=np.asarray(self._collisions, dtype=bool),
            speeds=np.asarray(self._speeds),
            clearances=np.asarray(self._clearances),
            out_of_bounds=np.asarray(self._outside, dtype=bool),
        )

    def trace(self) -> dict:
        """What a judgement after the flight needs (`singer.learn.protocols.judge`): per state k
        (after k steps, the start included, to the flight's end) the distance to the centroid,
        whether the target is in view, the yaw error to it (deg, signed: the heading from the
        drone to the centroid minus the body's yaw, in [-180, 180]; the target is to the left
        when positive), the clearance, the collision test, out of bounds and the speed; and
        the flight's own rules: its step limit, success distance, settle rule (0 steps: none)
        and what ended it."""
        states = np.asarray(self._states)
        yaw = frames.quat_to_yaw(states[:, frames.QUAT])
        bearing = np.arctan2(self.centroid[1] - states[:, 1], self.centroid[0] - states[:, 0])
        error = bearing - yaw
        return {"distance_m": np.asarray(self._distances), "in_view": np.asarray(self._in_view, dtype=bool),
                "yaw_error_deg": np.degrees(np.arctan2(np.sin(error), np.cos(error))),
                "clearance_m": np.asarray(self._clearances), "collision": np.asarray(self._collisions, dtype=bool),
                "out_of_bounds": np.asarray(self._outside, dtype=bool), "speed_mps": np.asarray(self._speeds),
                "end": self._ended_by, "horizon_steps": self.max_steps, "success_distance_m": self.success_distance,
                "settle_steps": self.settle_steps or 0, "settle_speed_mps": self.settle_speed}


def step_batch(episodes: Sequence[Episode], commands) -> list[StepInfo]:
    """Step B running episodes with commands (B, 4) in one compiled call: saturation and the
    RK4 hold for every drone, then collision, distance and the in-view / line-of-sight test.

    Each row draws its own model and sensor noise from its own episode's rng, in the order a
    lone `Episode.step` draws it, and the kernel treats rows independently, so an episode's
    trajectory is the same bits whether it steps alone or in any batch. Episodes must share
    one distance field (the scene) and camera; other mixes are stepped group by group.
    """
    episodes = list(episodes)
    commands = np.asarray(commands, dtype=np.float64)
    b = len(episodes)
    if commands.shape != (b, frames.INPUT_DIM):
        raise ValueError(f"step_batch needs commands ({b}, {frames.INPUT_DIM}), got {commands.shape}")
    if b == 0:
        return []
    for ep in episodes:
        if ep.done:
            raise RuntimeError(f"episode is over ({ep.outcome} after {ep.step_count} steps); start a new one")
    if not np.all(np.isfinite(commands)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(commands), axis=1))[0])
        raise ValueError(f"command contains non-finite values: {commands[bad]}")
    groups: dict = {}
    for i, ep in enumerate(episodes):
        groups.setdefault((id(ep.field), ep.camera), []).append(i)
    infos: list = [None] * b
    for rows in groups.values():
        for i, info in zip(rows, _step_group([episodes[i] for i in rows], commands[rows])):
            infos[i] = info
    return infos


def _step_group(episodes: list[Episode], commands: np.ndarray) -> list[StepInfo]:
    b = len(episodes)
    n_sub = frames.STEPS_PER_COMMAND
    first = episodes[0]
    flat, fparams = first.field.kernel_arrays()
    states = np.stack([ep._state for ep in episodes])
    accel = np.array([ep.params.accel_per_thrust for ep in episodes])
    disturbances = np.stack([ep._model_disturbances(n_sub) for ep in episodes]) if any(
        ep.model_noise_std > 0 for ep in episodes) else np.broadcast_to(_NO_DISTURBANCE[:n_sub], (b, n_sub, 3))
    applied = np.empty((b, frames.INPUT_DIM))
    out = np.empty_like(states)
    collision = np.empty(b, np.bool_)
    distance = np.empty(b)
    in_view = np.empty(b, np.bool_)
    clearance = np.empty(b)
    outside = np.empty(b, np.bool_)
    _advance_rows(states, np.ascontiguousarray(commands), accel, np.ascontiguousarray(disturbances),
                  1.0 / frames.SIM_HZ, n_sub, flat, fparams, np.stack([ep.centroid for ep in episodes]),
                  np.array([ep.exclusion_radius for ep in episodes]), first._camera_params(),
                  np.array([ep.collision_radius for ep in episodes]), np.array([ep.los_resolution for ep in episodes]),
                  np.array([ep.los_clearance for ep in episodes]), applied, out, collision, distance, in_view,
                  clearance, outside)
    return [ep._record(out[i], applied[i], bool(collision[i]), float(distance[i]), bool(in_view[i]),
                       float(clearance[i]), bool(outside[i])) for i, ep in enumerate(episodes)]
