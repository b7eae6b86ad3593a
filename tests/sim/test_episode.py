import numpy as np
import pytest

from singer.sim import frames
from singer.sim.camera import Camera
from singer.sim.collision import DistanceField
from singer.sim.dynamics import QuadParams
from singer.sim.episode import Episode
from singer.sim.scene import Scene, Target

BOUNDS = np.array([[0.0, 0.0, 0.0], [8.0, 6.0, 3.0]])
CENTROID = np.array([6.0, 3.0, 1.5])
HOVER = np.array([frames.HOVER_THRUST, 0.0, 0.0, 0.0])


def _sphere(center, radius, n, rng):
    d = rng.normal(size=(n, 3))
    return center + radius * d / np.linalg.norm(d, axis=1, keepdims=True)


def _panel(x, y_range, z_range, spacing=0.03):
    ys, zs = np.meshgrid(np.arange(*y_range, spacing), np.arange(*z_range, spacing))
    return np.stack([np.full(ys.size, x), ys.ravel(), zs.ravel()], axis=1)


@pytest.fixture(scope="module")
def world():
    rng = np.random.default_rng(0)
    target_pts = _sphere(CENTROID, 0.15, 400, rng)
    panel = _panel(3.0, (2.5, 3.5), (0.5, 2.5))
    means = np.vstack([target_pts, panel]).astype(np.float32)
    n = means.shape[0]
    labels = np.concatenate([np.zeros(len(target_pts)), np.ones(len(panel))]).astype(np.int32)
    scene = Scene(
        means=means, log_scales=np.full((n, 3), np.log(0.03), np.float32),
        quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
        opacity_logits=np.full(n, 4.0, np.float32), sh=np.zeros((n, 1, 3), np.float32),
        labels=labels, label_names=["green clock", "panel"], bounds=BOUNDS,
        targets=[Target("green clock", 0, CENTROID, r1=1.5, r2=0.3)])
    field = DistanceField.from_points(means.astype(np.float64), BOUNDS, voxel=0.05)
    return scene, field, Camera.scaled(64, 36)


def facing(position, point):
    d = np.asarray(point) - np.asarray(position)
    return frames.hover_state(position, yaw=float(np.arctan2(d[1], d[0])))


def make(world, start, **kw):
    scene, field, camera = world
    kw.setdefault("max_steps", 40)
    return Episode(scene, scene.targets[0], start, field=field, camera=camera, **kw)


def run(ep, u=HOVER):
    infos = []
    while not ep.done:
        infos.append(ep.step(u))
    return infos


def test_the_start_state_argument_is_not_modified(world):
    # The episode normalizes its own copy of the quaternion; the caller's array (a shared
    # reference state, a list of starts) keeps its bits.
    start = facing([4.5, 3.2, 1.5], CENTROID)
    start[6:10] *= 1.0 + 1e-9
    before = start.copy()
    ep = make(world, start)
    run(ep)
    np.testing.assert_array_equal(start, before)
    assert np.linalg.norm(ep.log().states[0][6:10]) == pytest.approx(1.0, abs=1e-15)


def test_settled_hover_at_the_goal_is_an_early_success(world):
    ep = make(world, facing([4.5, 3.2, 1.5], CENTROID))
    infos = run(ep)
    assert ep.outcome == "success" and len(infos) == 20  # 1 s settled
    assert infos[-1].done and infos[-1].outcome == "success"
    assert all(i.target_in_view and i.distance == pytest.approx(np.hypot(1.5, 0.2)) for i in infos)
    assert ep.final_distance < 2.0


def test_far_and_visible_is_a_timeout(world):
    ep = make(world, facing([1.5, 1.0, 1.5], CENTROID))
    infos = run(ep)
    assert len(infos) == 40 and infos[-1].target_in_view
    assert ep.outcome == "timeout" and ep.final_distance > 4.0


def test_target_behind_the_drone_or_an_obstacle_is_out_of_sight(world):
    behind = make(world, frames.hover_state([4.5, 3.0, 1.5], yaw=np.pi))
    run(behind)
    assert behind.outcome == "out_of_sight" and behind.final_distance < 2.0
    occluded = make(world, facing([1.5, 3.0, 1.5], CENTROID))
    cam_pos, r_wc = frames.camera_pose(occluded.state)
    assert world[2].in_view(CENTROID, cam_pos, r_wc)  # inside the image ...
    assert not occluded.line_of_sight(cam_pos)        # ... but behind the panel
    run(occluded)
    assert occluded.outcome == "out_of_sight"


def test_out_of_sight_steps_ends_early(world):
    ep = make(world, frames.hover_state([4.5, 3.0, 1.5], yaw=np.pi), out_of_sight_steps=5)
    assert len(run(ep)) == 5 and ep.outcome == "out_of_sight"


def test_flying_into_the_panel_is_a_collision(world):
    start = facing([1.8, 3.0, 1.5], CENTROID)
    start[3] = 1.5
    ep = make(world, start)
    infos = run(ep)
    assert ep.outcome == "collision" and infos[-1].collision
    assert len(infos) < 40
    x_hit = ep.state[0]
    assert 2.7 < x_hit < 3.0  # clearance dropped below 0.15 m just in front of the panel


def test_leaving_the_bounds_is_a_collision(world):
    ep = make(world, facing([4.5, 3.0, 2.7], CENTROID))
    run(ep, np.array([0.8, 0.0, 0.0, 0.0]))
    assert ep.outcome == "collision" and ep.state[2] > 2.85


def test_start_inside_an_obstacle_ends_at_once(world):
    ep = make(world, facing([3.0, 3.0, 1.5], CENTROID))
    assert ep.done and ep.outcome == "collision"
    with pytest.raises(RuntimeError, match="over"):
        ep.step(HOVER)


def test_sensor_noise_is_seeded_and_only_touches_the_observation(world):
    start = facing([4.5, 3.2, 1.5], CENTROID)

    def observed(seed):
        ep = make(world, start, rng=np.random.default_rng(seed), sensor_noise_std=0.1, settle_steps=None,
                  max_steps=10)
        obs = [ep.observe()]
        assert ep.observe().state.tolist() == obs[0].state.tolist()  # same step, same draw
        while not ep.done:
            ep.step(HOVER)
            obs.append(ep.observe())
        return ep, obs

    a, obs_a = observed(1)
    b, obs_b = observed(1)
    _, obs_c = observed(2)
    assert [o.state.tolist() for o in obs_a] == [o.state.tolist() for o in obs_b]
    assert obs_a[3].state.tolist() != obs_c[3].state.tolist()
    noise = np.array([o.state - o.true_state for o in obs_a])
    assert 0.03 < noise[:, :6].std() < 0.2 and np.all(noise[:, 6:] == 0)
    assert np.abs(a.log().states[:, :3] - start[:3]).max() < 1e-9  # the plant is unaffected
    assert obs_a[0].frame is None


def test_model_noise_and_mass_factor_move_the_plant(world):
    start = facing([4.5, 3.2, 1.5], CENTROID)
    noisy = make(world, start, rng=np.random.default_rng(3), model_noise_std=0.5, settle_steps=None, max_steps=20)
    run(noisy)
    assert np.linalg.norm(noisy.state[:3] - start[:3]) > 0.01
    heavy = make(world, start, params=QuadParams(mass_factor=1.3), settle_steps=None, max_steps=20)
    run(heavy)
    assert heavy.state[2] < start[2] - 0.3
    with pytest.raises(ValueError, match="rng"):
        make(world, start, sensor_noise_std=0.1)


def test_log_records_the_trajectory(world):
    ep = make(world, facing([4.5, 3.2, 1.5], CENTROID))
    run(ep, np.array([frames.HOVER_THRUST, 0.0, 0.0, 9.0]))  # saturated to 5 rad/s
    log = ep.log()
    steps = ep.step_count
    assert log.states.shape == (steps + 1, 10) and log.commands.shape == (steps, 4)
    assert log.times[-1] == pytest.approx(steps * 0.05)
    np.testing.assert_allclose(log.commands[:, 3], 5.0)
    assert log.in_view.shape == log.distances.shape == log.collisions.shape == (steps + 1,)
    assert log.in_view[0] and not log.in_view.all()  # spinning turns the target out of view


def test_renders_frames_once_per_step(world):
    from singer.sim.render import SplatRenderer
    scene, _, camera = world
    renderer = SplatRenderer(scene, camera)
    ep = make(world, facing([4.5, 3.2, 1.5], CENTROID), renderer=renderer, max_steps=2, settle_steps=None)
    first = ep.observe()
    assert first.frame is ep.observe().frame
    assert first.frame.rgb.shape == (36, 64, 3)
    # The target sphere is in front of the camera: its label dominates the image centre.
    centre = first.frame.label_weights[14:22, 28:36, 0]
    assert centre.mean() > 0.5
    ep.step(HOVER)
    assert ep.observe().frame is not first.frame


def _fleet(world, seeds_and_starts):
    return [make(world, start, max_steps=max_steps, rng=np.random.default_rng(seed), sensor_noise_std=0.02,
                 model_noise_std=0.3, params=QuadParams(mass_factor=1.0 + 0.05 * seed))
            for seed, start, max_steps in seeds_and_starts]


def _command(k, t):
    """A different, time-varying command per drone (some saturate)."""
    return HOVER + np.array([0.02 * np.sin(t + k), 0.3 * np.cos(0.5 * t + k), 0.2 * np.sin(0.3 * t), 6.0 * (k == 2)])


def test_step_batch_equals_episodes_stepped_alone(world):
    from singer.sim.episode import step_batch

    specs = [(0, facing([1.0, 3.0, 1.5], CENTROID), 30),   # flies behind the panel region
             (1, facing([4.5, 1.0, 1.2], CENTROID), 12),   # ends early: the batch shrinks
             (2, facing([5.0, 4.5, 1.5], CENTROID), 30),   # its yaw rate saturates
             (3, facing([2.95, 3.0, 1.5], CENTROID), 30)]  # starts inside the panel's band: collision
    alone = _fleet(world, specs)
    for k, ep in enumerate(alone):
        while not ep.done:
            ep.step(_command(k, ep.t))
    batch = _fleet(world, specs)
    assert batch[3].done and batch[3].outcome == "collision"
    while True:
        rows = [k for k, ep in enumerate(batch) if not ep.done]
        if not rows:
            break
        infos = step_batch([batch[k] for k in rows], np.stack([_command(k, batch[k].t) for k in rows]))
        assert [info.step for info in infos] == [batch[k].step_count for k in rows]
    for k, (a, b) in enumerate(zip(alone, batch)):
        la, lb = a.log(), b.log()
        for name in ("states", "observed_states", "commands", "distances", "in_view", "collisions"):
            assert np.array_equal(getattr(la, name), getattr(lb, name)), (k, name)
        assert a.outcome == b.outcome and a.step_count == b.step_count
    assert max(abs(c[3]) for c in batch[2].log().commands) == frames.RATE_BOUND  # saturated as applied
    assert any(ep.log().in_view.any() for ep in batch) and not all(ep.log().in_view.all() for ep in batch)


def test_step_batch_rejects_bad_input(world):
    from singer.sim.episode import step_batch

    eps = [make(world, facing([1.0, 3.0, 1.5], CENTROID)) for _ in range(2)]
    assert step_batch([], np.zeros((0, 4))) == []
    with pytest.raises(ValueError, match=r"commands \(2, 4\)"):
        step_batch(eps, np.zeros((3, 4)))
    with pytest.raises(ValueError, match="non-finite"):
        step_batch(eps, np.array([HOVER, [np.nan, 0, 0, 0]]))
    done = make(world, facing([2.95, 3.0, 1.5], CENTROID))
    with pytest.raises(RuntimeError, match="episode is over"):
        step_batch([eps[0], done], np.stack([HOVER, HOVER]))
    assert eps[0].step_count == 0  # nothing moved when the batch was refused


# ---- flying on after the decision (min_steps) and the per-state trace -------------------------

def test_a_settled_flight_flies_on_to_min_steps_with_its_decision_kept(world):
    start = facing([4.5, 3.2, 1.5], CENTROID)
    short = make(world, start)
    run(short)
    ep = make(world, start, min_steps=33)
    infos = run(ep)
    assert len(infos) == 33 and ep.ended_by == "limit"
    assert ep.outcome == short.outcome == "success" and ep.decided_step == short.decided_step == 20
    assert infos[19].outcome == "success" and not infos[19].done  # decided, still flying
    assert ep.final_distance == short.final_distance
    np.testing.assert_array_equal(ep.log().states[:21], short.log().states)  # the same flight, longer
    assert short.ended_by == "settled"


def test_a_flight_flies_on_past_its_step_limit_and_a_collision_still_ends_it(world):
    start = facing([1.8, 3.0, 1.5], CENTROID)
    start[3] = 1.5  # toward the panel, about 0.7 s away
    ep = make(world, start, max_steps=5, min_steps=40)
    run(ep)
    assert ep.decided_step == 5 and ep.outcome in ("out_of_sight", "timeout")
    assert ep.ended_by == "collision" and ep.step_count < 40  # the panel ends it; the outcome stays
    trace = ep.trace()
    assert trace["collision"][-1] and not trace["collision"][:-1].any()
    assert trace["end"] == "collision" and trace["horizon_steps"] == 5


def test_a_declaration_after_the_decision_only_ends_the_flight(world):
    ep = make(world, facing([1.5, 1.0, 1.5], CENTROID), max_steps=4, min_steps=10)
    for _ in range(6):
        ep.step(HOVER)
    assert not ep.done and ep.outcome == "timeout"
    assert ep.declare_arrival() is False
    assert ep.done and not ep.declared and ep.ended_by == "declared" and ep.decided_step == 4


def test_the_trace_holds_every_state_and_the_flights_rules(world):
    scene, field, _ = world
    ep = make(world, frames.hover_state([4.5, 3.0, 1.5], yaw=np.pi / 2), max_steps=6, settle_steps=None)
    run(ep)
    trace = ep.trace()
    n = ep.step_count + 1
    for name in ("distance_m", "in_view", "yaw_error_deg", "clearance_m", "collision", "out_of_bounds", "speed_mps"):
        assert len(trace[name]) == n, name
    # Facing +y with the target at +x: it lies 90 deg to the right (negative).
    np.testing.assert_allclose(trace["yaw_error_deg"][0], -90.0, atol=1e-6)
    np.testing.assert_allclose(trace["clearance_m"], field.clearance(ep.log().states[:, :3]), atol=1e-5)
    assert np.array_equal(trace["collision"], (trace["clearance_m"] < 0.15) | trace["out_of_bounds"])
    assert trace["end"] == "limit" and trace["settle_steps"] == 0 and trace["success_distance_m"] == 2.0
    assert np.array_equal(trace["distance_m"], ep.log().distances)
