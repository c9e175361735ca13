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

**What is computed once** (:func:`step_into`).  Per step, what depends on the target model j alone is
computed J times, not once per pair: j's prior m⁰ʲ, S⁰ʲ = P⁻ (mixed), its Cholesky factor and inverse
(:func:`_prior`), the residuals wrap(x̂ʲ_{k+1|N} − m⁰ʲ), Pʲ_{k+1|N} − S⁰ʲ (:func:`_residuals`) and Λ, η
of the backward likelihood; the J² pairs take only what depends on both models: the pair prediction,
its likelihood (two d × d factors) and the pair's RTS step G = P_y F_jᵀ (P⁻)⁻¹ (P_y F_jᵀ computed once,
for the likelihood and the RTS step).  Where the models do not mix (floored, static: x̂⁰ʲ, P⁰ʲ = x̂ʲ,
Pʲ) the pair (j, j)'s prediction is j's prior.  Products run over F's nonzeros
(:func:`ekf_kernel.nonzeros`: the same numbers) and the symmetric ones as one triangle; the scratch is
allocated once per window of records (:func:`workspace`).  The RTS step is kept in the gain form,
P_y + G (P_{k+1|N} − P⁻) Gᵀ: regrouped as P_y + P_y D P_y with D = F_jᵀ (P⁻)⁻¹ (P_{k+1|N} − P⁻) (P⁻)⁻¹ F_j
(J products instead of J²) it loses digits where P⁻ is ill-conditioned (4e-8 against the extended RTS
of test_smooth.py's floored ugv slip member, where the gain form agrees to 1e-9).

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


@njit(cache=True, inline='always')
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
def _times_ft(
    A: np.ndarray,
    F: np.ndarray,
    j: int,
    sj: np.ndarray,
    nz: np.ndarray,
    cnt: np.ndarray,
    C: np.ndarray,
) -> None:
    """C = A F_jᵀ on j's rows sj (n x d): C[a, q] = Σ_e A[a, e] F_j[sj[q], e] over F_j's nonzeros
    (``nz[r, :cnt[r]]`` the columns of row r's, :func:`ekf_kernel.nonzeros`: the same numbers)."""
    n, d = A.shape[0], sj.shape[0]
    for a in range(n):
        for q in range(d):
            r = sj[q]
            v = 0.0
            for t in range(cnt[r]):
                e = nz[r, t]
                v += A[a, e] * F[j, r, e]
            C[a, q] = v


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


@njit(cache=True, inline='always')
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
    nz: np.ndarray,
    cnt: np.ndarray,
) -> None:
    """Model j's prediction of (x, Px) on its states sj: m = F_j x + b_j, S = F_j Px F_jᵀ + Q_j and
    C = Px F_jᵀ (n × d), over F_j's nonzeros (``nz``, ``cnt``: :func:`_times_ft`)."""
    d = sj.shape[0]
    for p in range(d):
        r = sj[p]
        v = b[j, r]
        for t in range(cnt[r]):
            e = nz[r, t]
            v += F[j, r, e] * x[e]
        m[p] = v
    _times_ft(Px, F, j, sj, nz, cnt, C)  # C = Px F_jᵀ on j's rows
    for p in range(d):  # S = Q_j + F_j C, lower triangle
        r = sj[p]
        for q in range(p + 1):
            v = Q[j, r, sj[q]]
            for t in range(cnt[r]):
                e = nz[r, t]
                v += F[j, r, e] * C[e, q]
            S[p, q] = v
    for p in range(d):
        for q in range(p + 1, d):
            S[p, q] = S[q, p]


# the slots of workspace()'s arrays
_S0, _L0, _L0I, _S0I, _DP, _LAM, _PJ = 0, 1, 2, 3, 4, 5, 6
_M0, _DX, _ETA, _OK, _VJ = 0, 1, 2, 3, 4
_PY, _C, _S, _SI, _A, _LL, _T, _G, _GDP, _DPP, _PW = 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10
_Y, _MV, _R, _BETA, _DXP, _VW = 0, 1, 2, 3, 4, 5


@njit(cache=True)
def workspace(J: int, n: int) -> tuple[np.ndarray, ...]:
    """The scratch of one backward step (:func:`step_into`) of J models of n union states, allocated once
    and reused by every record of a window (:func:`backward_linear`): per target model j its states
    (``idx[j, :d]``, d = ``idx[j, n]``), its prediction and what its RTS steps and its backward
    likelihood take from it; per pair (i, j) its y, P_y F_jᵀ (kept from the pair likelihood for the
    pair's RTS step); per source model i its pairs' smoothed estimates."""
    m = max(n, 1)
    return (
        np.zeros((J, m + 1), np.int64),  # idx: model j's states, their number last
        np.zeros((_PJ, J, m, m)),  # per j: S⁰, its factor L, L⁻¹, S⁻¹, Ps1 − S⁰, Λ
        np.zeros(
            (_VJ, J, max(m, 3))
        ),  # per j: m⁰, wrap(x̂s1 − m⁰), η, [S⁰ positive definite, log |S⁰|,
        # 1 where the pair (j, j)'s prediction is S⁰ (x̂⁰ʲ, P⁰ʲ = x̂ʲ, Pʲ)]
        np.zeros((J, J, m, m)),  # per pair: C = P_y F_jᵀ
        np.zeros((J, J, m)),  # per pair: y
        np.zeros((_PW, m, m)),  # scratch: P_y, C, S, S⁻¹, A, L, L⁻¹, G, G dP, dP
        np.zeros((_VW, m)),  # scratch: y, m, r, β, dx
        np.zeros((5, J, J)),  # L, λ, 1 where the pair's C, y are kept, the source's pair weights,
        # 1 where the pair's y, P_y are x̂ᵢ, Pᵢ (both models own every state, no angles)
        np.zeros((J, m)),  # the source's pair means
        np.zeros((J, m, m)),  # the source's pair covariances
        np.zeros((J, m, m), np.int64),  # per j: the nonzeros of F_j's rows (ekf_kernel.nonzeros)
        np.zeros((J, m), np.int64),  # their numbers
    )


@njit(cache=True, inline='always')
def _prior(
    j: int,
    sj: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    b: np.ndarray,
    x: np.ndarray,
    Px: np.ndarray,
    m: np.ndarray,
    S: np.ndarray,
    L: np.ndarray,
    Linv: np.ndarray,
    Si: np.ndarray,
    C: np.ndarray,
    nz: np.ndarray,
    cnt: np.ndarray,
) -> float:
    """Model j's prediction of (x, Px), m = F_j x + b_j, S = F_j Px F_jᵀ + Q_j and C = Px F_jᵀ
    (:func:`_predict`, over F_j's nonzeros ``nz``, ``cnt``), the factor S = L Lᵀ, L⁻¹ and
    S⁻¹ = L⁻ᵀ L⁻¹ (d × d); returns log |S|, NaN (L, S⁻¹ unset) when S is not positive definite."""
    d = sj.shape[0]
    _predict(j, sj, F, Q, b, x, Px, m, S, C, nz, cnt)
    ld = kernel.cholesky_inverse(S, Linv, L)
    if not math.isnan(ld):
        kernel.factor_inverse(Linv, Si, d)
    return ld


@njit(cache=True, inline='always')
def _residuals(
    sj: np.ndarray,
    angle: np.ndarray,
    xs1: np.ndarray,
    Ps1: np.ndarray,
    m: np.ndarray,
    S: np.ndarray,
    dx: np.ndarray,
    dP: np.ndarray,
) -> None:
    """What an RTS step into model j's smoothed (xs1, Ps1) at k+1 corrects its prediction (m, S) by, on j's
    states sj: dx = wrap(xs1 − m) (d), dP = Ps1 − S (d × d)."""
    d = sj.shape[0]
    for p in range(d):
        v = xs1[sj[p]] - m[p]
        dx[p] = _wrap(v) if angle[sj[p]] else v
        for q in range(d):
            dP[p, q] = Ps1[sj[p], sj[q]] - S[p, q]


@njit(cache=True, inline='always')
def _pair_rts(
    i: int,
    X: np.ndarray,
    P: np.ndarray,
    own: np.ndarray,
    angle: np.ndarray,
    y: np.ndarray,
    C: np.ndarray,
    S: np.ndarray,
    Si: np.ndarray,
    ok: bool,
    dx: np.ndarray,
    dP: np.ndarray,
    G: np.ndarray,
    GdP: np.ndarray,
    xo: np.ndarray,
    Po: np.ndarray,
) -> None:
    """One (extended) RTS step of the pair (i, j) into xo, Po on model i's states (union space, zero
    elsewhere): with model j's prediction P⁻ = S (d × d; S⁻¹ = Si, ``ok`` False: not positive definite,
    G by a solve), C = P_y F_jᵀ (n × d) and j's residuals dx, dP (:func:`_residuals`):
    G = C (P⁻)⁻¹, y|N = y + G dx, P_y|N = P_y + G dP Gᵀ (P_y is Pᵢ on i's states; angles wrapped about
    x̂ᵢ).  G, GdP: scratch (n × d)."""
    n = X.shape[1]
    d = S.shape[0]
    if ok:
        for a in range(n):
            if own[i, a]:
                for q in range(d):
                    v = 0.0
                    for p in range(d):
                        v += C[a, p] * Si[p, q]
                    G[a, q] = v
    else:  # P⁻ not positive definite (numerically): solve
        G[:, :] = np.linalg.solve(np.ascontiguousarray(S), np.ascontiguousarray(C.T)).T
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
            v = 0.0
            for e in range(d):
                v += G[a, e] * dP[e, q]
            GdP[a, q] = v
        xo[a] = X[i, a] + _wrap(s - X[i, a]) if angle[a] else s
    for a in range(n):  # lower triangle, mirrored
        if not own[i, a]:
            continue
        for c in range(a + 1):
            if not own[i, c]:
                continue
            v = P[i, a, c]
            for q in range(d):
                v += GdP[a, q] * G[c, q]
            Po[a, c] = v
            Po[c, a] = v


@njit(cache=True, inline='always')
def _merge(
    i: int,
    own: np.ndarray,
    angle: np.ndarray,
    w: np.ndarray,
    XP: np.ndarray,
    PP: np.ndarray,
    Xs: np.ndarray,
    Ps: np.ndarray,
) -> None:
    """Model i's smoothed estimate from its pairs' (XP[j], PP[j]) of weights w[j] (normalised; 0: no
    pair): x̂ᵢ|N = Σⱼ wⱼ x̂^{ij}, Pᵢ|N = Σⱼ wⱼ (P^{ij} + δⱼ δⱼᵀ), δⱼ = x̂^{ij} − x̂ᵢ|N (lower triangle,
    mirrored; angles wrapped)."""
    J, n = XP.shape
    for a in range(n):
        Xs[i, a] = 0.0
        for c in range(n):
            Ps[i, a, c] = 0.0
    for j in range(J):
        if w[j] > 0.0:
            for a in range(n):
                Xs[i, a] += w[j] * XP[j, a]
    for j in range(J):
        wj = w[j]
        if wj > 0.0:
            for a in range(n):
                da = XP[j, a] - Xs[i, a]
                for c in range(a + 1):
                    Ps[i, a, c] += wj * (PP[j, a, c] + da * (XP[j, c] - Xs[i, c]))
    for a in range(n):
        for c in range(a):  # the pairs' P^{ij} are symmetric (:func:`_pair_rts`): so is the sum
            Ps[i, c, a] = Ps[i, a, c]
        if angle[a] and own[i, a]:
            Xs[i, a] = _wrap(Xs[i, a])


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
    ws: tuple[np.ndarray, ...],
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
      Model j's prior m⁰ʲ, S⁰ʲ (its factors and inverse: :func:`_prior`) is read from ``ws``
      (:func:`workspace`), where :func:`step_into` left it for this step and for j's RTS steps; each
      pair's y and P_y F_jᵀ are kept there for its RTS step (:func:`_pair_rts`).  Plain loops,
      Cholesky factors (:func:`kernel.cholesky_inverse`)."""
    J, n = X.shape
    idx, PJ, VJ, CP, YP, PW, VW, JJ, _, _, NZ, CNT = ws
    m, r, beta, Py = VW[_MV], VW[_R], VW[_BETA], PW[_PY]
    for j in range(J):
        d = idx[j, n]
        sj = idx[j, :d]
        Sd, Sid, Ad, LLd, Td = (
            PW[_S, :d, :d],
            PW[_SI, :d, :d],
            PW[_A, :d, :d],
            PW[_LL, :d, :d],
            PW[_T, :d, :d],
        )
        Lamd, eta = PJ[_LAM, j, :d, :d], VJ[_ETA, j]
        S0i, m0 = PJ[_S0I, j, :d, :d], VJ[_M0, j]
        ok = True
        if kind != BACKWARD_LIKELIHOOD:
            for p in range(d):
                eta[p] = 0.0
        else:
            # Λ = (Pʲ_{k+1|N})⁻¹ − (S⁰ʲ)⁻¹, η = −(S⁰ʲ)⁻¹ wrap(m⁰ʲ − x̂ʲ_{k+1|N})
            ok = VJ[_OK, j, 0] != 0.0
            if ok:
                for p in range(d):
                    v = m0[p] - Xs1[j, sj[p]]
                    r[p] = _wrap(v) if angle[sj[p]] else v
                for p in range(d):
                    v = 0.0
                    for q in range(d):
                        v -= S0i[p, q] * r[q]
                    eta[p] = v
                for p in range(d):
                    for q in range(d):
                        Ad[p, q] = Ps1[j, sj[p], sj[q]]
                ok = not math.isnan(kernel.cholesky_inverse(Ad, Td, LLd))
            if ok:
                kernel.factor_inverse(Td, Lamd, d)
                for p in range(d):
                    for q in range(d):
                        Lamd[p, q] -= S0i[p, q]
        for i in range(J):
            L[i, j] = 0.0
            if not mu[i] * M[i, j] > 0.0:
                continue
            if not ok:
                L[i, j] = math.nan
                continue
            if i == j and VJ[_OK, j, 2] != 0.0:
                # the pair (j, j) from x̂ʲ, Pʲ = x̂⁰ʲ, P⁰ʲ (models that do not mix): j's prior, kept
                mi, Si, ld = VJ[_M0, j], S0i, VJ[_OK, j, 1]
            else:
                C = CP[i, j]  # kept for the pair's RTS step, with y
                if JJ[4, i, j] != 0.0:
                    _predict(j, sj, F, Q, b, X[i], P[i], m, Sd, C, NZ[j], CNT[j])
                else:
                    _pair_prior(i, j, X, P, own, angle, YP[i, j], Py)
                    _predict(j, sj, F, Q, b, YP[i, j], Py, m, Sd, C, NZ[j], CNT[j])
                JJ[2, i, j] = 1.0
                ld = kernel.cholesky_inverse(Sd, Td, LLd)
                if not math.isnan(ld):
                    kernel.factor_inverse(Td, Sid, d)
                mi, Si = m, Sid
            if math.isnan(ld):
                L[i, j] = math.nan
                continue
            sign = 1.0 if kind == MEAN_CORRECTION else -1.0  # r = ±(x̂ʲ_{k+1|N} − m_ij)
            for p in range(d):
                v = sign * (Xs1[j, sj[p]] - mi[p])
                r[p] = _wrap(v) if angle[sj[p]] else v
            q2 = 0.0
            for p in range(d):
                v = 0.0
                for q in range(d):
                    v += Si[p, q] * r[q]
                beta[p] = v + eta[p]
                q2 += r[p] * v
            if kind == MEAN_CORRECTION:
                L[i, j] = -0.5 * (q2 + ld)
                continue
            for p in range(d):  # S_ij⁻¹ and Λ are exactly symmetric (kernel.factor_inverse), A too
                for q in range(d):
                    Ad[p, q] = Si[p, q] + Lamd[p, q]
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
    mode recursion's code (:data:`PROBABILITIES`; an unknown code is an error).  :func:`step_into` with
    its scratch allocated here (a loop of steps allocates it once: :func:`workspace`)."""
    J, n = X.shape
    step_into(mu, X, P, F, Q, b, own, angle, M, interact, ps1, Xs1, Ps1, ps, Xs, Ps, X0, P0, mixed,
              probabilities, workspace(J, n))  # fmt: skip


@njit(cache=True)
def step_into(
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
    ws: tuple[np.ndarray, ...],
) -> None:
    """:func:`backward_step` with its scratch ``ws`` (:func:`workspace`).  In order:

    1. per target model j (J times), with ``mixed`` or ``BACKWARD_LIKELIHOOD``: the forward pass's own
       prior of j, m⁰ʲ = F_j x̂⁰ʲ + b_j, S⁰ʲ = F_j P⁰ʲ F_jᵀ + Q_j, its factor and inverse (:func:`_prior`),
       and with ``mixed`` j's residuals wrap(x̂ʲ_{k+1|N} − m⁰ʲ), Pʲ_{k+1|N} − S⁰ʲ (:func:`_residuals`): the
       same for every source model i;
    2. the pair log-likelihoods (:func:`pair_loglik`, which reads j's prior from step 1 and keeps each
       pair's y, P_y F_jᵀ), and the backward probabilities ps and transition λ
       (:func:`corrected_probabilities`; ``KIM``: L = 0);
    3. per source model i, the weights λ_{j|i} (normalised over its pairs; ``interact`` False: its own
       pair alone), each pair's RTS step (:func:`_pair_rts`; P_y F_jᵀ from step 2 where it was kept)
       and their merge (:func:`_merge`).  Without ``mixed`` (Kim's pair prediction F_j y + b_j,
       F_j P_y F_jᵀ + Q_j) the prediction and residuals are the pair's own, computed here."""
    J, n = X.shape
    if (
        probabilities != KIM
        and probabilities != MEAN_CORRECTION
        and probabilities != BACKWARD_LIKELIHOOD
    ):
        raise ValueError('backward_step: unknown probabilities code (see smoother.PROBABILITIES)')
    idx, PJ, VJ, CP, YP, PW, VW, JJ, XP, PP, NZ, CNT = ws
    L, lam, kept, plain = JJ[0], JJ[1], JJ[2], JJ[4]
    angles = False
    for a in range(n):
        angles = angles or angle[a]
    for j in range(J):
        d = 0
        for a in range(n):
            if own[j, a]:
                idx[j, d] = a
                d += 1
        idx[j, n] = d
        ek.nonzeros(F[j], NZ[j], CNT[j])
        VJ[_OK, j, 2] = 0.0
    for j in range(J):
        for i in range(J):
            kept[i, j] = 0.0
            plain[i, j] = 1.0 if idx[i, n] == n and idx[j, n] == n and not angles else 0.0
    if mixed or probabilities == BACKWARD_LIKELIHOOD:
        for j in range(J):
            d = idx[j, n]
            sj = idx[j, :d]
            S0 = PJ[_S0, j, :d, :d]
            same = (
                plain[j, j] != 0.0
            )  # x̂⁰ʲ, P⁰ʲ = x̂ʲ, Pʲ: the pair (j, j)'s prediction is j's prior
            for a in range(n):
                same = same and X0[j, a] == X[j, a]
                for c in range(n):
                    same = same and P0[j, a, c] == P[j, a, c]
            ld = _prior(j, sj, F, Q, b, X0[j], P0[j], VJ[_M0, j], S0, PJ[_L0, j, :d, :d],
                        PJ[_L0I, j, :d, :d], PJ[_S0I, j, :d, :d], CP[j, j] if same else PW[_C],
                        NZ[j], CNT[j])  # fmt: skip
            ok = not math.isnan(ld)
            VJ[_OK, j, 0] = 1.0 if ok else 0.0
            VJ[_OK, j, 1] = ld
            if same:  # its C, y (x̂ʲ) are kept for the pair's RTS step and its likelihood
                VJ[_OK, j, 2] = 1.0
                kept[j, j] = 1.0
            if mixed:
                _residuals(
                    sj, angle, Xs1[j], Ps1[j], VJ[_M0, j], S0, VJ[_DX, j], PJ[_DP, j, :d, :d]
                )
    if probabilities == KIM:
        for i in range(J):
            for j in range(J):
                L[i, j] = 0.0
    else:
        pair_loglik(X, P, F, Q, b, own, angle, mu, M, Xs1, Ps1, X0, P0, probabilities, L, ws)
    corrected_probabilities(mu, M, L, ps1, ps, lam)
    y, Py, C = VW[_Y], PW[_PY], PW[_C]
    for i in range(J):
        total = 0.0
        for j in range(J):
            if interact or j == i:
                total += max(lam[i, j] if interact else 1.0, 0.0)
        if total <= 0.0:  # no pair (λ's rows sum to 1: not reached): left 0
            for a in range(n):
                Xs[i, a] = 0.0
                for c in range(n):
                    Ps[i, a, c] = 0.0
            continue
        w = JJ[3, i]
        for j in range(J):
            lij = 0.0
            if interact or j == i:
                lij = (lam[i, j] if interact else 1.0) / total
            w[j] = lij
            if lij <= 0.0:
                continue
            d = idx[j, n]
            sj = idx[j, :d]
            G, GdP = PW[_G, :, :d], PW[_GDP, :, :d]
            if mixed:
                if kept[i, j] != 0.0:  # from the pair likelihood
                    yij, Cij = (X[i] if plain[i, j] != 0.0 else YP[i, j]), CP[i, j, :, :d]
                elif plain[i, j] != 0.0:
                    _times_ft(P[i], F, j, sj, NZ[j], CNT[j], C)
                    yij, Cij = X[i], C[:, :d]
                else:
                    _pair_prior(i, j, X, P, own, angle, y, Py)
                    _times_ft(Py, F, j, sj, NZ[j], CNT[j], C)
                    yij, Cij = y, C[:, :d]
                _pair_rts(i, X, P, own, angle, yij, Cij, PJ[_S0, j, :d, :d], PJ[_S0I, j, :d, :d],
                          VJ[_OK, j, 0] != 0.0, VJ[_DX, j], PJ[_DP, j, :d, :d], G, GdP, XP[j],
                          PP[j])  # fmt: skip
            else:
                _pair_prior(i, j, X, P, own, angle, y, Py)
                S, Si, dP = PW[_S, :d, :d], PW[_SI, :d, :d], PW[_DPP, :d, :d]
                ok = not math.isnan(_prior(j, sj, F, Q, b, y, Py, VW[_MV], S, PW[_LL, :d, :d],
                                           PW[_T, :d, :d], Si, C, NZ[j], CNT[j]))  # fmt: skip
                _residuals(sj, angle, Xs1[j], Ps1[j], VW[_MV], S, VW[_DXP], dP)
                _pair_rts(i, X, P, own, angle, y, C[:, :d], S, Si, ok, VW[_DXP], dP, G, GdP, XP[j],
                          PP[j])  # fmt: skip
        _merge(i, own, angle, w, XP, PP, Xs, Ps)


@njit(cache=True)
def linear_fq(
    ints: np.ndarray, reals: np.ndarray, dt: float, rows: np.ndarray, F: np.ndarray, Q: np.ndarray
) -> None:
    """Every linear model's F(dt), Q(dt) as the kernel computes them (:func:`kernel.model_fq`), embedded
    into the union space: model r of the packed tables into F[rows[r]], Q[rows[r]] (its slots; slots of
    at least F's size are dropped: the inner bank's ZERO_STATE)."""
    dmax = max(ints[2], 1)
    fq_into(ints, reals, dt, rows, F, Q, np.empty((dmax, dmax)), np.empty((dmax, dmax)))


@njit(cache=True)
def fq_into(
    ints: np.ndarray,
    reals: np.ndarray,
    dt: float,
    rows: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    Fo: np.ndarray,
    Qo: np.ndarray,
) -> None:
    """:func:`linear_fq` with its scratch Fo, Qo (dmax × dmax at least, dmax = ints[2], the packed tables'
    largest model) given: a loop over records allocates it once."""
    _, _, _, kind, dims, slots, _, power, table, par, _ = kernel.unpack(ints, reals)
    Jl = dims.shape[0]
    dmax = slots.shape[0] // Jl if Jl else 1
    n = F.shape[1]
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
    mur = np.zeros(J)
    Xr = np.zeros((J, n))
    Pr = np.zeros((J, n, n))
    ws = workspace(J, n)
    dmax = max(ints[2], 1)
    Fo, Qo = np.empty((dmax, dmax)), np.empty((dmax, dmax))
    for r in range(K - 1, -1, -1):
        mur[:] = mu[r]
        Xr[:] = X[r]
        Pr[:] = P[r]
        if carry[1] != 0:
            ps[:] = mur
            Xs[:] = Xr
            Ps[:] = Pr
        else:
            dt = (carry[0] - t[r]) * 1e-9
            F[:] = 0.0
            Q[:] = 0.0
            fq_into(ints, reals, dt, rows, F, Q, Fo, Qo)
            if interact:
                for j in range(J):
                    ek._mix_target(j, mur, Mf, Xr, Pr, local, angles, X0[j], P0[j], xs)
            else:
                X0[:] = Xr
                P0[:] = Pr
            step_into(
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
                ws,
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
