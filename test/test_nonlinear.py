"""EKF members, over the registry (every registered EKF kind's example, never a kind by name): analytic
Jacobians and gradients against finite differences, continuity at zero, each member against filterpy's
ExtendedKalmanFilter, and the bank against an oracle of filterpy filters + the lecture's formulas; and
the built-in kinds' own maths (the vehicle dynamics' series, the unicycle's Q)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter
from scipy.stats import multivariate_normal

from mm_estimator.core import model_kinds as mk
from mm_estimator.core import nonlinear as nl
from mm_estimator.core import vehicle_dynamics as vd
from mm_estimator.core.kinds import KINDS, build_model
from mm_estimator.core.member_bank import AugmentedBank, make_bank
from mm_estimator.core.models import van_loan

EKF_KINDS = [k.name for k in KINDS.ekf_kinds()]
"""Every registered EKF kind (a kind declared anywhere is tested by being registered)."""


def ekf_model(name):
    """The kind's example model."""
    return build_model(name, name, KINDS[name].example)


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


def states_of(model, seed=0):
    """A seeded state, and that state with each state in turn at 0, 1e-9 and 1e-4 (the small-rate
    branches of a kind's closed forms)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(0.0, 0.5, model.dim) + 0.3
    out = [base]
    for i in range(model.dim):
        for v in (0.0, 1e-9, 1e-4):
            x = base.copy()
            x[i] = v
            out.append(x)
    return out


def _angle_rows(model):
    return [i for i, s in enumerate(model.states) if s in model.angles]


@pytest.mark.parametrize('name', EKF_KINDS)
@pytest.mark.parametrize('T', [1e-3, 0.02, 0.5, 2.0])
def test_transition_jacobian_equals_finite_differences(name, T):
    model = ekf_model(name)
    for x in states_of(model):
        f, F, _ = model.step(x, T)

        def fn(s, f=f):
            out = model.step(s, T)[0]
            for i in _angle_rows(model):  # angles wrap: differences about f's
                out[i] = f[i] + nl.wrap(out[i] - f[i])
            return out

        F_num = _numeric_jacobian(fn, x)
        np.testing.assert_allclose(F, F_num, rtol=1e-6, atol=1e-7 * max(1.0, np.abs(F).max()))


@pytest.mark.parametrize('name', EKF_KINDS)
def test_derived_quantity_gradients_equal_finite_differences(name):
    model = ekf_model(name)
    for x in states_of(model):
        for q, fn in model.derived.items():
            value, grad = fn(x)
            num = _numeric_jacobian(lambda s, fn=fn: np.array([fn(s)[0]]), x)[0]
            np.testing.assert_allclose(grad, num, rtol=1e-6, atol=1e-8, err_msg=q)


@pytest.mark.parametrize('name', EKF_KINDS)
def test_transition_is_continuous_at_zero(name):
    """f and F with any one state at 1e-12 equal those at 0 (a closed form's small-rate branch joins
    its general form continuously: ω → 0 is straight-line motion)."""
    model = ekf_model(name)
    for x in states_of(model)[2::3]:  # each state at 1e-9 ...
        for i in range(model.dim):
            a, b = x.copy(), x.copy()
            a[i], b[i] = 0.0, 1e-12
            fa, Fa, _ = model.step(a, 0.5)
            fb, Fb, _ = model.step(b, 0.5)
            np.testing.assert_allclose(fb, fa, atol=1e-10)
            np.testing.assert_allclose(Fb, Fa, atol=1e-10)


def test_series_equal_direct_forms():
    for x in (0.3, 0.9, 0.999999, -0.5):
        assert vd.g_series(x) == pytest.approx((math.sin(x) - x * math.cos(x)) / x**3, rel=1e-9)
        assert vd.k_series(x) == pytest.approx(
            (x * math.sin(x) - 1 + math.cos(x)) / x**2, rel=1e-9
        )
    assert vd.g_series(0.0) == pytest.approx(1 / 3) and vd.k_series(0.0) == pytest.approx(0.5)


def test_unicycle_noise_is_van_loan_of_the_linearisation():
    x = np.array([1.0, -2.0, 0.3, 2.0, 0.4, 0.01, 0.5, 0.1])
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


def row_groups(model):
    """What a test measures of a model: its states in pairs, a linear combination of two states, its
    derived quantities, and each angle beside the first state (the angle near ±π: wrapped)."""
    st, groups = model.states, []
    groups += [tuple(st[i : i + 2]) for i in range(0, len(st), 2)]
    groups.append((f'{st[-1]} + {st[-2]}',) if len(st) > 1 else (st[0],))
    if model.derived:
        groups.append(tuple(model.derived))
    groups += [(a, st[0]) for a in model.angles if a != st[0]]
    return groups


def _measurements(model, steps, seed):
    """(dt, rows, z, R, angle mask) with plain, combined, derived and angle rows (:func:`row_groups`),
    about the model's initial state."""
    rng = np.random.default_rng(seed)
    groups = row_groups(model)
    out = []
    for k in range(steps):
        dt = float(rng.uniform(0.005, 0.08))
        rows = groups[k % len(groups)]
        mr = nl.member_rows(model, [nl.parse_combination(r) for r in rows])
        m = len(rows)
        angle = np.array([r in model.angles for r in rows])
        z = mr.evaluate(model.initial_state)[0] + rng.normal(0, 0.1, m)
        z[angle] = math.pi - 0.02 + rng.normal(0, 0.05, int(angle.sum()))
        A = rng.normal(size=(m, m)) * 0.1
        R = A @ A.T + 0.05 * np.eye(m)
        out.append((dt, rows, z, R, angle if angle.any() else None))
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


@pytest.mark.parametrize('name', EKF_KINDS)
def test_ekf_member_equals_filterpy_ekf(name):
    model = ekf_model(name)
    rng = np.random.default_rng(1)
    x0 = states_of(model)[0]
    A = rng.normal(size=(model.dim, model.dim)) * 0.3
    P0 = A @ A.T + 0.5 * np.eye(model.dim)
    m = model.with_initial(x0, P0, False)
    ours = nl.EKFMember(m)
    ref = _FilterpyEKF(m.dim, 1)
    ref.x, ref.P = x0.copy(), P0.copy()
    for dt, rows, z, R, angle in _measurements(m, 200, 2):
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


PLANAR = ('x', 'y', 'vx', 'vy')
"""What the bank tests measure: a kind with these among its states or derived quantities is in a bank
with a constant velocity model, another kind with a constant position model of its first two states."""


def _bank_models(name):
    """The kind's example (at the truth's position and velocity, speed 3, where they are states) and a
    linear model, each with a seeded covariance."""
    rng = np.random.default_rng(4)
    models = [ekf_model(name)]
    if set(PLANAR) <= set(models[0].states) | set(models[0].derived):
        models.append(build_model('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.2}))
    else:
        axes = models[0].states[:2]
        models.append(build_model('cp', 'constant_position', {'axes': axes, 'q': 0.2}))
    truth = {'x': 0.0, 'y': 0.0, 'vx': 3.0, 'vy': 0.3, 'v': 3.0}
    out = []
    for m in models:
        x0 = np.array([truth.get(s, 0.0) for s in m.states])
        A = rng.normal(size=(m.dim, m.dim)) * 0.2
        out.append(m.with_initial(x0, A @ A.T + np.eye(m.dim), False))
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


@pytest.mark.parametrize('name', EKF_KINDS)
@pytest.mark.parametrize('mode', ['static', 'floored', 'imm'])
def test_bank_of_ekf_and_linear_members_equals_oracle(mode, name):
    models = _bank_models(name)
    priors = np.array([0.6, 0.4])
    floor = 0.0 if mode == 'static' else 0.02
    M = np.array([[0.9, 0.1], [0.2, 0.8]])
    planar = models[-1].kind == 'constant_velocity'
    fused = PLANAR if planar else models[-1].states
    bank = make_bank(models, priors, fused, mode, floor, M if mode == 'imm' else None)
    assert isinstance(bank, AugmentedBank)
    oracle = BankOracle(models, priors, mode, floor, M)
    data = _bank_data()
    if not planar:  # the positions, as the model's first two states
        rename = dict(zip(('x', 'y'), fused))
        data = [(t, tuple(rename[r] for r in rows), z, R) for t, rows, z, R in data if 'x' in rows]
    for t, rows, z, R in data:
        res = bank.step(t, bank.measurement_indices(rows), z, R)
        assert res.status == 'updated'
        oracle.step(t, rows, z, R)
        assert np.abs(bank.probabilities - oracle.p).max() <= 1e-9, (bank.probabilities, oracle.p)
        mean, cov = bank.fused()
        m2, c2 = oracle.fused(fused)
        assert np.abs(mean - m2).max() <= 1e-9 * max(1.0, np.abs(m2).max())
        assert np.abs(cov - c2).max() <= 1e-9 * max(1.0, np.abs(c2).max())


def test_linear_models_cannot_measure_a_combination_of_their_states():
    cv = build_model('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.2})
    bank = make_bank([cv, UNICYCLE], np.array([0.5, 0.5]), ('x', 'y'), 'floored', 0.01)
    bank.measurement_indices(['wz + gyro_bias_z'])  # no linear state in it: fine
    with pytest.raises(ValueError, match='the linear models measure one state per row'):
        bank.measurement_indices(['x + y'])
    with pytest.raises(ValueError, match=r"measured quantities \['nope'\]"):
        bank.measurement_indices(['nope'])
