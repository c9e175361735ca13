"""The EKF members' step compiled with numba (unicycle, constant_turn): the one implementation of it.

Plain loops beside the formulas of :mod:`mm_estimator.core.nonlinear` (its docstring derives them);
:class:`~mm_estimator.core.nonlinear.EKFMember` calls :func:`ekf_predict` and :func:`ekf_update`, once
each per member and step, and the models' ``step`` (f, F, Q) and derived quantities call
:func:`transition_fq` and :func:`derived_value`.

* predict:      x̂⁻ = f(x̂, T),  P⁻ = F P Fᵀ + Q  (F = ∂f/∂x at x̂, symmetrised; angle states wrapped)
* rows:         h(x) = Σ c_q q(x),  H = Σ c_q ∇q(x)  (q a state or a derived quantity)
* update:       ỹ = z − h(x̂⁻) (angles wrapped to [−π, π)),  S = H P⁻ Hᵀ + R = L Lᵀ,  K = P⁻ Hᵀ S⁻¹,
                x̂ = x̂⁻ + K ỹ,  P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ  (Joseph form, symmetrised)
* likelihood:   log N(ỹ; 0, S) = −½ (m log 2π + log|S| + ỹᵀ S⁻¹ ỹ)

``cache=True`` keeps the machine code beside the module; ``make venv`` compiles it once
(:func:`warm_up`, called by :func:`mm_estimator.core.kernel.warm_up`).  With ``NUMBA_DISABLE_JIT=1``
the same functions run as plain Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mm_estimator.core.kernel import (
    LOG_2PI,
    NOT_FINITE,
    NOT_POSITIVE_DEFINITE,
    UPDATED,
    cholesky_inverse,
    turn_fq,
)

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


def warm_up() -> None:
    """Compile (or load from the cache) every function here with the types the members call it with."""
    angles = np.array([2], np.int64)
    for kind, n, iz, par in (
        (UNICYCLE, 8, 6, np.array([0, 0, 0, 0.3, 0.05, 1e-4, 0, 0.01])),
        (CONSTANT_TURN, 5, -1, np.array([0.2, 0.01])),
    ):
        x = np.full(n, 0.5)
        P = np.eye(n)
        ekf_predict(kind, iz, par, angles, x, P, 0.1)
        s = np.empty((n, n))
        transition_fq(kind, iz, par, x, 0.1, np.empty(n), s.copy(), s.copy(), s.copy(), s.copy())
        for m in (1, 2):
            terms = np.array([[r, STATE if r == 0 else VX, 0 if r == 0 else 2] for r in range(m)])
            coefs = np.ones((m, 3))
            ekf_update(x, P, angles, terms, coefs, np.zeros(m), np.eye(m), np.zeros(m, np.bool_),
                       np.empty(m), np.empty((m, m)))  # fmt: skip
            rows_evaluate(x, terms, coefs, np.empty(m), np.empty((m, n)))
            moments(x, P, terms, coefs, np.empty(m), np.empty((m, m)))
        derived_value(VX, 2, 0.0, 0.0, x, np.empty(n))
        whiten_stack(
            np.zeros((3, m)), np.tile(np.eye(m), (3, 1, 1)), np.empty((3, m)), np.empty(3)
        )
    for fn in (wrap, g_series, k_series):
        fn(0.5)
