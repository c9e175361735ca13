"""Sensor extrinsics from /tf_static through the node over DDS (issue 21): a static broadcaster in the
test (transient local, as tf2_ros's StaticTransformBroadcaster), an Imu in its own frame whose mounting
is not a parameter.  Before the transform the messages are rejected as no_transform, one warning after
output.transform_max_age; the transform taken (logged once); the outputs then equal replay of a bag
holding the same messages and the same /tf_static, to 1e-9.  A node started after the broadcaster gets
the transform at start-up (transient local) and warns about nothing.

Domain: ROS_DOMAIN_ID 180 + pid % 40.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from test_node_helpers import NodeProcess, Outputs, RosHarness, dds_env, values, wait_for
from test_tf_static import PARAMS, TOPIC, imu_messages, static_chain, write_bag

from mm_estimator.config.params import parse_config
from mm_estimator.config.params import write_params_file as write_rcl_params_file
from mm_estimator.offline.replay import replay

pytestmark = pytest.mark.ros

WARNING = 'extrinsics: no transform base_link -> imu_link on /tf_static'
TAKEN = 'mounting_rpy [0.2, -0.1, 0.7] from /tf_static base_link -> imu_link'
NODE_PARAMS = {
    **PARAMS,
    'output.transform_max_age': 1.0,
    'node.diagnostics_period': 0.2,
    'node.qos.reliability': 'reliable',
    'node.qos.depth': 1000,
    'node.qos.output_depth': 1000,
}


@pytest.fixture(scope='module')
def env() -> dict[str, str]:
    return dds_env(180)


@pytest.fixture(scope='module')
def ros(env):
    harness = RosHarness(env, 'mm_estimator_test_tf_static')
    yield harness
    harness.close()


def rclpy_imu(msg):
    """The rclpy copy of a rosbags Imu."""
    from sensor_msgs.msg import Imu

    out = Imu()
    out.header.stamp.sec, out.header.stamp.nanosec = msg.header.stamp.sec, msg.header.stamp.nanosec
    out.header.frame_id = msg.header.frame_id
    for name in ('orientation', 'angular_velocity', 'linear_acceleration'):
        src, dst = getattr(msg, name), getattr(out, name)
        for c in ('x', 'y', 'z', 'w') if name == 'orientation' else ('x', 'y', 'z'):
            setattr(dst, c, float(getattr(src, c)))
        setattr(out, f'{name}_covariance', [float(v) for v in getattr(msg, f'{name}_covariance')])
    return out


def static_broadcaster(ros):
    """A /tf_static publisher with tf2_ros's StaticBroadcasterQoS (transient local, reliable, depth 1)
    and the message it latches (base_link -> mount -> imu_link)."""
    from geometry_msgs.msg import TransformStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from tf2_msgs.msg import TFMessage

    qos = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    pub = ros.node.create_publisher(TFMessage, '/tf_static', qos)
    msg = TFMessage()
    for parent, child, T in static_chain():
        ts = TransformStamped()
        ts.header.frame_id, ts.child_frame_id = parent, child
        ts.transform.translation.x, ts.transform.translation.y, ts.transform.translation.z = T.t
        r = ts.transform.rotation
        r.x, r.y, r.z, r.w = T.q
        msg.transforms.append(ts)
    return pub, msg


def rejected(out, reason: str) -> int:
    s = out.status('mm_estimator: measurement gyro')
    return -1 if s is None else int(values(s).get(f'rejected {reason}', 0))


def test_node_takes_the_mounting_from_tf_static_as_replay_does(ros, env, tmp_path):
    pytest.importorskip('tf2_msgs.msg', reason='make tf2-msgs (make test does) builds tf2_msgs')
    path = tmp_path / 'p.yaml'
    write_rcl_params_file(path, NODE_PARAMS, node_name='/**')
    out = Outputs(ros)
    msgs = imu_messages(40, seed=5)
    pub = ros.publisher(type(rclpy_imu(msgs[0][1])), TOPIC)
    node = NodeProcess(['--params-file', str(path)], env, tmp_path / 'node.log')
    static = late = None
    try:
        assert wait_for(
            lambda: (out.matched() and pub.get_subscription_count() > 0) or not node.alive(), 60
        ), node.text()
        time.sleep(0.3)
        for _, m in msgs[:5]:  # before any /tf_static: rejected
            pub.publish(rclpy_imu(m))
        assert wait_for(lambda: rejected(out, 'no_transform') == 5, 20), node.text()
        assert wait_for(lambda: WARNING in node.text(), 20), node.text()
        assert out.state == []
        static, static_msg = static_broadcaster(ros)
        static.publish(static_msg)
        assert wait_for(lambda: TAKEN in node.text(), 20), node.text()
        for _, m in msgs[5:]:
            pub.publish(rclpy_imu(m))
            time.sleep(0.002)
        assert wait_for(lambda: len(out.state) >= 35 and len(out.covariance) >= 35, 30), (
            out.counts(),
            node.text(),
        )
        # a node started after the broadcaster: the transform at start-up, no warning
        # (3 s for discovery: on a loaded machine the transient-local sample took more than 1 s)
        late = NodeProcess(
            ['--params-file', str(path), '-r', '__ns:=/late', '-r', f'{TOPIC}:=/late/imu']
            + ['-p', 'output.transform_max_age:=3.0'],
            env,
            tmp_path / 'late.log',
        )
        assert wait_for(lambda: TAKEN in late.text() or not late.alive(), 60), late.text()
        time.sleep(3.5)  # past its transform_max_age
    finally:
        rc = node.stop()
        rc_late = late.stop() if late is not None else 0
        out.close()
        ros.node.destroy_publisher(pub)
        if static is not None:
            ros.node.destroy_publisher(static)
    assert rc == 0 and rc_late == 0, node.text() + (late.text() if late is not None else '')
    text = node.text()
    assert text.count(WARNING) == 1 and text.count(TAKEN) == 1, text
    assert TAKEN + ' (after the warning)' in text
    assert late is not None and WARNING not in late.text() and 'Traceback' not in late.text()
    # replay of the same 35 messages in a bag with the same /tf_static
    ref = replay(write_bag(tmp_path / 'bag', msgs[5:]), parse_config(PARAMS))
    assert ref.processed == 35
    got_mean, got_cov = np.array(out.state[:35]), np.array(out.covariance[:35])
    assert np.abs(got_mean - ref.means).max() < 1e-9
    assert np.abs(got_cov - ref.covariances.reshape(35, -1)).max() < 1e-9
