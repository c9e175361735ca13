"""Residual (innovation) whiteness tests for model validation.

"If the model structure is correct and observable then the output prediction
error is white noise."  This module checks that claim on a residual series
``e`` (one channel) or on vector innovations ``y`` with covariances ``S``:

* :func:`run_test`      - sign changes, Binomial(N-1, 1/2) under whiteness
* :func:`acf`           - sample autocorrelation with +-z/sqrt(N) limits
* :func:`portmanteau`   - Box-Pierce  Q = N sum rho(i)^2            ~ chi2(m)
* :func:`ljung_box`     - Ljung-Box   Q = N(N+2) sum rho(i)^2/(N-i) ~ chi2(m)
* :func:`normality`     - normal probability plot data + normality test
* :func:`whiten`, :func:`nis`, :func:`nis_test` - vector innovations
* :func:`whiteness_report` - all single-channel tests with a verdict
* :func:`mismatched_innovation_acf`, :func:`portmanteau_power` - what the
  tests can detect: the exact stationary innovation ACF of a steady-state
  Kalman filter built on a wrong model, and the power of the Box-Pierce test

Pure numpy/scipy; no ROS imports.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from numbers import Integral
from typing import Any

import numpy as np
from scipy import special

__all__ = [
    'RunTestResult',
    'AcfResult',
    'PortmanteauResult',
    'NormalityResult',
    'NisTestResult',
    'WhitenessReport',
    'run_test',
    'acf',
    'default_lags',
    'portmanteau',
    'ljung_box',
    'normality',
    'whiten',
    'nis',
    'nis_test',
    'whiteness_report',
    'mismatched_innovation_acf',
    'portmanteau_power',
]


# --------------------------------------------------------------------------
# input checking
# --------------------------------------------------------------------------
def _check_finite(a: np.ndarray, name: str) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        idx = np.unravel_index(int(np.argmax(bad)), a.shape)
        where = int(idx[0]) if a.ndim == 1 else tuple(int(i) for i in idx)
        kind = 'NaN' if np.isnan(a[idx]) else 'Inf'
        raise ValueError(f'{name} contains {kind} at index {where}')


def _as_1d(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f'{name} must be 1-D, got shape {a.shape}')
    _check_finite(a, name)
    return a


def _check_level(level: float, name: str = 'level') -> float:
    level = float(level)
    if not 0.0 < level < 1.0:
        raise ValueError(f'{name} must be in (0, 1), got {level}')
    return level


def _check_int(v: Any, name: str, minimum: int) -> int:
    if isinstance(v, bool) or not isinstance(v, Integral):
        raise ValueError(f'{name} must be an integer, got {v!r}')
    if v < minimum:
        raise ValueError(f'{name} must be >= {minimum}, got {v}')
    return int(v)


def _check_variance(e: np.ndarray, name: str) -> None:
    if np.ptp(e) == 0.0:
        raise ValueError(f'{name} is constant (zero variance); its autocorrelation is undefined')


def _chi2_ppf(q: float, dof: float) -> float:
    """The chi2(dof) quantile: x with P(chi2 <= x) = q, x = 2 P^-1(dof / 2, q) (P the regularised lower
    incomplete gamma function); scipy.stats.chi2.ppf computes exactly this, without importing scipy.stats."""
    return float(2.0 * special.gammaincinv(dof / 2.0, q))


def _tolist(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, tuple):
        return [_tolist(x) for x in v]
    return v


class _DictMixin:
    def to_dict(self) -> dict[str, Any]:
        """All fields as plain JSON-serialisable Python types."""
        out = {}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, _DictMixin) else _tolist(v)
        return out


# --------------------------------------------------------------------------
# result types
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class RunTestResult(_DictMixin):
    n: int  # number of non-zero samples used
    sign_changes: int
    expected: float  # (n-1)/2
    p_value_exact: float  # two-sided binomial
    p_value_normal: float  # two-sided normal approximation
    z: float


@dataclass(frozen=True)
class AcfResult(_DictMixin):
    lags: np.ndarray  # 0..nlags
    rho: np.ndarray  # rho_hat(k), rho[0] == 1
    limit: float  # z_{(1+level)/2} / sqrt(N)
    outside: np.ndarray  # lags k >= 1 with |rho_hat(k)| > limit
    level: float


@dataclass(frozen=True)
class PortmanteauResult(_DictMixin):
    statistic: float
    m: int
    dof: int
    p_value: float
    method: str  # "box-pierce" or "ljung-box"


@dataclass(frozen=True)
class NormalityResult(_DictMixin):
    n: int
    theoretical_quantiles: np.ndarray
    ordered_values: np.ndarray
    slope: float
    intercept: float
    r: float  # correlation of the probability plot
    test: str  # "normaltest" (N >= 20) or "shapiro"
    statistic: float
    p_value: float
    z_outlier: float
    outliers: np.ndarray  # indices with |e - mean| / std > z_outlier
    n_outliers: int


@dataclass(frozen=True)
class NisTestResult(_DictMixin):
    n: int
    m: int
    mean: float
    lower: float
    upper: float
    p_value: float
    inside: bool
    level: float


@dataclass(frozen=True)
class WhitenessReport(_DictMixin):
    n: int
    m: int
    level: float
    run: RunTestResult
    acf: AcfResult
    box_pierce: PortmanteauResult
    ljung_box: PortmanteauResult
    normality: NormalityResult
    white: bool


# --------------------------------------------------------------------------
# single-channel tests
# --------------------------------------------------------------------------
def run_test(e: Any) -> RunTestResult:
    """Run (sign change) test.

    s = #{t : sign(e_t) != sign(e_{t+1})}  ~  Binomial(N-1, 1/2)
      ~= Normal((N-1)/2, (N-1)/4),   z = (s - (N-1)/2) / sqrt((N-1)/4)

    Exact zeros carry no sign and are dropped first; N is the number of
    remaining samples. The residual is used as is (not de-meaned), so a
    biased residual fails the test.

    The exact two-sided p-value is scipy's binomtest's (the probability of
    every count no more likely than s); Binomial(N-1, 1/2) is symmetric, so
    it is min(1, 2 P(S <= min(s, N-1-s))), computed so, with the binomial
    CDF's ufunc scipy.special.bdtr (binomtest's generic search costs ten
    times more and scipy.stats.binom.cdf's argument handling about 70 us a
    call; the node runs this at its diagnostics rate for every model and
    channel).
    """
    e = _as_1d(e, 'e')
    if e.size and np.ptp(e) == 0.0:
        raise ValueError(
            'e is constant, so it has no sign changes and the run test is meaningless'
        )
    s = np.sign(e[e != 0.0])
    n = s.size
    if n < 3:
        raise ValueError(f'e needs at least 3 non-zero samples for the run test, got {n}')
    k = int(np.count_nonzero(s[1:] != s[:-1]))
    trials = n - 1
    expected = trials / 2.0
    z = (k - expected) / np.sqrt(trials / 4.0)
    return RunTestResult(
        n=n,
        sign_changes=k,
        expected=expected,
        p_value_exact=float(min(1.0, 2.0 * special.bdtr(min(k, trials - k), trials, 0.5))),
        p_value_normal=float(2.0 * special.ndtr(-abs(z))),
        z=float(z),
    )


def _rho(e: np.ndarray, nlags: int) -> np.ndarray:
    """rho_hat(0..nlags) (:func:`acf`'s formula): the lagged sums of products are numpy's correlate."""
    d = e - e.mean()
    n = d.size
    rho: np.ndarray = np.correlate(d, d, 'full')[n - 1 : n + nlags] / (d @ d)
    return rho


def acf(e: Any, nlags: int, level: float = 0.95) -> AcfResult:
    """Sample autocorrelation with confidence limits.

    rho_hat(k) = sum_{t=1}^{N-k} (e_t - mean)(e_{t+k} - mean)
                 / sum_{t=1}^{N} (e_t - mean)^2,        k = 0..nlags
    Under whiteness rho_hat(k) ~ N(0, 1/N), limit = z_{(1+level)/2} / sqrt(N).
    """
    e = _as_1d(e, 'e')
    nlags = _check_int(nlags, 'nlags', 0)
    level = _check_level(level)
    if nlags >= e.size:
        raise ValueError(f'nlags must be < N (N={e.size}), got {nlags}')
    _check_variance(e, 'e')
    rho = _rho(e, nlags)
    limit = float(special.ndtri((1.0 + level) / 2.0) / np.sqrt(e.size))
    lags = np.arange(nlags + 1)
    outside = lags[1:][np.abs(rho[1:]) > limit]
    return AcfResult(lags=lags, rho=rho, limit=limit, outside=outside, level=level)


def default_lags(n: int) -> int:
    """Default number of lags m for a series of length N.

    m = clip(ceil(N/10) - 1, 1, 25): the largest integer strictly below N/10,
    capped at 25 and at least 1. Hence 15 <= m <= 25 whenever N > 160
    (the lecture's "15..25 but less than N/10"), and m < N/10 otherwise.
    """
    n = _check_int(n, 'n', 1)
    return int(min(25, max(1, -(-n // 10) - 1)))


def _portmanteau(e: Any, m: int | None, n_params: int, method: str) -> PortmanteauResult:
    bp, lb = portmanteau_tests(e, m, n_params)
    return bp if method == 'box-pierce' else lb


def portmanteau_tests(
    e: Any, m: int | None = None, n_params: int = 0
) -> tuple[PortmanteauResult, PortmanteauResult]:
    """(Box-Pierce, Ljung-Box) of :func:`portmanteau` and :func:`ljung_box`, from one ACF."""
    e = _as_1d(e, 'e')
    n = e.size
    m = default_lags(n) if m is None else _check_int(m, 'm', 1)
    if m >= n:
        raise ValueError(f'm must be < N (N={n}), got m={m}')
    n_params = _check_int(n_params, 'n_params', 0)
    dof = m - n_params
    if dof < 1:
        raise ValueError(f'n_params must be < m (m={m}), got {n_params}')
    _check_variance(e, 'e')
    r2 = _rho(e, m)[1:] ** 2
    q_bp = float(n * np.sum(r2))
    q_lb = float(n * (n + 2) * np.sum(r2 / (n - np.arange(1, m + 1))))
    p_bp, p_lb = special.chdtrc(dof, (q_bp, q_lb))
    return (
        PortmanteauResult(statistic=q_bp, m=m, dof=dof, p_value=float(p_bp), method='box-pierce'),
        PortmanteauResult(statistic=q_lb, m=m, dof=dof, p_value=float(p_lb), method='ljung-box'),
    )


def portmanteau(e: Any, m: int | None = None, n_params: int = 0) -> PortmanteauResult:
    """Box-Pierce portmanteau test.

    Q = N sum_{i=1}^{m} rho_hat(i)^2  ~  chi2(m - n_params)
    m defaults to :func:`default_lags` (N); n_params (default 0) is the
    number of fitted model parameters subtracted from the degrees of freedom.
    """
    return _portmanteau(e, m, n_params, 'box-pierce')


def ljung_box(e: Any, m: int | None = None, n_params: int = 0) -> PortmanteauResult:
    """Ljung-Box portmanteau test.

    Q = N (N+2) sum_{i=1}^{m} rho_hat(i)^2 / (N - i)  ~  chi2(m - n_params)
    """
    return _portmanteau(e, m, n_params, 'ljung-box')


def column_tests(E: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The run test's exact p-value and the Box-Pierce and Ljung-Box p-values (m lags) of every column
    of E (N, C) at once, the formulas of :func:`run_test`, :func:`acf`, :func:`portmanteau` and
    :func:`ljung_box` (no parameters fitted) with numpy along the columns and one scipy ufunc call per
    distribution: what the node's diagnostics need for every model and channel at their rate.

    Columns with an exact zero (whose run test drops samples) or with zero variance are NaN in all
    three: take them through the single-channel functions."""
    N = E.shape[0]
    if not 1 <= m < N:
        raise ValueError(f'm must be in [1, N) (N={N}), got {m}')
    # run test: s = sign changes ~ Binomial(N − 1, 1/2), p = min(1, 2 P(S ≤ min(s, N − 1 − s)))
    sign = np.signbit(E)
    k = np.count_nonzero(sign[1:] != sign[:-1], axis=0)
    trials = N - 1
    run_p = np.minimum(1.0, 2.0 * special.bdtr(np.minimum(k, trials - k), trials, 0.5))
    # ACF ρ̂(i) = Σ_t d_t d_{t+i} / Σ_t d_t², d = e − mean;  Q_BP = N Σ ρ̂²,  Q_LB = N (N+2) Σ ρ̂²/(N − i)
    d = E - E.mean(axis=0)
    denom = np.einsum('tc,tc->c', d, d)
    bp = np.zeros(E.shape[1])
    lb = np.zeros(E.shape[1])
    with np.errstate(divide='ignore', invalid='ignore'):  # a constant column: NaN, set below
        for i in range(1, m + 1):
            r2 = (np.einsum('tc,tc->c', d[:-i], d[i:]) / denom) ** 2
            bp += r2
            lb += r2 / (N - i)
    q = np.stack((N * bp, N * (N + 2) * lb))
    bp_p, lb_p = special.chdtrc(m, q)
    bad = (E == 0.0).any(axis=0) | (np.ptp(E, axis=0) == 0.0)
    for a in (run_p, bp_p, lb_p):
        a[bad] = np.nan
    return run_p, bp_p, lb_p


def normality(e: Any, z_outlier: float = 3.0) -> NormalityResult:
    """Normal probability plot data, normality test and outlier count.

    Plot: ordered e_(i) against Phi^-1 quantiles (scipy.stats.probplot),
    e_(i) ~= intercept + slope * q_i with correlation r.
    Test: D'Agostino-Pearson (scipy.stats.normaltest) if N >= 20, else
    Shapiro-Wilk. Outliers: |e_t - mean| / std > z_outlier (std with ddof=1).
    """
    e = _as_1d(e, 'e')
    z_outlier = float(z_outlier)
    if not z_outlier > 0.0 or not np.isfinite(z_outlier):
        raise ValueError(f'z_outlier must be a positive finite number, got {z_outlier}')
    if e.size < 3:
        raise ValueError(f'e needs at least 3 samples, got {e.size}')
    if np.ptp(e) == 0.0:
        raise ValueError('e is constant (zero variance); normality is undefined')
    from scipy import stats  # noqa: PLC0415  scipy.stats costs 1-2 s of start-up; only this test needs it

    (osm, osr), (slope, intercept, r) = stats.probplot(e, dist='norm')
    if e.size >= 20:
        name, res = 'normaltest', stats.normaltest(e)
    else:
        name, res = 'shapiro', stats.shapiro(e)
    dev = np.abs(e - e.mean()) / e.std(ddof=1)
    outliers = np.flatnonzero(dev > z_outlier)
    return NormalityResult(
        n=e.size,
        theoretical_quantiles=np.asarray(osm),
        ordered_values=np.asarray(osr),
        slope=float(slope),
        intercept=float(intercept),
        r=float(r),
        test=name,
        statistic=float(res.statistic),
        p_value=float(res.pvalue),
        z_outlier=z_outlier,
        outliers=outliers,
        n_outliers=int(outliers.size),
    )


# --------------------------------------------------------------------------
# vector innovations
# --------------------------------------------------------------------------
def _innovations(innovations: Any, covariances: Any) -> tuple[np.ndarray, np.ndarray]:
    y = np.asarray(innovations, dtype=float)
    S = np.asarray(covariances, dtype=float)
    if y.ndim == 1:  # scalar measurements
        y = y[:, None]
        if S.ndim == 1:
            S = S[:, None, None]
    if y.ndim != 2:
        raise ValueError(f'innovations must have shape (N, m), got {y.shape}')
    n, m = y.shape
    if S.shape == (m, m):  # one covariance for all steps
        S = np.broadcast_to(S, (n, m, m))
    if S.shape != (n, m, m):
        raise ValueError(f'covariances must have shape (N, m, m) = {(n, m, m)}, got {S.shape}')
    _check_finite(y, 'innovations')
    _check_finite(S, 'covariances')
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        bad = [i for i in range(n) if np.any(np.linalg.eigvalsh(S[i]) <= 0)]
        raise ValueError(
            f'covariances must be positive definite; not at index {bad[0] if bad else "?"}'
        ) from None
    return y, L


def whiten(innovations: Any, covariances: Any) -> np.ndarray:
    """Whitened innovations.

    S_t = L_t L_t^T (lower Cholesky),  w_t = L_t^{-1} y_t,  so cov(w_t) = I.
    innovations (N, m), covariances (N, m, m) or a single (m, m) -> (N, m).
    """
    y, L = _innovations(innovations, covariances)
    return np.linalg.solve(L, y[..., None])[..., 0]


def nis(innovations: Any, covariances: Any) -> np.ndarray:
    """Normalised innovation squared.

    eps_t = y_t^T S_t^{-1} y_t = ||L_t^{-1} y_t||^2  ~  chi2(m) -> shape (N,).
    """
    w = whiten(innovations, covariances)
    eps: np.ndarray = np.einsum('...a,...a->...', w, w)
    return eps


def nis_test(nis_values: Any, m: int, level: float = 0.95) -> NisTestResult:
    """Chi-square consistency test of the mean NIS.

    N * mean(eps) = sum eps_t ~ chi2(N m); two-sided interval for mean(eps):
    [chi2.ppf((1-level)/2, N m) / N, chi2.ppf((1+level)/2, N m) / N].
    p_value = 2 min(F(sum), 1 - F(sum)).
    """
    eps = _as_1d(nis_values, 'nis_values')
    m = _check_int(m, 'm', 1)
    level = _check_level(level)
    n = eps.size
    if n < 1:
        raise ValueError('nis_values must not be empty')
    if np.any(eps < 0):
        raise ValueError(f'nis_values must be >= 0; negative at index {int(np.argmax(eps < 0))}')
    dof = n * m
    total = float(eps.sum())
    lower = _chi2_ppf((1 - level) / 2, dof) / n
    upper = _chi2_ppf((1 + level) / 2, dof) / n
    p = min(1.0, 2.0 * min(special.chdtr(dof, total), special.chdtrc(dof, total)))
    mean = total / n
    return NisTestResult(
        n=n,
        m=m,
        mean=mean,
        lower=lower,
        upper=upper,
        p_value=float(p),
        inside=bool(lower <= mean <= upper),
        level=level,
    )


# --------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------
def whiteness_report(e: Any, m: int | None = None, level: float = 0.05) -> WhitenessReport:
    """All single-channel whiteness tests at significance ``level``.

    white = (run-test exact p >= level) and (Box-Pierce p >= level)
            and (Ljung-Box p >= level).
    The ACF limits use confidence 1 - level; normality is reported but does
    not enter the verdict.
    """
    e = _as_1d(e, 'e')
    level = _check_level(level)
    m = default_lags(e.size) if m is None else _check_int(m, 'm', 1)
    run = run_test(e)
    bp, lb = portmanteau_tests(e, m)
    white = bool(run.p_value_exact >= level and bp.p_value >= level and lb.p_value >= level)
    return WhitenessReport(
        n=e.size,
        m=m,
        level=level,
        run=run,
        acf=acf(e, m, level=1.0 - level),
        box_pierce=bp,
        ljung_box=lb,
        normality=normality(e),
        white=white,
    )


# --------------------------------------------------------------------------
# power: what a wrong model does to the innovations
# --------------------------------------------------------------------------
def mismatched_innovation_acf(
    F: Any, Q: Any, F_model: Any, Q_model: Any, H: Any, R: Any, nlags: int
) -> np.ndarray:
    """Exact stationary ACF of the innovations of a Kalman filter on a wrong model.

    True system x_{k+1} = F x_k + w_k, w ~ N(0, Q); y_k = H x_k + v_k, v ~ N(0, R).
    The filter uses (F_m, Q_m) = (F_model, Q_model) with its steady-state predicted covariance
    P (discrete Riccati equation), S = H P H^T + R, K = P H^T S^-1.  Its prediction error
    x~_k = x_k - x_hat_{k|k-1} and innovation e_k = H x~_k + v_k follow

        x~_{k+1} = (F - F_m) x_k + F_m (I - K H) x~_k + w_k - F_m K v_k.

    With F = F_m this is autonomous: z = x~, A = F_m (I - K H), G = -F_m K; otherwise
    z = [x; x~], A = [[F, 0], [F - F_m, F_m (I - K H)]], G = [0; -F_m K] and F must be
    stable (else e_k is not stationary).  With Pz = A Pz A^T + cov(noise) (Lyapunov), C e = z:

        Gamma(0) = C Pz C^T + R,   Gamma(l) = C A^l Pz C^T + C A^(l-1) G R,  l >= 1.

    Returns rho (nlags + 1, p, p) of the *whitened* innovation L^-1 e (S = L L^T, the
    filter's own normalisation): rho(l)_ab = Gamma_w(l)_ab / sqrt(Gamma_w(0)_aa Gamma_w(0)_bb).
    A correct model (F_m = F, Q_m = Q) gives rho(l) = 0 for l >= 1.
    """
    F, Q, Fm, Qm, H, R = (
        np.atleast_2d(np.asarray(a, dtype=float)) for a in (F, Q, F_model, Q_model, H, R)
    )
    nlags = _check_int(nlags, 'nlags', 0)
    n, p = F.shape[0], H.shape[0]
    from scipy import linalg  # noqa: PLC0415  scipy.linalg's start-up: only this analysis needs it

    P = linalg.solve_discrete_are(Fm.T, H.T, Qm, R)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    Acl = Fm @ (np.eye(n) - K @ H)
    if np.allclose(F, Fm):
        A, C, G = Acl, H, -Fm @ K
        W = Q + Fm @ K @ R @ K.T @ Fm.T
    else:
        if np.max(np.abs(np.linalg.eigvals(F))) >= 1.0:
            raise ValueError(
                'F_model differs from F and F is not stable: the innovations '
                'are not stationary, so they have no ACF'
            )
        A = np.block([[F, np.zeros((n, n))], [F - Fm, Acl]])
        C = np.hstack([np.zeros((p, n)), H])
        G = np.vstack([np.zeros((n, p)), -Fm @ K])
        W = np.block([[Q, Q], [Q, Q + Fm @ K @ R @ K.T @ Fm.T]])
    Pz = linalg.solve_discrete_lyapunov(A, W)
    Linv = np.linalg.inv(np.linalg.cholesky(S))
    gam = [C @ Pz @ C.T + R]
    Al = np.eye(A.shape[0])
    for _ in range(nlags):
        gam.append(C @ Al @ A @ Pz @ C.T + C @ Al @ G @ R)
        Al = Al @ A
    gw = np.array([Linv @ g @ Linv.T for g in gam])
    d = np.sqrt(np.diagonal(gw[0]))
    return gw / np.outer(d, d)[None]


def portmanteau_power(rho: Any, n: int, level: float = 0.05) -> float:
    """Approximate power of the Box-Pierce test against a given ACF.

    Under the alternative Q = N sum_{i=1}^{m} rho_hat(i)^2 is approximately
    noncentral chi2(m, lambda), lambda = N sum_{i=1}^{m} rho(i)^2 (rho(0)
    excluded); power = P(chi2(m, lambda) > chi2.ppf(1 - level, m)).
    ``rho`` is the 1-D ACF rho(0..m) of one channel.
    """
    rho = _as_1d(rho, 'rho')
    n = _check_int(n, 'n', 1)
    level = _check_level(level)
    m = rho.size - 1
    if m < 1:
        raise ValueError('rho needs at least lags 0 and 1')
    lam = n * float(np.sum(rho[1:] ** 2))
    from scipy import stats  # noqa: PLC0415  scipy.stats costs 1-2 s of start-up; only this needs it

    return float(stats.ncx2.sf(_chi2_ppf(1.0 - level, m), m, lam))
