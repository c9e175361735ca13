"""The batched bank against an oracle written plainly: one filterpy KalmanFilter per model + the lecture's formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.stats import multivariate_normal

from mm_estimator.core import kernel
from mm_estimator.core.bank import FilterBank, apply_floor, bayes_update, inverse_cholesky
from mm_estimator.core.kinds import build_model
from mm_estimator.core.models import kinematic_fq, van_loan

FUSED = ('x', 'y', 'vx', 'vy', 'ax', 'ay')


def make_models():
    """Different dimensions: constant position (2), constant velocity (4), constant acceleration (6), turn (4)."""
    specs = [
        ('cp', 'constant_position', {'axes': ('x', 'y'), 'q': 0.5}),
        ('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.2}),
        ('ca', 'constant_acceleration', {'axes': ('x', 'y'), 'q': 0.05}),
        ('ct', 'coordinated_turn', {'axes': ('x', 'y'), 'q': 0.2, 'turn_rate': 0.25}),
    ]
    models = []
    rng = np.random.default_rng(3)
    for name, kind, spec in specs:
        m = build_model(name, kind, spec)
        n = m.dim
        A = rng.normal(size=(n, n))
        models.append(m.with_initial(rng.normal(size=n), A @ A.T + n * np.eye(n), False))
    return models


def data(steps=120, seed=0):
    """Irregular stamps; position fixes and, every third step, a velocity measurement."""
    rng = np.random.default_rng(seed)
    t = 1_000_000_000 + np.cumsum(rng.integers(20, 150, size=steps)) * 1_000_000
    out = []
    x = np.array([0.0, 0.0, 3.0, -1.0])
    for k in range(steps):
        x[:2] += x[2:] * 0.08
        x[2:] += rng.normal(scale=0.3, size=2)
        if k % 3 == 2:
            out.append(
                (int(t[k]), ('vx', 'vy'), x[2:] + rng.normal(scale=0.2, size=2), 0.04 * np.eye(2))
            )
        else:
            R = np.array([[1.0, 0.3], [0.3, 2.0]])
            out.append((int(t[k]), ('x', 'y'), x[:2] + rng.multivariate_normal(np.zeros(2), R), R))
    return out


class Oracle:
    """One filterpy KalmanFilter per model in its own state space; the lecture's formulas by loops."""

    def __init__(self, models, priors, mode, floor=0.0, M=None):
        self.models, self.mode, self.floor, self.M = models, mode, floor, M
        self.p = np.array(priors, float)
        self.kfs = []
        for m in models:
            kf = KalmanFilter(dim_x=m.dim, dim_z=2)
            kf.x = m.initial_state.copy()
            kf.P = m.initial_covariance.copy()
            self.kfs.append(kf)
        self.t = None

    def step(self, t, states, z, R):
        J = len(self.models)
        if self.mode == 'imm' and self.t is not None:
            self._mix()
        for m, kf in zip(self.models, self.kfs):
            if self.t is not None:
                F, Q = m.discretise((t - self.t) * 1e-9)
                kf.predict(F=F, Q=Q)
        lik = np.zeros(J)
        for j, (m, kf) in enumerate(zip(self.models, self.kfs)):
            H = np.zeros((2, m.dim))
            for r, s in enumerate(states):
                if s in m.states:
                    H[r, m.states.index(s)] = 1.0
            S = H @ kf.P @ H.T + R  # P^y = H P H^T + R
            y = z - H @ kf.x
            lik[j] = multivariate_normal(np.zeros(2), S).logpdf(y)  # log p(ỹ|m^j)
            kf.update(z, R=R, H=H)
        prior = self.p if self.mode != 'imm' or self.t is None else self.cbar
        w = prior * np.exp(lik - lik.max())
        p = w / w.sum()  # Bayes: p(m|Y_k) ∝ p(ỹ|m) p(m|Y_{k-1})
        if self.floor > 0:
            p = floor_by_loop(p, self.floor)
        self.p = p
        self.t = t

    def _mix(self):
        J = len(self.models)
        self.cbar = np.array([sum(self.M[i, j] * self.p[i] for i in range(J)) for j in range(J)])
        new = []
        for j, mj in enumerate(self.models):
            xs, Ps, ws = [], [], []
            for i, mi in enumerate(self.models):
                # model i's estimate in model j's states; states i lacks are taken from model j
                x = self.kfs[j].x.copy()
                P = np.zeros((mj.dim, mj.dim))
                own_i = [a for a, s in enumerate(mj.states) if s in mi.states]
                from_j = [a for a, s in enumerate(mj.states) if s not in mi.states]
                src = [mi.states.index(mj.states[a]) for a in own_i]
                x[own_i] = self.kfs[i].x[src]
                P[np.ix_(own_i, own_i)] = self.kfs[i].P[np.ix_(src, src)]
                P[np.ix_(from_j, from_j)] = self.kfs[j].P[np.ix_(from_j, from_j)]
                xs.append(x)
                Ps.append(P)
                ws.append(self.M[i, j] * self.p[i] / self.cbar[j])
            x0 = sum(w * x for w, x in zip(ws, xs))
            P0 = sum(w * (P + np.outer(x - x0, x - x0)) for w, x, P in zip(ws, xs, Ps))
            new.append((x0, P0))
        for kf, (x0, P0) in zip(self.kfs, new):
            kf.x, kf.P = x0, P0

    def fused(self):
        return self.fused_on(FUSED)

    def fused_on(self, fused):
        xs, Ps = [], []
        for m, kf in zip(self.models, self.kfs):
            x = np.zeros(len(fused))
            P = np.zeros((len(fused), len(fused)))
            idx = [fused.index(s) for s in m.states]
            x[idx] = kf.x
            P[np.ix_(idx, idx)] = kf.P
            xs.append(x)
            Ps.append(P)
        mean = sum(p * x for p, x in zip(self.p, xs))
        cov = sum(p * (P + np.outer(x - mean, x - mean)) for p, x, P in zip(self.p, xs, Ps))
        return mean, cov


def floor_by_loop(p, floor):
    p = list(p)
    at_floor = set()
    while True:
        low = [j for j, v in enumerate(p) if v < floor and j not in at_floor]
        if not low:
            return np.array(p)
        at_floor.update(low)
        rest = sum(v for j, v in enumerate(p) if j not in at_floor)
        for j in range(len(p)):
            p[j] = floor if j in at_floor else p[j] * (1 - floor * len(at_floor)) / rest


def close(a, b, rel=1e-9):
    scale = max(1.0, float(np.abs(b).max()))
    return float(np.abs(np.asarray(a) - np.asarray(b)).max()) <= rel * scale


@pytest.mark.parametrize('mode', ['static', 'floored', 'imm'])
def test_bank_equals_oracle(mode):
    models = make_models()
    J = len(models)
    priors = np.array([0.1, 0.4, 0.3, 0.2])
    floor = 0.02 if mode != 'static' else 0.0
    M = np.full((J, J), 0.03) + np.eye(J) * (1 - 0.03 * J)
    bank = FilterBank(models, priors, FUSED, mode, floor, M if mode == 'imm' else None)
    oracle = Oracle(models, priors, mode, floor, M)
    at_floor = 0
    for t, states, z, R in data():
        bank.step(t, bank.measurement_indices(states), z, R)
        oracle.step(t, states, z, R)
        assert close(bank.probabilities, oracle.p), (bank.probabilities, oracle.p)
        mean, cov = bank.fused()
        m2, c2 = oracle.fused()
        assert close(mean, m2) and close(cov, c2)
        at_floor += int(np.isclose(bank.probabilities, floor).any())
    if mode == 'floored':
        assert at_floor > 10  # the floor was exercised, not only present


def test_fused_covariance_is_lecture_formula_not_filterpy_mmae():
    """3 filters, 2-D state: the case where filterpy's MMAEFilterBank is known to be wrong (shared/)."""
    m = build_model('a', 'constant_position', {'axes': ('x', 'y'), 'q': 0.0})
    models = [
        m.with_initial(np.array(x), np.diag(d), False)
        for x, d in [([0.0, 1.0], [0.5, 0.6]), ([1.0, 0.0], [0.4, 0.7]), ([0.5, 0.5], [0.9, 0.2])]
    ]
    bank = FilterBank(models, np.array([0.5, 0.3, 0.2]), ('x', 'y'), 'static')
    mean, cov = bank.fused()
    p = np.array([0.5, 0.3, 0.2])
    xs = np.array([[0.0, 1.0], [1.0, 0.0], [0.5, 0.5]])
    expect_mean = p @ xs
    expect_var = np.array(
        [
            sum(
                p[j] * (models[j].initial_covariance[i, i] + (xs[j, i] - expect_mean[i]) ** 2)
                for j in range(3)
            )
            for i in range(2)
        ]
    )
    assert np.allclose(np.diag(cov), expect_var)
    assert np.allclose(mean, expect_mean)


def test_floor_rule():
    p = np.array(apply_floor([0.9, 0.095, 0.005], 0.01))
    assert p[2] == 0.01 and math.isclose(p.sum(), 1.0)
    assert math.isclose(p[0] / p[1], 0.9 / 0.095)
    # proportional sharing pushes another one under the floor: both end at it
    p = np.array(apply_floor([0.985, 0.0099, 0.0051], 0.01))
    assert np.allclose(p, [0.98, 0.01, 0.01])


def test_probabilities_survive_underflow():
    """Every likelihood underflows in the linear domain; the log-domain recursion still gives a distribution."""
    post = np.array(bayes_update([0.2, 0.3, 0.5], [-2000.0, -2001.0, -2005.0]))
    assert (
        np.isfinite(post).all() and math.isclose(post.sum(), 1.0) and post[0] > post[1] > post[2]
    )
    keep = np.array(bayes_update([0.2, 0.3, 0.5], [-np.inf, -np.inf, np.nan]))
    assert np.allclose(keep, [0.2, 0.3, 0.5])
    models = make_models()[:2]
    bank = FilterBank(models, np.array([0.5, 0.5]), ('x', 'y'), 'floored', 0.01)
    idx = bank.measurement_indices(('x', 'y'))
    bank.step(1_000_000_000, idx, np.zeros(2), np.eye(2))
    bank.step(
        1_100_000_000, idx, np.array([1e5, -1e5]), 1e-6 * np.eye(2)
    )  # absurd: loglik ~ -1e16
    assert np.isfinite(bank.probabilities).all() and math.isclose(bank.probabilities.sum(), 1.0)
    assert bank.probabilities.min() >= 0.01 - 1e-15


def test_gated_measurement_changes_nothing():
    models = make_models()
    bank = FilterBank(models, np.full(4, 0.25), FUSED, 'floored', 0.01)
    idx = bank.measurement_indices(('x', 'y'))
    for t, states, z, R in data(30):
        bank.step(t, bank.measurement_indices(states), z, R)
    before = (bank.x.copy(), bank.P.copy(), bank.probabilities.copy(), bank.t_ns)
    r = bank.step(bank.t_ns + 50_000_000, idx, np.array([1e4, 1e4]), np.eye(2), gate=5.0)
    assert r.status == 'gated'
    assert np.array_equal(bank.x, before[0]) and np.array_equal(bank.P, before[1])
    assert np.array_equal(bank.probabilities, before[2]) and bank.t_ns == before[3]
    assert (
        bank.step(bank.t_ns + 50_000_000, idx, bank.fused()[0][:2], np.eye(2), gate=5.0).status
        == 'updated'
    )


def test_covariances_stay_symmetric_positive_definite_over_a_million_steps():
    """10^6 measurements (vectorised over 200 independent banks would change the code path, so one bank,
    steps at 1 ms with a tiny measurement noise: the hard case for the Riccati recursion)."""
    m = build_model('cv', 'constant_velocity', {'axes': ('x',), 'q': 1e-4})
    m2 = build_model('ca', 'constant_acceleration', {'axes': ('x',), 'q': 1e-6})
    bank = FilterBank(
        [
            m.with_initial(np.zeros(2), np.eye(2) * 1e4, False),
            m2.with_initial(np.zeros(3), np.eye(3) * 1e4, False),
        ],
        np.array([0.5, 0.5]),
        ('x', 'vx', 'ax'),
        'floored',
        0.001,
    )
    idx = bank.measurement_indices(('x',))
    R = np.array([[1e-8]])
    rng = np.random.default_rng(5)
    noise = rng.normal(scale=1e-4, size=1_000_000)
    z = np.empty(1)
    t = 1_000_000_000
    for k in range(1_000_000):
        t += 1_000_000
        z[0] = 0.5 * (k * 1e-3) + noise[k]
        bank.step(t, idx, z, R)
        if k % 100_000 == 0:
            for j in range(2):
                _, P = bank.model_estimate(j)
                assert np.array_equal(P, P.T) and np.linalg.eigvalsh(P).min() > 0
    for j in range(2):
        _, P = bank.model_estimate(j)
        assert np.array_equal(P, P.T) and np.linalg.eigvalsh(P).min() > 0
    assert np.isfinite(bank.probabilities).all() and bank.probabilities.min() >= 0.001 - 1e-15


def test_kinematic_discretisation_is_exact():
    """Closed forms against Van Loan on the continuous chain of integrators."""
    for order in (1, 2, 3):
        A = np.diag(np.ones(order - 1), 1)
        Qc = np.zeros((order, order))
        Qc[-1, -1] = 0.7
        F, Q = van_loan(A, Qc, 0.37)
        F2, Q2 = kinematic_fq(order, 0.7, 0.37)
        assert np.allclose(F, F2, atol=1e-12) and np.allclose(Q, Q2, atol=1e-12)
    ct = build_model('ct', 'coordinated_turn', {'axes': ('x', 'y'), 'q': 0.1, 'turn_rate': 0.3})
    F, _ = ct.discretise(2.0)
    w, T = 0.3, 2.0
    assert np.allclose(F[0], [1, 0, math.sin(w * T) / w, -(1 - math.cos(w * T)) / w])
    assert np.allclose(F[2], [0, 0, math.cos(w * T), -math.sin(w * T)])


@pytest.mark.parametrize(
    'kind', ['constant_position', 'constant_velocity', 'constant_acceleration']
)
def test_kinematic_models_equal_van_loan(kind):
    """Each kinematic model's F(dt), Q(dt) (monomials c dt^p) equal Van Loan's on the model's own continuous system
    (a chain of integrators per axis, white noise of PSD q on the last), for 1 to 3 axes and dt over 5 decades."""
    order = {'constant_position': 1, 'constant_velocity': 2, 'constant_acceleration': 3}[kind]
    for axes in (('x',), ('x', 'y'), ('x', 'y', 'z')):
        m = build_model(kind, kind, {'axes': axes, 'q': 0.7})
        na = len(axes)
        A = np.zeros((m.dim, m.dim))
        for d in range(order - 1):  # states [positions, velocities, accelerations]
            A[d * na : (d + 1) * na, (d + 1) * na : (d + 2) * na] = np.eye(na)
        Qc = np.zeros((m.dim, m.dim))
        Qc[-na:, -na:] = 0.7 * np.eye(na)
        for dt in (1e-4, 1e-3, 0.1, 0.37, 2.0, 10.0):
            F, Q = m.discretise(dt)
            F_vl, Q_vl = van_loan(A, Qc, dt)
            np.testing.assert_allclose(F, F_vl, rtol=1e-12, atol=1e-14 * np.abs(F_vl).max())
            np.testing.assert_allclose(Q, Q_vl, rtol=1e-10, atol=1e-13 * np.abs(Q_vl).max())


def test_coordinated_turn_closed_form_equals_van_loan():
    """The coordinated turn's closed form F, Q equal Van Loan's on A = [[0, I], [0, ωJ]], Q_c = q diag(0, 0, 1, 1),
    also at ω = 0 (constant velocity), tiny ωT (where the direct formula would cancel) and ωT > π."""
    from mm_estimator.core.models import coordinated_turn_matrices

    for w in (0.0, 1e-9, 1e-4, -0.3, 0.3, 0.99, 1.01, 2.5, -7.0):
        m = build_model('ct', 'coordinated_turn', {'axes': ('x', 'y'), 'q': 0.7, 'turn_rate': w})
        A, Qc = coordinated_turn_matrices(w, 0.7)
        for dt in (1e-4, 1e-3, 0.1, 0.37, 2.0, 10.0):
            F, Q = m.discretise(dt)
            F_vl, Q_vl = van_loan(A, Qc, dt)
            np.testing.assert_allclose(F, F_vl, rtol=1e-11, atol=1e-13 * np.abs(F_vl).max())
            np.testing.assert_allclose(Q, Q_vl, rtol=1e-9, atol=1e-12 * np.abs(Q_vl).max())
            assert np.array_equal(Q, Q.T)


def test_angle_innovation_is_wrapped():
    """A heading measured across ±π: the innovation is the short way round, and the step equals the one
    with the measurement unwrapped by hand (no wrapping asked)."""
    models = [
        build_model('cv', 'constant_velocity', {'axes': ('yaw',), 'q': 0.1}).with_initial(
            np.array([-math.pi + 0.01, 0.0]), np.diag([0.04, 0.01]), False
        ),
        build_model('cp', 'constant_position', {'axes': ('yaw',), 'q': 0.2}).with_initial(
            np.array([-math.pi + 0.03]), np.array([[0.05]]), False
        ),
    ]
    wrapped = FilterBank(models, np.array([0.5, 0.5]), ('yaw', 'vyaw'), 'floored', 0.01)
    plain = FilterBank(models, np.array([0.5, 0.5]), ('yaw', 'vyaw'), 'floored', 0.01)
    idx = wrapped.measurement_indices(('yaw',))
    R = np.array([[0.01]])
    t = 1_000_000_000
    for _k, z in enumerate((math.pi - 0.01, math.pi - 0.02, -math.pi + 0.005)):
        t += 100_000_000
        a = wrapped.step(t, idx, np.array([z]), R, angle=np.array([True]))
        near = z - 2.0 * math.pi if z > 0 else z  # the same heading on the side of the estimates
        b = plain.step(t, idx, np.array([near]), R)
        assert np.abs(a.innovation).max() < 0.1  # not ~2π
        np.testing.assert_allclose(a.innovation, b.innovation, atol=1e-12)
        np.testing.assert_allclose(wrapped.x, plain.x, atol=1e-12)
        np.testing.assert_allclose(wrapped.probabilities, plain.probabilities, rtol=1e-12)
        np.testing.assert_allclose(a.whitened[:, 0] ** 2, a.nis, rtol=1e-12)


def test_whitened_innovations_are_the_cholesky_whitening():
    """StepResult.whitened = L⁻¹ ỹ with P^y = L Lᵀ (numpy's lower Cholesky), as the whiteness monitor and
    `validate` whiten; its squared norm is the NIS."""
    models = make_models()
    bank = FilterBank(models, np.full(4, 0.25), FUSED, 'floored', 0.01)
    for t, states, z, R in data(40):
        r = bank.step(t, bank.measurement_indices(states), z, R)
        if r.status != 'updated':
            continue
        L = np.linalg.cholesky(r.innovation_covariance)
        w = np.linalg.solve(L, r.innovation[:, :, None])[:, :, 0]
        np.testing.assert_allclose(r.whitened, w, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose((w * w).sum(axis=1), r.nis, rtol=1e-9)


@pytest.mark.parametrize('m', [1, 2, 3])
def test_inverse_cholesky_closed_forms_equal_lapack(m):
    """L⁻¹ and log|S| of the closed forms (m = 1, 2) and of the LAPACK path equal numpy's Cholesky; written into a
    strided view when one is given; a stack with a non-positive-definite or NaN member (anywhere in the stack,
    also after the first) is refused."""
    rng = np.random.default_rng(m)
    A = rng.normal(size=(5, m, m))
    S = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(m)
    L = np.linalg.cholesky(S)
    Linv, log_det = inverse_cholesky(S)
    np.testing.assert_allclose(Linv, np.linalg.inv(L), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(log_det, np.linalg.slogdet(S)[1], rtol=1e-10)
    buffer = np.zeros((5, m + 3, m))
    out, _ = inverse_cholesky(S, buffer[:, 2 : 2 + m])
    assert np.shares_memory(out, buffer)
    np.testing.assert_allclose(buffer[:, 2 : 2 + m], np.linalg.inv(L), rtol=1e-10, atol=1e-12)
    assert not buffer[:, :2].any() and not buffer[:, 2 + m :].any()
    for bad in (-1.0, math.nan):
        T = S.copy()
        T[3, m - 1, m - 1] = bad
        with pytest.raises(ValueError, match='not positive definite'):
            inverse_cholesky(T)


def test_many_turn_models_on_jittered_stamps_equal_the_oracle():
    """32 coordinated-turn models (closed-form F, Q computed in the kernel for every new dt), stamps 100 ms
    ± 5 %: the compiled step equals one filterpy KalmanFilter per model and the lecture's formulas."""
    J = 32
    models = [
        build_model(
            f'ct{j}', 'coordinated_turn', {'axes': ('x', 'y'), 'q': 0.1, 'turn_rate': float(w)}
        ).with_initial(np.zeros(4), 100.0 * np.eye(4), False)
        for j, w in enumerate(np.linspace(-0.5, 0.5, J))
    ]
    priors = np.full(J, 1.0 / J)
    bank = FilterBank(models, priors, ('x', 'y', 'vx', 'vy'), 'floored', 0.01)
    oracle = Oracle(models, priors, 'floored', 0.01)
    rng = np.random.default_rng(5)
    idx = bank.measurement_indices(('x', 'y'))
    t = 1_000_000_000
    for _ in range(200):
        t += int(100_000_000 * (1.0 + 0.05 * rng.uniform(-1.0, 1.0)))
        z = rng.normal(scale=3.0, size=2)
        bank.step(t, idx, z, np.eye(2))
        oracle.step(t, ('x', 'y'), z, np.eye(2))
        assert close(bank.probabilities, oracle.p)
        mean, cov = bank.fused()
        m2, c2 = oracle.fused_on(('x', 'y', 'vx', 'vy'))
        assert close(mean, m2) and close(cov, c2)


@pytest.mark.parametrize('mode', ['static', 'floored', 'imm'])
def test_update_in_place_equals_step(mode):
    """update() is step() without per-step arrays: the same numbers bitwise (gated steps and a
    transition-rate bank included); its probabilities and fused() are the bank's own (the next update
    overwrites them), while a step's result never changes afterwards."""
    models = make_models()
    J = len(models)
    priors = np.array([0.1, 0.4, 0.3, 0.2])
    floor = 0.02 if mode != 'static' else 0.0
    M = np.full((J, J), 0.03) + np.eye(J) * (1 - 0.03 * J)
    kw = {'transition_matrix': M} if mode == 'imm' else {}
    a = FilterBank(models, priors, FUSED, mode, floor, **kw)
    b = FilterBank(models, priors, FUSED, mode, floor, **kw)
    kept = []
    for k, (t, states, z, R) in enumerate(data(60)):
        idx = a.measurement_indices(states)
        if k % 7 == 6:
            z = z + 1e4  # an outlier: gated in both
        r = a.step(t, idx, z, R, gate=30.0)
        status = b.update(t, idx, z, R, gate=30.0)
        assert status == r.status
        assert np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P)
        assert np.array_equal(a.probabilities, b.probabilities)
        for u, v in zip(a.fused(), b.fused()):
            assert np.array_equal(u, v)
        cov = a.fused()[1]
        kept.append((r, a.probabilities, cov, r.nis.copy(), a.probabilities.copy(), cov.copy()))
    assert sum(r.status == 'gated' for r, *_ in kept) >= 5
    for r, p, cov, nis, p_then, cov_then in kept:  # step()'s arrays: untouched by later steps
        assert np.array_equal(r.nis, nis) and np.array_equal(p, p_then)
        assert np.array_equal(cov, cov_then)
    p_view, cov_view = b.probabilities, b.fused()[1]
    p_then, cov_then = p_view.copy(), cov_view.copy()
    t, states, z, R = data(61)[-1]
    b.update(t, b.measurement_indices(states), z, R)
    assert not np.array_equal(p_view, p_then) and not np.array_equal(cov_view, cov_then)


def test_assigning_a_wrong_shape_names_the_array():
    bank = FilterBank(make_models(), np.full(4, 0.25), FUSED, 'floored', 0.01)
    with pytest.raises(ValueError, match=r'x must have shape \(4, 6\)'):
        bank.x = np.zeros((3, 6))
    with pytest.raises(ValueError, match='probabilities must have shape'):
        bank.probabilities = np.full(3, 1 / 3)
    t, states, z, R = data(1)[0]
    idx = bank.measurement_indices(states)
    x0, p0 = bank.x.copy(), bank.probabilities.copy()
    with pytest.raises(ValueError, match='kernel.out_size'):  # the kernel writes a whole block
        bank.update(t, idx, z, R, out=np.empty(3))
    with pytest.raises(ValueError, match='z has 1 values'):  # z shorter than idx: nothing read
        bank.step(t, idx, z[:1], R[:1, :1])
    count, status, _ = bank.run(np.array([t]), idx[:1], z[None], R[None])
    assert (count, status) == (0, kernel.SIZE_MISMATCH)
    assert np.array_equal(bank.x, x0) and np.array_equal(bank.probabilities, p0)
    assert bank.t_ns is None
    before = bank.P.copy()
    P = before.copy()
    P[0, 0, 0] += 1.0
    bank.P = P  # copied into the bank's own array
    P[0, 0, 0] += 1.0
    assert bank.P[0, 0, 0] == before[0, 0, 0] + 1.0
