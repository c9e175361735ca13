"""The node's own parameters (``node.*``): defaults, descriptions, which may change at run time, and their check."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from mm_estimator.config.params import ConfigError

NODE_DEFAULTS: dict[str, Any] = {
    'node.sensor_timeout': 1.0,
    'node.qos.reliability': 'best_effort',
    'node.qos.depth': 10,
    'node.qos.output_depth': 10,
    'node.executor': 'events',
    'node.lifecycle': False,
    'node.diagnostics_period': 1.0,
    'node.backward_jump_reset': 1.0,
    'node.nis_window': 100,
}
"""Node-only parameters and their defaults (``parse_config`` ignores the ``node.`` prefix)."""

RELIABILITIES = ('best_effort', 'reliable')
EXECUTORS = ('events', 'single', 'multi')
SENSOR_DATA_DEPTH = 5

DESCRIPTIONS: dict[str, str] = {
    'state': 'fused state names (published state and covariance order)',
    'mode': 'model probabilities: static | floored | imm',
    'min_probability': 'floor of each model probability: 0 < p < 1/J in floored, 0 <= p < 1/J in imm, 0 in '
    'static; settable at run time',
    'transition_matrix': 'imm: J x J row-major, row i holds P(model i -> model j)',
    'models': 'names of the candidate models (J = their number)',
    'measurements': 'names of the measurement streams',
    'orientation_sources': 'names of the topics whose orientation rotates body-frame vectors',
    'output.namespace': 'namespace of the output topics',
    'output.frame_id': 'header.frame_id of the published odometry',
    'output.child_frame_id': 'child_frame_id of the published odometry (its twist frame)',
    'node.sensor_timeout': 'seconds without a message before a measurement diagnostic WARNs; settable at run time',
    'node.qos.reliability': 'subscription reliability: best_effort (SensorDataQoS) | reliable',
    'node.qos.depth': 'subscription history depth (default 10; SensorDataQoS keeps 5 unless set)',
    'node.qos.output_depth': 'history depth of the reliable output publishers (default 10)',
    'node.executor': 'executor: events (rclpy.experimental.EventsExecutor) | single | multi',
    'node.lifecycle': 'run as a managed lifecycle node (configure / activate / deactivate / cleanup)',
    'node.diagnostics_period': 'seconds between /diagnostics messages',
    'node.backward_jump_reset': 'seconds: a stamp older than the last processed one by more resets the bank; '
    'by less it is rejected as out_of_order',
    'node.nis_window': 'number of steps of the windowed mean NIS in the model diagnostics',
}
LEAF_DESCRIPTIONS: dict[str, str] = {
    'kind': 'model kind',
    'q': 'white-noise power spectral density of the model',
    'turn_rate': 'turn rate (rad/s)',
    'axes': 'position axes of the model',
    'prior': 'prior model probability',
    'initial_state': "initial mean in the model's state order",
    'initial_covariance': 'initial covariance (diagonal or row-major)',
    'initialize_from_first_measurement': 'take measured states from the first measurement',
    'states': 'state names',
    'time': 'continuous (A, Q_c) or discrete (F, Q)',
    'parameter_names': 'symbols usable in the matrix expressions',
    'parameter_values': 'their values',
    'A': 'continuous-time system matrix (row-major)',
    'Q_c': 'continuous-time process noise PSD (row-major)',
    'F': 'discrete transition matrix (row-major)',
    'Q': 'discrete process noise covariance (row-major)',
    'topic': 'topic name',
    'type': 'message type',
    'fields': 'measured message fields',
    'noise': 'measurement noise: message | variances | matrix',
    'variances': 'measurement noise variances',
    'matrix': 'measurement noise covariance (row-major)',
    'gate': 'Mahalanobis gate in sigmas (0 = off); settable at run time',
    'frame_id': 'required header.frame_id ("" = any)',
    'rotate_by': 'orientation source rotating this body-frame vector into the world frame',
    'mounting_rpy': 'roll, pitch, yaw of the sensor in the body frame',
}


def describe(name: str) -> str:
    """The human description of a parameter (its ParameterDescriptor.description)."""
    if name in DESCRIPTIONS:
        return DESCRIPTIONS[name]
    return LEAF_DESCRIPTIONS.get(name.rsplit('.', 1)[-1], 'see the README parameter table')


def is_dynamic(name: str) -> bool:
    """Parameters that may change while running: the probability floor, the gates, the sensor timeout."""
    return name in ('min_probability', 'node.sensor_timeout') or (
        name.startswith('measurement.') and name.endswith('.gate')
    )


# ----------------------------------------------------------------------------- node options


@dataclass(frozen=True)
class NodeOptions:
    """The validated ``node.*`` parameters."""

    sensor_timeout: float
    reliability: str
    depth: int | None
    output_depth: int
    executor: str
    lifecycle: bool
    diagnostics_period: float
    backward_jump_reset: float
    nis_window: int


def _number(
    flat: Mapping[str, Any], name: str, positive: bool = True, integer: bool = False
) -> float:
    value = flat.get(name, NODE_DEFAULTS[name])
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if integer:
        ok = ok and float(value).is_integer()
    if not ok or (positive and value <= 0):
        what = 'a positive integer' if integer else 'a positive number'
        raise ConfigError(f'parameter {name} must be {what}, got {value!r}')
    return value


def _choice(flat: Mapping[str, Any], name: str, choices: Sequence[str]) -> str:
    value = flat.get(name, NODE_DEFAULTS[name])
    if value not in choices:
        raise ConfigError(f'parameter {name} is {value!r}; allowed: {", ".join(choices)}')
    return value


def node_options(flat: Mapping[str, Any]) -> NodeOptions:
    """Validate the ``node.*`` parameters of a flat dict (defaults: :data:`NODE_DEFAULTS`); ConfigError."""
    known = set(NODE_DEFAULTS)
    unknown = sorted(k for k in flat if k.startswith('node.') and k not in known)
    if unknown:
        raise ConfigError(f'unknown parameters {unknown}; the node parameters are {sorted(known)}')
    lifecycle = flat.get('node.lifecycle', False)
    if not isinstance(lifecycle, bool):
        raise ConfigError(f'parameter node.lifecycle must be true or false, got {lifecycle!r}')
    return NodeOptions(
        sensor_timeout=float(_number(flat, 'node.sensor_timeout')),
        reliability=_choice(flat, 'node.qos.reliability', RELIABILITIES),
        depth=int(_number(flat, 'node.qos.depth', integer=True))
        if 'node.qos.depth' in flat
        else None,
        output_depth=int(_number(flat, 'node.qos.output_depth', integer=True)),
        executor=_choice(flat, 'node.executor', EXECUTORS),
        lifecycle=lifecycle,
        diagnostics_period=float(_number(flat, 'node.diagnostics_period')),
        backward_jump_reset=float(_number(flat, 'node.backward_jump_reset', positive=False)),
        nis_window=int(_number(flat, 'node.nis_window', integer=True)),
    )
