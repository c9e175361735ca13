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

import numpy as np

from mm_estimator.core import dispatch
from mm_estimator.core import ekf_kernel as ek
from mm_estimator.core.kernel import NOT_POSITIVE_DEFINITE, UNKNOWN_KIND, UPDATED
from mm_estimator.core.models import MotionModel
from mm_estimator.core.vehicle_dynamics import LEVER_X, LEVER_Y

LOG_2PI = math.log(2.0 * math.pi)
Transition = Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""x, T -> (f(x, T), F = ∂f/∂x, Q)."""

wrap = ek.wrap
"""a wrapped to [−π, π) (compiled)."""


@dataclass(frozen=True)
class Derived:
    """A quantity derived from the states, x -> (q(x), ∇q(x)): ``quantity`` a registered compiled derived
    quantity (:func:`mm_estimator.core.kinds.derived_quantity`), ``k`` the slot of its first state,
    (a, b) a lever arm."""

    quantity: dispatch.Compiled
    k: int
    a: float = 0.0
    b: float = 0.0

    def __call__(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        x = np.ascontiguousarray(x, np.float64)
        g = np.zeros(len(x))
        value = dispatch.derived(self.quantity.code, 0, x, self.k, self.a, self.b, g)
        return float(value), g


# ----------------------------------------------------------------------------- the models


@dataclass(frozen=True)
class NonlinearModel(MotionModel):
    """A model filtered by an EKF: ``transition(x, T)`` gives f, its Jacobian and Q; ``derived`` the quantities
    it derives from its states (name -> x -> (value, gradient)); ``angles`` the states and derived
    quantities that are angles (wrapped to [−π, π))."""

    transition: Transition | None = None
    derived: Mapping[str, Derived] = field(default_factory=dict)
    angles: tuple[str, ...] = ()
    ekf_kind: dispatch.Compiled | None = None
    """The kind's registered compiled transition (:mod:`mm_estimator.core.kinds`)."""
    ekf_ints: tuple[int, ...] = ()
    """The transition's packed int parameters (their length explicit: the tuple's)."""
    ekf_reals: tuple[float, ...] = ()
    """The transition's packed real parameters."""

    def quantities(self) -> tuple[str, ...]:
        """States, then derived quantities."""
        return self.states + tuple(d for d in self.derived if d not in self.states)

    def step(self, x: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        assert self.transition is not None
        return self.transition(x, T)


def linearised(
    transition: Transition, x0: np.ndarray
) -> Callable[[float], tuple[np.ndarray, np.ndarray]]:
    """F(T), Q(T) of the model linearised at x0 (what the MotionModel interface offers)."""

    def discretise(T: float) -> tuple[np.ndarray, np.ndarray]:
        _, F, Q = transition(x0, T)
        return F, Q

    return discretise


def compiled_transition(
    kind: dispatch.Compiled, ints: Sequence[int], reals: Sequence[float]
) -> Transition:
    """x, T -> (f(x, T), F, Q) of a registered compiled transition (:func:`mm_estimator.core.dispatch.transition`)."""
    ip = np.asarray(ints, np.int64).reshape(-1)
    rp = np.asarray(reals, np.float64).reshape(-1)

    def transition(x: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = np.ascontiguousarray(x, np.float64)
        n = len(x)
        f, F, Q = np.empty(n), np.empty((n, n)), np.empty((n, n))
        status = dispatch.transition(kind.code, 0, x, float(T), ip, rp, f, F, Q,
                                     np.empty((n, n)), np.empty((n, n)))  # fmt: skip
        if status == UNKNOWN_KIND:
            raise ValueError(f'kind {kind.name!r} (code {kind.code}) is not registered')
        return f, F, Q

    return transition


# ----------------------------------------------------------------------------- measurement rows

_TERM = re.compile(
    r'\s*([+-])?\s*(?:(\d+(?:\.\d*)?(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?)\s*\*?\s*)?([A-Za-z_]\w*)\s*'
)


def lever_arm_quantities(qx: str, qy: str, k: int, lx: float, ly: float) -> dict[str, Derived]:
    """The world-frame offset of a point at (lx, ly) in the body frame, for a model whose heading ψ is
    state k: {qx: lx cos ψ − ly sin ψ, qy: lx sin ψ + ly cos ψ} with their gradients (∂/∂ψ only)."""
    return {
        qx: Derived(LEVER_X, k, float(lx), float(ly)),
        qy: Derived(LEVER_Y, k, float(lx), float(ly)),
    }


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
    terms: np.ndarray = field(default_factory=lambda: np.zeros((0, ek.TERM_WIDTH), np.int64))
    """The kernel's terms (row, code, k, address) (:func:`mm_estimator.core.ekf_kernel.rows_evaluate`)."""
    coefs: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """The kernel's (c, a, b) per term."""

    def evaluate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """h(x) = Σ c_q q(x) per row and H = Σ c_q ∇q(x)."""
        x = np.ascontiguousarray(x, np.float64)
        m = len(self.states)
        h, H = np.empty(m), np.empty((m, len(x)))
        ek.rows_evaluate(x, self.terms, self.coefs, h, H)
        return h, H


def member_rows(model: NonlinearModel, rows: Sequence[Sequence[tuple[str, float]]]) -> MemberRows:
    """The rows of a measurement as model ``model`` evaluates them."""
    local = {s: i for i, s in enumerate(model.states)}
    st: list[tuple[tuple[int, float], ...]] = []
    dv: list[tuple[tuple[Derived, float], ...]] = []
    plain: list[int] = []
    terms: list[tuple[int, int, int, int]] = []
    coefs: list[tuple[float, float, float]] = []
    for r, row in enumerate(rows):
        st.append(tuple((local[q], c) for q, c in row if q in local))
        dv.append(
            tuple((model.derived[q], c) for q, c in row if q not in local and q in model.derived)
        )
        plain.append(local[row[0][0]] if is_plain(row) and row[0][0] in local else -1)
        for i, c in st[-1]:
            terms.append((r, ek.STATE, i, 0))
            coefs.append((c, 0.0, 0.0))
        for d, c in dv[-1]:
            terms.append((r, d.quantity.code, d.k, d.quantity.address))
            coefs.append((c, d.a, d.b))
    return MemberRows(
        tuple(st),
        tuple(dv),
        tuple(plain),
        np.array(terms, np.int64).reshape(-1, ek.TERM_WIDTH),
        np.array(coefs, np.float64).reshape(-1, 3),
    )


# ----------------------------------------------------------------------------- the EKF


class EKFMember:
    """One NonlinearModel as an extended Kalman filter in its own state space (module docstring), stepped
    by the compiled kernel (:func:`~mm_estimator.core.ekf_kernel.ekf_predict`, :func:`~mm_estimator.core.ekf_kernel.ekf_update`)."""

    def __init__(self, model: NonlinearModel):
        self.model = model
        self.angle_slots = np.array(
            [i for i, s in enumerate(model.states) if s in model.angles], np.int64
        )
        c = model.ekf_kind
        assert c is not None, f'{model.name} has no compiled transition'
        self.kind = np.array([c.code, c.address], np.int64)
        self._ints = np.array(model.ekf_ints, np.int64)
        self._reals = np.array(model.ekf_reals, np.float64)
        self._plans: dict[tuple[str, ...], MemberRows] = {}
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
        x, P = self.x.copy(), self.P.copy()
        status = ek.ekf_predict(
            self.kind, self._ints, self._reals, self.angle_slots, x, P, float(T)
        )
        if status == UNKNOWN_KIND:
            raise ValueError(f'the kind of {self.model.name} is not registered (unknown code)')
        if status != UPDATED:
            raise ValueError(f'the transition of {self.model.name} failed; measurement not used')
        self.x, self.P = x, P

    def update(
        self, rows: MemberRows, z: np.ndarray, R: np.ndarray, angle: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """The EKF update (module docstring); returns (ỹ, S, log N(ỹ; 0, S)).  ValueError when S is not
        positive definite or the result not finite (the filter is left unchanged)."""
        z = np.ascontiguousarray(z, np.float64)
        mdim = len(z)
        mask = np.zeros(mdim, np.bool_) if angle is None else np.ascontiguousarray(angle, np.bool_)
        y, S = np.empty(mdim), np.empty((mdim, mdim))
        x, P = self.x.copy(), self.P.copy()
        status, ll, _ = ek.ekf_update(
            x,
            P,
            self.angle_slots,
            rows.terms,
            rows.coefs,
            z,
            np.ascontiguousarray(R, np.float64),
            mask,
            y,
            S,
            np.empty(mdim),
        )
        if status == NOT_POSITIVE_DEFINITE:
            raise ValueError('innovation covariance is not positive definite')
        if status != UPDATED:
            raise ValueError('the EKF update is not finite; measurement not used')
        self.x, self.P = x, P
        return y, S, float(ll)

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
        zero variance for one the model lacks (the bank's fusion convention): the rows q = name, h(x̂) and
        H P Hᵀ (:func:`~mm_estimator.core.ekf_kernel.moments`)."""
        key = tuple(names)
        rows = self._plans.get(key)
        if rows is None:
            rows = self._plans[key] = member_rows(self.model, [((q, 1.0),) for q in key])
        k = len(key)
        mean, cov = np.empty(k), np.empty((k, k))
        ek.moments(self.x, self.P, rows.terms, rows.coefs, mean, cov)
        return mean, cov
