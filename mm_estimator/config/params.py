"""The one parameter schema: a ROS 2 parameters file, read by the node and every offline command.

A file has the form ``<node name>: ros__parameters: {...}``; nested blocks become dotted
names (``model.cv.kind``), exactly as ``--ros-args --params-file`` gives them to the node.
:func:`load_params_file` flattens a file, :func:`parse_config` validates a flat mapping
(from a file or from the node's parameters) into a typed :class:`Config`.  Every error is a
:class:`ConfigError` whose message names the parameter and says what is allowed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mm_estimator.config.rcl_reader import RclYamlError, load_rcl_yaml
from mm_estimator.core.augmented import (
    FILTERS,
    PRESETS,
    AugmentedModel,
    augmented_model,
    parameter_model,
)
from mm_estimator.core.models import MODEL_KINDS, MotionModel, build_model, uses_parameter
from mm_estimator.io.messages import MESSAGE_TYPES, ORIENTATION_TYPES, check_field

NODE_NAME = 'mm_estimator'
MODES = ('static', 'floored', 'imm')
NOISE_SOURCES = ('message', 'variances', 'matrix')


class ConfigError(ValueError):
    """A bad parameter: the message names it and says how to fix it."""


@dataclass(frozen=True)
class MeasurementConfig:
    """One measurement stream: which message fields measure which states, and with what noise."""

    name: str
    topic: str
    type: str
    fields: tuple[str, ...]
    states: tuple[str, ...]
    noise: str
    variances: tuple[float, ...]
    matrix: np.ndarray | None
    gate: float
    frame_id: str
    rotate_by: str


@dataclass(frozen=True)
class OrientationSourceConfig:
    """A topic whose latest orientation rotates body-frame vectors into the world frame."""

    name: str
    topic: str
    type: str
    mounting_rpy: tuple[float, float, float]


@dataclass(frozen=True)
class OutputConfig:
    namespace: str = '/mm_estimator'
    frame_id: str = 'odom'
    child_frame_id: str = 'base_link'


@dataclass(frozen=True)
class ValidationConfig:
    """The online whiteness monitor's window, family-wise level and portmanteau lags (None = default)."""

    window: int = 200
    level: float = 0.05
    lags: int | None = None


@dataclass(frozen=True)
class Config:
    """A validated configuration of the bank, its measurements and its outputs."""

    state: tuple[str, ...]
    mode: str
    min_probability: float
    transition_matrix: np.ndarray | None
    models: tuple[MotionModel, ...]
    priors: np.ndarray
    measurements: tuple[MeasurementConfig, ...]
    orientation_sources: tuple[OrientationSourceConfig, ...]
    output: OutputConfig
    validation: ValidationConfig = ValidationConfig()
    raw: dict[str, Any] = field(repr=False, default_factory=dict)

    @property
    def model_names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.models)


# ----------------------------------------------------------------------------- file handling


def flatten(tree: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    """Nested blocks to dotted names, as rcl's parameter file parser does."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, Mapping):
            flat.update(flatten(value, name + '.'))
        else:
            flat[name] = value
    return flat


def load_params_file(path: str | Path, node_name: str = NODE_NAME) -> dict[str, Any]:
    """Read a ROS 2 parameters file and return the node's parameters as a flat dict."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f'parameters file {path} does not exist')
    try:
        doc = load_rcl_yaml(path.read_text())  # typed as rcl types it (1e-9 is a double)
    except yaml.YAMLError as exc:
        where = ' '.join(str(exc).split())  # one line
        raise ConfigError(f'parameters file {path} is not valid YAML: {where}') from exc
    except RclYamlError as exc:
        raise ConfigError(f'parameters file {path}: {exc}') from exc
    if not isinstance(doc, Mapping):
        raise ConfigError(f'parameters file {path}: expected "{node_name}: ros__parameters: ..."')
    for key in (node_name, '/' + node_name, '/**'):
        block = doc.get(key)
        if isinstance(block, Mapping) and isinstance(block.get('ros__parameters'), Mapping):
            return flatten(block['ros__parameters'])
    raise ConfigError(
        f'parameters file {path} has no "{node_name}: ros__parameters:" block '
        f'(top-level keys: {sorted(map(str, doc))})'
    )


def load_config(path: str | Path, node_name: str = NODE_NAME) -> Config:
    """Read and validate a parameters file."""
    return parse_config(load_params_file(path, node_name))


class _Quoted(str):
    """A string written double-quoted: rcl's YAML 1.1 parser reads a plain y or n as a boolean."""


class QuotingDumper(yaml.SafeDumper):
    pass


QuotingDumper.add_representer(
    _Quoted, lambda d, v: d.represent_scalar('tag:yaml.org,2002:str', str(v), style='"')
)


def quoted(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, Mapping):
        return {k: quoted(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [quoted(v) for v in value]
    return _Quoted(value) if isinstance(value, str) else value


def write_params_file(
    path: str | Path, flat: Mapping[str, Any], node_name: str = NODE_NAME
) -> None:
    """Write a flat parameter dict as a ROS 2 parameters file (nested blocks) that rcl and this module
    read back unchanged: every string value double-quoted."""
    tree: dict[str, Any] = {}
    for name, value in flat.items():
        node = tree
        *parents, leaf = name.split('.')
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    Path(path).write_text(
        yaml.dump(
            quoted({node_name: {'ros__parameters': tree}}),
            Dumper=QuotingDumper,
            sort_keys=False,
            default_flow_style=None,
            width=10**6,
        )
    )


# ----------------------------------------------------------------------------- typed readers


class _Reader:
    """Typed access to a flat parameter dict; remembers which names were used."""

    def __init__(self, flat: Mapping[str, Any]):
        self.flat = dict(flat)
        self.used: set[str] = set()

    def _get(self, name: str, default: Any) -> Any:
        self.used.add(name)
        if name in self.flat:
            return self.flat[name]
        if default is _REQUIRED:
            raise ConfigError(f'parameter {name} is required')
        return default

    def str(self, name: str, default: Any = None, choices: tuple[str, ...] | None = None) -> str:
        value = self._get(name, _REQUIRED if default is None else default)
        if not isinstance(value, str):
            raise ConfigError(f'parameter {name} must be a string, got {value!r}')
        if choices is not None and value not in choices:
            raise ConfigError(f'parameter {name} is {value!r}; allowed: {", ".join(choices)}')
        return value

    def float(self, name: str, default: Any = None) -> float:
        value = self._get(name, _REQUIRED if default is None else default)
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not math.isfinite(value)
        ):
            raise ConfigError(f'parameter {name} must be a finite number, got {value!r}')
        return float(value)

    def bool(self, name: str, default: bool) -> bool:
        value = self._get(name, default)
        if not isinstance(value, bool):
            raise ConfigError(f'parameter {name} must be true or false, got {value!r}')
        return value

    def strings(self, name: str, default: Any = None) -> tuple[str, ...]:
        value = self._get(name, _REQUIRED if default is None else default)
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f'parameter {name} must be a list of strings, got {value!r}')
        if len(set(value)) != len(value):
            raise ConfigError(f'parameter {name} has duplicate entries: {list(value)}')
        return tuple(value)

    def floats(self, name: str, default: Any = None) -> tuple[float, ...]:
        value = self._get(name, _REQUIRED if default is None else default)
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        ):
            raise ConfigError(f'parameter {name} must be a list of numbers, got {value!r}')
        if not all(math.isfinite(v) for v in value):
            raise ConfigError(f'parameter {name} must hold finite numbers, got {list(value)}')
        return tuple(float(v) for v in value)

    def entries(self, name: str) -> Any:
        """A number list or an expression (string) list, for matrices of linear models."""
        value = self._get(name, _REQUIRED)
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, (int, float, str)) and not isinstance(v, bool) for v in value
        ):
            raise ConfigError(
                f'parameter {name} must be a list of numbers or expressions, got {value!r}'
            )
        return list(value)

    def has(self, name: str) -> bool:
        return name in self.flat


_REQUIRED = object()


def symmetric_psd(name: str, matrix: np.ndarray, definite: bool = False) -> np.ndarray:
    """Check that ``matrix`` is symmetric positive (semi)definite; return it symmetrised."""
    if not np.allclose(matrix, matrix.T, rtol=1e-9, atol=1e-12):
        raise ConfigError(f'parameter {name} must be a symmetric matrix, got {matrix.tolist()}')
    eig = np.linalg.eigvalsh(matrix)
    tol = 1e-12 * max(1.0, float(np.abs(eig).max(initial=0.0)))
    if eig.min(initial=0.0) < -tol or (definite and eig.min(initial=1.0) <= 0.0):
        kind = 'positive definite' if definite else 'positive semidefinite'
        raise ConfigError(f'parameter {name} must be {kind}; its eigenvalues are {eig.tolist()}')
    return 0.5 * (matrix + matrix.T)


def square(name: str, values: tuple[float, ...], n: int, diagonal_ok: bool = True) -> np.ndarray:
    """n values (a diagonal, when allowed) or n*n values (row-major) to an n-by-n matrix."""
    if diagonal_ok and len(values) == n:
        return np.diag(np.asarray(values, dtype=float))
    if len(values) == n * n:
        return np.asarray(values, dtype=float).reshape(n, n)
    allowed = f'{n} (a diagonal) or {n * n} (row-major)' if diagonal_ok else f'{n * n} (row-major)'
    raise ConfigError(f'parameter {name} has {len(values)} entries; expected {allowed}')


# ----------------------------------------------------------------------------- the schema


def parse_config(flat: Mapping[str, Any]) -> Config:
    """Validate a flat parameter mapping into a :class:`Config`; raise ConfigError naming the parameter."""
    r = _Reader(flat)
    state = r.strings('state')
    if not state:
        raise ConfigError('parameter state must list at least one state name, e.g. [x, y, vx, vy]')
    mode = r.str('mode', 'floored', MODES)
    names = r.strings('models')
    if not names:
        raise ConfigError('parameter models must list at least one model name')
    J = len(names)

    models = []
    priors = []
    for name in names:
        p = f'model.{name}.'
        kind = r.str(p + 'kind', choices=MODEL_KINDS)
        models.append(_model(r, p, name, kind))
        priors.append(r.float(p + 'prior', 1.0 / J))
    if mode == 'imm' and any(m.kind == 'augmented_linear' for m in models):
        raise ConfigError(
            'parameter mode imm is not supported with models of kind augmented_linear; '
            'use static or floored'
        )
    priors_arr = np.asarray(priors)
    if (priors_arr <= 0).any() or abs(priors_arr.sum() - 1.0) > 1e-6:
        raise ConfigError(
            f'parameters model.<name>.prior must be positive and sum to 1; they are '
            f'{dict(zip(names, priors))} (sum {priors_arr.sum():.6g})'
        )
    priors_arr = priors_arr / priors_arr.sum()

    floor = r.float('min_probability', 0.0 if mode == 'static' else 1e-3)
    if mode == 'floored' and not 0.0 < floor < 1.0 / J:
        raise ConfigError(
            f'parameter min_probability is {floor}; in mode floored it must be above 0 '
            f'and below 1/J = {1.0 / J:.6g} (J = {J} models)'
        )
    if mode == 'imm' and not 0.0 <= floor < 1.0 / J:
        raise ConfigError(
            f'parameter min_probability is {floor}; in mode imm it must be at least 0 (0 = no floor) '
            f'and below 1/J = {1.0 / J:.6g} (J = {J} models)'
        )
    if mode == 'static' and r.has('min_probability') and floor != 0.0:
        raise ConfigError(
            'parameter min_probability applies to modes floored and imm; '
            'in mode static set it to 0.0 or remove it'
        )
    transition = None
    if mode == 'imm':
        values = r.floats('transition_matrix')
        transition = square('transition_matrix', values, J, diagonal_ok=False)
        if (transition < 0).any() or not np.allclose(transition.sum(axis=1), 1.0, atol=1e-9):
            raise ConfigError(
                f'parameter transition_matrix: row i holds P(model i -> model j) and must be '
                f'non-negative and sum to 1; row sums are {transition.sum(axis=1).tolist()}'
            )
    elif r.has('transition_matrix'):
        r.used.add('transition_matrix')

    all_states = set(state)
    model_states: set[str] = set()
    for m in models:
        model_states.update(m.states)
    missing = [s for s in state if s not in model_states]
    if missing:
        raise ConfigError(
            f"parameter state names {missing}, which no model has; the models' states "
            f'are {sorted(model_states)}'
        )
    all_states |= model_states

    sources = []
    for name in r.strings('orientation_sources', ()):
        p = f'orientation_source.{name}.'
        type_ = r.str(p + 'type', choices=ORIENTATION_TYPES)
        rpy = r.floats(p + 'mounting_rpy', (0.0, 0.0, 0.0))
        if len(rpy) != 3:
            raise ConfigError(
                f'parameter {p}mounting_rpy must be [roll, pitch, yaw], got {list(rpy)}'
            )
        sources.append(OrientationSourceConfig(name, r.str(p + 'topic'), type_, tuple(rpy)))
    source_names = {s.name for s in sources}

    measurements = []
    for name in r.strings('measurements'):
        measurements.append(_measurement(r, name, all_states, source_names))
    if not measurements:
        raise ConfigError('parameter measurements must list at least one measurement name')

    output = OutputConfig(
        r.str('output.namespace', '/mm_estimator'),
        r.str('output.frame_id', 'odom'),
        r.str('output.child_frame_id', 'base_link'),
    )
    if not output.namespace.startswith('/'):
        raise ConfigError(
            f'parameter output.namespace must start with "/", got {output.namespace!r}'
        )

    validation = _validation(r)
    unknown = sorted(k for k in flat if k not in r.used and not _is_ros_builtin(k))
    if unknown:
        raise ConfigError(
            f'unknown parameters {unknown}; check their spelling against the README table '
            f'(a model or measurement block must be named in models / measurements)'
        )
    return Config(
        state,
        mode,
        floor,
        transition,
        tuple(models),
        priors_arr,
        tuple(measurements),
        tuple(sources),
        output,
        validation,
        dict(flat),
    )


def _is_ros_builtin(name: str) -> bool:
    """Names parse_config leaves to others: rclpy's own and the node's (``node.*``, checked by node_options)."""
    return name in ('use_sim_time', 'start_type_description_service') or name.startswith(
        ('qos_overrides.', 'node.')
    )


MIN_WINDOW = 20


def _validation(r: _Reader) -> ValidationConfig:
    window = r.float('validation.window', 200)
    if not window.is_integer() or window < MIN_WINDOW:
        raise ConfigError(
            f'parameter validation.window must be an integer >= {MIN_WINDOW}, got {r.flat["validation.window"]!r}'
        )
    level = r.float('validation.level', 0.05)
    if not 0.0 < level < 1.0:
        raise ConfigError(f'parameter validation.level must be in (0, 1), got {level!r}')
    lags = r.float('validation.lags', 0)
    if not lags.is_integer() or not (lags == 0 or 1 <= lags < window):
        raise ConfigError(
            f'parameter validation.lags must be 0 (default) or an integer in [1, window), got {lags!r}'
        )
    return ValidationConfig(int(window), level, int(lags) or None)


def _model(r: _Reader, p: str, name: str, kind: str) -> MotionModel:
    spec: dict[str, Any] = {}
    if kind in ('linear', 'augmented_linear'):
        spec['states'] = r.strings(p + 'states')
        spec['time'] = r.str(p + 'time', 'continuous', ('continuous', 'discrete'))
        spec['parameter_names'] = r.strings(p + 'parameter_names', ())
        spec['parameter_values'] = r.floats(p + 'parameter_values', ())
        keys = ('A', 'Q_c') if spec['time'] == 'continuous' else ('F', 'Q')
        for key in keys:
            spec[key] = r.entries(p + key)
        for other in {'A', 'Q_c', 'F', 'Q'} - set(keys):
            if r.has(p + other):
                raise ConfigError(
                    f'parameter {p}{other} does not apply to time: {spec["time"]} '
                    f'(use {" and ".join(p + k for k in keys)})'
                )
    else:
        default_axes = ('x', 'y') if kind == 'coordinated_turn' else ('x',)
        spec['axes'] = r.strings(p + 'axes', default_axes)
        spec['q'] = r.float(p + 'q')
        if kind == 'coordinated_turn':
            spec['turn_rate'] = r.float(p + 'turn_rate')
    try:
        model = build_model(name, 'linear' if kind == 'augmented_linear' else kind, spec)
    except ValueError as exc:
        raise ConfigError(f'model {name} ({p}*): {exc}') from exc
    n = model.dim
    x0 = r.floats(p + 'initial_state', (0.0,) * n)
    if len(x0) != n:
        raise ConfigError(
            f'parameter {p}initial_state has {len(x0)} entries; model {name} has {n} states '
            f'{list(model.states)}'
        )
    P0 = symmetric_psd(
        p + 'initial_covariance',
        square(p + 'initial_covariance', r.floats(p + 'initial_covariance', (100.0,) * n), n),
        definite=True,
    )
    from_first = r.bool(p + 'initialize_from_first_measurement', False)
    model = model.with_initial(np.asarray(x0), P0, from_first)
    if kind == 'augmented_linear':
        model, used = parse_augmented(r.flat, p, model)
        r.used |= used
    return model


def _measurement(
    r: _Reader, name: str, all_states: set[str], sources: set[str]
) -> MeasurementConfig:
    p = f'measurement.{name}.'
    topic = r.str(p + 'topic')
    if not topic.startswith('/'):
        raise ConfigError(
            f'parameter {p}topic must be an absolute topic name (start with "/"), got {topic!r}'
        )
    type_ = r.str(p + 'type', choices=tuple(MESSAGE_TYPES))
    fields = r.strings(p + 'fields')
    states = r.strings(p + 'states')
    if not fields or len(fields) != len(states):
        raise ConfigError(
            f'parameters {p}fields and {p}states must be non-empty and of equal length; '
            f'got {len(fields)} fields and {len(states)} states'
        )
    for f in fields:
        try:
            check_field(type_, f)
        except ValueError as exc:
            raise ConfigError(f'parameter {p}fields: {exc}') from exc
    unknown = [s for s in states if s not in all_states]
    if unknown:
        raise ConfigError(
            f'parameter {p}states names unknown states {unknown}; known: {sorted(all_states)}'
        )
    noise = r.str(p + 'noise', 'message', NOISE_SOURCES)
    rotate_by = r.str(p + 'rotate_by', '')
    if rotate_by and rotate_by not in sources:
        raise ConfigError(
            f'parameter {p}rotate_by is {rotate_by!r}, which is not in orientation_sources '
            f'{sorted(sources)}'
        )
    if rotate_by:
        groups = {f.rsplit('.', 1)[0] for f in fields}
        if len(groups) != 1 or not all(f.rsplit('.', 1)[1] in 'xyz' for f in fields):
            raise ConfigError(
                f'parameter {p}fields: rotate_by rotates one vector; the fields must be the '
                f'x/y/z components of one vector (e.g. twist.twist.linear.x), got {list(fields)}'
            )
    m_noise = 3 if rotate_by else len(fields)
    variances: tuple[float, ...] = ()
    matrix = None
    if noise == 'message':
        if MESSAGE_TYPES[type_].covariance_for(fields[0]) is None:
            raise ConfigError(
                f'parameter {p}noise is message, but {type_} has no covariance for '
                f'{fields[0]}; use noise: variances or noise: matrix'
            )
        for other in ('variances', 'matrix'):
            if r.floats(p + other, ()):
                raise ConfigError(
                    f'parameter {p}{other} is set but {p}noise is message; '
                    f'set noise: {other} to use it'
                )
    elif noise == 'variances':
        variances = r.floats(p + 'variances')
        what = (
            'three (x, y, z: rotate_by rotates the whole vector)' if rotate_by else 'one per field'
        )
        if len(variances) != m_noise or min(variances) <= 0:
            raise ConfigError(
                f'parameter {p}variances must hold {what}, all positive; got {list(variances)}'
            )
    else:
        matrix = symmetric_psd(
            p + 'matrix',
            square(p + 'matrix', r.floats(p + 'matrix'), m_noise, diagonal_ok=False),
            definite=True,
        )
    gate = r.float(p + 'gate', 0.0)
    if gate < 0:
        raise ConfigError(
            f'parameter {p}gate is a Mahalanobis distance in sigmas (0 = off); got {gate}'
        )
    return MeasurementConfig(
        name,
        topic,
        type_,
        fields,
        states,
        noise,
        variances,
        matrix,
        gate,
        r.str(p + 'frame_id', ''),
        rotate_by,
    )


# ----------------------------------------------------------------------------- augmented_linear

AUGMENTED_KEYS = ('estimate', 'filter')
AUGMENTED_BLOCKS = (
    'parameter_model',
    'parameter_noise',
    'parameter_variance',
    'parameter_time_constant',
)


def augmented_keys(flat: Mapping[str, Any], prefix: str) -> set[str]:
    """The augmented_linear parameter names present under ``prefix`` (model.<name>.)."""
    return {
        k
        for k in flat
        if k in {prefix + a for a in AUGMENTED_KEYS}
        or any(k.startswith(f'{prefix}{b}.') for b in AUGMENTED_BLOCKS)
    }


def parse_augmented(
    flat: Mapping[str, Any], prefix: str, model: MotionModel
) -> tuple[AugmentedModel, set[str]]:
    """Read the augmented_linear keys of ``prefix`` = 'model.<name>.' for a linear model; ConfigError naming the key.

    Keys: estimate [names] (required), filter ukf|ekf (ukf), parameter_model.<θ> constant|random_walk|bounded
    (constant), parameter_variance.<θ> Π (θ₀², or 1 when θ₀ = 0), parameter_noise.<θ> σ² per second
    (required for random_walk and bounded), parameter_time_constant.<θ> τ in s (required for bounded).
    Returns the model and the keys used.
    """
    used = augmented_keys(flat, prefix)
    spec = model.spec or {}
    names = tuple(spec.get('parameter_names', ()))
    estimate = flat.get(prefix + 'estimate')
    if (
        not isinstance(estimate, (list, tuple))
        or not estimate
        or not all(isinstance(e, str) for e in estimate)
    ):
        raise ConfigError(
            f'parameter {prefix}estimate must list the parameters to estimate (from '
            f'{prefix}parameter_names {list(names)}), got {estimate!r}'
        )
    if len(set(estimate)) != len(estimate):
        raise ConfigError(f'parameter {prefix}estimate has duplicates: {list(estimate)}')
    keys = ('A', 'Q_c') if spec.get('time') == 'continuous' else ('F', 'Q')
    for e in estimate:
        if e not in names:
            raise ConfigError(
                f'parameter {prefix}estimate names {e!r}, which is not in {prefix}parameter_names '
                f'{list(names)}'
            )
        if not any(uses_parameter(spec[k], e) for k in keys):
            raise ConfigError(
                f'parameter {prefix}estimate names {e!r}, which does not enter '
                f'{prefix}{" or ".join(keys)}'
            )
    method = flat.get(prefix + 'filter', 'ukf')
    if method not in FILTERS:
        raise ConfigError(f'parameter {prefix}filter is {method!r}; allowed: {", ".join(FILTERS)}')
    for key in used:
        for block in AUGMENTED_BLOCKS:
            if (
                key.startswith(f'{prefix}{block}.')
                and key[len(prefix) + len(block) + 1 :] not in estimate
            ):
                raise ConfigError(
                    f'parameter {key}: {key.rsplit(".", 1)[1]!r} is not in {prefix}estimate '
                    f'{list(estimate)}'
                )
    pms = []
    for e in estimate:
        mean = float(spec['parameter_values'][names.index(e)])
        preset = flat.get(f'{prefix}parameter_model.{e}', 'constant')
        if preset not in PRESETS:
            raise ConfigError(
                f'parameter {prefix}parameter_model.{e} is {preset!r}; allowed: {", ".join(PRESETS)}'
            )
        values = {}
        for block, default in (
            ('parameter_variance', None),
            ('parameter_noise', 0.0),
            ('parameter_time_constant', math.inf),
        ):
            key = f'{prefix}{block}.{e}'
            v = flat.get(key, default)
            if v is not None and (
                isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v)
            ):
                raise ConfigError(f'parameter {key} must be a number, got {v!r}')
            values[block] = v
        if preset != 'bounded' and f'{prefix}parameter_time_constant.{e}' in flat:
            raise ConfigError(
                f'parameter {prefix}parameter_time_constant.{e} applies to parameter_model bounded '
                f'(it is {preset})'
            )
        try:
            pms.append(
                parameter_model(
                    e,
                    preset,
                    mean,
                    values['parameter_variance'],
                    values['parameter_noise'],
                    values['parameter_time_constant'],
                )
            )
        except ValueError as exc:
            key = {
                'initial variance': 'parameter_variance',
                'noise': 'parameter_noise',
                'time constant': 'parameter_time_constant',
            }
            which = next((v for k, v in key.items() if k in str(exc)), 'parameter_model')
            raise ConfigError(f'parameter {prefix}{which}.{e}: {exc}') from exc
    return augmented_model(model, estimate, pms, method), used
