"""robot_localization (RL) ekf/ukf node parameters -> this project's parameters file (``mm-estimator import-rl``).

The converted file has one model, ``rl``, of kind ``omnidirectional`` (RL's 15-state filter), and per
sensor the measurements RL makes of it: an ``odomN`` gives ``odomN_pose`` and ``odomN_twist``, an
``imuN`` ``imuN_orientation``, ``imuN_angular_velocity`` and ``imuN_acceleration`` (RL splits them so
too), each with the fields its ``_config`` vector selects and the message's covariance.  :data:`TABLE`
is the table of RL keys and their names here (the README's "Coming from robot_localization").  A key
that cannot be mapped is returned with why (:attr:`Conversion.unmapped`); a malformed value raises
:class:`RLFormatError` naming the key.  ``imm=True`` adds the hypothesis ``stationary`` (RL's model with
the process noise of its velocities and rates divided by :data:`STATIONARY_NOISE_DIVISOR`,
:func:`stationary_noise`: a robot standing still, the answer to RL's #260) beside RL's, in mode imm with :data:`MEAN_SOJOURN_TIMES`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mm_estimator.config.node_options import NODE_DEFAULTS
from mm_estimator.config.rcl_yaml import RclYamlError, load_rcl_yaml
from mm_estimator.core.omnidirectional import RL_DEFAULT_NOISE, STATES

SENSORS = ('odom', 'pose', 'twist', 'imu')
TYPES = {
    'odom': 'nav_msgs/msg/Odometry',
    'pose': 'geometry_msgs/msg/PoseWithCovarianceStamped',
    'twist': 'geometry_msgs/msg/TwistWithCovarianceStamped',
    'imu': 'sensor_msgs/msg/Imu',
}
_POSE = ('position.x', 'position.y', 'position.z', 'orientation.roll', 'orientation.pitch',
         'orientation.yaw')  # fmt: skip
_TWIST = ('linear.x', 'linear.y', 'linear.z', 'angular.x', 'angular.y', 'angular.z')
_IMU = ('orientation.roll', 'orientation.pitch', 'orientation.yaw', 'angular_velocity.x',
        'angular_velocity.y', 'angular_velocity.z', 'linear_acceleration.x',
        'linear_acceleration.y', 'linear_acceleration.z')  # fmt: skip
PARTS: dict[str, tuple[tuple[str, str, int, tuple[str, ...], str], ...]] = {
    # sensor -> (measurement suffix, field prefix, first state index, fields, its rejection key)
    'odom': (('pose', 'pose.pose.', 0, _POSE, 'pose_rejection_threshold'),
             ('twist', 'twist.twist.', 6, _TWIST, 'twist_rejection_threshold')),
    'pose': (('pose', 'pose.pose.', 0, _POSE, 'rejection_threshold'),),
    'twist': (('twist', 'twist.twist.', 6, _TWIST, 'rejection_threshold'),),
    'imu': (('orientation', '', 3, _IMU[:3], 'pose_rejection_threshold'),
            ('angular_velocity', '', 9, _IMU[3:6], 'twist_rejection_threshold'),
            ('acceleration', '', 12, _IMU[6:], 'linear_acceleration_rejection_threshold')),
}  # fmt: skip
STATIONARY_NOISE_DIVISOR = 1e4
MEAN_SOJOURN_TIMES = (10.0, 5.0)
"""--imm: seconds in RL's model and in ``stationary`` before leaving it."""

TABLE: tuple[tuple[str, str, str], ...] = (
    ('`odomN`, `poseN`, `twistN`, `imuN`', '`measurement.<sensor>_<part>.topic`',
     'absolute (a relative name gets a leading `/`, as in the root namespace)'),
    ('`…_config`', '`measurement.*.fields`, `.states`',
     'the true entries; velocities/rates/accelerations are the body states directly'),
    ('`…_pose_rejection_threshold`, `…_twist_rejection_threshold`, '
     '`…_linear_acceleration_rejection_threshold`, `poseN/twistN_rejection_threshold`',
     '`measurement.*.gate`', 'same test: reject when the Mahalanobis distance exceeds it'),
    ('`…_queue_size`', '`node.qos.depth`', 'one depth for every subscription: the largest'),
    ('`imuN_remove_gravitational_acceleration`',
     '`measurement.imuN_acceleration.remove_gravitational_acceleration`',
     "with the message's orientation (one without is rejected)"),
    ('`process_noise_covariance`', '`model.rl.process_noise`', 'Q = it · dt (`noise_form: rl`)'),
    ('`initial_estimate_covariance`', '`model.rl.initial_covariance`', ''),
    ('`initial_state`', '`model.rl.initial_state`', ''),
    ('`two_d_mode`', '`two_d_mode`', "RL's forceTwoD"),
    ('`sensor_timeout`', '`node.sensor_timeout`',
     'differs: RL predicts ahead after it; here it is when a topic\'s diagnostic WARNs'),
    ('`world_frame` (default `odom_frame`), `base_link_frame`',
     '`output.frame_id`, `output.child_frame_id`', '`map_frame`/`odom_frame` name the world'),
    ('`world_frame`, `odom_frame`', '`output.world_frame`, `output.odom_frame`',
     'world_frame map: the node publishes map -> odom (the global instance)'),
    ('`frequency`', '`output.rate` with `output.publish_on: rate`',
     "the outputs (and TF) at that rate, predicted to each tick, as RL's timer"),
    ('`publish_tf`', '`output.publish_tf`', ''),
    ('`transform_time_offset`', '`output.transform_time_offset`', ''),
    ('`smooth_lagged_data` + `history_length`', '`node.history_length`',
     "the larger of history_length and 1 / frequency; without smooth_lagged_data 1 / frequency, "
     "RL's queue applying what arrives within one timer period in stamp order"),
)  # fmt: skip

IGNORED = {
    'use_sim_time': 'a ROS launch setting (give it to the node), not a filter parameter',
    'clear_params': 'a ROS 1 launch setting',
    'print_diagnostics': 'the node always publishes /diagnostics',
    'debug': 'no debug file here',
    'debug_out_file': 'no debug file here',
}
UNMAPPED = {
    'transform_timeout': "RL's is how long a TF lookup blocks; here nothing blocks "
    '(output.transform_max_age, default 0.5 s, bounds how far the bracketing transforms may be)',
    'filter_type': 'an EKF member answers (a UKF file gets the EKF of the same model)',
    'alpha': 'a UKF parameter; the member is an EKF',
    'kappa': 'a UKF parameter; the member is an EKF',
    'beta': 'a UKF parameter; the member is an EKF',
    'use_dynamic_process_noise_covariance': 'not mapped: --imm adds a stationary hypothesis, the '
    "bank's answer to a covariance that grows while standing still (RL #260)",
    'use_control': 'control input (cmd_vel) is not modelled',
    'stamped_control': 'control input is not modelled',
    'control_timeout': 'control input is not modelled',
    'control_config': 'control input is not modelled',
    'acceleration_limits': 'control input is not modelled',
    'deceleration_limits': 'control input is not modelled',
    'acceleration_gains': 'control input is not modelled',
    'deceleration_gains': 'control input is not modelled',
    'permit_corrected_publication': 'every processed measurement is published once',
    'publish_acceleration': 'the fused state holds ax, ay, az; no separate topic',
    'reset_on_time_jump': 'node.backward_jump_reset resets on a backward jump by default',
    'predict_to_current_time': 'outputs are at measurement stamps',
    'dynamic_process_noise_covariance': 'see use_dynamic_process_noise_covariance',
    'gravitational_acceleration': "fixed at 9.80665 m/s² (RL's default)",
}
_SENSOR_KEY = re.compile(r'^(odom|pose|twist|imu)(\d+)(?:_(.*))?$')


RL_FREQUENCY = 30.0
"""RL's default ``frequency`` (Hz)."""


def lag_window(smooth: Any, history: Any, frequency: float, unmapped: dict[str, str]) -> float:
    """``node.history_length`` of a converted file: how late (in stamp) a measurement may come and still
    be applied in stamp order, as RL applies it.

    RL queues the measurements it receives and, at each tick of its ``frequency`` timer, applies the
    queued ones sorted by stamp: a measurement that arrives after others stamped later, but within the
    same timer period, is applied in its place.  With ``smooth_lagged_data: true`` RL also rolls its
    filter back ``history_length`` seconds for one that comes later still.  The node's roll-back
    (``node.history_length``) applies every measurement in stamp order up to its length, so that it gives
    what replay gives (stamp order): ``history_length`` with ``smooth_lagged_data``, else one timer
    period, 1 / ``frequency`` (RL's 30 Hz when not given).  Later ones: out_of_order here; RL (without
    smoothing) corrects with them at its current time."""
    if smooth is not None and _flag('smooth_lagged_data', smooth):
        hist = 0.0 if history is None else _number('history_length', history)
        if hist < 0:
            raise RLFormatError(f'history_length must be 0 or more seconds, got {history!r}')
        return max(hist, 1.0 / frequency)
    if history is not None:
        _number('history_length', history)
        unmapped['history_length'] = (
            'used only with smooth_lagged_data: true (node.history_length is one timer period, '
            '1 / frequency)'
        )
    return 1.0 / frequency


def stationary_noise(q: list[float]) -> list[float]:
    """The ``stationary`` hypothesis' process noise: RL's Q_cfg as D Q_cfg D, D = 1 but
    1/√STATIONARY_NOISE_DIVISOR on vx .. vyaw (their noise ÷ the divisor, still PSD); the accelerations keep
    RL's noise (with theirs divided too, the IMM drifts on test2.bag: an overconfident constant
    acceleration integrated into the position)."""
    d = [1.0] * 15
    for i in range(6, 12):
        d[i] = STATIONARY_NOISE_DIVISOR**-0.5
    if len(q) == 15:
        return [v * d[i] * d[i] for i, v in enumerate(q)]
    return [q[15 * a + b] * d[a] * d[b] for a in range(15) for b in range(15)]


class RLFormatError(ValueError):
    """A malformed RL parameters file: the message names the key."""


@dataclass
class Conversion:
    """The converted flat parameters and the RL keys left unmapped (key -> why)."""

    flat: dict[str, Any]
    unmapped: dict[str, str] = field(default_factory=dict)
    node: str = ''


def read_rl_file(path: Path, node: str | None = None) -> tuple[str, dict[str, Any]]:
    """(node name, its ros__parameters) of an RL parameters file; RLFormatError when malformed."""
    try:
        doc = load_rcl_yaml(Path(path).read_text())  # typed as rcl types it (1e-9 a double)
    except OSError as exc:
        raise RLFormatError(f'{path}: cannot read: {exc.strerror}') from None
    except yaml.YAMLError as exc:
        raise RLFormatError(f'{path}: not valid YAML: {" ".join(str(exc).split())}') from None
    except RclYamlError as exc:
        raise RLFormatError(f'{path}: {exc}') from None
    if not isinstance(doc, Mapping):
        raise RLFormatError(f'{path}: expected "<node>: ros__parameters: ..." at the top')
    filters = {
        str(k): v['ros__parameters']
        for k, v in doc.items()
        if isinstance(v, Mapping)
        and isinstance(v.get('ros__parameters'), Mapping)
        and any(_SENSOR_KEY.match(str(p)) for p in v['ros__parameters'])
    }
    if node is not None:
        block = doc.get(node)
        if not isinstance(block, Mapping) or not isinstance(block.get('ros__parameters'), Mapping):
            raise RLFormatError(
                f'{path}: no node {node!r} with ros__parameters; filter nodes: {sorted(filters)}'
            )
        return node, dict(block['ros__parameters'])
    if len(filters) != 1:
        raise RLFormatError(
            f'{path}: {len(filters)} filter nodes {sorted(filters)}; choose one with --node'
        )
    name, params = next(iter(filters.items()))
    return name, dict(params)


def _bools(key: str, value: Any) -> list[bool]:
    if (
        not isinstance(value, list)
        or len(value) != 15
        or not all(isinstance(v, bool) for v in value)
    ):
        raise RLFormatError(
            f'{key}: must be a list of 15 booleans (the state order {list(STATES)})'
        )
    return value


def _numbers(key: str, value: Any, sizes: tuple[int, ...] = (225,)) -> list[float]:
    if (
        not isinstance(value, list)
        or len(value) not in sizes
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    ):
        raise RLFormatError(f'{key}: must be a list of {" or ".join(map(str, sizes))} numbers')
    return [float(v) for v in value]


def _number(key: str, value: Any) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise RLFormatError(f'{key}: must be a number, got {value!r}')
    return float(value)


def _flag(key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise RLFormatError(f'{key}: must be true or false, got {value!r}')
    return value


def _string(key: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise RLFormatError(f'{key}: must be a non-empty string, got {value!r}')
    return value


def convert(params: Mapping[str, Any], imm: bool = False) -> Conversion:
    """RL's ros__parameters -> this project's flat parameters (module docstring)."""
    p = {str(k): v for k, v in params.items()}
    used: set[str] = set()
    unmapped: dict[str, str] = {}

    def take(key: str) -> Any:
        used.add(key)
        return p.get(key)

    flat: dict[str, Any] = {'state': list(STATES)}
    noise = take('process_noise_covariance')
    q = (
        _numbers('process_noise_covariance', noise, (15, 225))
        if noise is not None
        else list(RL_DEFAULT_NOISE)
    )
    init = take('initial_estimate_covariance')
    P0 = (
        _numbers('initial_estimate_covariance', init, (15, 225))
        if init is not None
        else [1e-9] * 15
    )
    x0 = take('initial_state')
    x0 = _numbers('initial_state', x0, (15,)) if x0 is not None else [0.0] * 15
    rl: dict[str, Any] = {'kind': 'omnidirectional', 'process_noise': q, 'noise_form': 'rl',
          'initial_state': x0, 'initial_covariance': P0,
          'initialize_from_first_measurement': True}  # fmt: skip
    if imm:
        flat.update({'mode': 'imm', 'min_probability': 1e-3, 'models': ['rl', 'stationary'],
                     'mean_sojourn_times': list(MEAN_SOJOURN_TIMES)})  # fmt: skip
        still = dict(rl, process_noise=stationary_noise(q))
        models: dict[str, dict[str, Any]] = {
            'rl': dict(rl, prior=0.5),
            'stationary': dict(still, prior=0.5),
        }
    else:
        flat.update({'mode': 'static', 'min_probability': 0.0, 'models': ['rl']})
        models = {'rl': rl}
    if (two_d := take('two_d_mode')) is not None:
        flat['two_d_mode'] = _flag('two_d_mode', two_d)

    names: list[str] = []
    measurements: dict[str, dict[str, Any]] = {}
    depth = 0
    sensors = sorted(
        {
            (g.group(1), int(g.group(2)))
            for k in p
            if (g := _SENSOR_KEY.match(k)) and not g.group(3)
        },
        key=lambda s: (SENSORS.index(s[0]), s[1]),
    )
    for kind, i in sensors:
        base = f'{kind}{i}'
        topic = _string(base, take(base))
        topic = topic if topic.startswith('/') else '/' + topic
        cfg_key = f'{base}_config'
        if cfg_key not in p:
            raise RLFormatError(f'{cfg_key}: missing (the 15 booleans of what {base} measures)')
        config = _bools(cfg_key, take(cfg_key))
        mode = ''
        for suffix in ('differential', 'relative'):  # RL: differential wins over relative
            key = f'{base}_{suffix}'
            if key in p and _flag(key, take(key)) and not mode:
                mode = suffix
        if (qs := take(f'{base}_queue_size')) is not None:
            depth = max(depth, int(_number(f'{base}_queue_size', qs)))
        for part, prefix, first, fields, gate_key in PARTS[kind]:
            sel = [j for j in range(len(fields)) if config[first + j]]
            if not sel:
                continue
            name = f'{base}_{part}'
            velocity = mode == 'differential' and first < 6  # the pose's body velocity
            m: dict[str, Any] = {
                'topic': topic,
                'type': TYPES[kind],
                'fields': [prefix + fields[j] for j in sel],
                'states': [STATES[first + j + (6 if velocity else 0)] for j in sel],
                'noise': 'message',
            }
            if mode and first < 6:
                m[mode] = True
            gk = f'{base}_{gate_key}'
            if (g := take(gk)) is not None:
                gate = _number(gk, g)
                if gate < 1e300:
                    m['gate'] = gate
            if part == 'acceleration':
                gk = f'{base}_remove_gravitational_acceleration'
                if (g := take(gk)) is not None and _flag(gk, g):
                    m['remove_gravitational_acceleration'] = True
            names.append(name)
            measurements[name] = m
        for key in p:
            if key.startswith(base + '_') and key not in used:
                used.add(key)
                unmapped[key] = 'no counterpart here'
    if not names:
        raise RLFormatError('odom0/pose0/twist0/imu0: the file configures no sensor')
    flat['measurements'] = names
    for name, m in measurements.items():
        for k, v in m.items():
            flat[f'measurement.{name}.{k}'] = v
    for name, spec in models.items():
        for k, v in spec.items():
            flat[f'model.{name}.{k}'] = v

    frames = {k: take(k) for k in ('map_frame', 'odom_frame', 'base_link_frame', 'world_frame')}
    for k, v in frames.items():
        if v is not None:
            _string(k, v)
    flat['output.frame_id'] = frames['world_frame'] or frames['odom_frame'] or 'odom'
    flat['output.child_frame_id'] = frames['base_link_frame'] or 'base_link'
    flat['output.world_frame'] = flat['output.frame_id']
    flat['output.odom_frame'] = frames['odom_frame'] or 'odom'
    rate = RL_FREQUENCY
    if (hz := take('frequency')) is not None:
        rate = _number('frequency', hz)
        if not rate > 0:
            raise RLFormatError(f'frequency must be a positive number of Hz, got {hz!r}')
        flat['output.rate'], flat['output.publish_on'] = rate, 'rate'
    if (tf := take('publish_tf')) is not None:
        flat['output.publish_tf'] = _flag('publish_tf', tf)
    if (off := take('transform_time_offset')) is not None:
        flat['output.transform_time_offset'] = _number('transform_time_offset', off)
    if (t := take('sensor_timeout')) is not None:
        flat['node.sensor_timeout'] = _number('sensor_timeout', t)
    if depth:
        flat['node.qos.depth'] = depth
    lag = lag_window(take('smooth_lagged_data'), take('history_length'), rate, unmapped)
    flat['node.history_length'] = lag
    if lag > NODE_DEFAULTS['node.backward_jump_reset']:  # a longer history must not reset the bank
        flat['node.backward_jump_reset'] = lag
    for key in p:
        if key in used:
            continue
        if key in IGNORED:
            unmapped[key] = IGNORED[key]
        else:
            unmapped[key] = UNMAPPED.get(key, 'not a robot_localization key this converter knows')
    return Conversion(flat, unmapped)
