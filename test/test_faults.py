"""The fault campaign of issue 12, one case per finding: outputs never destroy anything, signals finalise the
output, hostile parameters files exit 2 with a message naming the parameter, numbers at the edges."""

from __future__ import annotations

import copy
import json
import os
import shutil
import signal
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.rosbag2 import StoragePlugin, Writer

from mm_estimator.cli.main import main as cli_main
from mm_estimator.config.params import (
    ConfigError,
    load_config,
    load_params_file,
    parse_config,
    write_params_file,
)
from mm_estimator.config.rcl_yaml import quote_params_files
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import TYPESTORE, BagWriter, iter_bag
from mm_estimator.io.message_types import message_type
from mm_estimator.io.messages import MeasurementReader
from mm_estimator.io.safety import MARKER
from mm_estimator.offline import fit as fit_module
from mm_estimator.offline import validate as validate_module
from mm_estimator.offline.replay import replay

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / 'bags'
CONFIG = ROOT / 'config'


def changed(name: str, **changes: Any) -> dict[str, Any]:
    """The bundled parameters file ``name`` as a flat dict, with ``a__b=value`` changes (None removes)."""
    flat = copy.deepcopy(load_params_file(CONFIG / name))
    for key, value in changes.items():
        key = key.replace('__', '.')
        if value is None:
            flat.pop(key, None)
        else:
            flat[key] = value
    return flat


def one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert 'Traceback' not in err and len(err.splitlines()) == 1, err
    return err


# ----------------------------------------------------------------------------- matrix expressions


@pytest.mark.parametrize(
    ('changes', 'match'),
    [
        ({'parameter_values': [4.0, 0.0, 0.4]}, r"A\[2\] = '-k/m' .*m = 0\.0.*ZeroDivisionError"),
        ({'A': ['0', '1', 'exp(1000)', '-c/m']}, r"A\[2\] = 'exp\(1000\)' .*OverflowError"),
        ({'A': ['0', '1', 'k(1)', '-c/m']}, r"A\[2\] = 'k\(1\)' calls"),
        ({'A': ['0', '1', 'sqrt(-k)', '-c/m']}, r"A\[2\] = 'sqrt\(-k\)' .*math domain"),
        ({'A': ['0', '1', '(-k)**0.5', '-c/m']}, r"A\[2\] = '\(-k\)\*\*0\.5' is .*j\)"),
    ],
    ids=['zero-division', 'overflow', 'call-of-a-parameter', 'domain', 'complex'],
)
def test_expression_evaluation_errors_exit_2_naming_the_entry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], changes: dict[str, Any], match: str
) -> None:
    flat = changed('damper.yaml', **{f'model__brand_a__{k}': v for k, v in changes.items()})
    with pytest.raises(ConfigError, match=r'model\.brand_a\.' + match):
        parse_config(flat)
    params = tmp_path / 'p.yaml'
    write_params_file(params, flat)
    assert cli_main(['replay', str(BAGS / 'damper'), '--params', str(params), '--quiet']) == 2
    assert 'model.brand_a.A[2]' in one_line_error(capsys)


@pytest.mark.parametrize(
    'entry',
    ['1e400', float('inf'), float('nan'), '1e300*1e300'],
    ids=['1e400', 'inf', 'nan', 'product'],
)
def test_non_finite_matrix_entries_are_refused_at_start_up(entry: Any) -> None:
    flat = changed('damper.yaml', model__brand_a__A=['0', '1', entry, '-c/m'])
    with pytest.raises(ConfigError, match=r'model\.brand_a\.A\[2\].*(finite|beyond)'):
        parse_config(flat)


@pytest.mark.parametrize(
    'entry', ['9**9**9', '9' * 400 + '**2', '(' * 300 + 'k' + ')' * 300, 'k' + '*k' * 400]
)
def test_expression_work_is_bounded(entry: str) -> None:
    flat = changed('damper.yaml', model__brand_a__A=['0', '1', entry, '-c/m'])
    # (on integers, 9**9**9 computes a number of 370 million digits: minutes of CPU, then memory)
    with pytest.raises(ConfigError, match=r'model\.brand_a\.A\[2\] = .*(Overflow|beyond|longer)'):
        parse_config(flat)


# ----------------------------------------------------------------------------- parameters files as rcl reads them

RCL_READ = r"""
import json, sys
import rclpy
from rclpy.node import Node
rclpy.init(args=['--ros-args', '--params-file', sys.argv[1]])
node = Node('mm_estimator', automatically_declare_parameters_from_overrides=True)
out = {}
for name, p in node._parameter_overrides.items():
    v = p.value
    out[name] = [p.type_.name, list(v) if p.type_.name.endswith('ARRAY') else v]
print(json.dumps(out))
node.destroy_node()
rclpy.shutdown()
"""

SCALARS = {
    'a': '1e-9',
    'b': '[1e-9, 2.0]',
    'c': '010',
    'd': '0x1F',
    'e': '+1',
    'f': '.5',
    'g': '1.',
    'h': '08',
    'i': '.inf',
    'j': '-.Inf',
    'k': '1e400',
    'l': '1e-310',
    'm': '99999999999999999999',
    'o': '1_000',
    'p': '12:30',
    'q': 'Yes',
    'r': 'off',
    's': '"1.0"',
    't': '!!str 5',
    'u': 'null',
    'v': '~',
    'w': '0x1p3',
    'x': 'Infinity',
    'z': '[x, "1"]',
    'aa': '[true, false, on]',
    'ab': '[0x10, 010, 5]',
    'ac': '1E+2',
    'ad': '0o17',
}


def rcl_reads(path: Path) -> dict[str, Any]:
    """rcl's own reading of a parameters file (rclpy 7.1.6's node overrides), name -> value."""
    done = subprocess.run(
        [sys.executable, '-c', RCL_READ, str(path)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return {k: v for k, (_, v) in json.loads(done.stdout).items()}


def same(a: Any, b: Any) -> bool:
    """Equal values of equal types (NaN equal to NaN; lists elementwise)."""
    if isinstance(a, list) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and (a == b or (a != a and b != b))


@pytest.mark.ros
def test_params_file_scalars_read_as_rcl_reads_them(tmp_path: Path) -> None:
    f = tmp_path / 'scalars.yaml'
    body = ''.join(f'    {k}: {v}\n' for k, v in SCALARS.items())
    f.write_text(f'mm_estimator:\n  ros__parameters:\n{body}')
    rcl = rcl_reads(f)
    mine = load_params_file(f)
    assert set(rcl) == set(mine) == set(SCALARS)
    assert {k: (mine[k], rcl[k]) for k in SCALARS if not same(mine[k], rcl[k])} == {}
    assert (
        mine['a'] == 1e-9 and mine['b'] == [1e-9, 2.0] and mine['c'] == 8 and mine['k'] == '1e400'
    )


@pytest.mark.ros
def test_node_and_replay_read_y_and_numbers_alike(tmp_path: Path) -> None:
    """A plain y is quoted by the node's copy (rcl alone would read a boolean); 1e-9 stays a double there."""
    f = tmp_path / 'maneuver.yaml'
    text = (CONFIG / 'maneuver.yaml').read_text().replace('"y"', 'y')
    f.write_text(
        text.replace('q: 0.1', 'q: 1e-1').replace('min_probability: 0.01', 'min_probability: 1e-2')
    )
    assert (
        'q: 1e-1' in f.read_text()
        and '1e-2' in f.read_text()
        and '[x, y, vx, vy]' in f.read_text()
    )
    argv, notes = quote_params_files(['--params-file', str(f)], str(tmp_path))
    assert len(notes) == 1
    rcl = rcl_reads(Path(argv[1]))
    mine = load_params_file(f)
    assert {k: (mine[k], rcl.get(k)) for k in mine if not same(mine[k], rcl.get(k))} == {}
    assert (
        mine['min_probability'] == 0.01
        and mine['model.cv.q'] == 0.1
        and mine['state'] == ['x', 'y', 'vx', 'vy']
    )
    parse_config(mine)


@pytest.mark.parametrize(
    ('line', 'match'),
    [('a: [1, 2.0]', 'same type'), ('a: &x 1.0\n    b: *x', 'alias'), ('a:', 'no value')],
)
def test_params_files_rcl_refuses_are_refused(tmp_path: Path, line: str, match: str) -> None:
    f = tmp_path / 'bad.yaml'
    f.write_text(f'mm_estimator:\n  ros__parameters:\n    {line}\n')
    with pytest.raises(ConfigError, match=match):
        load_params_file(f)


# ----------------------------------------------------------------------------- noise: message, per block


def reader_for(type_: str, fields: list[str], states: list[str]) -> MeasurementReader:
    flat = changed(
        'maneuver.yaml',
        measurement__fix__type=type_,
        measurement__fix__fields=fields,
        measurement__fix__states=states,
    )
    return MeasurementReader(parse_config(flat).measurements[0])


def values_of(type_: str, arrays: dict[str, np.ndarray]) -> np.ndarray:
    """A message's doubles in the layout the readers take (io.cdr), with these covariance arrays."""
    col = message_type(type_).value_index()
    v = np.zeros(message_type(type_).value_count())
    for path, a in arrays.items():
        v[col[path] : col[path] + a.size] = a.ravel()
    return v


def test_odometry_variances_come_from_each_fields_own_block() -> None:
    pose_cov = np.diag([1e-3, 2e-3, 1e6, 4e-3, 5e-3, 6e-3])
    pose_cov[0, 1] = pose_cov[1, 0] = 1e-4
    twist_cov = np.diag([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    msg = values_of(
        'nav_msgs/msg/Odometry', {'pose.covariance': pose_cov, 'twist.covariance': twist_cov}
    )
    r = reader_for(
        'nav_msgs/msg/Odometry',
        ['pose.pose.position.x', 'pose.pose.position.y', 'twist.twist.linear.z'],
        ['x', 'y', 'vx'],
    )
    # cross-block covariance zero: the message has none
    expected = [[1e-3, 1e-4, 0.0], [1e-4, 2e-3, 0.0], [0.0, 0.0, 0.3]]
    assert np.array_equal(r.covariance(msg), np.array(expected))


def test_imu_variances_come_from_each_fields_own_block() -> None:
    imu = 'sensor_msgs/msg/Imu'
    blocks = {
        'orientation_covariance': np.diag([0.01, 0.02, 0.03]),
        'angular_velocity_covariance': np.diag([1e-4, 2e-4, 3e-4]),
        'linear_acceleration_covariance': np.diag([1.0, 2.0, 3.0]),
    }
    r = reader_for(imu, ['orientation.yaw', 'angular_velocity.z'], ['x', 'y'])
    assert np.array_equal(
        r.covariance(values_of(imu, blocks)), np.diag([0.03, 3e-4])
    )  # was singular: [[.03, .03], ...]
    # the memo of the last covariance looks at every block
    blocks['angular_velocity_covariance'] = np.diag([1e-4, 2e-4, 5e-4])
    assert np.array_equal(r.covariance(values_of(imu, blocks)), np.diag([0.03, 5e-4]))


# ----------------------------------------------------------------------------- numbers at the edges


def fixes(n: int) -> list[Any]:
    return [m for _, _, m in iter_bag(BAGS / 'maneuver', {'/fix': 1})][:n]


def write_fixes(path: Path, msgs: list[Any]) -> None:
    typ = 'geometry_msgs/msg/PoseWithCovarianceStamped'
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection('/fix', typ, typestore=TYPESTORE)
        for m in msgs:
            st = m.header.stamp
            w.write(conn, st.sec * 10**9 + st.nanosec, TYPESTORE.serialize_cdr(m, typ))


def test_absurd_covariances_rejected_under_their_own_reason_without_warnings(
    tmp_path: Path,
) -> None:
    msgs = fixes(120)
    for i, var in ((40, 1e300), (41, 1e300), (80, 1e-300), (81, 1e-300), (82, 1e-300)):
        c = np.array(msgs[i].pose.covariance, dtype=float)
        c[0] = c[7] = var
        msgs[i].pose.covariance = c
    write_fixes(tmp_path / 'bag', msgs)
    cfg = load_config(CONFIG / 'maneuver.yaml')
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        r = replay(tmp_path / 'bag', cfg)
    assert r.rejected['fix'] == {'absurd_covariance': 5}
    assert r.processed == 115 and np.isfinite(r.covariances).all()


def test_configured_absurd_variances_are_refused_at_start_up() -> None:
    for var in (1e300, 1e-300):
        flat = changed('damper.yaml', measurement__position__variances=[var])
        with pytest.raises(ConfigError, match=r'measurement\.position\.variances: .*outside'):
            Estimator(parse_config(flat))


def test_bank_steps_at_tiny_and_huge_covariances_leak_no_warning() -> None:
    """The steady-state memo whose token leaked warnings is gone (the compiled step replaced it); the step
    itself, at covariances of 1e-300 and 1e300, either works or refuses the measurement, silently."""
    for scale in (1e-300, 1e300):
        bank = Estimator(load_config(CONFIG / 'maneuver.yaml')).bank
        bank.P = np.broadcast_to(np.diag([1.0, 2.0, 3.0, 4.0]) * scale, (3, 4, 4)).copy()
        idx = bank.measurement_indices(('x', 'y'))
        with warnings.catch_warnings():
            warnings.simplefilter('error')
            for k in range(1, 4):
                try:
                    bank.step(k * 10**8, idx, np.array([1.0, 2.0]), np.eye(2) * scale)
                except ValueError:
                    pass  # refused as numerical: counted by the estimator, never a warning


def test_a_model_that_cannot_observe_a_fused_state_is_warned_about() -> None:
    """two_sensors without its position fixes: the constant-position model 'stopped' sees only velocities."""
    flat = changed('two_sensors.yaml', measurements=['wheel'])
    for key in [k for k in flat if k.startswith('measurement.gps.')]:
        del flat[key]
    (text,) = Estimator(parse_config(flat)).warnings
    assert 'model stopped cannot observe x, y' in text and 'mode imm' in text
    # the moving model integrates the measured velocity: not warned about; imm mixes: no warning
    assert (
        Estimator(
            parse_config(dict(flat, mode='imm', transition_matrix=[0.9, 0.1, 0.1, 0.9]))
        ).warnings
        == []
    )
    for path in sorted(CONFIG.glob('*.yaml')):
        assert Estimator(load_config(path)).warnings == [], path


def test_observability_is_judged_on_the_rows_the_bank_uses() -> None:
    """ugv in floored and static mode: x and y are measured through ``x + antenna_x_gnss`` (the lever
    arm's derived quantity, whose gradient brings in yaw), v through ``v + wheel_slip``: no warning,
    although no row is the bare name of x, y or v."""
    for mode, floor in (('floored', 0.05), ('static', None)):
        cfg = parse_config(changed('ugv.yaml', mode=mode, min_probability=floor))
        assert any(' + antenna_x_' in s for m in cfg.measurements for s in m.states)
        assert Estimator(cfg).warnings == [], mode


def _velocity_only(second: dict[str, Any]) -> dict[str, Any]:
    """A unicycle 'a' beside model 'b', measured only in the unicycle's derived vx = v cos yaw."""
    return {
        'state': ['x', 'y', 'vx'],
        'mode': 'floored',
        'models': ['a', 'b'],
        'model.a.kind': 'unicycle',
        'model.a.q': [0.5, 0.05],
        **{f'model.b.{k}': v for k, v in second.items()},
        'measurements': ['vel'],
        'measurement.vel.topic': '/vel',
        'measurement.vel.type': 'geometry_msgs/msg/PointStamped',
        'measurement.vel.fields': ['point.x'],
        'measurement.vel.states': ['vx'],
        'measurement.vel.noise': 'variances',
        'measurement.vel.variances': [0.01],
    }


def test_a_derived_row_reaches_the_member_and_not_a_model_without_it() -> None:
    """vx reaches the unicycle's v and yaw and, through its motion, x and y: no warning for it; a
    constant-position model has no vx (it predicts 0), so nothing reaches its x and y: warned."""
    flat = _velocity_only({'kind': 'constant_position', 'axes': ['x', 'y'], 'q': 0.1})
    (text,) = Estimator(parse_config(flat)).warnings
    assert text.startswith('model b cannot observe x, y from any configured measurement'), text
    # b a second unicycle with its own initial state: reached as well
    flat = _velocity_only({'kind': 'unicycle', 'q': [0.5, 0.05],
                           'initial_state': [0.0, 0.0, 1.0, 2.0, 0.0]})  # fmt: skip
    assert Estimator(parse_config(flat)).warnings == []


def test_observability_uses_the_initial_state() -> None:
    """H of a derived row (vx = v cos yaw, ∇ = (0, 0, −v sin yaw, cos yaw, 0)) is taken at each model's
    initial_state: model a starts at 0, model b at yaw 1, v 2."""
    from mm_estimator.estimator.checks import measurement_matrix

    flat = _velocity_only({'kind': 'unicycle', 'q': [0.5, 0.05],
                           'initial_state': [0.0, 0.0, 1.0, 2.0, 0.0]})  # fmt: skip
    cfg = parse_config(flat)
    a, b = cfg.models
    np.testing.assert_allclose(measurement_matrix(cfg, a), [[0, 0, 0, 1, 0]], atol=1e-15)
    np.testing.assert_allclose(
        measurement_matrix(cfg, b), [[0, 0, -2 * np.sin(1.0), np.cos(1.0), 0]], atol=1e-15
    )


# ----------------------------------------------------------------------------- outputs never destroy anything

MANEUVER = ['--params', str(CONFIG / 'maneuver.yaml'), '--quiet']


def replay_cli(*args: str | Path) -> int:
    return cli_main(['replay', *map(str, args), *MANEUVER])


def small_bag(path: Path, n: int = 100) -> Path:
    write_fixes(path, fixes(n))
    return path


def test_overwrite_replaces_only_a_bag_replay_wrote(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = small_bag(tmp_path / 'in')
    mine = tmp_path / 'mydata'
    mine.mkdir()
    (mine / 'precious.txt').write_text('keep\n')
    assert replay_cli(bag, '--output', mine, '--overwrite') == 2
    assert 'did not write' in one_line_error(capsys)
    assert (mine / 'precious.txt').read_text() == 'keep\n'
    # a bag replay wrote is replaced; one with a file added to it is not
    out = tmp_path / 'out'
    assert replay_cli(bag, '--output', out) == 0
    assert replay_cli(bag, '--output', out) == 2
    assert 'pass --overwrite' in one_line_error(capsys)
    assert replay_cli(bag, '--output', out, '--overwrite') == 0
    topics = [t for t, _, _ in iter_bag(out)]
    assert len(topics) - topics.count('/tf') == 4 * 100 and topics.count('/tf') == 100
    assert sorted(p.name for p in tmp_path.iterdir()) == ['in', 'mydata', 'out']
    (out / 'notes.txt').write_text('mine\n')
    assert replay_cli(bag, '--output', out, '--overwrite') == 2
    assert (out / 'notes.txt').exists()
    # a recording (its topics are not the output topics) is never replaced
    other = tmp_path / 'recording'
    shutil.copytree(BAGS / 'maneuver', other)
    assert replay_cli(bag, '--output', other, '--overwrite') == 2
    assert sum(1 for _ in iter_bag(other, {'/fix': 1})) == 1200
    # an output bag of a version without the marker: only output topics, only its own files
    (out / 'notes.txt').unlink()
    (out / MARKER).unlink()
    assert replay_cli(bag, '--output', out, '--overwrite') == 0
    assert (out / MARKER).exists()
    capsys.readouterr()


@pytest.mark.parametrize('where', ['same', 'inside', 'holding'])
def test_output_equal_to_inside_or_holding_the_input_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str
) -> None:
    bag = small_bag(tmp_path / 'data' / 'inbag')
    before = sorted((p.name, p.stat().st_size) for p in bag.iterdir())
    out = {'same': bag, 'inside': bag / 'sub', 'holding': tmp_path / 'data'}[where]
    assert replay_cli(bag, '--output', out, '--overwrite') == 2
    assert 'would overwrite' in one_line_error(capsys)
    assert sorted((p.name, p.stat().st_size) for p in bag.iterdir()) == before


@pytest.mark.parametrize(
    ('command', 'option'),
    [
        ('replay', '--output'),
        ('replay', '--summary'),
        ('validate', '--json'),
        ('validate', '--report'),
        ('fit', '--output'),
        ('fit', '--summary'),
    ],
)
def test_path_problems_are_found_before_the_bag_is_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, option: str
) -> None:
    """The bag does not exist: a path problem is reported first (exit 2, one line)."""
    (tmp_path / 'afile').write_text('x')
    params = CONFIG / ('damper.yaml' if command == 'fit' else 'maneuver.yaml')
    extra = ['--estimate', 'c'] if command == 'fit' else []
    base = [command, str(tmp_path / 'missing_bag'), '--params', str(params), *extra]
    bad = [str(tmp_path / 'afile' / 'x'), str(params)]  # under a file; the parameters file itself
    if option == '--summary' or (command, option) == ('fit', '--output'):
        bad.append(str(tmp_path / 'no_dir' / 'x.json'))  # a file in a missing directory
    # (directories are made for replay --output, validate --json and --report)
    for path in bad:
        assert cli_main([*base, option, path]) == 2, path
        assert f'mm-estimator {command}: {option} {path}' in one_line_error(capsys)
    # and then the missing bag: exit 3
    assert cli_main(base) == 3


def test_summary_of_an_empty_bag_is_strict_json(tmp_path: Path) -> None:
    bag = tmp_path / 'empty'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        w.add_connection(
            '/fix', 'geometry_msgs/msg/PoseWithCovarianceStamped', typestore=TYPESTORE
        )
    summary = tmp_path / 's.json'
    assert replay_cli(bag, '--summary', summary) == 0
    s = json.loads(summary.read_text(), parse_constant=lambda c: pytest.fail(f'{c} in JSON'))
    assert s['final_probabilities'] == [None, None, None] and s['mean_nis'] == [None, None, None]
    assert s['final_state'] is None and s['final_odometry_pose'] is None


def test_summary_holds_the_final_state_covariance_and_odometry_pose(tmp_path: Path) -> None:
    bag, out, summary = small_bag(tmp_path / 'in'), tmp_path / 'out', tmp_path / 's.json'
    assert replay_cli(bag, '--output', out, '--summary', summary) == 0
    s = json.loads(summary.read_text())
    odom = [m for topic, _, m in iter_bag(out) if topic == '/mm_estimator/odometry'][-1]
    state = [m for topic, _, m in iter_bag(out) if topic == '/mm_estimator/state'][-1]
    cov = [m for topic, _, m in iter_bag(out) if topic == '/mm_estimator/covariance'][-1]
    assert list(s['final_state']) == ['x', 'y', 'vx', 'vy']
    assert list(s['final_state'].values()) == list(state.data)
    assert list(s['final_covariance_diagonal'].values()) == list(np.diag(cov.data.reshape(4, 4)))
    p, q = odom.pose.pose.position, odom.pose.pose.orientation
    assert s['final_odometry_pose'] == {
        'position': {'x': p.x, 'y': p.y, 'z': p.z},
        'orientation': {'x': q.x, 'y': q.y, 'z': q.z, 'w': q.w},
    }


# ----------------------------------------------------------------------------- signals


class Terminated(Exception):
    """What SIGTERM raises in these tests outside the commands' own handling (instead of ending pytest)."""


@pytest.fixture(autouse=True)
def sigterm_raises() -> Any:
    def handler(signum: int, frame: Any) -> None:
        raise Terminated(signum)

    old = signal.signal(signal.SIGTERM, handler)
    yield
    signal.signal(signal.SIGTERM, old)


def signal_at_write(monkeypatch: pytest.MonkeyPatch, signum: int, at: int) -> None:
    """Send ``signum`` to this process during the at-th message write of the output bag."""
    calls = [0]
    write = BagWriter.write_raw

    def write_and_signal(self: BagWriter, topic: str, t_ns: int, data: bytes) -> None:
        calls[0] += 1
        if calls[0] == at:
            os.kill(os.getpid(), signum)
        write(self, topic, t_ns, data)

    monkeypatch.setattr(BagWriter, 'write_raw', write_and_signal)


@pytest.mark.parametrize(('signum', 'status'), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_finalises_the_partial_bag_and_keeps_the_previous_one(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    signum: int,
    status: int,
) -> None:
    bag, out = small_bag(tmp_path / 'in', 200), tmp_path / 'out'
    assert replay_cli(bag, '--output', out) == 0
    previous = (out / 'out.mcap').read_bytes()
    signal_at_write(monkeypatch, signum, 4 * 50 + 2)  # in the middle of step 51's four messages
    assert (
        replay_cli(bag, '--output', out, '--overwrite', '--summary', tmp_path / 's.json') == status
    )
    err = one_line_error(capsys)
    # outputs are written a chunk at a time (replay.CHUNK measurements): the signal waits for the
    # chunk being written, here all 200 measurements
    assert signal.Signals(signum).name in err and 'after 200 measurements' in err
    assert (out / 'out.mcap').read_bytes() == previous and not (tmp_path / 's.json').exists()
    partial = tmp_path / 'out.partial' / 'out'
    assert str(partial) in err
    # the chunk being written is written whole (and its /tf, but the last stamp's, held until a later
    # stamp or the end of the bag)
    topics = [t for t, _, _ in iter_bag(partial)]
    assert len(topics) - topics.count('/tf') == 4 * 200 and topics.count('/tf') == 199
    with (partial / 'out.mcap').open('rb') as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == 4 * 200 + 199
    assert json.loads((partial / MARKER).read_text())['complete'] is False
    # the next run replaces the leftover partial and the previous bag
    monkeypatch.undo()
    assert replay_cli(bag, '--output', out, '--overwrite') == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ['in', 'out']


@pytest.mark.parametrize('command', ['validate', 'fit'])
def test_validate_and_fit_stop_on_a_signal_with_one_line(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    command: str,
) -> None:
    module = validate_module if command == 'validate' else fit_module
    name = 'process_bag' if command == 'validate' else 'Estimator'
    original = getattr(module, name)

    def signalled(*args: Any, **kwargs: Any) -> Any:
        os.kill(os.getpid(), signal.SIGTERM)
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, signalled)
    out = tmp_path / ('v.json' if command == 'validate' else 'fitted.yaml')
    args = (
        ['--json', str(out)]
        if command == 'validate'
        else ['--estimate', 'c', '--output', str(out)]
    )
    assert (
        cli_main([command, str(BAGS / 'damper'), '--params', str(CONFIG / 'damper.yaml'), *args])
        == 143
    )
    assert 'interrupted by SIGTERM' in one_line_error(capsys)
    assert list(tmp_path.iterdir()) == []


def test_a_broken_params_file_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / 'broken.yaml'
    f.write_text('mm_estimator:\n  ros__parameters:\n    state: [x, "y"\n')
    assert cli_main(['replay', str(tmp_path / 'missing'), '--params', str(f)]) == 2
    assert 'not valid YAML' in one_line_error(capsys)
