"""In a nav2 stack (issue 21), offline parts: transforms and their CDR bytes, the prediction to a time
(outputs at a fixed rate) and replay --output-rate, set_pose, the new output parameters."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mm_estimator.config.params import ConfigError, load_params_file, parse_config
from mm_estimator.estimator.history import bank_snapshot
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import TYPESTORE, typestore_types
from mm_estimator.io.transforms import (
    PoseTransform,
    TfEncoder,
    Transform,
    TransformBuffer,
    compose,
    interpolate,
    inverse,
    is_planar,
    yaw_of,
)
from mm_estimator.offline.rate import tick_stamps
from mm_estimator.offline.replay import replay

ROOT = Path(__file__).resolve().parents[1]
UGV = ROOT / 'bags' / 'ugv'

CV = {
    'state': ['x', 'y', 'vx', 'vy'],
    'mode': 'floored',
    'min_probability': 0.01,
    'models': ['cv', 'ct'],
    'model.cv.kind': 'constant_velocity',
    'model.cv.q': 0.1,
    'model.ct.kind': 'coordinated_turn',
    'model.ct.turn_rate': 0.3,
    'model.ct.q': 0.1,
    'measurements': ['fix'],
    'measurement.fix.topic': '/fix',
    'measurement.fix.type': 'geometry_msgs/msg/PoseWithCovarianceStamped',
    'measurement.fix.fields': ['pose.pose.position.x', 'pose.pose.position.y'],
    'measurement.fix.states': ['x', 'y'],
    'measurement.fix.noise': 'variances',
    'measurement.fix.variances': [0.01, 0.01],
}


def random_transform(rng: np.random.Generator, stamp: int = 0) -> Transform:
    q = Rotation.random(random_state=rng).as_quat()
    t = rng.normal(size=3)
    return Transform(stamp, tuple(t.tolist()), tuple(q.tolist()))  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- transforms


def test_compose_and_inverse_are_matrix_products():
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b = random_transform(rng), random_transform(rng)
        assert np.allclose(compose(a, b).matrix(), a.matrix() @ b.matrix(), atol=1e-12)
        assert np.allclose(inverse(a).matrix(), np.linalg.inv(a.matrix()), atol=1e-12)


def test_map_odom_composed_back_gives_map_base():
    """T(map, odom) = T(map, base) T(odom, base)⁻¹, then T(map, odom) T(odom, base) = T(map, base)."""
    rng = np.random.default_rng(2)
    for _ in range(20):
        mb, ob = random_transform(rng), random_transform(rng)
        mo = compose(mb, inverse(ob))
        back = compose(mo, ob)
        assert np.allclose(back.matrix(), mb.matrix(), atol=1e-12)


def test_buffer_interpolates_between_the_two_around_and_never_extrapolates():
    buf = TransformBuffer(keep_ns=10_000_000_000)
    q0 = tuple(Rotation.from_euler('z', 0.2).as_quat().tolist())
    q1 = tuple(Rotation.from_euler('z', 0.6).as_quat().tolist())
    buf.add(Transform(1_000_000_000, (0.0, 0.0, 0.0), q0))  # type: ignore[arg-type]
    buf.add(Transform(1_100_000_000, (1.0, 2.0, 0.0), q1))  # type: ignore[arg-type]
    mid = buf.at(1_025_000_000, 200_000_000)
    assert mid is not None
    assert mid.t == pytest.approx((0.25, 0.5, 0.0), abs=1e-12)
    assert yaw_of(mid.q) == pytest.approx(0.3, abs=1e-12)
    assert buf.at(1_000_000_000, 0) is not None  # an exact stamp needs no neighbour
    assert buf.at(999_999_999, 10**9) is None  # before the first: no extrapolation
    assert buf.at(1_100_000_001, 10**9) is None  # after the last
    assert buf.at(1_050_000_000, 40_000_000) is None  # neighbours farther than max_age


def test_interpolated_yaw_is_the_short_way_round():
    a = Transform(0, (0.0, 0.0, 0.0), tuple(Rotation.from_euler('z', math.pi - 0.1).as_quat()))  # type: ignore[arg-type]
    b = Transform(10, (0.0, 0.0, 0.0), tuple(Rotation.from_euler('z', -math.pi + 0.1).as_quat()))  # type: ignore[arg-type]
    assert abs(abs(yaw_of(interpolate(a, b, 5).q)) - math.pi) < 1e-9


def test_pose_transform_from_the_fused_state_and_planar_output():
    state = ('x', 'y', 'z', 'roll', 'pitch', 'yaw', 'v')
    mean = np.array([1.0, 2.0, 3.0, 0.1, -0.2, 0.7, 5.0])
    T = PoseTransform(state)(5, mean)
    assert T.t == (1.0, 2.0, 3.0)
    R = Rotation.from_euler('ZYX', [0.7, -0.2, 0.1]).as_matrix()
    assert np.allclose(T.matrix()[:3, :3], R, atol=1e-12)
    flat = PoseTransform(state, planar=True)(5, mean)
    assert flat.t == (1.0, 2.0, 0.0)
    assert yaw_of(flat.q) == pytest.approx(0.7, abs=1e-12)
    assert np.allclose(flat.matrix()[:3, :3], Rotation.from_euler('z', 0.7).as_matrix())
    assert is_planar(('x', 'y', 'yaw', 'v')) and not is_planar(state)
    # no orientation state: identity rotation
    assert PoseTransform(('x', 'y'))(1, np.array([1.0, 2.0])).q == (0.0, 0.0, 0.0, 1.0)


def test_tf_bytes_equal_rosbags_serialisation_and_decode_back():
    enc = TfEncoder(typestore_types, TYPESTORE.serialize_cdr, 'map', 'odom')
    rng = np.random.default_rng(3)
    for stamp in (1, 1_700_000_000_123_456_789):
        T = random_transform(rng, stamp)
        want = bytes(TYPESTORE.serialize_cdr(enc.message(T), 'tf2_msgs/msg/TFMessage'))
        assert enc.encode(T) == want
        msg = TYPESTORE.deserialize_cdr(enc.encode(T), 'tf2_msgs/msg/TFMessage')
        (ts,) = msg.transforms
        assert ts.header.frame_id == 'map' and ts.child_frame_id == 'odom'
        assert ts.header.stamp.sec * 10**9 + ts.header.stamp.nanosec == stamp
        assert ts.transform.translation.x == T.t[0] and ts.transform.rotation.w == T.q[3]


# ----------------------------------------------------------------------------- parameters


def test_output_parameters_defaults_and_errors():
    out = parse_config(dict(CV)).output
    assert out.publish_tf is True and out.publish_on == 'measurement' and out.rate == 30.0
    assert out.tf_frames == ('odom', 'base_link')  # REP 105 names: odom -> base_link
    assert out.odometry_topic == '' and out.set_pose_topic == 'set_pose'
    glob = parse_config({**CV, 'output.frame_id': 'map'}).output
    assert glob.tf_frames == ('map', 'odom')  # a global instance: map -> odom
    assert parse_config({**CV, 'output.world_frame': 'odom'}).output.tf_frames == (
        'odom',
        'base_link',
    )
    with pytest.raises(ConfigError, match='output.publish_on'):
        parse_config({**CV, 'output.publish_on': 'sometimes'})
    with pytest.raises(ConfigError, match='output.rate'):
        parse_config({**CV, 'output.rate': 0.0})
    with pytest.raises(ConfigError, match='output.transform_time_offset'):
        parse_config({**CV, 'output.transform_time_offset': -0.1})


# ----------------------------------------------------------------------------- prediction


def fix_message(t_ns: int, x: float, y: float):
    T = typestore_types
    return T('geometry_msgs/msg/PoseWithCovarianceStamped')(
        header=T('std_msgs/msg/Header')(
            stamp=T('builtin_interfaces/msg/Time')(sec=t_ns // 10**9, nanosec=t_ns % 10**9),
            frame_id='odom',
        ),
        pose=T('geometry_msgs/msg/PoseWithCovariance')(
            pose=T('geometry_msgs/msg/Pose')(
                position=T('geometry_msgs/msg/Point')(x=x, y=y, z=0.0),
                orientation=T('geometry_msgs/msg/Quaternion')(x=0.0, y=0.0, z=0.0, w=1.0),
            ),
            covariance=np.eye(6).ravel(),
        ),
    )


def cv_estimator(**extra) -> Estimator:
    cfg = parse_config({**CV, **extra})
    est = Estimator(cfg)
    rng = np.random.default_rng(4)
    for k in range(1, 40):
        t = 1_000_000_000 + k * 100_000_000
        x, y = 0.05 * k + 0.1 * rng.normal(), 0.02 * k * k + 0.1 * rng.normal()
        assert est.handle('/fix', fix_message(t, x, y)), est.last_error
    return est


def test_prediction_leaves_the_bank_unchanged_and_is_each_models_motion():
    est = cv_estimator()
    bank = est.bank
    before = bank_snapshot(bank)
    last = bank.t_ns
    assert last is not None
    dt = 0.037
    p = est.predicted(last + round(dt * 1e9))
    assert p is not None and p.status == 'predicted'
    after = bank_snapshot(bank)
    for a, b in zip(before, after):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    # by hand: each model predicted by its own F, Q; floored mode: probabilities unchanged; fused
    mu = np.asarray(bank.probabilities)
    X, P = [], []
    for j, model in enumerate(bank.models):
        x, Pj = bank.model_estimate(j)
        F, Q = model.discretise(dt)
        at = [est.cfg.state.index(s) for s in model.states]  # own order -> fused order
        xf, Pf = np.zeros(4), np.zeros((4, 4))
        xf[at] = F @ x
        Pf[np.ix_(at, at)] = F @ Pj @ F.T + Q
        X.append(xf)
        P.append(Pf)
    mean = sum(m * x for m, x in zip(mu, X))
    cov = sum(m * (Pj + np.outer(x - mean, x - mean)) for m, x, Pj in zip(mu, X, P))
    assert np.allclose(p.probabilities, mu, atol=0, rtol=0)
    assert np.allclose(p.mean, mean, rtol=0, atol=1e-9)
    assert np.allclose(p.covariance, cov, rtol=0, atol=1e-9)
    # at the latest estimate's stamp: the latest estimate
    same = est.predicted(last)
    assert same is not None
    fused = bank.fused()
    assert np.allclose(same.mean, fused[0], atol=1e-12)


def test_prediction_in_imm_moves_the_probabilities_by_the_chain():
    est = cv_estimator(mode='imm', mean_sojourn_times=[2.0, 1.0], min_probability=0.0)
    bank = est.bank
    last = bank.t_ns
    assert last is not None
    p = est.predicted(last + 2_000_000_000)
    assert p is not None
    M = bank.markov_matrix(2_000_000_000)
    assert np.allclose(p.probabilities, np.asarray(bank.probabilities) @ M, atol=1e-12)
    assert not np.allclose(p.probabilities, bank.probabilities)


def test_nothing_is_predicted_before_the_first_measurement():
    assert Estimator(parse_config(dict(CV))).predicted(5_000_000_000) is None


@pytest.fixture(scope='module')
def ugv_rate():
    cfg = parse_config(load_params_file(ROOT / 'config' / 'ugv.yaml'))
    plain = replay(UGV, cfg)
    rated = replay(UGV, cfg, output_rate=50.0)
    both_cfg = parse_config(
        {**load_params_file(ROOT / 'config' / 'ugv.yaml'), 'output.publish_on': 'both'}
    )
    both = replay(UGV, both_cfg, output_rate=50.0)
    return cfg, plain, rated, both


def test_replay_output_rate_ticks_at_t0_plus_k_over_rate(ugv_rate):
    _, plain, rated, both = ugv_rate
    t0 = int(plain.stamps_ns[0])
    stamps = rated.stamps_ns
    k = np.arange(1, len(stamps) + 1)
    assert np.array_equal(stamps, [tick_stamps(t0, 50.0, int(i)) for i in k])
    assert set(rated.status) == {'predicted'}
    span = (plain.stamps_ns[-1] - t0) * 1e-9
    assert abs(len(stamps) - span * 50) <= 1
    # both: the measurements' outputs (those of plain replay) and the ticks, in time order
    assert len(both.stamps_ns) == len(plain.stamps_ns) + len(stamps)
    assert np.all(np.diff(both.stamps_ns) >= 0)
    meas = np.array([s != 'predicted' for s in both.status])
    assert np.allclose(both.means[meas], plain.means, rtol=0, atol=1e-12)
    assert np.allclose(both.means[~meas], rated.means, rtol=0, atol=1e-12)


def test_each_tick_is_the_prediction_from_the_last_measurement_before_it(ugv_rate):
    """At each tick T: the estimate after the last measurement stamped <= T, predicted to T; the
    prediction's position moves from that estimate by about v dt (no jump), and its probabilities are
    that estimate's by M(dt)."""
    cfg, plain, rated, _ = ugv_rate
    i = np.searchsorted(plain.stamps_ns, rated.stamps_ns, side='right') - 1
    assert (i >= 0).all()
    dt = (rated.stamps_ns - plain.stamps_ns[i]) * 1e-9
    assert (dt >= 0).all() and dt.max() < 0.25  # IMU at 100 Hz, the outage of GNSS only
    v = plain.means[i, cfg.state.index('v')]
    yaw = plain.means[i, cfg.state.index('yaw')]
    moved = rated.means[:, :2] - plain.means[i, :2]
    step = np.c_[v * np.cos(yaw), v * np.sin(yaw)] * dt[:, None]
    assert np.abs(moved - step).max() < 0.01


def test_replay_output_rate_bad_value_is_an_error(tmp_path):
    from mm_estimator.cli.main import main

    rc = main(
        ['replay', str(UGV), '--params', str(ROOT / 'config' / 'ugv.yaml'), '--output-rate', '-1']
    )
    assert rc == 2


# ----------------------------------------------------------------------------- set_pose


def quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def test_set_pose_sets_pose_zeroes_the_rest_and_drops_earlier_measurements():
    cfg = parse_config(load_params_file(ROOT / 'config' / 'ugv.yaml'))
    est = Estimator(cfg)
    from mm_estimator.offline.replay import decoded_runs

    runs = iter(decoded_runs(UGV, est, False))
    seen = 0
    for topic, d, k0, k1 in runs:
        for k in range(k0, k1):
            est.handle_decoded(topic, d, k)
        seen += k1 - k0
        if seen > 500:
            break
    t_sp = int(est.bank.t_ns or 0) + 150_000_000
    C = np.diag([0.04, 0.09, 1.0, 1.0, 1.0, 0.01]).ravel()
    assert est.set_pose(t_sp, (3.0, -2.0, 0.0), quat(1.2), C.tolist()) == ''
    mean, cov = est.bank.fused()
    s = cfg.state
    assert mean[s.index('x')] == pytest.approx(3.0) and mean[s.index('y')] == pytest.approx(-2.0)
    assert mean[s.index('yaw')] == pytest.approx(1.2)
    assert mean[s.index('v')] == 0.0 and mean[s.index('gyro_bias_z')] == 0.0
    assert cov[s.index('x'), s.index('x')] == pytest.approx(0.04)
    assert cov[s.index('yaw'), s.index('yaw')] == pytest.approx(0.01)
    assert cov[s.index('v'), s.index('v')] == pytest.approx(1e-6)
    assert np.allclose(est.bank.probabilities, cfg.priors)
    assert len(est.history) == 0 and est.set_pose_counts['applied'] == 1
    # the bag's later measurements: the ones stamped before the set_pose are dropped and counted
    expected = 0
    for topic, d, k0, k1 in runs:
        for k in range(k0, k1):
            if topic != '/gnss' and int(d.stamps[k]) < t_sp:
                expected += len(est.streams[topic])
            est.handle_decoded(topic, d, k)
    dropped = sum(c.rejected['before_set_pose'] for n, c in est.counts.items() if n != 'gnss')
    assert expected > 0 and dropped == expected
    assert est.counts['wheel_speed'].last_stamp_ns > t_sp


@pytest.mark.parametrize(
    'pose, cov, reason',
    [
        ((math.nan, 0.0, 0.0), np.eye(6).ravel(), 'not_finite'),
        ((0.0, 0.0, 0.0), np.r_[np.eye(6).ravel()[:-1], math.inf], 'not_finite'),
        ((0.0, 0.0, 0.0), -np.eye(6).ravel(), 'bad_covariance'),
        ((0.0, 0.0, 0.0), np.zeros(36), 'bad_covariance'),
    ],
)
def test_malformed_set_pose_is_rejected_and_counted(pose, cov, reason):
    est = cv_estimator()
    snap = bank_snapshot(est.bank)
    assert est.set_pose(5_000_000_000, pose, quat(0.0), list(cov)) == reason
    assert est.set_pose_counts[reason] == 1 and est.set_pose_counts['applied'] == 0
    for a, b in zip(snap, bank_snapshot(est.bank)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert reason in est.last_error


def test_zero_quaternion_is_rejected():
    est = cv_estimator()
    assert est.set_pose(5_000_000_000, (0, 0, 0), (0, 0, 0, 0), list(np.eye(6).ravel())) == (
        'bad_orientation'
    )


def test_dual_launch_file_compiles_and_names_the_two_configs():
    import py_compile

    launch = ROOT / 'launch' / 'dual.launch.py'
    py_compile.compile(str(launch), doraise=True)
    text = launch.read_text()
    for name in ('ugv_local.yaml', 'ugv_global.yaml'):
        assert name in text and (ROOT / 'config' / name).is_file()
    local = parse_config(load_params_file(ROOT / 'config' / 'ugv_local.yaml', '/**')).output
    glob = parse_config(load_params_file(ROOT / 'config' / 'ugv_global.yaml', '/**')).output
    assert local.tf_frames == ('odom', 'base_link') and glob.tf_frames == ('map', 'odom')
    assert local.on_rate and glob.on_measurement
