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

import numpy as np

from singer.sim import frames
from singer.sim.camera import Camera
from singer.sim.dynamics import QuadParams, saturate, step as dynamics_step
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
    outcome: str | None       # set on the step that ends the episode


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


def target_radius(scene: Scene, target: Target, percentile: float = 95.0) -> float:
    """Size of the target object: a percentile of its Gaussians' distances from the centroid."""
    mask = np.asarray(scene.labels) == target.label_id
    if not np.any(mask):
        return 0.0
    d = np.linalg.norm(np.asarray(scene.means, dtype=np.float64)[mask] - np.asarray(target.centroid), axis=1)
    return float(np.percentile(d, percentile))


class Episode:
    """A drone flight toward `target` in `scene`; `observe()` then `step(u)` until `done`."""

    def __init__(self, scene: Scene, target: Target, start_state, *, field, camera: Camera,
                 renderer=None, params: QuadParams = QuadParams(), max_steps: int = 300,
                 rng: np.random.Generator | None = None, sensor_noise_std: float = 0.0,
                 model_noise_std: float = 0.0, success_distance: float = 2.0,
                 collision_radius: float = 0.15, out_of_sight_steps: int | None = None,
                 settle_steps: int | None = frames.CONTROL_HZ, settle_speed: float = 0.2,
                 occlusion_margin: float = 0.3, los_resolution: float = 0.05,
                 los_clearance: float = 0.05):
        start = np.asarray(start_state, dtype=np.float64).reshape(-1)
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
        if renderer is not None and getattr(renderer, "camera", camera) != camera:
            raise ValueError("the renderer's camera differs from the episode's camera")

        self.scene = scene
        self.target = target
        self.field = field
        self.camera = camera
        self.renderer = renderer
        self.params = params
        self.max_steps = int(max_steps)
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
        self._outcome: str | None = None
        self._settled = 0
        self._unseen = 0
        self._frame = None
        self._frame_step = -1
        self._state = start
        self._states = [start.copy()]
        self._observed = [self._noisy(start)]
        self._commands: list[np.ndarray] = []
        collision, distance, in_view = self._evaluate(start)
        self._distances = [distance]
        self._in_view = [in_view]
        self._collisions = [collision]
        if collision:
            # A start inside an obstacle is an immediate collision, not an error: randomized
            # starts are sampled in bulk and each failure should be counted, not crash a batch.
            self._finish("collision")

    # ------------------------------------------------------------------ queries
    def _noisy(self, state: np.ndarray) -> np.ndarray:
        if self.sensor_noise_std <= 0:
            return state.copy()
        noisy = state.copy()
        noisy[:6] += self.rng.normal(0.0, self.sensor_noise_std, size=6)
        return noisy

    def target_in_view(self, state: np.ndarray) -> bool:
        cam_pos, r_wc = frames.camera_pose(state)
        if not self.camera.in_view(self.centroid, cam_pos, r_wc):
            return False
        return self.line_of_sight(cam_pos)

    def line_of_sight(self, cam_pos: np.ndarray) -> bool:
        """Whether the segment camera -> centroid is free of the scene outside the target."""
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

    def _evaluate(self, state: np.ndarray) -> tuple[bool, float, bool]:
        p = state[frames.POS]
        collision = bool(self.field.collides(p, radius=self.collision_radius))
        distance = float(np.linalg.norm(p - self.centroid))
        return collision, distance, self.target_in_view(state)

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
        """Apply command u (4,) for one control period."""
        if self.done:
            raise RuntimeError(f"episode is over ({self._outcome} after {self.step_count} steps); start a new one")
        u = saturate(u)
        x = dynamics_step(self._state, u, self.params, model_noise_std=self.model_noise_std, rng=self.rng)
        self._state = x
        self.step_count += 1
        collision, distance, in_view = self._evaluate(x)
        self._states.append(x.copy())
        self._observed.append(self._noisy(x))
        self._commands.append(u)
        self._distances.append(distance)
        self._in_view.append(in_view)
        self._collisions.append(collision)

        at_goal = in_view and distance <= self.success_distance
        speed = float(np.linalg.norm(x[frames.VEL]))
        self._settled = self._settled + 1 if (at_goal and speed < self.settle_speed) else 0
        self._unseen = 0 if in_view else self._unseen + 1
        if collision:
            self._finish("collision")
        elif self.settle_steps is not None and self._settled >= self.settle_steps:
            self._finish("success")
        elif self.out_of_sight_steps is not None and self._unseen >= self.out_of_sight_steps:
            self._finish("out_of_sight")
        elif self.step_count >= self.max_steps:
            self._finish(self._final_outcome(at_goal, in_view))
        return StepInfo(t=self.t, step=self.step_count, collision=collision, distance=distance,
                        target_in_view=in_view, done=self.done, outcome=self._outcome)

    @staticmethod
    def _final_outcome(at_goal: bool, in_view: bool) -> str:
        if at_goal:
            return "success"
        return "timeout" if in_view else "out_of_sight"

    def _finish(self, outcome: str):
        self.done = True
        self._outcome = outcome

    @property
    def outcome(self) -> str | None:
        """One of OUTCOMES once the episode is done, else None."""
        return self._outcome

    @property
    def final_distance(self) -> float:
        return self._distances[-1]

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
        )
