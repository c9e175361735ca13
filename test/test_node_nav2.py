"""The node in a nav2 stack (issue 21), through DDS: TF from two instances (local + global) on the ugv bag,
outputs at a fixed rate on sim time equal to replay's prediction, set_pose, the odometry topic name and
planar outputs, and the node without tf2_msgs.

Domain: ROS_DOMAIN_ID 140 + pid % 40 (the other node test modules use 60 and 100 and up).
"""

from __future__ import annotations

import math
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
    start_player,
    values,
    wait_for,
)
from test_node_late import untied_bag

from mm_estimator.config.params import load_config, parse_config
from mm_estimator.config.params import write_params_file as write_rcl_params_file
from mm_estimator.estimator.history import bank_restore, bank_snapshot
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import stream_sorted
from mm_estimator.io.cdr import decode
from mm_estimator.io.transforms import (
    TransformBuffer,
    compose,
    decode_transforms,
    yaw_of,
)

pytestmark = pytest.mark.ros

BAG = ROOT / 'bags' / 'ugv'
LOCAL = ROOT / 'config' / 'ugv_local.yaml'
GLOBAL = ROOT / 'config' / 'ugv_global.yaml'
SECONDS = 12.0  # of the ugv bag: GNSS fixes throughout (the outage starts at 14 s)
RATE = 4.0
TOPICS = ['/imu', '/wheel/odom', '/gnss']


@pytest.fixture(scope='module')
def env() -> dict[str, str]:
    return dds_env(140)


@pytest.fixture(scope='module')
def ros(env):
    harness = RosHarness(env, 'mm_estimator_test_nav2')
    yield harness
    harness.close()


def tf_type():
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:  # pragma: no cover - make test builds it first
        pytest.fail('tf2_msgs is not installed: run `make tf2-msgs` (make test does)')
    return TFMessage


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def odom_pose(msg) -> tuple[int, float, float, float, float]:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return stamp_ns(msg.header), p.x, p.y, p.z, yaw_of((q.x, q.y, q.z, q.w))


def last_at_stamp(rows) -> dict[int, tuple]:
    return {r[0]: r for r in rows}


# ----------------------------------------------------------------------------- two instances, TF


@pytest.fixture(scope='module')
def ugv_slice(tmp_path_factory) -> Path:
    """The first SECONDS of the ugv bag with wheel and GNSS stamps moved 1 and 2 ms later (one stamp
    order at the nodes, whatever the arrival order of equal stamps)."""
    return untied_bag(
        BAG,
        tmp_path_factory.mktemp('nav2') / 'ugv',
        SECONDS,
        {'/wheel/odom': 1_000_000, '/gnss': 2_000_000},
    )


@pytest.fixture(scope='module')
def dual(ros, env, ugv_slice, tmp_path_factory):
    """The local and global instances (sim time from the player's /clock), the bag played at 4x; what
    the test process heard on /tf, the odometry and the local's contract topics."""
    TFMessage = tf_type()
    from nav_msgs.msg import Odometry

    logs = tmp_path_factory.mktemp('dual_logs')
    tf_msgs, tf_sub = ros.collect(TFMessage, '/tf', 10000, convert=decode_transforms)
    local_odom, s1 = ros.collect(Odometry, '/odometry/local', 10000, convert=odom_pose)
    global_odom, s2 = ros.collect(Odometry, '/odometry/global', 10000, convert=odom_pose)
    local_out = Outputs(ros, '/mm_estimator/local')
    common = ['-p', 'use_sim_time:=true', '-p', 'node.qos.reliability:=reliable']
    common += ['-p', 'node.qos.depth:=1000', '-p', 'node.qos.output_depth:=10000']
    # messages of different topics may be taken in another order than sent: late ones roll back
    common += ['-p', 'node.history_length:=0.5']
    local = NodeProcess(
        ['--params-file', str(LOCAL), '-r', '__ns:=/local', *common], env, logs / 'local.log'
    )
    # the bag at 4x: 0.5 s of bag time is 125 ms of wall time, too little for a loaded machine
    glob = NodeProcess(
        ['--params-file', str(GLOBAL), '-r', '__ns:=/global', *common]
        + ['-p', 'output.transform_max_age:=2.0'],
        env,
        logs / 'global.log',
    )
    player = None
    try:
        assert wait_for(
            lambda: (
                (
                    all(sub.get_publisher_count() > 0 for sub in local_out.subs[:3])
                    and s1.get_publisher_count() > 0
                    and s2.get_publisher_count() > 0
                    and tf_sub.get_publisher_count() >= 2
                    # both nodes subscribed to every input (the player waits for one subscriber only)
                    and all(ros.node.count_subscribers(t) >= 2 for t in ('/imu', '/wheel/odom'))
                    and ros.node.count_subscribers('/gnss') >= 1
                )
                or not (local.alive() and glob.alive())
            ),
            90,
        ), local.text() + glob.text()
        assert local.alive() and glob.alive(), local.text() + glob.text()
        assert tf_msgs == [] and local_odom == []  # nothing before the first measurement
        # the player waits for one subscriber per topic: time for the other node's to match too
        player = start_player(ugv_slice, env, RATE, TOPICS, ['--clock', '--start-delay', '3'])
        finish_player(player)
        counts: list[tuple[int, int, int]] = []
        assert wait_for(
            lambda: (
                counts.append((len(tf_msgs), len(local_odom), len(global_odom)))
                or counts[-20:] == [counts[-1]] * 20
            ),
            30,
        )
        time.sleep(1.5)  # the last diagnostics
        local_text, global_text = local.text(), glob.text()
        bank_status = {
            (st.hardware_id, st.name): values(st)
            for msg in local_out.diagnostics
            for st in msg.status
            if st.name.startswith('mm_estimator: ')
        }
    finally:
        if player is not None and player.poll() is None:
            player.kill()
            player.wait()
        rc_local, rc_global = local.stop(), glob.stop()
        for sub in (tf_sub, s1, s2):
            ros.node.destroy_subscription(sub)
        local_out.close()
    assert rc_local == 0 and rc_global == 0, local.text() + glob.text()
    transforms = [t for msg in tf_msgs for t in msg]
    result = {
        'odom_base': [T for p, c, T in transforms if (p, c) == ('odom', 'base_link')],
        'map_odom': [T for p, c, T in transforms if (p, c) == ('map', 'odom')],
        'local_odom': list(local_odom),
        'global_odom': list(global_odom),
        'local_state': list(local_out.state),
        'local_covariance': list(local_out.covariance),
        'local_probabilities': list(local_out.probabilities),
        'local_log': local_text,
        'global_log': global_text,
        'bank_status': bank_status,
    }
    return result


def test_start_up_log_says_which_tf_from_what(dual):
    assert 'TF: publishing odom -> base_link on /tf from the fused pose' in dual['local_log']
    assert (
        'TF: publishing map -> odom on /tf = T(map, base_link) from the fused pose * '
        'T(odom, base_link)^-1 from /tf'
    ) in dual['global_log']


def test_local_tf_is_its_odometry_in_order_at_the_rate(dual, ugv_slice):
    ob, odom = dual['odom_base'], dual['local_odom']
    assert len(ob) > 0.9 * SECONDS * 50
    stamps = np.array([T.stamp_ns for T in ob])
    assert np.all(np.diff(stamps) > 0), 'TF stamps in order, one per stamp'
    topics = Estimator(load_config(LOCAL)).topic_types
    first_measurement = min(t for chunk in stream_sorted(ugv_slice, topics) for t, *_ in chunk)
    assert stamps[0] >= first_measurement  # no TF before initialisation
    # 50 +- 1 per simulated second (the whole seconds between the first and the last)
    sec = (stamps - stamps[0]) // 1_000_000_000
    per_second = np.bincount(sec)[:-1]
    assert len(per_second) >= SECONDS - 2
    assert np.all(np.abs(per_second - 50) <= 1), per_second
    # and the outputs themselves (publish_on: rate), per simulated second
    out_stamps = np.array(sorted({r[0] for r in odom}))
    out_per_second = np.bincount((out_stamps - out_stamps[0]) // 1_000_000_000)[:-1]
    assert len(out_per_second) >= SECONDS - 2
    assert np.all(np.abs(out_per_second - 50) <= 1), out_per_second
    # each odom -> base_link is the local's odometry output at its stamp
    by_stamp = last_at_stamp(odom)
    for T in ob:
        t, x, y, z, yaw = by_stamp[T.stamp_ns]
        assert T.t == pytest.approx((x, y, 0.0), abs=1e-9)
        assert z == 0.0
        assert abs(math.remainder(yaw_of(T.q) - yaw, 2 * math.pi)) < 1e-9


def test_map_odom_composed_with_odom_base_gives_the_global_estimate(dual):
    """At each map -> odom stamp: map -> odom * (odom -> base_link from /tf at that stamp, interpolated)
    is the global instance's pose (its odometry output at that stamp) to 1e-9."""
    mo, ob, glob = dual['map_odom'], dual['odom_base'], dual['global_odom']
    global_stamps = sorted({r[0] for r in glob})
    assert len(mo) > 0.8 * len(global_stamps), (len(mo), len(global_stamps), dual['bank_status'])
    stamps = np.array([T.stamp_ns for T in mo])
    assert np.all(np.diff(stamps) > 0)
    buf = TransformBuffer(keep_ns=10**12)
    for T in ob:
        buf.add(T)
    by_stamp = last_at_stamp(glob)
    worst_p = worst_yaw = 0.0
    for T in mo:
        T_ob = buf.at(T.stamp_ns, 500_000_000)
        assert T_ob is not None
        mb = compose(T, T_ob)
        t, x, y, _, yaw = by_stamp[T.stamp_ns]
        worst_p = max(worst_p, abs(mb.t[0] - x), abs(mb.t[1] - y), abs(mb.t[2]))
        worst_yaw = max(worst_yaw, abs(math.remainder(yaw_of(mb.q) - yaw, 2 * math.pi)))
    assert worst_p < 1e-9 and worst_yaw < 1e-9, (worst_p, worst_yaw, dual['bank_status'])
    # map and odom differ (the GNSS fixes pull the global pose; the local one drifts)
    assert max(abs(T.t[0]) + abs(T.t[1]) for T in mo) > 1e-3


def reference_states(bag: Path, cfg) -> tuple[Estimator, list[tuple[int, object]]]:
    """An Estimator of cfg over the bag's topics in stamp order, and (the bank's stamp, its snapshot)
    after each message that changed the bank."""
    est = Estimator(cfg)
    items = [it for chunk in stream_sorted(bag, est.topic_types) for it in chunk]
    snaps: list[tuple[int, object]] = []
    for _, _, topic, raw in items:
        d = decode(est.topic_types[topic], [raw])
        if est.handle_decoded(topic, d, 0):
            snaps.append((int(est.bank.t_ns or 0), bank_snapshot(est.bank)))
    return est, snaps


def test_rate_outputs_are_replays_prediction_from_the_last_applied_measurement(dual, ugv_slice):
    """Each output of the local instance (output.rate 50, --clock) equals Estimator.predicted (what
    replay --output-rate uses) from the state after some measurement stamped at or before the tick,
    to the tick's stamp: probabilities, state and covariance to 1e-9."""
    cfg = load_config(LOCAL)
    est, snaps = reference_states(ugv_slice, cfg)
    snap_stamps = np.array([t for t, _ in snaps])
    n = min(len(dual['local_state']), len(dual['local_odom']), len(dual['local_covariance']))
    assert n > 0.9 * SECONDS * 50
    unmatched = []
    lag = []  # measurements between the tick's base and the last one stamped at or before the tick
    j = 0  # the node's base estimate only moves forward: search from the previous tick's base
    for k in range(n):
        T = dual['local_odom'][k][0]
        want_mean = dual['local_state'][k]
        want_cov = dual['local_covariance'][k]
        want_p = dual['local_probabilities'][k]
        i = int(np.searchsorted(snap_stamps, T, side='right')) - 1
        found = None
        for m in range(j, i + 1):
            bank_restore(est.bank, snaps[m][1])
            p = est.predicted(T)
            assert p is not None
            if (
                np.abs(p.mean - want_mean).max() < 1e-9
                and np.abs(p.covariance.ravel() - want_cov).max() < 1e-9
                and np.abs(p.probabilities - want_p).max() < 1e-9
            ):
                found = m
                break
        if found is None:
            unmatched.append(T)
        else:
            j = found
            lag.append(i - found)
    assert not unmatched, (
        f'{len(unmatched)} of {n} outputs match no prediction: {unmatched[:5]}; lag of the matched '
        f'{np.bincount(lag) if lag else None}'
    )


# ----------------------------------------------------------------------------- one node: set_pose etc.

FIX = '/nav2/fix'
PARAMS = {
    'state': ['x', 'y', 'vx', 'vy'],
    'mode': 'floored',
    'min_probability': 0.01,
    'models': ['cv', 'ct'],
    'model.cv.kind': 'constant_velocity',
    'model.cv.axes': ['x', 'y'],
    'model.cv.q': 0.1,
    'model.cv.prior': 0.7,
    'model.ct.kind': 'coordinated_turn',
    'model.ct.turn_rate': 0.3,
    'model.ct.q': 0.1,
    'model.ct.prior': 0.3,
    'measurements': ['fix'],
    'measurement.fix.topic': FIX,
    'measurement.fix.type': 'geometry_msgs/msg/PoseWithCovarianceStamped',
    'measurement.fix.fields': ['pose.pose.position.x', 'pose.pose.position.y'],
    'measurement.fix.states': ['x', 'y'],
    'measurement.fix.noise': 'variances',
    'measurement.fix.variances': [0.01, 0.01],
    'output.odometry_topic': '/odometry/filtered',
    'node.diagnostics_period': 0.2,
    'node.qos.reliability': 'reliable',
    'node.qos.depth': 1000,
    'node.qos.output_depth': 1000,
}
T0 = 1_000_000_000_000


def pose_msg(t_ns: int, x: float, y: float, cov: np.ndarray | None = None):
    from geometry_msgs.msg import PoseWithCovarianceStamped

    msg = PoseWithCovarianceStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
    msg.header.frame_id = 'odom'
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
    msg.pose.pose.orientation.w = 1.0
    msg.pose.covariance = (np.eye(6) * 0.01 if cov is None else cov).ravel().tolist()
    return msg


@pytest.fixture(scope='module')
def single(ros, env, tmp_path_factory):
    TFMessage = tf_type()
    from nav_msgs.msg import Odometry

    path = tmp_path_factory.mktemp('single') / 'single.yaml'
    write_rcl_params_file(path, PARAMS)
    parse_config(PARAMS)
    tf_msgs, tf_sub = ros.collect(TFMessage, '/tf', 10000, convert=decode_transforms)
    odom, s1 = ros.collect(Odometry, '/odometry/filtered', 10000)
    default_odom, s2 = ros.collect(Odometry, '/mm_estimator/odometry', 10000)
    out = Outputs(ros)
    node = NodeProcess(['--params-file', str(path)], env, path.parent / 'node.log')
    pub = ros.publisher(type(pose_msg(1, 0, 0)), FIX)
    set_pose = ros.publisher(type(pose_msg(1, 0, 0)), '/set_pose')
    try:
        assert wait_for(
            lambda: (
                (
                    s1.get_publisher_count() > 0
                    and pub.get_subscription_count() > 0
                    and set_pose.get_subscription_count() > 0
                    and tf_sub.get_publisher_count() > 0
                )
                or not node.alive()
            ),
            60,
        ), node.text()
        assert node.alive(), node.text()
        time.sleep(0.3)
        yield {
            'node': node,
            'pub': pub,
            'set_pose': set_pose,
            'tf': tf_msgs,
            'odom': odom,
            'default_odom': default_odom,
            'out': out,
            'default_sub': s2,
        }
    finally:
        rc = node.stop()
        for sub in (tf_sub, s1, s2):
            ros.node.destroy_subscription(sub)
        out.close()
        for p in (pub, set_pose):
            ros.node.destroy_publisher(p)
    assert rc == 0, node.text()


def diag(single, key: str) -> int:
    s = single['out'].status('mm_estimator: bank')
    return -1 if s is None else int(values(s).get(key, -1))


def send(single, msgs, n_odom: int) -> None:
    for m in msgs:
        single['pub'].publish(m)
        time.sleep(0.005)
    assert wait_for(lambda: len(single['odom']) >= n_odom, 20), single['node'].text()


def test_odometry_topic_tf_and_planar_outputs(single):
    assert single['tf'] == []  # nothing before the first measurement
    send(single, [pose_msg(T0 + k * 100_000_000, 0.3 * k, 0.1 * k) for k in range(1, 21)], 20)
    assert (
        single['default_sub'].get_publisher_count() == 0
    )  # odometry only on its configured topic
    assert single['default_odom'] == []
    odom = single['odom']
    # planar bank (no z, roll or pitch): 0 in odometry and TF; the unknown components keep variance -1
    for m in odom:
        assert m.pose.pose.position.z == 0.0
        q = m.pose.pose.orientation
        assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.0, 1.0)
        cov = np.asarray(m.pose.covariance).reshape(6, 6)
        assert list(np.diag(cov)[2:]) == [-1.0, -1.0, -1.0, -1.0]
    # TF odom -> base_link: one per stamp, the odometry's pose (the last stamp's goes out at the next
    # diagnostics period)
    assert wait_for(lambda: sum(len(m) for m in single['tf']) >= 20, 10)
    tfs = [T for msg in single['tf'] for p, c, T in msg if (p, c) == ('odom', 'base_link')]
    by_stamp = {stamp_ns(m.header): m for m in odom}
    assert [T.stamp_ns for T in tfs] == sorted(by_stamp)
    for T in tfs:
        p = by_stamp[T.stamp_ns].pose.pose.position
        assert T.t == (p.x, p.y, 0.0) and T.q == (0.0, 0.0, 0.0, 1.0)


def test_set_pose_resets_the_pose_and_drops_earlier_measurements(single):
    out = single['out']
    last = T0 + 20 * 100_000_000
    t_sp = last + 1_000_000_000
    cov = np.diag([0.04, 0.04, 1.0, 1.0, 1.0, 0.1])
    single['set_pose'].publish(pose_msg(t_sp, 10.0, 20.0, cov))
    assert wait_for(lambda: diag(single, 'set_pose applied') == 1, 10), single['node'].text()
    n = len(single['odom'])
    before = out.status('mm_estimator: measurement fix ')
    dropped0 = int(values(before).get('rejected before_set_pose', 0))
    # stamped before the set_pose: dropped and counted; after it: from the set pose
    single['pub'].publish(pose_msg(t_sp - 500_000_000, 0.0, 0.0))
    send(single, [pose_msg(t_sp + 100_000_000, 10.02, 20.01)], n + 1)
    assert wait_for(
        lambda: (
            int(
                values(out.status('mm_estimator: measurement fix ')).get(
                    'rejected before_set_pose', 0
                )
            )
            == dropped0 + 1
        ),
        10,
    )
    m = single['odom'][-1]
    assert stamp_ns(m.header) == t_sp + 100_000_000
    p = m.pose.pose.position
    assert abs(p.x - 10.0) < 0.05 and abs(p.y - 20.0) < 0.05
    assert len(single['odom']) == n + 1
    assert 'set_pose at' in single['node'].text()


def test_malformed_set_pose_is_rejected_and_counted(single):
    applied = diag(single, 'set_pose applied')
    n = len(single['odom'])
    single['set_pose'].publish(pose_msg(T0 + 50 * 10**9, math.nan, 0.0))
    assert wait_for(lambda: diag(single, 'set_pose not_finite') == 1, 10)
    single['set_pose'].publish(pose_msg(T0 + 51 * 10**9, 1.0, 0.0, -np.eye(6)))
    assert wait_for(lambda: diag(single, 'set_pose bad_covariance') == 1, 10)
    assert diag(single, 'set_pose applied') == applied
    # nothing changed: the next measurement continues the estimate
    last = stamp_ns(single['odom'][-1].header)
    send(single, [pose_msg(last + 100_000_000, 10.04, 20.02)], n + 1)
    p = single['odom'][-1].pose.pose.position
    assert abs(p.x - 10.0) < 0.1 and abs(p.y - 20.0) < 0.1
    assert single['node'].alive()
    assert 'set_pose rejected (not_finite)' in single['node'].text()


# ----------------------------------------------------------------------------- without tf2_msgs

NO_TF2 = (
    'import sys; sys.modules["tf2_msgs"] = None; sys.modules["tf2_msgs.msg"] = None; '
    'from mm_estimator.ros.node import main; sys.exit(main())'
)


def test_without_tf2_msgs_one_warning_no_tf_everything_else_works(ros, env, tmp_path):
    from nav_msgs.msg import Odometry

    path = tmp_path / 'no_tf.yaml'
    topic = '/nav2/no_tf_fix'
    write_rcl_params_file(
        path,
        {
            **PARAMS,
            'measurement.fix.topic': topic,
            'output.odometry_topic': '/odometry/no_tf',
            'output.set_pose_topic': '',
        },
        node_name='/**',
    )
    odom, sub = ros.collect(Odometry, '/odometry/no_tf', 1000)
    node = NodeProcess(
        ['--params-file', str(path), '-r', '__ns:=/no_tf'],
        env,
        tmp_path / 'node.log',
        exe=[PY, '-c', NO_TF2],
    )
    pub = ros.publisher(type(pose_msg(1, 0, 0)), topic)
    try:
        assert wait_for(
            lambda: (
                (sub.get_publisher_count() > 0 and pub.get_subscription_count() > 0)
                or not node.alive()
            ),
            60,
        ), node.text()
        time.sleep(0.3)
        # until ten outputs are back (a fix published before the node's side of the match is lost:
        # the later ones are not)
        for k in range(1, 401):
            pub.publish(pose_msg(T0 + k * 100_000_000, 0.1 * k, 0.0))
            if wait_for(lambda: len(odom) >= 10, 0.05):
                break
        assert wait_for(lambda: len(odom) >= 10, 20), node.text()
        tf_publishers = [
            i.node_namespace
            for i in ros.node.get_publishers_info_by_topic('/tf')
            if i.node_namespace == '/no_tf'
        ]
        assert tf_publishers == []
    finally:
        rc = node.stop()
        ros.node.destroy_subscription(sub)
        ros.node.destroy_publisher(pub)
    assert rc == 0, node.text()
    text = node.text()
    assert text.count('tf2_msgs is not installed') == 1, text
    assert 'Traceback' not in text
