import numpy as np
import pytest

from singer.sim import frames
from singer.sim.dynamics import QuadParams, derivative, rk4_step, saturate, step


def hover_u(params=QuadParams()):
    return np.array([params.hover_thrust, 0.0, 0.0, 0.0])


def fly(x, u, seconds, params=QuadParams()):
    for _ in range(int(round(seconds * frames.CONTROL_HZ))):
        x = step(x, u, params)
    return x


def test_hover_thrust_holds_altitude_for_10s():
    x0 = frames.hover_state([1.0, 2.0, 1.5], yaw=0.7)
    x = fly(x0, hover_u(), 10.0)
    np.testing.assert_allclose(x[:3], x0[:3], atol=1e-6)
    np.testing.assert_allclose(x[3:6], 0.0, atol=1e-6)
    np.testing.assert_allclose(x[6:], x0[6:], atol=1e-9)
    assert abs(QuadParams().hover_thrust - 0.4066) < 1e-3


def test_hover_thrust_follows_mass_and_thrust_factors():
    params = QuadParams(mass_factor=1.3, thrust_factor=0.7)
    assert params.hover_thrust == pytest.approx(frames.HOVER_THRUST * 1.3 / 0.7)
    x = fly(frames.hover_state([0, 0, 1.5]), hover_u(params), 5.0, params)
    assert abs(x[2] - 1.5) < 1e-6
    # The nominal hover command sinks a heavier, weaker drone.
    x = fly(frames.hover_state([0, 0, 1.5]), hover_u(), 1.0, params)
    assert x[2] < 1.0


def test_thrust_above_hover_climbs_and_below_sinks():
    up = fly(frames.hover_state([0, 0, 1.0]), [frames.HOVER_THRUST + 0.1, 0, 0, 0], 1.0)
    down = fly(frames.hover_state([0, 0, 1.0]), [frames.HOVER_THRUST - 0.1, 0, 0, 0], 1.0)
    # a = 0.1 * 27.6 / 1.144 = 2.41 m/s^2 -> 1.21 m in 1 s
    accel = 0.1 * frames.THRUST_N / frames.MASS_KG
    assert up[2] - 1.0 == pytest.approx(0.5 * accel, rel=1e-6)
    assert 1.0 - down[2] == pytest.approx(0.5 * accel, rel=1e-6)
    np.testing.assert_allclose(up[:2], 0.0, atol=1e-12)


def test_positive_yaw_rate_turns_left_counter_clockwise_from_above():
    x = fly(frames.hover_state([0, 0, 1.5]), [frames.HOVER_THRUST, 0, 0, 0.5], 1.0)
    assert frames.quat_to_yaw(x[6:]) == pytest.approx(0.5, abs=1e-9)
    forward = frames.quat_to_rot(x[6:])[:, 0]
    assert forward[1] > 0  # nose swung from +x toward +y (left)
    assert abs(x[2] - 1.5) < 1e-9  # yaw keeps thrust vertical


def test_positive_pitch_rate_tips_nose_down_and_accelerates_forward():
    x = frames.hover_state([0, 0, 1.5])
    x = step(x, [frames.HOVER_THRUST, 0, 1.0, 0])  # 0.05 s at +1 rad/s about body +y
    r = frames.quat_to_rot(x[6:])
    assert r[2, 0] < 0          # body +x (the nose) points below the horizon
    assert r[0, 2] > 0          # thrust axis tilted toward world +x
    x = fly(x, hover_u(), 1.0)
    assert x[3] > 0.4           # accelerating forward
    assert abs(x[4]) < 1e-9


def test_positive_roll_rate_tilts_thrust_to_the_right():
    x = step(frames.hover_state([0, 0, 1.5]), [frames.HOVER_THRUST, 1.0, 0, 0])
    r = frames.quat_to_rot(x[6:])
    assert r[2, 1] > 0   # body +y (left side) goes up
    x = fly(x, hover_u(), 1.0)
    assert x[4] < -0.4   # drifts toward -y (right)


def test_rk4_matches_a_fine_euler_reference():
    rng = np.random.default_rng(3)
    x = frames.hover_state([0, 0, 1.0], yaw=0.3)
    x[3:6] = rng.normal(size=3)
    u = np.array([0.5, 0.8, -1.2, 2.0])
    coarse = rk4_step(x, u, 0.01)
    fine = x.copy()
    for _ in range(2000):
        fine = fine + 5e-6 * derivative(fine, u)
    np.testing.assert_allclose(coarse, fine, atol=2e-6)


def test_saturation_and_quaternion_stays_unit():
    np.testing.assert_allclose(saturate([1.7, -9, 9, 2]), [1.0, -5, 5, 2])
    np.testing.assert_allclose(saturate([-0.2, 0, 0, 0])[0], 0.0)
    x = frames.hover_state([0, 0, 1.5])
    # Saturated command equals the clipped one.
    np.testing.assert_allclose(step(x, [3.0, 0, 0, 20.0]), step(x, [1.0, 0, 0, 5.0]))
    for _ in range(200):
        x = step(x, [0.41, 3.0, -4.0, 5.0])
    assert abs(np.linalg.norm(x[6:]) - 1.0) < 1e-12


def test_model_noise_is_seeded_and_bad_input_raises():
    x = frames.hover_state([0, 0, 1.5])
    a = step(x, hover_u(), model_noise_std=0.5, rng=np.random.default_rng(7))
    b = step(x, hover_u(), model_noise_std=0.5, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, step(x, hover_u()))
    with pytest.raises(ValueError, match="rng"):
        step(x, hover_u(), model_noise_std=0.5)
    with pytest.raises(ValueError, match="non-finite"):
        step(x, [np.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="shape"):
        step(x[:9], hover_u())
    with pytest.raises(ValueError, match="mass_factor"):
        QuadParams(mass_factor=0.0)
