"""The bank of linear models, augmented models and EKF members, with its Python combiner (:class:`AugmentedBank`).

The linear models step together in one batched :class:`~mm_estimator.core.bank.FilterBank`; the
augmented models (:mod:`mm_estimator.core.augmented_linear`) and the EKF members
(:class:`~mm_estimator.core.nonlinear.EKFMember`) beside them.  A bank of linear models and EKF
members steps in one compiled call (:mod:`mm_estimator.core.bank_packing`); the Python step here is
the one of banks with augmented models and of steps that initialise a state from the measurement:
the IMM interaction across unequal state spaces (:func:`imm_mixing`), each model's update, whitening,
the gate, Bayes and the floor (:func:`~mm_estimator.core.bank.posterior`), the fusion.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from mm_estimator.core import kernel
from mm_estimator.core.augmented_linear import KIND, AugmentedModel
from mm_estimator.core.bank import (
    SET_POSE_VARIANCE,
    FilterBank,
    StepResult,
    posterior,
    union_state,
)
from mm_estimator.core.bank_packing import PackedBank
from mm_estimator.core.ekf_kernel import whiten_stack
from mm_estimator.core.models import MotionModel
from mm_estimator.core.nonlinear import (
    EKFMember,
    MemberRows,
    NonlinearModel,
    is_plain,
    member_rows,
    parse_combination,
)
from mm_estimator.core.switching import MarkovSwitching, transition_at

# ----------------------------------------------------------------------------- IMM across members


def imm_mixing(
    mu: np.ndarray, M: np.ndarray, X: np.ndarray, P: np.ndarray, own: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IMM interaction: c̄_j = Σ_i M_ij μ_i, μ_{i|j} = M_ij μ_i / c̄_j, x̂^{0j} = Σ_i μ_{i|j} x̂^{i→j},
    P^{0j} = Σ_i μ_{i|j} (P^{i→j} + (x̂^{i→j} − x̂^{0j})(x̂^{i→j} − x̂^{0j})^T), by the compiled
    :func:`kernel.imm_mix` (the linear bank's).

    ``M[i, j]`` is P(model i → model j), rows summing to 1.  With unequal state spaces the
    source estimate x̂^{i→j} is model i's estimate of the states both models have, with the states
    only model j has filled in from model j's own estimate and covariance (cross-covariance zero);
    states model j lacks are zero.  For equal state spaces this is the standard IMM.
    Returns (c̄, x̂^0, P^0).
    """
    J, n = X.shape
    cbar, X0, P0 = np.empty(J), np.empty((J, n)), np.empty((J, n, n))
    local = np.where(np.asarray(own, bool), 0, -1).astype(np.int64).ravel()
    kernel.imm_mix(
        np.ascontiguousarray(mu, np.float64),
        np.ascontiguousarray(M, np.float64).ravel(),
        np.ascontiguousarray(X, np.float64),
        np.ascontiguousarray(P, np.float64),
        local,
        cbar,
        X0,
        P0,
        np.empty(n),
    )
    return cbar, X0, P0


# ----------------------------------------------------------------------------- the bank


def make_bank(
    models: Sequence[MotionModel],
    priors: np.ndarray,
    fused_state: Sequence[str],
    mode: str = 'static',
    min_probability: float = 0.0,
    transition_matrix: np.ndarray | None = None,
    transition_rates: np.ndarray | None = None,
    general: bool = False,
) -> FilterBank | AugmentedBank:
    """A FilterBank, or an AugmentedBank (same interface) when some model is an AugmentedModel or a
    NonlinearModel, or when ``general`` (some measurement is a linear combination of quantities)."""
    if general or any(isinstance(m, (AugmentedModel, NonlinearModel)) for m in models):
        return AugmentedBank(
            models, priors, fused_state, mode, min_probability, transition_matrix, transition_rates
        )
    return FilterBank(
        models, priors, fused_state, mode, min_probability, transition_matrix, transition_rates
    )


ZERO_STATE = ''
"""A state of the inner linear bank that no model has (0, variance 0): what a linear model predicts for a
measured quantity it lacks."""


@dataclass(frozen=True)
class Layout:
    """One measurement's rows (each a linear combination of quantities) as every part of the bank sees it:
    ``inner`` the inner linear bank's H = I[inner], ``member`` per member its rows (local indices of an
    augmented member, :class:`MemberRows` of an EKF member)."""

    rows: tuple[tuple[tuple[str, float], ...], ...]
    inner: np.ndarray
    member: tuple[Any, ...]
    packed: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    """The rows packed for :func:`~mm_estimator.core.ekf_kernel.bank_step` (made on first use)."""


class _Member:
    """An AugmentedFilter placed in the bank's union state space."""

    def __init__(self, model: AugmentedModel, union: dict[str, int], n: int):
        self.model = model
        self.filter = model.new_filter()
        self.local = np.full(n, -1)  # union index -> own state index, −1 if not a state of it
        for i, s in enumerate(model.states):
            self.local[union[s]] = i
        self.slots = np.array([union[s] for s in model.states])
        self.block = np.ix_(self.slots, self.slots)
        self.reset()

    def reset(self) -> None:
        self.filter.reset()
        self.pending = np.zeros(len(self.model.states), bool)
        if self.model.initialize_from_first_measurement:
            self.pending[:] = True

    def rows(self, rows: Sequence[Sequence[tuple[str, float]]]) -> np.ndarray:
        """Local index per row (−1: a quantity the model lacks); ValueError for a combination of its states."""
        own = {s: i for i, s in enumerate(self.model.states)}
        local = []
        for terms in rows:
            mine = [(q, c) for q, c in terms if q in own]
            if not mine:
                local.append(-1)
            elif len(mine) == 1 and mine[0][1] == 1.0:
                local.append(own[mine[0][0]])
            else:
                raise ValueError(
                    f'model {self.model.name} ({KIND}) measures single states; '
                    f'{" + ".join(f"{c:g}*{q}" for q, c in terms)} combines its states'
                )
        return np.array(local, int)

    def predict(self, dt: float) -> None:
        self.filter.predict(dt)

    def pending_in(self, local: np.ndarray) -> bool:
        return bool(self.pending[local[local >= 0]].any())

    def initialize(self, local: np.ndarray, z: np.ndarray, R: np.ndarray) -> None:
        keep = np.where(local >= 0, self.pending[np.maximum(local, 0)], False)
        self.filter.initialize(np.where(keep, local, -1), z, R)
        self.pending[local[keep]] = False

    def update(
        self, local: np.ndarray, z: np.ndarray, R: np.ndarray, angle: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        return self.filter.update(z, R, local, angle)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        k = len(self.slots)
        return self.filter.x[:k], self.filter.P[:k, :k]

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.filter.x.copy(), self.filter.P.copy(), self.pending.copy()

    def restore(self, snap: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        self.filter.x, self.filter.P, self.pending = snap[0].copy(), snap[1].copy(), snap[2].copy()


class _EKF:
    """An EKFMember placed in the bank's union state space."""

    def __init__(self, model: NonlinearModel, union: dict[str, int]):
        self.model = model
        self.filter = EKFMember(model)
        self.slots = np.array([union[s] for s in model.states])
        self.block = np.ix_(self.slots, self.slots)

    def reset(self) -> None:
        self.filter.reset()

    def rows(self, rows: Sequence[Sequence[tuple[str, float]]]) -> MemberRows:
        return member_rows(self.model, rows)

    def predict(self, dt: float) -> None:
        self.filter.predict(dt)

    @property
    def pending(self) -> np.ndarray:
        """Own states still to be taken from the first measurement of them."""
        return self.filter.pending

    def pending_in(self, rows: MemberRows) -> bool:
        return self.filter.pending_in(rows)

    def initialize(self, rows: MemberRows, z: np.ndarray, R: np.ndarray) -> None:
        self.filter.initialize(rows, z, R)

    def update(
        self, rows: MemberRows, z: np.ndarray, R: np.ndarray, angle: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        return self.filter.update(rows, z, R, angle)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.filter.x, self.filter.P

    def set_state(self, x: np.ndarray, P: np.ndarray) -> None:
        self.filter.x, self.filter.P = np.array(x, float), 0.5 * (P + P.T)

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.filter.snapshot()

    def restore(self, snap: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        self.filter.restore(snap)


class AugmentedBank:
    """Fixed linear models (one batched FilterBank) beside augmented models (UKF/EKF on [x; θ]) and
    nonlinear models (EKF members), with the lecture's probabilities.

    p(m^j|Y_k) ∝ p(ỹ_k|m^j) p(m^j|Y_{k−1}) (bayes_update), floored in mode floored (apply_floor); each
    model's p(ỹ|m^j) from its own filter: N(ỹ; 0, H P Hᵀ + R), H the Jacobian for an EKF member.  Mode
    imm (not with augmented models): before each update, the IMM interaction over the union state space
    with unbiased mixing across unequal state spaces (:func:`imm_mixing`; an angle state of the target is
    mixed with the sources' angles unwrapped about it), c̄ = μ M(dt), posterior ∝ p(ỹ|m^j) c̄_j.
    Same interface as FilterBank (step, fused, probabilities, measurement_indices, model_estimate, reset,
    t_ns).  Fusion on the fused states: a state or a derived quantity of each model (the mean of a derived
    quantity q(x̂), its covariance ∇q P ∇qᵀ), 0 for one it lacks; an angle is averaged unwrapped about the
    most probable model's value.

    Without augmented models a step (but one that initialises a state from the measurement) is one
    compiled call, :func:`~mm_estimator.core.ekf_kernel.bank_step`, on the inner bank's arrays and the
    EKF members' (whose x, P are views of the bank's EX, EP rows); the Python step below is the one of
    banks with augmented models and of initialising steps.
    """

    def __init__(
        self,
        models: Sequence[MotionModel],
        priors: np.ndarray,
        fused_state: Sequence[str],
        mode: str = 'static',
        min_probability: float = 0.0,
        transition_matrix: np.ndarray | None = None,
        transition_rates: np.ndarray | None = None,
    ):
        if mode not in ('static', 'floored', 'imm'):
            raise ValueError(f'mode must be static, floored or imm, got {mode!r}')
        if mode == 'imm' and any(isinstance(m, AugmentedModel) for m in models):
            raise ValueError(
                f'mode {mode!r} is not supported with augmented models; use static or floored'
            )
        if mode == 'imm' and transition_matrix is None and transition_rates is None:
            raise ValueError('mode imm needs a transition matrix or transition rates')
        self.models = tuple(models)
        self.mode = mode
        self.floor = min_probability if mode != 'static' else 0.0
        self.transition = (
            None if transition_matrix is None else np.asarray(transition_matrix, float)
        )
        self.switching = None if transition_rates is None else MarkovSwitching(transition_rates)
        self.fused_state = tuple(fused_state)
        self.state_names = union_state(self.fused_state, self.models)
        self.index = {s: i for i, s in enumerate(self.state_names)}
        self.J, self.n, self.nf = len(self.models), len(self.state_names), len(self.fused_state)
        self.priors = np.asarray(priors, float) / np.sum(priors)
        special = (AugmentedModel, NonlinearModel)
        self.linear = [j for j, m in enumerate(self.models) if not isinstance(m, special)]
        self.augmented = [j for j, m in enumerate(self.models) if isinstance(m, special)]
        self.inner = (
            FilterBank(
                [self.models[j] for j in self.linear],
                np.ones(len(self.linear)),
                self.state_names + (ZERO_STATE,),
                'static',
            )
            if self.linear
            else None
        )
        self.members: list[_Member | _EKF] = [
            _EKF(m, self.index)
            if isinstance(m, NonlinearModel)
            else _Member(cast(AugmentedModel, m), self.index, self.n)
            for m in (self.models[j] for j in self.augmented)
        ]
        self.own = np.zeros((self.J, self.n), bool)
        for j, m in enumerate(self.models):
            self.own[j, [self.index[s] for s in m.states]] = True
        self.angle_states = sorted(
            {
                self.index[s]
                for m in self.models
                if isinstance(m, NonlinearModel)
                for s in m.angles
                if s in m.states
            }
        )
        self.fused_angles = [
            r
            for r, s in enumerate(self.fused_state)
            if any(isinstance(m, NonlinearModel) and s in m.angles for m in self.models)
        ]
        self._layouts: dict[bytes, Layout] = {}
        self._fused_cache: tuple[np.ndarray, np.ndarray] | None = None
        # linear models and EKF members only: a step is one compiled call (ekf_kernel.bank_step)
        self._compiled = bool(self.members) and all(isinstance(m, _EKF) for m in self.members)
        self.packing = PackedBank(self) if self._compiled else None
        self.reset()

    def reset(self) -> None:
        """Filters and probabilities back to their priors; time forgotten."""
        self._fused_cache = None
        self._settled = False  # some state may be pending initialisation
        self._pending_layouts: dict[int, tuple[Layout, bool]] = {}
        if self.inner is not None:
            self.inner.reset()
        for m in self.members:
            m.reset()
        self.probabilities = self.priors.copy()
        self.t_ns: int | None = None
        self.steps = 0

    def quantities(self) -> set[str]:
        """Every name a measurement row may use: the union states and the models' derived quantities."""
        names = set(self.state_names)
        for m in self.models:
            if isinstance(m, NonlinearModel):
                names.update(m.derived)
        return names

    def measurement_indices(self, states: Sequence[str]) -> np.ndarray | Layout:
        """H as indices into the union state (H = I[idx]) when every row is one state, else the rows'
        :class:`Layout` (rows: a state, a derived quantity or a linear combination such as 'wz + gyro_bias_z')."""
        rows = tuple(parse_combination(s) for s in states)
        if all(is_plain(r) and r[0][0] in self.index for r in rows):
            return np.array([self.index[r[0][0]] for r in rows])
        return self.layout(rows)

    def layout(self, rows: tuple[tuple[tuple[str, float], ...], ...]) -> Layout:
        """The rows as the inner bank and every member evaluates them; ValueError naming a quantity no model
        has, or a combination the linear models cannot measure (their H selects one state per row)."""
        known = self.quantities()
        for terms in rows:
            unknown = [q for q, _ in terms if q not in known]
            if unknown:
                raise ValueError(
                    f'measured quantities {unknown} are neither states nor derived quantities of any '
                    f'model; known: {sorted(known)}'
                )
        inner = []
        linear_states = {s for j in self.linear for s in self.models[j].states}
        for terms in rows:
            mine = [(q, c) for q, c in terms if q in linear_states]
            if not mine:
                inner.append(self.n)  # ZERO_STATE
            elif len(mine) == 1 and mine[0][1] == 1.0:
                inner.append(self.index[mine[0][0]])
            else:
                raise ValueError(
                    f'the linear models measure one state per row; '
                    f'{" + ".join(f"{c:g}*{q}" for q, c in terms)} combines their states '
                    f'{[q for q, _ in mine]}'
                )
        return Layout(rows, np.array(inner), tuple(m.rows(rows) for m in self.members))

    def _as_layout(self, idx: np.ndarray | slice | Layout) -> Layout:
        if isinstance(idx, Layout):
            return idx
        idx = np.arange(self.n)[idx]
        key = idx.tobytes()
        hit = self._layouts.get(key)
        if hit is None:
            hit = self._layouts[key] = self.layout(
                tuple(((self.state_names[i], 1.0),) for i in idx.tolist())
            )
        return hit

    def markov_matrix(self, dt_ns: int) -> np.ndarray:
        """The IMM transition matrix of a step of dt_ns (:func:`~mm_estimator.core.switching.transition_at`)."""
        return transition_at(self.switching, self.transition, dt_ns)

    # ------------------------------------------------------------------ one measurement

    def step(
        self,
        t_ns: int,
        idx: np.ndarray | slice | Layout,
        z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None = None,
        gate: float = 0.0,
        scale: np.ndarray | None = None,
    ) -> StepResult:
        """Predict every model to t_ns, update with z = h(x) + v, update the probabilities (FilterBank.step;
        ``R`` (m, m) or (J, m, m), model j's times ``scale[j]``)."""
        if self.t_ns is not None and t_ns < self.t_ns:
            raise ValueError(f'stamp {t_ns} ns is before the last processed stamp {self.t_ns} ns')
        layout = self._as_layout(idx)
        self._fused_cache = None
        if (
            self._compiled
            and self.packing is not None
            and np.ndim(R) == 2
            and not self._pending(layout)
        ):
            return self.packing.step(self, t_ns, layout, z, R, angle, gate, scale)
        R = np.asarray(R, float)
        if scale is not None or R.ndim == 3:  # one R per model: R_j = s_j R
            s = np.ones(self.J) if scale is None else np.asarray(scale, float)
            R = s[:, None, None] * (R if R.ndim == 3 else R[None])
        snap = self._snapshot()
        try:
            result = self._step(t_ns, layout, np.asarray(z, float), R, angle, gate)
        except (ValueError, np.linalg.LinAlgError):
            self._restore(snap)
            raise
        if result.status == 'gated':
            self._restore(snap)
        return result

    def _pending(self, layout: Layout) -> bool:
        """Whether some state this measurement measures is still to be initialised from it (once no state of
        any model is, until reset or restore: no)."""
        if self._settled:
            return False
        hit = self._pending_layouts.get(
            id(layout)
        )  # until a state is initialised, reset or restored
        if hit is not None and hit[0] is layout:
            return hit[1]
        inner = self.inner
        if not (
            (inner is not None and bool(inner.pending.any()))
            or any(bool(m.pending.any()) for m in self.members)
        ):
            self._settled = True
            return False
        got = (inner is not None and bool(inner.pending[:, layout.inner].any())) or any(
            m.pending_in(r) for m, r in zip(self.members, layout.member)
        )
        self._pending_layouts[id(layout)] = (layout, got)
        return got

    def _step(
        self,
        t_ns: int,
        layout: Layout,
        z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None,
        gate: float,
    ) -> StepResult:
        dt = 0.0 if self.t_ns is None else (t_ns - self.t_ns) * 1e-9
        inner_idx = layout.inner
        pending_lin = self.inner is not None and bool(self.inner.pending[:, inner_idx].any())
        pending_aug = [m.pending_in(r) for m, r in zip(self.members, layout.member)]
        if pending_lin or any(pending_aug):
            self._pending_layouts = {}  # states initialised here
            if self.inner is not None:
                if pending_lin:
                    self.inner.step(
                        t_ns, inner_idx, z, R[self.linear] if R.ndim == 3 else R, angle
                    )
                else:
                    self._inner_predict(t_ns)
            for j, m, r, pend in zip(self.augmented, self.members, layout.member, pending_aug):
                m.predict(dt)
                if pend:
                    m.initialize(r, z, R[j] if R.ndim == 3 else R)
            self.t_ns = t_ns
            return StepResult('initialized', None, None, None, None)

        prior = self.probabilities
        if self.mode == 'imm' and self.t_ns is not None:
            prior = self._mix(t_ns - self.t_ns)
        J, mdim = self.J, len(z)
        y = np.zeros((J, mdim))
        S = np.zeros((J, mdim, mdim))
        loglik = np.zeros(J)
        if self.inner is not None:
            res = self.inner.step(t_ns, inner_idx, z, R[self.linear] if R.ndim == 3 else R, angle)
            y[self.linear], S[self.linear], loglik[self.linear] = (
                res.innovation,
                res.innovation_covariance,
                res.log_likelihood,
            )
        for j, m, r in zip(self.augmented, self.members, layout.member):
            m.predict(dt)
            y[j], S[j], loglik[j] = m.update(r, z, R[j] if R.ndim == 3 else R, angle)
        w, nis = np.empty((J, mdim)), np.empty(J)
        if not whiten_stack(y, S, w, nis):  # w^j = L_j^{-1} ỹ^j, P^{yj} = L_j L_j^T, nis = |w^j|²
            raise ValueError('innovation or its covariance is not finite; measurement not used')
        if gate > 0.0 and nis.min() > gate * gate:
            return StepResult('gated', y, S, nis, None, w)
        self.probabilities = posterior(list(map(float, prior)), loglik.tolist(), self.floor)
        self.t_ns = t_ns
        self.steps += 1
        return StepResult('updated', y, S, nis, loglik, w)

    def _mix(self, dt_ns: int) -> np.ndarray:
        """The IMM interaction (:func:`imm_mixing`) on the union states; sets every filter to its mixed
        estimate and returns c̄ = μ M(dt).  For a target j that has an angle state, the sources' angles are
        first unwrapped about x̂^j's (so that −π + ε and π − ε mix to ±π, not to 0)."""
        X, P = self.union_estimates()
        mu = np.asarray(self.probabilities, float)
        M = self.markov_matrix(dt_ns)
        if not self.angle_states or self._angles_close(X):
            cbar, X0, P0 = imm_mixing(mu, M, X, P, self.own)
        else:
            X0, P0 = np.zeros_like(X), np.zeros_like(P)
            cbar = mu @ M
            for j in range(self.J):
                Xa = X.copy()
                for a in self.angle_states:
                    if self.own[j, a]:
                        Xa[:, a] = (
                            X[j, a] + (X[:, a] - X[j, a] + math.pi) % (2 * math.pi) - math.pi
                        )
                _, Xm, Pm = imm_mixing(mu, M, Xa, P, self.own)
                X0[j], P0[j] = Xm[j], Pm[j]
        if self.inner is not None:
            n = self.n
            Xi = np.zeros((len(self.linear), n + 1))
            Pi = np.zeros((len(self.linear), n + 1, n + 1))
            Xi[:, :n], Pi[:, :n, :n] = X0[self.linear], P0[self.linear]
            self.inner.x = Xi
            self.inner.P = 0.5 * (Pi + Pi.transpose(0, 2, 1))
        for j, m in zip(self.augmented, self.members):
            assert isinstance(m, _EKF)
            m.set_state(X0[j, m.slots], P0[j][m.block])
        return cbar

    def _angles_close(self, X: np.ndarray) -> bool:
        """Whether the models owning each angle state agree on it to within π (unwrapping changes nothing)."""
        for a in self.angle_states:
            v = X[self.own[:, a], a]
            if v.size > 1 and float(v.max() - v.min()) >= math.pi:
                return False
        return True

    def _inner_predict(self, t_ns: int) -> None:
        """Predict the linear models to t_ns without an update (another model initialises from this measurement)."""
        if self.inner is not None:
            self.inner.predict_to(t_ns)

    def set_pose(
        self,
        t_ns: int,
        names: Sequence[str],
        z: np.ndarray,
        Z: np.ndarray,
        small: float = SET_POSE_VARIANCE,
    ) -> None:
        """:meth:`FilterBank.set_pose` for every model (EKF members: their own states; ValueError with
        augmented models, whose parameter states set_pose does not define)."""
        if any(isinstance(m, _Member) for m in self.members):
            raise ValueError('set_pose is not supported with augmented_linear models')
        if self.inner is not None:
            self.inner.set_pose(t_ns, names, z, Z, small)
        for m in self.members:
            assert isinstance(m, _EKF)
            d = len(m.slots)
            x, P = np.zeros(d), np.eye(d) * small
            own = [
                (a, list(m.model.states).index(s))
                for a, s in enumerate(names)
                if s in m.model.states
            ]
            if own:
                rows, cols = [a for a, _ in own], [i for _, i in own]
                x[cols] = z[rows]
                P[np.ix_(cols, cols)] = Z[np.ix_(rows, rows)]
            m.restore((x, 0.5 * (P + P.T), np.zeros(d, bool)))
        self._fused_cache = None
        self._settled = False
        self._pending_layouts = {}
        self.probabilities = self.priors.copy()
        self.t_ns = t_ns

    def predict_to(self, t_ns: int) -> None:
        """Predict every model to t_ns without a measurement (each by its own motion: x̂ = f(x̂),
        P = F P Fᵀ + Q); probabilities unchanged."""
        if self.t_ns is not None and t_ns > self.t_ns:
            dt = (t_ns - self.t_ns) * 1e-9
            self._inner_predict(t_ns)
            for m in self.members:
                m.predict(dt)
            self._fused_cache = None
        self.t_ns = t_ns

    def snapshot(self) -> tuple[Any, ...]:
        """A copy of the bank's state (filters, probabilities, time) for :meth:`restore`."""
        return self._snapshot()

    def restore(self, snap: tuple[Any, ...]) -> None:
        self._restore(snap)

    def _snapshot(self) -> tuple[Any, ...]:
        inner = (
            None
            if self.inner is None
            else (
                self.inner.x.copy(),
                self.inner.P.copy(),
                self.inner.pending.copy(),
                self.inner.t_ns,
                self.inner.steps,
                self.inner.probabilities.copy(),
            )
        )
        return (
            inner,
            [m.snapshot() for m in self.members],
            self.probabilities.copy(),
            self.t_ns,
            self.steps,
        )

    def _restore(self, snap: tuple[Any, ...]) -> None:
        self._fused_cache = None
        self._settled = False
        self._pending_layouts = {}
        inner, members, self.probabilities, self.t_ns, self.steps = snap
        if inner is not None and self.inner is not None:
            (
                self.inner.x,
                self.inner.P,
                self.inner.pending,
                self.inner.t_ns,
                self.inner.steps,
                self.inner.probabilities,
            ) = inner
        for m, s in zip(self.members, members):
            m.restore(s)

    # ------------------------------------------------------------------ outputs

    def union_estimates(self) -> tuple[np.ndarray, np.ndarray]:
        """Every model's mean (J, n) and covariance (J, n, n) in the union state space (0 outside its states)."""
        X = np.zeros((self.J, self.n))
        P = np.zeros((self.J, self.n, self.n))
        if self.inner is not None:
            n = self.n
            X[self.linear], P[self.linear] = self.inner.x[:, :n], self.inner.P[:, :n, :n]
        for j, m in zip(self.augmented, self.members):
            x, Pm = m.state()
            X[j, m.slots] = x
            P[j][m.block] = Pm
        return X, P

    def fused(self) -> tuple[np.ndarray, np.ndarray]:
        """Fused mean Σ p_j x̂_j and covariance Σ p_j (P_j + d_j d_j^T), d_j = x̂_j − x̂, on the fused states
        (derived quantities of the EKF members; angles unwrapped about the most probable model's)."""
        if self._fused_cache is not None:  # the compiled step's
            return self._fused_cache[0].copy(), self._fused_cache[1].copy()
        nf, p = self.nf, self.probabilities
        Xf = np.zeros((self.J, nf))
        Pf = np.zeros((self.J, nf, nf))
        if self.inner is not None:
            Xf[self.linear], Pf[self.linear] = self.inner.x[:, :nf], self.inner.P[:, :nf, :nf]
        for j, m in zip(self.augmented, self.members):
            if isinstance(m, _EKF):
                Xf[j], Pf[j] = m.filter.moments(self.fused_state)
            else:
                x, Pm = m.state()
                sel = m.slots < nf
                rows = m.slots[sel]
                Xf[j, rows] = x[sel]
                Pf[j][np.ix_(rows, rows)] = Pm[np.ix_(sel, sel)]
        ref = int(np.argmax(p))
        for r in self.fused_angles:
            Xf[:, r] = Xf[ref, r] + (Xf[:, r] - Xf[ref, r] + math.pi) % (2 * math.pi) - math.pi
        mean, cov = np.empty(nf), np.empty((nf, nf))
        kernel.fuse(Xf, Pf, np.ascontiguousarray(p, np.float64), nf, mean, cov)
        for r in self.fused_angles:
            mean[r] = (mean[r] + math.pi) % (2 * math.pi) - math.pi
        return mean, 0.5 * (cov + cov.T)

    def model_estimate(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Model j's own mean and covariance, in its own state order (without its parameter states)."""
        if j in self.augmented:
            x, P = self.members[self.augmented.index(j)].state()
            return x.copy(), P.copy()
        assert self.inner is not None
        return self.inner.model_estimate(self.linear.index(j))

    def parameter_estimates(self) -> dict[str, dict[str, tuple[float, float]]]:
        """{model: {parameter: (θ̂, std)}} of the augmented models."""
        return {
            m.model.name: {
                n: (float(v), float(s))
                for n, v, s in zip(m.filter.estimate, m.filter.theta, m.filter.theta_std)
            }
            for m in self.members
            if isinstance(m, _Member)
        }
