import math

import numpy as np
import pytest

from singer.expert.reference import Reference
from singer.expert.trajectory import reference_clearance, time_parameterize
from singer.sim.collision import DistanceField
from singer.sim.frames import HOVER_THRUST, quat_to_yaw

DT = 0.05
HOVER_SAMPLES = 40


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def test_straight_line_speed_timing_and_hover():
    path = np.array([[0.0, 0.0, 1.0], [1.5, 0.0, 1.0], [3.0, 0.0, 1.0]])
    target = np.array([3.0, 2.0, 1.0])
    ref = time_parameterize(path, target)
    assert isinstance(ref, Reference)
    assert np.allclose(np.diff(ref.t), DT) and ref.t[0] == 0.0
    moving = len(ref) - HOVER_SAMPLES
    assert moving == 61  # 3 m at 1 m/s and 20 Hz: 60 steps, both ends sampled
    speed = np.linalg.norm(ref.x[:moving, 3:6], axis=1)
    assert np.allclose(speed, 1.0, atol=1e-6)
    step = np.linalg.norm(np.diff(ref.x[:moving, 0:3], axis=0), axis=1) / DT
    assert np.allclose(step, 1.0, atol=1e-3)
    assert np.allclose(ref.x[:moving, 1:3], [0.0, 1.0])  # no overshoot off the line
    hover = ref.x[moving:]
    assert np.all(hover[:, 3:6] == 0.0)
    assert np.array_equal(hover[:, 0:3], np.repeat(path[-1:], HOVER_SAMPLES, axis=0))
    assert np.allclose(quat_to_yaw(hover[:, 6:10]), math.pi / 2)  # facing the target
    assert ref.duration == pytest.approx((moving - 1 + HOVER_SAMPLES) * DT)
    assert np.all(ref.u[:, 0] == HOVER_THRUST) and np.all(ref.u[:, 1:3] == 0.0)
    assert np.all(ref.u[moving:, 3] == 0.0)


def test_yaw_blends_from_heading_to_target():
    path = np.array([[0.0, 0.0, 1.0], [4.0, 0.0, 1.0]])
    target = np.array([2.0, -3.0, 1.0])
    ref = time_parameterize(path, target, hover_s=0.0)
    yaw = quat_to_yaw(ref.x[:, 6:10])
    assert yaw[0] == pytest.approx(0.0, abs=1e-9)  # w = 0: velocity heading
    facing_end = math.atan2(-3.0, -2.0)
    assert _wrap(yaw[-1] - facing_end) == pytest.approx(0.0, abs=1e-9)  # w = 1: facing
    k = len(ref) // 2
    s = k / (len(ref) - 1)
    p = ref.x[k, 0:3]
    facing = math.atan2(target[1] - p[1], target[0] - p[0])
    expected = math.log(1 + (math.e - 1) * s) * _wrap(facing - 0.0)
    assert _wrap(yaw[k] - expected) == pytest.approx(0.0, abs=1e-9)
    # Roll and pitch are zero: only w and z of the quaternion are used.
    assert np.all(ref.x[:, 7:9] == 0.0)
    assert np.allclose(np.linalg.norm(ref.x[:, 6:10], axis=1), 1.0)
    # The yaw rate input is the derivative of the yaw.
    assert np.allclose(ref.u[1:-1, 3], (np.unwrap(yaw)[2:] - np.unwrap(yaw)[:-2]) / (2 * DT), atol=1e-6)


def test_curved_path_constant_speed_through_nodes():
    angles = np.linspace(0.0, np.pi, 9)
    path = np.stack([2 * np.cos(angles), 2 * np.sin(angles), np.full(9, 1.2)], axis=1)
    ref = time_parameterize(path, np.zeros(3))
    moving = len(ref) - HOVER_SAMPLES
    step = np.linalg.norm(np.diff(ref.x[:moving, 0:3], axis=0), axis=1) / DT
    assert np.allclose(step, step.mean(), rtol=0.01) and 0.97 < step.mean() <= 1.0
    # Velocity magnitude is the arc speed; sample chords are shorter by ~1e-5 on this curve.
    assert np.allclose(np.linalg.norm(ref.x[:moving, 3:6], axis=1), step.mean(), rtol=1e-4)
    radius = np.linalg.norm(ref.x[:moving, 0:2], axis=1)
    assert np.abs(radius - 2.0).max() < 0.01  # spline through the nodes hugs the arc
    assert np.array_equal(ref.x[0, 0:3], path[0]) and np.array_equal(ref.x[-1, 0:3], path[-1])
    # Length pi * 2 at <= 1 m/s.
    assert (moving - 1) * DT == pytest.approx(2 * np.pi, abs=DT)


def test_quaternions_stay_continuous_across_the_yaw_wrap():
    # Flying west (yaw pi) and turning: the heading crosses +-pi.
    path = np.array([[3.0, 0.0, 1.0], [1.5, 0.3, 1.0], [0.0, -0.3, 1.0], [-1.5, 0.3, 1.0]])
    ref = time_parameterize(path, np.array([-3.0, 0.0, 1.0]))
    q = ref.x[:, 6:10]
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0.9)
    assert q[0, 0] >= 0.0


def test_bad_paths_raise():
    with pytest.raises(ValueError, match="zero length"):
        time_parameterize(np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]), np.zeros(3))
    with pytest.raises(ValueError, match=r"\(K, 3\)"):
        time_parameterize(np.zeros((4, 2)), np.zeros(3))


def test_reference_clearance_finds_the_closest_sample():
    bounds = np.array([[0.0, 0.0, 0.0], [4.0, 2.0, 2.0]])
    field = DistanceField.from_points(np.array([[2.0, 1.4, 1.0]]), bounds)
    path = np.array([[0.5, 1.0, 1.0], [3.5, 1.0, 1.0]])
    ref = time_parameterize(path, np.array([3.5, 0.0, 1.0]))
    got = reference_clearance(ref, field)
    assert got == pytest.approx(field.clearance(np.array([2.0, 1.0, 1.0])), abs=1e-6)
    assert 0.3 < got <= 0.4
