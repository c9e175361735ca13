"""The ``omnidirectional`` kind (robot_localization's 15-state model): its Jacobian against central
differences, Van Loan's Q against scipy, and the member stepped by the bank against an independent EKF
(filterpy's ExtendedKalmanFilter with RL's transfer function written here from ekf.cpp at 1cb9533), in
3D and in RL's two_d_mode."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from scipy.linalg import expm

from mm_estimator.core import omnidirectional as om
from mm_estimator.core.kinds import build_model
from mm_estimator.core.member_bank import make_bank

RNG_STATE = np.array(
    [1.0, -2.0, 0.5, 0.2, -0.3, 2.9, 1.5, -0.2, 0.1, 0.05, -0.1, 0.4, 0.3, -0.1, 0.05]
)


def rl_transfer(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """RL's Ekf::predict written from its source: the transfer function A(x) (f = A x) and the Jacobian
    (RL's hand-written one with the ∂yaw/∂pitch term's sign corrected to the derivative of f)."""
    roll, pitch, yaw = x[3], x[4], x[5]
    vx, vy, vz, vp, vyw = x[6], x[7], x[8], x[10], x[11]
    ax, ay, az = x[12], x[13], x[14]
    sp, cp = math.sin(pitch), math.cos(pitch)
    cpi = 1.0 / cp
    tp = sp * cpi
    sr, cr, sy, cy = math.sin(roll), math.cos(roll), math.sin(yaw), math.cos(yaw)
    A = np.eye(15)
    A[0, 6] = cy * cp * dt
    A[0, 7] = (cy * sp * sr - sy * cr) * dt
    A[0, 8] = (cy * sp * cr + sy * sr) * dt
    A[1, 6] = sy * cp * dt
    A[1, 7] = (sy * sp * sr + cy * cr) * dt
    A[1, 8] = (sy * sp * cr - cy * sr) * dt
    A[2, 6] = -sp * dt
    A[2, 7] = cp * sr * dt
    A[2, 8] = cp * cr * dt
    for i in range(3):
        for k in range(3):
            A[i, 12 + k] = 0.5 * A[i, 6 + k] * dt
    A[3, 9] = dt
    A[3, 10] = sr * tp * dt
    A[3, 11] = cr * tp * dt
    A[4, 10] = cr * dt
    A[4, 11] = -sr * dt
    A[5, 10] = sr * cpi * dt
    A[5, 11] = cr * cpi * dt
    A[6, 12] = A[7, 13] = A[8, 14] = dt
    h = 0.5 * dt * dt
    J = A.copy()

    def lin(xc, yc, zc):
        return (xc * vx + yc * vy + zc * vz) * dt + (xc * ax + yc * ay + zc * az) * h

    J[0, 3] = lin(0.0, cy * sp * cr + sy * sr, -cy * sp * sr + sy * cr)
    J[0, 4] = lin(-cy * sp, cy * cp * sr, cy * cp * cr)
    J[0, 5] = lin(-sy * cp, -sy * sp * sr - cy * cr, -sy * sp * cr + cy * sr)
    J[1, 3] = lin(0.0, sy * sp * cr - cy * sr, -sy * sp * sr - cy * cr)
    J[1, 4] = lin(-sy * sp, sy * cp * sr, sy * cp * cr)
    J[1, 5] = lin(cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr)
    J[2, 3] = lin(0.0, cp * cr, -cp * sr)
    J[2, 4] = lin(-cp, -sp * sr, -sp * cr)
    J[3, 3] = 1.0 + (cr * tp * vp - sr * tp * vyw) * dt
    J[3, 4] = (cpi * cpi * sr * vp + cpi * cpi * cr * vyw) * dt
    J[4, 3] = (-sr * vp - cr * vyw) * dt
    J[5, 3] = (cr * cpi * vp - sr * cpi * vyw) * dt
    J[5, 4] = (sr * tp * cpi * vp + cr * tp * cpi * vyw) * dt  # RL: − cr tp cpi vyaw
    return A, J


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _numeric_jacobian(fn, x, eps=1e-6):
    cols = []
    for i in range(len(x)):
        a, b = x.copy(), x.copy()
        a[i] += eps
        b[i] -= eps
        cols.append((fn(a) - fn(b)) / (2 * eps))
    return np.array(cols).T


def _model(form='rl', Q=None):
    Q = om.RL_DEFAULT_NOISE if Q is None else Q
    return build_model('rl', 'omnidirectional', {'process_noise': Q, 'noise_form': form})


@pytest.mark.parametrize('seed', range(5))
def test_jacobian_equals_central_differences(seed):
    rng = np.random.default_rng(seed)
    x = RNG_STATE + rng.normal(0, 0.3, 15)
    m = _model()
    T = 0.07
    _, F, _ = m.step(x, T)

    def f(s):
        out = m.step(s, T)[0]
        out[3:6] = x[3:6] + _wrap(out[3:6] - x[3:6])  # no wrap inside the difference
        return out

    assert np.abs(F - _numeric_jacobian(f, x)).max() < 1e-8
    # RL's f (A x) is ours, and its Jacobian with the corrected term is ours
    A, J = rl_transfer(x, T)
    want = A @ x
    want[3:6] = _wrap(want[3:6])
    assert np.abs(m.step(x, T)[0] - want).max() < 1e-12
    assert np.abs(F - J).max() < 1e-12


def test_rl_hand_jacobian_differs_only_in_dyaw_dpitch():
    x = RNG_STATE.copy()
    T = 0.1
    _, F, _ = _model().step(x, T)
    r, p = x[3], x[4]
    rl_term = (math.sin(r) * math.tan(p) / math.cos(p) * x[10]
               - math.cos(r) * math.tan(p) / math.cos(p) * x[11]) * T  # fmt: skip
    assert abs(F[5, 4] - rl_term) > 1e-3  # RL's sign on the vyaw term is not the derivative
    A, J = rl_transfer(x, T)
    J[5, 4] = rl_term
    diff = np.argwhere(np.abs(F - J) > 1e-12)
    assert diff.tolist() == [[5, 4]]


def test_rl_noise_is_the_configured_matrix_times_dt():
    rng = np.random.default_rng(3)
    B = rng.normal(size=(15, 15)) * 0.1
    Qc = B @ B.T
    _, _, Q = _model('rl', tuple(Qc.reshape(-1))).step(RNG_STATE, 0.04)
    assert np.abs(Q - 0.04 * Qc).max() < 1e-15


def test_van_loan_noise_is_the_exact_integral():
    rng = np.random.default_rng(4)
    B = rng.normal(size=(15, 15)) * 0.1
    Qc = B @ B.T
    T = 0.3
    _, _, Q = _model('van_loan', tuple(Qc.reshape(-1))).step(RNG_STATE, T)
    _, J1 = rl_transfer(RNG_STATE, 1.0)
    # the continuous Jacobian: the part of f linear in T (the T²/2 a terms are second order)
    A = J1 - np.eye(15)
    for i in range(3):
        A[i, 12:15] = 0.0
        A[i, 3:6] = _numeric_jacobian(
            lambda s: om.rpy_rotation(s[3], s[4], s[5]) @ s[6:9], RNG_STATE
        )[i, 3:6]
    M = np.zeros((30, 30))
    M[:15, :15], M[:15, 15:], M[15:, 15:] = -A * T, Qc * T, A.T * T
    G = expm(M)
    want = G[15:, 15:].T @ G[:15, 15:]
    assert np.abs(Q - want).max() < 1e-9 * np.abs(want).max()  # the test's A: central differences
    assert np.linalg.eigvalsh(Q).min() > 0


def test_bad_process_noise_names_the_parameter():
    with pytest.raises(ValueError, match='process_noise'):
        _model('rl', (0.1,) * 14)
    with pytest.raises(ValueError, match='process_noise'):
        _model('rl', (-0.1,) * 15)
    with pytest.raises(ValueError, match='noise_form'):
        build_model('rl', 'omnidirectional', {'noise_form': 'euler'})


# ----------------------------------------------------------------------------- against filterpy

KINDS = (  # every measurement kind RL fuses: state names measured directly
    ('x', 'y', 'z', 'roll', 'pitch', 'yaw'),  # a pose
    ('vx', 'vy', 'vz', 'vroll', 'vpitch', 'vyaw'),  # a twist / body velocities
    ('roll', 'pitch', 'yaw'),  # Imu orientation
    ('vroll', 'vpitch', 'vyaw'),  # Imu angular velocity
    ('ax', 'ay', 'az'),  # Imu linear acceleration (gravity removed)
    ('vx', 'vy', 'vyaw'),  # a 2D odometry
)


def _data(steps, seed):
    rng = np.random.default_rng(seed)
    t = 1_000_000_000
    out = []
    for k in range(steps):
        t += int(rng.integers(5, 40)) * 1_000_000
        states = KINDS[k % len(KINDS)]
        m = len(states)
        B = rng.normal(size=(m, m)) * 0.05
        R = B @ B.T + 0.01 * np.eye(m)
        base = {'x': 0.02 * k, 'yaw': 3.1, 'vx': 1.0, 'vyaw': 0.3, 'roll': 0.1, 'pitch': -0.2}
        z = np.array([base.get(s, 0.1) + rng.normal(0, 0.1) for s in states])
        out.append((t, states, z, R))
    return out


class _RLEKF(ExtendedKalmanFilter):
    """filterpy's EKF with RL's x ← A(x) x and angles wrapped."""

    dt = 0.0

    def predict_x(self, u=0):
        A, _ = rl_transfer(self.x, self.dt)
        self.x = A @ self.x
        self.x[3:6] = _wrap(self.x[3:6])


def _residual(states):
    ang = np.array([s in ('roll', 'pitch', 'yaw') for s in states])

    def res(a, b):
        d = np.asarray(a, float) - np.asarray(b, float)
        d[ang] = _wrap(d[ang])
        return d

    return res


@pytest.mark.parametrize('two_d', [False, True], ids=['3d', '2d'])
@pytest.mark.parametrize('form', ['rl', 'van_loan'])
def test_member_equals_independent_ekf(two_d, form):
    rng = np.random.default_rng(7)
    B = rng.normal(size=(15, 15)) * 0.05
    Qc = B @ B.T + np.diag(om.RL_DEFAULT_NOISE)
    x0 = RNG_STATE.copy()
    P0 = 0.1 * np.eye(15) + 0.01 * (B @ B.T)
    model = _model(form, tuple(Qc.reshape(-1))).with_initial(x0, P0, False)
    bank = make_bank([model], np.array([1.0]), om.STATES)
    ref = _RLEKF(15, 3)
    ref.x, ref.P = x0.copy(), P0.copy()
    last = None
    for t, states, z, R in _data(300, 8):
        if two_d:
            states, z, R = om.force_two_d(states, z, R)
        dt = 0.0 if last is None else (t - last) * 1e-9
        last = t
        if dt > 0:
            _, F, Q = model.step(ref.x, dt)
            _, J = rl_transfer(ref.x, dt)
            assert np.abs(F - J).max() < 1e-12
            ref.F = J
            ref.Q = Qc * dt if form == 'rl' else Q
            ref.dt = dt
            ref.predict()
        idx = [om.STATES.index(s) for s in states]
        H = np.zeros((len(idx), 15))
        H[range(len(idx)), idx] = 1.0
        ref.update(z, lambda s, H=H: H, lambda s, H=H: H @ s, R=R, residual=_residual(states))
        ref.x[3:6] = _wrap(ref.x[3:6])
        ref.P = 0.5 * (ref.P + ref.P.T)
        angle = np.array([s in ('roll', 'pitch', 'yaw') for s in states])
        step = bank.step(t, bank.measurement_indices(states), z, R, angle)
        assert step.status == 'updated'
        mean, cov = bank.fused()
        scale = max(1.0, np.abs(ref.P).max())
        assert np.abs(_wrap(mean - ref.x)).max() <= 1e-9 * max(1.0, np.abs(ref.x).max())
        assert np.abs(cov - ref.P).max() <= 1e-9 * scale
    if two_d:
        for s in om.TWO_D_STATES:
            assert abs(mean[om.STATES.index(s)]) < 1e-2


def test_force_two_d_replaces_the_3d_rows_by_zeros():
    states = ('x', 'z', 'roll', 'yaw')
    R = np.array(
        [[1.0, 0.5, 0.1, 0.0], [0.5, 2.0, 0.0, 0.0], [0.1, 0.0, 3.0, 0.2], [0.0, 0.0, 0.2, 4.0]]
    )
    s, z, R2 = om.force_two_d(states, np.array([1.0, 2.0, 3.0, 4.0]), R)
    assert s == ('x', 'yaw') + om.TWO_D_STATES
    assert z.tolist() == [1.0, 4.0] + [0.0] * 7
    assert R2[:2, :2].tolist() == [[1.0, 0.0], [0.0, 4.0]]
    assert (R2[2:, 2:] == om.TWO_D_VARIANCE * np.eye(7)).all() and not R2[:2, 2:].any()


def test_imm_of_identical_members_equals_the_single_member():
    """The IMM interaction across two identical omnidirectional members leaves the estimate that of one."""
    x0, P0 = RNG_STATE.copy(), 0.1 * np.eye(15)
    one = _model().with_initial(x0, P0, False)
    twin = build_model('twin', 'omnidirectional', {}).with_initial(x0, P0, False)
    single = make_bank([one], np.array([1.0]), om.STATES)
    rates = np.array([[-0.1, 0.1], [0.2, -0.2]])
    imm = make_bank([one, twin], np.array([0.5, 0.5]), om.STATES, 'imm', 1e-3,
                    transition_rates=rates)  # fmt: skip
    for t, states, z, R in _data(200, 9):
        angle = np.array([s in ('roll', 'pitch', 'yaw') for s in states])
        for bank in (single, imm):
            assert bank.step(t, bank.measurement_indices(states), z, R, angle).status == 'updated'
        (m1, P1), (m2, P2) = single.fused(), imm.fused()
        assert np.abs(_wrap(m1 - m2)).max() < 1e-9 and np.abs(P1 - P2).max() < 1e-9
