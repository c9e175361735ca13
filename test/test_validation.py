"""Tests for mm_estimator.core.whiteness (pure numpy/scipy, no ROS)."""

import json
import math
import os
import sys

import numpy as np
import pytest
from scipy import stats

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), '..')))

from mm_estimator.core import whiteness as v  # noqa: E402


# ---------------------------------------------------------------- helpers
def loop_rho(e, k):
    n = len(e)
    mu = sum(e) / n
    den = sum((x - mu) ** 2 for x in e)
    return sum((e[t] - mu) * (e[t + k] - mu) for t in range(n - k)) / den


def loop_box_pierce(e, m):
    return len(e) * sum(loop_rho(e, i) ** 2 for i in range(1, m + 1))


def loop_ljung_box(e, m):
    n = len(e)
    return n * (n + 2) * sum(loop_rho(e, i) ** 2 / (n - i) for i in range(1, m + 1))


def ar1(n, phi, seed):
    w = np.random.default_rng(seed).standard_normal(n)
    x = np.empty(n)
    x[0] = w[0]
    for t in range(1, n):
        x[t] = phi * x[t - 1] + w[t]
    return x


# ---------------------------------------------------- hand-worked values
def test_run_test_hand_worked():
    # zero dropped -> [1,-1,2,3,-1,-2,4]: changes at 1|-1, -1|2, 3|-1, -2|4
    r = v.run_test([1, -1, 2, 3, -1, 0, -2, 4])
    assert (r.n, r.sign_changes, r.expected) == (7, 4, 3.0)
    assert r.z == pytest.approx(1 / math.sqrt(1.5))
    # Binomial(6, 1/2): P(X >= 4) = (15 + 6 + 1) / 64, two-sided doubles it
    assert r.p_value_exact == pytest.approx(44 / 64)
    assert r.p_value_normal == pytest.approx(math.erfc(r.z / math.sqrt(2)))


def test_acf_hand_worked_and_loop():
    r = v.acf([1.0, 2.0, 3.0, 4.0], nlags=3)
    # d = [-1.5, -0.5, 0.5, 1.5], sum d^2 = 5
    np.testing.assert_allclose(r.rho, [1.0, 1.25 / 5, -1.5 / 5, -2.25 / 5])
    np.testing.assert_array_equal(r.lags, [0, 1, 2, 3])
    assert r.limit == pytest.approx(1.959963984540054 / 2)

    e = list(np.random.default_rng(1).standard_normal(60))
    r = v.acf(e, nlags=10, level=0.9)
    np.testing.assert_allclose(r.rho, [loop_rho(e, k) for k in range(11)])
    expected_out = [k for k in range(1, 11) if abs(loop_rho(e, k)) > r.limit]
    assert r.outside.tolist() == expected_out


def test_portmanteau_against_loop():
    e = list(np.random.default_rng(2).standard_normal(80))
    bp, lb = v.portmanteau(e, m=7), v.ljung_box(e, m=7)
    assert bp.statistic == pytest.approx(loop_box_pierce(e, 7))
    assert lb.statistic == pytest.approx(loop_ljung_box(e, 7))
    assert (bp.method, lb.method, bp.m, bp.dof) == ('box-pierce', 'ljung-box', 7, 7)
    from scipy.stats import chi2

    assert bp.p_value == pytest.approx(chi2.sf(bp.statistic, 7))
    assert v.portmanteau(e).m == v.default_lags(80)
    assert v.ljung_box(e, m=7, n_params=2).dof == 5


def test_normality():
    e = np.random.default_rng(3).standard_normal(200)
    e[17] = 8.0
    r = v.normality(e)
    assert r.test == 'normaltest' and r.n == 200
    assert r.outliers.tolist() == [17] and r.n_outliers == 1
    np.testing.assert_array_equal(r.ordered_values, np.sort(e))
    assert r.r > 0.95 and r.slope == pytest.approx(np.std(e), rel=0.2)
    assert v.normality(e[:15]).test == 'shapiro'


# ---------------------------------------------------- white vs coloured
def test_white_noise_passes():
    e = np.random.default_rng(0).standard_normal(1000)
    rep = v.whiteness_report(e)
    assert rep.run.p_value_exact > 0.05
    assert rep.box_pierce.p_value > 0.05 and rep.ljung_box.p_value > 0.05
    assert rep.normality.p_value > 0.05
    assert rep.white and rep.m == 25


def test_ar1_fails():
    rep = v.whiteness_report(ar1(1000, 0.8, seed=4))
    assert rep.run.p_value_exact < 1e-6
    assert rep.box_pierce.p_value < 1e-6 and rep.ljung_box.p_value < 1e-6
    assert 1 in rep.acf.outside.tolist()
    assert not rep.white


def test_alternating_fails_run_test():
    e = (-1.0) ** np.arange(50) * (1 + 0.1 * np.random.default_rng(5).random(50))
    r = v.run_test(e)
    assert r.sign_changes == 49 and r.p_value_exact < 1e-10 and r.z > 0


def test_report_to_dict_json():
    d = v.whiteness_report(np.random.default_rng(6).standard_normal(100)).to_dict()
    assert set(d) == {
        'n',
        'm',
        'level',
        'run',
        'acf',
        'box_pierce',
        'ljung_box',
        'normality',
        'white',
    }
    assert isinstance(d['acf']['rho'], list) and isinstance(d['white'], bool)
    assert json.loads(json.dumps(d)) == d


# ---------------------------------------------------- vector innovations
def test_whiten_and_nis():
    rng = np.random.default_rng(7)
    n, m = 20000, 3
    A = rng.standard_normal((n, m, m))
    S = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(m)
    y = np.einsum('nij,nj->ni', np.linalg.cholesky(S), rng.standard_normal((n, m)))
    w = v.whiten(y, S)
    assert w.shape == (n, m)
    np.testing.assert_allclose(np.cov(w.T), np.eye(m), atol=0.1)
    eps = v.nis(y, S)
    for i in range(5):  # independent y^T S^-1 y
        assert eps[i] == pytest.approx(y[i] @ np.linalg.inv(S[i]) @ y[i])
    assert eps.mean() == pytest.approx(m, abs=0.1)
    t = v.nis_test(eps, m)
    assert t.inside and t.lower < m < t.upper and t.p_value > 0.05
    assert not v.nis_test(2 * eps, m).inside


def test_whiten_single_covariance_and_scalar():
    S = np.array([[4.0, 2.0], [2.0, 3.0]])
    y = np.array([[2.0, 1.0], [0.0, 1.0]])
    L = np.linalg.cholesky(S)
    np.testing.assert_allclose(v.whiten(y, S), np.linalg.solve(L, y.T).T)
    np.testing.assert_allclose(v.nis([2.0, 3.0], [4.0, 9.0]), [1.0, 1.0])


# ---------------------------------------------------- default lags
@pytest.mark.parametrize(
    'n, m', [(30, 2), (100, 9), (200, 19), (1000, 25), (10, 1), (160, 15), (161, 16)]
)
def test_default_lags(n, m):
    assert v.default_lags(n) == m
    assert m < n / 10 or m == 1


# ---------------------------------------------------- input checking
def test_errors():
    e = np.random.default_rng(8).standard_normal(40)
    nan = e.copy()
    nan[3] = np.nan
    inf = e.copy()
    inf[5] = np.inf
    const = np.full(40, 2.0)
    for f in (v.run_test, v.portmanteau, v.ljung_box, v.normality, v.whiteness_report):
        with pytest.raises(ValueError, match='e contains NaN at index 3'):
            f(nan)
        with pytest.raises(ValueError, match='e contains Inf at index 5'):
            f(inf)
        with pytest.raises(ValueError, match='e must be 1-D'):
            f(e.reshape(4, 10))
        with pytest.raises(ValueError, match='e is constant'):
            f(const)
    with pytest.raises(ValueError, match='e is constant'):
        v.acf(const, 5)
    with pytest.raises(ValueError, match='e contains NaN at index 3'):
        v.acf(nan, 5)
    with pytest.raises(ValueError, match='at least 3 non-zero'):
        v.run_test([1.0, -1.0, 0.0])
    with pytest.raises(ValueError, match='m must be < N'):
        v.portmanteau(e[:5], m=10)
    with pytest.raises(ValueError, match='m must be < N'):
        v.ljung_box(e[:5], m=5)
    with pytest.raises(ValueError, match='nlags must be < N'):
        v.acf(e[:5], nlags=5)
    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match='level must be in'):
            v.acf(e, 3, level=bad)
        with pytest.raises(ValueError, match='level must be in'):
            v.whiteness_report(e, level=bad)
        with pytest.raises(ValueError, match='level must be in'):
            v.nis_test(np.ones(10), 1, level=bad)
    with pytest.raises(ValueError, match='innovations contains NaN'):
        v.whiten([[np.nan, 0.0]], np.eye(2))
    with pytest.raises(ValueError, match='covariances must have shape'):
        v.whiten(np.zeros((3, 2)), np.ones((3, 3, 3)))
    with pytest.raises(ValueError, match='positive definite'):
        v.nis(np.zeros((2, 2)), np.array([np.eye(2), -np.eye(2)]))
    with pytest.raises(ValueError, match='nis_values must be 1-D'):
        v.nis_test(np.ones((3, 2)), 2)


# ---------------------------------------------------- power against a wrong model
def _cv(q, dt=0.1):
    """Constant velocity, one axis: F = [[1, dt], [0, 1]], Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]."""
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    return F, Q


def _damper(c, dt=0.05):
    from scipy.linalg import expm

    A = np.array([[0.0, 1.0], [-4.0, -c]])
    Qc = np.diag([0.0, 1.0])
    M = expm(np.block([[-A, Qc], [np.zeros((2, 2)), A.T]]) * dt)  # Van Loan
    F = M[2:, 2:].T
    return F, F @ M[:2, 2:]


def test_mismatched_acf_zero_for_true_model_and_matches_simulation():
    H, R = np.array([[1.0, 0.0]]), np.array([[0.0025]])
    F, Q = _damper(1.2)
    rho = v.mismatched_innovation_acf(F, Q, F, Q, H, R, 10)
    np.testing.assert_allclose(rho[1:], 0.0, atol=1e-9)
    assert rho[0, 0, 0] == pytest.approx(1.0)
    assert v.portmanteau_power(rho[:, 0, 0], 1000) == pytest.approx(0.05)

    # a filter with c = 3.0 on the c = 1.2 system: theory against a long seeded simulation
    Fm, Qm = _damper(3.0)
    theory = v.mismatched_innovation_acf(F, Q, Fm, Qm, H, R, 5)[:, 0, 0]
    from scipy.linalg import solve_discrete_are

    P = solve_discrete_are(Fm.T, H.T, Qm, R)
    K = P @ H.T / (H @ P @ H.T + R)
    rng = np.random.default_rng(9)
    n = 20000
    Lq = np.linalg.cholesky(Q + 1e-15 * np.eye(2))
    x, xh, e = np.zeros(2), np.zeros(2), np.empty(n)
    for k in range(n):
        y = H @ x + np.sqrt(R[0, 0]) * rng.standard_normal(1)
        e[k] = (y - H @ xh)[0]
        xh = Fm @ (xh + K[:, 0] * e[k])
        x = F @ x + Lq @ rng.standard_normal(2)
    sample = v.acf(e[1000:], 5).rho
    np.testing.assert_allclose(sample[1:], theory[1:], atol=0.025)  # 3.5 standard errors
    assert theory[1] > 0.1


def test_damper_brand_power():
    """Why brand_a (c = 0.4) passes and brand_c (c = 3.0) fails on the 1199-sample damper bag (truth 1.2)."""
    H, R = np.array([[1.0, 0.0]]), np.array([[0.0025]])
    F, Q = _damper(1.2)
    pw = {
        c: v.portmanteau_power(
            v.mismatched_innovation_acf(F, Q, *_damper(c), H, R, 25)[:, 0, 0], 1199
        )
        for c in (0.4, 3.0)
    }
    assert pw[0.4] < 0.25 and pw[3.0] > 0.999


def test_q_margin_power():
    """cv with q = 0.1 on a q = 0.02 straight track, sigma 0.25 m: negatively correlated innovations."""
    F, Q = _cv(0.02)
    Fm, Qm = _cv(0.1)
    H, R = np.array([[1.0, 0.0]]), np.array([[0.0625]])
    rho = v.mismatched_innovation_acf(F, Q, Fm, Qm, H, R, 25)[:, 0, 0]
    assert -0.07 < rho[1] < -0.05 and np.all(rho[1:10] < 0)
    assert 0.2 < v.portmanteau_power(rho, 500) < 0.4
    # a wrong F on an unstable (integrating) truth has no stationary ACF
    with pytest.raises(ValueError, match='not stationary'):
        v.mismatched_innovation_acf(F, Q, np.array([[1.0, 0.1], [0.0, 0.9]]), Qm, H, R, 3)


def test_run_test_exact_p_value_is_binomtests():
    """The symmetric closed form equals scipy's binomtest(s, N-1, 1/2) for every count."""
    rng = np.random.default_rng(11)
    for n in (3, 4, 9, 30, 201):
        for k in range(n):
            e = np.linspace(1.0, 2.0, n)
            flips = np.sort(rng.choice(np.arange(1, n), size=k, replace=False))
            for f in flips:
                e[f:] *= -1.0
            r = v.run_test(e)
            assert r.sign_changes == k
            assert r.p_value_exact == pytest.approx(
                stats.binomtest(k, n - 1, 0.5).pvalue, rel=1e-12, abs=1e-300
            )
