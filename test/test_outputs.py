"""The output contract: the CDR fast path is byte-identical to rosbags' serialisation; odometry conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mm_estimator.io.bagio import TYPESTORE, typestore_types
from mm_estimator.io.messages import quaternion_to_rpy
from mm_estimator.io.outputs import TOPICS, CdrOutputs, OutputBuilder


@pytest.mark.parametrize(
    'state', [('x', 'y', 'vx', 'vy'), ('x', 'y', 'yaw', 'vx', 'vy', 'wz', 'ax'), ('p', 'v')]
)
def test_cdr_fast_path_equals_rosbags(state):
    rng = np.random.default_rng(1)
    b = OutputBuilder(typestore_types, ('a', 'b', 'c'), state, 'map', 'robot')
    cdr = CdrOutputs(b, TYPESTORE.serialize_cdr)
    n = len(state)
    for k in range(5):
        A = rng.normal(size=(n, n))
        mean, cov, p = rng.normal(size=n), A @ A.T, rng.dirichlet(np.ones(3))
        t = 1_700_000_000_123_456_789 + k * 987_654_321
        fast = cdr.serialize(t, p, mean, cov)
        for key, msg in b.messages(t, p, mean, cov).items():
            assert fast[key] == bytes(TYPESTORE.serialize_cdr(msg, TOPICS[key])), key


def test_odometry_with_yaw_rotates_twist_into_body_frame():
    state = ('x', 'y', 'yaw', 'vx', 'vy')
    b = OutputBuilder(typestore_types, ('m',), state, 'odom', 'base_link')
    yaw = 0.7
    mean = np.array([1.0, 2.0, yaw, 3.0, 0.5])
    cov = np.diag([0.1, 0.2, 0.01, 0.3, 0.4])
    odom = b.odometry(5, mean, cov)
    q = odom.pose.pose.orientation
    assert math.isclose(quaternion_to_rpy(q.x, q.y, q.z, q.w)[2], yaw)
    c, s = math.cos(yaw), math.sin(yaw)
    assert math.isclose(odom.twist.twist.linear.x, c * 3.0 + s * 0.5)
    assert math.isclose(odom.twist.twist.linear.y, -s * 3.0 + c * 0.5)
    tc = np.asarray(odom.twist.covariance).reshape(6, 6)
    Rb = np.array([[c, s], [-s, c]])
    assert np.allclose(tc[:2, :2], Rb @ np.diag([0.3, 0.4]) @ Rb.T)
    assert tc[2, 2] == -1.0 and tc[5, 5] == -1.0 and tc[0, 5] == 0.0
    pc = np.asarray(odom.pose.covariance).reshape(6, 6)
    assert pc[5, 5] == 0.01 and pc[2, 2] == -1.0 and pc[3, 3] == -1.0
