"""robot_localization's 15-state omnidirectional model as an EKF member: the kind ``omnidirectional``.

State (RL's order, ``filter_common.hpp``)::

    x = [x, y, z, roll, pitch, yaw, vx, vy, vz, vroll, vpitch, vyaw, ax, ay, az]

positions and Euler angles (Z-Y-X, R = Rz(yaw) Ry(pitch) Rx(roll)) in the world frame, velocities,
angular rates and accelerations in the body frame.  The transition is RL's ``Ekf::predict`` (ros2
branch, commit 1cb9533): with E(roll, pitch) the Euler-rate matrix

    p' = p + R(θ) (v T + a T²/2),   θ' = wrap(θ + E(θ) ω T),   v' = v + a T,   ω' = ω,   a' = a,

    E = [[1, sin r tan p, cos r tan p], [0, cos r, −sin r], [0, sin r / cos p, cos r / cos p]].

F = ∂f/∂x is the exact derivative of that f (tested against central differences).  RL's hand-written
Jacobian equals it except for one term: ∂yaw'/∂pitch, where RL has
(sin r tan p sec p · vpitch − cos r tan p sec p · vyaw) T and the derivative of its f is
(sin r tan p sec p · vpitch + cos r tan p sec p · vyaw) T (d sec p/dp = tan p sec p); the member uses
the exact one.

Process noise: ``noise_form: rl`` (RL's convention, what RL's files mean): Q = Q_cfg T, the configured
15×15 ``process_noise_covariance`` scaled by the step; ``noise_form: van_loan``: Q = ∫₀ᵀ e^{As} Q_c
e^{Aᵀs} ds with Q_c = Q_cfg as a PSD and A = ∂ẋ/∂x the continuous model's Jacobian at x̂ (ṗ = R v,
θ̇ = E ω, v̇ = a), by Van Loan's block exponential exp([[−A, Q_c], [0, Aᵀ]] T) = [[·, G₁₂], [0, G₂₂]],
Q = G₂₂ᵀ G₁₂.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numba import njit

from mm_estimator.core.ekf_kernel import wrap
from mm_estimator.core.kinds import EKF, ModelKind, register
from mm_estimator.core.parameters import Parameter, Type

STATES = (
    'x', 'y', 'z', 'roll', 'pitch', 'yaw', 'vx', 'vy', 'vz',
    'vroll', 'vpitch', 'vyaw', 'ax', 'ay', 'az',
)  # fmt: skip
N = len(STATES)
TWO_D_STATES = ('z', 'roll', 'pitch', 'vz', 'vroll', 'vpitch', 'az')
"""The states RL's ``two_d_mode`` fuses as 0 with every measurement (its ``forceTwoD``)."""
TWO_D_VARIANCE = 1e-6
"""The variance RL's ``forceTwoD`` gives those zeros."""
RL_DEFAULT_NOISE = (
    0.05, 0.05, 0.06, 0.03, 0.03, 0.06, 0.025, 0.025, 0.04, 0.01, 0.01, 0.02, 0.01, 0.01, 0.015,
)  # fmt: skip
"""RL's default ``process_noise_covariance`` diagonal (``FilterBase::reset``)."""
NOISE_FORMS = ('rl', 'van_loan')
RL, VAN_LOAN = 0, 1


@njit(cache=True)
def _rotation(r: float, p: float, y: float, S: np.ndarray) -> None:
    """R (S[0:3]) and ∂R/∂roll (S[3:6]), ∂R/∂pitch (S[6:9]), ∂R/∂yaw (S[9:12]) into S[:, 0:3]."""
    sr, cr, sp, cp, sy, cy = (
        math.sin(r),
        math.cos(r),
        math.sin(p),
        math.cos(p),
        math.sin(y),
        math.cos(y),
    )
    S[0, 0], S[0, 1], S[0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    S[1, 0], S[1, 1], S[1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    S[2, 0], S[2, 1], S[2, 2] = -sp, cp * sr, cp * cr
    S[3, 0], S[3, 1], S[3, 2] = 0.0, cy * sp * cr + sy * sr, -cy * sp * sr + sy * cr
    S[4, 0], S[4, 1], S[4, 2] = 0.0, sy * sp * cr - cy * sr, -sy * sp * sr - cy * cr
    S[5, 0], S[5, 1], S[5, 2] = 0.0, cp * cr, -cp * sr
    S[6, 0], S[6, 1], S[6, 2] = -cy * sp, cy * cp * sr, cy * cp * cr
    S[7, 0], S[7, 1], S[7, 2] = -sy * sp, sy * cp * sr, sy * cp * cr
    S[8, 0], S[8, 1], S[8, 2] = -cp, -sp * sr, -sp * cr
    S[9, 0], S[9, 1], S[9, 2] = -sy * cp, -sy * sp * sr - cy * cr, -sy * sp * cr + cy * sr
    S[10, 0], S[10, 1], S[10, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    S[11, 0], S[11, 1], S[11, 2] = 0.0, 0.0, 0.0


@njit(cache=True)
def omni_map(
    x: np.ndarray, c1: float, c2: float, f: np.ndarray, F: np.ndarray, S: np.ndarray
) -> None:
    """f = x + (R (c1 v + c2 a), c1 E ω, c1 a, 0, 0) and F = ∂f/∂x (S scratch, 15 x 15): the transition
    with c1 = T, c2 = T²/2 (angles not wrapped here); with c1 = 1, c2 = 0, F − I is the continuous
    model's Jacobian A."""
    r, p = x[3], x[4]
    _rotation(r, p, x[5], S)
    sr, cr, sp, cp = math.sin(r), math.cos(r), math.sin(p), math.cos(p)
    cpi = 1.0 / cp
    tp = sp * cpi
    wr, wp, wy = x[9], x[10], x[11]
    u0, u1, u2 = c1 * x[6] + c2 * x[12], c1 * x[7] + c2 * x[13], c1 * x[8] + c2 * x[14]
    for a in range(15):
        f[a] = x[a]
        for b in range(15):
            F[a, b] = 1.0 if a == b else 0.0
    for i in range(3):
        f[i] += S[i, 0] * u0 + S[i, 1] * u1 + S[i, 2] * u2
        for k in range(3):
            F[i, 6 + k] = c1 * S[i, k]
            F[i, 12 + k] = c2 * S[i, k]
            d = 3 * (k + 1) + i  # ∂R/∂θ_k row i
            F[i, 3 + k] = S[d, 0] * u0 + S[d, 1] * u1 + S[d, 2] * u2
        f[6 + i] += c1 * x[12 + i]
        F[6 + i, 12 + i] = c1
    # θ' = θ + c1 E ω
    f[3] += c1 * (wr + sr * tp * wp + cr * tp * wy)
    f[4] += c1 * (cr * wp - sr * wy)
    f[5] += c1 * (sr * cpi * wp + cr * cpi * wy)
    F[3, 9], F[3, 10], F[3, 11] = c1, c1 * sr * tp, c1 * cr * tp
    F[4, 10], F[4, 11] = c1 * cr, -c1 * sr
    F[5, 10], F[5, 11] = c1 * sr * cpi, c1 * cr * cpi
    F[3, 3] += c1 * (cr * tp * wp - sr * tp * wy)
    F[3, 4] = c1 * (sr * cpi * cpi * wp + cr * cpi * cpi * wy)
    F[4, 3] = c1 * (-sr * wp - cr * wy)
    F[5, 3] = c1 * (cr * cpi * wp - sr * cpi * wy)
    F[5, 4] = c1 * (sr * tp * cpi * wp + cr * tp * cpi * wy)  # RL: − cr tp cpi vyaw (README)


@njit(cache=True)
def _expm(M: np.ndarray) -> np.ndarray:
    """e^M by scaling and squaring of its Taylor series (order 18: below 1e-16 relative at ‖M/2^s‖ ≤ 0.5)."""
    n = M.shape[0]
    norm = 0.0
    for a in range(n):
        row = 0.0
        for b in range(n):
            row += abs(M[a, b])
        norm = max(norm, row)
    s = 0
    while norm > 0.5:
        norm *= 0.5
        s += 1
    A = M / 2.0**s
    E = np.eye(n)
    term = np.eye(n)
    for k in range(1, 19):
        term = term @ A / k
        E += term
    for _ in range(s):
        E = E @ E
    return E


@njit(cache=True)
def omnidirectional_fq(
    x: np.ndarray,
    T: float,
    ints: np.ndarray,
    reals: np.ndarray,
    f: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    s1: np.ndarray,
    s2: np.ndarray,
) -> None:
    """RL's f(x, T), its exact F = ∂f/∂x, and Q into f, F, Q (module docstring); ``ints`` = (noise form,),
    ``reals`` the 225 entries of Q_cfg (row-major); s1, s2 scratch 15 x 15."""
    omni_map(x, T, 0.5 * T * T, f, F, s1)
    for i in range(3, 6):
        f[i] = wrap(f[i])
    if ints[0] == VAN_LOAN:
        omni_map(x, 1.0, 0.0, np.empty(15), s2, s1)  # s2 = I + A
        M = np.zeros((30, 30))
        for a in range(15):
            for b in range(15):
                A_ab = s2[a, b] - (1.0 if a == b else 0.0)
                M[a, b] = -A_ab * T
                M[15 + b, 15 + a] = A_ab * T
                M[a, 15 + b] = reals[15 * a + b] * T
        G = _expm(M)
        for a in range(15):
            for b in range(15):
                acc = 0.0
                for e in range(15):
                    acc += G[15 + e, 15 + a] * G[e, 15 + b]
                Q[a, b] = acc
        for a in range(15):
            for b in range(a):
                v = 0.5 * (Q[a, b] + Q[b, a])
                Q[a, b] = v
                Q[b, a] = v
    else:
        for a in range(15):
            for b in range(15):
                Q[a, b] = reals[15 * a + b] * T


def process_noise_matrix(values: Any) -> np.ndarray:
    """Q_cfg from 15 (its diagonal) or 225 (row-major) numbers: ValueError naming ``process_noise``
    unless symmetric positive semi-definite."""
    v = np.asarray(tuple(values), float).reshape(-1)
    if v.size == N:
        Q = np.diag(v)
    elif v.size == N * N:
        Q = v.reshape(N, N)
    else:
        raise ValueError(
            f'process_noise must have 15 (a diagonal) or 225 (row-major 15x15) entries, got {v.size}'
        )
    if not np.isfinite(Q).all() or np.abs(Q - Q.T).max() > 1e-12 * max(1.0, np.abs(Q).max()):
        raise ValueError('process_noise must be a finite symmetric 15x15 matrix')
    if np.linalg.eigvalsh(Q).min() < -1e-12 * max(1.0, np.abs(Q).max()):
        raise ValueError('process_noise must be positive semi-definite')
    return Q


def omnidirectional_packed(spec: Mapping[str, Any]) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """ints (the noise form,), reals Q_cfg row-major (225)."""
    form = spec.get('noise_form', 'rl')
    if form not in NOISE_FORMS:
        raise ValueError(f'noise_form must be one of {list(NOISE_FORMS)}, got {form!r}')
    Q = process_noise_matrix(spec.get('process_noise', RL_DEFAULT_NOISE))
    return (NOISE_FORMS.index(form),), tuple(float(q) for q in Q.reshape(-1))


def rpy_rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (body -> world), the rotation of RL's transition."""
    S = np.empty((12, 3))
    _rotation(roll, pitch, yaw, S)
    return S[:3].copy()


def force_two_d(
    states: Sequence[str], z: np.ndarray, R: np.ndarray
) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """RL's ``forceTwoD``: the rows of a measurement on :data:`TWO_D_STATES` dropped (with their
    covariances), and those states measured as 0 with variance :data:`TWO_D_VARIANCE`, uncorrelated:
    (states', z', R')."""
    keep = [i for i, s in enumerate(states) if s not in TWO_D_STATES]
    k = len(keep)
    z2 = np.zeros(k + len(TWO_D_STATES))
    z2[:k] = np.asarray(z, float)[keep]
    R2 = np.zeros((len(z2), len(z2)))
    R2[:k, :k] = np.asarray(R, float)[np.ix_(keep, keep)]
    for i in range(k, len(z2)):
        R2[i, i] = TWO_D_VARIANCE
    return tuple(states[i] for i in keep) + TWO_D_STATES, z2, R2


OMNIDIRECTIONAL = register(
    ModelKind(
        'omnidirectional',
        "robot_localization's 15-state model as an EKF (section Coming from robot_localization)",
        (
            Parameter(
                'process_noise',
                Type.DOUBLE_ARRAY,
                RL_DEFAULT_NOISE,
                "RL's `process_noise_covariance`: 15 numbers (its diagonal) or 225 (the 15x15 "
                'matrix, row-major), symmetric positive semi-definite',
                shown_default="RL's default diagonal",
            ),
            Parameter(
                'noise_form',
                Type.STRING,
                'rl',
                "`rl` (Q = process_noise · dt, RL's convention) or `van_loan` (process_noise as the "
                "PSD of the continuous model linearised at the estimate, Van Loan's exact integral)",
                choices=NOISE_FORMS,
            ),
        ),
        ekf=EKF(
            omnidirectional_fq,
            lambda s: STATES,
            omnidirectional_packed,
            angles=('roll', 'pitch', 'yaw'),
        ),
        example={'process_noise': RL_DEFAULT_NOISE, 'noise_form': 'rl'},
    )
)
