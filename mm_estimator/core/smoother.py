"""Fixed-interval smoothing of a bank: RTS, extended RTS and the IMM smoother (one backward step).

The forward pass (the bank) leaves, per step k, each model's filtered mean x̂ᵢ_k and covariance Pᵢ_k
(union state space, zero outside model i's states) and the model probabilities μᵢ_k = p(m_k = i | Z_1:k).
The backward pass goes from k = N − 1 down to 1, one :func:`backward_step` per step.

**RTS (Rauch, Tung & Striebel 1965), one model** (filterpy's ``rts_smoother``)::

    x̂⁻_{k+1} = F x̂_k,   P⁻_{k+1} = F P_k Fᵀ + Q
    G_k = P_k Fᵀ (P⁻_{k+1})⁻¹
    x̂_k|N = x̂_k + G_k (x̂_{k+1|N} − x̂⁻_{k+1}),   P_k|N = P_k + G_k (P_{k+1|N} − P⁻_{k+1}) G_kᵀ

**Extended RTS** (an EKF member): the same with x̂⁻_{k+1} = f(x̂_k, T) and F = ∂f/∂x, Q the forward
pass's, all at the forward pass's linearisation point (:func:`transitions`); angle states of the
difference x̂_{k+1|N} − x̂⁻_{k+1} wrapped to [−π, π).  The prediction of a state y other than the
linearisation point x̄ is the forward pass's linearisation f(x̄) + F (y − x̄) = F y + b, b = f(x̄) − F x̄.

**The IMM fixed-interval smoother** (C.-J. Kim, "Dynamic linear models with Markov-switching", Journal of
Econometrics 60 (1994) 1-22, with the IMM as forward filter; the form of R. Lopez & P. Danès, "Low-
complexity IMM smoothing for jump Markov nonlinear systems", IEEE Trans. AES 53 (2017) 1261-1272, who
call it the IMM forward filter / Kim backward smoother).  With M_ij = P(m_{k+1} = j | m_k = i) the
forward pass's transition of the step k → k+1:

* predicted mode probabilities  c̄ⱼ = Σᵢ M_ij μᵢ_k;
* backward mode probabilities (Kim's eq. 2.19)
  p(m_k = i | Z_1:N) = μᵢ_k Σⱼ M_ij p(m_{k+1} = j | Z_1:N) / c̄ⱼ;
* backward transition  λ_{j|i} = p(m_{k+1} = j | m_k = i, Z_1:N) = μᵢ_k M_ij p(m_{k+1}=j | Z_1:N) / c̄ⱼ
  / p(m_k = i | Z_1:N);
* per pair (i, j) the (extended) RTS step from model i's filtered estimate at k with model j's
  dynamics to model j's smoothed estimate at k+1: x̂^{ij}_k|N, P^{ij}_k|N (as above, F, Q, b of model
  j).  Models of unequal state spaces: the states only j has are filled from model j's own filtered
  estimate at k, with zero cross-covariance (the forward pass's unbiased mixing); the result is kept on
  model i's states.  Kim's pair prediction is F_j x̂ᵢ_k, F_j Pᵢ_k F_jᵀ + Q_j (``mixed`` False).  With
  ``mixed`` True (what replay --smooth uses) the prediction is the forward pass's own prior of model j,
  F_j x̂⁰ʲ + b_j, F_j P⁰ʲ F_jᵀ + Q_j (x̂⁰ʲ, P⁰ʲ the IMM mixed estimate; the gain is still
  Pᵢ_k F_jᵀ (P⁻)⁻¹): the difference x̂ʲ_{k+1|N} − x̂⁻ʲ is then only what the measurements and the later
  data added, not the forward pass's mixing, which Kim's form reads as information about x_k and
  carries backwards (on the ugv bag, a no-slip model pulled along by the slip model through the floor
  and 100 Hz mixing: Kim's form made the smoothed position worse than the filtered one, 0.19 m against
  0.10 m RMSE; this form 0.05 m).  Both are the same with M = I and in static and floored banks;
* merge: x̂ᵢ_k|N = Σⱼ λ_{j|i} x̂^{ij}_k|N,
  Pᵢ_k|N = Σⱼ λ_{j|i} (P^{ij}_k|N + (x̂^{ij}_k|N − x̂ᵢ_k|N)(x̂^{ij}_k|N − x̂ᵢ_k|N)ᵀ);
* fused (:func:`~mm_estimator.core.kernel.fuse`): x̂_k|N = Σᵢ p(m_k = i | Z_1:N) x̂ᵢ_k|N.

The approximation is Kim's: p(m_k = i | m_{k+1} = j, Z_1:N) ≈ p(m_k = i | m_{k+1} = j, Z_1:k) (exact when
x_{k+1} given the modes summarises what Z_{k+1:N} says of m_k), and each model-conditioned density is one
Gaussian.

**The backward mode recursions** (:data:`PROBABILITIES`; the code ``probabilities`` of
:func:`backward_step`).  Exactly (the future depends on the past only through x_{k+1}, m_{k+1}):

    p(m_k = i | m_{k+1} = j, Z_1:N) ∝ p(m_k = i | m_{k+1} = j, Z_1:k) · p(Z_{k+1:N} | m_k = i, m_{k+1} = j, Z_1:k)
    p(Z_{k+1:N} | m_k = i, m_{k+1} = j, Z_1:k) = ∫ p(x_{k+1} | m_k = i, m_{k+1} = j, Z_1:k) p(Z_{k+1:N} | x_{k+1}, m_{k+1} = j) dx_{k+1}

with p(m_k = i | m_{k+1} = j, Z_1:k) = μᵢ_k M_ij / c̄ⱼ.  Kim's recursion drops the second factor.  With it,
as L_ij = its log (up to a term of j alone, :func:`pair_loglik`; :func:`corrected_probabilities`)::

    p(m_k = i | m_{k+1} = j, Z_1:N) = μᵢ_k M_ij e^{L_ij} / Σ_l μˡ_k M_lj e^{L_lj}
    p(m_k = i, m_{k+1} = j | Z_1:N) = that · p(m_{k+1} = j | Z_1:N),  p(m_k = i | Z_1:N) = Σⱼ of it,
    λ_{j|i} = p(m_k = i, m_{k+1} = j | Z_1:N) / p(m_k = i | Z_1:N)

* ``kim``: L = 0 (Kim 1994 above);
* ``backward_likelihood`` (the default of replay --smooth): the pair's prediction
  p(x_{k+1} | m_k = i, m_{k+1} = j, Z_1:k) ≈ N(m_ij, S_ij), Kim's pair prediction F_j y + b_j,
  F_j P_y F_jᵀ + Q_j from model i's filtered estimate; the backward likelihood of model j by Bayes,
  p(Z_{k+1:N} | x, m_{k+1} = j) ∝ p(x | m_{k+1} = j, Z_1:N) / p(x | m_{k+1} = j, Z_1:k), with the
  smoothed N(x̂ʲ_{k+1|N}, Pʲ_{k+1|N}) over the forward pass's own prior of model j N(m⁰ʲ, S⁰ʲ) (the IMM
  mixed x̂⁰ʲ, P⁰ʲ through model j): the backward (information) filter of the two-filter IMM smoothers
  (H. A. P. Blom & Y. Bar-Shalom, "Time-reversion of a hybrid state stochastic difference system with a
  jump-linear smoothing application", IEEE Trans. IT 36 (1990) 836-847; R. E. Helmick, W. D. Blair & S. A.
  Hoffman, "Fixed-interval smoothing for Markovian switching systems", IEEE Trans. IT 41 (1995)
  1845-1855, whose mode weights take this likelihood from a backward IMM filter) recovered from the
  RTS pass instead of run as a second filter.  What it approximates: the three densities (the pair
  prediction, model j's smoothed density and its forward prior) are one Gaussian each (the IMM's and
  Kim's collapse); where their ratio is not a proper Gaussian, the column j takes Kim's (L_·j = 0);
* ``mean_correction``: L_ij = log N(x̂ʲ_{k+1|N}; m_ij, S_ij), the pair prediction's density at the
  smoothed mean: D. Barber's expectation correction with its mean approximation ("Expectation
  correction for smoothed inference in switching linear dynamical systems", JMLR 7 (2006) 2515-2540,
  p(m_k | m_{k+1}, Z_1:N) ≈ p(m_k | x_{k+1} = x̂ʲ_{k+1|N}, m_{k+1}, Z_1:k)).  It takes the smoothed mean
  as exact: overconfident.

Measured against the exact smoother of all 2^10 mode sequences (test_smooth.py): the smoothed
probabilities within 0.139 (kim), 0.083 (mean_correction), 0.035 (backward_likelihood) of the exact.
With M = I (no switching) the pairs are only (i, i): each model's own RTS, and the mode probabilities
are the final posterior at every step, with each of the three recursions.

Static and floored banks (members that never interact): ``interact`` False, λ_{j|i} = δ_ij, each
member its own RTS; the mode probabilities of a floored bank take the recursion above with the
transition its floor implies (:func:`floor_transition`).

Plain loops compiled with numba (``cache=True``); ``NUMBA_DISABLE_JIT=1`` runs them as Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mm_estimator.core import dispatch, kernel
from mm_estimator.core import ekf_kernel as ek
from mm_estimator.core.bank import FilterBank
from mm_estimator.core.member_bank import AugmentedBank
from mm_estimator.core.nonlinear import EKFMember


@njit(cache=True)
def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def floor_transition(J: int, floor: float) -> np.ndarray:
    """The transition a floor f implies: M = (1 − J f) I + f 1 1ᵀ (c̄ = M ᵀμ ≥ f for every μ: the
    smallest uniform leak after which no model's predicted probability is under the floor)."""
    return (1.0 - J * floor) * np.eye(J) + floor * np.ones((J, J))


@njit(cache=True)
def backward_probabilities(
    mu: np.ndarray, M: np.ndarray, ps1: np.ndarray, ps: np.ndarray, lam: np.ndarray
) -> None:
    """Kim's backward mode probabilities into ps (J,) and the backward transition into lam (J, J):
    ps_i = μ_i Σ_j M_ij ps1_j / c̄_j, c̄_j = Σ_i M_ij μ_i; lam[i, j] = μ_i M_ij ps1_j / c̄_j / ps_i
    (a model of ps_i = 0 keeps lam[i, i] = 1): :func:`corrected_probabilities` with L = 0."""
    J = mu.shape[0]
    corrected_probabilities(mu, M, np.zeros((J, J)), ps1, ps, lam)


@njit(cache=True)
def _pair_prior(
    i: int,
    j: int,
    X: np.ndarray,
    P: np.ndarray,
    own: np.ndarray,
    angle: np.ndarray,
    y: np.ndarray,
    Py: np.ndarray,
) -> None:
    """The estimate at k that model j's dynamics start from in the pair (i, j), into y (n,), Py (n, n):
    x̂ᵢ on i's states, x̂ʲ on the states only j has (zero cross-covariance), angles of i unwrapped about
    j's (the forward pass's unbiased mixing)."""
    n = X.shape[1]
    for a in range(n):
        y[a] = 0.0
        for c in range(n):
            Py[a, c] = 0.0
    for a in range(n):
        if own[i, a]:
            v = X[i, a]
            if angle[a] and own[j, a]:
                v = X[j, a] + _wrap(X[i, a] - X[j, a])
            y[a] = v
        elif own[j, a]:
            y[a] = X[j, a]
    for a in range(n):
        for c in range(n):
            if own[i, a] and own[i, c]:
                Py[a, c] = P[i, a, c]
            elif (not own[i, a]) and (not own[i, c]) and own[j, a] and own[j, c]:
                Py[a, c] = P[j, a, c]


@njit(cache=True, inline='always')
def _times_ft(A: np.ndarray, F: np.ndarray, j: int, sj: np.ndarray, C: np.ndarray) -> None:
    """C = A F_jᵀ on j's rows sj (n x d): C[a, q] = Σ_e A[a, e] F_j[sj[q], e], as independent sums over
    e (A's zeros skipped)."""
    n, d = A.shape[0], sj.shape[0]
    for a in range(n):
        for q in range(d):
            C[a, q] = 0.0
        for e in range(n):
            v = A[a, e]
            if v != 0.0:
                for q in range(d):
                    C[a, q] += v * F[j, sj[q], e]


@njit(cache=True)
def pair_rts(
    i: int,
    j: int,
    X: np.ndarray,
    P: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    b: np.ndarray,
    own: np.ndarray,
    angle: np.ndarray,
    xs1: np.ndarray,
    Ps1: np.ndarray,
    xo: np.ndarray,
    Po: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    mixed: bool,
    W: np.ndarray,
    V: np.ndarray,
    ready: bool,
) -> None:
    """One (extended) RTS step from model i's filtered (X[i], P[i]) at k, through model j's F, Q, b, to
    model j's smoothed (xs1, Ps1) at k+1, into xo, Po on model i's states (union space, zero elsewhere).

    y = x̂ᵢ on i's states, x̂ʲ on the states only j has (zero cross-covariance), angles of i unwrapped about
    j's; P⁻ = F P_y Fᵀ + Q, G = P_y Fᵀ (P⁻)⁻¹ on j's states (P⁻ = L Lᵀ, G = P_y Fᵀ L⁻ᵀ L⁻¹:
    :func:`kernel.cholesky_inverse`, :func:`kernel.gain`); y|N = y + G wrap(xs1 − F y − b),
    P_y|N = P_y + G (Ps1 − P⁻) Gᵀ.  ``W``: scratch, (2 + 10 n, n) at least.  ``V`` (2 + 4 n, n): model
    j's prediction P⁻, its factors, Ps1 − P⁻ and wrap(xs1 − x̂⁻); with ``mixed`` they are j's alone (the
    forward pass's prior of j), so with ``ready`` they are read from V as an earlier pair (·, j) left
    them instead of computed again."""
    n = X.shape[1]
    sj = np.flatnonzero(own[j])
    d = sj.shape[0]
    y = W[0]
    o = 2
    Py = W[o : o + n]
    C = W[o + n : o + 2 * n, :d]
    C0 = W[o + 2 * n : o + 3 * n, :d]
    G = W[o + 3 * n : o + 4 * n, :d]
    GdP = W[o + 4 * n : o + 5 * n, :d]
    o += 5 * n
    Sinv = W[o : o + d, :d]
    dx = V[0, :d]
    Pm = V[1 : 1 + d, :d]
    dP = V[1 + d : 1 + 2 * d, :d]
    L = V[1 + 2 * d : 1 + 3 * d, :d]
    Linv = V[1 + 3 * d : 1 + 4 * d, :d]
    _pair_prior(i, j, X, P, own, angle, y, Py)
    # C = P_y Fᵀ restricted to j's columns (n, d); P⁻ = F C + Q (d, d) (as independent sums over e,
    # F's zeros skipped: no chain of dependent additions)
    _times_ft(Py, F, j, sj, C)
    if not (mixed and ready):
        if mixed:  # the forward pass's own prior of model j: F P⁰ʲ Fᵀ + Q
            _times_ft(P0, F, j, sj, C0)
        else:
            C0 = C
        for p in range(d):
            for q in range(d):
                Pm[p, q] = Q[j, sj[p], sj[q]]
            for e in range(n):
                f = F[j, sj[p], e]
                if f != 0.0:
                    for q in range(d):
                        Pm[p, q] += f * C0[e, q]
        for p in range(d):
            for q in range(p):
                v = 0.5 * (Pm[p, q] + Pm[q, p])
                Pm[p, q] = v
                Pm[q, p] = v
        for p in range(d):
            s = b[j, sj[p]]
            for e in range(n):
                s += F[j, sj[p], e] * (x0[e] if mixed else y[e])
            v = xs1[sj[p]] - s
            dx[p] = _wrap(v) if angle[sj[p]] else v
        for p in range(d):
            for q in range(d):
                dP[p, q] = Ps1[sj[p], sj[q]] - Pm[p, q]
        V[1 + 4 * d, 0] = 0.0 if math.isnan(kernel.cholesky_inverse(Pm, Linv, L)) else 1.0
    # G = C (P⁻)⁻¹ = C L⁻ᵀ L⁻¹
    if V[1 + 4 * d, 0] == 0.0:
        G[:, :] = np.linalg.solve(np.ascontiguousarray(Pm), np.ascontiguousarray(C.T)).T
    else:
        kernel.gain(C, Linv, Sinv, G, n, d)
    for a in range(n):
        for q in range(d):
            v = 0.0
            for e in range(d):
                v += G[a, e] * dP[e, q]
            GdP[a, q] = v
    for a in range(n):
        xo[a] = 0.0
        for c in range(n):
            Po[a, c] = 0.0
    for a in range(n):
        if not own[i, a]:
            continue
        s = y[a]
        for q in range(d):
            s += G[a, q] * dx[q]
        xo[a] = s
        for c in range(n):
            if not own[i, c]:
                continue
            v = Py[a, c]
            for q in range(d):
                v += GdP[a, q] * G[c, q]
            Po[a, c] = v


KIM, MEAN_CORRECTION, BACKWARD_LIKELIHOOD = 0, 1, 2
PROBABILITIES = {
    'kim': KIM,
    'mean_correction': MEAN_CORRECTION,
    'backward_likelihood': BACKWARD_LIKELIHOOD,
}
"""The backward mode recursions (the module docstring), by name: the code :func:`backward_step` takes."""


def probabilities_code(name: str) -> int:
    """The code of a backward mode recursion by its name; an unknown name is an error."""
    if name not in PROBABILITIES:
        raise ValueError(
            f'smoothing probabilities {name!r}: unknown, use one of {", ".join(PROBABILITIES)}'
        )
    return PROBABILITIES[name]


@njit(cache=True)
def corrected_probabilities(
    mu: np.ndarray,
    M: np.ndarray,
    L: np.ndarray,
    ps1: np.ndarray,
    ps: np.ndarray,
    lam: np.ndarray,
) -> None:
    """The backward mode probabilities with a pair log-likelihood L (J, J) of what the later data say of
    m_k beyond m_{k+1}: p(m_k = i | m_{k+1} = j, Z_1:N) = μ_i M_ij e^{L_ij} / Σ_l μ_l M_lj e^{L_lj},
    p(m_k = i, m_{k+1} = j | Z_1:N) = that · ps1_j, ps_i = Σ_j of it, lam[i, j] = it / ps_i.  A column
    j with a non-finite L_ij (of a pair with μ_i M_ij > 0) takes L_·j = 0 there.  L = 0: Kim's
    recursion (:func:`backward_probabilities`)."""
    J = mu.shape[0]
    w = np.zeros(J)
    for i in range(J):
        for j in range(J):
            lam[i, j] = 0.0
    for j in range(J):
        top = -math.inf
        finite = True
        for i in range(J):
            if mu[i] * M[i, j] > 0.0:
                if not math.isfinite(L[i, j]):
                    finite = False
                elif L[i, j] > top:
                    top = L[i, j]
        c = 0.0
        for i in range(J):
            v = mu[i] * M[i, j]
            if v > 0.0 and finite:
                v *= math.exp(L[i, j] - top)
            w[i] = v
            c += v
        if c > 0.0:
            for i in range(J):
                lam[i, j] = w[i] / c * ps1[j]
    total = 0.0
    for i in range(J):
        s = 0.0
        for j in range(J):
            s += lam[i, j]
        ps[i] = s
        total += s
        if s > 0.0:
            for j in range(J):
                lam[i, j] /= s
        else:
            for j in range(J):
                lam[i, j] = 1.0 if i == j else 0.0
    if total > 0.0:
        for i in range(J):
            ps[i] /= total
    else:
        for i in range(J):
            ps[i] = ps1[i]


@njit(cache=True)
def _predict(
    j: int,
    sj: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    b: np.ndarray,
    x: np.ndarray,
    Px: np.ndarray,
    m: np.ndarray,
    S: np.ndarray,
    C: np.ndarray,
) -> None:
    """Model j's prediction of (x, Px) on its states sj: m = F_j x + b_j, S = F_j Px F_jᵀ + Q_j
    (C: scratch, n × d)."""
    n = x.shape[0]
    d = sj.shape[0]
    for p in range(d):
        v = b[j, sj[p]]
        for e in range(n):
            v += F[j, sj[p], e] * x[e]
        m[p] = v
    _times_ft(Px, F, j, sj, C)  # C = Px F_jᵀ on j's rows
    for p in range(d):  # S = Q_j + F_j C, lower triangle
        for q in range(p + 1):
            S[p, q] = Q[j, sj[p], sj[q]]
        for e in range(n):
            f = F[j, sj[p], e]
            if f != 0.0:
                for q in range(p + 1):
                    S[p, q] += f * C[e, q]
    for p in range(d):
        for q in range(p + 1, d):
            S[p, q] = S[q, p]


@njit(cache=True)
def pair_loglik(
    X: np.ndarray,
    P: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    b: np.ndarray,
    own: np.ndarray,
    angle: np.ndarray,
    mu: np.ndarray,
    M: np.ndarray,
    Xs1: np.ndarray,
    Ps1: np.ndarray,
    X0: np.ndarray,
    P0: np.ndarray,
    kind: int,
    L: np.ndarray,
) -> None:
    """The pair log-likelihoods L (J, J) of :func:`corrected_probabilities` (the module docstring), up to
    a term of j alone; pairs of μ_i M_ij = 0 are left 0.  With Kim's pair prediction on j's states,
    m_ij = F_j y + b_j, S_ij = F_j P_y F_jᵀ + Q_j (y, P_y model i's filtered estimate filled in with j's,
    :func:`_pair_prior`):

    * ``MEAN_CORRECTION``: L_ij = log N(x̂ʲ_{k+1|N}; m_ij, S_ij);
    * ``BACKWARD_LIKELIHOOD``: L_ij = log ∫ N(h; m_ij, S_ij) N(h; x̂ʲ_{k+1|N}, Pʲ_{k+1|N}) / N(h; m⁰ʲ, S⁰ʲ) dh
      with m⁰ʲ, S⁰ʲ the forward pass's prior of model j (F_j x̂⁰ʲ + b_j, F_j P⁰ʲ F_jᵀ + Q_j): with
      Λ = (Pʲ_{k+1|N})⁻¹ − (S⁰ʲ)⁻¹, η = −(S⁰ʲ)⁻¹ r⁰ (r⁰ = wrap(m⁰ʲ − x̂ʲ_{k+1|N})), u = h − x̂ʲ_{k+1|N},
      A = S_ij⁻¹ + Λ, β = S_ij⁻¹ (m_ij − x̂ʲ_{k+1|N}) + η:
      L_ij = −½ log det S_ij − ½ log det A − ½ (m_ij − x̂)ᵀ S_ij⁻¹ (m_ij − x̂) + ½ βᵀ A⁻¹ β
      (NaN when A, S_ij, S⁰ʲ or Pʲ_{k+1|N} is not positive definite: the column then takes Kim's).
      Plain loops, Cholesky factors (:func:`kernel.cholesky_inverse`)."""
    J, n = X.shape
    y = np.zeros(n)
    Py = np.zeros((n, n))
    C = np.zeros((n, n))
    m = np.zeros(n)
    r = np.zeros(n)
    beta = np.zeros(n)
    S = np.zeros((n, n))
    Si = np.zeros((n, n))
    A = np.zeros((n, n))
    LL = np.zeros((n, n))
    T = np.zeros((n, n))
    Lam = np.zeros((n, n))
    eta = np.zeros(n)
    for j in range(J):
        sj = np.flatnonzero(own[j])
        d = sj.shape[0]
        Sd, Sid, Ad, LLd, Td, Lamd = (
            S[:d, :d],
            Si[:d, :d],
            A[:d, :d],
            LL[:d, :d],
            T[:d, :d],
            Lam[:d, :d],
        )
        ok = True
        if kind == BACKWARD_LIKELIHOOD:
            # Λ = (Pʲ_{k+1|N})⁻¹ − (S⁰ʲ)⁻¹, η = −(S⁰ʲ)⁻¹ wrap(m⁰ʲ − x̂ʲ_{k+1|N})
            _predict(j, sj, F, Q, b, X0[j], P0[j], m, Sd, C)
            for p in range(d):
                v = m[p] - Xs1[j, sj[p]]
                r[p] = _wrap(v) if angle[sj[p]] else v
            ok = not math.isnan(kernel.cholesky_inverse(Sd, Td, LLd))
            if ok:
                kernel.factor_inverse(Td, Sid, d)
                for p in range(d):
                    v = 0.0
                    for q in range(d):
                        v -= Sid[p, q] * r[q]
                    eta[p] = v
                for p in range(d):
                    for q in range(d):
                        Ad[p, q] = Ps1[j, sj[p], sj[q]]
                ok = not math.isnan(kernel.cholesky_inverse(Ad, Td, LLd))
            if ok:
                kernel.factor_inverse(Td, Lamd, d)
                for p in range(d):
                    for q in range(d):
                        Lamd[p, q] -= Sid[p, q]
        for i in range(J):
            L[i, j] = 0.0
            if not mu[i] * M[i, j] > 0.0:
                continue
            if not ok:
                L[i, j] = math.nan
                continue
            _pair_prior(i, j, X, P, own, angle, y, Py)
            _predict(j, sj, F, Q, b, y, Py, m, Sd, C)
            ld = kernel.cholesky_inverse(Sd, Td, LLd)
            if math.isnan(ld):
                L[i, j] = math.nan
                continue
            kernel.factor_inverse(Td, Sid, d)
            sign = 1.0 if kind == MEAN_CORRECTION else -1.0  # r = ±(x̂ʲ_{k+1|N} − m_ij)
            for p in range(d):
                v = sign * (Xs1[j, sj[p]] - m[p])
                r[p] = _wrap(v) if angle[sj[p]] else v
            q2 = 0.0
            for p in range(d):
                v = 0.0
                for q in range(d):
                    v += Sid[p, q] * r[q]
                beta[p] = v + eta[p]
                q2 += r[p] * v
            if kind == MEAN_CORRECTION:
                L[i, j] = -0.5 * (q2 + ld)
                continue
            for p in range(d):
                for q in range(d):
                    Ad[p, q] = Sid[p, q] + Lamd[p, q]
                for q in range(p):
                    v = 0.5 * (Ad[p, q] + Ad[q, p])
                    Ad[p, q] = v
                    Ad[q, p] = v
            la = kernel.cholesky_inverse(Ad, Td, LLd)
            if math.isnan(la):
                L[i, j] = math.nan
                continue
            bz = 0.0  # βᵀ A⁻¹ β = |L⁻¹ β|²
            for p in range(d):
                v = 0.0
                for q in range(p + 1):
                    v += Td[p, q] * beta[q]
                bz += v * v
            L[i, j] = -0.5 * (ld + la + q2) + 0.5 * bz


@njit(cache=True)
def backward_step(
    mu: np.ndarray,
    X: np.ndarray,
    P: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    b: np.ndarray,
    own: np.ndarray,
    angle: np.ndarray,
    M: np.ndarray,
    interact: bool,
    ps1: np.ndarray,
    Xs1: np.ndarray,
    Ps1: np.ndarray,
    ps: np.ndarray,
    Xs: np.ndarray,
    Ps: np.ndarray,
    X0: np.ndarray,
    P0: np.ndarray,
    mixed: bool,
    probabilities: int,
) -> None:
    """One step of the IMM fixed-interval smoother (the module docstring): from the filtered (μ, X, P)
    at k, the forward pass's F, Q, b (J, n, n / n) of k → k+1 and M (J, J), and the smoothed (ps1, Xs1,
    Ps1) at k+1, the smoothed (ps, Xs, Ps) at k.  ``interact`` False: every model its own (extended)
    RTS (λ = I), the mode probabilities still by the recursion with M.  ``probabilities``: the backward
    mode recursion's code (:data:`PROBABILITIES`; an unknown code is an error)."""
    J, n = X.shape
    lam = np.zeros((J, J))
    if (
        probabilities != KIM
        and probabilities != MEAN_CORRECTION
        and probabilities != BACKWARD_LIKELIHOOD
    ):
        raise ValueError('backward_step: unknown probabilities code (see smoother.PROBABILITIES)')
    if probabilities == KIM:
        backward_probabilities(mu, M, ps1, ps, lam)
    else:
        L = np.zeros((J, J))
        pair_loglik(X, P, F, Q, b, own, angle, mu, M, Xs1, Ps1, X0, P0, probabilities, L)
        corrected_probabilities(mu, M, L, ps1, ps, lam)
    xo = np.zeros(n)
    Po = np.zeros((n, n))
    XP = np.zeros((J, n))
    PP = np.zeros((J, n, n))
    W = np.empty((2 + 10 * n, max(n, 1)))
    V = np.empty(
        (J, 2 + 4 * n, max(n, 1))
    )  # model j's prediction, kept for its other pairs (mixed)
    ready = np.zeros(J, np.bool_)
    for i in range(J):
        for a in range(n):
            Xs[i, a] = 0.0
            for c in range(n):
                Ps[i, a, c] = 0.0
        w = 0.0
        for j in range(J):
            if not interact and j != i:
                continue
            lij = lam[i, j] if interact else 1.0
            if lij <= 0.0 and j != i:
                continue
            pair_rts(i, j, X, P, F, Q, b, own, angle, Xs1[j], Ps1[j], xo, Po, X0[j], P0[j], mixed,
                     W, V[j], ready[j])  # fmt: skip
            ready[j] = True
            for a in range(n):
                if angle[a] and own[i, a]:
                    xo[a] = X[i, a] + _wrap(xo[a] - X[i, a])
            XP[j] = xo
            PP[j] = Po
            w += max(lij, 0.0)
        if w <= 0.0:
            continue
        for j in range(J):
            if not interact and j != i:
                continue
            lij = (lam[i, j] if interact else 1.0) / w
            if lij <= 0.0:
                continue
            for a in range(n):
                Xs[i, a] += lij * XP[j, a]
        for j in range(J):
            if not interact and j != i:
                continue
            lij = (lam[i, j] if interact else 1.0) / w
            if lij <= 0.0:
                continue
            for a in range(n):
                da = XP[j, a] - Xs[i, a]
                for c in range(n):
                    Ps[i, a, c] += lij * (PP[j, a, c] + da * (XP[j, c] - Xs[i, c]))
        for a in range(n):
            for c in range(a):
                v = 0.5 * (Ps[i, a, c] + Ps[i, c, a])
                Ps[i, a, c] = v
                Ps[i, c, a] = v
            if angle[a] and own[i, a]:
                Xs[i, a] = _wrap(Xs[i, a])


@njit(cache=True)
def linear_fq(
    ints: np.ndarray, reals: np.ndarray, dt: float, rows: np.ndarray, F: np.ndarray, Q: np.ndarray
) -> None:
    """Every linear model's F(dt), Q(dt) as the kernel computes them (:func:`kernel.model_fq`), embedded
    into the union space: model r of the packed tables into F[rows[r]], Q[rows[r]] (its slots; slots of
    at least F's size are dropped: the inner bank's ZERO_STATE)."""
    _, _, _, kind, dims, slots, _, power, table, par, _ = kernel.unpack(ints, reals)
    Jl = dims.shape[0]
    dmax = slots.shape[0] // Jl if Jl else 1
    n = F.shape[1]
    Fo = np.empty((dmax, dmax))
    Qo = np.empty((dmax, dmax))
    for r in range(Jl):
        d = dims[r]
        kernel.model_fq(kind[r], r, d, dmax, power, table, par, dt, Fo, Qo)
        j = rows[r]
        for a in range(d):
            sa = slots[r * dmax + a]
            if sa >= n:
                continue
            for c in range(d):
                sc = slots[r * dmax + c]
                if sc >= n:
                    continue
                F[j, sa, sc] = Fo[a, c]
                Q[j, sa, sc] = Qo[a, c]


def rts(
    xs: np.ndarray, Ps: np.ndarray, Fs: np.ndarray, Qs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The RTS smoother of one linear model (the module docstring), as filterpy's ``rts_smoother``:
    filtered xs (N, n), Ps (N, n, n), Fs[k], Qs[k] the transition of k → k+1 (N, n, n; the last unused)."""
    N = len(xs)
    x, P = np.array(xs, float), np.array(Ps, float)
    for k in range(N - 2, -1, -1):
        Pp = Fs[k] @ P[k] @ Fs[k].T + Qs[k]
        G = P[k] @ Fs[k].T @ np.linalg.inv(Pp)
        x[k] = x[k] + G @ (x[k + 1] - Fs[k] @ x[k])
        P[k] = P[k] + G @ (P[k + 1] - Pp) @ G.T
    return x, P


class Transitions:
    """What the forward pass used for the step k → k+1 of every model: F, Q, b (union space) and the IMM
    transition M(dt), computed from the filtered estimate at k with the bank's own compiled functions
    (linear models: :func:`kernel.model_fq`; EKF members: their kind's transition (:func:`dispatch.transition`) at the
    forward linearisation point, in imm mode the mixed estimate of :func:`ekf_kernel._mix_target`).

    ``bank``: a :class:`~mm_estimator.core.bank.FilterBank` or an
    (:class:`~mm_estimator.core.member_bank.AugmentedBank`) without augmented_linear models."""

    def __init__(self, bank: FilterBank | AugmentedBank):
        self.bank = bank
        self.J = int(bank.J)
        self.n = int(bank.n)
        self.imm = bank.mode == 'imm'
        J, n = self.J, self.n
        self.own = np.zeros((J, n), np.bool_)
        self.angle = np.zeros(n, np.bool_)
        self.ekf: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        if isinstance(bank, FilterBank):
            self.own[:] = bank.own > 0
            self.inner: FilterBank | None = bank
            self.rows = np.arange(J, dtype=np.int64)
        elif isinstance(bank, AugmentedBank):
            if not getattr(bank, '_compiled', False) and bank.members:
                raise ValueError('augmented_linear models cannot be smoothed')
            self.own[:] = bank.own
            self.angle[bank.angle_states] = True
            self.inner = bank.inner
            self.rows = np.array(bank.linear, np.int64)
            for k, j in enumerate(bank.augmented):
                member = bank.members[k]
                slots = np.asarray(member.slots, np.int64)
                f = member.filter  # the member's kind (code, address) and packed parameters
                assert isinstance(f, EKFMember)
                self.ekf.append((j, slots, f.kind.copy(), f._ints.copy(), f._reals.copy()))
        else:
            raise TypeError(f'cannot smooth a {type(bank).__name__}')
        self.F = np.zeros((J, n, n))
        self.Q = np.zeros((J, n, n))
        self.b = np.zeros((J, n))
        self.X0 = np.zeros((J, n))
        self.P0 = np.zeros((J, n, n))
        local = np.full((J, n), -1, np.int64)
        for j in range(J):
            local[j, self.own[j]] = np.arange(int(self.own[j].sum()))
        self.local = local.ravel()
        self.angles = np.flatnonzero(self.angle).astype(np.int64)

    def markov(self, dt_ns: int) -> np.ndarray:
        """M(dt) of the step (imm), I otherwise."""
        if not self.imm:
            return np.eye(self.J)
        return np.asarray(self.bank.markov_matrix(dt_ns), float)

    def at(
        self, mu: np.ndarray, X: np.ndarray, P: np.ndarray, dt_ns: int, M: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F, Q, b (J, n, n / n) of the step of dt_ns from the filtered (μ, X, P)."""
        F, Q, b = self.F, self.Q, self.b
        F[:] = 0.0
        Q[:] = 0.0
        b[:] = 0.0
        dt = dt_ns * 1e-9
        inner = self.inner
        if inner is not None and len(self.rows):
            reals = inner._reals_for(dt_ns) if not inner.plain else inner._reals
            linear_fq(inner._ints, reals, dt, self.rows, F, Q)
        X0, P0 = self.X0, self.P0
        if self.imm:  # the forward pass's mixed estimates (unbiased mixing, angles unwrapped)
            Mf = np.ascontiguousarray(M, float).ravel()
            xs = np.zeros(self.n)
            for j in range(self.J):
                ek._mix_target(j, mu, Mf, X, P, self.local, self.angles, X0[j], P0[j], xs)
        else:
            X0[:], P0[:] = X, P
        if self.ekf:
            for j, slots, kind, ints, reals in self.ekf:
                xl = X0[j, slots].copy()
                d = len(slots)
                f = np.empty(d)
                Fl = np.empty((d, d))
                Ql = np.empty((d, d))
                s1 = np.empty((d, d))
                s2 = np.empty((d, d))
                status = dispatch.transition(
                    int(kind[0]), int(kind[1]), xl, dt, ints, reals, f, Fl, Ql, s1, s2
                )
                if status != 0:
                    raise ValueError(f'model {j}: its kind is not registered (unknown code)')
                F[j][np.ix_(slots, slots)] = Fl
                Q[j][np.ix_(slots, slots)] = 0.5 * (Ql + Ql.T)
                b[j, slots] = f - Fl @ xl
        return F, Q, b


@njit(cache=True)
def backward_linear(
    t: np.ndarray,
    restart: np.ndarray,
    mu: np.ndarray,
    X: np.ndarray,
    P: np.ndarray,
    ints: np.ndarray,
    reals: np.ndarray,
    rows: np.ndarray,
    M: np.ndarray,
    Mp: np.ndarray,
    own: np.ndarray,
    angle: np.ndarray,
    local: np.ndarray,
    angles: np.ndarray,
    interact: bool,
    mixed: bool,
    probabilities: int,
    final: np.ndarray,
    use_final: bool,
    nf: int,
    carry: np.ndarray,
    ps1: np.ndarray,
    Xs1: np.ndarray,
    Ps1: np.ndarray,
    out_p: np.ndarray,
    out_X: np.ndarray,
    out_P: np.ndarray,
    out_mean: np.ndarray,
    out_cov: np.ndarray,
) -> None:
    """:func:`backward_step` over a window of records K−1 .. 0 of a bank of linear models with constant
    tables (kinematic and coordinated-turn kinds; a constant transition matrix M, the IMM's, and Mp for
    the probabilities), in one compiled call: F, Q by :func:`linear_fq`, the mixed estimates by
    :func:`ekf_kernel._mix_target`, the fusion by :func:`kernel.fuse`.  ``carry`` = [t_{k+1}, restart_{k+1}]
    and (ps1, Xs1, Ps1) the smoothed record after the window, updated in place for the next window."""
    K = t.shape[0]
    J, n = X.shape[1], X.shape[2]
    F = np.zeros((J, n, n))
    Q = np.zeros((J, n, n))
    b = np.zeros((J, n))
    X0 = np.zeros((J, n))
    P0 = np.zeros((J, n, n))
    xs = np.zeros(n)
    Mf = M.copy().ravel()
    ps = np.zeros(J)
    Xs = np.zeros((J, n))
    Ps = np.zeros((J, n, n))
    mean = np.zeros(nf)
    cov = np.zeros((nf, nf))
    for r in range(K - 1, -1, -1):
        mur = np.ascontiguousarray(mu[r])
        Xr = np.ascontiguousarray(X[r])
        Pr = np.ascontiguousarray(P[r])
        if carry[1] != 0:
            ps[:] = mur
            Xs[:] = Xr
            Ps[:] = Pr
        else:
            dt = (carry[0] - t[r]) * 1e-9
            F[:] = 0.0
            Q[:] = 0.0
            linear_fq(ints, reals, dt, rows, F, Q)
            if interact:
                for j in range(J):
                    ek._mix_target(j, mur, Mf, Xr, Pr, local, angles, X0[j], P0[j], xs)
            else:
                X0[:] = Xr
                P0[:] = Pr
            backward_step(
                mur,
                Xr,
                Pr,
                F,
                Q,
                b,
                own,
                angle,
                Mp,
                interact,
                ps1,
                Xs1,
                Ps1,
                ps,
                Xs,
                Ps,
                X0,
                P0,
                mixed,
                probabilities,
            )
        if use_final:
            ps[:] = final
        kernel.fuse(Xs, Ps, ps, nf, mean, cov)
        out_p[r] = ps
        out_X[r] = Xs
        out_P[r] = Ps
        out_mean[r] = mean
        out_cov[r] = cov
        ps1[:] = ps
        Xs1[:] = Xs
        Ps1[:] = Ps
        carry[0] = t[r]
        carry[1] = restart[r]
