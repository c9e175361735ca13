"""The filter bank: J Kalman filters, one per candidate model, run together in stacked numpy arrays.

Notation of the lecture (Knudsen, "Model uncertainty and validation"):

* innovation (output prediction error) of model j:  ỹ_k^j = y_k − H x̂^j_{k|k−1}
* its covariance:                                    P^{yj}_k = H P^j_{k|k−1} H^T + R_k
* innovation likelihood:   p(ỹ_k|m^j) = (2π)^{−n/2} |P^{yj}_k|^{−1/2} exp(−½ ỹ^T (P^{yj}_k)^{−1} ỹ)
* model probability:       p(m^j|Y_k) = p(ỹ_k|m^j) p(m^j|Y_{k−1}) / Σ_i p(ỹ_k|m^i) p(m^i|Y_{k−1})
* fused mean:              x̂_{k|k} = Σ_j p(m^j|Y_k) x̂^j_{k|k}
* fused covariance:        P_{k|k} = Σ_j p(m^j|Y_k) (P^j_{k|k} + (x̂^j_{k|k} − x̂_{k|k})(x̂^j_{k|k} − x̂_{k|k})^T)

Models of different state dimension share one *union* state space (the fused states first, then
the other states of any model).  Model j's mean and covariance are zero outside its own states,
its F and Q too, so each filter is exactly its own-space Kalman filter; a state a model lacks is,
for the fusion, that model's assertion "this quantity is 0" (a constant velocity model asserts
zero acceleration).  The measurement matrix H selects states by name and is shared.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mm_estimator.core.models import MotionModel
from mm_estimator.core.switching import MarkovSwitching

LOG_2PI = math.log(2.0 * math.pi)
_INF = math.inf
_CORRELATION_QUANTUM = (
    2.0**20
)  # P_ab r_a r_b with r ≈ 2^20/√P_aa: the correlation in units of about 2^-40


def apply_floor(p: Sequence[float], floor: float) -> list[float]:
    """The lecture's adaptive method: no probability below ``floor``.

    Models under the floor sit exactly at it; the others share 1 − (count at floor)·floor in
    proportion to their probabilities, and a model that this pushes under the floor joins those at
    it.  In sorted order p_(1) ≤ … ≤ p_(J) the models at the floor are the first k, k the smallest
    count with p_(k+1) (1 − k·floor) ≥ floor Σ_{i>k} p_(i).

    The J probabilities are Python floats here and in :func:`bayes_update`: the work is a few
    operations on J numbers, and for the bank sizes of a robot (J up to a few tens) numpy's
    per-call overhead exceeds it.
    """
    vals = list(p)
    if floor <= 0.0 or min(vals) >= floor:
        return vals
    order = sorted(range(len(vals)), key=vals.__getitem__)
    tail = sum(vals)  # Σ_{i ≥ k} p_(i), k = 0 first
    k = 0
    for j in order:
        v = vals[j]
        if v * (1.0 - floor * k) >= floor * tail:
            break
        tail -= v
        k += 1
    scale = (1.0 - floor * k) / tail
    out = [v * scale for v in vals]
    for j in order[:k]:
        out[j] = floor
    return out


def bayes_update(prior: Sequence[float], log_likelihood: Sequence[float]) -> list[float]:
    """p(m^j|Y_k) = p(ỹ_k|m^j) p(m^j|Y_{k−1}) / Σ_i p(ỹ_k|m^i) p(m^i|Y_{k−1}), in the log domain.

    a_j = log p(m^j|Y_{k−1}) + log p(ỹ_k|m^j);  p(m^j|Y_k) = exp(a_j − max a) / Σ_i exp(a_i − max a),
    so nothing underflows however small the likelihoods.  A non-finite log-likelihood counts as zero
    likelihood; if no model has a finite one the prior is returned unchanged.
    """
    a = [
        math.log(p) + v if p > 0.0 and -_INF < v < _INF else -_INF
        for p, v in zip(prior, log_likelihood)
    ]
    top = max(a)
    if top == -_INF:
        return [float(p) for p in prior]
    w = [math.exp(v - top) for v in a]
    s = math.fsum(w)
    return [v / s for v in w]


def posterior(prior: Sequence[float], log_likelihood: Sequence[float], floor: float) -> np.ndarray:
    """The model probabilities after one measurement: :func:`bayes_update`, then :func:`apply_floor`."""
    return np.array(apply_floor(bayes_update(prior, log_likelihood), floor))


def inverse_cholesky(
    S: np.ndarray, out: np.ndarray | None = None
) -> tuple[np.ndarray, list[float]]:
    """L^{-1} and log|S| of a stack (J, m, m) of innovation covariances S = L L^T (L lower triangular).

    Closed forms for m = 1 and m = 2 (the common cases, a fraction of LAPACK's call overhead);
    numpy's Cholesky otherwise.  L^{-1} is written to ``out`` when given (any (J, m, m) view that is
    zero above the diagonal), and the log-determinants are returned as Python floats.  Raises
    ValueError when some S is not positive definite (or not finite).
    """
    J, m = S.shape[0], S.shape[-1]
    Linv = (
        np.zeros_like(S) if out is None else out
    )  # ``out``'s upper triangle must be zero already
    if m <= 2:
        f = S.reshape(J, m * m)
        a = f[:, 0]
        if m == 1:
            det = a
        else:
            b = f[:, 2]
            det = a * f[:, 3] - b * b
        al, dl = a.tolist(), det.tolist()
        # min() of a list skips a NaN unless it comes first: the sum catches it (and an Inf)
        if not (min(al) > 0.0 and min(dl) > 0.0 and sum(dl) < _INF):
            raise ValueError('innovation covariance is not positive definite')
        if m == 1:
            Linv[:, 0, 0] = a**-0.5
        else:
            # S = [[a, b], [b, c]]:  L = [[√a, 0], [b/√a, d]],  d² = |S|/a;  L⁻¹ = [[1/√a, 0], [−b/(a d), 1/d]]
            rd = np.sqrt(a / det)
            Linv[:, 0, 0] = a**-0.5
            Linv[:, 1, 0] = -b * rd / a
            Linv[:, 1, 1] = rd
        return Linv, np.log(det).tolist()
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise ValueError('innovation covariance is not positive definite') from None
    log_det = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
    if not math.isfinite(log_det.sum()):  # LAPACK passes a NaN through
        raise ValueError('innovation covariance is not positive definite')
    Linv[...] = np.linalg.inv(L)
    return Linv, log_det.tolist()


def imm_mixing(
    mu: np.ndarray, M: np.ndarray, X: np.ndarray, P: np.ndarray, own: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IMM interaction: c̄_j = Σ_i M_ij μ_i, μ_{i|j} = M_ij μ_i / c̄_j, x̂^{0j} = Σ_i μ_{i|j} x̂^{i→j},
    P^{0j} = Σ_i μ_{i|j} (P^{i→j} + (x̂^{i→j} − x̂^{0j})(x̂^{i→j} − x̂^{0j})^T).

    ``M[i, j]`` is P(model i → model j), rows summing to 1.  With unequal state spaces the
    source estimate x̂^{i→j} is model i's estimate of the states both models have, with the states
    only model j has filled in from model j's own estimate and covariance (cross-covariance zero);
    states model j lacks are zero.  For equal state spaces this is the standard IMM.
    Returns (c̄, x̂^0, P^0).
    """
    cbar = mu @ M
    mix = M * mu[:, None] / np.where(cbar > 0, cbar, 1.0)[None, :]  # mix[i, j] = μ_{i|j}
    both = own[:, None, :] * own[None, :, :]  # (i, j, n)
    fill = (1.0 - own[:, None, :]) * own[None, :, :]
    Xij = both * X[:, None, :] + fill * X[None, :, :]
    Pij = (both[..., :, None] * both[..., None, :]) * P[:, None] + (
        fill[..., :, None] * fill[..., None, :]
    ) * P[None, :]
    X0 = np.einsum('ij,ijn->jn', mix, Xij)
    D = Xij - X0[None]
    P0 = np.einsum('ij,ijab->jab', mix, Pij + D[..., :, None] * D[..., None, :])
    return cbar, X0, P0


def union_state(fused_state: Sequence[str], models: Sequence[MotionModel]) -> tuple[str, ...]:
    """The bank's state space: the fused states first, then every other state of any model, in model order."""
    names = list(fused_state)
    for m in models:
        names += [s for s in m.states if s not in names]
    return tuple(names)


@dataclass
class StepResult:
    """What one measurement did to the bank.  Arrays are the bank's own: copy to keep them."""

    status: str  # 'updated', 'initialized', 'gated'
    innovation: np.ndarray | None  # (J, m) ỹ^j
    innovation_covariance: np.ndarray | None  # (J, m, m) P^{yj}
    nis: np.ndarray | None  # (J,) ỹ^T (P^y)^{-1} ỹ
    log_likelihood: np.ndarray | None  # (J,) log p(ỹ|m^j)
    whitened: np.ndarray | None = (
        None  # (J, m) L_j^{-1} ỹ^j with P^{yj} = L_j L_j^T (lower Cholesky)
    )


class _Gain:
    """The data-independent half of one step for all J models (it depends on P, dt, H and R only).

    ``G`` (J, n + 2m, n + m) is the step's affine map of [x̂_{k−1}; y_k] (the union state, then the
    measurement) to [x̂_k; L^{-1} ỹ_k; ỹ_k]:

        x̂_k = (I − K H) F x̂_{k−1} + K y_k  (= F x̂ + K ỹ),   ỹ_k = y_k − H F x̂_{k−1}

    so the mean half of a step is one batched product.
    """

    __slots__ = ('G', 'S', 'log_norm_list', 'P', 'Pf', 'token')

    def __init__(
        self, G: np.ndarray, S: np.ndarray, log_norm: list[float], P: np.ndarray, nf: int
    ):
        # G need not be checked: a NaN or Inf in G makes the step's output non-finite, which the step rejects
        if not math.isfinite(P.sum()):
            raise ValueError('the updated covariance is not finite; measurement not used')
        self.G, self.S, self.log_norm_list, self.P = G, S, log_norm, P
        self.Pf = P[:, :nf, :nf].reshape(
            P.shape[0], nf * nf
        )  # fused block, flattened for the fusion
        self.token: int | None = None


class FilterBank:
    """J Kalman filters on a union state space, with static, floored or IMM model probabilities."""

    MEMO_SIZE = 256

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
        J, n = len(self.models), len(self.state_names)
        self.J, self.n, self.nf = J, n, len(self.fused_state)
        self.own = np.zeros((J, n))
        self._slots = []
        for j, m in enumerate(self.models):
            slots = np.array([self.index[s] for s in m.states])
            self._slots.append(slots)
            self.own[j, slots] = 1.0
        self._block_flat = np.concatenate(
            [(j * n * n + s[:, None] * n + s[None, :]).ravel() for j, s in enumerate(self._slots)]
        )
        self.priors = np.asarray(priors, float) / np.sum(priors)
        self._eye = np.broadcast_to(np.eye(n), (J, n, n)).copy()
        self._cache: dict[Any, Any] = {0: (self._eye.copy(), np.zeros((J, n, n)))}
        self._memo: dict[tuple, _Gain] = {}
        self._intern: dict[bytes, int] = {}
        self._next_token = 0
        self.covariance_steps = (
            0  # steps since construction that computed the covariance half (others reused a gain)
        )
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Filters and probabilities back to their priors; time forgotten."""
        J, n = self.J, self.n
        self.x = np.zeros((J, n))
        P = np.zeros((J, n, n))
        pending = np.zeros((J, n), bool)
        for j, (m, s) in enumerate(zip(self.models, self._slots)):
            self.x[j, s] = m.initial_state
            P[j][np.ix_(s, s)] = m.initial_covariance
            if m.initialize_from_first_measurement:
                pending[j, s] = True
        self.P = 0.5 * (P + P.transpose(0, 2, 1))  # bitwise symmetric from the start
        self.pending = pending
        self.probabilities = self.priors.copy()
        self.t_ns: int | None = None
        self.steps = 0

    @property
    def P(self) -> np.ndarray:
        """(J, n, n) the models' covariances.  Assign a new array to change it (the memo keys on it)."""
        return self._P

    @P.setter
    def P(self, value: np.ndarray) -> None:
        self._P = value
        self._P_token: int | None = None  # P's content is known to the memo only through a token
        self._P_gain: _Gain | None = (
            None  # the gain whose P⁺ this is (it keeps the token once made)
        )
        self._Pf: np.ndarray | None = None

    @property
    def pending(self) -> np.ndarray:
        """(J, n) bool: states still to be taken from the first measurement that measures them."""
        return self._pending

    @pending.setter
    def pending(self, value: np.ndarray) -> None:
        self._pending = value
        self._pending_states = value.any(
            axis=0
        ).tolist()  # per union state: some model still pending
        self._any_pending = any(self._pending_states)

    def transition_matrices(self, dt_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Stacked union-space F (J, n, n) and Q (J, n, n) for a step of dt_ns nanoseconds (cached)."""
        hit = self._cache.get(dt_ns)
        if hit is not None:
            return hit
        dt = dt_ns * 1e-9
        J, n = self.J, self.n
        FQ = [m.discretise(dt) for m in self.models]
        F = np.zeros((J, n, n))
        Q = np.zeros((J, n, n))
        # model j's block sits at the flat positions _block_flat of the stack (its states' rows and columns)
        F.reshape(-1)[self._block_flat] = np.concatenate([f for f, _ in FQ], axis=None)
        Q.reshape(-1)[self._block_flat] = np.concatenate([q for _, q in FQ], axis=None)
        if len(self._cache) >= 512:
            self._cache = {0: self._cache[0]}
        self._cache[dt_ns] = (F, Q)
        return F, Q

    def markov_matrix(self, dt_ns: int) -> np.ndarray:
        """The IMM transition matrix of a step of dt_ns: M(dt) = e^{Λ dt} with transition rates, else the
        per-step transition matrix."""
        if self.switching is not None:
            return self.switching.matrix(dt_ns)
        assert self.transition is not None
        return self.transition

    def measurement_indices(self, states: Sequence[str]) -> np.ndarray | slice:
        """H as indices into the union state: H = I[idx] (a slice when the states are contiguous)."""
        idx = np.array([self.index[s] for s in states])
        if (np.diff(idx) == 1).all():
            return slice(int(idx[0]), int(idx[-1]) + 1)
        return idx

    # ------------------------------------------------------------------ one measurement

    def step(
        self,
        t_ns: int,
        idx: np.ndarray | slice,
        z: np.ndarray,
        R: np.ndarray,
        angle: np.ndarray | None = None,
        gate: float = 0.0,
    ) -> StepResult:
        """Predict every model to t_ns, update with z = H x + v, v ~ N(0, R), update the probabilities.

        ``idx`` selects the measured states (H = I[idx]); ``angle`` marks components whose innovation is
        wrapped to [−π, π).  ``R`` is (m, m), or (J, m, m) for one per model.  With ``gate`` > 0 the
        measurement is rejected, changing nothing, when its Mahalanobis distance exceeds ``gate`` for
        every model.  Raises ValueError for t_ns earlier than the last processed stamp.
        """
        last = self.t_ns
        if last is not None and t_ns < last:
            raise ValueError(f'stamp {t_ns} ns is before the last processed stamp {last} ns')
        if self._any_pending and any(
            self._pending_states[idx]
            if isinstance(idx, slice)
            else [self._pending_states[i] for i in idx.tolist()]
        ):
            if last is not None and t_ns > last:
                self._predict_commit(t_ns)
            self._initialize(idx, z, R, self._pending[:, idx])
            self.t_ns = t_ns
            return StepResult('initialized', None, None, None, None)

        J, n, m = self.J, self.n, z.shape[0]
        dt_ns = 0 if last is None else t_ns - last
        if self.mode == 'imm' and last is not None:
            prior, X, P = imm_mixing(
                self.probabilities, self.markov_matrix(dt_ns), self.x, self._P, self.own
            )
            gain = self._gain(P, dt_ns, idx, R)
        else:
            # The covariance half does not depend on the data: memoise it on its inputs (P through the token
            # of its content, see _token), so a filter in steady state skips it.  The token is made only for a
            # dt seen before: with a new dt (a sensor's jittered stamps) the memo cannot know the step.
            prior, X, token = self.probabilities, self.x, self._P_token
            if token is None and dt_ns in self._cache:
                token = self._P_token = self._token(self._P)
                if self._P_gain is not None:
                    self._P_gain.token = token
            key = (
                None
                if token is None
                else (
                    dt_ns,
                    (idx.start, idx.stop) if isinstance(idx, slice) else idx.tobytes(),
                    R.tobytes(),
                    token,
                )
            )
            gain = None if key is None else self._memo.get(key)
            if gain is None:
                gain = self._gain(self._P, dt_ns, idx, R)
                if key is not None:
                    if len(self._memo) >= self.MEMO_SIZE:
                        self._memo.clear()
                    self._memo[key] = gain

        u = np.empty((J, n + m, 1))
        u[:, :n, 0] = X
        u[:, n:, 0] = z
        if angle is not None:
            # wrap ỹ to [−π, π): replace the measured angle by the one nearest each model's prediction
            rows = np.arange(n)[idx][angle]
            pred = (self.transition_matrices(dt_ns)[0][:, rows, :] @ X[:, :, None])[:, :, 0]
            u[:, n:, 0][:, angle] = pred + (z[angle] - pred + math.pi) % (2.0 * math.pi) - math.pi
        out = gain.G @ u
        white = out[:, n : n + m, 0]
        nis = np.add.reduce(white * white, axis=1)  # ỹ^T (P^y)^{-1} ỹ = |L^{-1} ỹ|²
        if not math.isfinite(
            out.sum()
        ):  # x̂⁺, L⁻¹ỹ and ỹ: a NaN or Inf anywhere makes the sum non-finite
            raise ValueError(
                'innovation, its covariance or the update is not finite; measurement not used'
            )
        nis_list = nis.tolist()
        innovation = out[:, n + m :, 0]
        if gate > 0.0 and min(nis_list) > gate * gate:
            return StepResult('gated', innovation, gain.S, nis, None, white)
        loglik = [c - 0.5 * v for c, v in zip(gain.log_norm_list, nis_list)]
        self.probabilities = posterior(prior.tolist(), loglik, self.floor)
        self.x = out[:, :n, 0]
        self._P, self._P_token, self._P_gain, self._Pf = gain.P, gain.token, gain, gain.Pf
        self.t_ns = t_ns
        self.steps += 1
        return StepResult('updated', innovation, gain.S, nis, np.array(loglik), white)

    def _gain(self, P: np.ndarray, dt_ns: int, idx: np.ndarray | slice, R: np.ndarray) -> _Gain:
        """The covariance half of a step, and the mean half's affine map G (see _Gain):

            P⁻ = F P Fᵀ + Q,   P^y = H P⁻ Hᵀ + R = L Lᵀ,   K = P⁻ Hᵀ (P^y)⁻¹,
            P⁺ = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ   (Joseph form, symmetrised),
            log p(ỹ|m) = log_norm − ½ ỹᵀ (P^y)⁻¹ ỹ,   log_norm = −½ (log|P^y| + m log 2π).

        With E = [H, −I] and V = [K; L⁻¹; I]:  M = [[I, 0]; 0; 0] − V E = [[I − KH, K]; [−L⁻¹H, L⁻¹]; [−H, I]],
        so G = M · blockdiag(F, I) and the Joseph form is T · blockdiag(P⁻, R) · Tᵀ with T = [I − KH, K].
        K and L⁻¹ are written straight into V, and P⁻ and R into blockdiag(P⁻, R): two scratch arrays
        kept per measurement layout (their other entries never change)."""
        n, m = self.n, R.shape[-1]
        self.covariance_steps += 1
        if dt_ns > 0:
            F, Ft, Q = self._prediction(dt_ns)
            P = F @ P @ Ft + Q
        E, B0, V, D = self._scratch(idx, m)
        PHt = P[:, :, idx]
        S = PHt[:, idx, :] + R
        Linv, log_det = inverse_cholesky(S, V[:, n : n + m])
        np.matmul(PHt, Linv.transpose(0, 2, 1) @ Linv, out=V[:, :n])  # K = P⁻Hᵀ L⁻ᵀ L⁻¹
        M = B0 - V @ E
        T = M[:, :n]
        D[:, :n, :n] = P
        D[:, n:, n:] = R
        P = (T @ D) @ T.transpose(0, 2, 1)
        P += P.transpose(0, 2, 1)  # numpy buffers the overlapping operand
        P *= 0.5
        c = 0.5 * m * LOG_2PI
        return _Gain(
            M @ self._augmented_transition(dt_ns, m),
            S,
            [-0.5 * v - c for v in log_det],
            P,
            self.nf,
        )

    def _scratch(
        self, idx: np.ndarray | slice, m: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For a measurement layout (cached): E = [H, −I] (m, n+m), B0 = [[I, 0]; 0; 0] (n+2m, n+m), and the scratch
        arrays V = [K; L⁻¹; I] (J, n+2m, m) and blockdiag(P⁻, R) (J, n+m, n+m)."""
        key = ('scratch', (idx.start, idx.stop) if isinstance(idx, slice) else idx.tobytes(), m)
        hit = self._cache.get(key)
        if hit is None:
            J, n = self.J, self.n
            E = np.zeros((m, n + m))
            E[:, :n] = np.eye(n)[idx]
            E[:, n:] = -np.eye(m)
            B0 = np.zeros((n + 2 * m, n + m))
            B0[:n, :n] = np.eye(n)
            V = np.zeros((J, n + 2 * m, m))
            V[:, n + m :] = np.eye(m)
            hit = self._cache[key] = (E, B0, V, np.zeros((J, n + m, n + m)))
        return hit

    def _prediction(self, dt_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(F, Fᵀ contiguous, Q) for a step of dt_ns (cached with F)."""
        key = ('prediction', dt_ns)
        hit = self._cache.get(key)
        if hit is None:
            F, Q = self.transition_matrices(dt_ns)
            hit = self._cache[key] = (F, F.transpose(0, 2, 1).copy(), Q)
        return hit

    def _augmented_transition(self, dt_ns: int, m: int) -> np.ndarray:
        """blockdiag(F, I_m) stacked (J, n+m, n+m) (cached with F)."""
        key = ('augmented', dt_ns, m)
        hit = self._cache.get(key)
        if hit is None:
            n = self.n
            hit = np.zeros((self.J, n + m, n + m))
            hit[:, :n, :n] = self.transition_matrices(dt_ns)[0]
            hit[:, n:, n:] = np.eye(m)
            self._cache[key] = hit
        return hit

    def _token(self, P: np.ndarray) -> int:
        """The token of P's content: contents equal to about 2^-40 relative share one.

        Each variance P_aa is kept to 2^-40 of itself, and each P_ab to 2^-40 of √(P_aa P_bb) (so the
        correlations to 2^-40): P is scaled by powers of two r_a ≈ 2^20/√P_aa on both sides (exact) and
        rounded to integers, and the exponents of the P_aa are kept beside.  In floating point the Riccati
        recursion of a filter in steady state often ends in a cycle of values a few ulps apart rather than
        a fixed point, J models together would rarely repeat bitwise, and an entry that is zero in exact
        arithmetic (the x-y covariance of a turn model, say) wanders at 1e-17 with no relative precision at
        all.  So a steady-state bank reuses its gain, with a covariance within ~1e-12 relative of the exact
        recursion's (which is contractive: the difference does not grow)."""
        J, n = P.shape[0], P.shape[1]
        _, e = np.frexp(
            P.reshape(J, n * n)[:, :: n + 1]
        )  # P_aa = m 2^e, m in [1/2, 1); 0 for a state a model lacks
        r = np.ldexp(_CORRELATION_QUANTUM, -(e >> 1))
        content = (
            np.rint(P * (r[:, :, None] * r[:, None, :])).astype(np.int64).tobytes() + e.tobytes()
        )
        token = self._intern.get(content)
        if token is None:
            if len(self._intern) >= 4 * self.MEMO_SIZE:
                self._intern.clear()  # tokens stay unique: the counter never repeats
            token = self._intern[content] = self._next_token
            self._next_token += 1
        return token

    def _predict_commit(self, t_ns: int) -> None:
        F, Q = self.transition_matrices(t_ns - self.t_ns)
        self.x = np.einsum('jab,jb->ja', F, self.x)
        P = F @ self._P @ F.transpose(0, 2, 1) + Q
        self.P = 0.5 * (P + P.transpose(0, 2, 1))
        self.t_ns = t_ns

    def _initialize(
        self, idx: np.ndarray, z: np.ndarray, R: np.ndarray, pending: np.ndarray
    ) -> None:
        """States still pending are set from the measurement: x̂ = z, P = R on those states."""
        idx = np.arange(self.n)[idx]
        P = self._P.copy()  # never modify an array the memo may hold
        x = self.x.copy()
        pend = self._pending.copy()
        for j in np.flatnonzero(pending.any(axis=1)):
            k = np.flatnonzero(pending[j])
            s = idx[k]
            P[j][s, :] = 0.0
            P[j][:, s] = 0.0
            x[j, s] = z[k]
            Rk = R[np.ix_(k, k)]
            P[j][np.ix_(s, s)] = 0.5 * (Rk + Rk.T)
            pend[j, s] = False
        self.x, self.P, self.pending = x, P, pend

    # ------------------------------------------------------------------ outputs

    def fused(self) -> tuple[np.ndarray, np.ndarray]:
        """Fused mean Σ p_j x̂_j and covariance Σ p_j (P_j + d_j d_j^T), d_j = x̂_j − x̂, on the fused states.

        The spread term is computed as Wᵀ W with W_j = √p_j d_j (exactly symmetric)."""
        nf = self.nf
        p = self.probabilities
        Xf = self.x[:, :nf]
        mean = p @ Xf
        W = (Xf - mean) * np.sqrt(p)[:, None]
        Pf = self._Pf
        if Pf is None:
            Pf = self._Pf = self._P[:, :nf, :nf].reshape(self.J, nf * nf)
        return mean, (p @ Pf).reshape(nf, nf) + W.T @ W

    def model_estimate(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Model j's own mean and covariance, in its own state order."""
        s = self._slots[j]
        return self.x[j, s].copy(), self._P[j][np.ix_(s, s)].copy()
