"""IMM switching in time: a generator Λ (or mean sojourn times) and M(dt) = e^{Λ dt} per step."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from test_bank import FUSED, Oracle, close, data, make_models

from mm_estimator.config.params import ConfigError, parse_config
from mm_estimator.core.bank import FilterBank
from mm_estimator.core.kinds import build_model
from mm_estimator.core.switching import (
    MarkovSwitching,
    generator_from_sojourn_times,
    generator_problem,
)

RATES = np.array(
    [[-0.5, 0.2, 0.2, 0.1], [0.3, -0.6, 0.1, 0.2], [0.1, 0.1, -0.2, 0.0], [1, 0, 0, -1]]
)


def test_generator_checks_and_sojourn_times():
    assert generator_problem(RATES) == ''
    assert 'must be >= 0' in generator_problem(np.array([[0.1, -0.1], [0.2, -0.2]]))
    assert 'sum to 0' in generator_problem(np.array([[-0.1, 0.2], [0.2, -0.2]]))
    L = generator_from_sojourn_times([2.0, 4.0, 8.0])
    assert np.allclose(L.sum(axis=1), 0.0)
    assert np.allclose(-1.0 / np.diag(L), [2.0, 4.0, 8.0])
    assert L[0, 1] == L[0, 2] == 0.25
    with pytest.raises(ValueError, match='positive'):
        generator_from_sojourn_times([1.0, 0.0])


def test_markov_matrix_is_a_semigroup_of_stochastic_matrices():
    sw = MarkovSwitching(RATES)
    a, b = sw.matrix(30_000_000), sw.matrix(70_000_000)
    assert np.allclose(a.sum(axis=1), 1.0, atol=1e-15) and (a >= 0).all()
    assert np.allclose(a @ b, sw.matrix(100_000_000), atol=1e-14)
    assert np.array_equal(sw.matrix(0), np.eye(4))
    assert np.allclose(sw.matrix(10**9), scipy.linalg.expm(RATES), atol=1e-15)


def test_imm_with_rates_equals_oracle_with_expm_per_step():
    """The bank with transition_rates is the lecture's IMM with M = e^{Λ dt} at every step (to 1e-9)."""
    models = make_models()
    priors = np.array([0.1, 0.4, 0.3, 0.2])
    bank = FilterBank(models, priors, FUSED, 'imm', 0.0, None, RATES)
    oracle = Oracle(models, priors, 'imm', 0.0, None)
    last = None
    for t, states, z, R in data():
        oracle.M = scipy.linalg.expm(RATES * ((t - (last or t)) * 1e-9))
        last = t
        bank.step(t, bank.measurement_indices(states), z, R)
        oracle.step(t, states, z, R)
        assert close(bank.probabilities, oracle.p)
        mean, cov = bank.fused()
        m2, c2 = oracle.fused()
        assert close(mean, m2) and close(cov, c2)


def _identical_bank(rates=None, matrix=None):
    """Three copies of one model: equal likelihoods, so only the switching moves the probabilities."""
    m = build_model('a', 'constant_velocity', {'axes': ('x',), 'q': 0.1})
    models = [m] * 3
    return FilterBank(
        models, np.array([1.0, 0.0, 0.0]) + 1e-300, ('x',), 'imm', 0.0, matrix, rates
    )


@pytest.mark.parametrize('hz', [10, 50, 100])
def test_switching_per_second_does_not_depend_on_the_rate(hz):
    rates = np.array([[-0.5, 0.3, 0.2], [0.1, -0.1, 0.0], [0.4, 0.4, -0.8]])
    bank = _identical_bank(rates)
    idx = bank.measurement_indices(('x',))
    step_ns = 1_000_000_000 // hz
    for k in range(3 * hz + 1):
        bank.step(1_000_000_000 + k * step_ns, idx, np.zeros(1), np.eye(1))
    expected = np.array([1.0, 0.0, 0.0]) @ scipy.linalg.expm(rates * 3.0)
    assert np.allclose(bank.probabilities, expected, atol=1e-12)


def test_per_step_matrix_depends_on_the_rate():
    """The reason for rates: the same per-measurement matrix at 10 and 50 Hz gives different dwell."""
    M = np.array([[0.95, 0.05, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    out = []
    for hz in (10, 50):
        bank = _identical_bank(matrix=M)
        idx = bank.measurement_indices(('x',))
        for k in range(2 * hz + 1):
            bank.step(1_000_000_000 + k * (10**9 // hz), idx, np.zeros(1), np.eye(1))
        out.append(bank.probabilities[0])
    assert out[0] == pytest.approx(0.95**20) and out[1] == pytest.approx(0.95**100)


def _turning_track(hz, seed):
    """5 m/s straight for 10 s, left turn at 0.3 rad/s for 10 s, straight for 10 s; position fixes with
    noise variance 0.02 hz m² (the same information per second at every rate)."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / hz
    x = np.array([0.0, 0.0, 5.0, 0.0])
    out = []
    for k in range(30 * hz):
        t = k * dt
        w = 0.3 if 10.0 <= t < 20.0 else 0.0
        c, s = math.cos(w * dt), math.sin(w * dt)
        x[:2] += x[2:] * dt
        x[2:] = [c * x[2] - s * x[3], s * x[2] + c * x[3]]
        var = 0.02 * hz
        out.append(
            (1_000_000_000 + round(t * 1e9), x[:2] + rng.normal(scale=math.sqrt(var), size=2), var)
        )
    return out


def _run_track(hz, flat_extra, seed=5):
    flat = {
        'state': ['x', 'y', 'vx', 'vy'],
        'mode': 'imm',
        'min_probability': 0.0,
        'models': ['cv', 'left'],
        'model.cv.kind': 'constant_velocity',
        'model.cv.axes': ['x', 'y'],
        'model.cv.q': 0.05,
        'model.left.kind': 'coordinated_turn',
        'model.left.q': 0.05,
        'model.left.turn_rate': 0.3,
        'measurements': ['fix'],
        'measurement.fix.topic': '/fix',
        'measurement.fix.type': 'geometry_msgs/msg/PointStamped',
        'measurement.fix.fields': ['point.x', 'point.y'],
        'measurement.fix.states': ['x', 'y'],
        'measurement.fix.noise': 'variances',
        'measurement.fix.variances': [1.0, 1.0],
        **flat_extra,
    }
    for name in ('cv', 'left'):
        flat[f'model.{name}.initial_state'] = [0.0, 0.0, 5.0, 0.0]
        flat[f'model.{name}.initial_covariance'] = [1.0, 1.0, 1.0, 1.0]
    cfg = parse_config(flat)
    bank = FilterBank(
        cfg.models, cfg.priors, cfg.state, 'imm', 0.0, cfg.transition_matrix, cfg.transition_rates
    )
    idx = bank.measurement_indices(('x', 'y'))
    p_left = {}
    for t, z, var in _turning_track(hz, seed):
        bank.step(t, idx, z, var * np.eye(2))
        p_left[t] = bank.probabilities[1]
    return p_left


@pytest.mark.parametrize('seed', [5, 6, 7])
def test_same_motion_at_10_and_50_hz_switches_alike(seed):
    """Mean sojourn times 20 s (straight) and 10 s (turning): at the common stamps (10 Hz, after the
    first 6 s) the most probable model agrees, and the detected turn agrees to 0.5 s."""
    extra = {'mean_sojourn_times': [20.0, 10.0]}
    slow, fast = _run_track(10, extra, seed), _run_track(50, extra, seed)
    common = [t for t in sorted(slow) if t >= 7_000_000_000]
    agree = np.mean([(slow[t] > 0.5) == (fast[t] > 0.5) for t in common])
    assert agree > 0.95, agree

    def turn_interval(p):
        on = [t for t in common if p[t] > 0.5]
        return (on[0] - 1e9) * 1e-9, (on[-1] - 1e9) * 1e-9

    (a0, a1), (b0, b1) = turn_interval(slow), turn_interval(fast)
    assert 10.0 < a0 < 12.0 and 20.0 < a1 < 22.0, (a0, a1)
    assert abs(a0 - b0) < 0.5 and abs(a1 - b1) < 0.5, (a0, a1, b0, b1)


def test_switching_parameters_are_checked():
    base = {'transition_rates': [-0.1, 0.1, 0.2, -0.2]}
    rates = _config_with(base).transition_rates
    assert np.allclose(rates, [[-0.1, 0.1], [0.2, -0.2]])
    with pytest.raises(ConfigError, match='transition_rates .* rows must sum to 0'):
        _config_with({'transition_rates': [-0.1, 0.2, 0.2, -0.2]})
    with pytest.raises(ConfigError, match='transition_rates .* >= 0'):
        _config_with({'transition_rates': [0.1, -0.1, 0.2, -0.2]})
    with pytest.raises(ConfigError, match='exactly one of'):
        _config_with(
            {'transition_rates': [-0.1, 0.1, 0.2, -0.2], 'mean_sojourn_times': [1.0, 2.0]}
        )
    with pytest.raises(ConfigError, match='mean_sojourn_times has 3 entries'):
        _config_with({'mean_sojourn_times': [1.0, 2.0, 3.0]})
    with pytest.raises(ConfigError, match='mean_sojourn_times must be positive'):
        _config_with({'mean_sojourn_times': [1.0, -2.0]})


def _config_with(extra):
    flat = {
        'state': ['x'],
        'mode': 'imm',
        'min_probability': 0.0,
        'models': ['a', 'b'],
        'model.a.kind': 'constant_position',
        'model.a.q': 1.0,
        'model.b.kind': 'constant_velocity',
        'model.b.q': 1.0,
        'measurements': ['m'],
        'measurement.m.topic': '/m',
        'measurement.m.type': 'geometry_msgs/msg/PointStamped',
        'measurement.m.fields': ['point.x'],
        'measurement.m.states': ['x'],
        'measurement.m.noise': 'variances',
        'measurement.m.variances': [1.0],
        **extra,
    }
    return parse_config(flat)
