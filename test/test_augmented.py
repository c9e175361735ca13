"""Parameters as states (mm_estimator.core.augmented_linear, core.member_bank): augmented UKF/EKF, the bank beside fixed models, the schema.

Damper truth: m = 1, k = 4, c = 1.2 (brand_b); damper_drift: c(t) = 1.4 - 0.6 cos(pi t / 120) on
/ground_truth/damping.  The augmented model starts at the wrong brand_a value c = 0.4 with Π = 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.linalg

from mm_estimator.config.params import ConfigError, load_config, load_params_file, parse_config
from mm_estimator.core import augmented_linear as aug
from mm_estimator.core import member_bank as mb
from mm_estimator.core.bank import FilterBank
from mm_estimator.core.models import expm_small
from mm_estimator.io.bagio import iter_bag
from mm_estimator.offline.replay import replay

ROOT = Path(__file__).resolve().parents[1]
TRUE_C = 1.2


def _single(config: str, keep: str, **augmented: Any) -> dict[str, Any]:
    """The config's model ``keep`` alone, turned into kind augmented_linear with the given keys."""
    flat = load_params_file(ROOT / 'config' / config)
    others = [m for m in flat['models'] if m != keep]
    flat = {
        k: v for k, v in flat.items() if not k.startswith(tuple(f'model.{m}.' for m in others))
    }
    flat.update({'models': [keep], f'model.{keep}.prior': 1.0, 'mode': 'static'})
    flat.pop('min_probability', None)
    flat[f'model.{keep}.kind'] = 'augmented_linear'
    flat.update({f'model.{keep}.{k}': v for k, v in augmented.items()})
    return flat


def _truth_damping(bag: Path) -> tuple[np.ndarray, np.ndarray]:
    t, c = [], []
    for _, stamp, msg in iter_bag(bag, {'/ground_truth/damping': 'std_msgs/msg/Float64'}):
        t.append(stamp)
        c.append(msg.data)
    return np.array(t), np.array(c)


@dataclass
class _Track:
    """What replay gives per processed measurement: stamps, probabilities, per augmented model θ̂ and std."""

    stamps_ns: np.ndarray
    probabilities: np.ndarray
    theta: dict[str, np.ndarray]
    theta_std: dict[str, np.ndarray]
    summary: dict


def _track(bag: Path, cfg) -> _Track:
    r = replay(bag, cfg)
    labels = r.extra.get('parameter_labels', [])
    values = r.extra['parameters'] if labels else np.zeros((r.processed, 0))
    theta: dict[str, list[int]] = {}
    for i, label in enumerate(labels):
        theta.setdefault(label.split('.', 1)[0], []).append(i)
    return _Track(
        r.stamps_ns,
        r.probabilities,
        {m: values[:, cols] for m, cols in theta.items()},
        {m: values[:, [len(labels) + c for c in cols]] for m, cols in theta.items()},
        r.summary(),
    )


# ----------------------------------------------------------------------------- building blocks


def test_expm_small_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    for scale in (1e-3, 0.3, 3.0, 40.0):
        A = rng.standard_normal((3, 4, 4)) * scale
        ref = np.stack([scipy.linalg.expm(a) for a in A])
        assert np.abs(expm_small(A) - ref).max() <= 1e-11 * np.abs(ref).max()


def test_parameter_presets_follow_the_lecture() -> None:
    const = aug.parameter_model('c', 'constant', 1.2, 0.5)
    assert const.transition(0.1) == (1.0, 0.0)  # A = 1, Σ = 0
    rw = aug.parameter_model('c', 'random_walk', 1.2, 0.5, noise=0.02)
    assert rw.transition(0.1) == pytest.approx((1.0, 0.002))  # A = 1, Var ν = σ² dt
    bounded = aug.parameter_model('c', 'bounded', 1.2, 0.5, noise=0.02, time_constant=10.0)
    a, s = bounded.transition(0.1)
    assert a == pytest.approx(math.exp(-0.01)) and a < 1.0
    var = 0.0
    for _ in range(20000):  # Var θ_{k+1} = a² Var θ_k + s
        var = a * a * var + s
    assert var == pytest.approx(0.02 * 10.0 / 2.0, rel=1e-6)  # stationary σ² τ / 2
    assert aug.parameter_model('c', 'constant', 0.0).variance == 1.0  # default Π
    assert aug.parameter_model('c', 'constant', -2.0).variance == 4.0


def test_bounded_parameter_reverts_to_its_configured_value() -> None:
    spec = load_config(ROOT / 'config' / 'damper.yaml').models[1].spec
    f = aug.AugmentedFilter(
        spec, ['c'], [aug.parameter_model('c', 'bounded', 1.2, 0.1, 0.01, 5.0)], 'ekf'
    )
    x = f.x.copy()
    x[2] = 2.2
    f.x = x
    for _ in range(100):
        f.predict(0.1)
    assert f.theta[0] - 1.2 == pytest.approx(1.0 * math.exp(-10.0 / 5.0), rel=1e-9)


@pytest.mark.parametrize('method', ['ukf', 'ekf'])
def test_with_a_known_parameter_the_augmented_filter_is_the_kalman_filter(method: str) -> None:
    """Π → 0, constant: [x; c] filtering must reproduce the linear Kalman filter (innovations, P^y, log p)."""
    model = load_config(ROOT / 'config' / 'damper.yaml').models[1]  # brand_b, c = 1.2
    model = model.with_initial(np.array([0.3, -0.2]), np.diag([0.5, 1.0]), False)
    rng = np.random.default_rng(7)
    bank = FilterBank([model], np.ones(1), model.states)
    f = aug.AugmentedFilter(
        model.spec,
        ['c'],
        [aug.parameter_model('c', 'constant', 1.2, 1e-10)],
        method,
        model.initial_state,
        model.initial_covariance,
    )
    R = np.array([[0.0025]])
    t, checked = 0, 0
    for k in range(200):
        dt_ns = int(rng.choice([20, 50, 110])) * 1_000_000
        t += dt_ns
        z = np.array([math.sin(0.7 * t * 1e-9) + 0.05 * rng.standard_normal()])
        ref = bank.step(t, np.array([0]), z, R)
        if k:  # the bank's first step has no time to predict over
            f.predict(dt_ns * 1e-9)
        y, S, ll = f.update(z, R, np.array([0]))
        assert y == pytest.approx(ref.innovation[0], rel=1e-6, abs=1e-9)
        assert S == pytest.approx(ref.innovation_covariance[0], rel=1e-6)
        assert ll == pytest.approx(ref.log_likelihood[0], rel=1e-7, abs=1e-7)
        checked += 1
    assert f.x[:2] == pytest.approx(bank.x[0], rel=1e-5, abs=1e-8)
    assert f.theta[0] == pytest.approx(1.2, abs=1e-6)
    assert checked == 200


# ----------------------------------------------------------------------------- on the bags


@pytest.mark.parametrize('method', ['ukf', 'ekf'])
def test_augmented_filter_converges_to_the_true_damping(damper_bag: Path, method: str) -> None:
    cfg = parse_config(
        _single(
            'damper.yaml',
            'brand_a',
            estimate=['c'],
            filter=method,
            **{'parameter_variance.c': 1.0},
        )
    )
    track = _track(damper_bag, cfg)
    c, sd = track.theta['brand_a'][:, 0], track.theta_std['brand_a'][:, 0]
    assert len(c) == 1200 and c[0] == pytest.approx(0.4, abs=0.05)  # starts at the wrong brand
    assert abs(c[-1] - TRUE_C) < 3 * sd[-1]
    assert sd[-1] < 0.35 and sd[-1] < sd[0]
    assert abs(c[-300:].mean() - TRUE_C) < 0.5
    assert track.summary['parameters']['brand_a.c']['estimate'] == pytest.approx(c[-1])


def test_random_walk_parameter_follows_the_drift(drift_bag: Path) -> None:
    """random_walk (σ² = 0.01 /s) tracks c(t): over the last half its error is much smaller than that of the
    constant preset, the truth stays inside ±2 std, and the estimate rises with the truth."""
    truth_t, truth_c = _truth_damping(drift_bag)
    runs = {}
    for preset, extra in (('random_walk', {'parameter_noise.c': 0.01}), ('constant', {})):
        cfg = parse_config(
            _single(
                'damper_drift.yaml',
                'brand_b',
                estimate=['c'],
                filter='ukf',
                **{'parameter_model.c': preset, 'parameter_variance.c': 1.0},
                **extra,
            )
        )
        track = _track(drift_bag, cfg)
        c, sd = track.theta['brand_b'][:, 0], track.theta_std['brand_b'][:, 0]
        truth = np.interp(track.stamps_ns, truth_t, truth_c)
        half = len(c) // 2
        err = c[half:] - truth[half:]
        runs[preset] = (c, math.sqrt(np.mean(err**2)), np.mean(np.abs(err) < 2 * sd[half:]))
    c, rms, inside = runs['random_walk']
    _, rms_const, inside_const = runs['constant']
    assert rms < 0.45 and rms < 0.75 * rms_const
    assert inside > 0.9 and inside_const < 0.5  # the constant preset is overconfident on a drift
    quarter = len(c) // 4
    assert (
        c[-quarter:].mean() - c[:quarter].mean() > 0.5
    )  # truth rises by about 1.0 between the quarters


def test_bank_with_an_augmented_model_beside_the_brands(damper_bag: Path) -> None:
    """Lecture: the true brand or the augmented model dominate, the wrong brands go to the floor."""
    flat = load_params_file(ROOT / 'config' / 'damper.yaml')
    flat.update(
        {
            'mode': 'floored',
            'min_probability': 0.01,
            'models': ['brand_a', 'brand_b', 'brand_c', 'adaptive'],
        }
    )
    for key in [k for k in flat if k.startswith('model.brand_a.')]:
        flat[key.replace('brand_a', 'adaptive', 1)] = flat[key]
    for name in flat['models']:
        flat[f'model.{name}.prior'] = 0.25
    flat.update(
        {
            'model.adaptive.kind': 'augmented_linear',
            'model.adaptive.estimate': ['c'],
            'model.adaptive.parameter_variance.c': 1.0,
        }
    )
    cfg = parse_config(flat)
    assert isinstance(cfg.models[3], aug.AugmentedModel) and cfg.models[3].estimate == ('c',)
    track = _track(damper_bag, cfg)
    P = track.probabilities
    half = len(P) // 2
    assert np.allclose(P.sum(axis=1), 1.0) and P.min() >= 0.01 - 1e-12
    best = P.argmax(axis=1)
    assert np.mean((best == 1) | (best == 3)) > 0.95  # brand_b or the augmented model
    assert P[half:, [1, 3]].sum(axis=1).mean() > 0.8
    assert P[half:, [0, 2]].sum(axis=1).mean() < 0.15
    assert P[:, 0].min() == pytest.approx(0.01) and P[:, 2].min() == pytest.approx(
        0.01
    )  # at the floor
    c = track.theta['adaptive'][:, 0]
    assert abs(c[-1] - TRUE_C) < 3 * track.theta_std['adaptive'][-1, 0]


def test_augmented_bank_with_a_known_parameter_reproduces_the_filter_bank(
    damper_bag: Path,
) -> None:
    """An augmented brand_b with Π → 0 beside brand_a and brand_c gives the FilterBank's probabilities."""
    cfg = load_config(ROOT / 'config' / 'damper.yaml')
    a, b, c = cfg.models
    adaptive = aug.augmented_model(
        b, ['c'], [aug.parameter_model('c', 'constant', 1.2, 1e-10)], 'ekf'
    )
    priors = np.full(3, 1 / 3)
    ref = FilterBank([a, b, c], priors, cfg.state, 'floored', 0.001)
    bank = mb.make_bank([a, adaptive, c], priors, cfg.state, 'floored', 0.001)
    assert isinstance(bank, mb.AugmentedBank) and bank.state_names == ref.state_names
    idx = bank.measurement_indices(['p'])
    R = np.array([[0.0025]])
    msgs = [
        m
        for _, _, m in iter_bag(damper_bag, {'/damper/position': 'geometry_msgs/msg/PointStamped'})
    ][:400]
    for msg in msgs:
        t = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        z = np.array([msg.point.x])
        r1, r2 = ref.step(t, idx, z, R), bank.step(t, idx, z, R)
        assert r1.status == r2.status
    assert bank.probabilities == pytest.approx(ref.probabilities, abs=1e-6)
    m1, P1 = ref.fused()
    m2, P2 = bank.fused()
    assert m2 == pytest.approx(m1, abs=1e-7) and P2 == pytest.approx(P1, rel=1e-5)
    assert bank.model_estimate(1)[0] == pytest.approx(ref.model_estimate(1)[0], abs=1e-7)
    assert bank.parameter_estimates()['brand_b']['c'][0] == pytest.approx(1.2, abs=1e-6)


def test_a_gated_measurement_changes_nothing() -> None:
    cfg = load_config(ROOT / 'config' / 'damper.yaml')
    a, b, _ = cfg.models
    adaptive = aug.augmented_model(
        a, ['c'], [aug.parameter_model('c', 'random_walk', 0.4, 1.0, 0.01)]
    )
    bank = mb.AugmentedBank([b, adaptive], np.full(2, 0.5), cfg.state, 'floored', 0.01)
    idx, R = bank.measurement_indices(['p']), np.array([[0.0025]])
    for k in range(1, 40):
        bank.step(k * 50_000_000, idx, np.array([math.cos(0.1 * k)]), R, gate=5.0)
    before = (
        bank.probabilities.copy(),
        bank.union_estimates(),
        bank.t_ns,
        bank.members[0].filter.P.copy(),
    )
    res = bank.step(40 * 50_000_000, idx, np.array([80.0]), R, gate=5.0)
    assert res.status == 'gated' and res.nis.min() > 25.0
    assert bank.t_ns == before[2]
    assert np.array_equal(bank.probabilities, before[0])
    assert np.array_equal(bank.union_estimates()[0], before[1][0])
    assert np.array_equal(bank.members[0].filter.P, before[3])
    assert (
        bank.step(40 * 50_000_000, idx, np.array([math.cos(4.0)]), R, gate=5.0).status == 'updated'
    )
    with pytest.raises(ValueError, match='mode'):
        mb.AugmentedBank([b, adaptive], np.full(2, 0.5), cfg.state, 'imm', 0.01, np.eye(2))


# ----------------------------------------------------------------------------- the schema


def test_parsed_augmented_model(tmp_path: Path) -> None:
    cfg = parse_config(
        _single(
            'damper.yaml',
            'brand_b',
            estimate=['c', 'k'],
            filter='ekf',
            **{
                'parameter_model.c': 'bounded',
                'parameter_noise.c': 0.02,
                'parameter_time_constant.c': 30.0,
                'parameter_variance.k': 0.25,
            },
        )
    )
    m = cfg.models[0]
    assert isinstance(m, aug.AugmentedModel) and m.kind == 'augmented_linear' and m.filter == 'ekf'
    assert m.estimate == ('c', 'k') and m.states == ('p', 'v')
    pc, pk = m.parameter_models
    assert (pc.preset, pc.mean, pc.variance, pc.noise, pc.time_constant) == (
        'bounded',
        1.2,
        1.44,
        0.02,
        30.0,
    )
    assert (pk.preset, pk.mean, pk.variance, pk.noise) == ('constant', 4.0, 0.25, 0.0)
    assert m.initialize_from_first_measurement and m.initial_covariance.tolist() == [
        [1.0, 0.0],
        [0.0, 1.0],
    ]
    f = m.new_filter()
    assert f.dim == 4 and f.theta.tolist() == [1.2, 4.0]


@pytest.mark.parametrize(
    'keys, message',
    [
        (
            {'estimate': ['d']},
            r"estimate names 'd', which is not in model.brand_b.parameter_names",
        ),
        ({'estimate': []}, r'estimate must list the parameters'),
        (
            {'estimate': ['c'], 'parameter_model.c': 'wandering'},
            r"parameter_model.c is 'wandering'; allowed",
        ),
        (
            {'estimate': ['c'], 'parameter_model.c': 'random_walk'},
            r'parameter_noise.c: .*noise PSD',
        ),
        (
            {'estimate': ['c'], 'parameter_model.c': 'bounded', 'parameter_noise.c': 0.1},
            r'parameter_time_constant.c: .*time constant',
        ),
        (
            {'estimate': ['c'], 'parameter_time_constant.c': 3.0},
            r'applies to parameter_model bounded',
        ),
        (
            {'estimate': ['c'], 'parameter_noise.k': 0.1},
            r"parameter_noise.k: 'k' is not in model.brand_b.estimate",
        ),
        (
            {'estimate': ['c'], 'parameter_variance.c': -1.0},
            r'parameter_variance.c: .*must be positive',
        ),
        ({'estimate': ['c'], 'filter': 'pf'}, r"filter is 'pf'; allowed: ukf, ekf"),
    ],
)
def test_bad_augmented_parameters_are_named(keys: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_config(_single('damper.yaml', 'brand_b', **keys))


def test_parameter_that_does_not_enter_the_model_cannot_be_estimated() -> None:
    flat = _single('damper.yaml', 'brand_b', estimate=['g'])
    flat['model.brand_b.parameter_names'] = ['k', 'm', 'c', 'g']
    flat['model.brand_b.parameter_values'] = [4.0, 1.0, 1.2, 9.81]
    with pytest.raises(ConfigError, match="'g', which does not enter model.brand_b.A or Q_c"):
        parse_config(flat)


def test_augmented_keys_on_another_kind_and_imm_mode_are_refused() -> None:
    flat = load_params_file(ROOT / 'config' / 'damper.yaml')
    flat['model.brand_a.estimate'] = ['c']
    with pytest.raises(ConfigError, match=r"unknown parameters \['model\.brand_a\.estimate'\]"):
        parse_config(flat)
    flat = _single('damper.yaml', 'brand_b', estimate=['c'])
    flat.update({'mode': 'imm', 'min_probability': 0.01, 'transition_matrix': [1.0]})
    with pytest.raises(ConfigError, match='mode imm is not supported'):
        parse_config(flat)


def test_replay_runs_an_augmented_bank_through_the_estimator(
    damper_bag: Path, tmp_path: Path
) -> None:
    """The Estimator builds an AugmentedBank for augmented models; replay and its output bag work."""
    from mm_estimator.offline.replay import replay

    flat = load_params_file(ROOT / 'config' / 'damper.yaml')
    flat.update(
        {
            'mode': 'floored',
            'min_probability': 0.01,
            'model.brand_b.kind': 'augmented_linear',
            'model.brand_b.estimate': ['c'],
            'model.brand_b.parameter_variance.c': 0.25,
        }
    )
    cfg = parse_config(flat)
    result = replay(damper_bag, cfg, tmp_path / 'out')
    assert result.processed == 1200 and (tmp_path / 'out' / 'metadata.yaml').is_file()
    summary = result.summary()
    assert summary['most_probable_share'][1] > 0.9
    assert np.isfinite(summary['mean_nis']).all()
