"""Maximum-likelihood parameter estimation (mm_estimator.offline.fit) on the damper bags and simulated ones.

Truth of the damper scenario: m = 1, k = 4, c = 1.2 (brand_b), q = 1, sigma = 0.05 (variance 0.0025),
dt = 0.05 s.  The damper_drift scenario has c(t) = 1.4 - 0.6 cos(pi t / 120) (0.8 -> 2.0 over 120 s).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mm_estimator.cli import fit as fit_cli
from mm_estimator.config.params import load_config, load_params_file, parse_config
from mm_estimator.io.bagio import TYPESTORE, BagWriter
from mm_estimator.offline import fit
from mm_estimator.offline.replay import replay

ROOT = Path(__file__).resolve().parents[1]
TRUE_C = 1.2


@pytest.fixture(scope='module')
def damper_cfg():
    return load_config(ROOT / 'config' / 'damper.yaml')


@pytest.fixture(scope='module')
def damper_problem(damper_bag: Path, damper_cfg):
    """The damper bag read once for model brand_a (configured c = 0.4, a wrong brand)."""
    return fit.prepare(damper_bag, damper_cfg, 'brand_a')


@pytest.fixture(scope='module')
def damper_fit(damper_problem):
    """c fitted from the wrong brand's value, compared with c fixed at that value (0.4)."""
    return fit.fit_problem(damper_problem, ['c'], compare=[])


# ----------------------------------------------------------------------------- the likelihood itself


def _damper_flat(topic: str = '/damper/position') -> dict:
    flat = load_params_file(ROOT / 'config' / 'damper.yaml')
    flat = {
        k: v for k, v in flat.items() if not k.startswith(('model.brand_a.', 'model.brand_c.'))
    }
    flat['models'] = ['brand_b']
    flat['model.brand_b.prior'] = 1.0
    flat['measurement.position.topic'] = topic
    return flat


def _write_irregular_bag(path: Path, seed: int = 3, n: int = 150) -> tuple[np.ndarray, np.ndarray]:
    """A damper (c = 1.2) sampled at irregular stamps (dt from 0.02 to 0.13 s), as PointStamped."""
    rng = np.random.default_rng(seed)
    A = np.array([[0.0, 1.0], [-4.0, -TRUE_C]])
    Qc = np.diag([0.0, 1.0])
    dts = rng.choice([0.02, 0.04, 0.05, 0.07, 0.13], size=n)
    t_ns = 1_700_000_000 * 10**9 + np.cumsum(np.round(dts * 1e9).astype(np.int64))
    x = np.array([1.0, 0.0])
    z = np.empty(n)
    T = TYPESTORE.types
    with BagWriter(path, {'/damper/position': 'geometry_msgs/msg/PointStamped'}) as w:
        for k in range(n):
            if k:
                F, Q = _exact_fq(A, Qc, (t_ns[k] - t_ns[k - 1]) * 1e-9)
                x = F @ x + np.linalg.cholesky(Q + 1e-15 * np.eye(2)) @ rng.standard_normal(2)
            z[k] = x[0] + 0.05 * rng.standard_normal()
            sec, nsec = divmod(int(t_ns[k]), 10**9)
            header = T['std_msgs/msg/Header'](
                stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec), frame_id='odom'
            )
            msg = T['geometry_msgs/msg/PointStamped'](
                header=header, point=T['geometry_msgs/msg/Point'](x=z[k], y=0.0, z=0.0)
            )
            w.write('/damper/position', int(t_ns[k]), msg)
    return t_ns, z


def _exact_fq(A: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """F = e^{A dt}, Q = ∫_0^dt e^{As} Q_c e^{A^T s} ds by eigendecomposition and 24-point Gauss-Legendre
    quadrature (independent of the Van Loan block exponential the package uses)."""
    lam, V = np.linalg.eig(A)
    Vinv = np.linalg.inv(V)

    def expm(s: float) -> np.ndarray:
        return (V @ np.diag(np.exp(lam * s)) @ Vinv).real

    nodes, weights = np.polynomial.legendre.leggauss(24)
    s = 0.5 * dt * (nodes + 1.0)
    Q = 0.5 * dt * sum(w * expm(si) @ Qc @ expm(si).T for si, w in zip(s, weights))
    return expm(dt), 0.5 * (Q + Q.T)


def _reference_log_likelihood(t_ns: np.ndarray, z: np.ndarray, c: float, r: float) -> float:
    """Σ log N(ỹ_k; 0, P^y_k) of a textbook Kalman filter, x0 = [z_0, 0], P0 = diag(r, 1) (first sample initialises)."""
    A = np.array([[0.0, 1.0], [-4.0, -c]])
    Qc = np.diag([0.0, 1.0])
    H = np.array([[1.0, 0.0]])
    x = np.array([z[0], 0.0])
    P = np.diag([r, 1.0])
    L = 0.0
    for k in range(1, len(z)):
        F, Q = _exact_fq(A, Qc, (t_ns[k] - t_ns[k - 1]) * 1e-9)
        x = F @ x
        P = F @ P @ F.T + Q
        S = float((H @ P @ H.T)[0, 0]) + r
        y = z[k] - x[0]
        L += -0.5 * (math.log(2 * math.pi * S) + y * y / S)
        K = (P @ H.T)[:, 0] / S
        x = x + K * y
        P = P - np.outer(K, K) * S
    return L


def test_log_likelihood_is_the_kalman_prediction_error_likelihood_on_irregular_samples(
    tmp_path: Path,
) -> None:
    t_ns, z = _write_irregular_bag(tmp_path / 'irregular')
    problem = fit.prepare(tmp_path / 'irregular', parse_config(_damper_flat()), 'brand_b')
    assert len(problem.steps) == len(z)
    thetas = np.array([[1.2, 0.0025], [0.5, 0.0025], [2.5, 0.01]])
    L, n = problem.log_likelihoods(['c', 'r:position'], thetas)
    assert n == len(z) - 1  # the first measurement initialises, it does not contribute
    for (c, r), value in zip(thetas, L):
        assert value == pytest.approx(_reference_log_likelihood(t_ns, z, c, r), rel=1e-9, abs=1e-7)
    # the single-θ entry point agrees with the batched one
    assert fit.log_likelihood(problem, {'c': 0.5}) == pytest.approx(L[1], rel=1e-12)


# ----------------------------------------------------------------------------- the estimate on the bags


def test_fit_recovers_the_true_damping_from_a_wrong_start(damper_fit, damper_problem) -> None:
    r = damper_fit
    assert r.names == ('c',) and r.converged
    c, se = r.values[0], r.std_errors[0]
    assert 0.05 < se < 0.5
    assert abs(c - TRUE_C) < 2 * se  # within 2 standard errors of the truth
    # the SE matches the likelihood's own curvature: moving one SE away costs 2ΔL ≈ 1 (χ²(1) scale)
    for sign in (-1.0, 1.0):
        drop = 2 * (r.log_likelihood - fit.log_likelihood(damper_problem, {'c': c + sign * se}))
        assert 0.8 < drop < 1.25
    assert r.log_likelihood > r.log_likelihood_start + 5
    assert r.aic == pytest.approx(2 - 2 * r.log_likelihood)
    assert r.bic == pytest.approx(math.log(r.n) - 2 * r.log_likelihood)
    assert r.n == 1199
    # the LR test rejects c fixed at the wrong brand value 0.4
    lr = r.comparison
    assert lr.free == () and lr.fixed == {'c': 0.4} and lr.df == 1
    assert lr.lr == pytest.approx(2 * (r.log_likelihood - r.log_likelihood_start))
    assert lr.p_value < 1e-4


def test_fit_of_a_constant_damping_on_the_drifting_bag_lies_inside_the_drift(
    drift_bag: Path,
) -> None:
    """A constant c fitted to c(t) rising 0.8 -> 2.0 must be a compromise inside [0.8, 2.0]; its ±2 SE
    interval must not contain both ends (the data do tell c apart over that range)."""
    cfg = load_config(ROOT / 'config' / 'damper_drift.yaml')
    r = fit.fit_bag(drift_bag, cfg, ['c'], 'brand_b')
    c, se = r.values[0], r.std_errors[0]
    assert r.converged
    assert 0.8 < c < 2.0
    assert not (c - 2 * se < 0.8 and c + 2 * se > 2.0)
    # the mean damping over the bag, 1.4 (+ 0.6 sin(pi)/pi = 1.4), is within 2 SE
    assert abs(c - 1.4) < 2 * se


def test_standard_errors_agree_with_the_spread_over_seeds(tmp_path: Path, damper_cfg) -> None:
    """Six independent 20 s damper bags: the sample std of ĉ is within a factor 2 of the mean reported SE."""
    from mm_estimator.offline.simulate import simulate

    values, ses = [], []
    for seed in range(101, 107):
        bag = simulate('damper', seed, tmp_path / f'seed{seed}', duration=20.0)
        r = fit.fit_bag(bag, damper_cfg, ['c'], 'brand_b', method='trust-exact')
        assert r.converged
        values.append(r.values[0])
        ses.append(r.std_errors[0])
    spread, mean_se = float(np.std(values, ddof=1)), float(np.mean(ses))
    assert 0.5 < spread / mean_se < 2.0, (values, ses)
    assert abs(np.mean(values) - TRUE_C) < 3 * mean_se / math.sqrt(len(values))


def test_likelihood_ratio_does_not_prefer_a_free_spring_when_the_spring_is_right(
    damper_problem,
) -> None:
    r = fit.fit_problem(damper_problem, ['k', 'c'], compare=['c'])
    lr = r.comparison
    assert lr.free == ('c',) and lr.fixed == {'k': 4.0} and lr.df == 1
    assert lr.nested is not None and lr.nested.names == ('c',)
    assert 0.0 <= lr.lr < 3.84 and lr.p_value > 0.05
    k, se_k = r.values[0], r.std_errors[0]
    assert abs(k - 4.0) < 2 * se_k
    assert r.correlation.shape == (2, 2)
    assert np.allclose(np.diag(r.correlation), 1.0) and np.allclose(r.correlation, r.correlation.T)
    # the nested fit and the full fit agree on c
    assert abs(lr.nested.values[0] - r.values[1]) < 0.2 * r.std_errors[1]
    assert r.aic > lr.nested.aic  # AIC prefers the true (smaller) structure


def test_process_and_measurement_noise_are_estimated(damper_bag: Path) -> None:
    """q through a Q_c expression and the position variance as r:position, with c: all near the truth."""
    flat = load_params_file(ROOT / 'config' / 'damper.yaml')
    flat['model.brand_b.parameter_names'] = ['k', 'm', 'c', 'q']
    flat['model.brand_b.parameter_values'] = [4.0, 1.0, 1.2, 0.5]
    flat['model.brand_b.Q_c'] = ['0', '0', '0', 'q']
    flat['measurement.position.variances'] = [0.01]
    r = fit.fit_bag(
        damper_bag, parse_config(flat), ['c', 'q', 'r:position'], 'brand_b', method='trust-exact'
    )
    assert r.converged
    for value, se, truth in zip(r.values, r.std_errors, (TRUE_C, 1.0, 0.0025)):
        assert abs(value - truth) < 3 * se, r.format()
    assert r.std_errors[2] < 0.0025 * 0.1  # the variance is well determined


def test_fitted_params_file_replays_to_the_same_log_likelihood(
    tmp_path: Path, damper_bag: Path
) -> None:
    out, summary = tmp_path / 'fitted.yaml', tmp_path / 'fit.json'
    parser = argparse.ArgumentParser()
    fit_cli.add_arguments(parser)
    args = parser.parse_args(
        [
            str(damper_bag),
            '--params',
            str(ROOT / 'config' / 'damper.yaml'),
            '--estimate',
            'c,r:position',
            '--model',
            'brand_a',
            '--output',
            str(out),
            '--summary',
            str(summary),
            '--quiet',
        ]
    )
    assert fit_cli.main(args) == 0
    result = json.loads(summary.read_text())
    c_hat, r_hat = result['values']
    cfg = load_config(out)  # parse_config accepts the file unchanged
    brand_a = cfg.models[cfg.model_names.index('brand_a')]
    assert brand_a.spec['parameter_values'][2] == pytest.approx(c_hat)
    assert cfg.measurements[0].variances[0] == pytest.approx(r_hat)
    assert cfg.models[1].spec['parameter_values'][2] == 1.2  # other models untouched
    j = cfg.model_names.index('brand_a')
    total = []
    replay(
        damper_bag,
        cfg,
        on_step=lambda p: (
            total.append(p.step.log_likelihood[j]) if p.step.log_likelihood is not None else None
        ),
    )
    assert sum(total) == pytest.approx(result['log_likelihood'], rel=1e-10)


# ----------------------------------------------------------------------------- bad requests


def test_unknown_parameter_lists_the_known_ones(damper_problem) -> None:
    with pytest.raises(fit.FitError, match=r"unknown parameter 'd'.*'k', 'm', 'c'.*r:position"):
        fit.fit_problem(damper_problem, ['d'])


def test_parameter_that_does_not_enter_the_model(damper_bag: Path) -> None:
    flat = load_params_file(ROOT / 'config' / 'damper.yaml')
    flat['model.brand_b.parameter_names'] = ['k', 'm', 'c', 'mass_of_the_moon']
    flat['model.brand_b.parameter_values'] = [4.0, 1.0, 1.2, 7.3e22]
    with pytest.raises(fit.FitError, match="'mass_of_the_moon' does not enter model brand_b"):
        fit.fit_bag(damper_bag, parse_config(flat), ['mass_of_the_moon'], 'brand_b')


def test_bag_without_the_measured_topic(damper_bag: Path) -> None:
    with pytest.raises(
        fit.FitError, match=r"no messages on the measured topic.*'/elsewhere/position'"
    ):
        fit.fit_bag(damper_bag, parse_config(_damper_flat('/elsewhere/position')), ['c'])


def test_other_bad_requests(damper_problem, damper_bag: Path, damper_cfg) -> None:
    with pytest.raises(fit.FitError, match='strict subset'):
        fit.fit_problem(damper_problem, ['c'], compare=['k'])
    with pytest.raises(fit.FitError, match='one quantity twice'):
        fit.fit_problem(damper_problem, ['r:position', 'r:position[0]'])
    with pytest.raises(fit.FitError, match="unknown model 'brand_z'"):
        fit.prepare(damper_bag, damper_cfg, 'brand_z')
    with pytest.raises(fit.FitError, match='outside its bounds'):
        fit.fit_problem(damper_problem, ['c'], bounds={'c': (1.0, 2.0)})
    cv = parse_config(
        {
            'state': ['x', 'vx'],
            'models': ['cv'],
            'model.cv.kind': 'constant_velocity',
            'model.cv.q': 1.0,
            'measurements': ['position'],
            'measurement.position.topic': '/damper/position',
            'measurement.position.type': 'geometry_msgs/msg/PointStamped',
            'measurement.position.fields': ['point.x'],
            'measurement.position.states': ['x'],
            'measurement.position.noise': 'variances',
            'measurement.position.variances': [0.01],
        }
    )
    # a kinematic kind: its q (issue 14)
    assert fit.prepare(damper_bag, cv).parameter_names == ('q',)
    uni = parse_config(
        {
            'state': ['x', 'y', 'yaw', 'v', 'wz'],
            'models': ['car'],
            'model.car.kind': 'unicycle',
            'model.car.q': [1.0, 1.0],
            'measurements': ['position'],
            'measurement.position.topic': '/damper/position',
            'measurement.position.type': 'geometry_msgs/msg/PointStamped',
            'measurement.position.fields': ['point.x'],
            'measurement.position.states': ['x'],
            'measurement.position.noise': 'variances',
            'measurement.position.variances': [0.01],
        }
    )
    with pytest.raises(fit.FitError, match='no model of kind linear'):
        fit.prepare(damper_bag, uni)


def test_cli_reports_a_bad_request_with_exit_code_2(
    damper_bag: Path, capsys: pytest.CaptureFixture
) -> None:
    parser = argparse.ArgumentParser()
    fit_cli.add_arguments(parser)
    args = parser.parse_args(
        [
            str(damper_bag),
            '--params',
            str(ROOT / 'config' / 'damper.yaml'),
            '--estimate',
            'z',
            '--quiet',
        ]
    )
    assert fit_cli.main(args) == 2
    assert "unknown parameter 'z'" in capsys.readouterr().err
