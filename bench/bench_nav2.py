"""The node at a robot's rates: IMU 1 kHz, wheel odometry 100 Hz, GNSS 10 Hz into J = 3, TF on; and a relay node.

One publisher process sends the three streams for a few seconds (sensor_msgs/Imu every 1 ms, nav_msgs/Odometry
every 10 ms, sensor_msgs/NavSatFix every 100 ms; every header stamp unique, so an output's stamp names the
message it answers); the node runs three unicycle EKF members (no_slip, slip, agile) in imm mode with
``output.publish_tf: true`` and ``output.publish_on: measurement``.  This process listens as nav2 does: the
odometry output and /tf (the other three contract topics have no subscriber, so neither target publishes
them).  Targets, one after the other in the same run, with the same QoS, executor and observer:

* ``relay``: the node's ROS layer without the estimator (the latency floor): per message as many fixed
  output sets as the node publishes for it (one per measurement on the topic: two for an Imu or an
  Odometry, one for a NavSatFix; the odometry carrying the message's stamp) and one TFMessage, each topic
  published only while it has a matched subscription, as the node does;
* ``node``;
* ``relay, 1 set``: the relay of the earlier figures (one output set per message, no TF).

Reported per target: messages sent; for the node, received (its /diagnostics counters, per topic) and
rejected by reason; answered (stamps with an output here) and lost = sent - answered; outputs received
and their share of those expected; transforms received on /tf; the latency from a message's publication to
the receipt of each of its odometry outputs here (p50, p99); the target's CPU.  Asserts nothing.

Run: ``python bench/bench_nav2.py [--seconds 5] [--save-latency DIR] [--profile FILE]`` (about a minute).
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

import bench_node  # noqa: E402  (the Observer, serve() and the CPU helpers)

NAMESPACE = bench_node.NAMESPACE
BASE_NS = 1_000_000_000_000
TOPICS = {
    '/bench/imu': 'sensor_msgs/msg/Imu',
    '/bench/wheel': 'nav_msgs/msg/Odometry',
    '/bench/gnss': 'sensor_msgs/msg/NavSatFix',
}
DATUM = (55.6572, 12.2696, 40.0)


OPTIONS: dict = {'tf': True, 'profile': '', 'save': '', 'one_set': False}  # set by the options


def params() -> dict:
    """Three unicycles with a gyro bias (calm, slipping, agile) in imm; IMU yaw and gyro, wheel speed and yaw
    rate, GNSS x, y; TF on, outputs per measurement; the node's default (best effort) subscriptions."""
    flat: dict = {
        'state': ['x', 'y', 'yaw', 'v', 'wz', 'gyro_bias_z', 'wheel_slip', 'vx', 'vy'],
        'mode': 'imm',
        'min_probability': 0.01,
        'mean_sojourn_times': [5.0, 3.0, 3.0],
        'models': ['no_slip', 'slip', 'agile'],
        'measurements': ['wheel_speed', 'wheel_yaw_rate', 'imu_yaw', 'gyro', 'gnss'],
        'output.namespace': NAMESPACE,
        'output.publish_tf': OPTIONS['tf'],
        'output.publish_on': 'measurement',
        'node.diagnostics_period': 0.5,
    }
    for name, q, slip in (('no_slip', 0.5, False), ('slip', 0.5, True), ('agile', 5.0, False)):
        flat.update(
            {
                f'model.{name}.kind': 'unicycle',
                f'model.{name}.q': [q, 0.05],
                f'model.{name}.gyro_bias': True,
                f'model.{name}.q_bias': 1e-6,
                f'model.{name}.prior': 1.0 / 3,
            }
        )
        if slip:
            flat[f'model.{name}.wheel_slip'] = True
            flat[f'model.{name}.q_slip'] = 5.0
    meas = {
        'wheel_speed': (
            '/bench/wheel',
            'nav_msgs/msg/Odometry',
            'twist.twist.linear.x',
            'v + wheel_slip',
        ),
        'wheel_yaw_rate': ('/bench/wheel', 'nav_msgs/msg/Odometry', 'twist.twist.angular.z', 'wz'),
        'imu_yaw': ('/bench/imu', 'sensor_msgs/msg/Imu', 'orientation.yaw', 'yaw'),
        'gyro': ('/bench/imu', 'sensor_msgs/msg/Imu', 'angular_velocity.z', 'wz + gyro_bias_z'),
    }
    for name, (topic, type_, field, state) in meas.items():
        flat.update(
            {
                f'measurement.{name}.topic': topic,
                f'measurement.{name}.type': type_,
                f'measurement.{name}.fields': [field],
                f'measurement.{name}.states': [state],
                f'measurement.{name}.noise': 'message',
            }
        )
    flat.update(
        {
            'measurement.gnss.topic': '/bench/gnss',
            'measurement.gnss.type': 'sensor_msgs/msg/NavSatFix',
            'measurement.gnss.fields': ['position.x', 'position.y'],
            'measurement.gnss.states': ['x', 'y'],
            'measurement.gnss.noise': 'message',
            'measurement.gnss.datum': list(DATUM),
        }
    )
    return flat


def fill_messages(imu: Any, wheel: Any, fix: Any) -> tuple[Any, Any, Any]:
    """The three message objects' constant fields (frames, covariances, fix status)."""
    imu.header.frame_id = wheel.header.frame_id = 'base_link'
    wheel.child_frame_id, fix.header.frame_id = 'base_link', 'gnss'
    imu.orientation_covariance[0::4] = [1e-4] * 3
    imu.angular_velocity_covariance[0::4] = [1e-4] * 3
    imu.linear_acceleration_covariance[0::4] = [1e-2] * 3
    wheel.twist.covariance[0::7] = [1e-2] * 6
    fix.status.status = 0
    fix.position_covariance[0::4] = [0.25, 0.25, 1.0]
    fix.position_covariance_type = 2
    return imu, wheel, fix


def step_messages(k: int, imu: Any, wheel: Any, fix: Any) -> list[tuple[str, Any]]:
    """Tick k of the 1 ms grid (a circle at 1 m/s, 0.2 rad/s): the IMU, every 10th tick the wheel
    odometry (stamp + 100 us), every 100th the GNSS fix (stamp + 200 us), filled in place."""
    v, w = 1.0, 0.2
    yaw = w * (k * 1e-3)
    stamp = BASE_NS + k * 1_000_000
    imu.header.stamp.sec, imu.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    imu.orientation.z, imu.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
    imu.angular_velocity.z = w
    out = [('/bench/imu', imu)]
    if k % 10 == 0:
        s = stamp + 100_000
        wheel.header.stamp.sec, wheel.header.stamp.nanosec = divmod(s, 1_000_000_000)
        wheel.twist.twist.linear.x, wheel.twist.twist.angular.z = v, w
        out.append(('/bench/wheel', wheel))
    if k % 100 == 0:
        s = stamp + 200_000
        x, y = v / w * math.sin(yaw), v / w * (1 - math.cos(yaw))
        fix.header.stamp.sec, fix.header.stamp.nanosec = divmod(s, 1_000_000_000)
        fix.latitude = DATUM[0] + y / 6_371_000 * 180 / math.pi
        fix.longitude = (
            DATUM[1] + x / (6_371_000 * math.cos(math.radians(DATUM[0]))) * 180 / math.pi
        )
        fix.altitude = DATUM[2]
        out.append(('/bench/gnss', fix))
    return out


def run_publisher(seconds: float, out: str) -> None:
    """The three streams on a 1 ms grid (:func:`step_messages`); the (stamp, send time) of every message
    into <out>/sent.npy."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu, NavSatFix

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f'bench_nav2_publisher_{os.getpid()}', context=ctx)
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
    pubs = {
        '/bench/imu': node.create_publisher(Imu, '/bench/imu', qos),
        '/bench/wheel': node.create_publisher(Odometry, '/bench/wheel', qos),
        '/bench/gnss': node.create_publisher(NavSatFix, '/bench/gnss', qos),
    }
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not all(
        p.get_subscription_count() for p in pubs.values()
    ):
        time.sleep(0.02)
    time.sleep(1.0)
    imu, wheel, fix = fill_messages(Imu(), Odometry(), NavSatFix())
    n = int(seconds * 1000)
    sent = np.zeros((2, n + n // 10 + n // 100 + 3), np.int64)
    i = 0
    start = time.monotonic_ns()
    for k in range(n):
        due = start + k * 1_000_000
        now = time.monotonic_ns()
        if due > now:
            time.sleep((due - now) * 1e-9)
        for topic, msg in step_messages(k, imu, wheel, fix):
            st = msg.header.stamp
            sent[:, i] = st.sec * 1_000_000_000 + st.nanosec, time.monotonic_ns()
            pubs[topic].publish(msg)
            i += 1
    np.save(Path(out) / 'sent.npy', sent[:, :i])
    time.sleep(0.5)
    node.destroy_node()
    ctx.try_shutdown()


def outputs_per_message() -> dict[str, int]:
    """Per input topic: how many output sets the node publishes for one of its messages (one per
    measurement configured on the topic: the output contract, one per processed measurement)."""
    flat = params()
    names = flat['measurements']
    return {t: sum(flat[f'measurement.{m}.topic'] == t for m in names) for t in TOPICS}


def relay_callbacks(node: Any, one_set: bool = False) -> dict[str, Any]:
    """Per input topic the relay's callback on ``node`` (raw bytes in): the node's ROS layer without the
    estimator.  Per message as many fixed output sets as the node publishes for it
    (:func:`outputs_per_message`: two for an Imu or an Odometry, one for a NavSatFix), each the four
    contract topics, the odometry carrying the message's stamp, and one TFMessage; like the node, a
    topic without a matched subscription is not published (its matched count read per message).
    ``one_set``: the relay of the earlier figures (one output set per message, no TF)."""
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray

    from mm_estimator.io.outputs import TOPICS as OUT
    from mm_estimator.io.outputs import topic_names
    from mm_estimator.ros.tf import TF_QOS, TF_TOPIC, tf_message_type

    names = topic_names(NAMESPACE)
    out_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    sizes = {'model_probabilities': 3, 'state': 9, 'covariance': 81}
    fixed: list[tuple[Any, bytes]] = []
    odom_pub: Any = None
    odom = bytearray()
    for key, type_name in OUT.items():
        cls = Odometry if type_name.endswith('Odometry') else Float64MultiArray
        pub = node.create_publisher(cls, names[key], out_qos)
        msg = cls() if cls is Odometry else Float64MultiArray(data=[0.5] * sizes[key])
        if cls is Odometry:
            odom_pub, odom = pub, bytearray(serialize_message(msg))
        else:
            fixed.append((pub, serialize_message(msg)))
    tf_pub, tf = None, bytearray()
    tf_type = tf_message_type() if OPTIONS['tf'] and not one_set else None
    if tf_type is not None:
        from geometry_msgs.msg import TransformStamped

        tf_pub = node.create_publisher(tf_type, TF_TOPIC, TF_QOS)
        tf = bytearray(serialize_message(tf_type(transforms=[TransformStamped()])))
    per_message = outputs_per_message()
    if one_set:
        per_message = dict.fromkeys(per_message, 1)

    def relay(sets: int, raw: bytes) -> None:
        live = [(pub, data) for pub, data in fixed if pub.get_subscription_count()]
        to_odom = odom_pub.get_subscription_count()
        odom[4:12] = raw[4:12]
        for _ in range(sets):
            for pub, data in live:
                pub.publish(data)
            if to_odom:
                odom_pub.publish(bytes(odom))
        if tf_pub is not None and tf_pub.get_subscription_count():
            tf[8:16] = raw[4:12]  # the TransformStamped's stamp
            tf_pub.publish(bytes(tf))

    return {topic: functools.partial(relay, n) for topic, n in per_message.items()}


def run_relay() -> None:
    """The relay node (:func:`relay_callbacks`), subscribed raw with the node's QoS and executor."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import Imu, NavSatFix

    from mm_estimator.config.node_options import node_options
    from mm_estimator.ros.node import subscription_qos

    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('mm_estimator', context=ctx)
    callbacks = relay_callbacks(node, OPTIONS['one_set'])
    qos = subscription_qos(node_options({}))
    for topic, cls in (
        ('/bench/imu', Imu),
        ('/bench/wheel', Odometry),
        ('/bench/gnss', NavSatFix),
    ):
        node.create_subscription(cls, topic, callbacks[topic], qos, raw=True)
    import signal

    stop: list[int] = []
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    ex = EventsExecutor(context=ctx)
    ex.add_node(node)
    while not stop:
        ex.spin_once(timeout_sec=0.1)
    node.destroy_node()
    ctx.try_shutdown()


def bench_messages(seconds: float) -> list[tuple[str, bytes]]:
    """The publisher's messages (topic, CDR bytes) in publishing order, serialised by rclpy."""
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu, NavSatFix

    imu, wheel, fix = fill_messages(Imu(), Odometry(), NavSatFix())
    out = []
    for k in range(int(seconds * 1000)):
        for topic, msg in step_messages(k, imu, wheel, fix):
            out.append((topic, serialize_message(msg)))
    return out


def in_process(seconds: float) -> None:
    """The node's and the relay's callbacks in this process, fed the publisher's messages (the first
    second not timed), the odometry output and /tf subscribed (not spun: their publishes go to a matched
    reader, as in the bench): thread CPU per message by topic; then the node's again with its parts
    timed (the estimator call, the outputs, the windows, TF; a few µs of timer overhead each)."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.logging import LoggingSeverity
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from mm_estimator.ros.node import EstimatorRuntime
    from mm_estimator.ros.tf import TF_QOS, TF_TOPIC, tf_message_type

    msgs = bench_messages(seconds + 1.0)
    warm, timed = msgs[:1110], msgs[1110:]
    tt = time.thread_time_ns
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ['ROS_DOMAIN_ID']))
    listener = Node('bench_nav2_listener', context=ctx)
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    listener.create_subscription(
        Odometry, f'{NAMESPACE}/odometry', lambda m: None, reliable, raw=True
    )
    tf_type = tf_message_type()
    if tf_type is not None:
        listener.create_subscription(tf_type, TF_TOPIC, lambda m: None, TF_QOS, raw=True)

    def per_topic(call: Any) -> dict[str, np.ndarray]:
        for topic, raw in warm:
            call(topic, raw)
        parts.clear()
        got: dict[str, list[int]] = {}
        for topic, raw in timed:
            t0 = tt()
            call(topic, raw)
            got.setdefault(topic, []).append(tt() - t0)
        return {t: np.array(v) * 1e-3 for t, v in got.items()}

    def matched(pubs: list[Any]) -> None:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not all(p.get_subscription_count() for p in pubs):
            time.sleep(0.05)

    rows = []
    parts: dict[str, list[int]] = {}
    node = Node(
        'mm_estimator',
        context=ctx,
        parameter_overrides=[Parameter(k, value=v) for k, v in params().items()],
    )
    node.get_logger().set_level(LoggingSeverity.ERROR)
    rt = EstimatorRuntime(node)
    rt.declare()
    rt.configure()
    rt.activate()
    matched([rt.publishers['odometry']] + ([rt.tf.publisher] if rt.tf is not None else []))
    rows.append(('node', per_topic(rt.on_message)))

    def timed_part(obj: Any, name: str, label: str) -> None:
        f = getattr(obj, name)

        def g(*a: Any, **k: Any) -> Any:
            t0 = tt()
            try:
                return f(*a, **k)
            finally:
                parts.setdefault(label, []).append(tt() - t0)

        setattr(obj, name, g)

    assert rt.est is not None and rt.member_path is not None
    timed_part(rt.member_path, 'handle_raw', 'estimator call (MergedPath.handle_raw)')
    timed_part(rt.est, 'handle_raw', 'estimator call, general path (NavSatFix)')
    timed_part(rt, 'publish', 'outputs (encode, publish)')
    timed_part(rt, 'record', 'NIS and whiteness windows')
    if rt.tf is not None:
        timed_part(rt.tf, 'on_estimate', 'TF')
    split = per_topic(rt.on_message)
    node_parts = dict(parts)
    node.destroy_node()
    relay_node = Node('bench_nav2_relay', context=ctx)
    callbacks = relay_callbacks(relay_node)
    matched([p for p in relay_node.publishers if p.topic_name.endswith(('/odometry', '/tf'))])
    rows.append(('relay', per_topic(lambda topic, raw: callbacks[topic](raw))))
    relay_node.destroy_node()
    listener.destroy_node()
    ctx.try_shutdown()
    n = len(timed)
    print(f'\nIn-process, thread CPU per message ({n} messages after {len(warm)} untimed):')
    print('| target | topic | messages | mean µs | p50 µs | p99 µs |')
    print('|---|---|---|---|---|---|')
    for kind, got in rows:
        for topic, v in got.items():
            print(
                f'| {kind} | {topic} | {len(v)} | {v.mean():.1f} | {np.percentile(v, 50):.1f} | '
                f'{np.percentile(v, 99):.1f} |'
            )
        every = np.concatenate(list(got.values()))
        print(
            f'| {kind} | all | {len(every)} | {every.mean():.1f} | {np.percentile(every, 50):.1f} | {np.percentile(every, 99):.1f} |'
        )
    total = np.concatenate(list(split.values())).sum()
    print(
        f"\nThe node's parts (timed again; the callback {total * 1e-3 / n * 1e3:.1f} µs a message with the timers):"
    )
    print('| part | calls per message | µs per message |')
    print('|---|---|---|')
    for label, v in node_parts.items():
        print(f'| {label} | {len(v) / n:.2f} | {sum(v) * 1e-3 / n:.1f} |')


def listen_tf(obs: bench_node.Observer) -> Any:
    """A /tf subscription on the observer's node (tf2_ros's listener QoS, raw: only counted), as nav2's
    TF listeners are on a robot, so that the transforms are published; None without tf2_msgs."""
    from mm_estimator.ros.tf import TF_QOS, TF_TOPIC, tf_message_type

    tf_type = tf_message_type()
    if tf_type is None:
        return None
    got = [0]

    def on_tf(raw: bytes) -> None:
        got[0] += 1

    sub = obs.node.create_subscription(tf_type, TF_TOPIC, on_tf, TF_QOS, raw=True)
    sub.received = got  # type: ignore[attr-defined]
    return sub


def measure(
    kind: str, seconds: float, env: dict, obs: bench_node.Observer, tf_sub: Any, tmp: Path
) -> dict:
    """One run: the target (node or relay) up, the publisher, the latencies from the observer's receipts;
    the outputs expected (the node's output sets per message), the transforms received on /tf, and for
    the node its measurements received and rejected by reason (its /diagnostics)."""
    from mm_estimator.config.params import write_params_file

    if kind == 'node':
        tmp.mkdir(parents=True, exist_ok=True)
        path = tmp / 'nav2_bench.yaml'
        write_params_file(path, params())
        profile = ['-m', 'cProfile', '-o', OPTIONS['profile']] if OPTIONS['profile'] else []
        cmd = [
            sys.executable,
            *profile,
            '-m',
            'mm_estimator.ros.node',
            '--ros-args',
            '--params-file',
            str(path),
        ]
    else:
        cmd = [
            sys.executable,
            __file__,
            '--relay',
            *(['--one-set'] if kind == 'relay, 1 set' else []),
        ]
    target = bench_node.start(cmd, env)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (
            obs.odom.get_publisher_count()
            and (tf_sub is None or not OPTIONS['tf'] or tf_sub.get_publisher_count())
        ):
            time.sleep(0.05)
        time.sleep(1.0)
        del obs.receipts[:]
        tf0 = tf_sub.received[0] if tf_sub is not None else 0
        cpu0 = bench_node.cpu_seconds(target.pid)
        out = tmp / kind
        out.mkdir(parents=True)
        pub = bench_node.start(
            [sys.executable, __file__, '--publisher', str(seconds), str(out)], env
        )
        pub.wait(seconds + 60)
        cpu = bench_node.cpu_seconds(target.pid) - cpu0
        bench_node.settle(obs.count)
        if tf_sub is not None:
            bench_node.settle(lambda: tf_sub.received[0], quiet_s=0.5)
        tf_got = tf_sub.received[0] - tf0 if tf_sub is not None else 0
        processed, received, rejected = -1, {}, {}
        if kind == 'node':
            time.sleep(1.2)  # one more /diagnostics after the last message (period 0.5 s)
        for s in obs.diag.status if obs.diag is not None and kind == 'node' else ():
            v = {kv.key: kv.value for kv in s.values}
            if s.name.startswith('mm_estimator: bank'):
                processed = int(v['processed measurements'])
            elif s.name.startswith('mm_estimator: measurement'):
                received[v['topic']] = int(v['received'])  # the streams of a topic: the same count
                for key, n in v.items():
                    if key.startswith('rejected '):
                        reason = key[len('rejected ') :]
                        rejected[reason] = rejected.get(reason, 0) + int(n)
    finally:
        target.send_signal(2)
        target.wait(15)
    sent = np.load(out / 'sent.npy')
    when = dict(zip(sent[0].tolist(), sent[1].tolist()))
    rec = np.frombuffer(obs.receipts, np.int64).reshape(-1, 2)
    lat = np.array([r - when[s] for s, r in rec.tolist() if s in when]) * 1e-6
    if OPTIONS['save']:  # (stamp, send, receipt) ns per output received
        rows = [(s, when[s], r) for s, r in rec.tolist() if s in when]
        np.save(
            Path(OPTIONS['save']) / f'latency_{kind.replace(", ", "_").replace(" ", "_")}.npy',
            np.array(rows, np.int64),
        )
    answered = len({s for s, _ in rec.tolist()} & set(when))
    sets = outputs_per_message()
    offset = {0: '/bench/imu', 100_000: '/bench/wheel', 200_000: '/bench/gnss'}
    expected = sum(sets[offset[int(t) % 1_000_000]] for t in sent[0].tolist())
    return {
        'kind': kind,
        'sent': sent.shape[1],
        'answered': answered,
        'outputs': len(rec),
        'expected': expected,
        'tf': tf_got,
        'received': sum(received.values()) if received else -1,
        'rejected': rejected,
        'processed': processed,
        'p50': float(np.percentile(lat, 50)) if lat.size else math.nan,
        'p99': float(np.percentile(lat, 99)) if lat.size else math.nan,
        'cpu': cpu / seconds,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=5.0, help='publishing time (default 5)')
    ap.add_argument(
        '--no-tf', action='store_true', help='the node with output.publish_tf false too'
    )
    ap.add_argument(
        '--profile',
        metavar='FILE',
        default='',
        help="run the node under cProfile, its stats into FILE (pstats); the latency figures are then the profiler's",
    )
    ap.add_argument(
        '--save-latency',
        metavar='DIR',
        default='',
        help='save every output received as (stamp, send, receipt) ns rows, DIR/latency_<target>.npy',
    )
    ap.add_argument(
        '--in-process',
        action='store_true',
        help="also the node's and the relay's callback CPU per message in this process, and the node's parts",
    )
    ap.add_argument('--publisher', nargs=2, help=argparse.SUPPRESS)
    ap.add_argument('--relay', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument('--one-set', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.publisher:
        run_publisher(float(args.publisher[0]), args.publisher[1])
        return 0
    if args.relay:
        OPTIONS['one_set'] = args.one_set
        run_relay()
        return 0
    OPTIONS['profile'] = str(Path(args.profile).resolve()) if args.profile else ''
    if args.save_latency:
        OPTIONS['save'] = str(Path(args.save_latency).resolve())
        Path(OPTIONS['save']).mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONPATH=str(ROOT))
    env.setdefault('ROS_DOMAIN_ID', str(60 + os.getpid() % 40))
    env.setdefault('OPENBLAS_NUM_THREADS', '1')
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')})
    print(
        f'bench_nav2: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; IMU 1 kHz, wheel '
        f'100 Hz, GNSS 10 Hz for {args.seconds:g} s; J = 3, TF on; ROS_DOMAIN_ID {env["ROS_DOMAIN_ID"]}',
        flush=True,
    )
    obs = bench_node.Observer(env)
    tf_sub = listen_tf(obs)
    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix='bench_nav2_') as tmp:
            for kind in ('relay', 'node', 'relay, 1 set'):
                rows.append(measure(kind, args.seconds, env, obs, tf_sub, Path(tmp) / kind))
            if args.no_tf:
                OPTIONS['tf'] = False
                rows.append(measure('node', args.seconds, env, obs, tf_sub, Path(tmp) / 'no_tf'))
                rows[-1]['kind'] = 'node, no TF'
    finally:
        obs.close()
    print(
        '| target | sent | received | answered | lost | outputs | of expected | /tf | rejected | '
        'p50 ms | p99 ms | CPU |'
    )
    print('|---|---|---|---|---|---|---|---|---|---|---|---|')
    for r in rows:
        relayed = r['kind'].startswith('relay')
        rejected = ', '.join(f'{k} {n}' for k, n in sorted(r['rejected'].items())) or '0'
        expected = r['sent'] if r['kind'] == 'relay, 1 set' else r['expected']
        print(
            f'| {r["kind"]} | {r["sent"]} | {"" if relayed else r["received"]} | {r["answered"]} | '
            f'{r["sent"] - r["answered"]} | {r["outputs"]} | {r["outputs"] / expected:.1%} | '
            f'{r["tf"]} | {"" if relayed else rejected} | {r["p50"]:.2f} | {r["p99"]:.2f} | '
            f'{r["cpu"]:.0%} |'
        )
    relay, node, one = rows[:3]
    print(
        f'node p99 / relay p99: {node["p99"] / relay["p99"]:.2f} '
        f'(against the one-set relay: {node["p99"] / one["p99"]:.2f}); 1.5 asked'
    )
    if args.in_process:
        in_process(args.seconds)
    return 0


if __name__ == '__main__':
    sys.exit(main())
