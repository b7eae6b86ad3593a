"""singer.sim.gym: the Gymnasium env and vector env on the embedded room (small images)."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from singer.sim import frames
from singer.sim import gym as nav

SMALL = dict(width=32, height=18)
HOVER = np.array([frames.HOVER_THRUST, 0.0, 0.0, 0.0], np.float32)
FALL = np.array([0.0, 0.0, 0.0, 0.0], np.float32)          # no thrust: drops to the floor
CLOCK = np.array([4.80, 5.96, 1.70])                        # the green clock's centroid (room docs)
NEAR_CLOCK = frames.hover_state([4.8, 4.6, 1.4], yaw=np.pi / 2)  # 1.4 m south of it, facing it


def _check_obs(obs, space, batch=None):
    lead = () if batch is None else (batch,)
    h, w = space["image"].shape[:2]
    assert set(obs) == set(nav.OBSERVATION_KEYS)
    assert obs["image"].shape == (*lead, h, w, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (*lead, 10) and obs["state"].dtype == np.float32
    assert obs["heatmap"].shape == (*lead, h, w) and obs["heatmap"].dtype == np.float32
    assert obs["centroid"].shape == (*lead, 4) and obs["centroid"].dtype == np.float32
    assert np.all((obs["heatmap"] >= 0) & (obs["heatmap"] <= 1))


def _eq3(in_view, outcome=None):
    r = -1.0 + 0.5 * float(in_view)
    return r + {"success": 1000.0, "collision": -1000.0}.get(outcome, 0.0)


def test_registration_make_and_check_env():
    assert nav.ENV_ID in gymnasium.registry
    nav.register()  # a second registration is a no-op, not an error
    env = gymnasium.make("singer/Nav-v0", **SMALL)
    assert isinstance(env.unwrapped, nav.NavEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the unnormalized action / unbounded state warnings
        check_env(env.unwrapped)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    _check_obs(obs, env.observation_space)
    assert set(info) >= {"outcome", "distance", "target_in_view"} and info["outcome"] is None
    env.close()


def test_defaults_64x36_and_render():
    env = nav.NavEnv(render_mode="rgb_array")
    assert env.observation_space["image"].shape == (36, 64, 3)
    assert env.action_space.shape == (4,)
    assert np.allclose(env.action_space.low, [0, -frames.RATE_BOUND, -frames.RATE_BOUND, -frames.RATE_BOUND])
    assert np.allclose(env.action_space.high, [1, frames.RATE_BOUND, frames.RATE_BOUND, frames.RATE_BOUND])
    obs, info = env.reset(seed=0)
    assert info["query"] in {t.query for t in env.core.scene.targets}
    np.testing.assert_array_equal(env.render(), obs["image"])


def test_hover_near_target_is_in_view_then_success():
    env = nav.NavEnv(query="green clock", **SMALL)
    obs, info = env.reset(seed=0, options={"start_state": NEAR_CLOCK})
    assert info["target_in_view"] and info["distance"] < 2.0
    assert obs["centroid"][3] > 0.5  # the oracle heatmap sees the clock
    rewards = []
    while True:
        obs, r, terminated, truncated, info = env.step(HOVER)
        rewards.append(r)
        if terminated or truncated:
            break
    # Eq. 3 while hovering in view: -1 + 0.5; the settled hover ends it as a success (+1000).
    assert rewards[:-1] == [-0.5] * (len(rewards) - 1)
    assert len(rewards) == frames.CONTROL_HZ  # Episode's default settle_steps
    assert terminated and not truncated and info["outcome"] == "success"
    assert rewards[-1] == pytest.approx(-0.5 + 1000.0)
    with pytest.raises(RuntimeError):
        env.step(HOVER)


def _rollout(envs, actions, steps):
    out = []
    for _ in range(steps):
        out.append(envs.step(actions))
    return out


def test_vector_rollout_rewards_and_next_step_autoreset():
    n, steps = 3, 24
    envs = gymnasium.make_vec("singer/Nav-v0", num_envs=n, vectorization_mode="vector_entry_point",
                              max_time_s=1.0, **SMALL)
    assert isinstance(envs, nav.NavVectorEnv) and envs.num_envs == n
    assert envs.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    actions = np.stack([FALL, HOVER, HOVER])
    obs0, infos0 = envs.reset(seed=11)
    _check_obs(obs0, envs.single_observation_space, batch=n)
    assert envs.observation_space.contains(obs0)
    trace = _rollout(envs, actions, steps)

    done_at = {}
    prev_done = np.zeros(n, bool)
    for k, (obs, rew, term, trunc, infos) in enumerate(trace):
        _check_obs(obs, envs.single_observation_space, batch=n)
        assert rew.shape == (n,) and term.shape == trunc.shape == (n,)
        assert term.dtype == trunc.dtype == bool
        assert infos["distance"].shape == (n,) and infos["_distance"].all()
        for i in range(n):
            if prev_done[i]:
                # Next-step autoreset: the action is ignored, the reset observation comes back.
                assert rew[i] == 0.0 and not term[i] and not trunc[i]
                assert infos["step"][i] == 0 and infos["outcome"][i] is None
                state = obs["state"][i]
                assert np.all(state[3:6] == 0)  # a hover start
                box = envs.unwrapped.core.start_box
                assert np.all(state[:3] >= box[0] - 1e-5) and np.all(state[:3] <= box[1] + 1e-5)
            else:
                assert rew[i] == pytest.approx(_eq3(infos["target_in_view"][i], infos["outcome"][i]))
            if term[i] or trunc[i]:
                done_at.setdefault(i, k)
        prev_done = term | trunc

    # Row 0 (no thrust) crashes into the floor well before the 1 s limit.
    k0 = done_at[0]
    _, rew, term, trunc, infos = trace[k0]
    assert term[0] and not trunc[0] and infos["outcome"][0] == "collision" and k0 < 19
    assert rew[0] == pytest.approx(_eq3(infos["target_in_view"][0]) - 1000.0)
    # Rows 1, 2 (hover, > 2 m away) reach the 20-step limit: truncated, no bonus.
    for i in (1, 2):
        assert done_at[i] == 19
        _, rew, term, trunc, infos = trace[19]
        assert trunc[i] and not term[i] and infos["outcome"][i] in ("timeout", "out_of_sight")
        assert rew[i] == pytest.approx(_eq3(infos["target_in_view"][i]))
    envs.close()


def test_same_seed_same_trajectory_and_vector_of_one_matches_single_env():
    actions = np.array([[0.0, 0.0, 0.0, 0.0], [0.5, 0.5, -0.3, 1.0]], np.float32)
    kw = dict(max_time_s=0.6, sensor_noise_std=0.01, yaw_noise=0.3, **SMALL)

    def run_vector(seed, num_envs):
        envs = nav.NavVectorEnv(num_envs, **kw)
        obs, _ = envs.reset(seed=seed)
        history = [obs]
        for k in range(16):
            obs, rew, term, trunc, _ = envs.step(np.tile(actions[k % 2], (num_envs, 1)))
            history.append({**obs, "reward": rew, "done": term | trunc})
        return history

    a, b, other = run_vector(5, 2), run_vector(5, 2), run_vector(6, 2)
    for x, y in zip(a, b):
        for key in x:
            np.testing.assert_array_equal(x[key], y[key])
    assert not np.array_equal(a[0]["state"], other[0]["state"])
    assert any(h["done"].any() for h in a[1:])  # the 12-step limit ends episodes mid-rollout

    # The vector env of one is the single env: same seed, same actions, reset() after a done.
    vec = run_vector(5, 1)
    env = nav.NavEnv(**kw)
    obs, _ = env.reset(seed=5)
    single = [obs]
    done = False
    for k in range(16):
        if done:
            obs, _ = env.reset()
            single.append({**obs, "reward": np.zeros(1), "done": np.zeros(1, bool)})
            done = False
            continue
        obs, r, term, trunc, _ = env.step(actions[k % 2])
        done = term or trunc
        single.append({**obs, "reward": np.array([r]), "done": np.array([done])})
    for v, s in zip(vec, single):
        for key in nav.OBSERVATION_KEYS:
            np.testing.assert_array_equal(v[key][0], s[key])
        if "reward" in v:
            np.testing.assert_array_equal(v["reward"], s["reward"])


def test_reset_mask_resets_only_selected_envs():
    envs = nav.NavVectorEnv(2, query="boxes", **SMALL)
    obs, _ = envs.reset(seed=0)
    obs, *_ = envs.step(np.stack([HOVER, FALL]))
    again, infos = envs.reset(options={"reset_mask": np.array([False, True])})
    np.testing.assert_array_equal(again["state"][0], obs["state"][0])
    assert infos["step"].tolist() == [1, 0]
    assert list(infos["query"]) == ["boxes", "boxes"]


def test_bad_options_are_rejected():
    with pytest.raises(ValueError):
        nav.NavEnv(start_region="nowhere", **SMALL)
    with pytest.raises(ValueError):
        nav.NavEnv(query="unicorn", **SMALL)
    env = nav.NavEnv(**SMALL)
    with pytest.raises(ValueError):
        env.reset(seed=0, options={"bogus": 1})
    with pytest.raises(ValueError, match="collision"):
        env.reset(seed=0, options={"start_state": frames.hover_state([0.1, 0.1, 0.1])})


class _Spy:
    """Forwards to `inner`, counting calls; `hide` names attributes it pretends not to have."""

    def __init__(self, inner, hide=()):
        self._inner, self._hide, self.calls = inner, set(hide), {}

    def __getattr__(self, name):
        if name in self._hide:
            raise AttributeError(name)
        value = getattr(self._inner, name)
        if not callable(value):
            return value

        def counted(*args, **kwargs):
            self.calls[name] = self.calls.get(name, 0) + 1
            return value(*args, **kwargs)
        return counted


def test_one_render_and_one_heatmap_call_per_step():
    n = 3
    batched = nav.NavVectorEnv(n, **SMALL)
    reference = nav.NavVectorEnv(n, **SMALL)
    core = batched.unwrapped.core
    core.renderer = _Spy(core.renderer)
    core.backend = _Spy(core.backend)
    a, _ = batched.reset(seed=2)
    b, _ = reference.reset(seed=2)
    for _ in range(4):
        a, *_ = batched.step(np.tile(HOVER, (n, 1)))
        b, *_ = reference.step(np.tile(HOVER, (n, 1)))
    for key in nav.OBSERVATION_KEYS:
        np.testing.assert_array_equal(a[key], b[key])
    assert core.renderer.calls == {"render_states": 5}  # reset + 4 steps, all sub-envs at once
    assert core.backend.calls == {"heatmaps_rows": 5}


def test_vector_env_matches_gymnasium_sync_vector_env_of_single_envs():
    kw = dict(max_time_s=0.5, **SMALL)
    sync = gymnasium.make_vec("singer/Nav-v0", num_envs=3, vectorization_mode="sync", **kw)
    ours = gymnasium.make_vec("singer/Nav-v0", num_envs=3, **kw)  # the vector_entry_point by default
    assert isinstance(ours, nav.NavVectorEnv)
    actions = np.stack([FALL, HOVER, [0.6, 1.0, 0.0, 0.0]]).astype(np.float32)
    a, info_a = sync.reset(seed=4)
    b, info_b = ours.reset(seed=4)
    ended = False
    for k in range(13):
        for key in nav.OBSERVATION_KEYS:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"step {k} {key}")
        assert info_a.keys() == info_b.keys()
        for key in info_a:
            assert info_a[key].dtype == info_b[key].dtype, key
            assert list(info_a[key]) == list(info_b[key]), (k, key)
        a, ra, ta, tra, info_a = sync.step(actions)
        b, rb, tb, trb, info_b = ours.step(actions)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(tra, trb)
        ended |= bool((ta | tra).any())
    assert ended
