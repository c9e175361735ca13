"""Per-axis q of the kinematic kinds: `q: [qx, qy, qz]`, Q = blockdiag_a(q_a Q_1), equal to Van Loan's."""

from __future__ import annotations

import numpy as np
import pytest
from test_switching import _config_with

from mm_estimator.config.params import ConfigError
from mm_estimator.core.kinds import build_model
from mm_estimator.core.models import van_loan


@pytest.mark.parametrize(
    'kind', ['constant_position', 'constant_velocity', 'constant_acceleration']
)
def test_per_axis_q_equals_van_loan(kind):
    order = {'constant_position': 1, 'constant_velocity': 2, 'constant_acceleration': 3}[kind]
    qs = [0.7, 0.2, 0.02]
    m = build_model(kind, kind, {'axes': ('x', 'y', 'z'), 'q': qs})
    A = np.zeros((m.dim, m.dim))
    for d in range(order - 1):
        A[d * 3 : (d + 1) * 3, (d + 1) * 3 : (d + 2) * 3] = np.eye(3)
    Qc = np.zeros((m.dim, m.dim))
    Qc[-3:, -3:] = np.diag(qs)
    for dt in (1e-3, 0.37, 10.0):
        F, Q = m.discretise(dt)
        F_vl, Q_vl = van_loan(A, Qc, dt)
        np.testing.assert_allclose(F, F_vl, rtol=1e-12, atol=1e-14 * np.abs(F_vl).max())
        np.testing.assert_allclose(Q, Q_vl, rtol=1e-10, atol=1e-13 * np.abs(Q_vl).max())
    same = build_model(kind, kind, {'axes': ('x', 'y', 'z'), 'q': [0.7] * 3}).discretise(0.3)
    np.testing.assert_allclose(
        same[1], build_model(kind, kind, {'axes': ('x', 'y', 'z'), 'q': 0.7}).discretise(0.3)[1]
    )


def test_per_axis_q_in_the_parameters_file():
    cfg = _config_with({'model.b.q': [0.5], 'mean_sojourn_times': [1.0, 1.0]})
    assert cfg.models[1].spec['q'] == (0.5,)
    with pytest.raises(ConfigError, match=r'model b .*q has 2 entries; give one for all axes'):
        _config_with({'model.b.q': [0.5, 0.1], 'mean_sojourn_times': [1.0, 1.0]})
    with pytest.raises(ConfigError, match=r'parameter model.b.q must be >= 0'):
        _config_with({'model.b.q': [-0.5], 'mean_sojourn_times': [1.0, 1.0]})
    with pytest.raises(ConfigError, match=r'model.b.q must be a finite number or a list'):
        _config_with({'model.b.q': 'big', 'mean_sojourn_times': [1.0, 1.0]})
