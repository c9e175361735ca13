"""Tests of the validate command, its report and the online whiteness monitor, on the bundled bags.

No DDS here: validation replays bags offline and the monitor is plain numpy.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mm_estimator.cli import main as cli
from mm_estimator.config.params import (
    ConfigError,
    load_config,
    load_params_file,
    parse_config,
    write_params_file,
)
from mm_estimator.core import whiteness as v
from mm_estimator.core.monitor import MIN_SAMPLES, WhitenessMonitor, diagnostic_values
from mm_estimator.estimator.routing import whiteness_monitor
from mm_estimator.offline import validate
from mm_estimator.offline.validate import Selection, validate_bag

ROOT = Path(__file__).resolve().parents[1]
DAMPER = ROOT / 'bags' / 'damper'
MANEUVER = ROOT / 'bags' / 'maneuver'
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


def run_cli(argv: list[str]) -> int:
    """``mm-estimator validate ...`` through the command line."""
    return cli.main(['validate', *argv])


@pytest.fixture(scope='module')
def damper():
    return validate_bag(DAMPER, load_config(ROOT / 'config' / 'damper.yaml'))


@pytest.fixture(scope='module')
def maneuver_cfg():
    return load_config(ROOT / 'config' / 'maneuver.yaml')


# ----------------------------------------------------------------------------- damper brands


def test_damper_true_brand_white_wrong_brand_rejected(damper):
    assert [c.name for c in damper.model_channels('brand_b')] == ['position.p']
    (b,) = damper.model_channels('brand_b')
    (c,) = damper.model_channels('brand_c')
    assert b.report.n == c.report.n == 1199  # 1200 fixes, the first initialises
    assert damper.verdict('brand_b') is True and not damper.rejected('brand_b')
    assert (
        min(b.report.run.p_value_exact, b.report.box_pierce.p_value, b.report.ljung_box.p_value)
        > 0.2
    )
    # c = 3.0 against the true 1.2: innovations positively correlated over many lags
    assert damper.verdict('brand_c') is False and damper.rejected('brand_c')
    assert c.report.box_pierce.p_value < 1e-6 and c.report.ljung_box.p_value < 1e-6
    assert c.report.acf.rho[1] > 0.08 and 1 in c.report.acf.outside.tolist()
    nis = {n.model: n.test for n in damper.nis}
    assert nis['brand_b'].inside and not nis['brand_c'].inside
    assert nis['brand_b'].mean == pytest.approx(1.0, abs=0.05)


def test_whitened_channel_is_innovation_over_its_std(damper):
    """For a scalar measurement w_k = ỹ_k / sqrt(P^y_k): the whitened series has unit variance."""
    (b,) = damper.model_channels('brand_b')
    assert np.var(b.residual) == pytest.approx(1.0, abs=0.1)
    assert np.all(np.diff(b.t) > 0) and b.t[0] == pytest.approx(0.05)


def test_model_restriction_and_unknown_model():
    cfg = load_config(ROOT / 'config' / 'damper.yaml')
    r = validate_bag(DAMPER, cfg, models=['brand_c'])
    assert r.models == ('brand_c',) and {c.model for c in r.channels} == {'brand_c'}
    assert r.probabilities.shape == (1200, 3)
    with pytest.raises(validate.ValidationError, match='unknown model.*brand_a, brand_b, brand_c'):
        validate_bag(DAMPER, cfg, models=['brand_x'])
    with pytest.raises(validate.ValidationError, match='/no/truth'):
        validate_bag(DAMPER, cfg, selection=Selection(when=('brand_b',), truth_topic='/no/truth'))


# ----------------------------------------------------------------------------- maneuver legs


@pytest.fixture(scope='module')
def maneuver_true_q(tmp_path_factory):
    """config/maneuver.yaml with the truth's q = 0.02 in every model instead of the configured margin 0.1.

    With q = 0.1 the cv filter is too fast for the straight legs: its innovations are negatively
    correlated (rho(1) ~ -0.06, see test_validation.py::test_q_margin_power), which the portmanteau
    test detects on ~500 samples about one time in three, so the true structure is tested with the true q.
    """
    flat = load_params_file(ROOT / 'config' / 'maneuver.yaml')
    for m in ('cv', 'ct_left', 'ct_right'):
        flat[f'model.{m}.q'] = 0.02
    path = tmp_path_factory.mktemp('params') / 'maneuver_true_q.yaml'
    write_params_file(path, flat)
    return path


def test_constant_velocity_rejected_during_turns(maneuver_cfg):
    r = validate_bag(
        MANEUVER, maneuver_cfg, models=['cv'], selection=Selection(when=('ct_left', 'ct_right'))
    )
    chans = r.model_channels('cv')
    assert [c.name for c in chans] == ['fix.x', 'fix.y']
    assert all(c.report.n == 400 for c in chans)  # 5 turns of 8 s at 10 Hz
    assert r.verdict('cv') is False
    for c in chans:
        assert c.report.run.p_value_exact < 1e-10 and c.report.box_pierce.p_value < 1e-10
    assert r.nis[0].test.mean > 2 * r.nis[0].test.upper


def test_true_structure_white_on_its_legs(maneuver_true_q):
    """cv on the straight legs, ct_right in the right turns (3 s after each switch): white; the others not."""
    cfg = load_config(maneuver_true_q)
    straight = validate_bag(
        MANEUVER, cfg, models=['cv', 'ct_left'], selection=Selection(when=('cv',), settle=3.0)
    )
    assert straight.verdict('cv') is True
    assert all(
        c.report.n == 620 and c.report.box_pierce.p_value > 0.2
        for c in straight.model_channels('cv')
    )
    assert straight.nis[0].model == 'cv' and straight.nis[0].test.inside
    assert straight.verdict('ct_left') is False  # a turn model on a straight leg
    right = validate_bag(MANEUVER, cfg, selection=Selection(when=('ct_right',), settle=3.0))
    assert right.verdict('ct_right') is True
    assert right.verdict('cv') is False and right.verdict('ct_left') is False
    # without settling, the turn's error carried into the straight legs makes cv fail too
    unsettled = validate_bag(MANEUVER, cfg, models=['cv'], selection=Selection(when=('cv',)))
    assert unsettled.verdict('cv') is False


def test_single_model_static_variant(tmp_path):
    """A one-model configuration (cv only, mode static): white on the first straight leg, not in the turn."""
    flat = load_params_file(ROOT / 'config' / 'maneuver.yaml')
    flat = {
        k: v for k, v in flat.items() if not k.startswith(('model.ct_left.', 'model.ct_right.'))
    }
    flat.update({'models': ['cv'], 'mode': 'static', 'model.cv.prior': 1.0, 'model.cv.q': 0.02})
    flat.pop('min_probability', None)
    path = tmp_path / 'cv_only.yaml'
    write_params_file(path, flat)
    cfg = load_config(path)
    assert cfg.model_names == ('cv',) and cfg.mode == 'static'
    straight = validate_bag(MANEUVER, cfg, selection=Selection(start=0.0, end=15.0))
    assert straight.verdict('cv') is True
    assert all(c.report.n == 149 for c in straight.channels)  # 150 fixes, the first initialises
    first_turn = validate_bag(MANEUVER, cfg, selection=Selection(start=15.05, end=23.05))
    assert first_turn.verdict('cv') is False
    assert all(c.report.n == 80 for c in first_turn.channels)


def test_bonferroni_level(maneuver_true_q):
    r = validate_bag(
        MANEUVER,
        load_config(maneuver_true_q),
        models=['cv'],
        bonferroni=True,
        selection=Selection(when=('cv',), settle=3.0),
    )
    assert all(
        c.level == pytest.approx(0.05 / 6) and c.report.level == pytest.approx(0.05 / 6)
        for c in r.channels
    )
    assert r.verdict('cv') is True


# ----------------------------------------------------------------------------- command, report, JSON


def _check_png(path: Path) -> None:
    import matplotlib.image

    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and len(data) > 10_000, path
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
    assert img[..., :3].std() > 0.05  # not a blank canvas


def test_command_report_and_json(tmp_path, capsys):
    rep, js = tmp_path / 'report', tmp_path / 'out' / 'v.json'
    rc = run_cli(
        [
            str(DAMPER),
            '--params',
            str(ROOT / 'config' / 'damper.yaml'),
            '--model',
            'brand_c',
            '--report',
            str(rep),
            '--json',
            str(js),
            '--fail-on-reject',
            'brand_c',
        ]
    )
    assert rc == 1  # brand_c is rejected
    captured = capsys.readouterr()
    assert 'model brand_c: NOT WHITE' in captured.out and 'brand_b' not in captured.out
    assert 'model brand_c is rejected' in captured.err
    pngs = ['probabilities.png', 'brand_c_residuals.png', 'brand_c_normal.png', 'brand_c_acf.png']
    assert sorted(p.name for p in rep.glob('*.png')) == sorted(pngs)
    for name in pngs:
        _check_png(rep / name)
    page = (rep / 'index.html').read_text()
    for name in pngs:
        assert f'src="{name}"' in page
    assert 'position.p' in page and 'Box-Pierce p' in page and 'NOT white: rejected' in page

    d = json.loads(js.read_text())
    assert set(d) >= {
        'bag',
        'mode',
        'level',
        'lags',
        'bonferroni',
        'selection',
        'all_models',
        'models',
        'verdicts',
        'channels',
        'nis',
        'probabilities',
        'truth',
        'counts',
        't0_ns',
    }
    assert d['verdicts'] == {
        'brand_c': {'white': False, 'rejected': True, 'channels': ['position.p']}
    }
    assert d['all_models'] == ['brand_a', 'brand_b', 'brand_c'] and d['models'] == ['brand_c']
    (ch,) = d['channels']
    for key in (
        'model',
        'measurement',
        'state',
        'channel',
        'n',
        'sign_changes',
        'expected_sign_changes',
        'run_p',
        'portmanteau_q',
        'lags',
        'portmanteau_p',
        'ljung_box_q',
        'ljung_box_p',
        'lags_outside',
        'acf_limit',
        'normality_p',
        'outliers',
        'level',
        'white',
        'report',
        't',
        'residual',
    ):
        assert key in ch, key
    assert set(ch['report']) == {
        'n',
        'm',
        'level',
        'run',
        'acf',
        'box_pierce',
        'ljung_box',
        'normality',
        'white',
    }
    assert len(ch['residual']) == len(ch['t']) == ch['n'] == 1199 and ch['white'] is False
    assert (
        ch['portmanteau_p'] < 1e-6 and ch['lags'] == 25 and len(ch['report']['acf']['rho']) == 26
    )
    (nis,) = d['nis']
    assert set(nis) >= {
        'model',
        'measurement',
        'm',
        'n',
        'mean',
        'lower',
        'upper',
        'p_value',
        'inside',
    }
    assert nis['inside'] is False
    assert len(d['probabilities']['p']) == 1200 and len(d['probabilities']['p'][0]) == 3
    assert set(d['truth']['model']) == {'brand_b'}
    assert d['counts']['position']['processed'] == 1200


def test_fail_on_reject_exit_status(capsys):
    params = ['--params', str(ROOT / 'config' / 'damper.yaml')]
    assert (
        run_cli(
            [
                str(DAMPER),
                *params,
                '--model',
                'brand_b',
                '--fail-on-reject',
                'brand_b',
                '--lags',
                '10',
            ]
        )
        == 0
    )
    assert 'model brand_b: white' in capsys.readouterr().out
    # not among the validated models: a usage error, before any replay
    assert (
        run_cli([str(DAMPER), *params, '--model', 'brand_b', '--fail-on-reject', 'brand_a']) == 2
    )
    assert 'not among the validated models' in capsys.readouterr().err
    # a model that could not be tested (no sample selected) does not pass a CI gate
    assert (
        run_cli(
            [
                str(DAMPER),
                *params,
                '--model',
                'brand_b',
                '--when',
                'no_such_model',
                '--fail-on-reject',
                'brand_b',
            ]
        )
        == 1
    )
    assert 'model brand_b could not be tested' in capsys.readouterr().err


# ----------------------------------------------------------------------------- online monitor


def _feed(mon: WhitenessMonitor, e: np.ndarray, scale: float = 2.0) -> None:
    """Stream e (N, J, m) as innovations with covariance scale² I (whitened: e)."""
    J, m = e.shape[1:]
    S = np.broadcast_to(scale**2 * np.eye(m), (J, m, m))
    for row in e:
        assert mon.add('fix', scale * row, S)


def _ar1(n: int, phi: float, rng: np.random.Generator) -> np.ndarray:
    x = np.zeros(n)
    w = rng.standard_normal(n)
    for t in range(1, n):
        x[t] = phi * x[t - 1] + w[t]
    return x


def test_monitor_white_and_ar1_and_window():
    rng = np.random.default_rng(11)
    n = 600
    e = np.zeros((n, 2, 2))
    e[:, 0] = rng.standard_normal((n, 2))  # model 0: white
    e[:, 1, 0] = _ar1(n, 0.7, rng)  # model 1: AR(1) in x, white in y
    e[:, 1, 1] = rng.standard_normal(n)
    mon = WhitenessMonitor(['good', 'bad'], window=200, level=0.05, states={'fix': ('x', 'y')})
    _feed(mon, e[: MIN_SAMPLES - 1])
    assert mon.status(0)['white'] is None and mon.status(0)['n'] == 0
    _feed(mon, e[MIN_SAMPLES - 1 :])
    good, bad = mon.status(0), mon.status(1)
    assert good['n'] == bad['n'] == 200 and mon.rings['fix'].size == 200  # bounded window
    assert good['test_level'] == pytest.approx(0.05 / 6)  # Bonferroni over 2 channels x 3 tests
    assert good['white'] is True and min(good['run_p'], good['portmanteau_p']) > good['test_level']
    assert good['nis_per_dof'] == pytest.approx(1.0, abs=0.2)
    assert bad['white'] is False and bad['portmanteau_p'] < 1e-6 and bad['worst'] == 'fix.x'
    # the window holds exactly the last 200 whitened samples, in time order
    np.testing.assert_allclose(mon.channel_series(1)['fix.x'], e[-200:, 1, 0])
    values = dict(diagnostic_values(bad))
    assert values['whiteness'] == 'not white' and values['whiteness samples'] == '200'
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in diagnostic_values(good))
    assert (
        dict(diagnostic_values(WhitenessMonitor(['a']).status(0)))['whiteness']
        == 'insufficient data'
    )
    mon.reset()
    assert mon.status(0)['white'] is None


def _status_by_channel(mon: WhitenessMonitor, j: int) -> dict:
    """The oracle of WhitenessMonitor.status: every channel through the single-channel tests."""
    ps, ns, total, count, worst = [], [], 0.0, 0, (math.inf, None)
    for name, e in mon.channel_series(j).items():
        if e.size < MIN_SAMPLES:
            continue
        total, count = total + float(e @ e), count + e.size
        m = mon.lags if mon.lags is not None else v.default_lags(e.size)
        try:
            p = (
                v.run_test(e).p_value_exact,
                v.portmanteau(e, m).p_value,
                v.ljung_box(e, m).p_value,
            )
        except ValueError:
            continue
        ps.append(p)
        ns.append(e.size)
        if min(p) < worst[0]:
            worst = (min(p), name)
    if not ps:
        return {'white': None, 'n': 0}
    P = np.array(ps)
    level = mon.level / (3 * len(ps))
    return {
        'run_p': P[:, 0].min(),
        'portmanteau_p': P[:, 1].min(),
        'ljung_box_p': P[:, 2].min(),
        'worst': worst[1],
        'n': min(ns),
        'channels': len(ps),
        'nis_per_dof': total / count,
        'white': bool(P.min() >= level),
    }


@pytest.mark.parametrize('lags', [None, 12])
def test_monitor_statuses_equal_the_single_channel_tests(lags):
    """statuses() tests all models' channels of a measurement at once (whiteness.column_tests); each
    model's figures equal the single-channel functions', through a window that fills, wraps, holds an
    exact zero and a constant channel, for two measurements of different sizes."""
    rng = np.random.default_rng(5)
    mon = WhitenessMonitor(['a', 'b', 'c'], window=60, lags=lags, states={'fix': ('x', 'y')})
    seen = set()
    for k in range(150):
        w = rng.standard_normal((3, 2))
        w[1, 0] = 0.7 * w[1, 0] + (0.9 if k % 2 else -0.9)  # model b: alternating x
        if k == 100:
            w[0, 1] = 0.0  # an exact zero in a.y (the run test drops it)
        w[2, 1] = 1.5  # model c: y constant
        mon.add_whitened('fix', w)
        if k % 3 == 0:
            mon.add_whitened('speed', rng.standard_normal((3, 1)))
        if k in (5, 13, 19, 20, 30, 59, 60, 61, 100, 101, 149):
            got = mon.statuses()
            for j in range(3):
                want = _status_by_channel(mon, j)
                assert got[j]['white'] == want['white'] and got[j]['n'] == want['n'], (k, j)
                for key in set(want) - {'white', 'n', 'worst', 'channels'}:
                    assert got[j][key] == pytest.approx(want[key], rel=1e-9, abs=1e-300), (
                        k,
                        j,
                        key,
                    )
                if want['white'] is not None:
                    assert (
                        got[j]['worst'] == want['worst'] and got[j]['channels'] == want['channels']
                    )
                    seen.add(got[j]['white'])
    assert seen == {True, False}  # both verdicts were compared


def test_monitor_whitens_by_cholesky_and_rejects_bad_covariance():
    mon = WhitenessMonitor(['a'], window=30)
    S = np.array([[[4.0, 2.0], [2.0, 3.0]]])
    y = np.array([[2.0, 1.0]])
    assert mon.add('fix', y, S)
    np.testing.assert_allclose(
        mon.rings['fix'].series(0)[0], np.linalg.solve(np.linalg.cholesky(S[0]), y[0])
    )
    assert not mon.add('fix', y, -S) and mon.rejected == 1
    assert mon.rings['fix'].size == 1
    with pytest.raises(ValueError, match='innovation must be'):
        mon.add('fix', y, S[0])


def test_monitor_params():
    cfg = parse_config(
        {
            **load_params_file(ROOT / 'config' / 'damper.yaml'),
            'validation.window': 50,
            'validation.level': 0.01,
        }
    )
    mon = whiteness_monitor(cfg)
    assert (mon.window, mon.level, mon.lags, mon.model_names) == (50, 0.01, None, cfg.model_names)
    assert mon.channel_name('position', 0) == 'position.p'
    flat = load_params_file(ROOT / 'config' / 'damper.yaml')
    assert parse_config(flat).validation.window == 200
    with pytest.raises(ConfigError, match='validation.window'):
        parse_config({**flat, 'validation.window': 5})
    with pytest.raises(ConfigError, match='validation.level'):
        parse_config({**flat, 'validation.level': 1.5})
    with pytest.raises(ConfigError, match='validation.window must be an integer'):
        parse_config({**flat, 'validation.window': 'big'})
