"""Measurement-fault hypotheses and adaptive measurement noise (issue 22).

* ``model.<m>.measurement_noise_scale.<meas>``: model j takes s_j R.  The bank equals independent filterpy
  KalmanFilters with the scaled R (and the lecture's Bayes, floor and IMM written plainly) in all three
  modes; the compiled run of a stream equals its steps; an EKF bank's compiled step equals its Python one.
* ``noise: adaptive``: R equals the covariance-matching window formula computed here beside a filterpy
  KalmanFilter.
* On ugv_multipath the bank with GNSS fault hypotheses beats one model with a 3-sigma gate inside the
  multipath episodes (at most half its RMSE) and is no worse outside; it flags each episode within 2 s;
  on the plain ugv bag the hypotheses cost under 1 cm.
"""

from __future__ import annotations

import copy
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.stats import multivariate_normal
from test_bank import FUSED, Oracle, close, data, floor_by_loop, make_models

from mm_estimator.config.params import ConfigError, load_params_file, parse_config
from mm_estimator.core import member_bank
from mm_estimator.core.bank import FilterBank
from mm_estimator.core.noise import matched_noise, scale_probabilities
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import iter_bag
from mm_estimator.offline.replay import process_bag

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'bench'))
import bench_multipath  # noqa: E402

SCALES = np.array([1.0, 25.0, 1.0e4, 0.3])


class ScaledOracle(Oracle):
    """test_bank's oracle (one filterpy KalmanFilter per model) with model j's R = s_j R."""

    def __init__(self, *args: Any, scales: np.ndarray, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.scales = scales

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
            Rj = self.scales[j] * R
            H = np.zeros((2, m.dim))
            for r, s in enumerate(states):
                if s in m.states:
                    H[r, m.states.index(s)] = 1.0
            S = H @ kf.P @ H.T + Rj  # P^y = H P H^T + s_j R
            lik[j] = multivariate_normal(np.zeros(2), S).logpdf(z - H @ kf.x)
            kf.update(z, R=Rj, H=H)
        prior = self.p if self.mode != 'imm' or self.t is None else self.cbar
        w = prior * np.exp(lik - lik.max())
        p = w / w.sum()
        if self.floor > 0:
            p = floor_by_loop(p, self.floor)
        self.p = p
        self.t = t


def _bank_and_oracle(mode: str) -> tuple[FilterBank, ScaledOracle]:
    models = make_models()
    J = len(models)
    priors = np.array([0.1, 0.4, 0.3, 0.2])
    floor = 0.02 if mode != 'static' else 0.0
    M = np.full((J, J), 0.03) + np.eye(J) * (1 - 0.03 * J)
    bank = FilterBank(models, priors, FUSED, mode, floor, M if mode == 'imm' else None)
    return bank, ScaledOracle(models, priors, mode, floor, M, scales=SCALES)


@pytest.mark.parametrize('mode', ['static', 'floored', 'imm'])
def test_scaled_bank_equals_filterpy_oracle(mode):
    bank, oracle = _bank_and_oracle(mode)
    plain, _ = _bank_and_oracle(mode)
    differ = 0.0
    for t, states, z, R in data():
        bank.step(t, bank.measurement_indices(states), z, R, scale=SCALES)
        plain.step(t, plain.measurement_indices(states), z, R)
        oracle.step(t, states, z, R)
        assert close(bank.probabilities, oracle.p), (bank.probabilities, oracle.p)
        mean, cov = bank.fused()
        m2, c2 = oracle.fused()
        assert close(mean, m2) and close(cov, c2)
        differ = max(differ, float(np.abs(plain.probabilities - bank.probabilities).max()))
    assert differ > 0.1  # the scales changed the outcome (else the comparison proves nothing)


@pytest.mark.parametrize('mode', ['static', 'floored', 'imm'])
def test_compiled_run_with_scales_equals_its_steps(mode):
    """FilterBank.run (kernel.run: the replay's batches) takes the scales as FilterBank.step does."""
    fixes = [d for d in data(200, seed=4) if d[1] == ('x', 'y')]
    a, _ = _bank_and_oracle(mode)
    b, _ = _bank_and_oracle(mode)
    idx = a.measurement_indices(('x', 'y'))
    stamps = np.array([f[0] for f in fixes], np.int64)
    Z = np.array([f[2] for f in fixes])
    R = np.array([f[3] for f in fixes])
    count, status, outs = a.run(stamps, idx, Z, R, scale=SCALES)
    assert count == len(fixes)
    for k, (t, _, z, Rk) in enumerate(fixes):
        b.step(t, idx, z, Rk, scale=SCALES)
        np.testing.assert_allclose(outs[k, : b.J], b.probabilities, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)


def _ugv_flat(faults: bool) -> dict[str, Any]:
    """config/ugv.yaml; with ``faults`` two more copies of no_slip taking the GNSS noise x25 and x1e4."""
    flat = load_params_file(ROOT / 'config' / 'ugv.yaml')
    if not faults:
        return flat
    out = dict(flat)
    out['models'] = ['no_slip', 'no_slip_gnss_degraded', 'no_slip_gnss_failed', 'slip']
    for name, s in (('no_slip_gnss_degraded', 25.0), ('no_slip_gnss_failed', 1.0e4)):
        for k, v in flat.items():
            if k.startswith('model.no_slip.'):
                out[k.replace('model.no_slip.', f'model.{name}.')] = v
        out[f'model.{name}.measurement_noise_scale.gnss'] = s
        out[f'model.{name}.prior'] = 0.1
    out['model.no_slip.prior'] = 0.6
    out['mean_sojourn_times'] = [5.0, 5.0, 5.0, 3.0]
    return out


def _final(flat: dict[str, Any], bag: str, seconds: float = math.inf) -> tuple[Any, Any]:
    est, steps = process_bag(ROOT / 'bags' / bag, parse_config(flat))
    last = None
    t0 = None
    for p in steps:
        t0 = p.stamp_ns if t0 is None else t0
        if (p.stamp_ns - t0) * 1e-9 > seconds:
            break
        last = p
    assert last is not None
    return est, last


def test_hypotheses_on_a_healthy_gnss_cost_under_a_centimetre():
    _, plain = _final(_ugv_flat(False), 'ugv')
    _, faults = _final(_ugv_flat(True), 'ugv')
    assert math.hypot(*(plain.mean[:2] - faults.mean[:2])) < 0.01
    assert (
        faults.probabilities[1] + faults.probabilities[2] < 0.15
    )  # the floors, 0.05 each, and a bit


@pytest.mark.parametrize('mode', ['floored', 'imm'])
def test_ekf_bank_compiled_step_with_scales_equals_python_step(mode, monkeypatch):
    """ekf_kernel.bank_step with the scales against AugmentedBank's Python step (filterpy's EKF per member)
    on the ugv_multipath bag's first 8 s (members of three scales)."""
    flat = load_params_file(ROOT / 'config' / 'ugv_multipath.yaml')
    if mode == 'floored':
        flat.pop('mean_sojourn_times')
        flat['mode'], flat['min_probability'] = 'floored', 0.01
    _, fast = _final(copy.deepcopy(flat), 'ugv_multipath', 8.0)
    original = member_bank.AugmentedBank.__init__

    def python_only(self: Any, *args: Any, **kwargs: Any) -> None:
        original(self, *args, **kwargs)
        self._compiled = False

    monkeypatch.setattr(member_bank.AugmentedBank, '__init__', python_only)
    est, slow = _final(copy.deepcopy(flat), 'ugv_multipath', 8.0)
    assert not est.bank._compiled
    np.testing.assert_allclose(fast.probabilities, slow.probabilities, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.mean, slow.mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.covariance, slow.covariance, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    'key,value,says',
    [
        ('model.cv.measurement_noise_scale.fix', 0.0, '>= 1e-06'),
        ('model.cv.measurement_noise_scale.fix', 1e-7, '>= 1e-06'),
        ('model.cv.measurement_noise_scale.fix', 'big', 'finite number'),
        ('model.cv.measurement_noise_scale.gps', 25.0, 'not a configured measurement'),
        ('measurement.fix.adaptive_window', 10, 'noise: adaptive only'),
    ],
)
def test_bad_scales_fail_at_start_up_naming_the_parameter(key, value, says):
    flat = load_params_file(ROOT / 'config' / 'maneuver.yaml')
    flat[key] = value
    with pytest.raises(ConfigError) as err:
        parse_config(flat)
    assert key in str(err.value) and says in str(err.value)


def test_adaptive_bounds_fail_at_start_up():
    flat = load_params_file(ROOT / 'config' / 'maneuver.yaml')
    flat['measurement.fix.noise'] = 'adaptive'
    for key, value in (('adaptive_window', 1), ('adaptive_bound', 1.0)):
        bad = dict(flat, **{f'measurement.fix.{key}': value})
        with pytest.raises(ConfigError, match=f'measurement.fix.{key}'):
            parse_config(bad)


def test_scale_probabilities_sum_the_models_of_each_scale():
    got = scale_probabilities('gnss', (1.0, 25.0, 1e4, 1.0), np.array([0.05, 0.9, 0.03, 0.02]))
    assert got == [('noise scale probabilities', 'gnss x25: 0.90, x1: 0.07, x10000: 0.03')]
    assert scale_probabilities('gnss', (), np.ones(3) / 3) == []


# ----------------------------------------------------------------------------- adaptive noise


def test_adaptive_noise_equals_the_window_formula():
    """One constant-velocity model on the maneuver bag with noise: adaptive (N = 10, b = 4) against a
    filterpy KalmanFilter whose R is computed here: R̂ = (1/N) Σ (ỹ ỹᵀ − H P⁻ Hᵀ) over its last N pre-fit
    innovations, eigenvalues of L⁻¹ R̂ L⁻ᵀ (R_msg = L Lᵀ) clipped to [1/b, b]."""
    flat = load_params_file(ROOT / 'config' / 'maneuver.yaml')
    flat = {
        k: v for k, v in flat.items() if not k.startswith(('model.ct_left.', 'model.ct_right.'))
    }
    N, b = 10, 4.0
    flat.update({'models': ['cv'], 'mode': 'static', 'min_probability': 0.0,
                 'model.cv.prior': 1.0, 'model.cv.initialize_from_first_measurement': False,
                 'model.cv.initial_state': [0.0, 0.0, 10.0, 0.0],
                 'measurement.fix.noise': 'adaptive', 'measurement.fix.adaptive_window': N,
                 'measurement.fix.adaptive_bound': b})  # fmt: skip
    cfg = parse_config(flat)
    est = Estimator(cfg)
    reader = Estimator(cfg)  # reads the messages (z, R_msg) without stepping
    model = cfg.models[0]
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.x, kf.P = model.initial_state.copy(), model.initial_covariance.copy()
    H = np.zeros((2, 4))
    H[0, 0] = H[1, 1] = 1.0
    window: list[np.ndarray] = []
    t_last = None
    clipped = 0
    for topic, _, msg in iter_bag(ROOT / 'bags' / 'maneuver', {'/fix': cfg.measurements[0].type}):
        (m,) = reader.decode(topic, msg)
        (p,) = est.handle(topic, msg)
        if t_last is not None:
            F, Q = model.discretise((m.t_ns - t_last) * 1e-9)
            kf.predict(F=F, Q=Q)
        t_last = m.t_ns
        if len(window) >= N:
            R_hat = sum(window[-N:]) / N
            L = np.linalg.cholesky(m.R)
            A = np.linalg.solve(L, np.linalg.solve(L, R_hat).T)  # L⁻¹ R̂ L⁻ᵀ
            lam, V = np.linalg.eigh(A)
            clipped += int((lam < 1 / b).any() or (lam > b).any())
            R = L @ V @ np.diag(np.clip(lam, 1 / b, b)) @ V.T @ L.T
            np.testing.assert_allclose(matched_noise(m.R, R_hat, b), R, rtol=1e-9, atol=1e-12)
        else:
            R = m.R
        y = m.z - H @ kf.x
        window.append(np.outer(y, y) - H @ kf.P @ H.T)
        kf.update(m.z, R=R, H=H)
        np.testing.assert_allclose(p.mean, kf.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(p.covariance, kf.P, rtol=1e-9, atol=1e-12)
    assert len(window) > 500 and clipped > 0  # the window and the bounds were exercised


# ----------------------------------------------------------------------------- ugv_multipath


@pytest.fixture(scope='module')
def multipath() -> dict[str, dict[str, Any]]:
    flat = load_params_file(ROOT / 'config' / 'ugv_multipath.yaml')
    bag = ROOT / 'bags' / 'ugv_multipath'
    return {
        name: bench_multipath.evaluate(bag, f)
        for name, f in bench_multipath.variants(flat).items()
    }


def test_fault_hypotheses_beat_a_gate_inside_multipath(multipath):
    bank = multipath['bank with fault hypotheses']
    gated = multipath['single, 3-sigma gate']
    assert bank['rmse_inside'] <= 0.5 * gated['rmse_inside'], (bank, gated)
    assert bank['rmse_outside'] <= gated['rmse_outside'], (bank, gated)


def test_each_episode_is_flagged_and_the_rest_is_not(multipath):
    bank = multipath['bank with fault hypotheses']
    assert len(bank['p_fault_start']) == 3
    assert min(bank['p_fault_start']) > 0.8, bank
    assert bank['p_fault_outside'] < 0.1, bank


def test_adaptive_noise_rolls_back_with_late_measurements():
    """The adaptive windows are part of the history's snapshots: the GPS of two_sensors 200 ms late (noise:
    adaptive, and fault hypotheses on it) through an Estimator with a history gives replay's estimates."""
    from test_late_measurements import assert_same, delayed, messages, run  # noqa: PLC0415

    flat = load_params_file(ROOT / 'config' / 'two_sensors.yaml')
    flat['measurement.gps.noise'] = 'adaptive'
    flat['measurement.gps.adaptive_window'] = 5
    flat['model.' + flat['models'][0] + '.measurement_noise_scale.gps'] = 25.0
    cfg = parse_config(flat)
    msgs = messages(cfg)
    want = run(Estimator(cfg), msgs)
    late = delayed(msgs, lambda topic, _: 200_000_000 if topic == '/gps' else 0)
    est = Estimator(cfg, history_length=0.5)
    got = run(est, late)
    assert est.history.rollbacks > 20
    assert_same(got, want)
    # and the adaptation changed the estimates (else the comparison proves nothing)
    plain = run(
        Estimator(parse_config(load_params_file(ROOT / 'config' / 'two_sensors.yaml'))), msgs
    )
    key = max(want)
    assert np.abs(plain[key].mean - want[key].mean).max() > 1e-3


def test_fit_takes_the_fitted_models_noise_scale():
    """mm-estimator fit of a model with measurement_noise_scale s: its likelihood is that of the model
    whose measurement variance is s times the configured one."""
    from mm_estimator.offline import fit  # noqa: PLC0415

    flat = load_params_file(ROOT / 'config' / 'damper.yaml')
    model, meas = flat['models'][0], flat['measurements'][0]
    flat[f'model.{model}.initialize_from_first_measurement'] = False  # P₀ = R would differ
    bag = ROOT / 'bags' / 'damper'
    base = fit.log_likelihood(fit.prepare(bag, parse_config(flat), model))
    scaled = dict(flat, **{f'model.{model}.measurement_noise_scale.{meas}': 4.0})
    got = fit.log_likelihood(fit.prepare(bag, parse_config(scaled), model))
    wider = dict(flat)
    wider[f'measurement.{meas}.variances'] = [
        4.0 * v for v in flat[f'measurement.{meas}.variances']
    ]
    want = fit.log_likelihood(fit.prepare(bag, parse_config(wider), model))
    assert got == pytest.approx(want, rel=1e-9) and abs(got - base) > 1.0
