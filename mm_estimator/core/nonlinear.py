"""Nonlinear models run as extended Kalman filters (EKF) with analytic Jacobians, and general measurements.

Models
------
``unicycle``: a planar vehicle with its heading and turn rate as states, x = [x, y, yaw, v, wz]
(+ ``gyro_bias_z`` with a gyro bias, + ``z, vz`` with a vertical channel, + ``wheel_slip``, a random
walk of PSD q_slip, the wheel speed's excess over v).  v is the horizontal
forward speed (body frame), wz the yaw rate.  Continuous time: ẋ = v cos ψ, ẏ = v sin ψ, ψ̇ = ω,
v̇ = w_v, ω̇ = w_ω, ḃ = w_b, ż = v_z, v̇_z = w_z (white noises of PSD q_v, q_ω, q_b, q_z).  Over a step
of T seconds with v and ω constant, exactly (the constant turn rate and velocity model):

    Δx = v T cos(ψ + h) sinc h,   Δy = v T sin(ψ + h) sinc h,   h = ωT/2,   ψ' = ψ + ωT

(sin(ψ + ωT) − sin ψ = 2 cos(ψ + h) sin h: no cancellation as ω → 0).

``constant_turn``: the coordinated turn with the turn rate as a state, x = [x, y, vx, vy, wz]:
[x, y]' = [x, y] + Φ(ω, T) v,  v' = R(ωT) v,  ω' = ω, with Φ and R those of
:func:`mm_estimator.core.models.coordinated_turn_fq`.

Linearisation
-------------
The EKF predicts the mean through the exact discrete map, x̂⁻ = f(x̂, T), and the covariance through
its Jacobian F = ∂f/∂x at x̂ (analytic, tested against central differences):
P⁻ = F P Fᵀ + Q.  The unicycle's Q is Van Loan's integral for the continuous model linearised at x̂,
Q = ∫_0^T e^{As} Q_c e^{Aᵀs} ds with A = ∂f_c/∂x; A³ = 0 (ω → ψ → position), so e^{As} = I + As + A²s²/2
and the integral has a closed form (:func:`nilpotent_van_loan`).  The constant turn's Q is the
coordinated turn's Q at ω̂ beside q_ω T for ω (the standard approximation: the turn-rate noise's
effect on position within one step is neglected).  A measurement row is a linear combination of
quantities — states, or quantities a model derives from its states (the unicycle's world-frame
velocity ``vx = v cos ψ``, the constant turn's speed ``v = |v|`` and course ``yaw = atan2(vy, vx)``) —
so h(x) = Σ c_q q(x) with Jacobian H = Σ c_q ∇q(x), and the update is

    ỹ = z − h(x̂⁻) (angles wrapped to [−π, π)),  S = H P⁻ Hᵀ + R,  K = P⁻ Hᵀ S⁻¹,
    x̂ = x̂⁻ + K ỹ,  P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ,
    log p(ỹ|m) = log N(ỹ; 0, S) = −½ (m log 2π + log|S| + ỹᵀ S⁻¹ ỹ).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mm_estimator.core.models import MotionModel, coordinated_turn_fq

LOG_2PI = math.log(2.0 * math.pi)
Transition = Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""x, T -> (f(x, T), F = ∂f/∂x, Q)."""
Derived = Callable[[np.ndarray], tuple[float, np.ndarray]]
"""x -> (q(x), ∇q(x)) of a quantity derived from the states."""
NONLINEAR_KINDS = ('unicycle', 'constant_turn')


def wrap(a: float) -> float:
    """a wrapped to [−π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# ----------------------------------------------------------------------------- series without cancellation

_G_SERIES = [
    (-1) ** m * (1 / math.factorial(2 * m + 2) - 1 / math.factorial(2 * m + 3)) for m in range(9)
][::-1]
_K_SERIES = [
    (-1) ** m * (1 / math.factorial(2 * m + 1) - 1 / math.factorial(2 * m + 2)) for m in range(9)
][::-1]


def _horner(coefs: Sequence[float], x2: float) -> float:
    acc = 0.0
    for c in coefs:
        acc = acc * x2 + c
    return acc


def sinc(x: float) -> float:
    """sin x / x (1 at 0)."""
    return math.sin(x) / x if x != 0.0 else 1.0


def g_series(x: float) -> float:
    """g(x) = (sin x − x cos x)/x³ = Σ_m (−1)^m x^{2m} (1/(2m+2)! − 1/(2m+3)!); d(sinc x)/dx = −x g(x)."""
    if abs(x) >= 1.0:
        return (math.sin(x) - x * math.cos(x)) / x**3
    return _horner(_G_SERIES, x * x)


def k_series(x: float) -> float:
    """k(x) = (x sin x − 1 + cos x)/x² = Σ_m (−1)^m x^{2m} (1/(2m+1)! − 1/(2m+2)!); d((1 − cos x)/x)/dx = k(x)."""
    if abs(x) >= 1.0:
        return (x * math.sin(x) - 1.0 + math.cos(x)) / (x * x)
    return _horner(_K_SERIES, x * x)


def nilpotent_van_loan(A: np.ndarray, Qc: np.ndarray, T: float) -> np.ndarray:
    """Q = ∫_0^T e^{As} Q_c e^{Aᵀs} ds for A³ = 0: e^{As} = Σ_{i≤2} Aⁱ sⁱ/i!, so
    Q = Σ_{i,j≤2} Aⁱ Q_c (Aʲ)ᵀ T^{i+j+1} / ((i+j+1) i! j!)."""
    powers = [np.eye(A.shape[0]), A, A @ A]
    Q = np.zeros_like(Qc)
    fact = (1.0, 1.0, 2.0)
    for i in range(3):
        left = powers[i] @ Qc
        for j in range(3):
            p = i + j + 1
            Q += (left @ powers[j].T) * (T**p / (p * fact[i] * fact[j]))
    out: np.ndarray = 0.5 * (Q + Q.T)
    return out


# ----------------------------------------------------------------------------- the models


@dataclass(frozen=True)
class NonlinearModel(MotionModel):
    """A model filtered by an EKF: ``transition(x, T)`` gives f, its Jacobian and Q; ``derived`` the quantities
    it derives from its states (name -> x -> (value, gradient)); ``angles`` the states and derived
    quantities that are angles (wrapped to [−π, π))."""

    transition: Transition | None = None
    derived: Mapping[str, Derived] = field(default_factory=dict)
    angles: tuple[str, ...] = ()

    def quantities(self) -> tuple[str, ...]:
        """States, then derived quantities."""
        return self.states + tuple(d for d in self.derived if d not in self.states)

    def step(self, x: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        assert self.transition is not None
        return self.transition(x, T)


def _linearised(
    transition: Transition, x0: np.ndarray
) -> Callable[[float], tuple[np.ndarray, np.ndarray]]:
    """F(T), Q(T) of the model linearised at x0 (what the MotionModel interface offers)."""

    def discretise(T: float) -> tuple[np.ndarray, np.ndarray]:
        _, F, Q = transition(x0, T)
        return F, Q

    return discretise


def unicycle_states(gyro_bias: bool, vertical: bool, wheel_slip: bool = False) -> tuple[str, ...]:
    return (
        ('x', 'y', 'yaw', 'v', 'wz')
        + (('gyro_bias_z',) if gyro_bias else ())
        + (('z', 'vz') if vertical else ())
        + (('wheel_slip',) if wheel_slip else ())
    )


def unicycle_transition(
    q: Sequence[float],
    q_bias: float,
    q_z: float,
    gyro_bias: bool,
    vertical: bool,
    wheel_slip: bool = False,
    q_slip: float = 0.0,
) -> Transition:
    """The unicycle's f(x, T), F = ∂f/∂x and Q (see the module docstring).

    With h = ωT/2, c = ψ + h, s = sinc h, s' = ds/dh = −h g(h):
      ∂Δx/∂ψ = −Δy, ∂Δy/∂ψ = Δx, ∂Δx/∂v = T cos c s, ∂Δy/∂v = T sin c s,
      ∂Δx/∂ω = v T (T/2) (−sin c s + cos c s'), ∂Δy/∂ω = v T (T/2) (cos c s + sin c s'), ∂ψ'/∂ω = T.
    """
    n = len(unicycle_states(gyro_bias, vertical, wheel_slip))
    qc = np.zeros((n, n))
    if wheel_slip:  # the last state: a random walk
        qc[n - 1, n - 1] = q_slip
    qc[3, 3], qc[4, 4] = float(q[0]), float(q[1])
    iz = 5 + int(gyro_bias)
    if gyro_bias:
        qc[5, 5] = q_bias
    if vertical:
        qc[iz + 1, iz + 1] = q_z

    def transition(x: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        psi, v, w = float(x[2]), float(x[3]), float(x[4])
        h = 0.5 * w * T
        s = sinc(h)
        ds = -h * g_series(h)
        c = psi + h
        cc, sc = math.cos(c), math.sin(c)
        dx, dy = v * T * cc * s, v * T * sc * s
        f = np.array(x, float)
        f[0] += dx
        f[1] += dy
        f[2] = wrap(psi + w * T)
        F = np.eye(n)
        F[0, 2], F[1, 2] = -dy, dx
        F[0, 3], F[1, 3] = T * cc * s, T * sc * s
        F[0, 4] = v * T * 0.5 * T * (-sc * s + cc * ds)
        F[1, 4] = v * T * 0.5 * T * (cc * s + sc * ds)
        F[2, 4] = T
        A = np.zeros((n, n))  # ∂f_c/∂x at x̂ (A³ = 0)
        cp, sp = math.cos(psi), math.sin(psi)
        A[0, 2], A[0, 3], A[1, 2], A[1, 3], A[2, 4] = -v * sp, cp, v * cp, sp, 1.0
        if vertical:
            f[iz] += T * float(x[iz + 1])
            F[iz, iz + 1] = T
            A[iz, iz + 1] = 1.0
        return f, F, nilpotent_van_loan(A, qc, T)

    return transition


def _unicycle_vx(x: np.ndarray) -> tuple[float, np.ndarray]:
    """vx = v cos ψ (world frame); ∇ = (∂/∂ψ, ∂/∂v) = (−v sin ψ, cos ψ)."""
    g = np.zeros(len(x))
    c, s = math.cos(x[2]), math.sin(x[2])
    g[2], g[3] = -x[3] * s, c
    return float(x[3] * c), g


def _unicycle_vy(x: np.ndarray) -> tuple[float, np.ndarray]:
    """vy = v sin ψ (world frame); ∇ = (v cos ψ, sin ψ)."""
    g = np.zeros(len(x))
    c, s = math.cos(x[2]), math.sin(x[2])
    g[2], g[3] = x[3] * c, s
    return float(x[3] * s), g


def unicycle_model(
    name: str,
    q: Sequence[float],
    gyro_bias: bool = False,
    q_bias: float = 0.0,
    vertical: bool = False,
    q_z: float = 0.0,
    wheel_slip: bool = False,
    q_slip: float = 0.0,
) -> NonlinearModel:
    """The unicycle (states :func:`unicycle_states`), derived world-frame velocity ``vx``, ``vy``.

    ``wheel_slip`` adds the state ``wheel_slip``, a random walk (PSD ``q_slip``): the wheel speed
    minus the true speed, measured with ``states: ["v + wheel_slip"]`` (a model without it takes the
    wheels at their word)."""
    q = tuple(float(v) for v in q)
    if len(q) != 2 or min(q) < 0:
        raise ValueError(
            f'q must be [q_v, q_wz] (PSDs of the forward and yaw accelerations, >= 0), got {list(q)}'
        )
    if q_bias < 0 or q_z < 0 or q_slip < 0:
        raise ValueError(
            f'q_bias, q_z and q_slip are PSDs and must be >= 0, got {q_bias}, {q_z}, {q_slip}'
        )
    states = unicycle_states(gyro_bias, vertical, wheel_slip)
    n = len(states)
    tr = unicycle_transition(q, q_bias, q_z, gyro_bias, vertical, wheel_slip, q_slip)
    spec = {
        'q': q,
        'gyro_bias': gyro_bias,
        'q_bias': q_bias,
        'vertical': vertical,
        'q_z': q_z,
        'wheel_slip': wheel_slip,
        'q_slip': q_slip,
    }
    return NonlinearModel(
        name,
        'unicycle',
        states,
        _linearised(tr, np.zeros(n)),
        np.zeros(n),
        100.0 * np.eye(n),
        spec=spec,
        transition=tr,
        derived={'vx': _unicycle_vx, 'vy': _unicycle_vy},
        angles=('yaw',),
    )


def constant_turn_transition(q: float, q_turn: float) -> Transition:
    """The constant turn's f(x, T), F = ∂f/∂x and Q (module docstring).  With x = ωT, a = T sinc x,
    b = (1 − cos x)/ω:  ∂a/∂ω = −T² x g(x),  ∂b/∂ω = T² k(x),  ∂R/∂ω = T [[−sin x, −cos x], [cos x, −sin x]]."""

    def transition(s: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        vx, vy, w = float(s[2]), float(s[3]), float(s[4])
        F4, Q4 = coordinated_turn_fq(w, q, T)
        f = np.empty(5)
        f[:4] = F4 @ s[:4]
        f[4] = w
        x = w * T
        da = -T * T * x * g_series(x)
        db = T * T * k_series(x)
        c, sn = math.cos(x), math.sin(x)
        F = np.zeros((5, 5))
        F[:4, :4] = F4
        F[0, 4] = da * vx - db * vy
        F[1, 4] = db * vx + da * vy
        F[2, 4] = T * (-sn * vx - c * vy)
        F[3, 4] = T * (c * vx - sn * vy)
        F[4, 4] = 1.0
        Q = np.zeros((5, 5))
        Q[:4, :4] = Q4
        Q[4, 4] = q_turn * T
        return f, F, Q

    return transition


def _speed(s: np.ndarray) -> tuple[float, np.ndarray]:
    """v = √(vx² + vy²) (the forward speed, body frame); ∇ = (vx, vy)/v."""
    vx, vy = float(s[2]), float(s[3])
    v = max(math.hypot(vx, vy), 1e-9)
    g = np.zeros(len(s))
    g[2], g[3] = vx / v, vy / v
    return math.hypot(vx, vy), g


def _course(s: np.ndarray) -> tuple[float, np.ndarray]:
    """yaw = atan2(vy, vx) (the heading of the velocity); ∇ = (−vy, vx)/v²."""
    vx, vy = float(s[2]), float(s[3])
    v2 = max(vx * vx + vy * vy, 1e-18)
    g = np.zeros(len(s))
    g[2], g[3] = -vy / v2, vx / v2
    return math.atan2(vy, vx), g


def constant_turn_model(name: str, axes: Sequence[str], q: float, q_turn: float) -> NonlinearModel:
    """The coordinated turn with ω as a state: [x, y, vx, vy, wz]; derived speed ``v`` and course ``yaw``."""
    axes = tuple(axes)
    if len(axes) != 2:
        raise ValueError(f'a constant turn is 2-D: axes must name two positions, got {list(axes)}')
    if q < 0 or q_turn < 0:
        raise ValueError(f'q and q_turn are PSDs and must be >= 0, got {q}, {q_turn}')
    states = (axes[0], axes[1], 'v' + axes[0], 'v' + axes[1], 'wz')
    tr = constant_turn_transition(q, q_turn)
    return NonlinearModel(
        name,
        'constant_turn',
        states,
        _linearised(tr, np.zeros(5)),
        np.zeros(5),
        100.0 * np.eye(5),
        spec={'axes': axes, 'q': q, 'q_turn': q_turn},
        transition=tr,
        derived={'v': _speed, 'yaw': _course},
        angles=('yaw',),
    )


# ----------------------------------------------------------------------------- measurement rows

_TERM = re.compile(
    r'\s*([+-])?\s*(?:(\d+(?:\.\d*)?(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?)\s*\*?\s*)?([A-Za-z_]\w*)\s*'
)


def lever_arm_quantities(qx: str, qy: str, k: int, lx: float, ly: float) -> dict[str, Derived]:
    """The world-frame offset of a point at (lx, ly) in the body frame, for a model whose heading ψ is
    state k: {qx: lx cos ψ − ly sin ψ, qy: lx sin ψ + ly cos ψ} with their gradients (∂/∂ψ only)."""

    def dx(x: np.ndarray) -> tuple[float, np.ndarray]:
        c, s = math.cos(x[k]), math.sin(x[k])
        g = np.zeros(len(x))
        g[k] = -lx * s - ly * c
        return float(lx * c - ly * s), g

    def dy(x: np.ndarray) -> tuple[float, np.ndarray]:
        c, s = math.cos(x[k]), math.sin(x[k])
        g = np.zeros(len(x))
        g[k] = lx * c - ly * s
        return float(lx * s + ly * c), g

    return {qx: dx, qy: dy}


def parse_combination(text: str) -> tuple[tuple[str, float], ...]:
    """'wz + gyro_bias_z', '-0.5*v + x', 'x' -> ((name, coefficient), ...); ValueError when malformed."""
    terms: list[tuple[str, float]] = []
    pos = 0
    text = text.strip()
    while pos < len(text):
        m = _TERM.match(text, pos)
        if m is None or m.end() == pos or (terms and m.group(1) is None):
            raise ValueError(
                f'{text!r} is not a state name or a linear combination of them '
                "(e.g. 'wz + gyro_bias_z', '0.5*v - x')"
            )
        coef = float(m.group(2)) if m.group(2) else 1.0
        terms.append((m.group(3), -coef if m.group(1) == '-' else coef))
        pos = m.end()
    if not terms:
        raise ValueError('an empty measured quantity')
    return tuple(terms)


def is_plain(terms: Sequence[tuple[str, float]]) -> bool:
    """Whether a row is one quantity with coefficient 1."""
    return len(terms) == 1 and terms[0][1] == 1.0


@dataclass(frozen=True)
class MemberRows:
    """How one EKF member evaluates the rows of one measurement: per row, (local state, coefficient) terms
    and (derived quantity, coefficient) terms; quantities the model lacks are 0."""

    states: tuple[tuple[tuple[int, float], ...], ...]
    derived: tuple[tuple[tuple[Derived, float], ...], ...]
    plain: tuple[int, ...]
    """Per row: the local state it measures alone (coefficient 1), or −1."""

    def evaluate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """h(x) = Σ c_q q(x) per row and H = Σ c_q ∇q(x)."""
        m = len(self.states)
        h = np.zeros(m)
        H = np.zeros((m, len(x)))
        for r in range(m):
            for i, c in self.states[r]:
                h[r] += c * x[i]
                H[r, i] += c
            for fn, c in self.derived[r]:
                value, grad = fn(x)
                h[r] += c * value
                H[r] += c * grad
        return h, H


def member_rows(model: NonlinearModel, rows: Sequence[Sequence[tuple[str, float]]]) -> MemberRows:
    """The rows of a measurement as model ``model`` evaluates them."""
    local = {s: i for i, s in enumerate(model.states)}
    st: list[tuple[tuple[int, float], ...]] = []
    dv: list[tuple[tuple[Derived, float], ...]] = []
    plain: list[int] = []
    for terms in rows:
        st.append(tuple((local[q], c) for q, c in terms if q in local))
        dv.append(
            tuple((model.derived[q], c) for q, c in terms if q not in local and q in model.derived)
        )
        plain.append(local[terms[0][0]] if is_plain(terms) and terms[0][0] in local else -1)
    return MemberRows(tuple(st), tuple(dv), tuple(plain))


# ----------------------------------------------------------------------------- the EKF


class EKFMember:
    """One NonlinearModel as an extended Kalman filter in its own state space (module docstring)."""

    def __init__(self, model: NonlinearModel):
        self.model = model
        self.angle_slots = [i for i, s in enumerate(model.states) if s in model.angles]
        self._plans: dict[tuple[str, ...], Any] = {}
        self.reset()

    def reset(self) -> None:
        m = self.model
        self.x = np.array(m.initial_state, float)
        self.P = np.array(m.initial_covariance, float)
        self.pending = np.full(m.dim, m.initialize_from_first_measurement)
        self._wrap()

    def _wrap(self) -> None:
        for i in self.angle_slots:
            self.x[i] = wrap(float(self.x[i]))

    def predict(self, T: float) -> None:
        """x̂⁻ = f(x̂, T),  P⁻ = F P Fᵀ + Q,  F = ∂f/∂x at x̂ (T = 0: nothing moves)."""
        if T < 0:
            raise ValueError(f'dt must be >= 0, got {T}')
        if T == 0.0:
            return
        f, F, Q = self.model.step(self.x, T)
        P = F @ self.P @ F.T + Q
        self.x, self.P = f, 0.5 * (P + P.T)
        self._wrap()

    def update(
        self, rows: MemberRows, z: np.ndarray, R: np.ndarray, angle: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """The EKF update (module docstring); returns (ỹ, S, log N(ỹ; 0, S)).  ValueError when S is not
        positive definite or the result not finite (the caller restores the filter)."""
        h, H = rows.evaluate(self.x)
        y = np.asarray(z, float) - h
        if angle is not None:
            y[angle] = (y[angle] + math.pi) % (2.0 * math.pi) - math.pi
        P = self.P
        PHt = P @ H.T
        S = H @ PHt + R
        S = 0.5 * (S + S.T)
        if len(y) == 1:  # the common scalar case without LAPACK
            s = float(S[0, 0])
            if not s > 0.0:
                raise ValueError('innovation covariance is not positive definite')
            K = PHt / s
            log_det, nis = math.log(s), float(y[0] * y[0]) / s
        else:
            try:
                L = np.linalg.cholesky(S)
            except np.linalg.LinAlgError:
                raise ValueError('innovation covariance is not positive definite') from None
            Linv = np.linalg.inv(L)
            w = Linv @ y  # L⁻¹ ỹ
            K = PHt @ (Linv.T @ Linv)  # P Hᵀ S⁻¹
            log_det, nis = 2.0 * float(np.log(np.diagonal(L)).sum()), float(w @ w)
        IKH = np.eye(len(self.x)) - K @ H
        Pn = IKH @ P @ IKH.T + K @ R @ K.T
        x = self.x + K @ y
        ll = -0.5 * (len(y) * LOG_2PI + log_det + nis)
        if not (np.isfinite(x).all() and np.isfinite(Pn).all() and math.isfinite(ll)):
            raise ValueError('the EKF update is not finite; measurement not used')
        self.x, self.P = x, 0.5 * (Pn + Pn.T)
        self._wrap()
        return y, S, ll

    def pending_in(self, rows: MemberRows) -> bool:
        """Whether a row measures alone a state still to be taken from the first measurement of it."""
        return any(i >= 0 and self.pending[i] for i in rows.plain)

    def initialize(self, rows: MemberRows, z: np.ndarray, R: np.ndarray) -> None:
        """Pending states measured alone by a row: x̂ = z, P = R on them, cross-covariances 0."""
        k = [r for r, i in enumerate(rows.plain) if i >= 0 and self.pending[i]]
        s = np.array([rows.plain[r] for r in k], int)
        x, P = self.x.copy(), self.P.copy()
        P[s, :] = 0.0
        P[:, s] = 0.0
        x[s] = np.asarray(z, float)[k]
        P[np.ix_(s, s)] = np.asarray(R, float)[np.ix_(k, k)]
        self.x, self.P = x, 0.5 * (P + P.T)
        self.pending[s] = False
        self._wrap()

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.x.copy(), self.P.copy(), self.pending.copy()

    def restore(self, snap: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        self.x, self.P, self.pending = snap[0].copy(), snap[1].copy(), snap[2].copy()

    def moments(self, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of the named quantities: a state, a derived quantity (value, ∇ P ∇ᵀ), or 0 with
        zero variance for one the model lacks (the bank's fusion convention)."""
        key = tuple(names)
        plan = self._plans.get(key)
        if plan is None:
            local = {s: i for i, s in enumerate(self.model.states)}
            G0 = np.zeros((len(names), len(self.x)))
            rows = [(r, local[q]) for r, q in enumerate(names) if q in local]
            for r, i in rows:
                G0[r, i] = 1.0
            derived = [
                (r, self.model.derived[q])
                for r, q in enumerate(names)
                if q not in local and q in self.model.derived
            ]
            sel = (np.array([r for r, _ in rows], int), np.array([i for _, i in rows], int))
            plan = self._plans[key] = (G0, sel, derived)
        G0, (r_idx, s_idx), derived = plan
        mean = np.zeros(len(names))
        mean[r_idx] = self.x[s_idx]
        G = G0
        if derived:
            G = G0.copy()
            for r, fn in derived:
                mean[r], G[r] = fn(self.x)
        return mean, G @ self.P @ G.T


def build_nonlinear(name: str, kind: str, spec: Mapping[str, Any]) -> NonlinearModel:
    """A nonlinear model of kind ``unicycle`` or ``constant_turn`` from its spec."""
    if kind == 'unicycle':
        return unicycle_model(
            name,
            spec['q'],
            bool(spec.get('gyro_bias', False)),
            float(spec.get('q_bias', 0.0)),
            bool(spec.get('vertical', False)),
            float(spec.get('q_z', 0.0)),
            bool(spec.get('wheel_slip', False)),
            float(spec.get('q_slip', 0.0)),
        )
    if kind == 'constant_turn':
        return constant_turn_model(
            name, spec.get('axes', ('x', 'y')), float(spec['q']), float(spec['q_turn'])
        )
    raise ValueError(f'unknown nonlinear kind {kind!r}; allowed: {", ".join(NONLINEAR_KINDS)}')


BUILDERS: dict[str, Callable[[str, Mapping[str, Any]], MotionModel]] = {
    'unicycle': lambda n, s: build_nonlinear(n, 'unicycle', s),
    'constant_turn': lambda n, s: build_nonlinear(n, 'constant_turn', s),
}
"""The builder of each nonlinear kind: ``builder(name, spec)`` (as models.BUILDERS for the linear)."""
