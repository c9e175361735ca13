"""The toy kinds of the tests, each declared once, here (not a test module).

``heading_hold`` (an EKF kind): a vehicle that keeps its heading, states x, y, yaw, v: its parameters,
packed parameters, derived quantities with their gradients, angle state and compiled transition.
``damped_velocity`` (a linear kind): per axis a position and a velocity that decays with time constant
τ, dv = −v/τ dt + dw: its parameters, packed parameters and compiled F(T), Q(T) (no kernel edit).
:func:`register` registers both (idempotent) and :func:`unregister` removes them again.  It is loaded the way a user's kinds are: as an
extension (``extensions: ['toy_kind:register']``, :mod:`mm_estimator.config.extensions`), which is how
the node's subprocess in test/test_model_kinds.py finds it; the tests' fixture calls :func:`register`.
"""

from __future__ import annotations

import math

from numba import njit

from mm_estimator.core import dispatch
from mm_estimator.core.kinds import EKF, KINDS, Linear, ModelKind, derived_quantity
from mm_estimator.core.parameters import Parameter, Type, non_negative, positive

NAME = 'heading_hold'
LINEAR = 'damped_velocity'


@njit(cache=True)
def heading_hold_fq(x, T, ints, reals, f, F, Q, s1, s2):  # noqa: ANN001, ANN201
    """f = [x + v T cos ψ, y + v T sin ψ, ψ, v]; Q = diag(q_v T³/3, q_v T³/3, q_ψ T, q_v T) with
    (q_ψ, q_v) = reals and the speed's slot ints[0]."""
    iv = ints[0]
    psi, v = x[2], x[iv]
    c, s = math.cos(psi), math.sin(psi)
    for a in range(4):
        f[a] = x[a]
        for b in range(4):
            F[a, b] = 1.0 if a == b else 0.0
            Q[a, b] = 0.0
    f[0] += v * T * c
    f[1] += v * T * s
    F[0, 2], F[0, iv] = -v * T * s, T * c
    F[1, 2], F[1, iv] = v * T * c, T * s
    Q[0, 0] = Q[1, 1] = reals[1] * T**3 / 3.0
    Q[2, 2] = reals[0] * T
    Q[iv, iv] = reals[1] * T


@njit(cache=True)
def along_track(x, k, a, b, g):  # noqa: ANN001, ANN201
    """v cos ψ (ψ = x_k, v = x_{k+1}): ∇ = (−v sin ψ, cos ψ)."""
    g[k], g[k + 1] = -x[k + 1] * math.sin(x[k]), math.cos(x[k])
    return x[k + 1] * math.cos(x[k])


@njit(cache=True)
def cross_track(x, k, a, b, g):  # noqa: ANN001, ANN201
    """v sin ψ: ∇ = (v cos ψ, sin ψ)."""
    g[k], g[k + 1] = x[k + 1] * math.cos(x[k]), math.sin(x[k])
    return x[k + 1] * math.sin(x[k])


def _toy_packed(spec):  # noqa: ANN001, ANN202
    q = (float(spec['q_yaw']), float(spec['q_v']))
    if min(q) < 0:
        raise ValueError(f'q_yaw and q_v must be >= 0, got {q}')
    return (3,), q


def toy_declaration():  # noqa: ANN201
    """The toy kind, and its derived quantities (registered here)."""
    vx, vy = derived_quantity('toy_vx', along_track), derived_quantity('toy_vy', cross_track)
    return ModelKind(
        NAME,
        'a toy EKF kind of the tests: a vehicle that keeps its heading, states `[x, y, yaw, v]`',
        (
            Parameter(
                'q_yaw', Type.DOUBLE, 0.01, 'PSD of the heading random walk', check=non_negative
            ),
            Parameter('q_v', Type.DOUBLE, doc='PSD of the speed random walk', check=non_negative),
        ),
        ekf=EKF(
            heading_hold_fq,
            lambda s: ('x', 'y', 'yaw', 'v'),
            _toy_packed,
            {'vx': (vx, 2), 'vy': (vy, 2)},
            angles=('yaw',),
        ),
        example={'q_yaw': 0.02, 'q_v': 0.5},
    ), (vx, vy)


@njit(cache=True)
def damped_velocity_fq(T, ints, reals, F, Q):  # noqa: ANN001, ANN201
    """Per axis a (of na = ints[0]; position a, velocity na + a), with e = exp(−T/τ), (τ, q) = reals:
    F = [[1, τ (1 − e)], [0, e]],  Q = q [[τ³ (T/τ − 2 (1 − e) + (1 − e²)/2), τ² (1 − e)²/2],
    [τ² (1 − e)²/2, τ (1 − e²)/2]] (Van Loan's of A = [[0, 1], [0, −1/τ]], Q_c = diag(0, q))."""
    na = ints[0]
    tau, q = reals[0], reals[1]
    e = math.exp(-T / tau)
    u = -math.expm1(-T / tau)  # 1 − e without cancellation
    u2 = -math.expm1(-2.0 * T / tau)  # 1 − e²
    for a in range(2 * na):
        for b in range(2 * na):
            F[a, b] = 0.0
            Q[a, b] = 0.0
    for a in range(na):
        v = na + a
        F[a, a] = 1.0
        F[a, v] = tau * u
        F[v, v] = e
        Q[a, a] = q * tau**3 * (T / tau - 2.0 * u + 0.5 * u2)
        Q[a, v] = Q[v, a] = q * tau * tau * 0.5 * u * u
        Q[v, v] = q * tau * 0.5 * u2


def _damped_states(spec):  # noqa: ANN001, ANN202
    axes = tuple(spec['axes'])
    return axes + tuple('v' + a for a in axes)


def _damped_packed(spec):  # noqa: ANN001, ANN202
    if not spec['tau'] > 0 or not spec['q'] >= 0:
        raise ValueError(f'tau must be > 0 and q >= 0, got {spec["tau"]}, {spec["q"]}')
    return (len(tuple(spec['axes'])),), (float(spec['tau']), float(spec['q']))


def damped_declaration() -> ModelKind:
    """The toy linear kind."""
    return ModelKind(
        LINEAR,
        'a toy linear kind of the tests: per axis a velocity decaying with time constant τ',
        (
            Parameter('axes', Type.STRING_ARRAY, ('x',), 'position names; velocities `v<axis>`'),
            Parameter(
                'tau', Type.DOUBLE, doc='time constant τ of the velocity (s)', check=positive
            ),
            Parameter('q', Type.DOUBLE, doc='PSD of the velocity noise', check=non_negative),
        ),
        linear=Linear(damped_velocity_fq, _damped_states, _damped_packed),
        example={'axes': ('x', 'y'), 'tau': 2.0, 'q': 0.3},
    )


_derived: tuple[dispatch.Compiled, ...] = ()


def register() -> ModelKind:
    """Register the toy kinds (nothing to do for one registered); returns the EKF kind."""
    global _derived
    if LINEAR not in KINDS:
        KINDS.register(damped_declaration())
    if NAME in KINDS:
        return KINDS[NAME]
    decl, _derived = toy_declaration()
    return KINDS.register(decl)


def unregister() -> None:
    """Remove the toy kinds and the EKF kind's derived quantities (their codes become unknown)."""
    global _derived
    for name in (NAME, LINEAR):
        if name in KINDS:
            KINDS.unregister(name)
    for d in _derived:
        dispatch.remove(d)
    _derived = ()
