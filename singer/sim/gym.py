"""Gymnasium interface: singer's scenes as a `gymnasium.Env` and a batched `VectorEnv`.

Importing this module registers ``singer/Nav-v0``::

    import gymnasium
    import singer.sim.gym  # noqa: F401  (registers the id)

    env = gymnasium.make("singer/Nav-v0")                       # NavEnv
    envs = gymnasium.make_vec("singer/Nav-v0", num_envs=8)      # NavVectorEnv (vector_entry_point)
    # or, without the import: gymnasium.make("singer.sim.gym:singer/Nav-v0")

Both envs run on `NavBatch`, one batched stepping core: per control step (20 Hz) every
sub-env's `Episode` takes its command, then one render call for all sub-envs
(`render_states`), one `heatmaps_rows` call, one
`centroid_features_batch` call - the per-step order of `singer.learn.rollout.fly_policy_batch`
(render -> heatmaps -> centroid features -> policy), with the policy outside. `NavEnv` is a
batch of one, so `NavVectorEnv(num_envs=1)` behaves exactly like it.

Observation (`gymnasium.spaces.Dict`):
    image    (H, W, 3) uint8   RGB rendered from the true state
    state    (10,) float32     the (noisy, when sensor_noise_std > 0) state the policy sees: p, v, q wxyz
    heatmap  (H, W) float32    the query's heatmap in [0, 1] from the perception backend
    centroid (4,) float32      bearing, elevation, size, confidence of the heatmap
Action: Box(4,) float32 - normalized collective thrust in [0, 1] and body rates in
[-RATE_BOUND, RATE_BOUND] rad/s; commands outside are saturated by the dynamics.

Reward (the paper's eq. 3): every step -1 + 0.5 * (target in view after the step); the step
that ends the episode adds +1000 on success and -1000 on a collision. `terminated` on
success, collision, or the optional out-of-sight rule (`out_of_sight_steps`); `truncated`
when the time limit (`max_time_s`) ends an episode without success or collision. Success,
collision and "in view" are `singer.sim.episode.Episode`'s rules (settled hover within
`success_distance` of the centroid with the target in view, or in view and within it at the
time limit). `info`: outcome (None while running, else one of `episode.OUTCOMES`),
distance (m to the target centroid), target_in_view, query, step.

Seeding: `reset(seed=...)` seeds `np_random` (the vector env seeds sub-env i with seed + i,
as gymnasium's SyncVectorEnv does); the query, the start and any sensor/model noise are
drawn from it, so a seed fixes the trajectory. The default scene and its distance field are
built once per process; the renderer and heatmap backend once per env (the text encoder is
the process-wide `get_text_encoder()`).
"""

from __future__ import annotations

import functools
import math
from typing import Any, Sequence

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from singer.sim import frames
from singer.sim.camera import Camera
from singer.sim.collision import DistanceField
from singer.sim.dynamics import QuadParams
from singer.sim.episode import Episode, step_batch
from singer.sim.scene import Scene

ENV_ID = "singer/Nav-v0"

STEP_REWARD = -1.0
IN_VIEW_REWARD = 0.5
SUCCESS_REWARD = 1000.0
COLLISION_REWARD = -1000.0

DEFAULT_SCENE_SEED = 0
DEFAULT_SCENE_DENSITY = 0.3   # of the embedded room: ~19k Gaussians, a few ms per 64x36 frame
DEFAULT_WIDTH = 64
DEFAULT_HEIGHT = 36
DEFAULT_MAX_TIME_S = 15.0
START_ATTEMPTS = 100          # start samples tried before a reset gives up on a colliding region

OBSERVATION_KEYS = ("image", "state", "heatmap", "centroid")


@functools.lru_cache(maxsize=4)
def default_world(seed: int = DEFAULT_SCENE_SEED, density: float = DEFAULT_SCENE_DENSITY) -> tuple[Scene, DistanceField]:
    """The embedded room and its distance field, built once per process per (seed, density)."""
    from singer.sim.room import build_room

    scene = build_room(int(seed), density=float(density))
    return scene, DistanceField.from_scene(scene)


class NavBatch:
    """The batched stepping core behind `NavEnv` and `NavVectorEnv`: `num_envs` episodes,
    reset and stepped by row, observed together (one render, one heatmap, one feature call).

    Options (all keyword):
      scene, field: a `Scene` and its `DistanceField` (None: the embedded room built with
          `scene_seed`/`scene_density`, cached per process; a given scene without a field
          gets one built here).
      query: a target query, a list of queries to sample from, or None (sample from all of
          the scene's targets) - drawn per reset with the env's rng.
      start_region: a key of `scene.start_regions` or a (2, 3) low/high box; starts are
          uniform in it, level, facing the target's centroid, yaw perturbed uniformly by up
          to +-`yaw_noise` rad. Starts that collide are redrawn.
      width, height: camera resolution (the reference intrinsics scaled).
      heatmap_backend: a backend kind for `make_heatmap_backend` ("similarity": the
          privileged oracle, needs no trained weights) or a ready `HeatmapBackend`;
          backend_kwargs go to `make_heatmap_backend`. text_encoder: for the backend (None:
          the process-wide one).
      max_time_s: episode time limit (max_steps = round(max_time_s * CONTROL_HZ)).
      success_distance, collision_radius, settle_steps, settle_speed, out_of_sight_steps,
      sensor_noise_std, model_noise_std, params, episode_kwargs: passed to `Episode`
          (defaults: Episode's).
      render_threads: numba threads of the renderer (1: serial kernels, safe in forked
          workers such as gymnasium's AsyncVectorEnv). Above 1, numba's OpenMP layer shares
          the process's OpenMP thread count with torch, and a render can leave torch on
          `render_threads` threads: set torch's count again after stepping if it matters.
    """

    def __init__(self, num_envs: int, *, scene: Scene | None = None, field: DistanceField | None = None,
                 query: str | Sequence[str] | None = None, start_region: str | np.ndarray = "seen",
                 yaw_noise: float = 0.0, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT,
                 heatmap_backend: Any = "similarity", backend_kwargs: dict | None = None, text_encoder=None,
                 max_time_s: float = DEFAULT_MAX_TIME_S, success_distance: float = 2.0,
                 collision_radius: float = 0.15, settle_steps: int | None = frames.CONTROL_HZ,
                 settle_speed: float = 0.2, out_of_sight_steps: int | None = None,
                 sensor_noise_std: float = 0.0, model_noise_std: float = 0.0,
                 params: QuadParams = QuadParams(), episode_kwargs: dict | None = None,
                 render_threads: int | None = 1, scene_seed: int = DEFAULT_SCENE_SEED,
                 scene_density: float = DEFAULT_SCENE_DENSITY):
        from singer.sim.render import SplatRenderer

        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        if scene is None:
            if field is not None:
                raise ValueError("a distance field was given without its scene")
            scene, field = default_world(scene_seed, scene_density)
        elif field is None:
            field = DistanceField.from_scene(scene)
        self.scene = scene
        self.field = field
        if not scene.targets:
            raise ValueError(f"scene {scene.name!r} has no targets to fly to")

        if query is None:
            self.queries = [t.query for t in scene.targets]
        else:
            self.queries = [query] if isinstance(query, str) else list(query)
            if not self.queries:
                raise ValueError("query: give a query, a non-empty list of queries, or None")
        self._targets = {q: scene.target(q) for q in self.queries}  # UnknownQueryError on a bad one

        if isinstance(start_region, str):
            if start_region not in scene.start_regions:
                known = ", ".join(sorted(scene.start_regions)) or "none"
                raise ValueError(f"scene {scene.name!r} has no start region {start_region!r} (has: {known})")
            box = scene.start_regions[start_region]
        else:
            box = start_region
        box = np.asarray(box, dtype=np.float64)
        if box.shape != (2, 3) or not np.all(np.isfinite(box)) or np.any(box[1] < box[0]):
            raise ValueError(f"start_region must be a (2, 3) low/high box, got {np.asarray(box).tolist()}")
        self.start_box = box
        if not (np.isfinite(yaw_noise) and yaw_noise >= 0):
            raise ValueError(f"yaw_noise must be a finite number >= 0, got {yaw_noise!r}")
        self.yaw_noise = float(yaw_noise)

        if not (np.isfinite(max_time_s) and max_time_s > 0):
            raise ValueError(f"max_time_s must be positive, got {max_time_s!r}")
        self.max_time_s = float(max_time_s)
        self.max_steps = max(1, int(round(self.max_time_s * frames.CONTROL_HZ)))
        self.episode_kwargs = dict(
            params=params, max_steps=self.max_steps, sensor_noise_std=float(sensor_noise_std),
            model_noise_std=float(model_noise_std), success_distance=float(success_distance),
            collision_radius=float(collision_radius), out_of_sight_steps=out_of_sight_steps,
            settle_steps=settle_steps, settle_speed=float(settle_speed), **(episode_kwargs or {}))

        self.camera = Camera.scaled(int(width), int(height))
        self.renderer = SplatRenderer(scene, self.camera, threads=render_threads)
        if isinstance(heatmap_backend, str):
            from singer.perception.backend import make_heatmap_backend
            from singer.perception.text import get_text_encoder

            encoder = text_encoder
            if encoder is None and heatmap_backend != "clipseg":
                encoder = get_text_encoder()
            self.backend = make_heatmap_backend(heatmap_backend, label_names=scene.label_names,
                                                text_encoder=encoder, **(backend_kwargs or {}))
        else:
            self.backend = heatmap_backend
        self._needs_weights = bool(getattr(self.backend, "needs_label_weights", False))

        h, w = self.camera.height, self.camera.width
        state_high = np.full(frames.STATE_DIM, np.inf, np.float32)
        state_high[frames.QUAT] = 1.0
        self.single_observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (h, w, 3), np.uint8),
            "state": spaces.Box(-state_high, state_high, (frames.STATE_DIM,), np.float32),
            "heatmap": spaces.Box(0.0, 1.0, (h, w), np.float32),
            "centroid": spaces.Box(np.array([-1, -1, 0, 0], np.float32), np.ones(4, np.float32), (4,), np.float32),
        })
        lo, hi = frames.THRUST_BOUNDS
        self.single_action_space = spaces.Box(
            np.array([lo, -frames.RATE_BOUND, -frames.RATE_BOUND, -frames.RATE_BOUND], np.float32),
            np.array([hi, frames.RATE_BOUND, frames.RATE_BOUND, frames.RATE_BOUND], np.float32),
            (frames.INPUT_DIM,), np.float32)

        n = self.num_envs
        self.episodes: list[Episode | None] = [None] * n
        self.row_queries: list[str] = [self.queries[0]] * n
        self.distance = np.zeros(n, np.float64)
        self.in_view = np.zeros(n, bool)
        self.outcome = np.full(n, None, dtype=object)
        self.last_images: np.ndarray | None = None

    # ------------------------------------------------------------------ reset
    def _sample_start(self, rng: np.random.Generator, centroid: np.ndarray) -> np.ndarray:
        position = rng.uniform(self.start_box[0], self.start_box[1])
        d = centroid - position
        yaw = math.atan2(d[1], d[0]) + self.yaw_noise * rng.uniform(-1.0, 1.0)
        return frames.hover_state(position, yaw)

    def reset_rows(self, rows: Sequence[int], rngs: Sequence[np.random.Generator],
                   options: dict | None = None) -> None:
        """Start a new episode in each row of `rows`, drawing from that row's rng.

        options: "query" (this episode's target query), "start_state" ((10,) start; no sampling).
        """
        options = dict(options or {})
        unknown = set(options) - {"query", "start_state"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: query, start_state")
        for i, rng in zip(rows, rngs):
            if options.get("query") is not None:
                query = options["query"]
                target = self._targets.get(query) or self.scene.target(query)
            else:
                query = self.queries[int(rng.integers(len(self.queries)))] if len(self.queries) > 1 else self.queries[0]
                target = self._targets[query]
            centroid = np.asarray(target.centroid, dtype=np.float64)
            fixed = options.get("start_state")
            attempts = 1 if fixed is not None else START_ATTEMPTS
            for _ in range(attempts):
                start = np.asarray(fixed, dtype=np.float64) if fixed is not None else self._sample_start(rng, centroid)
                # A start in collision ends its Episode at once: draw another.
                episode = Episode(self.scene, target, start, field=self.field, camera=self.camera,
                                  rng=rng, **self.episode_kwargs)
                if not episode.done:
                    break
            if episode.done:
                if fixed is not None:
                    raise ValueError(f"start_state {np.asarray(fixed).tolist()} is in collision")
                raise RuntimeError(f"no collision-free start in {START_ATTEMPTS} samples of the start "
                                   f"region {self.start_box.tolist()}")
            log = episode.log()
            self.episodes[i] = episode
            self.row_queries[i] = query
            self.distance[i] = float(log.distances[-1])
            self.in_view[i] = bool(log.in_view[-1])
            self.outcome[i] = None

    # ------------------------------------------------------------------ step
    def step_rows(self, rows: Sequence[int], actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control step of the episodes in `rows` with actions (len(rows), 4): rewards
        (eq. 3), terminated and truncated, one per row."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        actions = np.asarray(actions, dtype=np.float64).reshape(rows.size, frames.INPUT_DIM)
        rewards = np.zeros(rows.size, np.float64)
        terminated = np.zeros(rows.size, bool)
        truncated = np.zeros(rows.size, bool)
        for i in rows:
            episode = self.episodes[i]
            if episode is None:
                raise RuntimeError("call reset() before step()")
            if episode.done:
                raise RuntimeError(f"sub-env {i} is done ({episode.outcome}); reset it before stepping")
        # One compiled call steps every row (dynamics, collision, line of sight).
        infos = step_batch([self.episodes[i] for i in rows], actions)
        for k, (i, info) in enumerate(zip(rows, infos)):
            reward = STEP_REWARD + IN_VIEW_REWARD * float(info.target_in_view)
            if info.done:
                if info.outcome == "success":
                    reward += SUCCESS_REWARD
                elif info.outcome == "collision":
                    reward += COLLISION_REWARD
                ended_by_rule = info.outcome in ("success", "collision") or \
                    (info.outcome == "out_of_sight" and info.step < self.max_steps)
                terminated[k] = ended_by_rule
                truncated[k] = not ended_by_rule
            rewards[k] = reward
            self.distance[i] = info.distance
            self.in_view[i] = info.target_in_view
            self.outcome[i] = info.outcome
        return rewards, terminated, truncated

    # ------------------------------------------------------------------ observe
    def observe(self) -> dict[str, np.ndarray]:
        """Observations of all rows, batched (fresh arrays): one render call, one heatmap
        call, one centroid-feature call."""
        from singer.perception.features import centroid_features_batch

        if any(e is None for e in self.episodes):
            raise RuntimeError("call reset() before observing")
        obs = [e.observe() for e in self.episodes]
        true_states = np.stack([o.true_state for o in obs])
        states = np.stack([o.state for o in obs]).astype(np.float32)
        batch = self.renderer.render_states(true_states, labels=self._needs_weights)
        rgb = np.clip(np.rint(batch.rgb * 255.0), 0, 255).astype(np.uint8)  # as Frame.rgb_uint8
        weights = batch.label_weights if self._needs_weights else None
        heat = self.backend.heatmaps_rows(rgb, weights, self.row_queries)
        heat = np.clip(np.asarray(heat, dtype=np.float32), 0.0, 1.0)
        feats = centroid_features_batch(heat).astype(np.float32)
        space = self.single_observation_space["centroid"]
        np.clip(feats, space.low, space.high, out=feats)
        self.last_images = rgb
        return {"image": rgb.copy(), "state": states, "heatmap": heat, "centroid": feats}

    def row_info(self, i: int) -> dict[str, Any]:
        episode = self.episodes[i]
        return {"outcome": self.outcome[i], "distance": float(self.distance[i]),
                "target_in_view": bool(self.in_view[i]), "query": self.row_queries[i],
                "step": int(episode.step_count) if episode is not None else 0}

    def infos(self) -> dict[str, np.ndarray]:
        """Vector-env infos: one array per key and a `_key` mask (every row has every key)."""
        n = self.num_envs
        out: dict[str, np.ndarray] = {
            "outcome": self.outcome.copy(),
            "distance": self.distance.copy(),
            "target_in_view": self.in_view.copy(),
            "query": np.array(self.row_queries, dtype=object),
            "step": np.array([e.step_count if e is not None else 0 for e in self.episodes], np.int64),
        }
        for key in list(out):
            out["_" + key] = np.ones(n, bool)
        return out


_METADATA = {"render_modes": ["rgb_array"], "render_fps": frames.CONTROL_HZ}


class NavEnv(gymnasium.Env):
    """``singer/Nav-v0``: fly to a language-specified target in a Gaussian-splat scene.

    `NavEnv(render_mode=None, **options)`; options are `NavBatch`'s (scene, field, query,
    start_region, yaw_noise, width, height, heatmap_backend, backend_kwargs, text_encoder,
    max_time_s, success/collision settings, render_threads, scene_seed, scene_density).
    `reset(seed=None, options={"query": ..., "start_state": ...})`. render_mode
    "rgb_array": `render()` returns the last camera image.
    """

    metadata = _METADATA

    def __init__(self, render_mode: str | None = None, **options):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.core = NavBatch(1, **options)
        self.observation_space = self.core.single_observation_space
        self.action_space = self.core.single_action_space

    @property
    def episode(self) -> Episode | None:
        """The current `Episode` (its log has the true states, commands, distances)."""
        return self.core.episodes[0]

    @property
    def max_steps(self) -> int:
        return self.core.max_steps

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.core.reset_rows([0], [self.np_random], options)
        obs = self.core.observe()
        return {k: v[0] for k, v in obs.items()}, self.core.row_info(0)

    def step(self, action):
        rewards, terminated, truncated = self.core.step_rows([0], np.asarray(action)[None])
        obs = self.core.observe()
        return ({k: v[0] for k, v in obs.items()}, float(rewards[0]), bool(terminated[0]),
                bool(truncated[0]), self.core.row_info(0))

    def render(self):
        if self.render_mode != "rgb_array" or self.core.last_images is None:
            return None
        return self.core.last_images[0].copy()


class NavVectorEnv(VectorEnv):
    """`num_envs` ``singer/Nav-v0`` sub-envs stepped in one batch (gymnasium VectorEnv
    conventions: batched arrays, `infos` as one dict of arrays with `_key` masks, next-step
    autoreset: the step after a sub-env ends ignores its action and returns its reset
    observation with reward 0 and terminated = truncated = False).

    `NavVectorEnv(num_envs, render_mode=None, **options)`, options as `NavEnv`'s.
    `reset(seed=int | list | None, options=None)`: sub-env i gets seed + i; options as
    `NavEnv.reset`'s plus "reset_mask" ((num_envs,) bool: reset only those sub-envs).
    """

    metadata = {**_METADATA, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, render_mode: str | None = None, **options):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.core = NavBatch(num_envs, **options)
        self.num_envs = self.core.num_envs
        self.single_observation_space = self.core.single_observation_space
        self.single_action_space = self.core.single_action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.np_randoms: list[np.random.Generator | None] = [None] * self.num_envs
        self._autoreset = np.zeros(self.num_envs, bool)

    @property
    def episodes(self) -> list[Episode | None]:
        return self.core.episodes

    @property
    def max_steps(self) -> int:
        return self.core.max_steps

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict | None = None):
        n = self.num_envs
        if seed is None:
            seeds = [None] * n
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(n)]
            self._np_random, self._np_random_seed = gymnasium.utils.seeding.np_random(int(seed))
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"reset got {len(seeds)} seeds for {n} sub-envs")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        mask = np.ones(n, bool) if mask is None else np.asarray(mask, dtype=bool).reshape(n)
        rows = np.flatnonzero(mask)
        for i in rows:
            if seeds[i] is not None or self.np_randoms[i] is None:
                self.np_randoms[i], _ = gymnasium.utils.seeding.np_random(seeds[i])
        self.core.reset_rows(rows, [self.np_randoms[i] for i in rows], options)
        self._autoreset[rows] = False
        return self.core.observe(), self.core.infos()

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, frames.INPUT_DIM)
        rewards = np.zeros(self.num_envs, np.float64)
        terminated = np.zeros(self.num_envs, bool)
        truncated = np.zeros(self.num_envs, bool)
        restart = np.flatnonzero(self._autoreset)
        running = np.flatnonzero(~self._autoreset)
        if running.size:
            r, te, tr = self.core.step_rows(running, actions[running])
            rewards[running], terminated[running], truncated[running] = r, te, tr
        if restart.size:
            self.core.reset_rows(restart, [self.np_randoms[i] for i in restart])
        obs = self.core.observe()
        self._autoreset = terminated | truncated
        return obs, rewards, terminated, truncated, self.core.infos()

    def render(self):
        if self.render_mode != "rgb_array" or self.core.last_images is None:
            return None
        return tuple(img.copy() for img in self.core.last_images)


def register() -> None:
    """Register ``singer/Nav-v0`` (NavEnv, with NavVectorEnv as its vector entry point); a
    second call is a no-op."""
    if ENV_ID in gymnasium.registry:
        return
    gymnasium.register(id=ENV_ID, entry_point=f"{__name__}:NavEnv",
                       vector_entry_point=f"{__name__}:NavVectorEnv")


register()
