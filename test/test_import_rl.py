"""``mm-estimator import-rl``: every mapped key, the unmapped ones on stderr (--strict), malformed files,
RL's own files, --imm; the converted Jackal test files replayed on test2.bag land inside RL's tolerance;
gravity removed as RL does at several orientations; two_d_mode through the estimator."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mm_estimator.cli.main import main
from mm_estimator.config.node_options import node_options
from mm_estimator.config.params import load_config, parse_config
from mm_estimator.core import omnidirectional as om
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.message_types import message_type
from mm_estimator.io.messages import rpy_to_quaternion
from mm_estimator.io.robot_localization import GRAVITY, GravityFreeReader, TwoDReader
from mm_estimator.offline.import_rl import RLFormatError, convert, read_rl_file
from mm_estimator.offline.replay import process_bag

ROOT = Path(__file__).resolve().parents[1]
RL_DIR = ROOT / 'config' / 'robot_localization'
BAG = ROOT / 'bags' / 'jackal' / 'test2.bag'
EXPECTED = {  # robot_localization's test_{ekf,ukf}_localization_node_bag2: final position, tolerance
    'ekf': (np.array([1.0206, 3.4292, 0.7419]), 0.1383),
    'imm': (np.array([1.0206, 3.4292, 0.7419]), 0.1383),  # the EKF file with --imm
    'ukf': (np.array([1.0438, 3.4940, 0.7260]), 0.2351),
}
FALSE15 = [False] * 15


def _config(*true):
    c = list(FALSE15)
    for i in true:
        c[i] = True
    return c


def test_license_notice_beside_the_copied_files():
    assert 'Redistribution and use' in (RL_DIR / 'LICENSE-robot_localization').read_text()
    for f in ('rl_test_ekf_bag2.yaml', 'rl_test_ukf_bag2.yaml', 'ekf.yaml',
              'dual_ekf_navsat_example.yaml'):  # fmt: skip
        assert (RL_DIR / f).is_file()


@pytest.mark.parametrize('which', ['ekf', 'ukf', 'imm'])
def test_converted_jackal_file_lands_inside_rl_tolerance(which, tmp_path, capsys):
    out = tmp_path / 'params.yaml'
    src = RL_DIR / f'rl_test_{"ekf" if which == "imm" else which}_bag2.yaml'
    extra = ['--imm'] if which == 'imm' else []
    assert main(['import-rl', str(src), '--output', str(out), *extra]) == 0
    err = capsys.readouterr().err
    assert 'filter_type not mapped' in err
    cfg = load_config(out)
    # an EKF member answers the UKF file too; --imm adds the stationary hypothesis
    assert [m.kind for m in cfg.models] == ['omnidirectional'] * (2 if which == 'imm' else 1)
    est, steps = process_bag(BAG, cfg)
    last = list(steps)[-1]
    assert all(c.processed > 3000 and not c.rejected for c in est.counts.values()), est.counts
    want, tol = EXPECTED[which]
    distance = float(np.linalg.norm(last.mean[:3] - want))
    print(f'{which} file: final position {last.mean[:3].round(4).tolist()}, {distance:.4f} m')
    assert distance < tol


FULL = {
    'frequency': 30.0,
    'publish_tf': False,
    'transform_time_offset': 0.05,
    'sensor_timeout': 0.25,
    'two_d_mode': True,
    'map_frame': 'map',
    'odom_frame': 'odom',
    'base_link_frame': 'base_footprint',
    'world_frame': 'map',
    'smooth_lagged_data': True,
    'history_length': 0.5,
    'odom0': 'wheel/odom',
    'odom0_config': _config(0, 1, 6, 7, 11),
    'odom0_queue_size': 7,
    'odom0_pose_rejection_threshold': 5.0,
    'odom0_twist_rejection_threshold': 1.5,
    'pose0': '/gps/pose',
    'pose0_config': _config(0, 1, 2),
    'pose0_rejection_threshold': 3.0,
    'twist0': '/vo/twist',
    'twist0_config': _config(6, 11),
    'twist0_rejection_threshold': 2.5,
    'twist0_queue_size': 3,
    'imu0': '/imu',
    'imu0_config': _config(3, 4, 5, 9, 10, 11, 12, 13, 14),
    'imu0_pose_rejection_threshold': 0.8,
    'imu0_twist_rejection_threshold': 0.9,
    'imu0_linear_acceleration_rejection_threshold': 0.7,
    'imu0_remove_gravitational_acceleration': True,
    'process_noise_covariance': list(np.diag(np.arange(1, 16) * 0.01).reshape(-1)),
    'initial_estimate_covariance': [0.5] * 15,
    'initial_state': [float(i) for i in range(15)],
}


def test_every_mapped_key():
    conv = convert(FULL)
    f = conv.flat
    assert f['state'] == list(om.STATES) and f['models'] == ['rl']
    assert f['model.rl.kind'] == 'omnidirectional' and f['model.rl.noise_form'] == 'rl'
    assert f['model.rl.process_noise'] == FULL['process_noise_covariance']
    assert f['model.rl.initial_covariance'] == [0.5] * 15
    assert f['model.rl.initial_state'] == FULL['initial_state']
    assert f['two_d_mode'] is True
    assert f['measurements'] == ['odom0_pose', 'odom0_twist', 'pose0_pose', 'twist0_twist',
                                 'imu0_orientation', 'imu0_angular_velocity',
                                 'imu0_acceleration']  # fmt: skip
    m = 'measurement.'
    assert f[m + 'odom0_pose.topic'] == '/wheel/odom'  # relative name: root namespace
    assert f[m + 'odom0_pose.fields'] == ['pose.pose.position.x', 'pose.pose.position.y']
    assert f[m + 'odom0_pose.states'] == ['x', 'y'] and f[m + 'odom0_pose.gate'] == 5.0
    assert f[m + 'odom0_twist.fields'] == ['twist.twist.linear.x', 'twist.twist.linear.y',
                                           'twist.twist.angular.z']  # fmt: skip
    assert f[m + 'odom0_twist.states'] == ['vx', 'vy', 'vyaw'] and f[m + 'odom0_twist.gate'] == 1.5
    assert f[m + 'pose0_pose.type'] == 'geometry_msgs/msg/PoseWithCovarianceStamped'
    assert f[m + 'pose0_pose.states'] == ['x', 'y', 'z'] and f[m + 'pose0_pose.gate'] == 3.0
    assert f[m + 'twist0_twist.type'] == 'geometry_msgs/msg/TwistWithCovarianceStamped'
    assert f[m + 'twist0_twist.states'] == ['vx', 'vyaw'] and f[m + 'twist0_twist.gate'] == 2.5
    assert f[m + 'imu0_orientation.fields'] == ['orientation.roll', 'orientation.pitch',
                                                'orientation.yaw']  # fmt: skip
    assert f[m + 'imu0_orientation.gate'] == 0.8
    assert f[m + 'imu0_angular_velocity.states'] == ['vroll', 'vpitch', 'vyaw']
    assert f[m + 'imu0_angular_velocity.gate'] == 0.9
    assert f[m + 'imu0_acceleration.states'] == ['ax', 'ay', 'az']
    assert f[m + 'imu0_acceleration.gate'] == 0.7
    assert f[m + 'imu0_acceleration.remove_gravitational_acceleration'] is True
    assert all(f[f'{m}{n}.noise'] == 'message' for n in f['measurements'])
    assert f['node.qos.depth'] == 7  # the largest queue_size
    assert f['node.sensor_timeout'] == 0.25
    assert f['node.history_length'] == 0.5
    assert f['output.frame_id'] == 'map' and f['output.child_frame_id'] == 'base_footprint'
    # world_frame map: the global instance, publishing map -> odom (the nav2 table); frequency: the rate
    assert f['output.world_frame'] == 'map' and f['output.odom_frame'] == 'odom'
    assert f['output.rate'] == 30.0 and f['output.publish_on'] == 'rate'
    assert f['output.publish_tf'] is False and f['output.transform_time_offset'] == 0.05
    assert set(conv.unmapped) == set()
    cfg = parse_config(f)
    assert cfg.two_d_mode and cfg.models[0].states == om.STATES
    assert cfg.measurements[-1].remove_gravity


def test_world_frame_defaults_to_odom_frame_and_rl_default_noise():
    f = convert({'odom0': '/o', 'odom0_config': _config(6), 'odom_frame': 'odom2'}).flat
    assert f['output.frame_id'] == 'odom2' and f['output.child_frame_id'] == 'base_link'
    assert f['model.rl.process_noise'] == list(om.RL_DEFAULT_NOISE)
    assert f['model.rl.initial_covariance'] == [1e-9] * 15


def test_differential_and_relative_modes_map():
    conv = convert({'pose0': '/p', 'pose0_config': _config(0, 1, 5), 'pose0_differential': True,
                    'pose0_relative': True, 'pose0_rejection_threshold': 2.0,
                    'odom0': '/o', 'odom0_config': _config(0, 6), 'odom0_relative': True,
                    'imu0': '/i', 'imu0_config': _config(5, 11), 'imu0_differential': True,
                    'imu1': '/j', 'imu1_config': _config(3), 'imu1_relative': True})  # fmt: skip
    f = conv.flat
    m = 'measurement.'
    assert f[m + 'pose0_pose.states'] == ['vx', 'vy', 'vyaw']  # differential wins, as in RL
    assert f[m + 'pose0_pose.differential'] is True and f[m + 'pose0_pose.gate'] == 2.0
    assert 'pose0_pose.relative' not in str(f)
    assert f[m + 'odom0_pose.states'] == ['x'] and f[m + 'odom0_pose.relative'] is True
    assert 'relative' not in str({k: v for k, v in f.items() if 'odom0_twist' in k})
    # an Imu's orientation in differential mode: its body rates (RL's imuN_differential)
    assert f[m + 'imu0_orientation.fields'] == ['orientation.yaw']
    assert f[m + 'imu0_orientation.states'] == ['vyaw']
    assert f[m + 'imu0_orientation.differential'] is True
    assert f[m + 'imu0_angular_velocity.states'] == ['vyaw']
    assert 'imu0_differential' not in conv.unmapped
    assert f[m + 'imu1_orientation.relative'] is True
    cfg = parse_config(f)
    assert [x.differential for x in cfg.measurements if x.name == 'pose0_pose'] == [True]


def _pose_values(p, rpy, cov):
    ty = 'geometry_msgs/msg/PoseWithCovarianceStamped'
    col = message_type(ty).value_index()
    v = np.zeros(message_type(ty).value_count())
    v[col['pose.pose.position'] : col['pose.pose.position'] + 3] = p
    v[col['pose.pose.orientation'] : col['pose.pose.orientation'] + 4] = rpy_to_quaternion(*rpy)
    v[col['pose.covariance'] : col['pose.covariance'] + 36] = np.asarray(cov).reshape(-1)
    return v


def _pose_estimator(mode):
    flat = convert(
        {'pose0': '/p', 'pose0_config': _config(0, 1, 2, 3, 4, 5), f'pose0_{mode}': True}
    ).flat
    return Estimator(parse_config(flat))


def test_relative_mode_subtracts_the_first_pose():
    est = _pose_estimator('relative')
    C = np.diag([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
    p0, r0 = np.array([1.0, 2.0, 0.5]), (0.1, -0.2, 1.2)
    p1, r1 = np.array([3.0, -1.0, 0.7]), (0.3, 0.1, -2.0)
    (m0,) = est.decode_values('/p', 10**9, lambda c: 'odom', _pose_values(p0, r0, C))
    assert np.abs(m0.z).max() < 1e-12
    (m1,) = est.decode_values('/p', 2 * 10**9, lambda c: 'odom', _pose_values(p1, r1, C))
    R0, R1 = om.rpy_rotation(*r0), om.rpy_rotation(*r1)
    assert np.abs(m1.z[:3] - R0.T @ (p1 - p0)).max() < 1e-12
    assert np.abs(om.rpy_rotation(*m1.z[3:]) - R0.T @ R1).max() < 1e-12
    assert np.allclose(m1.R, C)


def test_differential_mode_gives_the_body_velocity_with_rls_covariance():
    est = _pose_estimator('differential')
    stream = est.streams['/p'][0]
    assert stream.cfg.states == ('vx', 'vy', 'vz', 'vroll', 'vpitch', 'vyaw')
    C0 = np.diag([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
    C1 = 2 * C0
    p0, r0 = np.array([1.0, 2.0, 0.5]), (0.1, -0.2, 1.2)
    body_v, rates, dt = np.array([0.8, 0.1, -0.05]), np.array([0.02, -0.01, 0.3]), 0.25
    R0 = om.rpy_rotation(*r0)
    p1 = p0 + R0 @ body_v * dt
    from scipy.spatial.transform import Rotation

    R1 = R0 @ Rotation.from_euler('ZYX', (rates * dt)[::-1]).as_matrix()
    r1 = Rotation.from_matrix(R1).as_euler('ZYX')[::-1]
    assert est.decode_values('/p', 10**9, lambda c: 'odom', _pose_values(p0, r0, C0)) == []
    assert stream.counts.rejected['differential_first'] == 1
    (m,) = est.decode_values(
        '/p', 10**9 + int(dt * 1e9), lambda c: 'odom', _pose_values(p1, r1, C1)
    )
    assert np.abs(m.z[:3] - body_v).max() < 1e-12
    assert np.abs(m.z[3:] - rates).max() < 1e-12  # rpy of the delta rotation / dt
    assert np.allclose(m.R, (C0 + C1) * dt)
    assert (
        est.decode_values('/p', 10**9 + int(dt * 1e9), lambda c: 'odom', _pose_values(p1, r1, C1))
        == []
    )
    assert stream.counts.rejected['differential_dt'] == 1


def test_pose_modes_are_checked():
    flat = convert({'twist0': '/t', 'twist0_config': _config(6)}).flat
    flat['measurement.twist0_twist.differential'] = True
    with pytest.raises(Exception, match='differential'):
        parse_config(flat)


@pytest.mark.parametrize(
    ('params', 'key'),
    [
        ({'odom0': '/o', 'odom0_config': [True] * 14}, 'odom0_config'),
        ({'odom0': '/o', 'odom0_config': ['yes'] * 15}, 'odom0_config'),
        ({'odom0': '/o'}, 'odom0_config'),
        ({'odom0': 5, 'odom0_config': _config(6)}, 'odom0'),
        ({'odom0': '/o', 'odom0_config': _config(6), 'process_noise_covariance': [1.0] * 16},
         'process_noise_covariance'),
        ({'odom0': '/o', 'odom0_config': _config(6), 'two_d_mode': 'yes'}, 'two_d_mode'),
        ({'odom0': '/o', 'odom0_config': _config(6), 'odom0_twist_rejection_threshold': 'x'},
         'odom0_twist_rejection_threshold'),
        ({'frequency': 30.0}, 'odom0'),
        ({'odom0': '/o', 'odom0_config': _config(6), 'frequency': 0.0}, 'frequency'),
        ({'odom0': '/o', 'odom0_config': _config(6), 'publish_tf': 'yes'}, 'publish_tf'),
    ],
)  # fmt: skip
def test_malformed_values_name_the_key(params, key):
    with pytest.raises(RLFormatError, match=key):
        convert(params)


def _write(tmp_path, text):
    p = tmp_path / 'rl.yaml'
    p.write_text(text)
    return p


RL_FILE = """ekf_node:
  ros__parameters:
    frequency: 30.0
    odom0: /odom
    odom0_config: [false, false, false, false, false, false, true, false, false,
                   false, false, true, false, false, false]
    print_diagnostics: true
"""


def test_cli_lists_unmapped_on_stderr_and_strict_exits_2(tmp_path, capsys):
    src, out = _write(tmp_path, RL_FILE), tmp_path / 'out.yaml'
    assert main(['import-rl', str(src), '--output', str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        'import-rl: ekf_node: print_diagnostics not mapped: the node always publishes /diagnostics',
    ]
    assert load_config(out).output.rate == 30.0 and load_config(out).output.publish_on == 'rate'
    assert load_config(out).measurements[0].states == ('vx', 'vyaw')
    out.unlink()
    assert main(['import-rl', str(src), '--output', str(out), '--strict']) == 2
    assert not out.exists() and 'nothing written' in capsys.readouterr().err


def test_cli_malformed_file_is_one_line_exit_2_nothing_written(tmp_path, capsys):
    out = tmp_path / 'out.yaml'
    out.write_text('keep me')
    src = _write(tmp_path, RL_FILE.replace('true, false, false, false]', 'true]'))
    assert main(['import-rl', str(src), '--output', str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'odom0_config' in err[0]
    assert out.read_text() == 'keep me'
    src = _write(tmp_path, 'ekf_node: [unclosed')
    assert main(['import-rl', str(src), '--output', str(out)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out.yaml', 'rl.yaml']


def test_rl_documented_files_convert(tmp_path, capsys):
    readme = (ROOT / 'README.md').read_text()
    section = readme[readme.index('## Coming from robot_localization') :]
    for f, node in (('ekf.yaml', None), ('dual_ekf_navsat_example.yaml', 'ekf_filter_node_odom'),
                    ('dual_ekf_navsat_example.yaml', 'ekf_filter_node_map')):  # fmt: skip
        name, params = read_rl_file(RL_DIR / f, node)
        conv = convert(params)
        parse_config(conv.flat)
        for key in conv.unmapped:  # the README lists every key left unmapped, with the reason
            assert f'`{key}`' in section, key
    with pytest.raises(RLFormatError, match='--node'):
        read_rl_file(RL_DIR / 'dual_ekf_navsat_example.yaml')


def test_imm_adds_a_stationary_hypothesis():
    conv = convert(FULL, imm=True)
    f = conv.flat
    assert f['mode'] == 'imm' and f['models'] == ['rl', 'stationary']
    assert f['mean_sojourn_times'] == [10.0, 5.0]
    Qs = np.array(f['model.stationary.process_noise']).reshape(15, 15)
    Q = np.array(f['model.rl.process_noise']).reshape(15, 15)
    D = np.diag([1.0] * 6 + [1e-2] * 6 + [1.0] * 3)
    assert np.allclose(Qs, D @ Q @ D) and np.allclose(np.diag(Qs)[6:12] * 1e4, np.diag(Q)[6:12])
    cfg = parse_config(f)
    assert cfg.transition_rates is not None and len(cfg.models) == 2


# ----------------------------------------------------------------------------- measurements


def _imu_cfg(extra=None):
    flat = convert({'imu0': '/imu', 'imu0_config': _config(12, 13, 14),
                    'imu0_remove_gravitational_acceleration': True})  # fmt: skip
    return parse_config(flat.flat)


@pytest.mark.parametrize(
    'rpy',
    [
        (0, 0, 0),
        (0.3, -0.2, 1.0),
        (-1.2, 0.7, -2.5),
        (math.pi / 2 - 1e-3, 0.1, 0.4),
        (3.0, 0.0, 0.0),
    ],
)
def test_gravity_removed_with_the_message_orientation(rpy):
    cfg = _imu_cfg()
    reader = GravityFreeReader(cfg.measurements[0])
    col = message_type('sensor_msgs/msg/Imu').value_index()
    v = np.zeros(message_type('sensor_msgs/msg/Imu').value_count())
    q = rpy_to_quaternion(*rpy)
    v[col['orientation'] : col['orientation'] + 4] = q
    v[col['linear_acceleration_covariance'] : col['linear_acceleration_covariance'] + 9] = (
        0.01 * np.eye(3).reshape(-1)
    )
    true = np.array([0.4, -0.3, 0.2])
    Rws = om.rpy_rotation(*rpy)
    v[col['linear_acceleration'] : col['linear_acceleration'] + 3] = true + Rws.T @ [0, 0, GRAVITY]
    z, R = reader.read(v)
    assert np.abs(z - true).max() < 1e-12
    assert np.allclose(R, 0.01 * np.eye(3))
    assert reader.filter_gravity_axes(v) is None
    v[col['orientation_covariance']] = -1.0  # no orientation: the filter's, when it is applied
    z, _ = reader.read(v)
    assert np.abs(z - v[col['linear_acceleration'] : col['linear_acceleration'] + 3]).max() == 0
    assert reader.filter_gravity_axes(v).tolist() == [0, 1, 2]


def _imu_values(q=None, acc=(0.0, 0.0, 0.0), cov=0.01, ocov=0.001):
    ty = 'sensor_msgs/msg/Imu'
    col = message_type(ty).value_index()
    v = np.zeros(message_type(ty).value_count())
    v[col['orientation'] : col['orientation'] + 4] = (0, 0, 0, 1) if q is None else q
    v[col['orientation_covariance'] : col['orientation_covariance'] + 9] = (
        ocov * np.eye(3).reshape(-1) if q is not None else [-1.0] + [0.0] * 8
    )
    v[col['linear_acceleration'] : col['linear_acceleration'] + 3] = acc
    v[col['linear_acceleration_covariance'] : col['linear_acceleration_covariance'] + 9] = (
        cov * np.eye(3).reshape(-1)
    )
    return v


def _rotation(r, p, y):
    """R_wb = Rz(y) Ry(p) Rx(r), written out."""
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y),
                              math.sin(y))  # fmt: skip
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


@pytest.mark.parametrize('mount', [(0.0, 0.0, 0.0), (0.3, -0.5, 2.0)])
@pytest.mark.parametrize(
    'rpy', [(0, 0, 0), (0.3, -0.2, 1.0), (-1.2, 0.7, -2.5), (0.1, 1.3, 0.4), (3.0, 0.0, 0.0)]
)
def test_gravity_removed_with_the_filters_orientation_when_the_message_has_none(rpy, mount):
    """An Imu without orientation (orientation_covariance[0] = -1): gravity removed with the filter's
    roll and pitch as RL does, z = R_bs a_s - R_wbᵀ (0, 0, g), R_wb of the fused state before the step."""
    flat = convert({'imu0': '/imu', 'imu0_config': _config(12, 13, 14),
                    'imu0_remove_gravitational_acceleration': True}).flat  # fmt: skip
    flat['measurement.imu0_acceleration.mounting_rpy'] = list(mount)
    flat['model.rl.initialize_from_first_measurement'] = False
    flat['model.rl.initial_state'] = [0.0] * 3 + list(rpy) + [0.0] * 9
    flat['model.rl.initial_covariance'] = [1.0] * 15
    est = Estimator(parse_config(flat))
    R_wb, R_bs = _rotation(*rpy), om.rpy_rotation(*mount)
    a_b = np.array([0.4, -0.3, 0.2])
    a_s = R_bs.T @ (a_b + R_wb.T @ [0.0, 0.0, GRAVITY])  # what the accelerometer reads
    (p,) = est.handle_values('/imu', 10**9, lambda c: 'imu', _imu_values(None, a_s))
    # the first step (no prediction): the innovation is z - x0[ax, ay, az] = z
    assert np.abs(p.step.innovation[0] - a_b).max() < 1e-12, est.last_error
    assert est.counts['imu0_acceleration'].rejected == {}


def test_filter_gravity_rows_follow_two_d_mode():
    flat = convert({'imu0': '/imu', 'imu0_config': _config(12, 13, 14), 'two_d_mode': True,
                    'imu0_remove_gravitational_acceleration': True}).flat  # fmt: skip
    est = Estimator(parse_config(flat))
    stream = est.streams['/imu'][0]
    (m,) = est.decode_values('/imu', 10**9, lambda c: 'imu', _imu_values(None, (1.0, 2.0, 3.0)))
    # ax, ay kept (body axes 0, 1), then RL's forced zeros (z, roll, pitch, vz, vroll, vpitch, az)
    assert stream.reader.states[:2] == ('ax', 'ay')
    assert m.gravity_axes.tolist() == [0, 1] + [-1] * len(om.TWO_D_STATES)
    (m,) = est.decode_values(
        '/imu', 2 * 10**9, lambda c: 'imu', _imu_values((0, 0, 0, 1), (1, 2, 3))
    )
    assert m.gravity_axes is None


def _imu_orientation_estimator(mount=(0.0, 0.0, 0.0)):
    flat = convert(
        {'imu0': '/imu', 'imu0_config': _config(3, 4, 5), 'imu0_differential': True}
    ).flat
    flat['measurement.imu0_orientation.mounting_rpy'] = list(mount)
    return Estimator(parse_config(flat))


@pytest.mark.parametrize('mount', [(0.0, 0.0, 0.0), (0.2, -0.4, 1.1)])
def test_imu_differential_orientation_gives_the_body_rates_with_rls_covariance(mount):
    from scipy.spatial.transform import Rotation

    est = _imu_orientation_estimator(mount)
    stream = est.streams['/imu'][0]
    assert stream.cfg.states == ('vroll', 'vpitch', 'vyaw') and stream.cfg.differential
    R_bs = om.rpy_rotation(*mount)
    R0 = _rotation(0.1, -0.2, 1.2)  # the body's orientation
    rates, dt = np.array([0.02, -0.01, 0.3]), 0.25
    R1 = R0 @ Rotation.from_euler('ZYX', (rates * dt)[::-1]).as_matrix()
    C0, C1 = np.diag([0.01, 0.02, 0.03]), np.diag([0.02, 0.01, 0.04])

    def values(R_wb, C):
        v = _imu_values(Rotation.from_matrix(R_wb @ R_bs).as_quat())  # the sensor's R_ws
        col = message_type('sensor_msgs/msg/Imu').value_index()['orientation_covariance']
        v[col : col + 9] = (R_bs.T @ C @ R_bs).reshape(-1)  # the sensor's covariance
        return v

    assert est.decode_values('/imu', 10**9, lambda c: 'imu', values(R0, C0)) == []
    assert stream.counts.rejected['differential_first'] == 1
    (m,) = est.decode_values('/imu', 10**9 + int(dt * 1e9), lambda c: 'imu', values(R1, C1))
    assert np.abs(m.z - rates).max() < 1e-12  # rpy(R0ᵀ R1) / dt
    assert np.allclose(m.R, (C0 + C1) * dt, rtol=0, atol=1e-15)
    # a message without orientation: RL ignores its orientation; the previous pose stays
    assert est.decode_values('/imu', 2 * 10**9, lambda c: 'imu', _imu_values(None)) == []
    assert stream.counts.rejected['no_orientation'] == 1
    R2 = R1 @ Rotation.from_euler('ZYX', (rates * 2 * dt)[::-1]).as_matrix()
    t2 = 10**9 + int(3 * dt * 1e9)
    (m,) = est.decode_values('/imu', t2, lambda c: 'imu', values(R2, C1))
    assert np.abs(m.z - rates).max() < 1e-12


def test_imu_differential_through_the_bank_estimates_the_yaw_rate():
    from scipy.spatial.transform import Rotation

    est = _imu_orientation_estimator()
    out = []
    for k in range(40):
        R = _rotation(0.0, 0.0, 0.5 * k * 0.05)
        v = _imu_values(Rotation.from_matrix(R).as_quat())
        out += est.handle_values('/imu', 10**9 + k * 50_000_000, lambda c: 'imu', v)
    assert len(out) == 39
    assert abs(out[-1].mean[om.STATES.index('vyaw')] - 0.5) < 1e-3


def test_gravity_removal_only_for_imu_acceleration():
    flat = convert({'odom0': '/o', 'odom0_config': _config(6)}).flat
    flat['measurement.odom0_twist.remove_gravitational_acceleration'] = True
    with pytest.raises(Exception, match='remove_gravitational_acceleration'):
        parse_config(flat)


def test_two_d_mode_through_the_estimator():
    flat = convert({'pose0': '/p', 'pose0_config': _config(0, 1, 2, 5), 'two_d_mode': True,
                    'initial_estimate_covariance': [1.0] * 15}).flat  # fmt: skip
    flat['model.rl.initialize_from_first_measurement'] = False
    est = Estimator(parse_config(flat))
    stream = est.streams['/p'][0]
    assert isinstance(stream.reader, TwoDReader)
    assert stream.reader.states == ('x', 'y', 'yaw') + om.TWO_D_STATES
    t = 1_000_000_000
    ty = 'geometry_msgs/msg/PoseWithCovarianceStamped'
    col = message_type(ty).value_index()
    for k in range(50):
        v = np.zeros(message_type(ty).value_count())
        v[col['pose.pose.position'] : col['pose.pose.position'] + 3] = [1.0 + 0.1 * k, 2.0, 5.0]
        v[col['pose.pose.orientation'] : col['pose.pose.orientation'] + 4] = rpy_to_quaternion(
            0.5, 0.2, 1.0
        )
        v[col['pose.covariance'] : col['pose.covariance'] + 36] = 0.01 * np.eye(6).reshape(-1)
        out = est.handle_values('/p', t + k * 50_000_000, lambda child: 'odom', v)
        assert out, est.last_error
    mean = out[-1].mean
    for s in om.TWO_D_STATES:  # z = 5 and roll are never taken: RL's forceTwoD
        assert abs(mean[om.STATES.index(s)]) < 1e-3, s
    assert abs(mean[om.STATES.index('yaw')] - 1.0) < 0.05


@pytest.mark.parametrize('mount', [(0.0, 0.0, math.pi / 2), (math.pi, 0.0, 0.0), (0.2, -0.4, 1.1)])
def test_imu_mounting_rotation_gives_body_frame_values(mount):
    flat = convert({'imu0': '/imu', 'imu0_config': _config(3, 4, 5, 9, 10, 11, 12, 13, 14),
                    'imu0_remove_gravitational_acceleration': True}).flat  # fmt: skip
    for part in ('orientation', 'angular_velocity', 'acceleration'):
        flat[f'measurement.imu0_{part}.mounting_rpy'] = list(mount)
    est = Estimator(parse_config(flat))
    R_bs = om.rpy_rotation(*mount)
    rpy_b, w_b, a_b = (0.1, -0.2, 2.5), np.array([0.05, -0.1, 0.4]), np.array([0.3, 0.2, -0.1])
    R_ws = om.rpy_rotation(*rpy_b) @ R_bs
    from scipy.spatial.transform import Rotation

    ty = 'sensor_msgs/msg/Imu'
    col = message_type(ty).value_index()
    v = np.zeros(message_type(ty).value_count())
    v[0:4] = Rotation.from_matrix(R_ws).as_quat()  # (x, y, z, w)
    C = np.diag([0.01, 0.02, 0.03])
    for vec, value in (('angular_velocity', R_bs.T @ w_b),
                       ('linear_acceleration', R_bs.T @ a_b + R_ws.T @ [0, 0, GRAVITY])):  # fmt: skip
        v[col[vec] : col[vec] + 3] = value
        v[col[vec + '_covariance'] : col[vec + '_covariance'] + 9] = C.reshape(-1)
    v[col['orientation_covariance'] : col['orientation_covariance'] + 9] = C.reshape(-1)
    ms = est.decode_values('/imu', 10**9, lambda c: 'imu_link', v)
    assert [m.stream.cfg.name for m in ms] == ['imu0_orientation', 'imu0_angular_velocity',
                                               'imu0_acceleration']  # fmt: skip
    assert np.abs(_wrap_all(ms[0].z - rpy_b)).max() < 1e-9
    assert np.abs(ms[1].z - w_b).max() < 1e-12 and np.abs(ms[2].z - a_b).max() < 1e-12
    for m in ms:
        assert np.allclose(m.R, R_bs @ C @ R_bs.T)


def _wrap_all(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


# ----------------------------------------------------------------------------- planar outputs


def _two_d_jackal():
    flat = convert(read_rl_file(RL_DIR / 'rl_test_ekf_bag2.yaml')[1]).flat
    flat['two_d_mode'] = True
    # started off the plane (z, roll, pitch not 0, loosely known): forceTwoD pulls them to ~0, not to 0
    flat['model.rl.initialize_from_first_measurement'] = False
    flat['model.rl.initial_state'] = [0.0, 0.0, 0.3, 0.05, -0.04] + [0.0] * 10
    flat['model.rl.initial_covariance'] = [1e-9] * 2 + [1.0] * 3 + [1e-9] * 10
    return parse_config(flat)


def test_two_d_mode_outputs_are_exactly_planar_through_replay(tmp_path):
    """two_d_mode: the Odometry (and TF) carry z, roll, pitch = 0 exactly (the nav2 issue's planar rule),
    while the fused state holds them ~0 (RL's forceTwoD measures them as 0 with variance 1e-6)."""
    from mm_estimator.io.bagio import iter_bag
    from mm_estimator.io.transforms import PoseTransform
    from mm_estimator.offline.replay import replay

    cfg = _two_d_jackal()
    out = tmp_path / 'out'
    ref = replay(BAG, cfg, output=out)
    z, roll, pitch = (ref.means[:, om.STATES.index(s)] for s in ('z', 'roll', 'pitch'))
    off = np.flatnonzero((z != 0) | (roll != 0) | (pitch != 0))
    assert len(off) > 100 and np.abs(z[off[-1]]) < 1e-3  # ~0 in the state, not exactly
    odom = [m for _, _, m in iter_bag(out, {'/mm_estimator/odometry': ''})]
    assert len(odom) == len(ref.stamps_ns)
    yaw = ref.means[:, om.STATES.index('yaw')]
    for k in (0, off[len(off) // 2], off[-1], len(odom) - 1):
        p, q = odom[k].pose.pose.position, odom[k].pose.pose.orientation
        assert p.z == 0.0 and q.x == 0.0 and q.y == 0.0
        assert p.x == ref.means[k, 0] and abs(2 * math.atan2(q.z, q.w) - yaw[k]) < 1e-12
        # the twist: RL's body-frame velocities as they are
        assert odom[k].twist.twist.linear.x == ref.means[k, om.STATES.index('vx')]
        assert odom[k].twist.twist.angular.z == ref.means[k, om.STATES.index('vyaw')]
    assert all(m.pose.pose.position.z == 0.0 and m.pose.pose.orientation.x == 0.0 for m in odom)
    tr = PoseTransform(cfg.state, planar=cfg.two_d_mode)(1, ref.means[-1])
    assert tr.t[2] == 0.0 and tr.q[0] == 0.0 and tr.q[1] == 0.0


@pytest.mark.parametrize(
    ('extra', 'history', 'unmapped'),
    [
        ({}, 1 / 30.0, False),  # RL's default frequency: one timer period
        ({'frequency': 50.0}, 0.02, False),
        ({'frequency': 50.0, 'smooth_lagged_data': True, 'history_length': 1.5}, 1.5, False),
        ({'frequency': 50.0, 'smooth_lagged_data': True, 'history_length': 0.0}, 0.02, False),
        ({'frequency': 50.0, 'smooth_lagged_data': True}, 0.02, False),
        ({'frequency': 10.0, 'smooth_lagged_data': False, 'history_length': 2.0}, 0.1, True),
    ],
)
def test_lagged_data_window(extra, history, unmapped):
    """node.history_length: RL's smoothing window, and at least one period of RL's timer (what its
    stamp-sorted queue absorbs); history_length without smooth_lagged_data is listed unmapped."""
    conv = convert({'odom0': '/o', 'odom0_config': _config(6), **extra})
    assert conv.flat['node.history_length'] == pytest.approx(history)
    assert ('history_length' in conv.unmapped) == unmapped
    assert parse_config(conv.flat) is not None
    opts = node_options(conv.flat)  # the node accepts it (backward_jump_reset >= the history)
    assert opts.history_length == pytest.approx(history) and opts.backward_jump_reset >= history


def test_lagged_data_keys_are_checked():
    base = {'odom0': '/o', 'odom0_config': _config(6)}
    with pytest.raises(RLFormatError, match='smooth_lagged_data'):
        convert({**base, 'smooth_lagged_data': 'yes'})
    with pytest.raises(RLFormatError, match='history_length'):
        convert({**base, 'smooth_lagged_data': True, 'history_length': -1.0})
    with pytest.raises(RLFormatError, match='history_length'):
        convert({**base, 'smooth_lagged_data': True, 'history_length': 'long'})
