"""The compiled EKF kernel (core/ekf_kernel.py) against the same code run as plain Python (NUMBA_DISABLE_JIT=1)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

BANK = """
import math
import numpy as np
from mm_estimator.core import nonlinear as nl
from mm_estimator.core.member_bank import make_bank
from mm_estimator.core import model_kinds as mk
from mm_estimator.core.kinds import build_model


def bank_run(mode, steps=120, seed=7, compiled=True, first=False, gate=0.0):
    '''A unicycle (gyro bias, vertical), a constant turn and a constant velocity model, stepped with plain,
    derived, combined and angle rows; per step the status, probabilities, the fused mean and covariance.
    ``compiled=False``: every step by the Python combiner; ``first``: states initialised from the first
    measurement of them; ``gate``: the gate, with an outlier every 17 steps.'''
    models = [
        mk.unicycle_model('u', [0.3, 0.05], gyro_bias=True, q_bias=1e-4, vertical=True, q_z=0.01),
        mk.constant_turn_model('t', ('x', 'y'), 0.2, 0.01),
        build_model('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.2}),
    ]
    x0 = ([0, 0, 0.1, 3, 0.2, 0, 0, 0], [0, 0, 3, 0.3, 0.2], [0, 0, 3, 0.3])
    models = [m.with_initial(np.array(x, float), np.eye(m.dim), first) for m, x in zip(models, x0)]
    M = np.array([[0.9, 0.05, 0.05], [0.05, 0.9, 0.05], [0.1, 0.1, 0.8]])
    fused = ('x', 'y', 'vx', 'vy', 'yaw')
    bank = make_bank(models, np.array([0.3, 0.3, 0.4]), fused, mode, 0.02, M if mode == 'imm' else None)
    bank._compiled = bank._compiled and compiled
    rng = np.random.default_rng(seed)
    rows = [('x', 'y'), ('v', 'wz'), ('wz + gyro_bias_z',), ('yaw',), ('vx', 'vy')]
    t = 1_000_000_000
    out = []
    for k in range(steps):
        t += int(rng.integers(10, 60)) * 1_000_000
        r = rows[k % len(rows)]
        z = rng.normal(0, 0.3, len(r)) + np.array([3.0 * k * 0.035 if q in ('x', 'v') else 0.0 for q in r])
        if r == ('yaw',):
            z[0] = math.pi - 0.02
        if gate > 0.0 and k % 17 == 16:
            z = z + 100.0
        angle = np.array([q == 'yaw' for q in r])
        res = bank.step(t, bank.measurement_indices(r), z, 0.05 * np.eye(len(r)), angle, gate)
        mean, cov = bank.fused()
        status = ('updated', 'gated', 'initialized').index(res.status)
        out.append(np.concatenate([[status], bank.probabilities, mean, cov.ravel()]))
    return np.array(out)
"""

PLAIN = (
    BANK
    + """
import sys
np.savez(sys.argv[1], floored=bank_run('floored'), imm=bank_run('imm'))
"""
)


def test_plain_python_ekf_kernel_equals_the_compiled_one(tmp_path):
    """A bank of EKF members (unicycle, constant_turn) and a linear model, floored and imm, 120 steps:
    the EKF kernel interpreted by Python gives what the compiled one gives."""
    out = tmp_path / 'plain.npz'
    env = dict(os.environ, NUMBA_DISABLE_JIT='1')
    subprocess.run([sys.executable, '-c', PLAIN, str(out)], check=True, env=env, timeout=600)
    plain = np.load(out)
    scope: dict = {}
    exec(BANK, scope)  # noqa: S102  the same code, compiled kernels
    for mode in ('floored', 'imm'):
        compiled = scope['bank_run'](mode)
        assert (compiled[:, 0] == 0).all()  # every step updated
        np.testing.assert_allclose(compiled, plain[mode], rtol=1e-12, atol=1e-12, err_msg=mode)


def test_one_call_bank_step_equals_the_python_combiner():
    """ekf_kernel.bank_step (one call per step) against AugmentedBank's Python step (the members'
    compiled predict and update, mixing, Bayes and fusion in Python), with states initialised from the
    first measurement (those steps take the Python step in both) and gated outliers."""
    scope: dict = {}
    exec(BANK, scope)  # noqa: S102
    run = scope['bank_run']
    for mode in ('static', 'floored', 'imm'):
        for first, gate in ((False, 0.0), (True, 6.0)):
            one = run(mode, compiled=True, first=first, gate=gate)
            python = run(mode, compiled=False, first=first, gate=gate)
            np.testing.assert_array_equal(one[:, 0], python[:, 0])
            if gate:
                assert (one[:, 0] == 1).sum() >= 5  # the outliers were gated
            if first:
                assert (one[:, 0] == 2).sum() >= 3  # and states initialised
            scale = np.maximum(1.0, np.abs(python).max(axis=0))
            assert (np.abs(one - python) <= 1e-9 * scale).all(), (mode, first, gate)


def test_views_of_a_workspace_share_its_memory() -> None:
    """view2 / view3 (the kernels' workspace views, made in place in compiled code) equal reshape's views
    of the same slice, C-contiguous, and write into the workspace; a strided array is refused at
    compilation, as reshape refuses it."""
    from numba import njit
    from numba.core.errors import TypingError

    from mm_estimator.core.ekf_kernel import view2, view3

    @njit(cache=False)
    def views(flat: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
        a = view2(flat, 3, 2, 4)
        b = view3(flat, 1, 2, 2, 3)
        a[1, 2] = -1.0
        return a.copy(), b.copy(), a.strides[0], b.strides[1]

    @njit(cache=False)
    def strided(flat: np.ndarray) -> np.ndarray:
        return view2(flat[::2], 0, 2, 2)

    flat = np.arange(20.0)
    a, b, s0, s1 = views(flat)
    want = np.arange(20.0)
    want[3 + 4 + 2] = -1.0
    assert flat[9] == -1.0 and np.array_equal(flat, want)  # written through the view
    assert np.array_equal(a, want[3:11].reshape(2, 4))
    assert np.array_equal(b, want[1:13].reshape(2, 2, 3))
    assert (s0, s1) == (32, 24)
    assert np.array_equal(view2(want, 3, 2, 4), a)  # plain Python: reshape
    with pytest.raises(TypingError, match='contiguous'):  # never a wrong view of a strided array
        strided(np.arange(10.0))


def test_a_view_past_its_workspace_is_refused() -> None:
    """The in-place view checks its bounds (the intrinsic checks nothing): a view that would run past the
    workspace, or start before it, raises IndexError rather than reading memory that is not its own."""
    from numba import njit

    from mm_estimator.core.ekf_kernel import view2, view3

    @njit(cache=False)
    def last(flat: np.ndarray, o: int) -> float:
        return view2(flat, o, 2, 4)[1, 3] + view3(flat, 0, 1, 2, 2)[0, 1, 1]

    flat = np.arange(20.0)
    assert last(flat, 12) == 19.0 + 3.0  # the view that ends at the workspace's end
    for o in (13, -1):
        with pytest.raises(IndexError, match='past its workspace'):
            last(flat, o)
