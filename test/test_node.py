"""The running node against bad input, run-time parameters, ~/reset, wrong publishers; the player, echo, launch.

One node (a subprocess) on a small constant-velocity / coordinated-turn bank with a frame_id check,
reliable QoS and a 0.2 s diagnostics period; the test process publishes to it and reads its outputs and
/diagnostics.  Stamps are absolute and chosen here, so everything is deterministic.
"""

from __future__ import annotations

import math
import py_compile
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from test_node_helpers import (
    PY,
    ROOT,
    NodeProcess,
    Outputs,
    RosHarness,
    dds_env,
    finish_player,
    level,
    start_player,
    values,
    wait_for,
)

from mm_estimator.config.node_options import NODE_DEFAULTS, node_options
from mm_estimator.config.params import ConfigError, load_params_file, parse_config
from mm_estimator.config.params import write_params_file as write_rcl_params_file
from mm_estimator.config.rcl_yaml import quote_params_files, yaml11_booleans
from mm_estimator.ros.node import subscription_qos

pytestmark = pytest.mark.ros  # DDS participants and ROS 2 subprocesses

TOPIC = '/t/fix'
PRIORS = [0.5, 0.5]
PARAMS = {
    'state': ['x', 'y', 'vx', 'vy'],
    'mode': 'floored',
    'min_probability': 0.01,
    'models': ['cv', 'ct'],
    'model.cv.kind': 'constant_velocity',
    'model.cv.q': 0.1,
    'model.cv.prior': 0.5,
    'model.cv.initialize_from_first_measurement': True,
    'model.ct.kind': 'coordinated_turn',
    'model.ct.turn_rate': 0.3,
    'model.ct.q': 0.1,
    'model.ct.prior': 0.5,
    'model.ct.initialize_from_first_measurement': True,
    'measurements': ['fix'],
    'measurement.fix.topic': TOPIC,
    'measurement.fix.type': 'geometry_msgs/msg/PoseWithCovarianceStamped',
    'measurement.fix.fields': ['pose.pose.position.x', 'pose.pose.position.y'],
    'measurement.fix.states': ['x', 'y'],
    'measurement.fix.noise': 'message',
    'measurement.fix.frame_id': 'odom',
    'node.diagnostics_period': 0.2,
    'node.sensor_timeout': 0.6,
    'node.backward_jump_reset': 1.0,
    'node.qos.reliability': 'reliable',
    'node.qos.depth': 1000,
    'node.qos.output_depth': 1000,
}


@pytest.fixture(scope='module')
def env() -> dict[str, str]:
    return dds_env(100)


@pytest.fixture(scope='module')
def ros(env):
    harness = RosHarness(env, 'mm_estimator_test_node')
    yield harness
    harness.close()


@pytest.fixture(scope='module')
def params_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp('node') / 'node_test.yaml'
    write_rcl_params_file(path, PARAMS)
    assert parse_config(load_params_file(path)).model_names == ('cv', 'ct')
    return path


@pytest.fixture(scope='module')
def node(env, params_file, tmp_path_factory):
    proc = NodeProcess(
        ['--params-file', str(params_file)], env, tmp_path_factory.mktemp('log') / 'node.log'
    )
    yield proc
    rc = proc.stop()
    assert rc == 0, proc.text()


@pytest.fixture(scope='module')
def out(ros, node):
    outputs = Outputs(ros)
    assert wait_for(lambda: outputs.matched() or not node.alive(), 60), node.text()
    assert node.alive(), node.text()
    yield outputs
    outputs.close()


@pytest.fixture(scope='module')
def fix_pub(ros, node, out):
    from geometry_msgs.msg import PoseWithCovarianceStamped

    pub = ros.publisher(PoseWithCovarianceStamped, TOPIC)
    assert wait_for(lambda: pub.get_subscription_count() > 0, 30)
    time.sleep(0.3)  # the node's side of the match
    return pub


def pose(
    t: float,
    x: float,
    y: float,
    var: float = 1.0,
    frame: str = 'odom',
    cov: np.ndarray | None = None,
    stamp: tuple[int, int] | None = None,
):
    """A PoseWithCovarianceStamped at t seconds: position (x, y), covariance var·I unless ``cov`` (6x6)."""
    from geometry_msgs.msg import PoseWithCovarianceStamped

    msg = PoseWithCovarianceStamped()
    sec, nanosec = stamp if stamp is not None else (int(t), int(round((t - int(t)) * 1e9)))
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.header.frame_id = frame
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
    msg.pose.pose.orientation.w = 1.0
    msg.pose.covariance = (np.eye(6) * var if cov is None else cov).ravel().astype(float)
    return msg


def covariance(xx: float, xy: float, yy: float) -> np.ndarray:
    c = np.eye(6)
    c[0, 0], c[0, 1], c[1, 0], c[1, 1] = xx, xy, xy, yy
    return c


def fix_status(out: Outputs, after: int = 0):
    """The latest measurement status of fix among diagnostics messages ``after`` onwards."""
    for msg in reversed(out.diagnostics[after:]):
        for s in msg.status:
            if s.name.startswith('mm_estimator: measurement fix'):
                return s
    return None


def send_and_settle(ros, pub, out, msgs, outputs: int) -> None:
    """Publish in order; wait for ``outputs`` more outputs and a diagnostics report after them."""
    start = out.count()
    for m in msgs:
        pub.publish(m)
    assert wait_for(lambda: out.count() >= start + outputs, 20), (out.count(), start, outputs)
    n = len(out.diagnostics)
    assert wait_for(lambda: len(out.diagnostics) > n + 1, 10)


# ----------------------------------------------------------------------------- bad input


def test_bad_input_rejected_counted_and_never_nan(ros, node, out, fix_pub):
    nan, inf = math.nan, math.inf
    base = 1000.0
    sequence = [
        (pose(base, 0.0, 0.0), 'processed'),  # initialises both models
        (pose(base + 0.1, 1.0, 0.0), 'processed'),
        (pose(base + 0.2, nan, 0.0), 'not_finite'),
        (pose(base + 0.2, 2.0, inf), 'not_finite'),
        (pose(base + 0.2, 2.0, 0.0, cov=covariance(nan, 0.0, 1.0)), 'bad_covariance'),
        (
            pose(base + 0.2, 2.0, 0.0, cov=covariance(-1.0, 0.0, 1.0)),
            'bad_covariance',
        ),  # negative variance
        (pose(base + 0.2, 2.0, 0.0, cov=covariance(1.0, 2.0, 1.0)), 'bad_covariance'),  # not PSD
        (pose(0.0, 2.0, 0.0, stamp=(0, 0)), 'zero_stamp'),
        (pose(base + 0.05, 2.0, 0.0), 'out_of_order'),  # older by less than 1 s
        (pose(base + 0.3, 1e12, 0.0), 'absurd_value'),
        (pose(base + 0.3, 3.0, 0.0, frame='map'), 'wrong_frame'),
        (pose(base + 0.3, 3.0, 0.0), 'processed'),
        (pose(base - 10.0, 0.0, 0.0), 'processed'),  # back by 10 s: bank reset, re-initialised
        (pose(base - 9.9, 1.0, 0.0), 'processed'),
        (pose(base - 9.8, 2.0, 0.0, var=1e300), 'any'),  # absurd variance: whatever, never NaN
        (pose(base - 9.7, 3.0, 0.0), 'processed'),
    ]
    expected = {}
    for _, what in sequence:
        if what not in ('processed', 'any'):
            expected[what] = expected.get(what, 0) + 1
    start = out.count()
    before = len(out.diagnostics)
    for msg, _ in sequence:
        fix_pub.publish(msg)
    least = sum(w == 'processed' for _, w in sequence)
    assert wait_for(
        lambda: (
            out.count() >= start + least
            and (s := fix_status(out, before)) is not None
            and int(values(s)['received']) == len(sequence)
        ),
        20,
    ), node.text()
    s = fix_status(out, before)
    v = values(s)
    rejected = {k[len('rejected ') :]: int(n) for k, n in v.items() if k.startswith('rejected ')}
    assert {k: n for k, n in rejected.items() if k in expected} == expected, v
    assert int(v['received']) == int(v['processed']) + int(v['rejected'])
    assert int(v['processed']) in (least, least + 1)
    assert out.count() - start == int(v['processed'])
    assert out.all_finite()
    # after the 10 s jump back the bank restarted from its priors (first output after the reset)
    idx = start + 3
    np.testing.assert_allclose(out.probabilities[idx], PRIORS, atol=1e-12)
    assert out.stamps()[idx] == int((base - 10.0) * 1e9)
    bank = values(out.status('mm_estimator: bank'))
    assert bank['resets'] == '1' and bank['non-finite outputs skipped'] == '0'
    assert 'bank reset' in node.text()
    assert node.alive()


def test_all_rejected_is_error_and_silence_is_warn(ros, node, out, fix_pub):
    before = len(out.diagnostics)
    for k in range(5):
        fix_pub.publish(pose(2000.0 + k, math.nan, 0.0))

    def error_seen() -> bool:
        s = fix_status(out, before)
        return s is not None and level(s) == 2 and 'rejected' in s.message

    assert wait_for(error_seen, 10), [m.status for m in out.diagnostics[before:]][-1:]
    before = len(out.diagnostics)
    assert wait_for(
        lambda: (
            (s := fix_status(out, before)) is not None
            and level(s) == 1
            and 'no message for' in s.message
        ),
        10,
    )
    assert node.alive()


def test_wrong_type_publisher_is_a_clear_error(ros, env, node, out):
    from std_msgs.msg import String

    other = RosHarness(env, 'wrong_type')  # one DDS participant cannot hold two types of one topic
    pub = other.publisher(String, TOPIC, 10)
    try:
        before = len(out.diagnostics)
        assert wait_for(
            lambda: (
                (s := fix_status(out, before)) is not None
                and level(s) == 2
                and 'std_msgs/msg/String' in s.message
            ),
            10,
        ), node.text()
        s = fix_status(out, before)
        assert 'geometry_msgs/msg/PoseWithCovarianceStamped' in s.message
        assert re.search(
            r'topic /t/fix: publisher \S+ publishes std_msgs/msg/String, but the parameters '
            r'configure geometry_msgs/msg/PoseWithCovarianceStamped',
            node.text(),
        )
        pub.publish(String(data='not a pose'))
    finally:
        other.close()
    assert node.alive()


# ----------------------------------------------------------------------------- reset and parameters


def test_reset_service_returns_to_priors(ros, node, out, fix_pub):
    from std_srvs.srv import Trigger

    send_and_settle(
        ros, fix_pub, out, [pose(3000.0 + 0.1 * k, 10.0 * k, 0.0) for k in range(20)], 20
    )
    assert abs(out.probabilities[-1][0] - 0.5) > 0.1  # the data moved the probabilities
    resets = int(values(out.status('mm_estimator: bank'))['resets'])
    response = ros.call(Trigger, '/mm_estimator/reset', Trigger.Request())
    assert response.success and 'priors' in response.message
    send_and_settle(ros, fix_pub, out, [pose(3002.0, 20.0, 0.0)], 1)
    np.testing.assert_allclose(out.probabilities[-1], PRIORS, atol=1e-12)
    assert int(values(out.status('mm_estimator: bank'))['resets']) == resets + 1


def _set(ros, name: str, value):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
    return ros.call(SetParameters, '/mm_estimator/set_parameters', req).results[0]


def test_runtime_parameters_validated_and_applied(ros, node, out, fix_pub):
    from rcl_interfaces.srv import DescribeParameters, GetParameters

    bad = {
        ('min_probability', 0.6): '1/J',
        ('min_probability', 0.0): '0 < p',
        ('measurement.fix.gate', -1.0): '>= 0',
        ('min_probability', 'high'): 'number',
    }
    for (name, value), reason in bad.items():
        r = _set(ros, name, value)
        assert not r.successful and reason in r.reason, (name, value, r.reason)
    r = _set(ros, 'mode', 'imm')
    assert not r.successful and 'read-only' in r.reason.lower()
    assert _set(ros, 'min_probability', 0.05).successful
    # the floor applies: a straight line at 10 m/s pushes ct to the new floor 0.05
    from std_srvs.srv import Trigger

    ros.call(Trigger, '/mm_estimator/reset', Trigger.Request())
    send_and_settle(
        ros, fix_pub, out, [pose(4000.0 + 0.1 * k, 10.0 * k, 0.0) for k in range(30)], 30
    )
    assert abs(min(out.probabilities[-1]) - 0.05) < 1e-9, out.probabilities[-1]
    assert _set(ros, 'measurement.fix.gate', 3).successful  # an integer where a double is expected
    got = ros.call(
        GetParameters,
        '/mm_estimator/get_parameters',
        GetParameters.Request(names=['min_probability', 'measurement.fix.gate', 'mode']),
    )
    assert [
        got.values[0].double_value,
        got.values[1].integer_value,
        got.values[2].string_value,
    ] == [0.05, 3, 'floored']
    desc = ros.call(
        DescribeParameters,
        '/mm_estimator/describe_parameters',
        DescribeParameters.Request(names=['mode', 'min_probability', 'node.sensor_timeout']),
    )
    assert [d.read_only for d in desc.descriptors] == [True, False, False]
    assert all(d.description for d in desc.descriptors)
    # the gate applies: a 100 m outlier is gated out and counted
    before = len(out.diagnostics)
    n = out.count()
    fix_pub.publish(pose(4003.0, 400.0, 0.0))
    assert wait_for(
        lambda: (
            (s := fix_status(out, before)) is not None and values(s).get('rejected gated') == '1'
        ),
        10,
    )
    assert out.count() == n and values(fix_status(out, before))['gate'] == '3'


# ----------------------------------------------------------------------------- player and echo


def test_player_converter_matches_recorded_bytes():
    """The field-by-field converter (ROS 1 bags, --convert) gives the recorded messages of every bundled bag."""
    from rclpy.serialization import deserialize_message

    from mm_estimator.ros.echo import message_class
    from mm_estimator.ros.player import bag_items, bag_topics

    checked = set()
    # the rosbag2 bags (bags/jackal holds a ROS 1 bag, whose messages the player always converts)
    for bag in sorted(p for p in (ROOT / 'bags').iterdir() if (p / 'metadata.yaml').is_file()):
        types = bag_topics(bag, None)
        raw = bag_items(bag, types, False, 2.0)
        conv = bag_items(bag, types, True, 2.0)
        for (t1, topic, data), (t2, _, msg) in zip(raw, conv):
            assert t1 == t2
            assert deserialize_message(data, message_class(types[topic])) == msg
            checked.add(types[topic])
    assert {
        'nav_msgs/msg/Odometry',
        'sensor_msgs/msg/Imu',
        'geometry_msgs/msg/PointStamped',
        'geometry_msgs/msg/PoseWithCovarianceStamped',
        'std_msgs/msg/String',
    } <= checked


def test_player_publishes_every_message_and_clock(ros, env, tmp_path):
    """A small bag written here: every message arrives, in order, with /clock carrying the log times."""
    from geometry_msgs.msg import PointStamped as RclPoint
    from rosgraph_msgs.msg import Clock

    from mm_estimator.io.bagio import TYPESTORE, BagWriter

    Point = TYPESTORE.types['geometry_msgs/msg/PointStamped']
    Header = TYPESTORE.types['std_msgs/msg/Header']
    Time = TYPESTORE.types['builtin_interfaces/msg/Time']
    P = TYPESTORE.types['geometry_msgs/msg/Point']
    bag = tmp_path / 'tiny'
    t0 = 5_000_000_000
    with BagWriter(bag, {'/t/tiny': 'geometry_msgs/msg/PointStamped'}) as w:
        for k in range(40):
            t = t0 + k * 10_000_000
            w.write(
                '/t/tiny',
                t,
                Point(
                    header=Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id='odom'),
                    point=P(x=float(k), y=0.0, z=0.0),
                ),
            )
    points, sub = ros.collect(RclPoint, '/t/tiny')
    clock, csub = ros.collect(Clock, '/clock')
    try:
        player = start_player(
            bag, env, 2.0, ['/t/tiny'], ['--clock', '--wait-for', '/t/tiny', '/clock']
        )
        summary = finish_player(player, 60)
        assert 'played 40 messages' in summary
        assert wait_for(lambda: len(points) == 40 and len(clock) >= 40, 10), (
            len(points),
            len(clock),
        )
        assert [p.point.x for p in points] == [float(k) for k in range(40)]
        assert [c.clock.sec * 10**9 + c.clock.nanosec for c in clock] == [
            t0 + k * 10_000_000 for k in range(40)
        ]
    finally:
        ros.node.destroy_subscription(sub)
        ros.node.destroy_subscription(csub)


def test_echo_prints_yaml_of_a_discovered_topic(ros, env):
    from std_msgs.msg import Float64MultiArray

    pub = ros.publisher(Float64MultiArray, '/t/echo', 10)
    timer = ros.node.create_timer(0.05, lambda: pub.publish(Float64MultiArray(data=[0.25, 0.75])))
    try:
        done = subprocess.run(
            [
                PY,
                '-m',
                'mm_estimator.cli.main',
                'echo',
                '/t/echo',
                '--count',
                '2',
                '--timeout',
                '60',
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=90,
        )
    finally:
        ros.node.destroy_timer(timer)
        ros.node.destroy_publisher(pub)
    assert done.returncode == 0, done.stderr
    assert done.stdout.count('---') == 2
    assert 'layout:\n  dim: []\n  data_offset: 0\ndata:\n- 0.25\n- 0.75\n---' in done.stdout


def test_echo_format_matches_ros2_topic_echo():
    from geometry_msgs.msg import PointStamped

    from mm_estimator.ros.echo import format_message

    msg = PointStamped()
    msg.header.stamp.sec, msg.header.frame_id = 3, 'odom'
    msg.point.x = 1.5
    assert format_message(msg) == (
        'header:\n  stamp:\n    sec: 3\n    nanosec: 0\n  frame_id: odom\n'
        'point:\n  x: 1.5\n  y: 0.0\n  z: 0.0\n---'
    )


# ----------------------------------------------------------------------------- pure functions, files


def test_node_options_defaults_and_errors():
    opts = node_options({})
    assert (opts.reliability, opts.depth, opts.executor, opts.lifecycle) == (
        'best_effort',
        None,
        'events',
        False,
    )
    assert subscription_qos(opts).depth == 5  # SensorDataQoS keeps its depth
    assert subscription_qos(node_options({'node.qos.depth': 50})).depth == 50
    assert (
        subscription_qos(node_options({'node.qos.reliability': 'reliable'})).depth
        == NODE_DEFAULTS['node.qos.depth']
    )
    for flat, text in (
        ({'node.executor': 'fast'}, 'node.executor'),
        ({'node.sensor_timeout': 0}, 'positive'),
        ({'node.qos.depth': 2.5}, 'integer'),
        ({'node.lifecycle': 'yes'}, 'true or false'),
        ({'node.typo': 1}, 'unknown parameters'),
    ):
        with pytest.raises(ConfigError, match=text):
            node_options(flat)


def test_unquoted_y_is_read_as_replay_reads_it(tmp_path):
    src = tmp_path / 'p.yaml'
    src.write_text(
        'mm_estimator:\n  ros__parameters:\n    state: [x, y]\n    s: "n"\n    flag: true\n'
    )
    assert yaml11_booleans(src.read_text()) == ["'y' at line 3"]
    argv, notes = quote_params_files(
        ['node', '--ros-args', '--params-file', str(src)], str(tmp_path)
    )
    assert argv[3] != str(src) and len(notes) == 1 and 'line 3' in notes[0]
    assert (
        load_params_file(argv[3])
        == load_params_file(src)
        == {'state': ['x', 'y'], 's': 'n', 'flag': True}
    )
    assert yaml11_booleans(Path(argv[3]).read_text()) == []


def test_launch_file_compiles_and_uses_the_installed_config():
    launch = ROOT / 'launch' / 'mm_estimator.launch.py'
    py_compile.compile(str(launch), doraise=True)
    text = launch.read_text()
    assert "FindPackageShare('mm_estimator'), 'config'" in text
    assert "executable='mm_estimator_node'" in text
    default = re.search(r"DEFAULT_CONFIG = '([^']+)'", text).group(1)
    assert (ROOT / 'config' / default).is_file()
