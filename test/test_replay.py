"""Each bundled bag replayed: the true model identified or the switch detected, errors consistent with the
fused covariance; the output bag read back with rosbags and with mcap's own reader; bad input counted."""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from mm_estimator.cli.main import main as cli_main
from mm_estimator.config.params import load_config, load_params_file, parse_config
from mm_estimator.io.bagio import TYPESTORE, BagError, iter_bag
from mm_estimator.io.messages import quaternion_to_rpy
from mm_estimator.offline.replay import replay

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / 'bags'


@cache
def truth(bag: str):
    """stamp -> (world-frame [x, y, vx, vy] or [p, v], true model name)."""
    states, models = {}, {}
    for topic, t, msg in iter_bag(BAGS / bag, {'/ground_truth': 1, '/ground_truth/model': 1}):
        if topic == '/ground_truth':
            p, q, v = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist.linear
            yaw = quaternion_to_rpy(q.x, q.y, q.z, q.w)[2]
            c, s = math.cos(yaw), math.sin(yaw)  # twist is in the body frame (REP 105)
            states[t] = {
                'x': p.x,
                'y': p.y,
                'vx': c * v.x - s * v.y,
                'vy': s * v.x + c * v.y,
                'p': p.x,
                'v': v.x,
            }
        else:
            models[t] = msg.data
    return states, models


@cache
def run(bag: str, params: str, **overrides):
    flat = load_params_file(ROOT / 'config' / params)
    flat.update(overrides)
    return replay(BAGS / bag, parse_config(flat))


def nees(bag, result, names):
    states, _ = truth(bag)
    ci = [result.state.index(s) for s in names]
    out = []
    for k, t in enumerate(result.stamps_ns):
        if k < 20 or t not in states:
            continue
        e = np.array([states[t][s] for s in names]) - result.means[k, ci]
        out.append(e @ np.linalg.solve(result.covariances[k][np.ix_(ci, ci)], e))
    return np.array(out)


def identification(bag, result):
    """(share of steps where the most probable model is the true one, detection delay after each change)."""
    _, models = truth(bag)
    best = [result.models[j] for j in np.argmax(result.probabilities, axis=1)]
    true = [models[t] for t in result.stamps_ns]
    changes = [k for k in range(1, len(true)) if true[k] != true[k - 1]]
    delays = [
        next((i - c for i in range(c, len(true)) if best[i] == true[c]), None) for c in changes
    ]
    return np.mean([b == t for b, t in zip(best, true)]), delays


def inside_share(values, dof):
    lo, hi = stats.chi2.ppf([0.025, 0.975], dof)
    return np.mean((values > lo) & (values < hi))


def test_damper_static_identifies_the_brand():
    r = run('damper', 'damper.yaml')
    assert r.models == ('brand_a', 'brand_b', 'brand_c')
    assert r.probabilities[-1, 1] > 0.999  # the lecture: p -> 1 for the true model
    assert (r.probabilities[-200:, 1] > 0.99).all()
    e = nees('damper', r, ['p', 'v'])
    lo, hi = stats.chi2.ppf([0.025, 0.975], 2 * len(e)) / len(e)
    assert lo < e.mean() < hi, (e.mean(), lo, hi)


@pytest.mark.parametrize('params', ['maneuver.yaml', 'maneuver_imm.yaml'])
def test_maneuver_switches_are_detected(params):
    r = run('maneuver', params)
    share, delays = identification('maneuver', r)
    assert share > 0.88, share
    assert len(delays) == 10 and all(d is not None and d <= 15 for d in delays), (
        delays
    )  # 1.5 s at 10 Hz
    assert inside_share(nees('maneuver', r, ['x', 'y', 'vx', 'vy']), 4) > 0.8
    if params == 'maneuver.yaml':
        assert r.probabilities.min() >= 0.01 - 1e-12
        assert np.isclose(r.probabilities.min(), 0.01)  # models do sit at the floor


@pytest.mark.parametrize(
    'params,share_min', [('complexity.yaml', 0.75), ('complexity_imm.yaml', 0.85)]
)
def test_models_of_different_dimension(params, share_min):
    r = run('complexity', params)
    assert r.state == ('x', 'y', 'vx', 'vy', 'ax', 'ay')
    share, delays = identification('complexity', r)
    assert share > share_min, share
    assert all(d is not None for d in delays)
    assert inside_share(nees('complexity', r, ['x', 'y', 'vx', 'vy']), 4) > 0.8
    # the fused covariance of the 6-state fused vector stays positive definite
    assert all(np.linalg.eigvalsh(c).min() > 0 for c in r.covariances[::50])


def test_two_sensors_rotation_by_the_mounted_imu():
    r = run('two_sensors', 'two_sensors.yaml')
    share, delays = identification('two_sensors', r)
    assert share > 0.9 and all(d is not None and d <= 10 for d in delays), (share, delays)
    good = inside_share(nees('two_sensors', r, ['x', 'y', 'vx', 'vy']), 4)
    assert good > 0.8
    # ignoring the IMU's mounting rotation makes the velocity wrong: the check above can fail
    wrong = run(
        'two_sensors',
        'two_sensors.yaml',
        **{'orientation_source.imu.mounting_rpy': (0.0, 0.0, 0.0)},
    )
    assert inside_share(nees('two_sensors', wrong, ['x', 'y', 'vx', 'vy']), 4) < 0.3


def test_output_bag_read_back_with_rosbags_and_mcap(tmp_path):
    out = tmp_path / 'out'
    summary = tmp_path / 'summary.json'
    assert (
        cli_main(
            [
                'replay',
                str(BAGS / 'maneuver'),
                '--params',
                str(ROOT / 'config' / 'maneuver.yaml'),
                '--output',
                str(out),
                '--summary',
                str(summary),
                '--quiet',
            ]
        )
        == 0
    )
    r = run('maneuver', 'maneuver.yaml')
    got: dict[str, list] = {}
    for topic, t, msg in iter_bag(out):
        got.setdefault(topic, []).append((t, msg))
    assert set(got) == {
        '/mm_estimator/model_probabilities',
        '/mm_estimator/state',
        '/mm_estimator/covariance',
        '/mm_estimator/odometry',
        '/tf',  # output.publish_tf (default true): the node's TF, one per stamp
    }
    assert all(len(v) == r.processed == 1200 for v in got.values())
    probs = np.array([m.data for _, m in got['/mm_estimator/model_probabilities']])
    assert np.allclose(probs.sum(axis=1), 1.0) and probs.min() >= 0.01 - 1e-12
    assert np.array_equal(probs, r.probabilities)
    assert got['/mm_estimator/model_probabilities'][0][1].layout.dim[0].label == 'models'
    assert [t for t, _ in got['/mm_estimator/state']] == list(r.stamps_ns)
    cov = got['/mm_estimator/covariance'][5][1]
    assert [d.label for d in cov.layout.dim] == ['rows', 'cols']
    assert np.array_equal(np.asarray(cov.data).reshape(4, 4), r.covariances[5])
    odom = got['/mm_estimator/odometry'][-1][1]
    assert (odom.header.frame_id, odom.child_frame_id) == ('odom', 'base_link')
    st = odom.header.stamp
    assert st.sec * 10**9 + st.nanosec == r.stamps_ns[-1]
    assert math.isclose(odom.pose.pose.position.x, r.means[-1, 0])
    pc = np.asarray(odom.pose.covariance).reshape(6, 6)
    assert (
        pc[0, 0] == r.covariances[-1, 0, 0] and pc[2, 2] == -1.0 and pc[5, 5] == -1.0
    )  # z, yaw unknown
    # no yaw in the state: orientation identity, so body axes = world axes and the twist is the world velocity
    assert math.isclose(odom.twist.twist.linear.x, r.means[-1, 2])

    from mcap.reader import make_reader

    files = list(out.glob('*.mcap'))
    assert len(files) == 1
    counts: dict[str, int] = {}
    with files[0].open('rb') as f:
        reader = make_reader(f)
        assert reader.get_header().profile == 'ros2'
        for _schema, channel, _message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            assert channel.message_encoding == 'cdr'
    assert counts == {k: 1200 for k in got}

    s = json.loads(summary.read_text())
    for key in (
        'models',
        'final_probabilities',
        'most_probable_share',
        'mean_nis',
        'processed',
        'rejected',
    ):
        assert key in s
    assert (
        s['models'] == ['cv', 'ct_left', 'ct_right']
        and s['processed'] == 1200
        and s['rejected'] == 0
    )
    assert math.isclose(sum(s['most_probable_share']), 1.0)


def write_bag(path, topic, msgs, storage='mcap'):
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conn = w.add_connection(
            topic, 'geometry_msgs/msg/PoseWithCovarianceStamped', typestore=TYPESTORE
        )
        for i, m in enumerate(msgs):
            st = m.header.stamp
            w.write(
                conn,
                st.sec * 10**9 + st.nanosec + i,
                TYPESTORE.serialize_cdr(m, 'geometry_msgs/msg/PoseWithCovarianceStamped'),
            )


def fixes(n=200):
    return [m for topic, _, m in iter_bag(BAGS / 'maneuver', {'/fix': 1})][:n]


def test_sqlite3_and_ros1_bags_give_the_same_numbers(tmp_path):
    cfg = load_config(ROOT / 'config' / 'maneuver.yaml')
    msgs = fixes()
    write_bag(tmp_path / 'mc', '/fix', msgs)
    write_bag(tmp_path / 'sq', '/fix', msgs, storage='sqlite3')
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.typesys import Stores, get_typestore

    ros1 = get_typestore(Stores.ROS1_NOETIC)
    T = ros1.types
    typ = 'geometry_msgs/msg/PoseWithCovarianceStamped'
    with Writer1(tmp_path / 'r1.bag') as w:
        conn = w.add_connection('/fix', typ, typestore=ros1)
        for i, m in enumerate(msgs):
            p = m.pose.pose
            m1 = T[typ](
                header=T['std_msgs/msg/Header'](
                    seq=i, stamp=m.header.stamp, frame_id=m.header.frame_id
                ),
                pose=T['geometry_msgs/msg/PoseWithCovariance'](
                    pose=p, covariance=m.pose.covariance
                ),
            )
            st = m.header.stamp
            w.write(conn, st.sec * 10**9 + st.nanosec, ros1.serialize_ros1(m1, typ))
    a = replay(tmp_path / 'mc', cfg)
    for other in ('sq', 'r1.bag'):
        b = replay(tmp_path / other, cfg)
        assert b.processed == a.processed == 200
        assert np.array_equal(a.probabilities, b.probabilities) and np.array_equal(
            a.means, b.means
        )


def test_bad_messages_are_counted_and_skipped(tmp_path):
    cfg = load_config(ROOT / 'config' / 'maneuver.yaml')
    clean = fixes(120)
    bad = list(clean)
    Time = TYPESTORE.types['builtin_interfaces/msg/Time']

    def variant(m, x=None, cov=None, stamp=None, frame=None):
        H = TYPESTORE.types['std_msgs/msg/Header']
        P = TYPESTORE.types['geometry_msgs/msg/Point']
        pose = m.pose.pose
        pose = type(pose)(
            position=P(x=pose.position.x if x is None else x, y=pose.position.y, z=0.0),
            orientation=pose.orientation,
        )
        return type(m)(
            header=H(
                stamp=m.header.stamp if stamp is None else stamp,
                frame_id=m.header.frame_id if frame is None else frame,
            ),
            pose=type(m.pose)(pose=pose, covariance=m.pose.covariance if cov is None else cov),
        )

    neg = np.array(clean[0].pose.covariance)
    neg[0] = -1.0
    wrong = [
        variant(clean[50], x=float('nan')),
        variant(clean[51], x=float('inf')),
        variant(clean[52], cov=neg),
        variant(clean[53], stamp=Time(sec=0, nanosec=0)),
        variant(clean[54], x=1e12),
        variant(clean[55], frame='map'),
    ]
    for k, m in zip(range(60, 66), wrong):
        bad.insert(k, m)
    write_bag(tmp_path / 'clean', '/fix', clean)
    write_bag(tmp_path / 'bad', '/fix', bad)
    a = replay(tmp_path / 'clean', cfg)
    b = replay(tmp_path / 'bad', cfg)
    assert b.rejected['fix'] == {
        'not_finite': 2,
        'bad_covariance': 1,
        'zero_stamp': 1,
        'absurd_value': 1,
        'wrong_frame': 1,
    }
    # nothing else lost: the good messages give exactly the clean run
    assert b.processed == a.processed == 120
    assert np.array_equal(a.probabilities, b.probabilities) and np.array_equal(a.means, b.means)
    assert np.isfinite(b.means).all() and np.isfinite(b.covariances).all()


def test_bag_errors(tmp_path, capsys):
    cfg = load_config(ROOT / 'config' / 'maneuver.yaml')
    with pytest.raises(BagError, match='does not exist'):
        replay(tmp_path / 'nope', cfg)
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'\x89MCAP0\r\n' + bytes(range(256)) * 4)
    with pytest.raises(BagError, match='cannot be read|corrupt'):
        replay(junk, cfg)
    # a configured topic absent from the bag: a warning, and nothing processed
    write_bag(tmp_path / 'other', '/elsewhere', fixes(5))
    r = replay(tmp_path / 'other', cfg)
    assert r.processed == 0
    assert 'topic /fix' in capsys.readouterr().err
    # a topic of the wrong type: an error naming the topic and both types
    damper_cfg = load_config(ROOT / 'config' / 'damper.yaml')
    write_bag(tmp_path / 'typed', '/damper/position', fixes(5))
    with pytest.raises(
        BagError, match=r'/damper/position .*PoseWithCovarianceStamped.*PointStamped'
    ):
        replay(tmp_path / 'typed', damper_cfg)
    assert (
        cli_main(
            ['replay', str(tmp_path / 'typed'), '--params', str(ROOT / 'config' / 'damper.yaml')]
        )
        == 3
    )


def test_online_parameter_estimates_in_output_and_summary(tmp_path):
    """Three brands beside a model that estimates c online: p(brand_b) dominates, the estimate is
    within 3 std of the truth (1.2), and it is published on <ns>/parameters every step."""
    cfg = load_config(ROOT / 'config' / 'damper_augmented.yaml')
    r = replay(BAGS / 'damper', cfg, tmp_path / 'out')
    s = r.summary()
    c = s['parameters']['estimated.c']
    assert abs(c['estimate'] - 1.2) < 3 * c['std'] and 0 < c['std'] < 1.0
    assert s['most_probable_share'][1] > 0.9
    assert min(s['final_probabilities']) >= 0.01 - 1e-12
    msgs = [m for _, _, m in iter_bag(tmp_path / 'out', {'/mm_estimator/parameters': 1})]
    assert len(msgs) == r.processed
    assert [d.label for d in msgs[-1].layout.dim] == ['estimate_std', 'estimated.c']
    assert np.allclose(msgs[-1].data, [c['estimate'], c['std']])
