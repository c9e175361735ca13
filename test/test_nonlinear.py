"""EKF members (unicycle, constant_turn): analytic Jacobians against finite differences, each member against
filterpy's ExtendedKalmanFilter, and the bank against an oracle of filterpy filters + the lecture's formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter
from scipy.stats import multivariate_normal

from mm_estimator.core import model_kinds as mk
from mm_estimator.core import nonlinear as nl
from mm_estimator.core import vehicle_dynamics as vd
from mm_estimator.core.kinds import build_model
from mm_estimator.core.member_bank import AugmentedBank, make_bank
from mm_estimator.core.models import van_loan


def _numeric_jacobian(fn, x, eps=1e-6):
    cols = []
    for i in range(len(x)):
        h = eps * max(1.0, abs(x[i]))
        a, b = x.copy(), x.copy()
        a[i] += h
        b[i] -= h
        fa, fb = fn(a), fn(b)
        d = fa - fb
        cols.append(d / (2 * h))
    return np.array(cols).T


UNICYCLE = mk.unicycle_model(
    'u', [0.3, 0.05], gyro_bias=True, q_bias=1e-4, vertical=True, q_z=0.01
)
TURN = mk.constant_turn_model('t', ('x', 'y'), 0.2, 0.01)
STATES = {
    'u': [
        np.array([1.0, -2.0, 0.3, 2.0, w, 0.01, 0.5, 0.1])
        for w in (0.0, 1e-9, 1e-4, 0.4, -2.5, 7.0)
    ],
    't': [np.array([1.0, -2.0, 3.0, -1.0, w]) for w in (0.0, 1e-9, 1e-4, 0.4, -2.5, 7.0)],
}


@pytest.mark.parametrize('model', [UNICYCLE, TURN], ids=['unicycle', 'constant_turn'])
@pytest.mark.parametrize('T', [1e-3, 0.02, 0.5, 2.0])
def test_transition_jacobian_equals_finite_differences(model, T):
    for x in STATES[model.name]:
        f, F, _ = model.step(x, T)

        def fn(s, f=f):
            out = model.step(s, T)[0]
            if model.kind == 'unicycle':  # yaw wraps: differences about f's yaw
                out[2] = f[2] + nl.wrap(out[2] - f[2])
            return out

        F_num = _numeric_jacobian(fn, x)
        np.testing.assert_allclose(F, F_num, rtol=1e-6, atol=1e-7 * max(1.0, np.abs(F).max()))


@pytest.mark.parametrize('model', [UNICYCLE, TURN], ids=['unicycle', 'constant_turn'])
def test_derived_quantity_gradients_equal_finite_differences(model):
    for x in STATES[model.name]:
        for name, fn in model.derived.items():
            value, grad = fn(x)
            num = _numeric_jacobian(lambda s, fn=fn: np.array([fn(s)[0]]), x)[0]
            np.testing.assert_allclose(grad, num, rtol=1e-6, atol=1e-8, err_msg=name)


def test_series_equal_direct_forms_and_small_turn_limits():
    for x in (0.3, 0.9, 0.999999, -0.5):
        assert vd.g_series(x) == pytest.approx((math.sin(x) - x * math.cos(x)) / x**3, rel=1e-9)
        assert vd.k_series(x) == pytest.approx(
            (x * math.sin(x) - 1 + math.cos(x)) / x**2, rel=1e-9
        )
    assert vd.g_series(0.0) == pytest.approx(1 / 3) and vd.k_series(0.0) == pytest.approx(0.5)
    # ω → 0: the unicycle and the turn become straight-line motion, continuously
    for model, x in ((UNICYCLE, STATES['u'][0]), (TURN, STATES['t'][0])):
        f0, F0, _ = model.step(x, 0.5)
        x1 = x.copy()
        x1[4] = 1e-12
        f1, F1, _ = model.step(x1, 0.5)
        np.testing.assert_allclose(f1, f0, atol=1e-11)
        np.testing.assert_allclose(F1, F0, atol=1e-11)


def test_unicycle_noise_is_van_loan_of_the_linearisation():
    x = STATES['u'][3]
    T = 0.37
    _, _, Q = UNICYCLE.step(x, T)
    n = len(x)
    A = np.zeros((n, n))
    psi, v = x[2], x[3]
    A[0, 2], A[0, 3], A[1, 2], A[1, 3], A[2, 4], A[6, 7] = (
        -v * math.sin(psi),
        math.cos(psi),
        v * math.cos(psi),
        math.sin(psi),
        1.0,
        1.0,
    )
    Qc = np.diag([0, 0, 0, 0.3, 0.05, 1e-4, 0, 0.01])
    np.testing.assert_allclose(Q, van_loan(A, Qc, T)[1], rtol=1e-10, atol=1e-15)


def test_parse_combination():
    assert nl.parse_combination('wz + gyro_bias_z') == (('wz', 1.0), ('gyro_bias_z', 1.0))
    assert nl.parse_combination('-0.5*v - 2 x') == (('v', -0.5), ('x', -2.0))
    assert nl.parse_combination('yaw') == (('yaw', 1.0),)
    for bad in ('', 'x +', 'x y', '2*', 'x ** 2'):
        with pytest.raises(ValueError):
            nl.parse_combination(bad)


# ----------------------------------------------------------------------------- against filterpy's EKF


class _FilterpyEKF(ExtendedKalmanFilter):
    """filterpy's EKF with x ← f(x) in its predict (its P ← F P Fᵀ + Q as filterpy does)."""

    fx = None

    def predict_x(self, u=0):
        self.x = self.fx(self.x)


def _measurements(kind, steps, seed):
    """(dt, rows, z, R, angle mask) with plain, combined, derived and angle rows."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(steps):
        dt = float(rng.uniform(0.005, 0.08))
        if kind == 'unicycle':
            choice = k % 4
            if choice == 0:
                rows, z = ('v', 'wz'), [2.0 + rng.normal(0, 0.1), 0.4 + rng.normal(0, 0.05)]
            elif choice == 1:
                rows, z = ('wz + gyro_bias_z',), [0.42 + rng.normal(0, 0.02)]
            elif choice == 2:
                rows, z = ('vx', 'vy', 'vz'), list(rng.normal(0, 1.0, 3))
            else:
                rows, z = ('yaw', 'x', 'y'), [math.pi - 0.01 + rng.normal(0, 0.05), 1.0, 2.0]
        else:
            choice = k % 3
            if choice == 0:
                rows, z = ('x', 'y'), list(rng.normal(0, 2.0, 2))
            elif choice == 1:
                rows, z = ('v', 'wz'), [3.0 + rng.normal(0, 0.1), 0.3 + rng.normal(0, 0.05)]
            else:
                rows, z = ('yaw',), [math.pi - 0.02 + rng.normal(0, 0.05)]
        m = len(rows)
        A = rng.normal(size=(m, m)) * 0.1
        R = A @ A.T + 0.05 * np.eye(m)
        angle = np.array([r == 'yaw' for r in rows])
        out.append((dt, rows, np.array(z), R, angle if angle.any() else None))
    return out


def _residual(angle):
    def res(a, b):
        d = np.asarray(a, float) - np.asarray(b, float)
        if angle is not None:
            d[angle] = (d[angle] + math.pi) % (2 * math.pi) - math.pi
        return d

    return res


def _wrap_angles(model, x):
    for i, s in enumerate(model.states):
        if s in model.angles:
            x[i] = nl.wrap(x[i])


@pytest.mark.parametrize('model', [UNICYCLE, TURN], ids=['unicycle', 'constant_turn'])
def test_ekf_member_equals_filterpy_ekf(model):
    rng = np.random.default_rng(1)
    x0 = STATES[model.name][3].copy()
    A = rng.normal(size=(model.dim, model.dim)) * 0.3
    P0 = A @ A.T + 0.5 * np.eye(model.dim)
    m = model.with_initial(x0, P0, False)
    ours = nl.EKFMember(m)
    ref = _FilterpyEKF(m.dim, 1)
    ref.x, ref.P = x0.copy(), P0.copy()
    for dt, rows, z, R, angle in _measurements(model.kind, 200, 2):
        _, F, Q = m.step(ref.x, dt)
        ref.F, ref.Q = F, Q
        ref.fx = lambda s, dt=dt: m.step(s, dt)[0]
        ref.predict()
        _wrap_angles(m, ref.x)
        ours.predict(dt)
        mr = nl.member_rows(m, [nl.parse_combination(r) for r in rows])
        y, S, ll = ours.update(mr, z, R, angle)
        ref.update(
            z,
            lambda s, mr=mr: mr.evaluate(s)[1],
            lambda s, mr=mr: mr.evaluate(s)[0],
            R=R,
            residual=_residual(angle),
        )
        _wrap_angles(m, ref.x)
        ref.P = 0.5 * (ref.P + ref.P.T)
        lecture = multivariate_normal.logpdf(ref.y, mean=np.zeros(len(z)), cov=ref.S)
        scale = max(1.0, np.abs(ref.P).max())
        assert np.abs(ours.x - ref.x).max() <= 1e-9 * max(1.0, np.abs(ref.x).max())
        assert np.abs(ours.P - ref.P).max() <= 1e-9 * scale
        assert np.abs(y - ref.y).max() <= 1e-9 and np.abs(S - ref.S).max() <= 1e-9 * scale
        assert ll == pytest.approx(lecture, rel=1e-9, abs=1e-9)


# ----------------------------------------------------------------------------- the bank against an oracle


def _bank_models():
    rng = np.random.default_rng(4)
    out = []
    for m, x0 in (
        (mk.unicycle_model('uni', [0.3, 0.05]), [0.0, 0.0, 0.1, 3.0, 0.2]),
        (mk.constant_turn_model('turn', ('x', 'y'), 0.2, 0.01), [0.0, 0.0, 3.0, 0.3, 0.2]),
        (build_model('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.2}), [0, 0, 3, 0.3]),
    ):
        A = rng.normal(size=(m.dim, m.dim)) * 0.2
        out.append(m.with_initial(np.array(x0, float), A @ A.T + np.eye(m.dim), False))
    return out


def _bank_data(steps=150, seed=3):
    rng = np.random.default_rng(seed)
    t = 1_000_000_000
    x = np.array([0.0, 0.0, 3.0, 0.3])
    out = []
    for k in range(steps):
        dt = int(rng.integers(20, 60)) * 1_000_000
        t += dt
        w = 0.25
        c, s = math.cos(w * dt * 1e-9), math.sin(w * dt * 1e-9)
        x[:2] += x[2:] * dt * 1e-9
        x[2:] = [c * x[2] - s * x[3], s * x[2] + c * x[3]]
        if k % 3 == 2:
            out.append((t, ('vx', 'vy'), x[2:] + rng.normal(0, 0.1, 2), 0.01 * np.eye(2)))
        else:
            out.append((t, ('x', 'y'), x[:2] + rng.normal(0, 0.5, 2), 0.25 * np.eye(2)))
    return out


class BankOracle:
    """filterpy EKFs for the nonlinear models, a filterpy KalmanFilter for the linear one, each in its own
    state space; the lecture's probabilities, fusion and (imm) unbiased mixing written as loops."""

    def __init__(self, models, priors, mode, floor, M):
        self.models, self.mode, self.floor, self.M = models, mode, floor, M
        self.p = np.array(priors, float)
        self.f = []
        for m in models:
            f = (
                _FilterpyEKF(m.dim, 2)
                if isinstance(m, nl.NonlinearModel)
                else KalmanFilter(m.dim, 2)
            )
            f.x, f.P = m.initial_state.copy(), m.initial_covariance.copy()
            self.f.append(f)
        self.t = None

    def _mix(self):
        J = len(self.models)
        cbar = np.array([sum(self.M[i, j] * self.p[i] for i in range(J)) for j in range(J)])
        new = []
        for j, mj in enumerate(self.models):
            xs, Ps, ws = [], [], []
            for i, mi in enumerate(self.models):
                x = self.f[j].x.copy()
                P = self.f[j].P.copy()
                common = [s for s in mj.states if s in mi.states]
                a = [mj.states.index(s) for s in common]
                b = [mi.states.index(s) for s in common]
                x[a] = self.f[i].x[b]
                P[np.ix_(a, a)] = self.f[i].P[np.ix_(b, b)]
                rest = [k for k in range(mj.dim) if k not in a]
                P[np.ix_(a, rest)] = 0.0
                P[np.ix_(rest, a)] = 0.0
                if 'yaw' in common:
                    k = mj.states.index('yaw')
                    x[k] = self.f[j].x[k] + nl.wrap(x[k] - self.f[j].x[k])
                xs.append(x)
                Ps.append(P)
                ws.append(self.M[i, j] * self.p[i] / cbar[j])
            x0 = sum(w * x for w, x in zip(ws, xs))
            P0 = sum(w * (P + np.outer(x - x0, x - x0)) for w, x, P in zip(ws, xs, Ps))
            new.append((x0, P0))
        for f, (x0, P0) in zip(self.f, new):
            f.x, f.P = x0, P0
        return cbar

    def step(self, t, rows, z, R):
        prior = self.p
        if self.mode == 'imm' and self.t is not None:
            prior = self._mix()
        dt = 0.0 if self.t is None else (t - self.t) * 1e-9
        lik = []
        for m, f in zip(self.models, self.f):
            if isinstance(m, nl.NonlinearModel):
                if dt > 0:
                    _, F, Q = m.step(f.x, dt)
                    f.F, f.Q = F, Q
                    f.fx = lambda s, m=m, dt=dt: m.step(s, dt)[0]
                    f.predict()
                mr = nl.member_rows(m, [nl.parse_combination(r) for r in rows])
                f.update(
                    z, lambda s, mr=mr: mr.evaluate(s)[1], lambda s, mr=mr: mr.evaluate(s)[0], R=R
                )
                y, S = f.y, f.S
            else:
                F, Q = m.discretise(dt)
                f.predict(F=F, Q=Q)
                H = np.zeros((2, m.dim))
                for r, s in enumerate(rows):
                    H[r, m.states.index(s)] = 1.0
                f.update(z, R=R, H=H)
                y, S = f.y, f.S
            lik.append(multivariate_normal.pdf(y, mean=np.zeros(2), cov=S))
        post = np.array([lk * p for lk, p in zip(lik, prior)])
        post /= post.sum()
        for _ in range(len(post)):
            low = post < self.floor
            if not low.any() or np.isclose(post[low], self.floor).all():
                break
            at = np.isclose(post, self.floor) | low
            rest = post[~at].sum()
            post = np.where(at, self.floor, post * (1 - self.floor * at.sum()) / rest)
        self.p = post
        self.t = t

    def fused(self, names):
        xs, Ps = [], []
        for m, f in zip(self.models, self.f):
            x = np.zeros(len(names))
            G = np.zeros((len(names), m.dim))
            for r, s in enumerate(names):
                if s in m.states:
                    G[r, m.states.index(s)] = 1.0
                    x[r] = f.x[m.states.index(s)]
                elif isinstance(m, nl.NonlinearModel) and s in m.derived:
                    x[r], G[r] = m.derived[s](f.x)
            xs.append(x)
            Ps.append(G @ f.P @ G.T)
        mean = sum(p * x for p, x in zip(self.p, xs))
        cov = sum(p * (P + np.outer(x - mean, x - mean)) for p, x, P in zip(self.p, xs, Ps))
        return mean, cov


@pytest.mark.parametrize('mode', ['static', 'floored', 'imm'])
def test_bank_of_ekf_and_linear_members_equals_oracle(mode):
    models = _bank_models()
    priors = np.array([0.3, 0.3, 0.4])
    floor = 0.0 if mode == 'static' else 0.02
    M = np.array([[0.9, 0.05, 0.05], [0.05, 0.9, 0.05], [0.1, 0.1, 0.8]])
    fused = ('x', 'y', 'vx', 'vy')
    bank = make_bank(models, priors, fused, mode, floor, M if mode == 'imm' else None)
    assert isinstance(bank, AugmentedBank)
    oracle = BankOracle(models, priors, mode, floor, M)
    for t, rows, z, R in _bank_data():
        res = bank.step(t, bank.measurement_indices(rows), z, R)
        assert res.status == 'updated'
        oracle.step(t, rows, z, R)
        assert np.abs(bank.probabilities - oracle.p).max() <= 1e-9, (bank.probabilities, oracle.p)
        mean, cov = bank.fused()
        m2, c2 = oracle.fused(fused)
        assert np.abs(mean - m2).max() <= 1e-9 * max(1.0, np.abs(m2).max())
        assert np.abs(cov - c2).max() <= 1e-9 * max(1.0, np.abs(c2).max())
    # the data is a turn at 0.25 rad/s: the models with a turn rate win over constant velocity
    assert bank.probabilities[2] < 0.5


def test_linear_models_cannot_measure_a_combination_of_their_states():
    cv = build_model('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.2})
    bank = make_bank([cv, UNICYCLE], np.array([0.5, 0.5]), ('x', 'y'), 'floored', 0.01)
    bank.measurement_indices(['wz + gyro_bias_z'])  # no linear state in it: fine
    with pytest.raises(ValueError, match='the linear models measure one state per row'):
        bank.measurement_indices(['x + y'])
    with pytest.raises(ValueError, match=r"measured quantities \['nope'\]"):
        bank.measurement_indices(['nope'])
