"""The built-in EKF kinds' compiled motion and derived quantities (unicycle, constant_turn, lever arm).

Each function has the signature the compiled dispatch calls (:mod:`mm_estimator.core.dispatch`);
:mod:`mm_estimator.core.model_kinds` declares the kinds that use them.  The derivations are in
:mod:`mm_estimator.core.nonlinear`'s docstring.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mm_estimator.core import dispatch
from mm_estimator.core.ekf_kernel import wrap
from mm_estimator.core.kernel import turn_fq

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
    ints: np.ndarray,
    qc: np.ndarray,
    f: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    A: np.ndarray,
    A2: np.ndarray,
) -> None:
    """The unicycle's f(x, T), F = ∂f/∂x, Q into f, F, Q (``qc`` (n) the diagonal of Q_c, ``ints`` (1) the
    slot of z or −1; A, A2 scratch n x n).  With h = ωT/2, c = ψ + h, s = sinc h, s' = −h g(h):

      Δx = v T cos c s,  Δy = v T sin c s,  ψ' = wrap(ψ + ωT),  z' = z + T v_z;
      ∂Δx/∂ψ = −Δy, ∂Δy/∂ψ = Δx, ∂Δx/∂v = T cos c s, ∂Δy/∂v = T sin c s,
      ∂Δx/∂ω = v T (T/2) (−sin c s + cos c s'), ∂Δy/∂ω = v T (T/2) (cos c s + sin c s'), ∂ψ'/∂ω = T;
      Q = Σ_{i,j≤2} Aⁱ Q_c (Aʲ)ᵀ T^{i+j+1} / ((i+j+1) i! j!)  (Van Loan with A³ = 0, A = ∂f_c/∂x at x)."""
    iz = ints[0]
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
    ints: np.ndarray,
    reals: np.ndarray,
    f: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    s1: np.ndarray,
    s2: np.ndarray,
) -> None:
    """The constant turn's f(x, T), F = ∂f/∂x, Q into f, F, Q (``reals`` = [q, q_ω]; s1, s2 scratch, 4 x 4
    used): [x, y, vx, vy]' = F_ct(ω) s, ω' = ω, F_ct, Q_ct of :func:`~mm_estimator.core.kernel.turn_fq`
    at ω̂, Q_ωω = q_ω T.  With x = ωT: ∂a/∂ω = −T² x g(x), ∂b/∂ω = T² k(x),
    ∂R/∂ω = T [[−sin x, −cos x], [cos x, −sin x]]."""
    q, q_turn = reals[0], reals[1]
    F4, Q4 = s1[:4, :4], s2[:4, :4]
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


# ----------------------------------------------------------------------------- derived quantities q(x), ∇q(x)
# (the gradient g is zero on entry; ψ = x_k, (a, b) a body-frame point)


@njit(cache=True)
def heading_vx(x: np.ndarray, k: int, a: float, b: float, g: np.ndarray) -> float:
    """VX = v cos ψ (ψ = x_k, v = x_{k+1}): ∇ = (−v sin ψ, cos ψ)."""
    c, s, v = math.cos(x[k]), math.sin(x[k]), float(x[k + 1])
    g[k], g[k + 1] = -v * s, c
    return v * c


@njit(cache=True)
def heading_vy(x: np.ndarray, k: int, a: float, b: float, g: np.ndarray) -> float:
    """VY = v sin ψ (ψ = x_k, v = x_{k+1}): ∇ = (v cos ψ, sin ψ)."""
    c, s, v = math.cos(x[k]), math.sin(x[k]), float(x[k + 1])
    g[k], g[k + 1] = v * c, s
    return v * s


@njit(cache=True)
def speed(x: np.ndarray, k: int, a: float, b: float, g: np.ndarray) -> float:
    """SPEED = √(vx² + vy²) (vx = x_k, vy = x_{k+1}): ∇ = (vx, vy)/v."""
    vx, vy = x[k], x[k + 1]
    v = max(math.hypot(vx, vy), 1e-9)
    g[k], g[k + 1] = vx / v, vy / v
    return math.hypot(vx, vy)


@njit(cache=True)
def course(x: np.ndarray, k: int, a: float, b: float, g: np.ndarray) -> float:
    """COURSE = atan2(vy, vx) (vx = x_k, vy = x_{k+1}): ∇ = (−vy, vx)/v²."""
    vx, vy = x[k], x[k + 1]
    v2 = max(vx * vx + vy * vy, 1e-18)
    g[k], g[k + 1] = -vy / v2, vx / v2
    return math.atan2(vy, vx)


@njit(cache=True)
def lever_x(x: np.ndarray, k: int, a: float, b: float, g: np.ndarray) -> float:
    """LEVER_X = a cos ψ − b sin ψ: ∂/∂ψ = −a sin ψ − b cos ψ."""
    c, s = math.cos(x[k]), math.sin(x[k])
    g[k] = -a * s - b * c
    return a * c - b * s


@njit(cache=True)
def lever_y(x: np.ndarray, k: int, a: float, b: float, g: np.ndarray) -> float:
    """LEVER_Y = a sin ψ + b cos ψ: ∂/∂ψ = a cos ψ − b sin ψ."""
    c, s = math.cos(x[k]), math.sin(x[k])
    g[k] = a * c - b * s
    return a * s + b * c


VX = dispatch.add_derived('heading_vx', heading_vx)
VY = dispatch.add_derived('heading_vy', heading_vy)
SPEED = dispatch.add_derived('speed', speed)
COURSE = dispatch.add_derived('course', course)
LEVER_X = dispatch.add_derived('lever_x', lever_x)
LEVER_Y = dispatch.add_derived('lever_y', lever_y)
"""The registered derived quantities (what a kind's ``derived`` table and a lever arm name)."""
