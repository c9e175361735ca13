"""The one parameter schema: a ROS 2 parameters file, read by the node and every offline command.

A file has the form ``<node name>: ros__parameters: {...}``; nested blocks become dotted
names (``model.cv.kind``), exactly as ``--ros-args --params-file`` gives them to the node.
:func:`load_params_file` flattens a file, :func:`parse_config` validates a flat mapping
(from a file or from the node's parameters) into a typed :class:`Config`.  Every error is a
:class:`ConfigError` whose message names the parameter and says what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mm_estimator.config import extensions
from mm_estimator.config.rcl_reader import RclYamlError, load_rcl_yaml
from mm_estimator.config.schema import (
    BANK,
    MEASUREMENT,
    MODEL,
    MODEL_KINDS,
    NODE,
    NODE_NAME,
    ORIENTATION_SOURCE,
    OUTPUT,
    REQUIRED,
    ROS_BUILTINS,
    VALIDATION,
    Block,
    ConfigError,
    wildcard,
)
from mm_estimator.core.augmented_linear import AugmentedModel, augmented_model, parameter_model
from mm_estimator.core.models import MotionModel, uses_parameter
from mm_estimator.core.nonlinear import (
    NonlinearModel,
    is_plain,
    lever_arm_quantities,
    parse_combination,
)
from mm_estimator.core.omnidirectional import TWO_D_STATES
from mm_estimator.core.switching import generator_from_sojourn_times, generator_problem
from mm_estimator.io.message_types import (
    READER_PARAMETERS,
    message_type,
    reader_of,
    types_reading,
)

__all__ = [
    'NODE_NAME',
    'Config',
    'ConfigError',
    'MeasurementConfig',
    'OrientationSourceConfig',
    'OutputConfig',
    'ValidationConfig',
    'load_config',
    'load_params_file',
    'parse_config',
    'write_params_file',
]

_DECLARED: Any = object()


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
    datum: tuple[float, ...] = ()
    """NavSatFix: [lat, lon, alt] of the local frame's origin; () = the first good fix."""
    lever_arm: tuple[float, ...] = (0.0, 0.0, 0.0)
    yaw_offset: float = 0.0
    noise_scale: tuple[float, ...] = ()
    """Per model (configured order): s_j, model j takes s_j R (``model.<m>.measurement_noise_scale.<name>``);
    () = every model 1."""
    adaptive: bool = False
    """``noise: adaptive``: R by covariance matching about the reported R (``noise`` is then its source)."""
    adaptive_window: int = 20
    adaptive_bound: float = 100.0
    remove_gravity: bool = False
    """Imu linear_acceleration: gravity subtracted with the message's orientation (robot_localization's way)."""
    differential: bool = False
    """robot_localization's differential mode: consecutive poses -> a body-velocity measurement."""
    relative: bool = False
    """robot_localization's relative mode: the first pose subtracted."""
    mounting_rpy: tuple[float, ...] = (0.0, 0.0, 0.0)
    """Imu: the sensor's static mounting rotation (body -> sensor)."""


@dataclass(frozen=True)
class OrientationSourceConfig:
    """A topic whose orientations rotate body-frame vectors into the world frame."""

    name: str
    topic: str
    type: str
    mounting_rpy: tuple[float, float, float]
    max_age: float = 0.0
    """Seconds; 0 = no limit."""
    frame_id: str = ''
    """The sensor frame (its mounting from /tf_static when mounting_rpy is not set); '' = none."""


@dataclass(frozen=True)
class OutputConfig:
    namespace: str = '/mm_estimator'
    frame_id: str = 'odom'
    child_frame_id: str = 'base_link'
    odometry_topic: str = ''
    publish_tf: bool = True
    world_frame: str = ''
    odom_frame: str = 'odom'
    transform_time_offset: float = 0.0
    transform_max_age: float = 0.5
    rate: float = 30.0
    publish_on: str = 'measurement'
    set_pose_topic: str = 'set_pose'

    @property
    def tf_world(self) -> str:
        """The TF parent: world_frame, or frame_id when it is ''."""
        return self.world_frame or self.frame_id

    @property
    def tf_frames(self) -> tuple[str, str]:
        """(parent, child) of the published TF: world -> child_frame_id when the world frame is the
        odom frame, world -> odom_frame otherwise (map -> odom)."""
        world = self.tf_world
        return (world, self.child_frame_id if world == self.odom_frame else self.odom_frame)

    @property
    def on_measurement(self) -> bool:
        return self.publish_on in ('measurement', 'both')

    @property
    def on_rate(self) -> bool:
        return self.publish_on in ('rate', 'both')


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
    transition_rates: np.ndarray | None = None
    """Mode imm in time: the generator Λ (M(dt) = e^{Λ dt}); None with a per-step transition_matrix."""
    two_d_mode: bool = False
    """robot_localization's two_d_mode (:func:`mm_estimator.core.omnidirectional.force_two_d`)."""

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
    Path(path).write_text(params_text(flat, node_name))


def params_text(flat: Mapping[str, Any], node_name: str = NODE_NAME) -> str:
    """The text :func:`write_params_file` writes."""
    tree: dict[str, Any] = {}
    for name, value in flat.items():
        node = tree
        *parents, leaf = name.split('.')
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return yaml.dump(
        quoted({node_name: {'ros__parameters': tree}}),
        Dumper=QuotingDumper,
        sort_keys=False,
        default_flow_style=None,
        width=10**6,
    )


# ----------------------------------------------------------------------------- typed readers


class _Values:
    """Typed access to a flat parameter dict through the schema's declarations; remembers which names
    were read (the rest are unknown parameters)."""

    def __init__(self, flat: Mapping[str, Any]):
        self.flat = dict(flat)
        self.used: set[str] = set()

    def get(self, block: Block, name: str, instance: str = '', default: Any = _DECLARED) -> Any:
        """The value of ``block``'s parameter ``name`` (of ``instance``), coerced to its declared type.

        ``default`` overrides the declared default where it depends on other parameters (REQUIRED:
        this parameter must be given here)."""
        decl = block[name]
        full = block.full_name(name, instance)
        self.used.add(full)
        if full in self.flat:
            return decl.coerce(full, self.flat[full])
        fallback = decl.default if default is _DECLARED else default
        if fallback is REQUIRED:
            raise ConfigError(f'parameter {full} is required')
        return fallback

    def has(self, block: Block, name: str, instance: str = '') -> bool:
        return block.full_name(name, instance) in self.flat

    def instances(self, block: Block, wildcard_name: str, instance: str = '') -> dict[str, Any]:
        """{suffix: raw value} of a wildcard parameter (``parameter_noise.<θ>``), marked used."""
        head = block.full_name(wildcard(wildcard_name), instance)
        found = {k[len(head) :]: v for k, v in self.flat.items() if k.startswith(head)}
        self.used.update(head + s for s in found)
        return found


def symmetric_psd(name: str, matrix: np.ndarray, definite: bool = False) -> np.ndarray:
    """Check that ``matrix`` is symmetric positive (semi)definite; return it symmetrised."""
    if not np.allclose(matrix, matrix.T, rtol=1e-9, atol=1e-12):
        raise ConfigError(f'parameter {name} must be a symmetric matrix, got {matrix.tolist()}')
    eig = np.linalg.eigvalsh(matrix)
    tol = 1e-12 * max(1.0, float(np.abs(eig).max(initial=0.0)))
    if eig.min(initial=0.0) < -tol or (definite and eig.min(initial=1.0) <= 0.0):
        kind = 'positive definite' if definite else 'positive semidefinite'
        raise ConfigError(f'parameter {name} must be {kind}; its eigenvalues are {eig.tolist()}')
    symmetric: np.ndarray = 0.5 * (matrix + matrix.T)
    return symmetric


def square(name: str, values: tuple[float, ...], n: int, diagonal_ok: bool = True) -> np.ndarray:
    """n values (a diagonal, when allowed) or n*n values (row-major) to an n-by-n matrix."""
    if diagonal_ok and len(values) == n:
        return np.diag(np.asarray(values, dtype=float))
    if len(values) == n * n:
        return np.asarray(values, dtype=float).reshape(n, n)
    allowed = f'{n} (a diagonal) or {n * n} (row-major)' if diagonal_ok else f'{n * n} (row-major)'
    raise ConfigError(f'parameter {name} has {len(values)} entries; expected {allowed}')


# ----------------------------------------------------------------------------- the bank


def parse_config(flat: Mapping[str, Any]) -> Config:
    """Validate a flat parameter mapping into a :class:`Config`; raise ConfigError naming the parameter.

    The extensions (parameter ``extensions`` and the installed entry points) are loaded first
    (:mod:`mm_estimator.config.extensions`): the kinds and types they declare are the schema's."""
    r = _Values(flat)
    extensions.load(r.get(BANK, 'extensions'))
    state = r.get(BANK, 'state')
    if not state:
        raise ConfigError('parameter state must list at least one state name, e.g. [x, y, vx, vy]')
    mode = r.get(BANK, 'mode')
    names = r.get(BANK, 'models')
    if not names:
        raise ConfigError('parameter models must list at least one model name')
    J = len(names)

    models = []
    priors = []
    for name in names:
        models.append(_model(r, name))
        priors.append(r.get(MODEL, 'prior', name, 1.0 / J))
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

    floor = r.get(BANK, 'min_probability', default=0.0 if mode == 'static' else 1e-3)
    problem = floor_problem(mode, J, floor)
    if problem:
        raise ConfigError(f'parameter {problem}')
    transition, rates = _switching(r, mode, J)

    all_states = set(state)
    model_states: set[str] = set()
    for m in models:
        model_states.update(_quantities(m))
    missing = [s for s in state if s not in model_states]
    if missing:
        raise ConfigError(
            f"parameter state names {missing}, which no model has; the models' states "
            f'are {sorted(model_states)}'
        )
    all_states |= model_states
    models, antenna = _antennas(r, r.get(BANK, 'measurements'), models)
    all_states |= {q for terms in antenna.values() for q in terms.values()}

    sources = [
        OrientationSourceConfig(
            name,
            r.get(ORIENTATION_SOURCE, 'topic', name),
            r.get(ORIENTATION_SOURCE, 'type', name),
            r.get(ORIENTATION_SOURCE, 'mounting_rpy', name),
            r.get(ORIENTATION_SOURCE, 'max_age', name),
            r.get(ORIENTATION_SOURCE, 'frame_id', name),
        )
        for name in r.get(BANK, 'orientation_sources')
    ]
    source_names = {s.name for s in sources}

    measurements = [
        _measurement(r, name, all_states, source_names, antenna.get(name, {}))
        for name in r.get(BANK, 'measurements')
    ]
    if not measurements:
        raise ConfigError('parameter measurements must list at least one measurement name')
    measurements = _noise_scales(r, names, measurements)

    two_d = r.get(BANK, 'two_d_mode')
    if two_d:
        lacking = [m.name for m in models if not set(TWO_D_STATES) <= set(_quantities(m))]
        if lacking:
            raise ConfigError(
                f'parameter two_d_mode is true, but models {lacking} lack some of the states '
                f'{list(TWO_D_STATES)} it measures as 0 (use kind omnidirectional)'
            )
    output = OutputConfig(*(r.get(OUTPUT, p.name) for p in OUTPUT.parameters))
    validation = _validation(r)
    unknown = sorted(k for k in flat if k not in r.used and not _left_to_others(k))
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
        rates,
        two_d,
    )


def _switching(r: _Values, mode: str, J: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(transition_matrix, transition_rates) of mode imm: exactly one of transition_matrix (per step),
    transition_rates (a generator Λ) and mean_sojourn_times (Λ from them); (None, None) otherwise."""
    keys = ('transition_matrix', 'transition_rates', 'mean_sojourn_times')
    given = [k for k in keys if r.has(BANK, k)]
    for k in given:
        r.get(BANK, k)
    if mode != 'imm':
        return None, None
    if len(given) != 1:
        raise ConfigError(
            f'parameter transition_matrix is required: mode imm needs exactly one of '
            f'{", ".join(keys)}; got {given or "none"}'
        )
    key = given[0]
    values = r.get(BANK, key)
    if key == 'transition_matrix':
        transition = square('transition_matrix', values, J, diagonal_ok=False)
        if (transition < 0).any() or not np.allclose(transition.sum(axis=1), 1.0, atol=1e-9):
            raise ConfigError(
                f'parameter transition_matrix: row i holds P(model i -> model j) and must be '
                f'non-negative and sum to 1; row sums are {transition.sum(axis=1).tolist()}'
            )
        return transition, None
    if key == 'transition_rates':
        rates = square('transition_rates', values, J, diagonal_ok=False)
        problem = generator_problem(rates)
        if problem:
            raise ConfigError(
                f'parameter transition_rates (the generator Λ, per second) {problem}'
            )
        return None, rates
    if len(values) != J:
        raise ConfigError(
            f'parameter mean_sojourn_times has {len(values)} entries; expected one per model ({J})'
        )
    try:
        return None, generator_from_sojourn_times(values)
    except ValueError as exc:
        raise ConfigError(f'parameter mean_sojourn_times: {exc}') from exc


def floor_problem(mode: str, J: int, floor: float) -> str:
    """'' when ``floor`` suits the mode (floored: 0 < p < 1/J; imm: 0 <= p < 1/J; static: 0), else why
    not, starting with the parameter's name (also the node's run-time check of min_probability)."""
    if mode == 'floored' and not 0.0 < floor < 1.0 / J:
        return (
            f'min_probability is {floor}; in mode floored it must be above 0 '
            f'and below 1/J = {1.0 / J:.6g} (J = {J} models): 0 < p < 1/J'
        )
    if mode == 'imm' and not 0.0 <= floor < 1.0 / J:
        return (
            f'min_probability is {floor}; in mode imm it must be at least 0 (0 = no floor) '
            f'and below 1/J = {1.0 / J:.6g} (J = {J} models): 0 <= p < 1/J'
        )
    if mode == 'static' and floor != 0.0:
        return (
            'min_probability applies to modes floored and imm; '
            'in mode static set it to 0.0 or remove it'
        )
    return ''


def _left_to_others(name: str) -> bool:
    """Names parse_config leaves to others: rclpy's own and the node's (``node.*``, checked by
    :func:`mm_estimator.config.node_options.node_options`)."""
    return name in ROS_BUILTINS or name.startswith(('qos_overrides.', NODE.prefix))


def _validation(r: _Values) -> ValidationConfig:
    window = r.get(VALIDATION, 'window')
    lags = r.get(VALIDATION, 'lags')
    if lags >= window:
        raise ConfigError(
            f'parameter validation.lags must be 0 (default) or an integer in [1, window), got {lags!r}'
        )
    return ValidationConfig(window, r.get(VALIDATION, 'level'), lags or None)


# ----------------------------------------------------------------------------- models


def _model(r: _Values, name: str) -> MotionModel:
    kind = r.get(MODEL, 'kind', name)
    if kind not in MODEL_KINDS:
        raise ConfigError(
            f'parameter model.{name}.kind is {kind!r}; allowed: {", ".join(MODEL_KINDS)}'
        )
    p = f'model.{name}.'
    block = MODEL_KINDS[kind].block
    values = {}
    for decl in block.parameters:
        if '.<' in decl.name:
            continue
        if decl.name in ('A', 'Q_c', 'F', 'Q'):
            continue  # which pair applies depends on time
        values[decl.name] = r.get(block, decl.name, name)
    if 'time' in values:
        keys = ('A', 'Q_c') if values['time'] == 'continuous' else ('F', 'Q')
        for key in keys:
            values[key] = r.get(block, key, name)
        for other in {'A', 'Q_c', 'F', 'Q'} - set(keys):
            if r.has(block, other, name):
                raise ConfigError(
                    f'parameter {p}{other} does not apply to time: {values["time"]} '
                    f'(use {" and ".join(p + k for k in keys)})'
                )
    try:
        model = MODEL_KINDS[kind].build(name, values)
    except ValueError as exc:
        raise ConfigError(f'model {name} ({p}*): {exc}') from exc
    n = model.dim
    x0 = r.get(MODEL, 'initial_state', name, (0.0,) * n)
    if len(x0) != n:
        raise ConfigError(
            f'parameter {p}initial_state has {len(x0)} entries; model {name} has {n} states '
            f'{list(model.states)}'
        )
    P0 = symmetric_psd(
        p + 'initial_covariance',
        square(
            p + 'initial_covariance', r.get(MODEL, 'initial_covariance', name, (100.0,) * n), n
        ),
        definite=True,
    )
    from_first = r.get(MODEL, 'initialize_from_first_measurement', name)
    model = model.with_initial(np.asarray(x0), P0, from_first)
    if kind == 'augmented_linear':
        model = _augmented(r, name, model)
    return model


# ----------------------------------------------------------------------------- measurements


def _antennas(
    r: _Values, names: tuple[str, ...], models: list[MotionModel]
) -> tuple[list[MotionModel], dict[str, dict[str, str]]]:
    """The horizontal lever arms of the NavSatFix measurements: each model with a heading state gets the
    derived quantities antenna_x_<name> = lx cos ψ − ly sin ψ and antenna_y_<name> = lx sin ψ + ly cos ψ,
    and the measurement's rows of position.x / position.y add them ({name: {field: term}})."""
    terms: dict[str, dict[str, str]] = {}
    for name in names:
        if not reader_of(r.get(MEASUREMENT, 'type', name, '')).lever_arm:
            continue
        lx, ly, _ = r.get(MEASUREMENT, 'lever_arm', name)
        heading = [
            j for j, m in enumerate(models) if isinstance(m, NonlinearModel) and 'yaw' in m.states
        ]
        if (lx, ly) == (0.0, 0.0) or not heading:
            continue
        key = re.sub(r'\W', '_', name)
        qx, qy = f'antenna_x_{key}', f'antenna_y_{key}'
        terms[name] = {'position.x': qx, 'position.y': qy}
        for j in heading:
            m = models[j]
            assert isinstance(m, NonlinearModel)
            k = m.states.index('yaw')
            models[j] = dataclasses.replace(
                m, derived={**m.derived, **lever_arm_quantities(qx, qy, k, lx, ly)}
            )
    return models, terms


def _measurement(
    r: _Values,
    name: str,
    all_states: set[str],
    sources: set[str],
    antenna: dict[str, str] | None = None,
) -> MeasurementConfig:
    p = f'measurement.{name}.'
    topic = r.get(MEASUREMENT, 'topic', name)
    type_ = r.get(MEASUREMENT, 'type', name)
    fields = r.get(MEASUREMENT, 'fields', name)
    states = r.get(MEASUREMENT, 'states', name)
    if not fields or len(fields) != len(states):
        raise ConfigError(
            f'parameters {p}fields and {p}states must be non-empty and of equal length; '
            f'got {len(fields)} fields and {len(states)} states'
        )
    navsat = {k: r.get(MEASUREMENT, k, name) for k in READER_PARAMETERS}
    reader = reader_of(type_)
    for k in READER_PARAMETERS:
        if k not in reader.parameters and r.has(MEASUREMENT, k, name):
            raise ConfigError(
                f'parameter {p}{k} applies to type {" or ".join(types_reading(k))} only'
            )
    if reader.world_frame and (rotate_by_given := r.get(MEASUREMENT, 'rotate_by', name)):
        raise ConfigError(
            f'parameter {p}rotate_by is {rotate_by_given!r}; a {type_} is in the world frame already'
        )
    if antenna:
        states = tuple(
            f'{s} + {antenna[f]}' if f in antenna else s for f, s in zip(fields, states)
        )
    for f in fields:
        try:
            message_type(type_).check_field(f)
        except ValueError as exc:
            raise ConfigError(f'parameter {p}fields: {exc}') from exc
    _check_measured(p, states, all_states)
    noise = r.get(MEASUREMENT, 'noise', name)
    adaptive = noise == 'adaptive'
    window, bound = (r.get(MEASUREMENT, k, name) for k in ('adaptive_window', 'adaptive_bound'))
    if adaptive:  # about the configured R when given, else the message's
        given = [k for k in ('variances', 'matrix') if r.get(MEASUREMENT, k, name)]
        noise = given[0] if given else 'message'
    else:
        for k in ('adaptive_window', 'adaptive_bound'):
            if r.has(MEASUREMENT, k, name):
                raise ConfigError(
                    f'parameter {p}{k} applies to noise: adaptive only; set {p}noise: adaptive '
                    'or remove it'
                )
    rotate_by = r.get(MEASUREMENT, 'rotate_by', name)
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
        if message_type(type_).covariance_for(fields[0]) is None:
            raise ConfigError(
                f'parameter {p}noise is {"adaptive" if adaptive else "message"}, but {type_} has '
                f'no covariance for {fields[0]}; use noise: variances or noise: matrix'
                + (' or give variances / matrix' if adaptive else '')
            )
        for other in ('variances', 'matrix'):
            if r.get(MEASUREMENT, other, name):
                raise ConfigError(
                    f'parameter {p}{other} is set but {p}noise is message; '
                    f'set noise: {other} to use it'
                )
    elif noise == 'variances':
        variances = r.get(MEASUREMENT, 'variances', name, REQUIRED)
        what = (
            'three (x, y, z: rotate_by rotates the whole vector)' if rotate_by else 'one per field'
        )
        if len(variances) != m_noise or min(variances) <= 0:
            raise ConfigError(
                f'parameter {p}variances must hold {what}, all positive; got {list(variances)}'
            )
    else:
        values = r.get(MEASUREMENT, 'matrix', name, REQUIRED)
        matrix = symmetric_psd(
            p + 'matrix', square(p + 'matrix', values, m_noise, diagonal_ok=False), definite=True
        )
    differential, relative = _pose_mode(r, name, type_, fields, noise)
    return MeasurementConfig(
        name,
        topic,
        type_,
        fields,
        states,
        noise,
        variances,
        matrix,
        r.get(MEASUREMENT, 'gate', name),
        r.get(MEASUREMENT, 'frame_id', name),
        rotate_by,
        tuple(navsat['datum']),
        tuple(navsat['lever_arm']),
        navsat['yaw_offset'],
        adaptive=adaptive,
        adaptive_window=window,
        adaptive_bound=bound,
        remove_gravity=_remove_gravity(r, name, type_, fields),
        differential=differential,
        relative=relative,
        mounting_rpy=_mounting(r, name, type_, fields),
    )


def _noise_scales(
    r: _Values, models: Sequence[str], measurements: list[MeasurementConfig]
) -> list[MeasurementConfig]:
    """The measurements with their per-model noise scales (``model.<m>.measurement_noise_scale.<name>``,
    checked here: a number >= 1e-6 of a configured measurement)."""
    wild = 'measurement_noise_scale.<measurement>'
    decl = MODEL[wild]
    names = [m.name for m in measurements]
    scales = {n: [1.0] * len(models) for n in names}
    for j, model in enumerate(models):
        for meas, value in r.instances(MODEL, wild, model).items():
            full = f'model.{model}.measurement_noise_scale.{meas}'
            if meas not in scales:
                raise ConfigError(
                    f'parameter {full}: {meas!r} is not a configured measurement; '
                    f'measurements are {names}'
                )
            scales[meas][j] = decl.coerce(full, value)
    return [
        dataclasses.replace(m, noise_scale=tuple(scales[m.name]))
        if any(s != 1.0 for s in scales[m.name])
        else m
        for m in measurements
    ]


def _mounting(r: _Values, name: str, type_: str, fields: Sequence[str]) -> tuple[float, ...]:
    key = f'measurement.{name}.mounting_rpy'
    rpy = tuple(float(a) for a in r.get(MEASUREMENT, 'mounting_rpy', name))
    if not any(rpy):
        return rpy
    if type_ != 'sensor_msgs/msg/Imu' or len({f.rsplit('.', 1)[0] for f in fields}) != 1:
        raise ConfigError(
            f'parameter {key} applies to a sensor_msgs/msg/Imu measurement of one of its vectors '
            f'(orientation, angular_velocity or linear_acceleration), got {type_} {list(fields)}'
        )
    return rpy


def _pose_mode(
    r: _Values, name: str, type_: str, fields: Sequence[str], noise: str
) -> tuple[bool, bool]:
    p = f'measurement.{name}.'
    differential = r.get(MEASUREMENT, 'differential', name)
    relative = r.get(MEASUREMENT, 'relative', name)
    if not (differential or relative):
        return False, False
    if differential and relative:
        raise ConfigError(f'parameters {p}differential and {p}relative: choose one')
    key = p + ('differential' if differential else 'relative')
    pose = {'pose.pose.', ''} if type_ != 'sensor_msgs/msg/Imu' else {''}
    ok = type_ in (
        'nav_msgs/msg/Odometry',
        'geometry_msgs/msg/PoseWithCovarianceStamped',
        'sensor_msgs/msg/Imu',
    ) and all(
        any(f == pre + q for pre in pose for q in ('position.x', 'position.y', 'position.z',
            'orientation.roll', 'orientation.pitch', 'orientation.yaw'))
        for f in fields
    )  # fmt: skip
    if not ok:
        raise ConfigError(
            f'parameter {key} applies to the pose fields of an Odometry or a '
            f'PoseWithCovarianceStamped, or to an Imu orientation, got {type_} {list(fields)}'
        )
    if differential and noise != 'message':
        raise ConfigError(
            f"parameter {key}: the velocity covariance is the messages' (noise: message)"
        )
    return bool(differential), bool(relative)


def _remove_gravity(r: _Values, name: str, type_: str, fields: Sequence[str]) -> bool:
    p = f'measurement.{name}.remove_gravitational_acceleration'
    if not r.get(MEASUREMENT, 'remove_gravitational_acceleration', name):
        return False
    if type_ != 'sensor_msgs/msg/Imu' or not all(
        f.startswith('linear_acceleration.') for f in fields
    ):
        raise ConfigError(
            f'parameter {p} applies to sensor_msgs/msg/Imu linear_acceleration fields only, '
            f'got {type_} {list(fields)}'
        )
    return True


def _quantities(model: MotionModel) -> tuple[str, ...]:
    """The names a model offers to the fused state and to measurements: its states, and the quantities a
    nonlinear model derives from them (a unicycle's world-frame vx, vy)."""
    return model.quantities() if isinstance(model, NonlinearModel) else model.states


def _check_measured(p: str, states: tuple[str, ...], known: set[str]) -> None:
    """Each entry of measurement.<name>.states is a state, a derived quantity, or a linear combination of
    them ('wz + gyro_bias_z'); ConfigError naming the parameter otherwise."""
    for entry in states:
        try:
            terms = parse_combination(entry)
        except ValueError as exc:
            raise ConfigError(f'parameter {p}states: {exc}') from exc
        unknown = [q for q, _ in terms if q not in known]
        if unknown:
            raise ConfigError(
                f'parameter {p}states names unknown states {unknown}; known: {sorted(known)}'
            )


def is_general(cfg: Config) -> bool:
    """Whether some measurement row is more than one state (a combination or a derived quantity)."""
    states = {s for m in cfg.models for s in m.states}
    return any(
        not (is_plain(terms) and terms[0][0] in states)
        for m in cfg.measurements
        for terms in map(parse_combination, m.states)
    )


# ----------------------------------------------------------------------------- augmented_linear


def _augmented(r: _Values, name: str, model: MotionModel) -> AugmentedModel:
    """The augmented_linear keys of model ``name`` (a linear model): the parameters it estimates as
    states and the lecture's parameter state model of each; ConfigError naming the key."""
    block = MODEL_KINDS['augmented_linear'].block
    prefix = f'model.{name}.'
    spec = model.spec or {}
    names = tuple(spec.get('parameter_names', ()))
    estimate = r.get(block, 'estimate', name)
    if not estimate:
        raise ConfigError(
            f'parameter {prefix}estimate must list the parameters to estimate (from '
            f'{prefix}parameter_names {list(names)}), got {list(estimate)!r}'
        )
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
    method = r.get(block, 'filter', name)
    per_parameter = {
        decl.name: r.instances(block, decl.name, name)
        for decl in block.parameters
        if '.<' in decl.name
    }
    for wildcard_name, found in per_parameter.items():
        for theta in found:
            if theta not in estimate:
                key = block.full_name(wildcard(wildcard_name), name) + theta
                raise ConfigError(
                    f'parameter {key}: {theta!r} is not in {prefix}estimate {list(estimate)}'
                )
    pms = []
    for e in estimate:
        mean = float(spec['parameter_values'][names.index(e)])

        def value(wildcard_name: str, default: Any, e: str = e) -> Any:
            decl = block[wildcard_name]
            full = block.full_name(wildcard(wildcard_name), name) + e
            found = per_parameter[wildcard_name]
            return decl.coerce(full, found[e]) if e in found else default

        preset = value('parameter_model.<θ>', 'constant')
        variance = value('parameter_variance.<θ>', None)
        noise = value('parameter_noise.<θ>', 0.0)
        tau = value('parameter_time_constant.<θ>', math.inf)
        if preset != 'bounded' and e in per_parameter['parameter_time_constant.<θ>']:
            raise ConfigError(
                f'parameter {prefix}parameter_time_constant.{e} applies to parameter_model bounded '
                f'(it is {preset})'
            )
        try:
            pms.append(parameter_model(e, preset, mean, variance, noise, tau))
        except ValueError as exc:
            blocks = {
                'initial variance': 'parameter_variance',
                'noise': 'parameter_noise',
                'time constant': 'parameter_time_constant',
            }
            which = next((v for k, v in blocks.items() if k in str(exc)), 'parameter_model')
            raise ConfigError(f'parameter {prefix}{which}.{e}: {exc}') from exc
    return augmented_model(model, estimate, pms, method)
