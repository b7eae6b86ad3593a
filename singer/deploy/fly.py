"""An exported pilot flown in singer's simulator: the evaluation's flights, with the ONNX runtime
where the evaluation has torch (`singer fly --pilot DIR`).

The simulator's side, not the vehicle's: this module imports `singer.sim` and `singer.learn`
(numba, no torch), and `singer.deploy` does not import it. A batch flies in lockstep as
`singer.learn.rollout.fly_policy_batch` flies it: per control step one render of the running
drones, one `Pilot.step` (segmenter, centroid features, colour map, SV-Net) and one compiled
`step_batch`. That loop is not reused because it is built around the torch runtime; what its
results hold for the episodes table is computed here the same way, from the same `Episode`.
"""

from __future__ import annotations

import numpy as np

from singer.deploy.pilot import Pilot


class PilotHeatmaps:
    """The pilot's segmenter as a heatmap backend (`singer.perception.backend.HeatmapBackend`'s
    interface, by duck typing): the Gymnasium env (`singer.sim.gym.NavEnv(heatmap_backend=...)`)
    then observes the exported segmenter's maps and the features computed from them."""

    kind = "onnx"
    needs_label_weights = False
    needs_rgb = True

    def __init__(self, pilot: Pilot) -> None:
        self.pilot = pilot

    def heatmaps(self, rgb, label_weights, query: str) -> np.ndarray:
        return self.pilot.heatmaps(rgb, query)

    def heatmaps_rows(self, rgb, label_weights, queries) -> np.ndarray:
        return self.pilot.heatmaps(rgb, list(queries))


def fly_batch(pilot: Pilot, jobs: list, scene, field, renderer) -> list[dict]:
    """Fly `jobs` (`singer.learn.jobs.PolicyJob`s of one world) in lockstep with `pilot`; one
    result per job with the fields `singer.learn.evaluation.EpisodeTable.add` reads."""
    from singer.learn.jobs import episode_for, reference_steps, start_state
    from singer.learn.protocols import trace_columns
    from singer.sim.dynamics import QuadParams
    from singer.sim.episode import step_batch

    size = len(jobs)
    if size == 0:
        return []
    episodes, factors = [], []
    for job in jobs:
        start, mass_factor, thrust_factor = start_state(job)
        plant = QuadParams(mass_factor=mass_factor, thrust_factor=thrust_factor)
        episodes.append(episode_for(job, scene, field, renderer.camera, start, plant))
        factors.append((mass_factor, thrust_factor))
    queries = [job.query for job in jobs]
    histories = [pilot.new_history() for _ in range(size)]
    last_command: list[np.ndarray | None] = [None] * size
    observations = [ep.observe() for ep in episodes]
    states = np.stack([o.state for o in observations])
    true_states = np.stack([o.true_state for o in observations])
    ts = np.array([o.t for o in observations])
    times: list[list[float]] = [[] for _ in range(size)]
    flown: list[list[np.ndarray]] = [[] for _ in range(size)]
    for i in range(size):
        histories[i].reset(states[i], ts[i])
    active = np.array([not ep.done for ep in episodes])
    while active.any():
        rows = np.flatnonzero(active)
        batch = renderer.render_states(true_states[rows], labels=False)
        rgb = np.clip(np.rint(batch.rgb * 255.0), 0, 255).astype(np.uint8)  # as the rollout's frames
        for i in rows:
            if times[i]:  # the first step's history is the reset's
                histories[i].push(ts[i], states[i], last_command[i])
        out = pilot.step(rgb, states[rows], [queries[i] for i in rows],
                         np.stack([histories[i].features() for i in rows]))
        for k, i in enumerate(rows):
            last_command[i] = out["command"][k]
            times[i].append(float(ts[i]))
            flown[i].append(true_states[i].copy())
        infos = step_batch([episodes[i] for i in rows], out["command"])
        for i, info in zip(rows, infos):
            if info.done:
                active[i] = False
            else:
                obs = episodes[i].observe()
                states[i], true_states[i], ts[i] = obs.state, obs.true_state, obs.t
    results = []
    for job, ep, steps_true, (mass_factor, thrust_factor) in zip(jobs, episodes, flown, factors):
        log = ep.log()
        decided = int(ep.decided_step)
        window = slice(0, decided + 1)  # the states up to the decision, as the rollout's logs count them
        in_view, distances = log.in_view[window], log.distances[window]
        seen = np.flatnonzero(in_view)
        result = {"outcome": ep.outcome, "final_distance": float(ep.final_distance), "decided_steps": decided,
                  "true_states": np.asarray(steps_true).reshape(-1, 10), "declared": False,
                  "first_in_view_s": float(log.times[seen[0]]) if seen.size else float("nan"),
                  "ever_at_target": bool(np.any(in_view & (distances <= ep.success_distance))),
                  "path_length_m": float(np.linalg.norm(np.diff(log.states[window, :3], axis=0), axis=1).sum()),
                  "mass_factor": mass_factor, "thrust_factor": thrust_factor}
        result.update(trace_columns(ep.trace(), reference_steps(job), float(ep.target.r1)))
        results.append(result)
    return results


def fly_jobs(pilot: Pilot, jobs: list, batch_size: int = 32, progress=None) -> list[dict]:
    """`fly_batch` over fixed batches (`singer.learn.jobs.group_jobs`: membership a function of
    the jobs' identities, as the evaluation's); results in job order. `progress(done, total)`
    is called after each batch."""
    from singer.learn.jobs import group_jobs, ungroup
    from singer.learn.world import load_field, load_renderer, load_scene

    groups, indices = group_jobs(jobs, batch_size)
    results = []
    for k, group in enumerate(groups):
        world = group[0].world
        width, height = group[0].image_size
        renderer = load_renderer(world.ply, world.meta, int(width), int(height))
        results.append(fly_batch(pilot, group, load_scene(world.ply, world.meta), load_field(world.field), renderer))
        if progress is not None:
            progress(k + 1, len(groups))
    return ungroup(results, indices)
