"""The built-in model kinds, each declared once (:class:`~mm_estimator.core.kinds.ModelKind`), in the
README's order: the kinematic kinds, the coordinated turn, the EKF members (unicycle, constant_turn,
their compiled motion in :mod:`mm_estimator.core.vehicle_dynamics`), the linear and augmented linear
kinds (the augmentation itself is made by the configuration).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from mm_estimator.core.augmented_linear import FILTERS, PRESETS
from mm_estimator.core.kinds import EKF, ModelKind, register
from mm_estimator.core.models import (
    MotionModel,
    coordinated_turn_model,
    kinematic_model,
    linear_model,
)
from mm_estimator.core.parameters import Parameter, Type, non_negative
from mm_estimator.core.vehicle_dynamics import (
    COURSE,
    SPEED,
    VX,
    VY,
    constant_turn_fq,
    unicycle_fq,
)


def _kinematic(kind: str) -> Callable[[str, Mapping[str, Any]], MotionModel]:
    return lambda n, s: kinematic_model(n, kind, s['axes'], s['q'])


def unicycle_states(gyro_bias: bool, vertical: bool, wheel_slip: bool = False) -> tuple[str, ...]:
    return (
        ('x', 'y', 'yaw', 'v', 'wz')
        + (('gyro_bias_z',) if gyro_bias else ())
        + (('z', 'vz') if vertical else ())
        + (('wheel_slip',) if wheel_slip else ())
    )


def unicycle_noise(
    q: Sequence[float],
    q_bias: float,
    q_z: float,
    gyro_bias: bool,
    vertical: bool,
    wheel_slip: bool = False,
    q_slip: float = 0.0,
) -> tuple[tuple[float, ...], int]:
    """(diagonal of Q_c, slot of z or −1) of the unicycle: q_v, q_ω on v, ω; q_b on the gyro bias, q_z on
    v_z, q_slip on the wheel slip (:func:`mm_estimator.core.vehicle_dynamics.unicycle_fq` gives f, F, Q)."""
    n = len(unicycle_states(gyro_bias, vertical, wheel_slip))
    qc = [0.0] * n
    if wheel_slip:  # the last state: a random walk
        qc[n - 1] = q_slip
    qc[3], qc[4] = float(q[0]), float(q[1])
    iz = 5 + int(gyro_bias)
    if gyro_bias:
        qc[5] = q_bias
    if vertical:
        qc[iz + 1] = q_z
    return tuple(float(v) for v in qc), iz if vertical else -1


def unicycle_packed(spec: Mapping[str, Any]) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """The unicycle's packed parameters: ints (the slot of z or −1,), reals the diagonal of Q_c (n)."""
    q = tuple(float(v) for v in spec['q'])
    if len(q) != 2 or min(q) < 0:
        raise ValueError(
            f'q must be [q_v, q_wz] (PSDs of the forward and yaw accelerations, >= 0), got {list(q)}'
        )
    q_bias, q_z, q_slip = (float(spec.get(k, 0.0)) for k in ('q_bias', 'q_z', 'q_slip'))
    if q_bias < 0 or q_z < 0 or q_slip < 0:
        raise ValueError(
            f'q_bias, q_z and q_slip are PSDs and must be >= 0, got {q_bias}, {q_z}, {q_slip}'
        )
    qc, iz = unicycle_noise(q, q_bias, q_z, bool(spec.get('gyro_bias', False)),
                            bool(spec.get('vertical', False)), bool(spec.get('wheel_slip', False)),
                            q_slip)  # fmt: skip
    return (iz,), qc


def _turn_states(axes: Sequence[str]) -> tuple[str, ...]:
    axes = tuple(axes)
    if len(axes) != 2:
        raise ValueError(f'a constant turn is 2-D: axes must name two positions, got {list(axes)}')
    return (axes[0], axes[1], 'v' + axes[0], 'v' + axes[1], 'wz')


def constant_turn_packed(spec: Mapping[str, Any]) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """The constant turn's packed parameters: no ints, reals (q, q_ω)."""
    q, q_turn = float(spec['q']), float(spec['q_turn'])
    if q < 0 or q_turn < 0:
        raise ValueError(f'q and q_turn are PSDs and must be >= 0, got {q}, {q_turn}')
    return (), (q, q_turn)


def _axes(default: tuple[str, ...]) -> Parameter:
    return Parameter(
        'axes',
        Type.STRING_ARRAY,
        default,
        '1 to 3 position names. Velocities are named `v<axis>` and accelerations `a<axis>`; the '
        'state order is positions, then velocities, then accelerations, e.g. '
        '`[x, y, vx, vy, ax, ay]`'
        if len(default) == 1
        else 'the two position names; the states are `[x, y, vx, vy]` for axes `[x, y]`',
    )


def _q(what: str, per_axis: bool = True) -> Parameter:
    if not per_axis:
        return Parameter(
            'q',
            Type.DOUBLE,
            doc=f'continuous white-noise PSD driving the {what}; discretised exactly',
            check=non_negative,
        )
    return Parameter(
        'q',
        Type.DOUBLE_OR_ARRAY,
        doc=f'continuous white-noise PSD driving the {what}, one for all axes or one per axis '
        '(`q: [qx, qy, qz]`, in the order of `axes`); discretised exactly',
        check=_non_negative_each,
    )


def _non_negative_each(value: Any) -> str:
    values = value if isinstance(value, tuple) else (value,)
    return '' if all(v >= 0 for v in values) else f'must be >= 0, got {value!r}'


for _kind, _what, _doc in (
    ('constant_position', 'velocity', 'random walk of the positions'),
    ('constant_velocity', 'acceleration', 'white-noise acceleration'),
    ('constant_acceleration', 'jerk', 'white-noise jerk'),
):
    register(
        ModelKind(
            _kind,
            _doc,
            (_axes(('x',)), _q(_what)),
            _kinematic(_kind),
            example={'axes': ('x', 'y'), 'q': 0.1},
        )
    )

register(
    ModelKind(
        'coordinated_turn',
        'known turn rate ω: states `[x, y, vx, vy]`, dv = ω J v dt + dw',
        (
            _axes(('x', 'y')),
            _q('acceleration', per_axis=False),
            Parameter('turn_rate', Type.DOUBLE, doc='known turn rate ω in rad/s (+ left)'),
        ),
        lambda n, s: coordinated_turn_model(n, s['axes'], s['turn_rate'], s['q']),
        example={'axes': ('x', 'y'), 'q': 0.1, 'turn_rate': 0.3},
    )
)

UNICYCLE = register(
    ModelKind(
        'unicycle',
        'a planar vehicle run as an EKF: states `[x, y, yaw, v, wz]` (+ `gyro_bias_z`, + `z, vz`, '
        '+ `wheel_slip`), '
        'v the horizontal forward speed, wz the yaw rate; derives the world-frame velocity `vx`, `vy`',
        (
            Parameter(
                'q',
                Type.DOUBLE_ARRAY,
                doc='[q_v, q_wz]: white-noise PSDs of the forward acceleration (m²/s³) and of the yaw '
                'acceleration (rad²/s³)',
                check=lambda v: (
                    ''
                    if len(v) == 2 and min(v) >= 0
                    else f'must be [q_v, q_wz], both >= 0, got {v}'
                ),
            ),
            Parameter(
                'gyro_bias',
                Type.BOOL,
                False,
                'add the state `gyro_bias_z` (a random walk): measure a gyro with '
                '`states: ["wz + gyro_bias_z"]`',
            ),
            Parameter(
                'q_bias',
                Type.DOUBLE,
                0.0,
                'PSD of the gyro bias random walk (rad²/s³)',
                check=non_negative,
            ),
            Parameter(
                'vertical',
                Type.BOOL,
                False,
                'add the states `z, vz` (constant vertical velocity, white-noise acceleration of PSD '
                '`q_z`): robots on slopes',
            ),
            Parameter(
                'q_z',
                Type.DOUBLE,
                0.0,
                'PSD of the vertical acceleration (m²/s³)',
                check=non_negative,
            ),
            Parameter(
                'wheel_slip',
                Type.BOOL,
                False,
                'add the state `wheel_slip` (a random walk): the wheel speed minus the true speed; '
                'measure the wheels with `states: ["v + wheel_slip"]`, and a model without it (no slip) '
                'takes them at their word',
            ),
            Parameter(
                'q_slip',
                Type.DOUBLE,
                0.0,
                'PSD of the wheel slip random walk (m²/s³)',
                check=non_negative,
            ),
        ),
        ekf=EKF(
            unicycle_fq,
            lambda s: unicycle_states(
                s.get('gyro_bias', False), s.get('vertical', False), s.get('wheel_slip', False)
            ),  # fmt: skip
            unicycle_packed,
            {'vx': (VX, 2), 'vy': (VY, 2)},
            angles=('yaw',),
        ),
        example={
            'q': (0.3, 0.05),
            'gyro_bias': True,
            'q_bias': 1e-4,
            'vertical': True,
            'q_z': 0.01,
        },
    )
)


CONSTANT_TURN = register(
    ModelKind(
        'constant_turn',
        'the coordinated turn with the turn rate as a state, run as an EKF: states '
        '`[x, y, vx, vy, wz]`; derives the speed `v` and the course `yaw` = atan2(vy, vx)',
        (
            _axes(('x', 'y')),
            _q('acceleration', per_axis=False),
            Parameter(
                'q_turn',
                Type.DOUBLE,
                doc='white-noise PSD of the turn acceleration dω/dt (rad²/s³)',
                check=non_negative,
            ),
        ),
        ekf=EKF(
            constant_turn_fq,
            lambda s: _turn_states(s.get('axes', ('x', 'y'))),
            constant_turn_packed,
            {'v': (SPEED, 2), 'yaw': (COURSE, 2)},
            angles=('yaw',),
        ),
        example={'axes': ('x', 'y'), 'q': 0.2, 'q_turn': 0.01},
    )
)


LINEAR_PARAMETERS = (
    Parameter('states', Type.STRING_ARRAY, doc='ordered state names of the linear model'),
    Parameter(
        'time',
        Type.STRING,
        'continuous',
        '`continuous` (A, Q_c: dx = A x dt + dw with E[dw dwᵀ] = Q_c dt, discretised exactly for '
        "each step's dt by matrix exponential and Van Loan) or `discrete` (F, Q applied once per "
        'measurement, whatever dt is)',
        choices=('continuous', 'discrete'),
    ),
    Parameter(
        'parameter_names',
        Type.STRING_ARRAY,
        (),
        "named parameters of the model's expressions (what `mm-estimator fit` estimates)",
    ),
    Parameter('parameter_values', Type.DOUBLE_ARRAY, (), 'the values of `parameter_names`'),
    Parameter(
        'A',
        Type.ENTRIES,
        doc='continuous-time system matrix, n×n row-major. Entries are numbers, or strings with '
        'arithmetic expressions of `parameter_names` (and `sqrt exp log sin cos tan pi e`), e.g. '
        '`["0", "1", "-k/m", "-c/m"]`. An expression has at most 500 characters and numbers up to '
        '1e300, and is evaluated in floating point (so `9**9**9` overflows at once). Every entry '
        'must evaluate to a finite real number: a division by zero, an overflow, a math domain '
        'error or a non-finite entry (`.inf`, `"1e400"`) exits 2 naming the entry '
        "(`model.<m>.A[2] = '-k/m'`) and the parameter values",
        shown_default='required (`time: continuous`)',
    ),
    Parameter(
        'Q_c',
        Type.ENTRIES,
        doc='continuous-time process noise PSD, n×n row-major (numbers or expressions)',
        shown_default='required (`time: continuous`)',
    ),
    Parameter(
        'F',
        Type.ENTRIES,
        doc='discrete transition matrix, n×n row-major (numbers or expressions)',
        shown_default='required (`time: discrete`)',
    ),
    Parameter(
        'Q',
        Type.ENTRIES,
        doc='discrete process noise covariance, n×n row-major (numbers or expressions)',
        shown_default='required (`time: discrete`)',
    ),
)


def linear_spec(values: Mapping[str, Any]) -> dict[str, Any]:
    """The spec of :func:`mm_estimator.core.models.linear_model` from a linear block's values."""
    keys = ('A', 'Q_c') if values['time'] == 'continuous' else ('F', 'Q')
    spec = {k: values[k] for k in ('states', 'time', 'parameter_names', 'parameter_values')}
    spec.update({k: values[k] for k in keys})
    return spec


register(
    ModelKind(
        'linear',
        'a linear model given by its matrices',
        LINEAR_PARAMETERS,
        linear_model,
        linear_spec,
        example={
            'states': ('x', 'vx'),
            'time': 'continuous',
            'parameter_names': ('c',),
            'parameter_values': (0.5,),
            'A': [0, 1, 0, '-c'],
            'Q_c': [0, 0, 0, 0.1],
        },
    )
)

AUGMENTED_PARAMETERS = (
    Parameter(
        'estimate',
        Type.STRING_ARRAY,
        doc='names from `parameter_names` to estimate; each must enter A/Q_c (or F/Q)',
    ),
    Parameter(
        'filter',
        Type.STRING,
        'ukf',
        '`ukf` (unscented, α = 1, β = 2, κ = 0) or `ekf`',
        choices=FILTERS,
    ),
    Parameter(
        'parameter_model.<θ>',
        Type.STRING,
        'constant',
        "the lecture's presets: `constant` (A = I, Σ = 0: unknown but constant), `random_walk` "
        '(A = I, Var ν = σ² dt: varying freely), `bounded` (A = e^(−dt/τ) < I towards the '
        'configured value: varying within a range)',
        choices=PRESETS,
    ),
    Parameter(
        'parameter_variance.<θ>',
        Type.DOUBLE,
        doc='Π, the initial variance',
        shown_default='θ₀² (1 if θ₀ = 0)',
    ),
    Parameter(
        'parameter_noise.<θ>',
        Type.DOUBLE,
        0.0,
        'σ², noise density in θ²/s; > 0 for `random_walk` and `bounded`',
    ),
    Parameter(
        'parameter_time_constant.<θ>',
        Type.DOUBLE,
        doc='τ in s (`bounded` only); the stationary std is σ√(τ/2)',
        shown_default='—',
    ),
)

register(
    ModelKind(
        'augmented_linear',
        'a `linear` model (all its keys) whose `estimate` parameters are states, filtered by a UKF or '
        'EKF',
        LINEAR_PARAMETERS + AUGMENTED_PARAMETERS,
        linear_model,
        linear_spec,
    )
)


def unicycle_model(
    name: str,
    q: Sequence[float],
    gyro_bias: bool = False,
    q_bias: float = 0.0,
    vertical: bool = False,
    q_z: float = 0.0,
    wheel_slip: bool = False,
    q_slip: float = 0.0,
) -> Any:
    """The unicycle (states :func:`unicycle_states`), derived world-frame velocity ``vx``, ``vy``.

    ``wheel_slip`` adds the state ``wheel_slip``, a random walk (PSD ``q_slip``): the wheel speed
    minus the true speed, measured with ``states: ["v + wheel_slip"]``."""
    spec = {
        'q': tuple(float(v) for v in q),
        'gyro_bias': gyro_bias,
        'q_bias': q_bias,
        'vertical': vertical,
        'q_z': q_z,
        'wheel_slip': wheel_slip,
        'q_slip': q_slip,
    }
    return UNICYCLE.build(name, spec)


def constant_turn_model(name: str, axes: Sequence[str], q: float, q_turn: float) -> Any:
    """The coordinated turn with ω as a state: [x, y, vx, vy, wz]; derived speed ``v`` and course ``yaw``."""
    return CONSTANT_TURN.build(name, {'axes': tuple(axes), 'q': q, 'q_turn': q_turn})
