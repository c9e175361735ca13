"""The bank's step for linear-Gaussian models, compiled with numba: the one implementation of the step.

Written as plain loops beside the lecture's formulas (Knudsen, "Model uncertainty and validation");
the node, replay, validate and fit all run it through :class:`~mm_estimator.core.bank.FilterBank`.
For model j (its own states, union-space storage, see bank.py):

* predict:      x̂⁻ = F x̂,   P⁻ = F P Fᵀ + Q            (F, Q of the step's dt)
* innovation:   ỹ = y − H x̂⁻  (angles wrapped to [−π, π))
* its covariance (the output prediction error's):    P^y = S = H P⁻ Hᵀ + R = L Lᵀ, R = s_j R_msg with
                model j's noise scale s_j (its measurement-fault hypothesis, 1 by default)
* gain:         K = P⁻ Hᵀ S⁻¹ = P⁻ Hᵀ L⁻ᵀ L⁻¹
* update:       x̂⁺ = x̂⁻ + K ỹ,   P⁺ = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ   (Joseph form, symmetrised)
* likelihood:   log p(ỹ|m^j) = −½ (m log 2π + log|S|) − ½ ỹᵀ S⁻¹ ỹ,   ỹᵀ S⁻¹ ỹ = |L⁻¹ ỹ|²
* Bayes:        p(m^j|Y_k) = p(ỹ_k|m^j) p(m^j|Y_{k−1}) / Σ_i p(ỹ_k|m^i) p(m^i|Y_{k−1})   (log domain)
* floor:        no probability below the floor (the lecture's adaptive method)
* IMM mixing:   c̄_j = Σ_i M_ij μ_i,  μ_{i|j} = M_ij μ_i / c̄_j,  x̂^{0j} = Σ_i μ_{i|j} x̂^{i→j},
                P^{0j} = Σ_i μ_{i|j} (P^{i→j} + (x̂^{i→j} − x̂^{0j})(x̂^{i→j} − x̂^{0j})ᵀ)
* fusion:       x̂ = Σ_j p_j x̂^j,   P = Σ_j p_j (P^j + (x̂^j − x̂)(x̂^j − x̂)ᵀ)

``cache=True`` keeps the machine code beside the module (``__pycache__``); ``make venv`` compiles it
once (:mod:`mm_estimator.warmup`).  With ``NUMBA_DISABLE_JIT=1`` the same functions run as plain Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mm_estimator.core import dispatch
from mm_estimator.core.status import BACKWARD as BACKWARD  # the step statuses, re-exported
from mm_estimator.core.status import GATED as GATED
from mm_estimator.core.status import NOT_FINITE as NOT_FINITE
from mm_estimator.core.status import NOT_POSITIVE_DEFINITE as NOT_POSITIVE_DEFINITE
from mm_estimator.core.status import SIZE_MISMATCH as SIZE_MISMATCH
from mm_estimator.core.status import UNKNOWN_KIND as UNKNOWN_KIND
from mm_estimator.core.status import UPDATED as UPDATED

LOG_2PI = math.log(2.0 * math.pi)

# model kinds of the kernel: F, Q as monomials c dt^p (the kinematic kinds), the coordinated turn in
# closed form, F, Q given per step by the caller (``linear`` models, computed once per new dt), or a
# registered kind's compiled (F, Q)(dt) called through its address (:func:`dispatch.linear`)
KINEMATIC, TURN, TABLE, COMPILED = 0, 1, 2, 3
COMPILED_HEAD = 4
"""A COMPILED model's descriptor in its ``power`` block: code, address, ni, nr, then its ni packed ints;
its nr packed reals are the first of its ``table`` block."""
# probability modes
STATIC, FLOORED, IMM = 0, 1, 2

# (x − sin x)/x³ = Σ_k (−1)^k x^{2k}/(2k+3)!, Horner coefficients (highest power first)
_SERIES = np.array([(-1) ** k / math.factorial(2 * k + 3) for k in range(9)][::-1])


@njit(cache=True)
def x_minus_sin_over_x3(x: float) -> float:
    """(x − sin x)/x³, by its series for |x| < 1 (9 terms) where the direct form cancels."""
    if abs(x) >= 1.0:
        return (x - math.sin(x)) / x**3
    x2 = x * x
    acc = 0.0
    for c in _SERIES:
        acc = acc * x2 + c
    return acc


@njit(cache=True)
def turn_fq(turn_rate: float, q: float, T: float, F: np.ndarray, Q: np.ndarray) -> None:
    """The coordinated turn's exact F, Q (states [x, y, vx, vy]) into F, Q (4 x 4).

    With x = ωT, h = x/2:  F = [[I, Φ], [0, R(x)]],  Φ = [[T sin x/x, −(1 − cos x)/ω], [(1 − cos x)/ω, T sin x/x]];
    Q = q [[α I, β I − γ J], [β I + γ J, T I]],  α = 2(x − sin x)/ω³,  β = (1 − cos x)/ω²,  γ = (x − sin x)/ω²,
    with 1 − cos x = 2 sin²h (no cancellation)."""
    x = turn_rate * T
    h = 0.5 * x
    sh = math.sin(h) / h if h != 0.0 else 1.0
    sinc = math.sin(x) / x if x != 0.0 else 1.0
    f1 = x_minus_sin_over_x3(x)
    c, s = math.cos(x), math.sin(x)
    a = T * sinc
    b = T * h * sh * sh
    alpha = q * (2.0 * T**3 * f1)
    beta = q * (0.5 * T * T * sh * sh)
    gamma = q * (T * T * x * f1)
    qT = q * T
    F[:, :] = 0.0
    F[0, 0] = F[1, 1] = 1.0
    F[0, 2], F[0, 3], F[1, 2], F[1, 3] = a, -b, b, a
    F[2, 2], F[2, 3], F[3, 2], F[3, 3] = c, -s, s, c
    Q[0, 0], Q[0, 1], Q[0, 2], Q[0, 3] = alpha, 0.0, beta, gamma
    Q[1, 0], Q[1, 1], Q[1, 2], Q[1, 3] = 0.0, alpha, -gamma, beta
    Q[2, 0], Q[2, 1], Q[2, 2], Q[2, 3] = beta, -gamma, qT, 0.0
    Q[3, 0], Q[3, 1], Q[3, 2], Q[3, 3] = gamma, beta, 0.0, qT


@njit(cache=True)
def model_fq(
    kind: int,
    j: int,
    d: int,
    dmax: int,
    power: np.ndarray,
    table: np.ndarray,
    par: np.ndarray,
    dt: float,
    F: np.ndarray,
    Q: np.ndarray,
) -> bool:
    """Model j's own F(dt), Q(dt) (d x d) into F, Q; ``power`` and ``table`` the flat (J, 2, dmax, dmax)
    tables, ``par`` the (J, 2) parameters (indexed in place: a view per model costs a reference count).
    KINEMATIC: F_ab = c_ab dt^p_ab (c in ``table``); TURN: :func:`turn_fq` with ω, q = par[j];
    TABLE: F, Q = table (the caller's, for this dt); COMPILED: the registered kind's (F, Q)(dt) through
    its address (:func:`dispatch.linear`; its descriptor :data:`COMPILED_HEAD`).  Returns False for
    another code, or a compiled kind unknown or failing (F, Q unset)."""
    dd = dmax * dmax
    o = j * 2 * dd
    if kind == TURN:
        turn_fq(par[2 * j], par[2 * j + 1], dt, F, Q)
    elif kind == KINEMATIC:
        for a in range(d):
            for b in range(d):
                F[a, b] = table[o + a * dmax + b] * dt ** power[o + a * dmax + b]
                Q[a, b] = table[o + dd + a * dmax + b] * dt ** power[o + dd + a * dmax + b]
    elif kind == TABLE:
        for a in range(d):
            for b in range(d):
                F[a, b] = table[o + a * dmax + b]
                Q[a, b] = table[o + dd + a * dmax + b]
    elif kind == COMPILED:
        ni, nr = power[o + 2], power[o + 3]
        return dispatch.linear(power[o], power[o + 1], d, dt, power, o + COMPILED_HEAD, ni, table, o,
                               nr, F, Q) == 0  # fmt: skip
    else:
        return False
    return True


@njit(cache=True, inline='always')
def predict_covariance(
    F: np.ndarray, Q: np.ndarray, P: np.ndarray, FP: np.ndarray, out: np.ndarray, sym: bool
) -> None:
    """P⁻ = F P Fᵀ + Q into P (d x d, in place; symmetrised, ½ (P⁻ + P⁻ᵀ), when ``sym``); FP and ``out``
    scratch (d x d)."""
    d = P.shape[0]
    for a in range(d):
        for b in range(d):
            acc = 0.0
            for e in range(d):
                acc += F[a, e] * P[e, b]
            FP[a, b] = acc
    for a in range(d):
        for b in range(d):
            acc = Q[a, b]
            for e in range(d):
                acc += FP[a, e] * F[b, e]
            out[a, b] = acc
    for a in range(d):
        for b in range(d):
            P[a, b] = 0.5 * (out[a, b] + out[b, a]) if sym else out[a, b]


@njit(cache=True)
def cholesky_inverse(S: np.ndarray, Linv: np.ndarray, L: np.ndarray) -> float:
    """S = L Lᵀ (m x m): writes L and L⁻¹ (lower triangular) into L and Linv and returns
    log|S| = 2 Σ log L_aa; NaN when S is not positive definite (or not finite)."""
    m = S.shape[0]
    log_det = 0.0
    for a in range(m):
        for b in range(a + 1):
            v = S[a, b]
            for c in range(b):
                v -= L[a, c] * L[b, c]
            if a == b:
                if not v > 0.0 or not v < math.inf:  # also NaN
                    return math.nan
                L[a, a] = math.sqrt(v)
                log_det += math.log(v)
                for c in range(a + 1, m):
                    L[a, c] = 0.0
            else:
                L[a, b] = v / L[b, b]
    # L⁻¹ by forward substitution, column by column
    for b in range(m):
        for a in range(m):
            Linv[a, b] = 0.0
        Linv[b, b] = 1.0 / L[b, b]
        for a in range(b + 1, m):
            v = 0.0
            for c in range(b, a):
                v -= L[a, c] * Linv[c, b]
            Linv[a, b] = v / L[a, a]
    return log_det


# ----------------------------------------------------------------------------- the update, written once
# (the linear step below and the EKF's, core/ekf_kernel.py, call these; d, m the sizes used of the
# possibly wider scratch; ``yo``, ``wo``: offsets into flat arrays)


@njit(cache=True, inline='always')
def residual(z: float, h: float, angle: bool) -> float:
    """ỹ_r = z_r − h_r, wrapped to [−π, π) for an angle."""
    v = z - h
    if angle:
        v = (v + math.pi) % (2.0 * math.pi) - math.pi
    return v


@njit(cache=True, inline='always')
def whiten(Linv: np.ndarray, y: np.ndarray, yo: int, w: np.ndarray, wo: int, m: int) -> float:
    """w[wo : wo + m] = L⁻¹ ỹ with ỹ = y[yo : yo + m], S = L Lᵀ; returns ỹᵀ S⁻¹ ỹ = |L⁻¹ ỹ|²."""
    v2 = 0.0
    for r in range(m):
        acc = 0.0
        for q in range(r + 1):
            acc += Linv[r, q] * y[yo + q]
        w[wo + r] = acc
        v2 += acc * acc
    return v2


@njit(cache=True, inline='always')
def log_likelihood(log_det: float, nis: float, m: int) -> float:
    """log N(ỹ; 0, S) = −½ (m log 2π + log|S| + ỹᵀ S⁻¹ ỹ)."""
    return -0.5 * (m * LOG_2PI + log_det + nis)


@njit(cache=True, inline='always')
def factor_inverse(Linv: np.ndarray, Sinv: np.ndarray, m: int) -> None:
    """S⁻¹ = L⁻ᵀ L⁻¹ (m x m) into Sinv, from L⁻¹ (lower triangular) of S = L Lᵀ
    (:func:`cholesky_inverse`)."""
    for r in range(m):
        for q in range(m):
            v = 0.0
            for e in range(max(r, q), m):
                v += Linv[e, r] * Linv[e, q]
            Sinv[r, q] = v


@njit(cache=True, inline='always')
def gain(
    PHt: np.ndarray, Linv: np.ndarray, Sinv: np.ndarray, K: np.ndarray, d: int, m: int
) -> None:
    """K = P⁻ Hᵀ S⁻¹ (d x m) into K, with S⁻¹ = L⁻ᵀ L⁻¹ into Sinv (m x m)."""
    factor_inverse(Linv, Sinv, m)
    for a in range(d):
        for r in range(m):
            v = 0.0
            for q in range(m):
                v += PHt[a, q] * Sinv[q, r]
            K[a, r] = v


@njit(cache=True, inline='always')
def update_mean(
    xp: np.ndarray, K: np.ndarray, y: np.ndarray, yo: int, xn: np.ndarray, j: int, d: int, m: int
) -> None:
    """x̂⁺ = x̂⁻ + K ỹ into row j of xn (d), ỹ = y[yo : yo + m] (indices, not views: a view costs a
    reference count)."""
    for a in range(d):
        v = xp[a]
        for r in range(m):
            v += K[a, r] * y[yo + r]
        xn[j, a] = v


@njit(cache=True, inline='always')
def joseph(
    T: np.ndarray,
    P: np.ndarray,
    K: np.ndarray,
    R3: np.ndarray,
    rj: int,
    TP: np.ndarray,
    out: np.ndarray,
    d: int,
    m: int,
    s: float,
) -> None:
    """The Joseph form P⁺ = T P⁻ Tᵀ + K R Kᵀ, T = I − K H (d x d, the caller's), R = s R3[rj] (s: the
    model's noise scale), into ``out`` (d x d, not symmetrised); TP scratch (d x d)."""
    for a in range(d):
        for b in range(d):
            v = 0.0
            for e in range(d):
                v += T[a, e] * P[e, b]
            TP[a, b] = v
    for a in range(d):
        for b in range(d):
            v = 0.0
            for e in range(d):
                v += TP[a, e] * T[b, e]
            for r in range(m):
                kr = 0.0
                for q in range(m):
                    kr += s * R3[rj, r, q] * K[b, q]
                v += K[a, r] * kr
            out[a, b] = v


@njit(cache=True)
def bayes_floor(
    prior: np.ndarray, log_likelihood: np.ndarray, floor: float, out: np.ndarray
) -> None:
    """p(m^j|Y_k) ∝ p(ỹ_k|m^j) p(m^j|Y_{k−1}) in the log domain, then the floor, into ``out``.

    a_j = log p(m^j|Y_{k−1}) + log p(ỹ_k|m^j);  p_j = exp(a_j − max a) / Σ_i exp(a_i − max a), so nothing
    underflows.  A non-finite log-likelihood counts as zero likelihood; if no model has a finite one the
    prior is kept.  Then no probability below ``floor`` (:func:`apply_floor`)."""
    J = prior.shape[0]
    top = -math.inf
    for j in range(J):  # out holds a_j first
        v = log_likelihood[j]
        if prior[j] > 0.0 and -math.inf < v < math.inf:
            out[j] = math.log(prior[j]) + v
        else:
            out[j] = -math.inf
        if out[j] > top:
            top = out[j]
    if top == -math.inf:
        for j in range(J):
            out[j] = prior[j]
    else:
        s = 0.0
        for j in range(J):
            out[j] = math.exp(out[j] - top)
            s += out[j]
        for j in range(J):
            out[j] /= s
    apply_floor(out, floor)


@njit(cache=True)
def apply_floor(p: np.ndarray, floor: float) -> None:
    """The lecture's adaptive method, in place: no probability below ``floor``.

    Models under the floor sit exactly at it; the others share 1 − (count at floor)·floor in proportion to
    their probabilities, and a model that this pushes under the floor joins those at it.  In sorted order
    p_(1) ≤ … ≤ p_(J) the models at the floor are the first k, k the smallest count with
    p_(k+1) (1 − k·floor) ≥ floor Σ_{i>k} p_(i)."""
    J = p.shape[0]
    if floor <= 0.0 or p.min() >= floor:
        return
    tail = 0.0
    for j in range(J):
        tail += p[j]
    # the models in sorted order (ties by index, as a stable sort), found one at a time: the next is the
    # least (p_i, i) after the last one taken, so nothing is allocated
    k = 0
    lv, li = -math.inf, -1
    while k < J:
        nv, ni = math.inf, J
        for i in range(J):
            v = p[i]
            if (v > lv or (v == lv and i > li)) and (v < nv or (v == nv and i < ni)):
                nv, ni = v, i
        if nv * (1.0 - floor * k) >= floor * tail:
            break
        tail -= nv
        k += 1
        lv, li = nv, ni
    scale = (1.0 - floor * k) / tail
    # the first k in that order, those up to (lv, li), sit at the floor; the others are scaled
    for i in range(J):
        if k > 0 and (p[i] < lv or (p[i] == lv and i <= li)):
            p[i] = floor
        else:
            p[i] *= scale


@njit(cache=True)
def imm_mix(
    prob: np.ndarray,
    M: np.ndarray,
    x: np.ndarray,
    P: np.ndarray,
    local: np.ndarray,
    cbar: np.ndarray,
    X0: np.ndarray,
    P0: np.ndarray,
    xij: np.ndarray,
) -> None:
    """IMM interaction into c̄, x̂⁰, P⁰ (``M[i J + j]`` = P(model i → model j), rows summing to 1; ``local`` (J n) flat).

    c̄_j = Σ_i M_ij μ_i,  μ_{i|j} = M_ij μ_i / c̄_j,  x̂^{0j} = Σ_i μ_{i|j} x̂^{i→j},
    P^{0j} = Σ_i μ_{i|j} (P^{i→j} + (x̂^{i→j} − x̂^{0j})(x̂^{i→j} − x̂^{0j})ᵀ).
    x̂^{i→j} is model i's estimate of the states both models have, with the states only model j has
    filled in from model j's own estimate and covariance (cross-covariance zero); states model j lacks
    are zero.  For equal state spaces this is the standard IMM.  ``xij``: scratch of at least n."""
    J, n = x.shape
    for j in range(J):
        c = 0.0
        for i in range(J):
            c += M[i * J + j] * prob[i]
        cbar[j] = c
    X0[:, :] = 0.0
    P0[:, :, :] = 0.0
    for j in range(J):
        div = cbar[j] if cbar[j] > 0.0 else 1.0
        for i in range(J):  # x̂^{0j} = Σ_i μ_{i|j} x̂^{i→j}
            mu = M[i * J + j] * prob[i] / div
            for a in range(n):
                if local[j * n + a] >= 0:
                    X0[j, a] += mu * (x[i, a] if local[i * n + a] >= 0 else x[j, a])
        for i in range(J):
            mu = M[i * J + j] * prob[i] / div
            for a in range(n):
                if local[j * n + a] >= 0:
                    xij[a] = (x[i, a] if local[i * n + a] >= 0 else x[j, a]) - X0[j, a]
            for a in range(n):
                if local[j * n + a] < 0:
                    continue
                ia = local[i * n + a] >= 0
                for b in range(n):
                    if local[j * n + b] < 0:
                        continue
                    ib = local[i * n + b] >= 0
                    if ia and ib:
                        pab = P[i, a, b]
                    elif not ia and not ib:
                        pab = P[j, a, b]
                    else:
                        pab = 0.0
                    P0[j, a, b] += mu * (pab + xij[a] * xij[b])


# The models' constant description, packed so that a step passes two arrays instead of ten (numba's
# dispatch costs about 60 ns per argument).  ``ints`` (int64): J, n, dmax, nf, mode, then kind (J),
# dims (J), slots (J, dmax), local (J, n), power (J, 2, dmax, dmax).  ``reals`` (float64): floor, then
# table (J, 2, dmax, dmax), par (J, 2), M (J, J).  A COMPILED model's power and table blocks hold its
# descriptor and packed parameters instead (:data:`COMPILED_HEAD`; the bank makes dmax large enough).
HEADER = 5


def pack_ints(
    nf: int,
    mode: int,
    kind: np.ndarray,
    dims: np.ndarray,
    slots: np.ndarray,
    local: np.ndarray,
    power: np.ndarray,
) -> np.ndarray:
    """The ``ints`` of the packed model description (layout above)."""
    J, dmax = slots.shape
    head = np.array([J, local.shape[1], dmax, nf, mode], np.int64)
    parts = (head, kind, dims, slots, local, power)
    return np.concatenate([np.ascontiguousarray(a, np.int64).ravel() for a in parts])


def pack_reals(floor: float, table: np.ndarray, par: np.ndarray, M: np.ndarray) -> np.ndarray:
    """The ``reals`` of the packed model description (layout above)."""
    parts = (np.array([floor]), table, par, M)
    return np.concatenate([np.ascontiguousarray(a, np.float64).ravel() for a in parts])


def reals_m_offset(J: int, dmax: int) -> int:
    """Where M starts in ``reals``."""
    return 1 + J * 2 * dmax * dmax + 2 * J


@njit(cache=True, inline='always')
def unpack(
    ints: np.ndarray, reals: np.ndarray
) -> tuple[
    int,
    int,
    float,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
]:
    """(nf, mode, floor, kind, dims, slots, local, power, table, par, M): flat views of the packed tables
    (slices: numba's reshape would cost about 40 ns each, every step); row j of slots is
    slots[j dmax : (j + 1) dmax], of local local[j n : (j + 1) n], model j's power and table
    [j 2 dmax² : (j + 1) 2 dmax²], its par [2 j : 2 j + 2], M[i, j] is M[i J + j]."""
    J, n, dmax, nf, mode = ints[0], ints[1], ints[2], ints[3], ints[4]
    o = HEADER
    kind = ints[o : o + J]
    o += J
    dims = ints[o : o + J]
    o += J
    slots = ints[o : o + J * dmax]
    o += J * dmax
    local = ints[o : o + J * n]
    o += J * n
    power = ints[o : o + J * 2 * dmax * dmax]
    r = 1
    table = reals[r : r + J * 2 * dmax * dmax]
    r += J * 2 * dmax * dmax
    par = reals[r : r + 2 * J]
    r += 2 * J
    M = reals[r : r + J * J]
    return nf, mode, reals[0], kind, dims, slots, local, power, table, par, M


@njit(cache=True)
def predict(x: np.ndarray, P: np.ndarray, ints: np.ndarray, reals: np.ndarray, dt: float) -> int:
    """Every model predicted by dt in place (no measurement): x̂ = F x̂, P = F P Fᵀ + Q (symmetrised).
    Returns UPDATED, or UNKNOWN_KIND (a model's form unknown: nothing changed)."""
    _, _, _, kind, dims, slots, _, power, table, par, _ = unpack(ints, reals)
    J = x.shape[0]
    dd = (slots.shape[0] // J) ** 2
    for j in range(J):  # every form known (a compiled one's address too) before anything changes
        if (
            kind[j] < KINEMATIC
            or kind[j] > COMPILED
            or (kind[j] == COMPILED and power[j * 2 * dd + 1] == 0)
        ):
            return UNKNOWN_KIND
    dmax = slots.shape[0] // x.shape[0]
    F = np.empty((dmax, dmax))
    Q = np.empty((dmax, dmax))
    xo = np.empty(dmax)
    Po = np.empty((dmax, dmax))
    FP = np.empty((dmax, dmax))
    for j in range(J):
        d = dims[j]
        s = slots[j * dmax : (j + 1) * dmax]
        if not model_fq(kind[j], j, d, dmax, power, table, par, dt, F, Q):
            return UNKNOWN_KIND
        for a in range(d):
            v = 0.0
            for b in range(d):
                v += F[a, b] * x[j, s[b]]
            xo[a] = v
        for a in range(d):
            for b in range(d):
                v = 0.0
                for c in range(d):
                    v += F[a, c] * P[j, s[c], s[b]]
                FP[a, b] = v
        for a in range(d):
            for b in range(d):
                v = Q[a, b]
                for c in range(d):
                    v += FP[a, c] * F[b, c]
                Po[a, b] = v
        for a in range(d):
            x[j, s[a]] = xo[a]
            for b in range(d):
                P[j, s[a], s[b]] = 0.5 * (Po[a, b] + Po[b, a])
    return UPDATED


def state_size(J: int, n: int, reals_size: int) -> int:
    """Doubles of a bank's state buffer for :func:`step`: x (J n), P (J n n), p (J), then the reals."""
    return J * n + J * n * n + J + reals_size


@njit(cache=True)
def step(
    state: np.ndarray,
    ints: np.ndarray,
    idx: np.ndarray,
    z: np.ndarray,
    R: np.ndarray,
    angle: np.ndarray,
    dt: float,
    gate: float,
    out: np.ndarray,
    work: np.ndarray,
    scale: np.ndarray,
) -> int:
    """One measurement y = H x + v, v ~ N(0, s_j R), for all J models (see the module's formulas).

    ``state`` is the bank's own flat buffer (:func:`state_size`): the union-space means x (J, n), the
    covariances P (J, n, n), the probabilities p (J) and the packed model reals (:func:`unpack`), so
    that a call from Python passes ten arguments (numba's dispatch costs about 65 ns per argument).
    x, P and p change in place only when the step is UPDATED (p becomes the posterior).  ``idx`` (m,)
    are the measured union states (H = I[idx]), ``R`` (m, m) or (J, m, m), ``scale`` (J,) the models'
    noise scales s_j (model j takes s_j R: its measurement-fault hypothesis), ``angle`` (m,) marks wrapped
    components, ``dt`` the prediction (none when 0; −1: the first step, no prediction and no IMM
    interaction).  ``out`` receives, in order: p (J), fused mean (nf), fused covariance (nf²), ỹ (J m),
    S (J m²), ỹᵀ S⁻¹ ỹ (J), log p(ỹ|m^j) (J), L⁻¹ ỹ (J m); ``work`` is scratch of :func:`work_shape`.
    Returns UPDATED, GATED (every model's Mahalanobis distance above ``gate`` > 0),
    NOT_POSITIVE_DEFINITE, NOT_FINITE or SIZE_MISMATCH (z's length is not idx's, or ``out`` is too
    small; nothing changed for the last four)."""
    J, n = ints[0], ints[1]
    o = J * n
    x = state[:o].reshape((J, n))
    P = state[o : o + J * n * n].reshape((J, n, n))
    o += J * n * n
    prob = state[o : o + J]
    nf, mode, floor, kind, dims, slots, local, power, table, par, M = unpack(ints, state[o + J :])
    m = idx.shape[0]
    if z.shape[0] != m or out.shape[0] < out_size_jit(J, nf, m):
        return SIZE_MISMATCH
    R3 = R.reshape((-1, m, m))
    mix = mode == IMM and dt >= 0.0
    status = _step(x, P, prob, nf, mode, floor, kind, dims, slots, local, power, table, par, M,
                   idx, z, R3, scale, angle, max(dt, 0.0), mix, gate, out, work)  # fmt: skip
    if status == UPDATED:
        for j in range(J):
            prob[j] = out[j]
    return status


@njit(cache=True)
def _step(
    x: np.ndarray,
    P: np.ndarray,
    prob: np.ndarray,
    nf: int,
    mode: int,
    floor: float,
    kind: np.ndarray,
    dims: np.ndarray,
    slots: np.ndarray,
    local: np.ndarray,
    power: np.ndarray,
    table: np.ndarray,
    par: np.ndarray,
    M: np.ndarray,
    idx: np.ndarray,
    z: np.ndarray,
    R3: np.ndarray,
    scale: np.ndarray,
    angle: np.ndarray,
    dt: float,
    mix: bool,
    gate: float,
    out: np.ndarray,
    work: np.ndarray,
) -> int:
    """:func:`step` on the unpacked tables, R3 (1 or J, m, m), model j's noise scale[j] R3.  No array is allocated and, except under
    IMM mixing, no view reshaped (numba's reshape costs about 40 ns): the scratch are row blocks of the
    2-d ``work`` (:func:`work_shape`), the output block is indexed flat."""
    J, n = x.shape
    m = idx.shape[0]
    dmax = slots.shape[0] // x.shape[0]
    o = 0
    p_out = out[o : o + J]
    o += J
    mean = out[o : o + nf]
    o += nf
    oc = o  # fused covariance (nf, nf)
    o += nf * nf
    oi = o  # ỹ (J, m)
    o += J * m
    oS = o  # S (J, m, m)
    o += J * m * m
    nis = out[o : o + J]
    o += J
    loglik = out[o : o + J]
    o += J
    ow = o  # L⁻¹ ỹ (J, m)

    # scratch: row blocks of work (rows, width), width >= dmax, m, n
    w = 0
    F, w = _rows(work, w, dmax)
    Q, w = _rows(work, w, dmax)
    FP, w = _rows(work, w, dmax)
    Pp, w = _rows(work, w, dmax)
    T, w = _rows(work, w, dmax)
    TP, w = _rows(work, w, dmax)
    Pu, w = _rows(work, w, dmax)
    PHt, w = _rows(work, w, dmax)
    K, w = _rows(work, w, dmax)
    Linv, w = _rows(work, w, m)
    Lw, w = _rows(work, w, m)
    Sinv, w = _rows(work, w, m)
    Sw, w = _rows(work, w, m)
    xn, w = _rows(work, w, J)
    Pn, w = _rows(work, w, J * dmax)  # model j's P⁺ in rows j dmax ..
    xp = work[w]
    xij = work[w + 1]
    w += 2

    # IMM: the mixed initial conditions x̂⁰, P⁰, and the prior c̄ of the Bayes update
    X, PP, prior = x, P, prob
    if mix:
        width = work.shape[1]
        r = (J + width - 1) // width
        prior = work[w : w + r].reshape(r * width)[:J]
        w += r
        X, w = _rows(work, w, J)
        PP = work[w : w + J * n].reshape((J, n, width))
        w += J * n
        imm_mix(prob, M, x, P, local, prior, X, PP, xij)

    finite = True
    for j in range(J):
        d = dims[j]
        so, lo = j * dmax, j * n  # model j's slots[so + a], local[lo + i]
        rj = j if R3.shape[0] > 1 else 0
        sj = scale[j]  # model j's R is s_j R (its measurement-fault hypothesis)
        oj = oi + j * m
        # predict:  x̂⁻ = F x̂,  P⁻ = F P Fᵀ + Q
        if dt > 0.0:
            if not model_fq(kind[j], j, d, dmax, power, table, par, dt, F, Q):
                return UNKNOWN_KIND
            for a in range(d):
                v = 0.0
                for b in range(d):
                    v += F[a, b] * X[j, slots[so + b]]
                xp[a] = v
            for a in range(d):
                for b in range(d):
                    v = 0.0
                    for e in range(d):
                        v += F[a, e] * PP[j, slots[so + e], slots[so + b]]
                    FP[a, b] = v
            for a in range(d):
                for b in range(d):
                    v = Q[a, b]
                    for e in range(d):
                        v += FP[a, e] * F[b, e]
                    Pp[a, b] = v
        else:
            for a in range(d):
                xp[a] = X[j, slots[so + a]]
                for b in range(d):
                    Pp[a, b] = PP[j, slots[so + a], slots[so + b]]
        # H = I[idx] in model j's own states: row r measures own state local[j, idx[r]] (−1: a state it
        # lacks, whose estimate is its assertion 0 with no uncertainty)
        # ỹ = y − H x̂⁻ (an angle wrapped to [−π, π): the measured heading nearest the prediction)
        for r in range(m):
            hx = xp[local[lo + idx[r]]] if local[lo + idx[r]] >= 0 else 0.0
            out[oj + r] = residual(z[r], hx, angle[r])
        # P⁻ Hᵀ (d x m) and S = H P⁻ Hᵀ + R
        for a in range(d):
            for r in range(m):
                PHt[a, r] = Pp[a, local[lo + idx[r]]] if local[lo + idx[r]] >= 0 else 0.0
        for r in range(m):
            for q in range(m):
                hph = (
                    Pp[local[lo + idx[r]], local[lo + idx[q]]]
                    if local[lo + idx[r]] >= 0 and local[lo + idx[q]] >= 0
                    else 0.0
                )
                Sw[r, q] = hph + sj * R3[rj, r, q]
                out[oS + (j * m + r) * m + q] = Sw[r, q]
        # S = L Lᵀ;  log|S|;  L⁻¹ ỹ (whitened);  ỹᵀ S⁻¹ ỹ = |L⁻¹ ỹ|²;  the likelihood
        log_det = cholesky_inverse(Sw, Linv, Lw)
        if math.isnan(log_det):
            return NOT_POSITIVE_DEFINITE
        v2 = whiten(Linv, out, oj, out, ow + j * m, m)
        nis[j] = v2
        loglik[j] = log_likelihood(log_det, v2, m)
        # K = P⁻ Hᵀ S⁻¹;  x̂⁺ = x̂⁻ + K ỹ
        gain(PHt, Linv, Sinv, K, d, m)
        update_mean(xp, K, out, oj, xn, j, d, m)
        # P⁺ = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ, symmetrised
        for a in range(d):
            for b in range(d):
                T[a, b] = 1.0 if a == b else 0.0
        for r in range(m):
            if local[lo + idx[r]] >= 0:
                for a in range(d):
                    T[a, local[lo + idx[r]]] -= K[a, r]
        joseph(T, Pp, K, R3, rj, TP, Pu, d, m, sj)
        for a in range(d):
            for b in range(d):
                Pn[j * dmax + a, b] = 0.5 * (Pu[a, b] + Pu[b, a])
        # a NaN or Inf anywhere in x̂⁺, P⁺, L⁻¹ỹ or ỹ makes the sum non-finite
        acc = v2
        for a in range(d):
            acc += xn[j, a]
            for b in range(d):
                acc += Pn[j * dmax + a, b]
        for r in range(m):
            acc += out[oj + r]
        if not math.isfinite(acc):
            finite = False
    if not finite:
        return NOT_FINITE
    if gate > 0.0 and nis.min() > gate * gate:
        return GATED

    # the model probabilities: Bayes (log domain), the floor; then commit the filters
    bayes_floor(prior, loglik, floor if mode != STATIC else 0.0, p_out)
    for j in range(J):
        d = dims[j]
        so = j * dmax
        for a in range(n):
            x[j, a] = 0.0
            for b in range(n):
                P[j, a, b] = 0.0
        for a in range(d):
            x[j, slots[so + a]] = xn[j, a]
            for b in range(d):
                P[j, slots[so + a], slots[so + b]] = Pn[j * dmax + a, b]
    _fuse(x, P, p_out, nf, mean, out[oc : oc + nf * nf])
    return UPDATED


@njit(cache=True)
def run(
    x: np.ndarray,
    P: np.ndarray,
    prob: np.ndarray,
    ints: np.ndarray,
    reals: np.ndarray,
    idx: np.ndarray,
    Z: np.ndarray,
    R: np.ndarray,
    angle: np.ndarray,
    stamps: np.ndarray,
    last: int,
    gate: float,
    outs: np.ndarray,
    work: np.ndarray,
    scale: np.ndarray,
) -> tuple[int, int]:
    """:func:`step` for a run of measurements of one stream, in order: Z[k] (K, m) at stamps[k] (ns) with
    R[k] (K, m, m) (or R[0] for all when R is (1, m, m)), model j's scaled by scale[j], from the state at stamp ``last`` (−1: none yet); step k's output block in outs[k]
    (its probabilities are the next step's prior).  Stops before a stamp earlier than ``last`` or the one
    before it (BACKWARD), and at the first step that is not UPDATED (that step changed nothing).
    Returns (steps UPDATED, UPDATED or the status that stopped the run)."""
    K = Z.shape[0]
    J = x.shape[0]
    nf, mode, floor, kind, dims, slots, local, power, table, par, M = unpack(ints, reals)
    m = idx.shape[0]
    if K and (Z.shape[1] != m or outs.shape[1] < out_size_jit(J, nf, m)):
        return 0, SIZE_MISMATCH
    imm = mode == IMM
    p = prob
    t = last
    for k in range(K):
        tk = stamps[k]
        if t >= 0 and tk < t:
            return k, BACKWARD
        dt = 0.0 if t < 0 else (tk - t) * 1e-9
        Rk = R[k : k + 1] if R.shape[0] > 1 else R[0:1]
        status = _step(x, P, p, nf, mode, floor, kind, dims, slots, local, power, table, par, M,
                       idx, Z[k], Rk, scale, angle, dt, imm and t >= 0, gate, outs[k], work)  # fmt: skip
        if status != UPDATED:
            return k, status
        p = outs[k, :J]
        t = tk
    return K, UPDATED


@njit(cache=True)
def run_recorded(
    x: np.ndarray,
    P: np.ndarray,
    prob: np.ndarray,
    ints: np.ndarray,
    reals: np.ndarray,
    idx: np.ndarray,
    Z: np.ndarray,
    R: np.ndarray,
    angle: np.ndarray,
    stamps: np.ndarray,
    last: int,
    gate: float,
    outs: np.ndarray,
    work: np.ndarray,
    scale: np.ndarray,
    X_rec: np.ndarray,
    P_rec: np.ndarray,
) -> tuple[int, int]:
    """:func:`run`, and after each UPDATED step k every model's filtered mean and covariance (union
    space) copied into X_rec[k] (J, n) and P_rec[k] (J, n, n) (the smoothing replay's forward records;
    rows of the steps not UPDATED are left as they were).  One :func:`run` of one measurement per step:
    the same arithmetic as :func:`run` of the whole run."""
    K = Z.shape[0]
    J, n = x.shape
    if X_rec.shape[0] < K or P_rec.shape[0] < K:
        return 0, SIZE_MISMATCH
    p = prob
    t = last
    for k in range(K):
        Rk = R[k : k + 1] if R.shape[0] > 1 else R[0:1]
        count, status = run(x, P, p, ints, reals, idx, Z[k : k + 1], Rk, angle,
                            stamps[k : k + 1], t, gate, outs[k : k + 1], work, scale)  # fmt: skip
        if count == 0:
            return k, status
        for j in range(J):
            for a in range(n):
                X_rec[k, j, a] = x[j, a]
                for b in range(n):
                    P_rec[k, j, a, b] = P[j, a, b]
        p = outs[k, :J]
        t = stamps[k]
    return K, UPDATED


@njit(cache=True)
def _rows(work: np.ndarray, o: int, r: int) -> tuple[np.ndarray, int]:
    """Rows o .. o + r of the 2-d scratch (a view, no reshape), and the row after them."""
    return work[o : o + r], o + r


def work_shape(J: int, n: int, dmax: int, m: int) -> tuple[int, int]:
    """(rows, width) of the 2-d scratch :func:`step` needs."""
    width = max(n, dmax, m, 1)
    return 9 * dmax + 4 * m + J + J * dmax + 2 + -(-J // width) + J + J * n, width


def out_size(J: int, nf: int, m: int) -> int:
    """Doubles of a step's output block (layout in :func:`step`)."""
    return J * (3 + 2 * m + m * m) + nf + nf * nf


out_size_jit = njit(cache=True, inline='always')(out_size)


@njit(cache=True)
def fuse(
    x: np.ndarray, P: np.ndarray, prob: np.ndarray, nf: int, mean: np.ndarray, cov: np.ndarray
) -> None:
    """:func:`_fuse` into a (nf, nf) ``cov``."""
    _fuse(x, P, prob, nf, mean, cov.reshape(nf * nf))


@njit(cache=True)
def _fuse(
    x: np.ndarray, P: np.ndarray, prob: np.ndarray, nf: int, mean: np.ndarray, cov: np.ndarray
) -> None:
    """Fused mean x̂ = Σ_j p_j x̂^j and covariance Σ_j p_j (P^j + d_j d_jᵀ), d_j = x̂^j − x̂, on the first
    nf (fused) states: the spread term as Σ_j (√p_j d_j)(√p_j d_j)ᵀ, exactly symmetric.  ``cov`` flat (nf²)."""
    J = x.shape[0]
    for a in range(nf):
        v = 0.0
        for j in range(J):
            v += prob[j] * x[j, a]
        mean[a] = v
    for a in range(nf):
        for b in range(nf):
            cov[a * nf + b] = 0.0
    for j in range(J):
        p = prob[j]
        for a in range(nf):
            da = x[j, a] - mean[a]
            for b in range(nf):
                cov[a * nf + b] += p * (P[j, a, b] + da * (x[j, b] - mean[b]))
