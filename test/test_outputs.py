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


def _odometry_oracle(
    b: OutputBuilder, mean: np.ndarray, cov: np.ndarray, twist_idx: list[int]
) -> np.ndarray:
    """The 85 doubles written plainly: gather, quaternion of the rpy states, R_b t and R_b C R_bᵀ."""
    n = len(mean)
    out = np.concatenate((mean, cov.ravel(), [0.0, -1.0, 1.0]))[b._gather]
    if any(i >= 0 for i in b._rpy):
        r, p, y = (0.0 if i < 0 else float(mean[i]) / 2 for i in b._rpy)
        out[3:7] = (
            math.sin(r) * math.cos(p) * math.cos(y) - math.cos(r) * math.sin(p) * math.sin(y),
            math.cos(r) * math.sin(p) * math.cos(y) + math.sin(r) * math.cos(p) * math.sin(y),
            math.cos(r) * math.cos(p) * math.sin(y) - math.sin(r) * math.sin(p) * math.cos(y),
            math.cos(r) * math.cos(p) * math.cos(y) + math.sin(r) * math.sin(p) * math.sin(y),
        )
    if b._yaw is not None:
        c, s = math.cos(mean[b._yaw]), math.sin(mean[b._yaw])
        R = np.eye(6)
        R[0:2, 0:2] = R[3:5, 3:5] = [[c, s], [-s, c]]
        out[43:49] = R @ out[43:49]
        out[49:85] = (R @ out[49:85].reshape(6, 6) @ R.T).ravel()
        out[[49 + 7 * r for r, i in enumerate(twist_idx) if i < 0]] = -1.0
    assert out.shape == (85,) and n == len(b.state)
    return out


@pytest.mark.parametrize('planar', [False, True])
@pytest.mark.parametrize(
    'state',
    [
        ('x', 'y', 'vx', 'vy'),
        ('x', 'y', 'yaw', 'v', 'wz', 'gyro_bias_z', 'wheel_slip', 'vx', 'vy'),
        ('x', 'y', 'z', 'roll', 'pitch', 'yaw', 'vx', 'vy', 'vz', 'wx', 'wy', 'wz'),
        ('x', 'y', 'z', 'roll', 'pitch', 'yaw', 'vx', 'vy', 'vz', 'vroll', 'vpitch', 'vyaw'),
    ],
)
def test_compiled_odometry_values_equal_the_formulas(state, planar):
    """OutputBuilder.odometry_values (the compiled odometry_kernel) gives the formulas' numbers for
    planar and 3-D states, with and without orientation, world-frame and body-frame twists."""
    from mm_estimator.io.outputs import BODY_TWIST_STATES, TWIST_STATES

    rng = np.random.default_rng(len(state) + planar)
    b = OutputBuilder(typestore_types, ('a', 'b'), state, 'odom', 'base_link', planar=planar)
    index = {s: i for i, s in enumerate(state)}
    names = BODY_TWIST_STATES if 'vroll' in index else TWIST_STATES
    twist_idx = [index.get(s, -1) for s in names]
    n = len(state)
    for _ in range(50):
        A = rng.normal(size=(n, n))
        mean, cov = rng.normal(size=n) * 3, A @ A.T
        want = _odometry_oracle(b, mean, cov, twist_idx)
        got = b.odometry_values(mean, cov)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, np.abs(want).max()))
        assert got.shape == (85,) and got.dtype == np.float64
