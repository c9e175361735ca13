"""The parameter schema, declared once: one table of :class:`Parameter` declarations per block.

A parameter is declared with its name, type, default, a one-line doc, an optional check and whether
it may change at run time. Everything else comes from these tables: the offline reader
(:func:`mm_estimator.config.params.parse_config`), the node's parameter descriptors and run-time
checks, and the README's parameter tables (:mod:`mm_estimator.config.docs`; a test fails when the
README and the schema disagree).

Blocks have a prefix: ``''`` (the bank), ``'output.'``, ``'model.<name>.'``, ``'measurement.<name>.'``,
``'orientation_source.<name>.'``, ``'validation.'``, ``'node.'``. Each model kind's table comes from its
one declaration in the core (:mod:`mm_estimator.core.kinds`; :data:`MODEL_KINDS` is a view of them).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from mm_estimator.core import kinds, models
from mm_estimator.core.parameters import (  # noqa: F401  the schema's names
    REQUIRED,
    Check,
    ConfigError,
    Parameter,
    Type,
    _is_number,
    non_negative,
    positive,
)
from mm_estimator.io.message_types import ORIENTATION_TYPES, TypeNames

NODE_NAME = 'mm_estimator'
MODES = ('static', 'floored', 'imm')
NOISE_SOURCES = ('message', 'variances', 'matrix', 'adaptive')
MIN_NOISE_SCALE = 1e-6
"""The smallest ``model.<name>.measurement_noise_scale.<measurement>``."""


@dataclass(frozen=True)
class Block:
    """A table of declarations under one prefix (``<name>`` stands for an instance name)."""

    title: str
    prefix: str
    parameters: tuple[Parameter, ...]
    doc: str = ''
    _index: dict[str, Parameter] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, '_index', {p.name: p for p in self.parameters})

    def __getitem__(self, name: str) -> Parameter:
        return self._index[name]

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def full_name(self, name: str, instance: str = '') -> str:
        """The dotted name of parameter ``name`` (of instance ``instance``), e.g. model.cv.q."""
        return self.prefix.replace('<name>', instance) + name


def wildcard(name: str) -> str:
    """A declaration name may end in ``.<θ>`` (one parameter per estimated quantity)."""
    return name.split('.<', 1)[0] + '.' if '.<' in name else name


# ----------------------------------------------------------------------------- the bank


BANK = Block(
    'Bank',
    '',
    (
        Parameter(
            'state',
            Type.STRING_ARRAY,
            doc='ordered names of the fused state the bank publishes, e.g. `[x, y, vx, vy]`; '
            'each must be a state of some model',
        ),
        Parameter(
            'mode',
            Type.STRING,
            'floored',
            "`static` (the lecture's Bayes recursion), `floored` (no probability below "
            '`min_probability`) or `imm` (Markov switching)',
            choices=MODES,
        ),
        Parameter(
            'min_probability',
            Type.DOUBLE,
            1e-3,
            'the floor; floored mode needs 0 < floor < 1/J; imm mode needs 0 ≤ floor < 1/J; '
            'static mode needs 0',
            dynamic=True,
            shown_default='`0.001` (`0.0` in static mode)',
        ),
        Parameter(
            'transition_matrix',
            Type.DOUBLE_ARRAY,
            doc='J×J row-major; row i holds P(model i → model j) per measurement; rows sum to 1, '
            'entries ≥ 0. Imm mode needs exactly one of `transition_matrix`, `transition_rates` '
            'and `mean_sojourn_times`',
            shown_default='—',
        ),
        Parameter(
            'transition_rates',
            Type.DOUBLE_ARRAY,
            doc='imm switching in time: the J×J generator Λ row-major, Λ_ij ≥ 0 the rate per '
            'second of switching from model i to model j, rows summing to 0; each step uses '
            'M(dt) = e^(Λ dt), so the dwell times do not depend on the measurement rates',
            shown_default='—',
        ),
        Parameter(
            'mean_sojourn_times',
            Type.DOUBLE_ARRAY,
            doc='imm switching in time: J mean times in seconds spent in each model before leaving '
            'it (Λ_ii = −1/τ_i, a departure going to each other model equally: '
            'Λ_ij = 1/(τ_i (J − 1))); M(dt) = e^(Λ dt)',
            shown_default='—',
            check=lambda v: '' if all(t > 0 for t in v) else f'must be positive, got {list(v)}',
        ),
        Parameter(
            'models',
            Type.STRING_ARRAY,
            doc='ordered list of model names; each name has a `model.<name>.*` block',
        ),
        Parameter(
            'extensions',
            Type.STRING_ARRAY,
            (),
            'modules of your own that declare model kinds or message types, imported (and a '
            '`module:function` called) before the rest is read; the entry points of the group '
            '`mm_estimator.extensions` are loaded too (README "Where to add things")',
            shown_default='`[]`',
        ),
        Parameter(
            'measurements',
            Type.STRING_ARRAY,
            doc='ordered list of measurement names; each name has a `measurement.<name>.*` block',
        ),
        Parameter(
            'orientation_sources',
            Type.STRING_ARRAY,
            (),
            'names of orientation topics used to rotate body-frame vectors (see `rotate_by`)',
        ),
        Parameter(
            'two_d_mode',
            Type.BOOL,
            False,
            "robot_localization's `two_d_mode` (its forceTwoD): with every measurement, the states "
            '`z, roll, pitch, vz, vroll, vpitch, az` are measured as 0 with variance 1e-6 (the '
            "measurement's own rows on them dropped); every model must have those states "
            '(`omnidirectional`)',
        ),
    ),
)

OUTPUT = Block(
    'Outputs',
    'output.',
    (
        Parameter(
            'namespace',
            Type.STRING,
            '/mm_estimator',
            'namespace of the output topics',
            check=lambda v: '' if v.startswith('/') else f'must start with "/", got {v!r}',
        ),
        Parameter(
            'frame_id',
            Type.STRING,
            'odom',
            '`header.frame_id` of the odometry output (the common frame the bank estimates in)',
        ),
        Parameter(
            'child_frame_id',
            Type.STRING,
            'base_link',
            '`child_frame_id` of the odometry output (the frame its twist is expressed in)',
        ),
        Parameter(
            'odometry_topic',
            Type.STRING,
            '',
            "the odometry output's topic (e.g. `/odometry/filtered`, as nav2's examples expect); "
            "'': `<namespace>/odometry`",
        ),
        Parameter(
            'publish_tf',
            Type.BOOL,
            True,
            'publish the fused pose on /tf (tf2_msgs/msg/TFMessage, tf2_ros broadcaster QoS): '
            '`world_frame` -> `child_frame_id`, or `world_frame` -> `odom_frame` when they differ',
        ),
        Parameter(
            'world_frame',
            Type.STRING,
            '',
            "the TF parent (robot_localization's `world_frame`); '': `frame_id`. Equal to "
            '`odom_frame`: TF `odom_frame` -> `child_frame_id`; else (e.g. `map`) TF `world_frame` -> '
            '`odom_frame` = T(world, base) T(odom, base)⁻¹ with T(odom, base) from /tf',
            shown_default='frame_id',
        ),
        Parameter(
            'odom_frame',
            Type.STRING,
            'odom',
            "REP 105's odom frame (robot_localization's `odom_frame`)",
        ),
        Parameter(
            'transform_time_offset',
            Type.DOUBLE,
            0.0,
            'seconds added to the stamp of the published TF (future-dating, as robot_localization)',
            check=non_negative,
        ),
        Parameter(
            'transform_max_age',
            Type.DOUBLE,
            0.5,
            "seconds: the odom -> base transforms interpolated at an estimate's stamp must be at most "
            'this far from it, and an estimate waits at most this long (node clock) for them; '
            'otherwise map -> odom is not published (counted); never blocks. Also how long after '
            'start-up a sensor frame awaited on /tf_static may take before it is warned about',
            check=positive,
        ),
        Parameter(
            'rate',
            Type.DOUBLE,
            30.0,
            "Hz (robot_localization's `frequency`): with `publish_on` rate or both, every output "
            "predicted to the tick's time (node clock; sim time honoured) from the latest estimate",
            check=positive,
        ),
        Parameter(
            'publish_on',
            Type.STRING,
            'measurement',
            'when the outputs (and TF) are published: on each processed measurement, at `rate`, or both',
            choices=('measurement', 'rate', 'both'),
        ),
        Parameter(
            'set_pose_topic',
            Type.STRING,
            'set_pose',
            "geometry_msgs/msg/PoseWithCovarianceStamped that sets the pose (relative: in the node's "
            "namespace, as robot_localization's `set_pose`); '': none",
        ),
    ),
)

# ----------------------------------------------------------------------------- models

MODEL = Block(
    'Models',
    'model.<name>.',
    (
        Parameter(
            'kind', Type.STRING, doc="the model kind (the tables below list each kind's own keys)"
        ),
        Parameter(
            'prior',
            Type.DOUBLE,
            doc='prior probability p_0(m^j); the priors must be positive and sum to 1',
            shown_default='1/J',
        ),
        Parameter(
            'initial_state',
            Type.DOUBLE_ARRAY,
            doc="initial mean in the model's state order, at the stamp of the first processed "
            'measurement',
            shown_default='zeros',
        ),
        Parameter(
            'initial_covariance',
            Type.DOUBLE_ARRAY,
            doc='n variances (a diagonal) or n×n row-major; must be symmetric positive definite',
            shown_default='100 on the diagonal',
        ),
        Parameter(
            'initialize_from_first_measurement',
            Type.BOOL,
            False,
            'take the measured states from the first measurement that measures them (x̂ = z, '
            'P = R), instead of `initial_state`',
        ),
        Parameter(
            'measurement_noise_scale.<measurement>',
            Type.DOUBLE,
            1.0,
            "s ≥ 1e-6: this model takes measurement `<measurement>`'s noise covariance as s R "
            '(its measurement-fault hypothesis: e.g. 25 for a degraded GNSS, 1e6 for a failed one, '
            'whose fixes then carry no information). A model is a motion kind with its per-sensor '
            'scales: list one model per combination, e.g. `calm` and `calm_gnss_degraded` of the '
            'same kind; `/diagnostics` sums the probabilities of the models with each scale',
            check=lambda v: (
                '' if v >= MIN_NOISE_SCALE else f'must be >= {MIN_NOISE_SCALE:g}, got {v!r}'
            ),
        ),
    ),
)


@dataclass(frozen=True)
class ModelKind:
    """A registered model kind as the schema sees it: its table of parameters (under ``model.<name>.``)
    and how their values build it (:class:`mm_estimator.core.kinds.ModelKind`, declared in the core)."""

    name: str
    doc: str
    block: Block
    declaration: kinds.ModelKind

    def build(self, name: str, values: Mapping[str, Any]) -> models.MotionModel:
        return self.declaration.build(name, self.declaration.spec(values))


class _ModelKinds(Mapping[str, ModelKind]):
    """The registered model kinds (:data:`mm_estimator.core.kinds.KINDS`, in registration order), each
    with its table: a view, so that a kind registered later (a test's) is in the schema and the README."""

    def __init__(self) -> None:
        self._cache: dict[str, ModelKind] = {}

    def __getitem__(self, name: str) -> ModelKind:
        decl = kinds.KINDS[name]
        hit = self._cache.get(name)
        if hit is None or hit.declaration is not decl:
            block = Block(f'kind `{name}`', 'model.<name>.', tuple(decl.parameters))
            hit = self._cache[name] = ModelKind(name, decl.doc, block, decl)
        return hit

    def __iter__(self) -> Iterator[str]:
        return iter(kinds.KINDS)

    def __len__(self) -> int:
        return len(kinds.KINDS)


MODEL_KINDS: Mapping[str, ModelKind] = _ModelKinds()
"""Every registered model kind, in registration order (declared in the core: :mod:`mm_estimator.core.kinds`)."""


# ----------------------------------------------------------------------------- measurements

MEASUREMENT = Block(
    'Measurements',
    'measurement.<name>.',
    (
        Parameter(
            'topic',
            Type.STRING,
            doc='absolute topic name',
            check=lambda v: (
                ''
                if v.startswith('/')
                else f'must be an absolute topic name (start with "/"), got {v!r}'
            ),
        ),
        Parameter(
            'type',
            Type.STRING,
            doc='the message type (the fields of each: Message types, below)',
            choices=TypeNames(),
        ),
        Parameter(
            'fields',
            Type.STRING_ARRAY,
            doc='message attribute paths, e.g. `pose.pose.position.x`, `twist.twist.linear.x`, '
            '`point.y`, `angular_velocity.z`. An orientation quaternion offers `.roll`, `.pitch` '
            "and `.yaw` (Z-Y-X Euler angles, as tf2's getRPY); the innovation of an angle is "
            'wrapped to [−π, π)',
        ),
        Parameter(
            'states',
            Type.STRING_ARRAY,
            doc='the state each field measures (same length as `fields`): H is built from these '
            'names',
        ),
        Parameter(
            'noise',
            Type.STRING,
            'message',
            "`message` (the message's own covariance: the matching rows and columns of "
            "`pose.covariance`, `twist.covariance` or the Imu's 3×3 covariances, each field's "
            "from its own block; between fields of different blocks, e.g. Odometry's "
            '`pose.pose.position.x` and `twist.twist.linear.x`, the covariance is zero, as the '
            'message has none), `variances`, `matrix`, or `adaptive`: R estimated from the '
            'recent innovations by covariance matching (see Adaptive measurement noise), about '
            "`variances` or `matrix` when given, else about the message's covariance",
            choices=NOISE_SOURCES,
        ),
        Parameter(
            'adaptive_window',
            Type.INTEGER,
            20,
            '`noise: adaptive`: N, the number of recent pre-fit innovations R is estimated from '
            '(R is the reported one until N are in)',
            check=lambda v: '' if v >= 2 else f'must be an integer >= 2, got {v!r}',
        ),
        Parameter(
            'adaptive_bound',
            Type.DOUBLE,
            100.0,
            '`noise: adaptive`: b > 1; the eigenvalues of R_msg^-1/2 R̂ R_msg^-1/2 are clipped to '
            '[1/b, b]',
            check=lambda v: '' if v > 1 else f'must be > 1, got {v!r}',
        ),
        Parameter(
            'variances',
            Type.DOUBLE_ARRAY,
            (),
            '`noise: variances`: one variance per field (three, x y z, with `rotate_by`)',
            shown_default='—',
        ),
        Parameter(
            'matrix',
            Type.DOUBLE_ARRAY,
            (),
            '`noise: matrix`: the m×m noise covariance, row-major, symmetric positive definite',
            shown_default='—',
        ),
        Parameter(
            'gate',
            Type.DOUBLE,
            0.0,
            'Mahalanobis distance gate in sigmas (0 = off): reject a measurement that is farther '
            "than this from every model's prediction",
            check=lambda v: (
                ''
                if v >= 0
                else f'is a Mahalanobis distance in sigmas and must be >= 0 (0 = off); got {v}'
            ),
            dynamic=True,
        ),
        Parameter(
            'frame_id',
            Type.STRING,
            '',
            "the expected frame (`''` = any): `header.frame_id`, or `child_frame_id` where the type "
            "declares the fields in it (an Odometry's twist, REP 105; Message types, below); other "
            'frames are rejected as `wrong_frame`',
        ),
        Parameter(
            'rotate_by',
            Type.STRING,
            '',
            'the name of an orientation source. The fields are the x/y/z components of one '
            'body-frame vector (e.g. wheel-odometry `twist.twist.linear`), rotated into the world '
            "frame by that source's latest orientation: z_w = R_wb z_b, R_w = R_wb R R_wbᵀ. "
            'Measurements before the first orientation are rejected as `no_orientation`',
        ),
        Parameter(
            'remove_gravitational_acceleration',
            Type.BOOL,
            False,
            '`sensor_msgs/msg/Imu` `linear_acceleration` fields: subtract gravity as '
            "robot_localization's `imuN_remove_gravitational_acceleration` does: a − R_wsᵀ (0, 0, "
            "9.80665) with R_ws the message's own orientation; a message without one "
            "(`orientation_covariance[0] = −1`) takes the filter's, as RL: R_bs a − R_wbᵀ (0, 0, g), "
            'R_wb of the fused roll and pitch before the step',
        ),
        Parameter(
            'mounting_rpy',
            Type.DOUBLE_ARRAY,
            (0.0, 0.0, 0.0),
            "`sensor_msgs/msg/Imu`, fields of one vector: the sensor's static mounting rotation "
            '[roll, pitch, yaw] body -> sensor (R_bs): orientation R_wb = R_ws R_bsᵀ, '
            '`angular_velocity`/`linear_acceleration` u_b = R_bs u_s (gravity removed in the sensor '
            'frame first), a message covariance R_bs C R_bsᵀ. Not set and `frame_id` a sensor frame '
            "(not `''`, `output.child_frame_id` or a world frame): the rotation of "
            '`child_frame_id` -> `frame_id` from /tf_static',
            check=lambda v: '' if len(v) == 3 else f'must be [roll, pitch, yaw], got {list(v)}',
        ),
        Parameter(
            'differential',
            Type.BOOL,
            False,
            "robot_localization's `_differential`: pose fields (of an Odometry or a "
            'PoseWithCovarianceStamped, or an Imu orientation with its `mounting_rpy`) turned into a '
            'body-velocity measurement of consecutive poses, v = R_{k−1}ᵀ (p_k − p_{k−1})/dt, '
            'ω = rpy(R_{k−1}ᵀ R_k)/dt, covariance (C_k + C_{k−1}) dt as RL gives it; `states` name the '
            'velocity states (`vx` .. `vyaw`); the first pose gives none (`differential_first`)',
        ),
        Parameter(
            'relative',
            Type.BOOL,
            False,
            "robot_localization's `_relative`: the first pose subtracted, p' = R₀ᵀ (p − p₀), "
            "R' = R₀ᵀ R (pose fields, or an Imu's orientation)",
        ),
        Parameter(
            'datum',
            Type.DOUBLE_ARRAY,
            (),
            '`sensor_msgs/msg/NavSatFix`: [latitude °, longitude °, altitude m] (WGS-84) of the local '
            "frame's origin; `[]` = the first good fix",
            check=lambda v: (
                ''
                if len(v) == 0 or (len(v) == 3 and abs(v[0]) <= 90 and abs(v[1]) <= 180)
                else f'must be [] or [latitude, longitude, altitude] in degrees and metres, got {list(v)}'
            ),
            shown_default='`[]`',
        ),
        Parameter(
            'lever_arm',
            Type.DOUBLE_ARRAY,
            (0.0, 0.0, 0.0),
            'NavSatFix: the antenna in the body frame [x, y, z] m. With a heading state (unicycle) '
            'the fix measures x + lx cos ψ − ly sin ψ, y + lx sin ψ + ly cos ψ; z − lz always (level '
            'vehicle); models without a heading take the antenna at the body origin',
            check=lambda v: '' if len(v) == 3 else f'must be [x, y, z], got {list(v)}',
        ),
        Parameter(
            'yaw_offset',
            Type.DOUBLE,
            0.0,
            'NavSatFix: rad, the world frame is ENU rotated by this about up (p = Rz(−yaw_offset) '
            "p_enu): the heading reference's yaw when facing east is −yaw_offset (an IMU reading 0 "
            "facing north: π/2), as robot_localization's navsat_transform `yaw_offset`",
        ),
    ),
)

ORIENTATION_SOURCE = Block(
    'Orientation sources',
    'orientation_source.<name>.',
    (
        Parameter('topic', Type.STRING, doc='topic whose latest orientation is used'),
        Parameter(
            'type',
            Type.STRING,
            doc='a message type with an orientation (the quaternion each gives: Message types, '
            'below)',
            choices=ORIENTATION_TYPES,
        ),
        Parameter(
            'mounting_rpy',
            Type.DOUBLE_ARRAY,
            (0.0, 0.0, 0.0),
            "the sensor's static mounting rotation relative to the body (see below); not set and "
            '`frame_id` a sensor frame: from /tf_static',
            check=lambda v: '' if len(v) == 3 else f'must be [roll, pitch, yaw], got {list(v)}',
        ),
        Parameter(
            'frame_id',
            Type.STRING,
            '',
            "the sensor frame of the source's messages (`''`: none named): with `mounting_rpy` not "
            'set, the mounting is the rotation of `output.child_frame_id` -> this frame from '
            "/tf_static (the messages' `header.frame_id` is not checked)",
        ),
        Parameter(
            'max_age',
            Type.DOUBLE,
            0.0,
            "seconds: the orientation at a measurement's stamp is slerped between the source's "
            'orientations before and after it, or the nearest one when it is not bracketed; one '
            'farther than this from the stamp is not used (`stale_orientation`); 0 = no limit',
            check=non_negative,
        ),
    ),
)

# ----------------------------------------------------------------------------- validation, node

MIN_WINDOW = 20

VALIDATION = Block(
    'Online whiteness',
    'validation.',
    (
        Parameter(
            'window',
            Type.INTEGER,
            200,
            f'samples per channel in the online window (≥ {MIN_WINDOW})',
            check=lambda v: (
                '' if v >= MIN_WINDOW else f'must be an integer >= {MIN_WINDOW}, got {v}'
            ),
        ),
        Parameter(
            'level',
            Type.DOUBLE,
            0.05,
            "family-wise level of a model's online verdict: each of its 3·C tests runs at "
            'level/(3·C) (Bonferroni)',
            check=lambda v: '' if 0.0 < v < 1.0 else f'must be in (0, 1), got {v!r}',
        ),
        Parameter(
            'lags',
            Type.INTEGER,
            0,
            'portmanteau lags m (0 = min(25, the largest integer below N/10))',
            check=non_negative,
        ),
    ),
)

RELIABILITIES = ('best_effort', 'reliable')
EXECUTORS = ('events', 'single', 'multi')


def _positive_integer(value: Any) -> str:
    return '' if value > 0 else f'must be a positive integer, got {value!r}'


NODE = Block(
    'Node',
    'node.',
    (
        Parameter(
            'sensor_timeout',
            Type.DOUBLE,
            1.0,
            "seconds without a message before that topic's diagnostic WARNs",
            check=lambda v: '' if v > 0 else f'must be a positive number, got {v!r}',
            dynamic=True,
        ),
        Parameter(
            'qos.reliability',
            Type.STRING,
            'best_effort',
            'subscriptions: `best_effort` (SensorDataQoS) or `reliable`',
            choices=RELIABILITIES,
        ),
        Parameter(
            'qos.depth',
            Type.INTEGER,
            10,
            'subscription history depth',
            check=_positive_integer,
            shown_default="SensorDataQoS's 5 / `10`",
        ),
        Parameter(
            'qos.output_depth',
            Type.INTEGER,
            10,
            'history depth of the reliable output publishers',
            check=_positive_integer,
        ),
        Parameter(
            'executor',
            Type.STRING,
            'events',
            '`events` (rclpy.experimental.EventsExecutor: kept up with 11k msgs/s here), `single` '
            '(lost messages above about 2.6k msgs/s), `multi`',
            choices=EXECUTORS,
        ),
        Parameter(
            'lifecycle',
            Type.BOOL,
            False,
            'run as a managed lifecycle node (configure: parse and build; activate: subscriptions '
            'and publishers; deactivate; cleanup)',
        ),
        Parameter(
            'diagnostics_period',
            Type.DOUBLE,
            1.0,
            'seconds between `/diagnostics` messages',
            check=lambda v: '' if v > 0 else f'must be a positive number, got {v!r}',
        ),
        Parameter(
            'backward_jump_reset',
            Type.DOUBLE,
            1.0,
            'seconds: a stamp older than the last processed one by more than this resets the bank; '
            'by less, it is rejected as `out_of_order`',
        ),
        Parameter(
            'history_length',
            Type.DOUBLE,
            0.0,
            "seconds of the bank's states and applied measurements kept: a measurement stamped "
            'before the last processed one but inside this window rolls the bank back and re-applies '
            "the later ones (as robot_localization's smooth_lagged_data); older ones are "
            '`out_of_order`. 0 = off',
            check=non_negative,
        ),
        Parameter(
            'publish_reapplied',
            Type.BOOL,
            False,
            'after a roll-back, publish every re-applied estimate in stamp order (each stamp again, '
            'now with the late measurement: the last output of each stamp is what replay gives); '
            'false: only the newest, so the outputs stay in time order',
        ),
        Parameter(
            'nis_window',
            Type.INTEGER,
            100,
            'steps in the windowed mean NIS of the model diagnostics',
            check=_positive_integer,
        ),
    ),
)

ROS_BUILTINS = ('use_sim_time', 'start_type_description_service')
"""rclpy's own parameters, which every node has."""

BLOCKS: tuple[Block, ...] = (
    BANK,
    OUTPUT,
    MODEL,
    MEASUREMENT,
    ORIENTATION_SOURCE,
    VALIDATION,
    NODE,
)
"""Every block but the model kinds' own (see :data:`MODEL_KINDS`)."""


def declaration(name: str) -> Parameter | None:
    """The declaration of a full dotted name (``model.cv.q``, ``node.qos.depth``), or None."""
    for block in BLOCKS + tuple(k.block for k in MODEL_KINDS.values()):
        head = block.prefix.split('<name>', 1)[0]
        if not name.startswith(head):
            continue
        rest = name[len(head) :]
        if '<name>' in block.prefix:
            if '.' not in rest:
                continue
            rest = rest.split('.', 1)[1]
        if rest in block:
            return block[rest]
        for p in block.parameters:
            if '.<' in p.name and rest.startswith(wildcard(p.name)):
                return p
    return None


def is_dynamic(name: str) -> bool:
    """Whether the parameter of this full name may change while the node runs."""
    decl = declaration(name)
    return decl is not None and decl.dynamic


def describe(name: str) -> str:
    """The one-line doc of a full parameter name (its ParameterDescriptor.description)."""
    decl = declaration(name)
    return decl.doc if decl is not None else 'see the README parameter tables'
