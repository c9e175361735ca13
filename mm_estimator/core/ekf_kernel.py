"""The EKF members' step compiled with numba (unicycle, constant_turn): the one implementation of it.

Plain loops beside the formulas of :mod:`mm_estimator.core.nonlinear` (its docstring derives them).
A bank of linear models and EKF members (no augmented model) steps in one call of :func:`bank_step`
(:meth:`~mm_estimator.core.augmented.AugmentedBank.step`): IMM mixing across the unequal state spaces
(angles unwrapped about the target's), every model's predict (the linear ones by
:func:`~mm_estimator.core.kernel.model_fq`) and update (:func:`ekf_update`), whitening, the gate, Bayes
and the floor, the fusion — the formulas of :mod:`mm_estimator.core.kernel`.  The other steps (a state
initialised from the measurement, a bank with augmented models) call
:class:`~mm_estimator.core.nonlinear.EKFMember`'s :func:`ekf_predict` and :func:`ekf_update`; the
models' ``step`` (f, F, Q) and derived quantities call :func:`transition_fq` and :func:`derived_value`.

* predict:      x̂⁻ = f(x̂, T),  P⁻ = F P Fᵀ + Q  (F = ∂f/∂x at x̂, symmetrised; angle states wrapped)
* rows:         h(x) = Σ c_q q(x),  H = Σ c_q ∇q(x)  (q a state or a derived quantity)
* update:       ỹ = z − h(x̂⁻) (angles wrapped to [−π, π)),  S = H P⁻ Hᵀ + R = L Lᵀ,  K = P⁻ Hᵀ S⁻¹,
                x̂ = x̂⁻ + K ỹ,  P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ  (Joseph form, symmetrised)
* likelihood:   log N(ỹ; 0, S) = −½ (m log 2π + log|S| + ỹᵀ S⁻¹ ỹ)

``cache=True`` keeps the machine code beside the module; ``make venv`` compiles it once
(:mod:`mm_estimator.warmup`).  With ``NUMBA_DISABLE_JIT=1``
the same functions run as plain Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mm_estimator.core.kernel import (
    GATED,
    LOG_2PI,
    NOT_FINITE,
    NOT_POSITIVE_DEFINITE,
    UPDATED,
    bayes_floor,
    cholesky_inverse,
    turn_fq,
)
from mm_estimator.core.kernel import _fuse as kernel_fuse
from mm_estimator.core.kernel import model_fq as kernel_model_fq
from mm_estimator.core.kernel import unpack as kernel_unpack

# the EKF kinds (beside the linear kernel's KINEMATIC, TURN, TABLE)
UNICYCLE, CONSTANT_TURN = 3, 4
# what a term of a measurement row is: a state, or a derived quantity (its code)
STATE = -1
VX, VY, SPEED, COURSE, LEVER_X, LEVER_Y = 0, 1, 2, 3, 4, 5

# g(x) = (sin x − x cos x)/x³ and k(x) = (x sin x − 1 + cos x)/x², Horner coefficients (highest first)
_G_SERIES = np.array(
    [
        (-1) ** m * (1 / math.factorial(2 * m + 2) - 1 / math.factorial(2 * m + 3))
        for m in range(9)
    ][::-1]
)
_K_SERIES = np.array(
    [
        (-1) ** m * (1 / math.factorial(2 * m + 1) - 1 / math.factorial(2 * m + 2))
        for m in range(9)
    ][::-1]
)


@njit(cache=True)
def wrap(a: float) -> float:
    """a wrapped to [−π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def _horner(coefs: np.ndarray, x2: float) -> float:
    acc = 0.0
    for c in coefs:
        acc = acc * x2 + c
    return acc


@njit(cache=True)
def g_series(x: float) -> float:
    """g(x) = (sin x − x cos x)/x³ = Σ_m (−1)^m x^{2m} (1/(2m+2)! − 1/(2m+3)!); d(sinc x)/dx = −x g(x)."""
    if abs(x) >= 1.0:
        return (math.sin(x) - x * math.cos(x)) / x**3
    return _horner(_G_SERIES, x * x)


@njit(cache=True)
def k_series(x: float) -> float:
    """k(x) = (x sin x − 1 + cos x)/x² = Σ_m (−1)^m x^{2m} (1/(2m+1)! − 1/(2m+2)!); d((1 − cos x)/x)/dx = k(x)."""
    if abs(x) >= 1.0:
        return (x * math.sin(x) - 1.0 + math.cos(x)) / (x * x)
    return _horner(_K_SERIES, x * x)


@njit(cache=True)
def unicycle_fq(
    x: np.ndarray,
    T: float,
    qc: np.ndarray,
    iz: int,
    f: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    A: np.ndarray,
    A2: np.ndarray,
) -> None:
    """The unicycle's f(x, T), F = ∂f/∂x, Q into f, F, Q (``qc`` the diagonal of Q_c, ``iz`` the slot of z
    or −1; A, A2 scratch n x n).  With h = ωT/2, c = ψ + h, s = sinc h, s' = −h g(h):

      Δx = v T cos c s,  Δy = v T sin c s,  ψ' = wrap(ψ + ωT),  z' = z + T v_z;
      ∂Δx/∂ψ = −Δy, ∂Δy/∂ψ = Δx, ∂Δx/∂v = T cos c s, ∂Δy/∂v = T sin c s,
      ∂Δx/∂ω = v T (T/2) (−sin c s + cos c s'), ∂Δy/∂ω = v T (T/2) (cos c s + sin c s'), ∂ψ'/∂ω = T;
      Q = Σ_{i,j≤2} Aⁱ Q_c (Aʲ)ᵀ T^{i+j+1} / ((i+j+1) i! j!)  (Van Loan with A³ = 0, A = ∂f_c/∂x at x)."""
    n = x.shape[0]
    psi, v, w = x[2], x[3], x[4]
    h = 0.5 * w * T
    s = math.sin(h) / h if h != 0.0 else 1.0
    ds = -h * g_series(h)
    c = psi + h
    cc, sc = math.cos(c), math.sin(c)
    dx, dy = v * T * cc * s, v * T * sc * s
    for a in range(n):
        f[a] = x[a]
        for b in range(n):
            F[a, b] = 1.0 if a == b else 0.0
            A[a, b] = 0.0
    f[0] += dx
    f[1] += dy
    f[2] = wrap(psi + w * T)
    F[0, 2], F[1, 2] = -dy, dx
    F[0, 3], F[1, 3] = T * cc * s, T * sc * s
    F[0, 4] = v * T * 0.5 * T * (-sc * s + cc * ds)
    F[1, 4] = v * T * 0.5 * T * (cc * s + sc * ds)
    F[2, 4] = T
    cp, sp = math.cos(psi), math.sin(psi)
    A[0, 2], A[0, 3], A[1, 2], A[1, 3], A[2, 4] = -v * sp, cp, v * cp, sp, 1.0
    if iz >= 0:
        f[iz] += T * x[iz + 1]
        F[iz, iz + 1] = T
        A[iz, iz + 1] = 1.0
    for a in range(n):
        for b in range(n):
            acc = 0.0
            for e in range(n):
                acc += A[a, e] * A[e, b]
            A2[a, b] = acc
    # Q_ab = Σ_e qc_e Σ_{i,j} w_ij (Aⁱ)_ae (Aʲ)_be, w_ij = T^{i+j+1}/((i+j+1) i! j!)
    for a in range(n):
        for b in range(n):
            Q[a, b] = 0.0
    for e in range(n):
        q = qc[e]
        if q == 0.0:
            continue
        for a in range(n):
            u0 = 1.0 if a == e else 0.0
            u1, u2 = A[a, e], A2[a, e]
            for b in range(n):
                t0 = 1.0 if b == e else 0.0
                t1, t2 = A[b, e], A2[b, e]
                acc = T * u0 * t0
                acc += T**2 / 2.0 * (u0 * t1 + u1 * t0)
                acc += T**3 / 3.0 * u1 * t1 + T**3 / 6.0 * (u0 * t2 + u2 * t0)
                acc += T**4 / 8.0 * (u1 * t2 + u2 * t1)
                acc += T**5 / 20.0 * u2 * t2
                Q[a, b] += q * acc
    for a in range(n):
        for b in range(a):
            m = 0.5 * (Q[a, b] + Q[b, a])
            Q[a, b] = m
            Q[b, a] = m


@njit(cache=True)
def constant_turn_fq(
    x: np.ndarray,
    T: float,
    q: float,
    q_turn: float,
    f: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    F4: np.ndarray,
    Q4: np.ndarray,
) -> None:
    """The constant turn's f(x, T), F = ∂f/∂x, Q into f, F, Q (F4, Q4 scratch 4 x 4): [x, y, vx, vy]' = F_ct(ω) s,
    ω' = ω, F_ct, Q_ct of :func:`~mm_estimator.core.kernel.turn_fq` at ω̂, Q_ωω = q_ω T.  With x = ωT:
    ∂a/∂ω = −T² x g(x), ∂b/∂ω = T² k(x), ∂R/∂ω = T [[−sin x, −cos x], [cos x, −sin x]]."""
    vx, vy, w = x[2], x[3], x[4]
    turn_fq(w, q, T, F4, Q4)
    for a in range(4):
        acc = 0.0
        for b in range(4):
            acc += F4[a, b] * x[b]
        f[a] = acc
    f[4] = w
    wt = w * T
    da = -T * T * wt * g_series(wt)
    db = T * T * k_series(wt)
    c, sn = math.cos(wt), math.sin(wt)
    for a in range(5):
        for b in range(5):
            F[a, b] = 0.0
            Q[a, b] = 0.0
    for a in range(4):
        for b in range(4):
            F[a, b] = F4[a, b]
            Q[a, b] = Q4[a, b]
    F[0, 4] = da * vx - db * vy
    F[1, 4] = db * vx + da * vy
    F[2, 4] = T * (-sn * vx - c * vy)
    F[3, 4] = T * (c * vx - sn * vy)
    F[4, 4] = 1.0
    Q[4, 4] = q_turn * T


@njit(cache=True)
def transition_fq(
    kind: int,
    iz: int,
    par: np.ndarray,
    x: np.ndarray,
    T: float,
    f: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    s1: np.ndarray,
    s2: np.ndarray,
) -> None:
    """f(x, T), F, Q of an EKF kind into f, F, Q: UNICYCLE (``par`` the diagonal of Q_c, ``iz`` the slot of z
    or −1) or CONSTANT_TURN (``par`` = [q, q_ω]); s1, s2 scratch (n x n)."""
    if kind == UNICYCLE:
        unicycle_fq(x, T, par, iz, f, F, Q, s1, s2)
    else:
        constant_turn_fq(x, T, par[0], par[1], f, F, Q, s1[:4, :4], s2[:4, :4])


@njit(cache=True)
def ekf_predict(
    kind: int,
    iz: int,
    par: np.ndarray,
    angles: np.ndarray,
    x: np.ndarray,
    P: np.ndarray,
    T: float,
) -> None:
    """x̂⁻ = f(x̂, T), P⁻ = F P Fᵀ + Q (symmetrised), in place; the ``angles`` slots wrapped to [−π, π)."""
    n = x.shape[0]
    f = np.empty(n)
    F = np.empty((n, n))
    Q = np.empty((n, n))
    s1 = np.empty((max(n, 4), max(n, 4)))
    s2 = np.empty((max(n, 4), max(n, 4)))
    transition_fq(kind, iz, par, x, T, f, F, Q, s1, s2)
    FP = s1  # F P, then F P Fᵀ + Q in s2
    for a in range(n):
        for b in range(n):
            acc = 0.0
            for e in range(n):
                acc += F[a, e] * P[e, b]
            FP[a, b] = acc
    for a in range(n):
        for b in range(n):
            acc = Q[a, b]
            for e in range(n):
                acc += FP[a, e] * F[b, e]
            s2[a, b] = acc
    for a in range(n):
        x[a] = f[a]
        for b in range(n):
            P[a, b] = 0.5 * (s2[a, b] + s2[b, a])
    for i in angles:
        x[i] = wrap(x[i])


@njit(cache=True)
def derived_value(code: int, k: int, a: float, b: float, x: np.ndarray, g: np.ndarray) -> float:
    """q(x) of a derived quantity, its gradient ∇q(x) into g (zero elsewhere).

    VX = v cos ψ, VY = v sin ψ (ψ = x_k, v = x_{k+1}): ∇ = (−v sin ψ, cos ψ), (v cos ψ, sin ψ);
    SPEED = √(vx² + vy²) (vx = x_k, vy = x_{k+1}): ∇ = (vx, vy)/v;
    COURSE = atan2(vy, vx): ∇ = (−vy, vx)/v²;
    LEVER_X = a cos ψ − b sin ψ, LEVER_Y = a sin ψ + b cos ψ (ψ = x_k, the body-frame point (a, b)):
    ∂/∂ψ = −a sin ψ − b cos ψ, a cos ψ − b sin ψ."""
    for i in range(g.shape[0]):
        g[i] = 0.0
    if code == SPEED or code == COURSE:
        vx, vy = x[k], x[k + 1]
        if code == SPEED:
            v = max(math.hypot(vx, vy), 1e-9)
            g[k], g[k + 1] = vx / v, vy / v
            return math.hypot(vx, vy)
        v2 = max(vx * vx + vy * vy, 1e-18)
        g[k], g[k + 1] = -vy / v2, vx / v2
        return math.atan2(vy, vx)
    c, s = math.cos(x[k]), math.sin(x[k])
    v = float(x[k + 1]) if code == VX or code == VY else 0.0
    if code == VX:
        g[k], g[k + 1] = -v * s, c
        return v * c
    if code == VY:
        g[k], g[k + 1] = v * c, s
        return v * s
    if code == LEVER_X:
        g[k] = -a * s - b * c
        return a * c - b * s
    g[k] = a * c - b * s
    return a * s + b * c


@njit(cache=True)
def rows_evaluate(
    x: np.ndarray, terms: np.ndarray, coefs: np.ndarray, h: np.ndarray, H: np.ndarray
) -> None:
    """h(x) = Σ c_q q(x) per row and H = Σ c_q ∇q(x) into h (m) and H (m x n).  Term t: ``terms[t]`` =
    (row, code, k) with code STATE (q = x_k) or a derived quantity's (:func:`derived_value`),
    ``coefs[t]`` = (c, a, b)."""
    n = x.shape[0]
    g = np.empty(n)
    for r in range(h.shape[0]):
        h[r] = 0.0
        for i in range(n):
            H[r, i] = 0.0
    for t in range(terms.shape[0]):
        r, code, k = terms[t, 0], terms[t, 1], terms[t, 2]
        c = coefs[t, 0]
        if code == STATE:
            h[r] += c * x[k]
            H[r, k] += c
        else:
            value = derived_value(code, k, coefs[t, 1], coefs[t, 2], x, g)
            h[r] += c * value
            for i in range(n):
                H[r, i] += c * g[i]


@njit(cache=True)
def moments(
    x: np.ndarray,
    P: np.ndarray,
    terms: np.ndarray,
    coefs: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
) -> None:
    """Mean h(x) and covariance H P Hᵀ of the rows (:func:`rows_evaluate`) into mean (k) and cov (k x k): the
    linearised moments of the quantities a fusion asks of a member (a row without terms: 0, variance 0)."""
    n, k = x.shape[0], mean.shape[0]
    H = np.empty((k, n))
    rows_evaluate(x, terms, coefs, mean, H)
    HP = np.empty((k, n))
    for r in range(k):
        for b in range(n):
            acc = 0.0
            for a in range(n):
                acc += H[r, a] * P[a, b]
            HP[r, b] = acc
    for r in range(k):
        for q in range(k):
            acc = 0.0
            for b in range(n):
                acc += HP[r, b] * H[q, b]
            cov[r, q] = acc


@njit(cache=True)
def ekf_update(
    x: np.ndarray,
    P: np.ndarray,
    angles: np.ndarray,
    terms: np.ndarray,
    coefs: np.ndarray,
    z: np.ndarray,
    R: np.ndarray,
    angle: np.ndarray,
    y: np.ndarray,
    S: np.ndarray,
) -> tuple[int, float]:
    """The EKF update (module docstring) of x (n), P (n x n) in place with z (m), R (m x m), the rows
    (:func:`rows_evaluate`); ``angle`` (m) marks wrapped components, ``angles`` the angle states (wrapped
    after).  ỹ into y, S (symmetrised) into S.  Returns (UPDATED, log N(ỹ; 0, S)), or
    (NOT_POSITIVE_DEFINITE or NOT_FINITE, NaN) with x and P unchanged."""
    n, m = x.shape[0], z.shape[0]
    h = np.empty(m)
    H = np.empty((m, n))
    rows_evaluate(x, terms, coefs, h, H)
    for r in range(m):
        v = z[r] - h[r]
        if angle[r]:
            v = (v + math.pi) % (2.0 * math.pi) - math.pi
        y[r] = v
    PHt = np.empty((n, m))  # P⁻ Hᵀ
    for a in range(n):
        for r in range(m):
            acc = 0.0
            for b in range(n):
                acc += P[a, b] * H[r, b]
            PHt[a, r] = acc
    for r in range(m):
        for q in range(m):
            acc = R[r, q]
            for a in range(n):
                acc += H[r, a] * PHt[a, q]
            S[r, q] = acc
    for r in range(m):
        for q in range(r):
            v = 0.5 * (S[r, q] + S[q, r])
            S[r, q] = v
            S[q, r] = v
    K = np.empty((n, m))  # P⁻ Hᵀ S⁻¹
    if m == 1:
        s = S[0, 0]
        if not s > 0.0:
            return NOT_POSITIVE_DEFINITE, math.nan
        for a in range(n):
            K[a, 0] = PHt[a, 0] / s
        log_det, nis = math.log(s), y[0] * y[0] / s
    else:
        L = np.empty((m, m))
        Linv = np.empty((m, m))
        log_det = cholesky_inverse(S, Linv, L)
        if math.isnan(log_det):
            return NOT_POSITIVE_DEFINITE, math.nan
        nis = 0.0  # |L⁻¹ ỹ|²
        for r in range(m):
            acc = 0.0
            for q in range(r + 1):
                acc += Linv[r, q] * y[q]
            nis += acc * acc
        Sinv = L  # S⁻¹ = L⁻ᵀ L⁻¹ (L no longer needed)
        for r in range(m):
            for q in range(m):
                acc = 0.0
                for e in range(max(r, q), m):
                    acc += Linv[e, r] * Linv[e, q]
                Sinv[r, q] = acc
        for a in range(n):
            for r in range(m):
                acc = 0.0
                for q in range(m):
                    acc += PHt[a, q] * Sinv[q, r]
                K[a, r] = acc
    IKH = np.empty((n, n))  # I − K H
    for a in range(n):
        for b in range(n):
            acc = 1.0 if a == b else 0.0
            for r in range(m):
                acc -= K[a, r] * H[r, b]
            IKH[a, b] = acc
    TP = np.empty((n, n))  # (I − K H) P⁻
    for a in range(n):
        for b in range(n):
            acc = 0.0
            for e in range(n):
                acc += IKH[a, e] * P[e, b]
            TP[a, b] = acc
    KR = np.empty((n, m))  # K R
    for a in range(n):
        for r in range(m):
            acc = 0.0
            for q in range(m):
                acc += K[a, q] * R[q, r]
            KR[a, r] = acc
    Pn = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            acc = 0.0
            for e in range(n):
                acc += TP[a, e] * IKH[b, e]
            for r in range(m):
                acc += KR[a, r] * K[b, r]
            Pn[a, b] = acc
    xn = np.empty(n)
    total = 0.0  # a NaN or Inf anywhere makes the sum non-finite
    for a in range(n):
        acc = x[a]
        for r in range(m):
            acc += K[a, r] * y[r]
        xn[a] = acc
        total += acc
        for b in range(n):
            total += Pn[a, b]
    ll = -0.5 * (m * LOG_2PI + log_det + nis)
    if not (math.isfinite(total) and math.isfinite(ll)):
        return NOT_FINITE, math.nan
    for a in range(n):
        x[a] = xn[a]
        for b in range(n):
            P[a, b] = 0.5 * (Pn[a, b] + Pn[b, a])
    for i in angles:
        x[i] = wrap(x[i])
    return UPDATED, ll


@njit(cache=True)
def whiten_stack(y: np.ndarray, S: np.ndarray, w: np.ndarray, nis: np.ndarray) -> bool:
    """w_j = L_j⁻¹ ỹ_j with S_j = L_j L_jᵀ (lower Cholesky) and nis_j = |w_j|² = ỹ_jᵀ S_j⁻¹ ỹ_j, for y (J, m),
    S (J, m, m) into w (J, m), nis (J); False when some S_j is not positive definite or a value not finite."""
    J, m = y.shape
    L = np.empty((m, m))
    Linv = np.empty((m, m))
    for j in range(J):
        if math.isnan(cholesky_inverse(S[j], Linv, L)):
            return False
        v2 = 0.0
        for r in range(m):
            acc = 0.0
            for q in range(r + 1):
                acc += Linv[r, q] * y[j, q]
            w[j, r] = acc
            v2 += acc * acc
        nis[j] = v2
    for j in range(J):
        if not math.isfinite(nis[j]):
            return False
    return True


# ----------------------------------------------------------------------------- a bank step in one call


@njit(cache=True)
def _mix_target(
    j: int,
    prob: np.ndarray,
    M: np.ndarray,
    X: np.ndarray,
    P: np.ndarray,
    local: np.ndarray,
    unwrap: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    xs: np.ndarray,
) -> float:
    """The IMM interaction for target j into x0 (n), P0 (n x n) (union space, zero outside j's states);
    returns c̄_j = Σ_i M_ij μ_i.  As :func:`mm_estimator.core.kernel.imm_mix` (x̂^{i→j}: source i's
    estimate of the states both have, target j's own on the states only j has, cross-covariance zero),
    with the ``unwrap`` states (angles) of the sources taken as x̂^j + wrap(x̂^i − x̂^j)."""
    J, n = X.shape
    c = 0.0
    for i in range(J):
        c += M[i * J + j] * prob[i]
    div = c if c > 0.0 else 1.0
    for a in range(n):
        x0[a] = 0.0
        for b in range(n):
            P0[a, b] = 0.0
    for sweep in range(2):  # 0: x̂^{0j} = Σ_i μ_{i|j} x̂^{i→j};  1: P^{0j}
        for i in range(J):
            mu = M[i * J + j] * prob[i] / div
            for a in range(n):
                if local[j * n + a] < 0:
                    continue
                if local[i * n + a] >= 0:
                    v = X[i, a]
                    for u in unwrap:
                        if u == a:
                            v = X[j, a] + wrap(X[i, a] - X[j, a])
                else:
                    v = X[j, a]
                xs[a] = v
            if sweep == 0:
                for a in range(n):
                    if local[j * n + a] >= 0:
                        x0[a] += mu * xs[a]
                continue
            for a in range(n):
                if local[j * n + a] < 0:
                    continue
                ia = local[i * n + a] >= 0
                da = xs[a] - x0[a]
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
                    P0[a, b] += mu * (pab + da * (xs[b] - x0[b]))
    return c


@njit(cache=True)
def bank_step(
    LX: np.ndarray,
    LP: np.ndarray,
    lints: np.ndarray,
    lreals: np.ndarray,
    EX: np.ndarray,
    EP: np.ndarray,
    ekind: np.ndarray,
    eiz: np.ndarray,
    epar: np.ndarray,
    eang: np.ndarray,
    which: np.ndarray,
    dims: np.ndarray,
    uslots: np.ndarray,
    local: np.ndarray,
    terms: np.ndarray,
    coefs: np.ndarray,
    count: np.ndarray,
    fterms: np.ndarray,
    fcoefs: np.ndarray,
    fcount: np.ndarray,
    unwrap: np.ndarray,
    fangles: np.ndarray,
    prob: np.ndarray,
    M: np.ndarray,
    floor: float,
    mix: bool,
    z: np.ndarray,
    R: np.ndarray,
    angle: np.ndarray,
    dt: float,
    gate: float,
    out: np.ndarray,
    scale: np.ndarray,
) -> int:
    """One measurement for a bank of linear models (the inner FilterBank's LX (J_l, n + 1), LP, its packed
    tables ``lints``, ``lreals`` of this dt) and EKF members (EX (K, dmax) their own means, EP (K, dmax²)
    their covariances flat; ``ekind``, ``eiz``, ``epar``, ``eang`` (−1 padded angle slots) as
    :func:`ekf_predict` takes them), in one call: IMM mixing (``mix``, :func:`_mix_target`), every model's
    predict and EKF update (:func:`ekf_update`, the linear models' rows are their measured states),
    whitening, the gate, Bayes and the floor, the fusion.  Model j (bank order) is linear (``which[j]`` =
    0) or an EKF member (1), the ``pos``-th of its group by its rank in ``which``; ``dims``, ``uslots``
    (J, dmax) its union slots, ``local`` (J n) flat union state -> own index or −1.  Its rows:
    terms[j, :count[j]], coefs (as :func:`rows_evaluate`); its fused rows fterms, fcoefs, fcount (EKF
    members; a linear model's fused states are the first nf union states).  ``unwrap``: the union angle
    states (mixing), ``fangles``: the fused angles (averaged about the most probable model's).
    ``out`` as kernel.step's: p (J), fused mean (nf), covariance (nf²), ỹ (J m), S (J m²), NIS (J),
    log-likelihood (J), L⁻¹ ỹ (J m).  Model j takes the noise scale[j] R (its measurement-fault
    hypothesis).  Returns UPDATED, GATED, NOT_POSITIVE_DEFINITE or NOT_FINITE;
    nothing is changed unless UPDATED."""
    J = which.shape[0]
    n = LX.shape[1] - 1
    m = z.shape[0]
    nf = fterms.shape[1]
    dmax = uslots.shape[1]
    _, _, _, lkind, ldims, lslots, _, lpower, ltable, lpar, _ = kernel_unpack(lints, lreals)
    ldmax = lslots.shape[0] // LX.shape[0] if LX.shape[0] > 0 else 1
    # own-space estimates of every model (bank order), their group positions
    pos = np.empty(J, np.int64)
    nl, ne = 0, 0
    xo = np.zeros((J, dmax))
    Po = np.zeros((J, dmax, dmax))
    for j in range(J):
        d = dims[j]
        if which[j] == 0:
            pos[j] = nl
            nl += 1
            for a in range(d):
                xo[j, a] = LX[pos[j], uslots[j, a]]
                for b in range(d):
                    Po[j, a, b] = LP[pos[j], uslots[j, a], uslots[j, b]]
        else:
            pos[j] = ne
            ne += 1
            for a in range(d):
                xo[j, a] = EX[pos[j], a]
                for b in range(d):
                    Po[j, a, b] = EP[pos[j], a * d + b]
    prior = prob
    if mix:  # the IMM interaction on the union states
        X = np.zeros((J, n))
        P = np.zeros((J, n, n))
        for j in range(J):
            d = dims[j]
            for a in range(d):
                X[j, uslots[j, a]] = xo[j, a]
                for b in range(d):
                    P[j, uslots[j, a], uslots[j, b]] = Po[j, a, b]
        prior = np.empty(J)
        x0 = np.empty(n)
        P0 = np.empty((n, n))
        xs = np.empty(n)
        for j in range(J):
            prior[j] = _mix_target(j, prob, M, X, P, local, unwrap, x0, P0, xs)
            d = dims[j]
            for a in range(d):
                xo[j, a] = x0[uslots[j, a]]
                for b in range(d):
                    Po[j, a, b] = 0.5 * (
                        P0[uslots[j, a], uslots[j, b]] + P0[uslots[j, b], uslots[j, a]]
                    )
    o = J + nf + nf * nf
    Y = out[o : o + J * m].reshape((J, m))
    o += J * m
    S3 = out[o : o + J * m * m].reshape((J, m, m))
    o += J * m * m
    nis = out[o : o + J]
    o += J
    loglik = out[o : o + J]
    o += J
    W = out[o : o + J * m].reshape((J, m))
    F = np.empty((ldmax, ldmax))
    Q = np.empty((ldmax, ldmax))
    noangle = np.zeros(0, np.int64)
    for j in range(J):
        d = dims[j]
        k = pos[j]
        x = xo[j, :d].copy()
        Pj = Po[j, :d, :d].copy()
        ang = noangle
        if which[j] == 1:
            c = 0
            while c < eang.shape[1] and eang[k, c] >= 0:
                c += 1
            ang = eang[k, :c]
            if dt > 0.0:
                ekf_predict(ekind[k], eiz[k], epar[k], ang, x, Pj, dt)
        elif dt > 0.0:  # x̂⁻ = F x̂, P⁻ = F P Fᵀ + Q
            kernel_model_fq(lkind[k], k, d, ldmax, lpower, ltable, lpar, dt, F, Q)
            xp = np.empty(d)
            for a in range(d):
                acc = 0.0
                for b in range(d):
                    acc += F[a, b] * x[b]
                xp[a] = acc
            FP = np.empty((d, d))
            for a in range(d):
                for b in range(d):
                    acc = 0.0
                    for e in range(d):
                        acc += F[a, e] * Pj[e, b]
                    FP[a, b] = acc
            for a in range(d):
                x[a] = xp[a]
                for b in range(d):
                    acc = Q[a, b]
                    for e in range(d):
                        acc += FP[a, e] * F[b, e]
                    Pj[a, b] = acc
        Rj = R if scale[j] == 1.0 else R * scale[j]  # model j's noise: s_j R
        status, ll = ekf_update(x, Pj, ang, terms[j, : count[j]], coefs[j, : count[j]], z, Rj,
                                angle, Y[j], S3[j])  # fmt: skip
        if status != UPDATED:
            return status
        loglik[j] = ll
        xo[j, :d] = x
        Po[j, :d, :d] = Pj
    if not whiten_stack(Y, S3, W, nis):
        return NOT_FINITE
    if gate > 0.0 and nis.min() > gate * gate:
        return GATED
    p_out = out[:J]
    bayes_floor(prior, loglik, floor, p_out)
    # commit, then the fusion
    Xf = np.zeros((J, nf))
    Pf = np.zeros((J, nf, nf))
    for j in range(J):
        d = dims[j]
        k = pos[j]
        if which[j] == 0:
            for a in range(n + 1):
                LX[k, a] = 0.0
                for b in range(n + 1):
                    LP[k, a, b] = 0.0
            for a in range(d):
                LX[k, uslots[j, a]] = xo[j, a]
                for b in range(d):
                    LP[k, uslots[j, a], uslots[j, b]] = Po[j, a, b]
            for a in range(nf):
                Xf[j, a] = LX[k, a]
                for b in range(nf):
                    Pf[j, a, b] = LP[k, a, b]
        else:
            for a in range(d):
                EX[k, a] = xo[j, a]
                for b in range(d):
                    EP[k, a * d + b] = Po[j, a, b]
            moments(xo[j, :d], Po[j, :d, :d].copy(), fterms[k, : fcount[k]],
                    fcoefs[k, : fcount[k]], Xf[j], Pf[j])  # fmt: skip
    ref = 0
    for j in range(J):
        if p_out[j] > p_out[ref]:
            ref = j
    for r in fangles:
        for j in range(J):
            Xf[j, r] = Xf[ref, r] + wrap(Xf[j, r] - Xf[ref, r])
    mean = out[J : J + nf]
    cov = out[J + nf : J + nf + nf * nf]
    kernel_fuse(Xf, Pf, p_out, nf, mean, cov)
    for r in fangles:
        mean[r] = wrap(mean[r])
    for a in range(nf):
        for b in range(a):
            v = 0.5 * (cov[a * nf + b] + cov[b * nf + a])
            cov[a * nf + b] = v
            cov[b * nf + a] = v
    return UPDATED
