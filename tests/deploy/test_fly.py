"""The exported pilot in singer's Gymnasium env: its segmenter as the env's heatmap backend."""

import numpy as np

from deploy_helpers import HEIGHT, QUERIES, WIDTH
from singer.deploy import Pilot
from singer.deploy.fly import PilotHeatmaps


def test_pilot_flies_the_gym_env(random_pilot):
    from singer.sim.gym import NavEnv

    pilot = Pilot.from_dir(random_pilot[0])
    env = NavEnv(width=WIDTH, height=HEIGHT, heatmap_backend=PilotHeatmaps(pilot), query=QUERIES[0], max_time_s=2.0)
    obs, info = env.reset(seed=3)
    pilot.reset(obs["state"], 0.0)
    steps, t = 0, 0.0
    positions = [obs["state"][:3].copy()]
    while True:
        command = pilot.act(obs["image"], obs["state"], info["query"], t)
        # the env observed this frame through the same pilot; its centroid features are
        # singer.perception's, the pilot's its own port: the same bits
        np.testing.assert_array_equal(pilot.last_heatmap, obs["heatmap"])
        np.testing.assert_array_equal(pilot.last_centroid, obs["centroid"])
        assert env.action_space.contains(command.astype(np.float32))
        obs, reward, terminated, truncated, info = env.step(command)
        steps += 1
        t += 0.05
        positions.append(obs["state"][:3].copy())
        assert np.isfinite(reward)
        if terminated or truncated or steps == 10:
            break
    assert steps >= 2 and np.linalg.norm(positions[-1] - positions[0]) > 1e-3
