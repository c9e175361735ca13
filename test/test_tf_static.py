"""Sensor extrinsics from /tf_static (issue 21) without DDS: the static tree, the mountings the estimator
takes from it (an Imu measurement, an orientation source), a parameter set explicitly winning, the warning
for a frame never seen, and replay of a bag that carries its own /tf_static; replay's /tf.

The node over DDS with a static broadcaster: test_node_tf_static.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import ROOT

from mm_estimator.config.params import load_config, parse_config
from mm_estimator.estimator.extrinsics import Extrinsics
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import TYPESTORE, BagWriter, iter_bag, typestore_types
from mm_estimator.io.messages import orientation_reader, rpy_to_matrix, rpy_to_quaternion
from mm_estimator.io.transforms import (
    StaticTransforms,
    TfEncoder,
    Transform,
    TransformBuffer,
    bag_transforms,
    compose,
    decode_transforms,
    transform_rpy,
    yaw_of,
)
from mm_estimator.offline.replay import replay

IMU = 'sensor_msgs/msg/Imu'
TOPIC = '/tfs/imu'
MOUNT_RPY = (0.2, -0.1, 0.7)
"""base_link -> mount (yaw 0.7, with a translation) -> imu_link (roll 0.2, pitch -0.1): R = rpy MOUNT_RPY."""
T0 = 1_000_000_000_000


def static_chain() -> list[tuple[str, str, Transform]]:
    return [
        ('base_link', 'mount', Transform(0, (0.1, 0.0, 0.2), rpy_to_quaternion(0.0, 0.0, 0.7))),
        ('mount', 'imu_link', Transform(0, (0.0, 0.05, 0.0), rpy_to_quaternion(0.2, -0.1, 0.0))),
    ]


PARAMS = {
    'state': ['x', 'y', 'vx', 'vy'],
    'mode': 'static',
    'models': ['cv'],
    'model.cv.kind': 'constant_velocity',
    'model.cv.axes': ['x', 'y'],
    'model.cv.q': 0.1,
    'measurements': ['gyro'],
    'measurement.gyro.topic': TOPIC,
    'measurement.gyro.type': IMU,
    # a body vector measured by the IMU in its own frame (the mounting rotates it into the body)
    'measurement.gyro.fields': ['angular_velocity.x', 'angular_velocity.y'],
    'measurement.gyro.states': ['vx', 'vy'],
    'measurement.gyro.noise': 'message',
    'measurement.gyro.frame_id': 'imu_link',
}


def imu_messages(n: int, seed: int = 3, frame: str = 'imu_link') -> list[tuple[int, object]]:
    """n Imu messages, 10 Hz: a body velocity (1 + noise, 0.5 + noise, 0) expressed in the sensor frame
    u_s = R_bsᵀ u_b, with a full covariance."""
    T = typestore_types
    rng = np.random.default_rng(seed)
    R_bs = rpy_to_matrix(*MOUNT_RPY)
    out = []
    for k in range(n):
        t = T0 + k * 100_000_000
        u = R_bs.T @ np.array(
            [1.0 + 0.1 * rng.standard_normal(), 0.5 + 0.1 * rng.standard_normal(), 0]
        )
        A = rng.standard_normal((3, 3))
        C = 0.01 * np.eye(3) + 0.001 * A @ A.T
        stamp = T('builtin_interfaces/msg/Time')(sec=t // 10**9, nanosec=t % 10**9)
        Vec = T('geometry_msgs/msg/Vector3')
        msg = T(IMU)(
            header=T('std_msgs/msg/Header')(stamp=stamp, frame_id=frame),
            orientation=T('geometry_msgs/msg/Quaternion')(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.eye(3).ravel() * 0.01,
            angular_velocity=Vec(x=float(u[0]), y=float(u[1]), z=float(u[2])),
            angular_velocity_covariance=C.ravel(),
            linear_acceleration=Vec(x=0.0, y=0.0, z=0.0),
            linear_acceleration_covariance=np.eye(3).ravel() * 0.01,
        )
        out.append((t, msg))
    return out


def tf_message(transforms: list[tuple[str, str, Transform]]):
    items = []
    for parent, child, tr in transforms:
        enc = TfEncoder(typestore_types, TYPESTORE.serialize_cdr, parent, child)
        items += enc.message(tr).transforms
    return typestore_types('tf2_msgs/msg/TFMessage')(transforms=items)


def run(est: Estimator, msgs) -> list[np.ndarray]:
    out = []
    for _, m in msgs:
        out += [p.mean for p in est.handle(TOPIC, m)]
    return out


# ----------------------------------------------------------------------------- the static tree


def test_static_chain_composes_inverts_and_refuses_unconnected_frames():
    st = StaticTransforms()
    st.update(static_chain())
    (_, _, a), (_, _, b) = static_chain()
    T = st.lookup('base_link', 'imu_link')
    assert T is not None
    np.testing.assert_allclose(T.matrix(), a.matrix() @ b.matrix(), atol=1e-15)
    back = st.lookup('imu_link', 'base_link')
    assert back is not None
    np.testing.assert_allclose(back.matrix() @ T.matrix(), np.eye(4), atol=1e-15)
    np.testing.assert_allclose(transform_rpy(T), MOUNT_RPY, atol=1e-15)
    mid = st.lookup('mount', 'imu_link')
    assert mid is not None
    np.testing.assert_allclose(mid.matrix(), b.matrix(), atol=1e-15)
    assert st.lookup('base_link', 'gps') is None
    st.add('odom', 'other', Transform(0, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
    assert st.lookup('base_link', 'other') is None  # another tree
    st.add('a', 'b', a)
    st.add('b', 'a', a)  # a loop: no transform, no hang
    assert st.lookup('base_link', 'a') is None


# ----------------------------------------------------------------------------- the estimator's streams


def test_imu_mounting_from_tf_static_equals_the_parameter():
    msgs = imu_messages(30)
    est = Estimator(parse_config(PARAMS))
    ext = Extrinsics(est, 'base_link')
    assert ext.pending == ['imu_link']
    assert any('measurement gyro (imu_link) from /tf_static' in s for s in ext.describe())
    # before the transform: rejected, counted
    assert run(est, msgs[:3]) == []
    assert est.counts['gyro'].rejected['no_transform'] == 3
    assert 'no transform base_link -> imu_link on /tf_static' in est.last_error
    assert ext.update(static_chain()[:1]) == []  # half the chain: still missing
    lines = ext.update(static_chain()[1:])
    assert len(lines) == 1 and 'mounting_rpy [0.2, -0.1, 0.7] from /tf_static' in lines[0], lines
    assert ext.pending == [] and ext.expire() == []
    got = run(est, msgs[3:])
    ref = Estimator(parse_config({**PARAMS, 'measurement.gyro.mounting_rpy': list(MOUNT_RPY)}))
    want = run(ref, msgs[3:])
    assert len(got) == len(want) == 27
    assert np.abs(np.array(got) - np.array(want)).max() < 1e-12
    # the body velocity is recovered (vx ~ 1, vy ~ 0.5): the rotation is applied, not ignored
    assert abs(got[-1][2] - 1.0) < 0.1 and abs(got[-1][3] - 0.5) < 0.1
    plain = run(Estimator(parse_config({**PARAMS, 'measurement.gyro.frame_id': ''})), msgs[3:])
    assert np.abs(np.array(plain) - np.array(want)).max() > 0.1


@pytest.mark.parametrize(
    'extra',
    [
        {'measurement.gyro.mounting_rpy': [0.0, 0.0, 0.0]},  # set explicitly: wins
        {'measurement.gyro.frame_id': 'base_link'},  # the body frame itself
        {'measurement.gyro.frame_id': ''},  # any frame: nothing looked up
        {'measurement.gyro.frame_id': 'odom'},  # a world frame
    ],
)
def test_no_lookup_when_the_parameters_say_so(extra):
    est = Estimator(parse_config({**PARAMS, **extra}))
    ext = Extrinsics(est, 'base_link')
    assert ext.targets == [] and ext.pending == []


def test_a_frame_never_seen_is_one_warning_and_no_transform():
    est = Estimator(parse_config(PARAMS))
    ext = Extrinsics(est, 'base_link')
    ext.update([('base_link', 'gps', Transform(0, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0)))])
    lines = ext.expire()
    assert len(lines) == 1 and 'no transform base_link -> imu_link' in lines[0], lines
    assert 'measurement gyro' in lines[0]
    assert ext.expire() == []  # once
    assert run(est, imu_messages(5)) == []
    assert est.counts['gyro'].rejected == {'no_transform': 5}
    # a transform that comes after the warning is still taken (and says so)
    later = ext.update(static_chain())
    assert len(later) == 1 and '(after the warning)' in later[0]
    assert len(run(est, imu_messages(5))) == 5


def test_orientation_source_mounting_from_tf_static():
    params = {
        **PARAMS,
        'orientation_sources': ['att'],
        'orientation_source.att.topic': '/tfs/att',
        'orientation_source.att.type': IMU,
        'orientation_source.att.frame_id': 'imu_link',
    }
    est = Estimator(parse_config(params))
    ext = Extrinsics(est, 'base_link')
    assert [(t.kind, t.name) for t in ext.targets] == [
        ('measurement', 'gyro'),
        ('orientation_source', 'att'),
    ]
    _, msg = imu_messages(1)[0]
    est.handle('/tfs/att', msg)
    assert est.orientation_counts['att'].rejected['no_transform'] == 1
    ext.update(static_chain())
    v = np.zeros(64)
    v[:4] = rpy_to_quaternion(0.3, 0.1, -1.0)
    ((name, read),) = est.orientation_readers['/tfs/att']
    want = orientation_reader(IMU, transform_rpy(mount_transform()))
    np.testing.assert_allclose(read(v), want(v), atol=0)
    est.handle('/tfs/att', msg)
    assert est.orientation_counts['att'].processed == 1
    # explicit mounting_rpy wins
    est2 = Estimator(parse_config({**params, 'orientation_source.att.mounting_rpy': [0, 0, 0]}))
    assert [t.name for t in Extrinsics(est2, 'base_link').targets] == ['gyro']


def mount_transform() -> Transform:
    st = StaticTransforms()
    st.update(static_chain())
    T = st.lookup('base_link', 'imu_link')
    assert T is not None
    return T


def test_navsat_lever_arm_is_not_taken_from_tf_static_and_says_so():
    cfg = load_config(ROOT / 'config' / 'ugv.yaml')
    raw = {k: v for k, v in cfg.raw.items() if k != 'measurement.gnss.lever_arm'}
    ext = Extrinsics(Estimator(parse_config(raw)), 'base_link')
    assert any('gnss' in s and 'lever arm is not taken' in s for s in ext.describe())
    assert ext.targets == []  # the fixes are used as before (antenna at the body origin)
    odom = {**PARAMS, 'measurement.gyro.type': 'nav_msgs/msg/Odometry'}
    odom['measurement.gyro.fields'] = ['twist.twist.linear.x', 'twist.twist.linear.y']
    ext = Extrinsics(Estimator(parse_config(odom)), 'base_link')
    assert ext.targets == [] and any(
        'no mounting from /tf_static for' in s for s in ext.describe()
    )


# ----------------------------------------------------------------------------- replay


def write_bag(path, msgs, static=True):
    topics = {TOPIC: IMU, **({'/tf_static': 'tf2_msgs/msg/TFMessage'} if static else {})}
    with BagWriter(path, topics) as w:
        if static:
            w.write('/tf_static', T0 - 1, tf_message(static_chain()))
        for t, m in msgs:
            w.write(TOPIC, t, m)
    return path


def params_file(tmp_path, params):
    from mm_estimator.config.params import write_params_file

    p = tmp_path / 'p.yaml'
    write_params_file(p, params)
    return load_config(p)


def test_replay_takes_the_mounting_from_the_bags_tf_static(tmp_path, capsys):
    msgs = imu_messages(40)
    bag = write_bag(tmp_path / 'with_static', msgs)
    assert [c for _, c, _ in bag_transforms(bag, '/tf_static')] == ['mount', 'imu_link']
    got = replay(bag, parse_config(PARAMS))
    err = capsys.readouterr().err
    assert 'mounting_rpy [0.2, -0.1, 0.7] from /tf_static base_link -> imu_link' in err, err
    ref = replay(
        write_bag(tmp_path / 'without', msgs, static=False),
        parse_config({**PARAMS, 'measurement.gyro.mounting_rpy': list(MOUNT_RPY)}),
    )
    assert got.processed == ref.processed == 40
    assert np.abs(got.means - ref.means).max() < 1e-12
    assert np.abs(got.covariances - ref.covariances).max() < 1e-12
    # the bag without /tf_static: one warning, every message no_transform
    none = replay(tmp_path / 'without', parse_config(PARAMS))
    err = capsys.readouterr().err
    assert err.count('warning: extrinsics: no transform base_link -> imu_link') == 1, err
    assert none.processed == 0 and none.rejected['gyro'] == {'no_transform': 40}


# ----------------------------------------------------------------------------- replay's /tf


def test_replay_writes_the_tf_the_node_would_publish(tmp_path):
    """Local instance: /tf odom -> base_link at each stamp (once, the last estimate) equals the
    odometry output's pose.  Global instance over a bag that carries the local's /tf: map -> odom
    composed with odom -> base_link (interpolated) is the global odometry's pose to 1e-9."""
    from test_node_late import untied_bag

    src = untied_bag(ROOT / 'bags' / 'ugv', tmp_path / 'ugv', 6.0, {})
    local = load_config(ROOT / 'config' / 'ugv_local.yaml')
    replay(src, local, tmp_path / 'local')
    topics = {
        '/tf': 'tf2_msgs/msg/TFMessage',
        '/odometry/local': 'nav_msgs/msg/Odometry',
    }
    tf, odom = [], {}
    for topic, _, msg in iter_bag(tmp_path / 'local', topics):
        if topic == '/tf':
            tf += decode_transforms(msg)
        else:
            s = msg.header.stamp
            odom[s.sec * 10**9 + s.nanosec] = msg.pose.pose
    assert {(p, c) for p, c, _ in tf} == {('odom', 'base_link')}
    stamps = [T.stamp_ns for _, _, T in tf]
    assert stamps == sorted(set(stamps)) == sorted(odom)  # one per stamp, in order, every stamp
    for _, _, T in tf:
        p, q = odom[T.stamp_ns].position, odom[T.stamp_ns].orientation
        assert T.t == pytest.approx((p.x, p.y, p.z), abs=1e-12)
        assert abs(math.remainder(yaw_of(T.q) - yaw_of((q.x, q.y, q.z, q.w)), 2 * math.pi)) < 1e-12
    # the global instance, its input bag with the local's /tf in it
    merged = tmp_path / 'merged'
    with BagWriter(merged, {'/imu': IMU, '/wheel/odom': 'nav_msgs/msg/Odometry',
                            '/gnss': 'sensor_msgs/msg/NavSatFix',
                            '/tf': 'tf2_msgs/msg/TFMessage'}) as w:  # fmt: skip
        for topic, t, msg in iter_bag(src):
            w.write(topic, t, msg)
        for topic, t, msg in iter_bag(tmp_path / 'local', {'/tf': 'tf2_msgs/msg/TFMessage'}):
            w.write(topic, t, msg)
    glob = load_config(ROOT / 'config' / 'ugv_global.yaml')
    replay(merged, glob, tmp_path / 'global')
    mo, gpose = [], {}
    for topic, _, msg in iter_bag(
        tmp_path / 'global', {**topics, '/odometry/global': topics['/odometry/local']}
    ):
        if topic == '/tf':
            mo += [T for p, c, T in decode_transforms(msg) if (p, c) == ('map', 'odom')]
        elif topic == '/odometry/global':
            s = msg.header.stamp
            gpose[s.sec * 10**9 + s.nanosec] = msg.pose.pose
    assert len(mo) > 0.9 * len(gpose)
    buf = TransformBuffer(keep_ns=10**12)
    for _, _, T in tf:
        buf.add(T)
    worst = 0.0
    for T in mo:
        T_ob = buf.at(T.stamp_ns, round(glob.output.transform_max_age * 1e9))
        assert T_ob is not None
        mb = compose(T, T_ob)
        p, q = gpose[T.stamp_ns].position, gpose[T.stamp_ns].orientation
        worst = max(worst, abs(mb.t[0] - p.x), abs(mb.t[1] - p.y),
                    abs(math.remainder(yaw_of(mb.q) - yaw_of((q.x, q.y, q.z, q.w)), 2 * math.pi)))  # fmt: skip
    assert worst < 1e-9, worst
    assert max(abs(T.t[0]) + abs(T.t[1]) for T in mo) > 1e-3  # map and odom differ
    # publish_tf false: no /tf in the output
    off = parse_config({**local.raw, 'output.publish_tf': False})
    replay(src, off, tmp_path / 'off')
    assert not any(t == '/tf' for t, _, _ in iter_bag(tmp_path / 'off'))


def test_tf_recorder_batches_equal_one_by_one_and_the_node_rule():
    """The recorder's vectorised path (stamps in order) gives the bytes of its one-by-one path, with
    equal stamps (the last estimate of a stamp), chunk boundaries inside a stamp, and a stamp going back
    (ignored, as the node's TfOutput ignores it)."""
    from mm_estimator.offline.tf_bag import TfRecorder

    cfg = load_config(ROOT / 'config' / 'ugv_local.yaml')
    n = len(cfg.state)
    rng = np.random.default_rng(2)
    stamps = np.sort(rng.integers(1, 40, 200)) * 10_000_000 + T0
    means = rng.standard_normal((200, n))
    bag = ROOT / 'bags' / 'ugv'
    whole = TfRecorder(cfg, bag)
    one = [r for i in range(200) for r in whole.add(stamps[i : i + 1], means[i : i + 1])]
    one += whole.finish()
    parts = TfRecorder(cfg, bag)
    got = []
    for a, b in ((0, 7), (7, 8), (8, 120), (120, 200)):
        got += parts.add(stamps[a:b], means[a:b])
    got += parts.finish()
    assert got == one
    assert [t for t, _ in got] == sorted(set(stamps.tolist()))
    # the last estimate of each stamp
    last = {int(t): i for i, t in enumerate(stamps)}
    enc = whole.encoder
    for t, raw in got:
        T = whole.pose(t, means[last[t]])
        assert raw == enc.encode(Transform(t + whole.offset_ns, T.t, T.q))
    back = TfRecorder(cfg, bag)
    out = back.add(np.array([T0 + 5, T0 + 9, T0 + 3, T0 + 9, T0 + 12]), means[:5]) + back.finish()
    assert [t for t, _ in out] == [T0 + 5, T0 + 9, T0 + 12]


def test_two_d_mode_publishes_z_roll_pitch_zero_in_odometry_and_tf(tmp_path):
    """robot_localization's two_d_mode (REP 105 2D): the fused z, roll and pitch are near 0 but not 0
    (each measurement measures them as 0); the odometry output and /tf carry them as 0, their variances
    as the state's.  The node builds its outputs with the same OutputBuilder and PoseTransform."""
    from mm_estimator.offline.import_rl import convert

    cfg_rl = [False] * 15
    for i in (0, 1, 2, 5):  # x, y, z, yaw
        cfg_rl[i] = True
    flat = convert(
        {
            'pose0': '/p',
            'pose0_config': cfg_rl,
            'two_d_mode': True,
            'initial_estimate_covariance': [1.0] * 15,
        }  # fmt: skip
    ).flat
    flat['model.rl.initialize_from_first_measurement'] = False
    # RL's initial_state with z, roll, pitch (they decay towards 0, never reaching it)
    flat['model.rl.initial_state'] = [0.0, 0.0, 0.4, 0.1, -0.2, 0.0] + [0.0] * 9
    cfg = parse_config(flat)
    assert cfg.two_d_mode
    T = typestore_types
    ty = 'geometry_msgs/msg/PoseWithCovarianceStamped'
    with BagWriter(tmp_path / 'in', {'/p': ty}) as w:
        for k in range(50):
            t = T0 + k * 50_000_000
            pose = T('geometry_msgs/msg/Pose')(
                position=T('geometry_msgs/msg/Point')(x=1.0 + 0.1 * k, y=2.0, z=5.0),
                orientation=T('geometry_msgs/msg/Quaternion')(*rpy_to_quaternion(0.5, 0.2, 1.0)),
            )
            msg = T(ty)(
                header=T('std_msgs/msg/Header')(
                    stamp=T('builtin_interfaces/msg/Time')(sec=t // 10**9, nanosec=t % 10**9),
                    frame_id='odom',
                ),
                pose=T('geometry_msgs/msg/PoseWithCovariance')(
                    pose=pose, covariance=0.01 * np.eye(6).ravel()
                ),
            )
            w.write('/p', t, msg)
    r = replay(tmp_path / 'in', cfg, tmp_path / 'out')
    assert r.processed == 50
    iz, iroll = cfg.state.index('z'), cfg.state.index('roll')
    assert np.abs(r.means[:, iz]).max() > 0 and np.abs(r.means[:, iroll]).max() > 0
    odom, tf = [], []
    for topic, _, msg in iter_bag(tmp_path / 'out', {'/mm_estimator/odometry': '', '/tf': ''}):
        if topic == '/tf':
            tf += [T for _, _, T in decode_transforms(msg)]
        else:
            odom.append(msg)
    assert len(odom) == 50 and len(tf) == 50
    for k, m in enumerate(odom):
        p, q = m.pose.pose.position, m.pose.pose.orientation
        assert p.z == 0.0 and q.x == 0.0 and q.y == 0.0
        assert abs(math.remainder(yaw_of((q.x, q.y, q.z, q.w)) - r.means[k, cfg.state.index('yaw')], 2 * math.pi)) < 1e-12  # fmt: skip
        cov = np.asarray(m.pose.covariance).reshape(6, 6)
        assert cov[2, 2] == r.covariances[k, iz, iz] > 0  # the variance stays the state's
        assert tf[k].t[2] == 0.0 and tf[k].q[:2] == (0.0, 0.0)
        assert tf[k].t[:2] == (p.x, p.y)
