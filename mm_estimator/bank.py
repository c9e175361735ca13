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
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .models import MotionModel

LOG_2PI = math.log(2.0 * math.pi)


def apply_floor(p: np.ndarray, floor: float) -> np.ndarray:
    """The lecture's adaptive method: no probability below ``floor``.

    Models under the floor sit exactly at it; the others share 1 − (count at floor)·floor in
    proportion to their probabilities, and a model that this pushes under the floor joins those at
    it.  In sorted order p_(1) ≤ … ≤ p_(J) the models at the floor are the first k, k the smallest
    count with p_(k+1) (1 − k·floor) / Σ_{i>k} p_(i) ≥ floor.
    """
    if floor <= 0.0 or p.min() >= floor:
        return p
    order = np.argsort(p)
    ps = p[order]
    tail = np.cumsum(ps[::-1])[::-1]                      # Σ_{i ≥ k} p_(i)
    kept = ps * (1.0 - floor * np.arange(len(p))) >= floor * tail
    k = int(np.argmax(kept))
    out = np.empty_like(p)
    out[order[:k]] = floor
    out[order[k:]] = ps[k:] * ((1.0 - floor * k) / tail[k])
    return out


def bayes_update(log_prior: np.ndarray, log_likelihood: np.ndarray) -> np.ndarray:
    """p(m^j|Y_k) ∝ p(ỹ_k|m^j) p(m^j|Y_{k−1}), computed in the log domain (no underflow).

    Non-finite log-likelihoods count as zero likelihood; if no model has a finite one the
    prior is returned unchanged.
    """
    a = log_prior + log_likelihood
    top = a.max()
    if not np.isfinite(top) or np.isnan(a).any():
        a = np.where(np.isfinite(log_likelihood), a, -np.inf)
        top = a.max()
        if not np.isfinite(top):
            a, top = log_prior, log_prior.max()
    w = np.exp(a - top)
    return w / w.sum()


def inverse_and_log_det(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """S^{-1} and log|S| of a stack (J, m, m) of innovation covariances.

    Closed forms for m = 1 and m = 2 (the common cases, a fraction of LAPACK's call overhead);
    Cholesky otherwise.  Raises ValueError when some S is not positive definite.
    """
    m = S.shape[-1]
    if m == 1:
        d = S[:, 0, 0]
        if not (d > 0).all():
            raise ValueError('innovation covariance is not positive definite')
        return 1.0 / S, np.log(d)
    if m == 2:
        a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
        det = a * c - b * b
        if not ((det > 0) & (a > 0)).all():
            raise ValueError('innovation covariance is not positive definite')
        inv = np.empty_like(S)
        inv[:, 0, 0] = c / det
        inv[:, 1, 1] = a / det
        inv[:, 0, 1] = inv[:, 1, 0] = -b / det
        return inv, np.log(det)
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise ValueError('innovation covariance is not positive definite') from None
    Linv = np.linalg.inv(L)
    return Linv.transpose(0, 2, 1) @ Linv, 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)


def imm_mixing(mu: np.ndarray, M: np.ndarray, X: np.ndarray, P: np.ndarray, own: np.ndarray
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
    mix = M * mu[:, None] / np.where(cbar > 0, cbar, 1.0)[None, :]   # mix[i, j] = μ_{i|j}
    both = own[:, None, :] * own[None, :, :]                           # (i, j, n)
    fill = (1.0 - own[:, None, :]) * own[None, :, :]
    Xij = both * X[:, None, :] + fill * X[None, :, :]
    Pij = (both[..., :, None] * both[..., None, :]) * P[:, None] + \
          (fill[..., :, None] * fill[..., None, :]) * P[None, :]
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

    status: str                       # 'updated', 'initialized', 'gated'
    innovation: np.ndarray | None     # (J, m) ỹ^j
    innovation_covariance: np.ndarray | None   # (J, m, m) P^{yj}
    nis: np.ndarray | None            # (J,) ỹ^T (P^y)^{-1} ỹ
    log_likelihood: np.ndarray | None  # (J,) log p(ỹ|m^j)


class FilterBank:
    """J Kalman filters on a union state space, with static, floored or IMM model probabilities."""

    def __init__(self, models: Sequence[MotionModel], priors: np.ndarray, fused_state: Sequence[str],
                 mode: str = 'static', min_probability: float = 0.0,
                 transition_matrix: np.ndarray | None = None):
        if mode not in ('static', 'floored', 'imm'):
            raise ValueError(f'mode must be static, floored or imm, got {mode!r}')
        if mode == 'imm' and transition_matrix is None:
            raise ValueError('mode imm needs a transition matrix')
        self.models = tuple(models)
        self.mode = mode
        self.floor = min_probability if mode != 'static' else 0.0
        self.transition = None if transition_matrix is None else np.asarray(transition_matrix, float)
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
        self.priors = np.asarray(priors, float) / np.sum(priors)
        self._eye = np.broadcast_to(np.eye(n), (J, n, n)).copy()
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._memo: dict[tuple, tuple[np.ndarray, ...]] = {}
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Filters and probabilities back to their priors; time forgotten."""
        J, n = self.J, self.n
        self.x = np.zeros((J, n))
        self.P = np.zeros((J, n, n))
        pending = np.zeros((J, n), bool)
        for j, (m, s) in enumerate(zip(self.models, self._slots)):
            self.x[j, s] = m.initial_state
            self.P[j][np.ix_(s, s)] = m.initial_covariance
            if m.initialize_from_first_measurement:
                pending[j, s] = True
        self.pending = pending
        self.probabilities = self.priors.copy()
        self.t_ns: int | None = None
        self.steps = 0

    @property
    def pending(self) -> np.ndarray:
        """(J, n) bool: states still to be taken from the first measurement that measures them."""
        return self._pending

    @pending.setter
    def pending(self, value: np.ndarray) -> None:
        self._pending = value
        self._any_pending = bool(value.any())

    def transition_matrices(self, dt_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Stacked union-space F (J, n, n) and Q (J, n, n) for a step of dt_ns nanoseconds (cached)."""
        hit = self._cache.get(dt_ns)
        if hit is not None:
            return hit
        dt = dt_ns * 1e-9
        F = np.zeros((self.J, self.n, self.n))
        Q = np.zeros_like(F)
        for j, (m, s) in enumerate(zip(self.models, self._slots)):
            Fj, Qj = m.discretise(dt)
            F[j][np.ix_(s, s)] = Fj
            Q[j][np.ix_(s, s)] = Qj
        if len(self._cache) >= 512:
            self._cache.clear()
        self._cache[dt_ns] = (F, Q)
        return F, Q

    def measurement_indices(self, states: Sequence[str]) -> np.ndarray | slice:
        """H as indices into the union state: H = I[idx] (a slice when the states are contiguous)."""
        idx = np.array([self.index[s] for s in states])
        if (np.diff(idx) == 1).all():
            return slice(int(idx[0]), int(idx[-1]) + 1)
        return idx

    # ------------------------------------------------------------------ one measurement

    def step(self, t_ns: int, idx: np.ndarray | slice, z: np.ndarray, R: np.ndarray,
             angle: np.ndarray | None = None, gate: float = 0.0) -> StepResult:
        """Predict every model to t_ns, update with z = H x + v, v ~ N(0, R), update the probabilities.

        ``idx`` selects the measured states (H = I[idx]); ``angle`` marks components whose innovation is
        wrapped to [−π, π).  With ``gate`` > 0 the measurement is rejected, changing nothing, when its
        Mahalanobis distance exceeds ``gate`` for every model.  Raises ValueError for t_ns earlier than
        the last processed stamp.
        """
        if self.t_ns is not None and t_ns < self.t_ns:
            raise ValueError(f'stamp {t_ns} ns is before the last processed stamp {self.t_ns} ns')
        m = z.shape[0]
        pending = self.pending[:, idx] if self._any_pending else None
        if pending is not None and pending.any():
            if self.t_ns is not None and t_ns > self.t_ns:
                self._predict_commit(t_ns)
            self._initialize(idx, z, R, pending)
            self.t_ns = t_ns
            return StepResult('initialized', None, None, None, None)

        X, P = self.x, self.P
        cbar = None
        dt_ns = 0 if self.t_ns is None else t_ns - self.t_ns
        if self.mode == 'imm' and self.t_ns is not None:
            cbar, X, P = imm_mixing(self.probabilities, self.transition, X, P, self.own)
            S, Sinv, log_det, K, P = self._riccati(P, dt_ns, idx, R)
        else:
            # The covariance recursion does not depend on the data: memoise it on its exact inputs, so a
            # filter in steady state (the same P, dt, H and R again) skips it with bitwise-equal results.
            key = (dt_ns, (idx.start, idx.stop) if isinstance(idx, slice) else idx.tobytes(), R.tobytes(),
                   P.tobytes())
            hit = self._memo.get(key)
            if hit is None:
                hit = self._riccati(P, dt_ns, idx, R)
                if len(self._memo) >= 256:
                    self._memo.clear()
                self._memo[key] = hit
            S, Sinv, log_det, K, P = hit
        if dt_ns > 0:
            F = self.transition_matrices(dt_ns)[0]
            X = (F @ X[:, :, None])[:, :, 0]

        # innovation ỹ = z − H x̂⁻,  x̂⁺ = x̂⁻ + K ỹ
        y = z - X[:, idx]
        if angle is not None:
            y[:, angle] = (y[:, angle] + math.pi) % (2.0 * math.pi) - math.pi
        nis = (y * (Sinv @ y[:, :, None])[:, :, 0]).sum(axis=1)
        if not np.isfinite(nis).all():
            raise ValueError('innovation or its covariance is not finite; measurement not used')
        if gate > 0.0 and nis.min() > gate * gate:
            return StepResult('gated', y, S, nis, None)
        loglik = -0.5 * (nis + log_det + m * LOG_2PI)
        X = X + (K @ y[:, :, None])[:, :, 0]
        if not np.isfinite(X).all():
            raise ValueError('the update gave a non-finite state; measurement not used')

        prior = self.probabilities if cbar is None else cbar
        log_prior = np.log(prior, out=np.full(self.J, -np.inf), where=prior > 0.0)
        self.probabilities = apply_floor(bayes_update(log_prior, loglik), self.floor)
        self.x, self.P, self.t_ns = X, P, t_ns
        self.steps += 1
        return StepResult('updated', y, S, nis, loglik)

    def _riccati(self, P: np.ndarray, dt_ns: int, idx: np.ndarray | slice, R: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The covariance half of a step: P⁻ = F P Fᵀ + Q;  P^y = H P⁻ Hᵀ + R;  K = P⁻ Hᵀ (P^y)⁻¹;
        P⁺ = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ (Joseph form, symmetrised).  Returns (P^y, (P^y)⁻¹, log|P^y|, K, P⁺)."""
        if dt_ns > 0:
            F, Q = self.transition_matrices(dt_ns)
            P = F @ P @ F.transpose(0, 2, 1) + Q
        PHt = P[:, :, idx]
        S = PHt[:, idx, :] + R
        Sinv, log_det = inverse_and_log_det(S)
        K = PHt @ Sinv
        IKH = self._eye.copy()
        IKH[:, :, idx] -= K
        P = IKH @ P @ IKH.transpose(0, 2, 1) + K @ R @ K.transpose(0, 2, 1)
        return S, Sinv, log_det, K, 0.5 * (P + P.transpose(0, 2, 1))

    def _predict_commit(self, t_ns: int) -> None:
        F, Q = self.transition_matrices(t_ns - self.t_ns)
        self.x = np.einsum('jab,jb->ja', F, self.x)
        self.P = F @ self.P @ F.transpose(0, 2, 1) + Q
        self.t_ns = t_ns

    def _initialize(self, idx: np.ndarray, z: np.ndarray, R: np.ndarray, pending: np.ndarray) -> None:
        """States still pending are set from the measurement: x̂ = z, P = R on those states."""
        idx = np.arange(self.n)[idx]
        self.P = self.P.copy()     # never modify an array the covariance memo may hold
        for j in np.flatnonzero(pending.any(axis=1)):
            k = np.flatnonzero(pending[j])
            s = idx[k]
            self.P[j][s, :] = 0.0
            self.P[j][:, s] = 0.0
            self.x[j, s] = z[k]
            self.P[j][np.ix_(s, s)] = R[np.ix_(k, k)]
            self.pending[j, s] = False
        self._any_pending = bool(self.pending.any())

    # ------------------------------------------------------------------ outputs

    def fused(self) -> tuple[np.ndarray, np.ndarray]:
        """Fused mean Σ p_j x̂_j and covariance Σ p_j (P_j + d_j d_j^T), d_j = x̂_j − x̂, on the fused states."""
        nf = self.nf
        p = self.probabilities
        Xf = self.x[:, :nf]
        mean = p @ Xf
        D = Xf - mean
        cov = (p @ self.P[:, :nf, :nf].reshape(self.J, nf * nf)).reshape(nf, nf) + (D.T * p) @ D
        return mean, 0.5 * (cov + cov.T)

    def model_estimate(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Model j's own mean and covariance, in its own state order."""
        s = self._slots[j]
        return self.x[j, s].copy(), self.P[j][np.ix_(s, s)].copy()
