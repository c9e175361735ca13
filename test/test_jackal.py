"""The real recording bags/jackal/test2.bag (robot_localization's own test bag, BSD-3-Clause): replay with
heading as a state (config/jackal.yaml) lands inside robot_localization's EKF tolerance."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mm_estimator.config.params import load_config
from mm_estimator.io.bagio import typestore_types
from mm_estimator.io.messages import quaternion_to_rpy
from mm_estimator.io.outputs import OutputBuilder
from mm_estimator.offline.replay import process_bag

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / 'bags' / 'jackal' / 'test2.bag'
EXPECTED = np.array([1.0206, 3.4292, 0.7419])  # robot_localization test_ekf_localization_node_bag2
TOLERANCE = 0.1383


@pytest.fixture(scope='module')
def jackal():
    cfg = load_config(ROOT / 'config' / 'jackal.yaml')
    est, steps = process_bag(BAG, cfg)
    out = list(steps)
    return cfg, est, out, est.corrupt


def test_license_notice_is_beside_the_bag():
    text = (BAG.parent / 'LICENSE-robot_localization').read_text()
    assert 'Redistribution and use in source and binary forms' in text


def test_replay_lands_inside_robot_localization_tolerance(jackal):
    cfg, est, out, corrupt = jackal
    assert corrupt == 0
    counts = est.counts
    assert all(c.processed > 3000 and not c.rejected for c in counts.values()), counts
    last = out[-1]
    names = cfg.state
    position = last.mean[[names.index(s) for s in ('x', 'y', 'z')]]
    distance = float(np.linalg.norm(position - EXPECTED))
    print(
        f'jackal final position {position.round(4).tolist()}, {distance:.4f} m from robot_localization'
    )
    assert distance < TOLERANCE, (position, distance)
    assert np.isfinite(last.covariance).all()


def test_odometry_orientation_from_heading_and_twist_in_child_frame(jackal):
    cfg, est, out, _ = jackal
    b = OutputBuilder(
        typestore_types, cfg.model_names, cfg.state, cfg.output.frame_id, cfg.output.child_frame_id
    )
    names = cfg.state
    for p in out[::997]:
        odom = b.odometry(p.stamp_ns, p.mean, p.covariance)
        q = odom.pose.pose.orientation
        yaw = p.mean[names.index('yaw')]
        assert math.isclose(quaternion_to_rpy(q.x, q.y, q.z, q.w)[2], yaw, abs_tol=1e-12)
        # the unicycle's world velocity rotated by −yaw is its forward speed v, with no side slip
        vx, vy = p.mean[names.index('vx')], p.mean[names.index('vy')]
        forward = math.cos(yaw) * vx + math.sin(yaw) * vy
        assert math.isclose(odom.twist.twist.linear.x, forward, abs_tol=1e-12)
        assert abs(odom.twist.twist.linear.y) < 0.05 * max(1.0, abs(forward))
        assert odom.child_frame_id == 'base_link' and odom.header.frame_id == 'odom'
    v = [est.bank.model_estimate(j)[0][3] for j in range(2)]  # each unicycle's own v
    last = out[-1]
    odom = b.odometry(last.stamp_ns, last.mean, last.covariance)
    assert math.isclose(odom.twist.twist.linear.x, float(last.probabilities @ v), abs_tol=1e-9)


def test_odometry_twist_frame_is_checked_against_child_frame_id():
    """REP 105: an Odometry's twist is in child_frame_id; its pose (and other messages) in header.frame_id."""

    from mm_estimator.estimator.routing import Estimator

    cfg = load_config(ROOT / 'config' / 'jackal.yaml')
    est = Estimator(cfg)
    stream = est.streams['/jackal_velocity_controller/odom'][1]  # wheel_yaw_rate
    object.__setattr__(stream.cfg, 'frame_id', 'base_link')

    from mm_estimator.io.message_types import message_type

    odometry = 'nav_msgs/msg/Odometry'
    col = message_type(odometry).value_index()
    values = np.zeros(message_type(odometry).value_count())
    values[col['pose.pose.orientation.w']] = 1.0
    values[col['twist.twist.linear.x']], values[col['twist.twist.angular.z']] = 1.0, 0.1
    values[col['pose.covariance'] : col['pose.covariance'] + 36] = np.eye(6).ravel() * 0.01
    values[col['twist.covariance'] : col['twist.covariance'] + 36] = np.eye(6).ravel() * 0.01

    def frames(
        child_frame,
    ):  # the frame_id callable: header.frame_id 'odom', the given child frame
        return lambda child: child_frame if child else 'odom'

    m = est._read(stream, 10**9, frames('base_link'), values)
    assert m is not None and est._step(m) is not None
    assert stream.counts.processed == 1 and not stream.counts.rejected
    assert est._read(stream, 2 * 10**9, frames('wheel'), values) is None
    assert stream.counts.rejected['wrong_frame'] == 1
    assert "child_frame_id is 'wheel'" in est.last_error
