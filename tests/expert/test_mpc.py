import numpy as np
import pytest

from singer.expert.mpc import MPCExpert, _rk4_function, get_expert, track
from singer.expert.reference import Reference
from singer.sim import frames
from singer.sim.dynamics import QuadParams, rk4_step

HOVER_POINT = np.array([1.0, -0.5, 1.5])


def hover_reference(point=HOVER_POINT, seconds=5.0, yaw=0.0) -> Reference:
    t = np.arange(int(seconds * frames.CONTROL_HZ)) / frames.CONTROL_HZ
    x = np.tile(frames.hover_state(point, yaw), (t.size, 1))
    u = np.zeros((t.size, 4))
    u[:, 0] = frames.HOVER_THRUST
    return Reference(t, x, u)


def line_reference(speed=1.0, seconds=8.0) -> Reference:
    """Along world +x at 1.5 m altitude, starting at full speed (no ramp)."""
    t = np.arange(int(seconds * frames.CONTROL_HZ)) / frames.CONTROL_HZ
    x = np.tile(frames.hover_state([0.0, 0.0, 1.5]), (t.size, 1))
    x[:, 0] = speed * t
    x[:, 3] = speed
    u = np.zeros((t.size, 4))
    u[:, 0] = frames.HOVER_THRUST
    return Reference(t, x, u)


@pytest.fixture(scope="module")
def expert():
    return get_expert()


def test_model_is_the_simulator_dynamics():
    rng = np.random.default_rng(5)
    params = QuadParams(mass_factor=1.2, thrust_factor=0.9)
    f = _rk4_function(0.05, 1)
    for _ in range(5):
        x = frames.hover_state(rng.normal(size=3), yaw=rng.uniform(-3, 3))
        x[3:6] = rng.normal(size=3)
        x[6:] = frames.quat_normalize(rng.normal(size=4))
        u = np.array([rng.uniform(0, 1), *rng.uniform(-5, 5, size=3)])
        casadi_next = np.asarray(f(x, u, params.accel_per_thrust)).ravel()
        np.testing.assert_allclose(casadi_next, rk4_step(x, u, 0.05, params), atol=1e-12)


def test_get_expert_builds_once_per_configuration(expert):
    assert get_expert() is expert
    assert expert.horizon == 40 and expert.dt == pytest.approx(0.05)


def test_holds_hover_within_5cm(expert):
    out = track(hover_reference(), frames.hover_state(HOVER_POINT), expert=expert)
    err = np.linalg.norm(out.states[:, :3] - HOVER_POINT, axis=1)
    assert out.states.shape == (101, 10) and out.commands.shape == (100, 4)
    assert err.max() < 0.05
    assert out.solve_failures == 0 and not out.collided
    np.testing.assert_allclose(out.commands[:, 0], frames.HOVER_THRUST, atol=1e-3)


def test_tracks_a_straight_line_at_1mps(expert):
    ref = line_reference()
    # Stop a horizon before the reference ends: past its end the window holds the last sample.
    out = track(ref, frames.hover_state([0.0, 0.0, 1.5]), expert=expert, max_steps=ref.t.size - 40)
    steady = slice(60, None)  # after 3 s
    pos = out.states[1:, :3][steady]
    target = ref.x[1:ref.t.size - 39][steady, :3]
    cross_track = np.linalg.norm(pos[:, 1:] - target[:, 1:], axis=1)
    along_error = np.abs(pos[:, 0] - target[:, 0])
    assert cross_track.max() < 0.05
    # The +-4 sample reference search lets the drone settle up to 4 samples (0.2 m at 1 m/s)
    # behind the clock; it never falls further behind.
    assert along_error.max() < 0.2 + 0.02
    assert np.all(np.abs(out.states[61:, 3] - 1.0) < 0.05)
    assert out.states.shape[0] == ref.t.size - 40 + 1


def test_time_indexed_reference_tracks_the_line_tightly():
    ref = line_reference()
    steps = ref.t.size - 40
    out = track(ref, frames.hover_state([0.0, 0.0, 1.5]), expert=MPCExpert(search_window=0), max_steps=steps)
    err = np.linalg.norm(out.states[61:, :3] - ref.x[61:steps + 1, :3], axis=1)
    assert err.max() < 0.05


def test_converges_from_a_perturbed_start(expert):
    rng = np.random.default_rng(11)
    start = frames.hover_state(HOVER_POINT)
    start[:3] += rng.choice([-0.4, 0.4], size=3)
    start[3:6] += rng.choice([-0.4, 0.4], size=3)
    start[6:] = frames.quat_normalize(start[6:] + np.array([0.2, -0.2, 0.2, -0.2]))
    out = track(hover_reference(seconds=5.0), start, expert=expert)
    err = np.linalg.norm(out.states[:, :3] - HOVER_POINT, axis=1)
    assert err[0] > 0.6
    assert err[-20:].max() < 0.05          # the last second
    assert np.linalg.norm(out.states[-1, 3:6]) < 0.05
    assert out.solve_failures == 0


def test_mass_and_thrust_mismatch(expert):
    heavy_weak = QuadParams(mass_factor=1.3, thrust_factor=0.7)   # needs 1.86x the thrust
    start = frames.hover_state(HOVER_POINT)
    # A privileged expert (its model given the plant's factors) holds the hover exactly.
    informed = track(hover_reference(), start, heavy_weak, expert=expert, expert_params=heavy_weak)
    err = np.linalg.norm(informed.states[:, :3] - HOVER_POINT, axis=1)
    assert err.max() < 0.05
    np.testing.assert_allclose(informed.commands[-1, 0], heavy_weak.hover_thrust, atol=1e-3)
    # The nominal-model expert has no integral action: it settles below the reference, where
    # the thrust it pays for (R = 1 on uf - 0.407) balances the position cost. Bounded, stable.
    nominal = track(hover_reference(), start, heavy_weak, expert=expert)
    err = np.linalg.norm(nominal.states[:, :3] - HOVER_POINT, axis=1)
    assert 0.3 < err[-1] < 0.7 and np.ptp(err[-20:]) < 0.02
    np.testing.assert_allclose(nominal.commands[-1, 0], heavy_weak.hover_thrust, atol=2e-3)
    # The milder corner of the +-30 % box stays within 0.3 m without any model knowledge.
    light_strong = QuadParams(mass_factor=0.7, thrust_factor=1.3)
    mild = track(hover_reference(), start, light_strong, expert=expert)
    assert np.linalg.norm(mild.states[-1, :3] - HOVER_POINT) < 0.35


def test_failed_solves_are_counted_not_raised(expert):
    ref = hover_reference()
    expert.reset()
    state = frames.hover_state(HOVER_POINT)
    expert.command(state, ref, 0.0)
    before = expert.failures
    bad = state.copy()
    bad[0] = np.nan
    u = expert.command(bad, ref, 0.05)
    assert expert.failures == before + 1
    assert not expert.last.ok
    assert np.all(np.isfinite(u)) and u[0] == pytest.approx(frames.HOVER_THRUST, abs=1e-3)
    # Without any previous plan, the fallback is a hover command.
    expert.reset()
    u = expert.command(bad, ref, 0.0)
    np.testing.assert_allclose(u, [frames.HOVER_THRUST, 0, 0, 0])
    assert expert.failures == before + 2
    # A good state afterwards solves normally again.
    expert.command(state, ref, 0.1)
    assert expert.last.ok


def test_bad_configuration_raises():
    with pytest.raises(ValueError, match="solver"):
        MPCExpert(solver="snopt")
    with pytest.raises(ValueError, match="horizon"):
        MPCExpert(horizon=0)
    with pytest.raises(ValueError, match="resample"):
        expert = get_expert()
        t = np.arange(10) * 0.1
        expert.command(frames.hover_state(HOVER_POINT), Reference(t, np.tile(frames.hover_state(HOVER_POINT), (10, 1)), np.zeros((10, 4))), 0.0)
