"""Every class of bad parameter fails with a message that names the parameter and says what is allowed."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mm_estimator.config.params import (
    ConfigError,
    load_config,
    load_params_file,
    parse_config,
    write_params_file,
)

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / 'config').glob('*.yaml'))


@pytest.fixture
def flat():
    return load_params_file(ROOT / 'config' / 'maneuver.yaml')


@pytest.mark.parametrize('path', CONFIGS, ids=lambda p: p.name)
def test_bundled_configs_load(path):
    cfg = load_config(path)
    assert cfg.model_names and cfg.measurements
    assert abs(cfg.priors.sum() - 1.0) < 1e-12


def test_nested_blocks_become_dotted_names(flat):
    assert flat['model.cv.kind'] == 'constant_velocity'
    assert flat['measurement.fix.topic'] == '/fix'


def bad(flat, match, **changes):
    f = copy.deepcopy(flat)
    for key, value in changes.items():
        key = key.replace('__', '.')
        if value is None:
            f.pop(key, None)
        else:
            f[key] = value
    with pytest.raises(ConfigError, match=match):
        parse_config(f)


def test_priors_must_sum_to_one(flat):
    bad(flat, r'model\.<name>\.prior .* sum to 1', model__cv__prior=0.9)


def test_floor_must_be_below_one_over_j(flat):
    bad(flat, r'min_probability .* below 1/J = 0\.333', min_probability=0.34)
    bad(flat, r'min_probability .* above 0', min_probability=0.0)


def test_transition_rows_must_sum_to_one(flat):
    f = dict(flat, mode='imm')
    bad(
        f,
        r'transition_matrix: row i .* row sums',
        transition_matrix=[0.9, 0.05, 0.05, 0.1, 0.8, 0.05, 0.0, 0.0, 1.0],
    )
    bad(f, r'transition_matrix has 4 entries; expected 9', transition_matrix=[1.0, 0.0, 0.0, 1.0])
    bad(f, r'parameter transition_matrix is required', transition_matrix=None)


def test_noise_matrices_must_be_symmetric_and_psd(flat):
    f = dict(flat, **{'measurement.fix.noise': 'matrix'})
    bad(
        f,
        r'measurement\.fix\.matrix must be a symmetric',
        measurement__fix__matrix=[1.0, 0.5, 0.0, 1.0],
    )
    bad(
        f,
        r'measurement\.fix\.matrix must be positive definite',
        measurement__fix__matrix=[1.0, 2.0, 2.0, 1.0],
    )
    bad(
        flat,
        r'model\.cv\.initial_covariance must be positive definite',
        model__cv__initial_covariance=[1.0, -1.0, 1.0, 1.0],
    )
    bad(
        flat,
        r'initial_covariance has 3 entries; expected 4 \(a diagonal\) or 16',
        model__cv__initial_covariance=[1.0, 1.0, 1.0],
    )


def test_unknown_state_names(flat):
    bad(
        flat,
        r'measurement\.fix\.states names unknown states \[\'z\'\]',
        measurement__fix__states=['x', 'z'],
    )
    bad(flat, r'parameter state names \[\'yaw\'\], which no model has', state=['x', 'y', 'yaw'])


def test_unknown_message_types_and_fields(flat):
    bad(
        flat,
        r"measurement\.fix\.type is 'sensor_msgs/msg/MagneticField'; allowed: .*PoseWithCovarianceStamped",
        measurement__fix__type='sensor_msgs/msg/MagneticField',
    )
    bad(
        flat,
        r"measurement\.fix\.fields: 'pose.pose.position.w'.* has components",
        measurement__fix__fields=['pose.pose.position.x', 'pose.pose.position.w'],
    )
    bad(
        flat,
        r"measurement\.fix\.fields: 'pose.position.x' is not a field of",
        measurement__fix__fields=['pose.position.x', 'pose.pose.position.y'],
    )
    f = dict(
        flat,
        **{
            'measurement.fix.type': 'geometry_msgs/msg/PointStamped',
            'measurement.fix.fields': ['point.x', 'point.y'],
        },
    )
    bad(f, r'has no covariance .* use noise: variances', measurement__fix__noise='message')


def test_other_bad_values(flat):
    bad(flat, r'mode is \'bank\'; allowed: static, floored, imm', mode='bank')
    bad(flat, r'model\.cv\.kind is \'spline\'; allowed', model__cv__kind='spline')
    bad(flat, r'unknown parameters \[\'model\.cv\.qq\'\]', model__cv__qq=1.0)
    bad(
        flat, r'unknown parameters \[\'qos\.depth\'\]', qos__depth=5
    )  # node options live under node.
    bad(flat, r'model\.cv\.q must be a finite number', model__cv__q='high')
    bad(flat, r'measurement\.fix\.gate is a Mahalanobis distance', measurement__fix__gate=-1.0)
    bad(flat, r'parameter model\.ct_left\.turn_rate is required', model__ct_left__turn_rate=None)
    bad(flat, r'must be non-empty and of equal length', measurement__fix__states=['x'])
    bad(
        flat,
        r'rotate_by is \'imu\', which is not in orientation_sources',
        measurement__fix__rotate_by='imu',
    )


def test_linear_model_expressions_are_checked(flat):
    f = load_params_file(ROOT / 'config' / 'damper.yaml')
    name = f['models'][0]
    bad(
        f,
        rf"model {name} .*uses 'd', which is not in parameter_names",
        **{f'model__{name}__A': ['0', '1', '-k/m', '-d/m']},
    )
    bad(
        f,
        rf'model {name} .*uses Attribute',
        **{f'model__{name}__A': ['0', '1', '-k/m', 'm.__class__']},
    )
    bad(
        f,
        rf'parameter model\.{name}\.F does not apply to time: continuous',
        **{f'model__{name}__F': [1.0]},
    )


def test_missing_file_and_block(tmp_path):
    with pytest.raises(ConfigError, match='does not exist'):
        load_params_file(tmp_path / 'nope.yaml')
    p = tmp_path / 'x.yaml'
    p.write_text('other_node:\n  ros__parameters: {a: 1}\n')
    with pytest.raises(ConfigError, match=r'has no "mm_estimator: ros__parameters:" block'):
        load_params_file(p)


def test_write_params_file_round_trips(tmp_path, flat):
    out = tmp_path / 'copy.yaml'
    write_params_file(out, flat)
    assert load_params_file(out) == flat
    doc = yaml.safe_load(out.read_text())
    assert 'ros__parameters' in doc['mm_estimator']


def test_bad_file_fails_at_start_up_before_any_data(tmp_path, flat):
    """The CLI exits 2 with the parameter named; it has not read the (absent) bag."""
    f = dict(flat, min_probability=0.5)
    p = tmp_path / 'bad.yaml'
    write_params_file(p, f)
    r = subprocess.run(
        [
            sys.executable,
            '-m',
            'mm_estimator.cli.main',
            'replay',
            str(tmp_path / 'missing_bag'),
            '--params',
            str(p),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2
    assert 'min_probability' in r.stderr and 'below 1/J' in r.stderr


@pytest.mark.parametrize('path', CONFIGS, ids=lambda p: p.name)
def test_bundled_configs_have_no_yaml11_booleans(path):
    """rcl reads a plain y or n as a boolean (state: [x, y] would be a mixed list): the files quote them."""
    from mm_estimator.config.rcl_yaml import yaml11_booleans

    assert yaml11_booleans(path.read_text()) == []


def test_written_params_files_quote_strings(tmp_path, flat):
    from mm_estimator.config.rcl_yaml import yaml11_booleans

    out = tmp_path / 'w.yaml'
    write_params_file(out, flat)
    assert yaml11_booleans(out.read_text()) == [] and '"y"' in out.read_text()
