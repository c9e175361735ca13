"""fit: the q of kinematic kinds (one, or per axis) and the variances of rotate_by measurements."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mm_estimator.config.params import load_params_file, parse_config
from mm_estimator.core.models import kinematic_fq
from mm_estimator.io.bagio import TYPESTORE, BagWriter
from mm_estimator.offline.fit import fit_bag, fitted_parameters, log_likelihood, prepare

ROOT = Path(__file__).resolve().parents[1]
Q_TRUE = (0.05, 0.4)
SIGMA = 0.2


@pytest.fixture(scope='module')
def cv_bag(tmp_path_factory) -> Path:
    """A constant-velocity target with acceleration PSDs 0.05 (x) and 0.4 (y), positions at 10 Hz."""
    path = tmp_path_factory.mktemp('fit') / 'cv'
    rng = np.random.default_rng(5)
    T = TYPESTORE.types
    dt = 0.1
    F, Q = kinematic_fq(2, 1.0, dt)
    x = np.zeros((2, 2))  # axis, (position, velocity)
    w = BagWriter(path, {'/p': 'geometry_msgs/msg/PointStamped'})
    for k in range(1, 3001):
        for a, q in enumerate(Q_TRUE):
            x[a] = F @ x[a] + np.linalg.cholesky(q * Q) @ rng.standard_normal(2)
        t_ns = 10**18 + k * 100_000_000
        sec, ns = divmod(t_ns, 10**9)
        z = x[:, 0] + SIGMA * rng.standard_normal(2)
        w.write(
            '/p',
            t_ns,
            T['geometry_msgs/msg/PointStamped'](
                header=T['std_msgs/msg/Header'](
                    stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=ns), frame_id='odom'
                ),
                point=T['geometry_msgs/msg/Point'](x=float(z[0]), y=float(z[1]), z=0.0),
            ),
        )
    w.close()
    return path


def cv_config(q):
    return parse_config(
        {
            'state': ['x', 'y', 'vx', 'vy'],
            'mode': 'static',
            'models': ['cv'],
            'model.cv.kind': 'constant_velocity',
            'model.cv.axes': ['x', 'y'],
            'model.cv.q': q,
            'model.cv.initial_covariance': [100.0, 100.0, 10.0, 10.0],
            'model.cv.initialize_from_first_measurement': True,
            'measurements': ['p'],
            'measurement.p.topic': '/p',
            'measurement.p.type': 'geometry_msgs/msg/PointStamped',
            'measurement.p.fields': ['point.x', 'point.y'],
            'measurement.p.states': ['x', 'y'],
            'measurement.p.noise': 'variances',
            'measurement.p.variances': [0.1, 0.1],
        }
    )


def test_per_axis_q_and_the_variances_of_a_kinematic_model(cv_bag):
    cfg = cv_config([1.0, 1.0])
    assert prepare(cv_bag, cfg).parameter_names == ('q[x]', 'q[y]')
    res = fit_bag(cv_bag, cfg, ['q[x]', 'q[y]', 'r:p[0]', 'r:p[1]'])
    assert res.converged, res.message
    est = res.estimates
    for name, true in (
        ('q[x]', Q_TRUE[0]),
        ('q[y]', Q_TRUE[1]),
        ('r:p[0]', SIGMA**2),
        ('r:p[1]', SIGMA**2),
    ):
        se = res.std_errors[res.names.index(name)]
        assert abs(est[name] - true) < 3.5 * se, (name, est[name], true, se)
        assert se < 0.5 * true
    flat = fitted_parameters(cfg, res)
    assert flat['model.cv.q'] == pytest.approx([est['q[x]'], est['q[y]']])
    again = prepare(cv_bag, parse_config(flat))
    assert log_likelihood(again) == pytest.approx(res.log_likelihood, rel=1e-9)


def test_one_q_for_all_axes(cv_bag):
    cfg = cv_config(1.0)
    res = fit_bag(cv_bag, cfg, ['q'])
    assert res.converged
    # between the two axes' PSDs, and the fitted file has one q
    assert Q_TRUE[0] < res.estimates['q'] < Q_TRUE[1]
    assert fitted_parameters(cfg, res)['model.cv.q'] == pytest.approx(res.estimates['q'])


def test_variances_of_a_rotated_measurement():
    """two_sensors: the wheel twist is rotated by the IMU's orientation into the world frame; its body-frame
    variances (truth: 0.05² on each axis) are estimated through the per-step rotations, beside the moving
    model's q and the fixes' variances (truth 0.5²)."""
    flat = load_params_file(ROOT / 'config' / 'two_sensors.yaml')
    flat['measurement.wheel.variances'] = [0.01, 0.01, 0.0025]
    cfg = parse_config(flat)
    names = ['q', 'r:wheel[0]', 'r:wheel[1]', 'r:gps[0]', 'r:gps[1]']
    res = fit_bag(ROOT / 'bags' / 'two_sensors', cfg, names, model='moving')
    assert res.converged, res.message
    est = res.estimates
    se = dict(zip(res.names, res.std_errors))
    for name in ('r:wheel[0]', 'r:wheel[1]'):
        # the truth is a unicycle, not a constant velocity: within 25 %
        assert est[name] == pytest.approx(0.0025, rel=0.25), (name, est[name], se[name])
        assert se[name] < 0.1 * est[name]
    for name in ('r:gps[0]', 'r:gps[1]'):
        assert abs(est[name] - 0.25) < 3 * se[name], (name, est[name], se[name])
    fitted = fitted_parameters(cfg, res)
    assert fitted['measurement.wheel.variances'][2] == 0.0025  # not estimated: as configured
