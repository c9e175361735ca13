"""Orientation sources: slerp to the measurement's stamp, a maximum age."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mm_estimator.config.params import parse_config
from mm_estimator.estimator.orientation import OrientationBuffer
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import TYPESTORE
from mm_estimator.io.messages import BadMessage, quaternion_to_rpy, rpy_to_matrix

T = TYPESTORE.types


def stamp(t):
    sec = int(math.floor(t))
    return T['builtin_interfaces/msg/Time'](sec=sec, nanosec=round((t - sec) * 1e9))


def imu(t, yaw):
    Q = T['geometry_msgs/msg/Quaternion']
    V = T['geometry_msgs/msg/Vector3']
    return T['sensor_msgs/msg/Imu'](
        header=T['std_msgs/msg/Header'](stamp=stamp(t), frame_id='imu'),
        orientation=Q(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
        orientation_covariance=np.zeros(9),
        angular_velocity=V(x=0.0, y=0.0, z=0.0),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=V(x=0.0, y=0.0, z=0.0),
        linear_acceleration_covariance=np.zeros(9),
    )


def twist(t, vx):
    V = T['geometry_msgs/msg/Vector3']
    return T['geometry_msgs/msg/TwistWithCovarianceStamped'](
        header=T['std_msgs/msg/Header'](stamp=stamp(t), frame_id='base_link'),
        twist=T['geometry_msgs/msg/TwistWithCovariance'](
            twist=T['geometry_msgs/msg/Twist'](
                linear=V(x=vx, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0)
            ),
            covariance=np.zeros(36),
        ),
    )


def estimator(max_age=0.0):
    flat = {
        'state': ['x', 'y', 'vx', 'vy'],
        'mode': 'static',
        'models': ['cv'],
        'model.cv.kind': 'constant_velocity',
        'model.cv.axes': ['x', 'y'],
        'model.cv.q': 0.1,
        'measurements': ['wheel'],
        'measurement.wheel.topic': '/vel',
        'measurement.wheel.type': 'geometry_msgs/msg/TwistWithCovarianceStamped',
        'measurement.wheel.fields': ['twist.twist.linear.x', 'twist.twist.linear.y'],
        'measurement.wheel.states': ['vx', 'vy'],
        'measurement.wheel.noise': 'variances',
        'measurement.wheel.variances': [0.01, 0.01, 0.01],
        'measurement.wheel.rotate_by': 'imu',
        'orientation_sources': ['imu'],
        'orientation_source.imu.topic': '/imu',
        'orientation_source.imu.type': 'sensor_msgs/msg/Imu',
        'orientation_source.imu.max_age': max_age,
    }
    return Estimator(parse_config(flat))


def test_slerp_between_the_bracketing_orientations():
    est = estimator()
    est.decode('/imu', imu(1.0, 0.0))
    est.decode('/imu', imu(1.2, 1.0))
    (m,) = est.decode('/vel', twist(1.05, 2.0))  # a quarter of the way: yaw 0.25
    np.testing.assert_allclose(m.z, (2.0 * math.cos(0.25), 2.0 * math.sin(0.25)), atol=1e-12)
    (m,) = est.decode('/vel', twist(1.2, 2.0))  # exactly at a stamp
    np.testing.assert_allclose(m.z, (2.0 * math.cos(1.0), 2.0 * math.sin(1.0)), atol=1e-12)
    (m,) = est.decode('/vel', twist(1.5, 2.0))  # after the last: held
    np.testing.assert_allclose(m.z, (2.0 * math.cos(1.0), 2.0 * math.sin(1.0)), atol=1e-12)
    (m,) = est.decode('/vel', twist(0.5, 2.0))  # before the first: the first
    np.testing.assert_allclose(m.z, (2.0, 0.0), atol=1e-12)


def test_a_late_orientation_goes_in_its_place():
    buf = OrientationBuffer()
    for t, yaw in ((0, 0.0), (200, 1.0), (100, 0.4)):
        buf.add(t, rpy_to_matrix(0.0, 0.0, yaw))
    assert buf.stamps == [0, 100, 200]
    cfg = estimator().cfg.measurements[0]
    R = buf.at(150, cfg)
    assert R is not None
    x, y, z, w = (float(c) for c in Rotation.from_matrix(R).as_quat())
    assert quaternion_to_rpy(x, y, z, w)[2] == pytest.approx(0.7, abs=1e-12)


def test_an_orientation_older_than_max_age_is_not_used():
    est = estimator(max_age=0.1)
    assert est.decode('/vel', twist(0.9, 1.0)) == []
    est.decode('/imu', imu(1.0, 0.3))
    assert len(est.decode('/vel', twist(1.05, 1.0))) == 1
    assert len(est.decode('/vel', twist(0.95, 1.0))) == 1  # 50 ms before the only one
    assert est.decode('/vel', twist(1.2, 1.0)) == []
    est.decode('/imu', imu(1.5, 0.3))
    assert len(est.decode('/vel', twist(1.45, 1.0))) == 1  # bracketed, 50 ms from the nearer one
    assert est.decode('/vel', twist(1.3, 1.0)) == []  # bracketed, but 0.2 s from the nearer one
    rejected = est.counts['wheel'].rejected
    assert rejected == {'no_orientation': 1, 'stale_orientation': 2}
    with pytest.raises(BadMessage, match='max_age 0.1'):
        est.orientations['imu'].at(2_000_000_000, est.cfg.measurements[0])
