"""Fixed-interval smoothing (replay --smooth): RTS against filterpy, extended RTS against one written here,
the IMM smoother against per-model RTS (M = I) and against the exact smoother of all 2^10 mode sequences,
and the gain on the maneuver and ugv bags (truth in the bag)."""

from __future__ import annotations

import itertools
import json
import math
import tempfile
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from filterpy.kalman import rts_smoother

from mm_estimator.cli.main import main
from mm_estimator.config.params import load_config
from mm_estimator.core.smoother import (
    PROBABILITIES,
    Transitions,
    backward_step,
    probabilities_code,
    rts,
)
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import iter_bag, open_reader
from mm_estimator.offline.smooth import MIXED, smooth_replay

ROOT = Path(__file__).resolve().parents[1]
BAGS, CONFIG = ROOT / 'bags', ROOT / 'config'


def _config_text(text: str):  # type: ignore[no-untyped-def]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / 'params.yaml'
        path.write_text(text)
        return load_config(path)


@cache
def _smoothed(bag: str, params: str, text: str | None = None):  # type: ignore[no-untyped-def]
    cfg = load_config(CONFIG / params) if text is None else _config_text(text)
    return cfg, smooth_replay(BAGS / bag, cfg, keep=True)


def _own(cfg, j: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    bank = Estimator(cfg).bank
    return np.array([bank.index[s] for s in cfg.models[j].states])


@pytest.mark.parametrize(
    ('bag', 'params'), [('maneuver', 'maneuver.yaml'), ('damper', 'damper.yaml')]
)
def test_linear_members_equal_filterpy_rts(bag: str, params: str) -> None:
    """Static and floored: each member's smoothed mean and covariance are filterpy's rts_smoother on the
    member's own filtered sequence (F, Q from the model's own discretise), to 1e-9."""
    cfg, res = _smoothed(bag, params)
    a = res.arrays
    t = (a['stamps'] - a['stamps'][0]) * 1e-9
    assert len(t) > 100
    for j, model in enumerate(cfg.models):
        s = _own(cfg, j)
        xs = a['X'][:, j][:, s]
        Ps = a['P'][:, j][:, s][:, :, s]
        Fs = np.empty((len(t), len(s), len(s)))
        Qs = np.zeros_like(Fs)
        Fs[-1] = np.eye(len(s))
        for k in range(len(t) - 1):  # filterpy's rts_smoother: Fs[k], Qs[k] take k to k+1
            Fs[k], Qs[k] = model.discretise(t[k + 1] - t[k])
        want, Pwant, _, _ = rts_smoother(xs, Ps, Fs, Qs)
        got = a['smoothed_X'][:, j][:, s]
        Pgot = a['smoothed_P'][:, j][:, s][:, :, s]
        scale = max(1.0, float(np.abs(want).max()))
        assert np.abs(got - want).max() <= 1e-9 * scale, model.name
        assert np.abs(Pgot - Pwant).max() <= 1e-9 * max(1.0, float(np.abs(Pwant).max()))
        # our own numpy RTS of core.smoother agrees too
        mine, _ = rts(xs, Ps, Fs, Qs)
        assert np.abs(mine - want).max() <= 1e-9 * scale
    if cfg.mode == 'static':  # the models never switch: the final posterior at every step
        assert np.all(a['smoothed_probabilities'] == a['probabilities'][-1])
    assert np.abs(a['smoothed_probabilities'].sum(axis=1) - 1).max() < 1e-12


@pytest.mark.parametrize('params', ['maneuver.yaml', 'maneuver_imm.yaml'])
def test_compiled_forward_records_equal_one_at_a_time(
    params: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The forward pass stepped by runs (kernel.run_recorded, as plain replay steps them) records what
    the one-measurement-at-a-time forward pass records, to 1e-12, and the smoothed results agree."""
    from mm_estimator.core import kernel

    calls = []
    inner = kernel.run_recorded

    def counted(*args):  # type: ignore[no-untyped-def]
        calls.append(len(args[6]))
        return inner(*args)

    monkeypatch.setattr(kernel, 'run_recorded', counted)
    cfg = load_config(CONFIG / params)
    fast = smooth_replay(BAGS / 'maneuver', cfg, keep=True).arrays
    assert sum(calls) > 1000  # the runs really went through the compiled recorder
    calls.clear()
    slow = smooth_replay(BAGS / 'maneuver', cfg, keep=True, compiled_forward=False).arrays
    assert not calls
    assert np.array_equal(fast['stamps'], slow['stamps'])
    for key in ('probabilities', 'mean', 'cov', 'X', 'P', 'smoothed_probabilities', 'smoothed_X'):
        err = np.abs(fast[key] - slow[key]).max()
        assert err <= 1e-12 * max(1.0, float(np.abs(slow[key]).max())), (key, err)


UGV_STATIC = (
    (CONFIG / 'ugv.yaml')
    .read_text()
    .replace('mode: imm', 'mode: static')
    .replace('    min_probability: 0.05 ', '    # ')
    .replace('    mean_sojourn_times:', '    # ')
)


UGV_FLOORED = (
    (CONFIG / 'ugv.yaml')
    .read_text()
    .replace('mode: imm', 'mode: floored')
    .replace('    mean_sojourn_times:', '    # ')
)


@pytest.mark.parametrize(('text', 'j'), [(UGV_STATIC, 0), (UGV_FLOORED, 1)])
def test_ekf_member_equals_extended_rts_written_here(text: str, j: int) -> None:
    """An EKF member (unicycle; static: no_slip, floored: slip) : the extended RTS with the forward
    pass's f, F, Q (the model's own transition at the filtered estimate), angles wrapped, to 1e-9."""
    assert 'mode: imm' not in text and 'mean_sojourn_times' not in text
    cfg, res = _smoothed('ugv', 'ugv.yaml', text)
    a = res.arrays
    t = a['stamps']
    model = cfg.models[j]
    s = _own(cfg, j)
    yaw = list(model.states).index('yaw')
    x = a['X'][:, j][:, s].copy()
    P = a['P'][:, j][:, s][:, :, s].copy()
    for k in range(len(t) - 2, -1, -1):
        f, F, Q = model.transition(x[k], (t[k + 1] - t[k]) * 1e-9)
        Pp = F @ P[k] @ F.T + Q
        Pp = 0.5 * (Pp + Pp.T)
        G = P[k] @ F.T @ np.linalg.inv(Pp)
        d = x[k + 1] - f
        d[yaw] = (d[yaw] + math.pi) % (2 * math.pi) - math.pi
        x[k] = x[k] + G @ d
        x[k, yaw] = (x[k, yaw] + math.pi) % (2 * math.pi) - math.pi
        P[k] = P[k] + G @ (P[k + 1] - Pp) @ G.T
    got = a['smoothed_X'][:, j][:, s]
    diff = got - x
    diff[:, yaw] = (diff[:, yaw] + math.pi) % (2 * math.pi) - math.pi
    assert np.abs(diff).max() <= 1e-9 * max(1.0, float(np.abs(x).max()))
    assert np.abs(a['smoothed_P'][:, j][:, s][:, :, s] - P).max() <= 1e-9


MANEUVER_IDENTITY = (
    (CONFIG / 'maneuver_imm.yaml')
    .read_text()
    .replace('[0.98, 0.01, 0.01,', '[1.0, 0.0, 0.0,')
    .replace('0.01, 0.98, 0.01,', '0.0, 1.0, 0.0,')
    .replace('0.01, 0.01, 0.98]', '0.0, 0.0, 1.0]')
)


def test_imm_smoother_with_identity_is_per_model_rts() -> None:
    """imm with M = I: each model's smoothed estimate is its own RTS (the models never interact) and the
    smoothed probabilities are the final posterior at every step."""
    assert '[1.0, 0.0, 0.0,' in MANEUVER_IDENTITY
    cfg, res = _smoothed('maneuver', 'maneuver_imm.yaml', MANEUVER_IDENTITY)
    a = res.arrays
    t = (a['stamps'] - a['stamps'][0]) * 1e-9
    for j, model in enumerate(cfg.models):
        s = _own(cfg, j)
        xs, Ps = a['X'][:, j][:, s], a['P'][:, j][:, s][:, :, s]
        FQ = [model.discretise(t[k + 1] - t[k]) for k in range(len(t) - 1)]
        FQ.append(FQ[-1])
        want, _ = rts(xs, Ps, np.array([f for f, _ in FQ]), np.array([q for _, q in FQ]))
        assert np.abs(a['smoothed_X'][:, j][:, s] - want).max() <= 1e-9 * np.abs(want).max()
    final = a['probabilities'][-1]
    assert np.abs(a['smoothed_probabilities'] - final).max() <= 1e-12


TWO_MODELS = """
mm_estimator:
  ros__parameters:
    state: [x, vx]
    mode: imm
    min_probability: 0.0
    transition_matrix: [0.85, 0.15, 0.15, 0.85]
    models: [calm, agile]
    model:
      calm: {kind: constant_velocity, axes: [x], q: 0.05, initial_state: [0.0, 1.0],
             initial_covariance: [1.0, 1.0]}
      agile: {kind: constant_velocity, axes: [x], q: 20.0, initial_state: [0.0, 1.0],
              initial_covariance: [1.0, 1.0]}
    measurements: [fix]
    measurement:
      fix: {topic: /fix, type: geometry_msgs/msg/PointStamped, fields: [point.x], states: [x],
            noise: variances, variances: [0.25]}
"""


def _exact(cfg, t: np.ndarray, z: np.ndarray, R: float):  # type: ignore[no-untyped-def]
    """The exact filter and smoother by all 2^N mode sequences: per sequence a Kalman filter and RTS,
    mixed by the sequences' posterior weights.  Returns (filtered p, smoothed p, smoothed mean, its
    standard deviation).  The exact filter at k weighs each sequence by p(m_1:k, Z_1:k) (the prefix's
    prior and likelihood: every prefix counts once per suffix, the same number of times for all)."""
    N = len(t)
    models = cfg.models
    M = np.array(cfg.transition_matrix, float).reshape(2, 2)
    prior = np.asarray(cfg.priors, float)
    H = np.array([[1.0, 0.0]])
    x0, P0 = models[0].initial_state, models[0].initial_covariance
    cum, xsm, Psm = [], [], []
    seqs = np.array(list(itertools.product((0, 1), repeat=N)))
    for seq in seqs:
        x, P = x0.copy(), P0.copy()
        xs, Ps, Fs, Qs, lws = [], [], [], [], []
        lw = math.log(prior[seq[0]])
        for k in range(N):
            if k:
                F, Q = models[seq[k]].discretise(t[k] - t[k - 1])
                x, P = F @ x, F @ P @ F.T + Q
                lw += math.log(M[seq[k - 1], seq[k]])
                Fs.append(F)
                Qs.append(Q)
            S = (H @ P @ H.T).item() + R
            y = z[k] - (H @ x).item()
            lw += -0.5 * (math.log(2 * math.pi * S) + y * y / S)
            K = (P @ H.T / S).ravel()
            x = x + K * y
            P = P - np.outer(K, H @ P)
            xs.append(x)
            Ps.append(P)
            lws.append(lw)
        Fs.append(np.eye(2))
        Qs.append(np.zeros((2, 2)))
        sm, sP = rts(np.array(xs), np.array(Ps), np.array(Fs), np.array(Qs))
        cum.append(lws)
        xsm.append(sm)
        Psm.append(np.diagonal(sP, axis1=1, axis2=2))
    lw = np.array(cum)  # (sequences, N): log p(m_1:k, Z_1:k)
    w = np.exp(lw - lw.max(axis=0))
    w /= w.sum(axis=0)
    filt_p = np.stack([(w * (seqs == j)).sum(axis=0) for j in (0, 1)], axis=1)
    wN = w[:, -1]
    smooth_p = np.stack([(wN[:, None] * (seqs == j)).sum(axis=0) for j in (0, 1)], axis=1)
    mean = np.einsum('s,skn->kn', wN, np.array(xsm))
    var = np.einsum('s,skn->kn', wN, np.array(Psm) + (np.array(xsm) - mean) ** 2)
    return filt_p, smooth_p, mean, np.sqrt(var)


TOLERANCE = {'kim': 0.15, 'mean_correction': 0.1, 'backward_likelihood': 0.05}
"""Of the smoothed probabilities against the exact ones (measured 0.139, 0.083, 0.035)."""


@pytest.mark.parametrize('probabilities', list(PROBABILITIES))
def test_imm_smoother_against_exact_enumeration(probabilities: str) -> None:
    """J = 2, 10 steps: the IMM forward filter + each backward mode recursion against the exact smoother
    of all 1024 mode sequences.  The forward IMM is within 0.01 of the exact filter here.  Kim's
    recursion takes p(m_k | m_{k+1}, Z_1:N) as p(m_k | m_{k+1}, Z_1:k), dropping what the later data say
    about m_k other than through m_{k+1}; with two models that both explain these data (exact p(agile)
    0.35-0.45) that costs up to 0.14 (measured): tolerance 0.15.  The backward likelihood puts that
    factor back, p(Z_{k+1:N} | m_k, m_{k+1}, Z_1:k), leaving only the one-Gaussian collapses of the
    model-conditioned densities (measured 0.035: tolerance 0.05); the mean correction evaluates it at
    the smoothed mean only (measured 0.083: tolerance 0.1).  Each: the smoothed probabilities closer on
    average to the exact smoothed ones than the filtered ones are, and the smoothed fused mean within
    0.25 of the exact smoothed standard deviation (measured 0.17, 0.14, 0.16)."""
    cfg = _config_text(TWO_MODELS)
    rng = np.random.default_rng(4)
    N = 10
    t = np.arange(N) * 0.1
    # a target that moves calmly, jerks at step 5, and goes on calmly
    truth = np.cumsum(np.r_[0.0, np.full(4, 0.1), 0.6, -0.4, np.full(3, 0.1)])
    z = truth + rng.normal(0, 0.5, N)
    R = 0.25
    bank = Estimator(cfg).bank
    idx = bank.measurement_indices(['x'])
    mus, Xs, Ps = [], [], []
    for k in range(N):
        bank.step(int(round(t[k] * 1e9)), idx, np.array([z[k]]), np.array([[R]]))
        mus.append(np.array(bank.probabilities))
        Xs.append(bank.x.copy())
        Ps.append(bank.P.copy())
    tr = Transitions(bank)
    ps1, Xs1, Ps1 = mus[-1].copy(), Xs[-1].copy(), Ps[-1].copy()
    sp = np.zeros((N, 2))
    sm = np.zeros((N, 2))
    sp[-1] = ps1
    sm[-1] = ps1 @ Xs1
    for k in range(N - 2, -1, -1):
        dt = int(round((t[k + 1] - t[k]) * 1e9))
        M = tr.markov(dt)
        F, Q, b = tr.at(mus[k], Xs[k], Ps[k], dt, M)
        ps, Xo, Po = np.zeros(2), np.zeros_like(Xs1), np.zeros_like(Ps1)
        backward_step(
            mus[k],
            Xs[k],
            Ps[k],
            F,
            Q,
            b,
            tr.own,
            tr.angle,
            M,
            True,
            ps1,
            Xs1,
            Ps1,
            ps,
            Xo,
            Po,
            tr.X0,
            tr.P0,
            MIXED,
            PROBABILITIES[probabilities],
        )
        sp[k], sm[k] = ps, ps @ Xo
        ps1, Xs1, Ps1 = ps, Xo, Po
    exact_f, exact_p, exact_mean, exact_sd = _exact(cfg, t, z, R)
    filt_err = np.abs(np.array(mus) - exact_f).max()
    smooth_err = np.abs(sp - exact_p).max()
    mean_err = float((np.abs(sm - exact_mean) / exact_sd).max())
    print(
        f'{probabilities}: filter {filt_err:.4f}, smoother {smooth_err:.4f} (mean'
        f' {np.abs(sp - exact_p).mean():.4f}, filtered {np.abs(np.array(mus) - exact_p).mean():.4f}),'
        f' mean {mean_err:.4f} sd'
    )
    assert filt_err <= 0.01  # the IMM filter is near exact here
    assert smooth_err <= TOLERANCE[probabilities], (smooth_err, filt_err)
    # the smoothed probabilities are closer to the exact smoothed ones than the filtered ones are
    assert np.abs(sp - exact_p).mean() < np.abs(np.array(mus) - exact_p).mean()
    # the smoothed fused mean: within 0.25 of the exact smoothed standard deviation
    assert mean_err <= 0.25, mean_err


def _true_models(bag: str, stamps: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    ts, ms = [], []
    for _, t, msg in iter_bag(BAGS / bag, {'/ground_truth/model': 1}):
        ts.append(t)
        ms.append(names.index(msg.data) if msg.data in names else -1)
    ts_a, ms_a = np.array(ts), np.array(ms)
    at = np.searchsorted(ts_a, stamps, side='right') - 1
    return np.where(at >= 0, ms_a[np.clip(at, 0, None)], -1)


def _switch_delays(
    p: np.ndarray, true: np.ndarray, t: np.ndarray, hold: float = 0.0
) -> list[float]:
    """Per true switch: seconds until the true model's probability first crosses 0.5 (the issue's
    rule), or with ``hold`` > 0 first crosses 0.5 and stays above it for ``hold`` seconds (a spike of
    one update that falls back is not a detection)."""
    out = []
    for k in np.flatnonzero(true[1:] != true[:-1]) + 1:
        m = true[k]
        above = p[k:, m] > 0.5
        tk = t[k:]
        found = math.inf
        for i in np.flatnonzero(above):
            if hold <= 0.0 or above[i : np.searchsorted(tk, tk[i] + hold, side='right')].all():
                found = float(tk[i] - t[k])
                break
        out.append(found)
    return out


def _brier(p: np.ndarray, true: np.ndarray) -> float:
    ok = true >= 0
    onehot = np.eye(p.shape[1])[true[ok]]
    return float(np.mean(np.sum((p[ok] - onehot) ** 2, axis=1)))


@pytest.mark.parametrize('params', ['maneuver_imm.yaml', 'maneuver.yaml'])
def test_maneuver_smoothing_gains(params: str) -> None:
    """maneuver (imm and floored): smoothed position RMSE <= 70% of the filtered one, Brier score of the
    smoothed probabilities lower, and every switch found no later (most earlier)."""
    cfg, res = _smoothed('maneuver', params)
    s = res.summary()
    assert s['smoothed_position_rmse'] <= 0.7 * s['filtered_position_rmse']
    a = res.arrays
    true = _true_models('maneuver', a['stamps'], cfg.model_names)
    assert _brier(a['smoothed_probabilities'], true) < _brier(a['probabilities'], true)
    t = a['stamps'] * 1e-9
    df = _switch_delays(a['probabilities'], true, t)
    ds = _switch_delays(a['smoothed_probabilities'], true, t)
    assert len(df) == 10
    assert all(s_ <= f_ for s_, f_ in zip(ds, df))
    assert np.mean(ds) < np.mean(df)
    # the same with the held crossing (0.1 s above 0.5)
    dfh, dsh = (
        _switch_delays(a['probabilities'], true, t, 0.1),
        _switch_delays(a['smoothed_probabilities'], true, t, 0.1),
    )
    assert all(s_ <= f_ for s_, f_ in zip(dsh, dfh))
    assert np.mean(dsh) < np.mean(dfh)


def test_ugv_smoothed_probabilities() -> None:
    """ugv (imm, EKF members): smoothed position RMSE <= 70% of the filtered one, the smoothed slip
    probabilities closer to the truth (Brier score), and every switch found no later by the smoothed
    probabilities, by the first crossing of 0.5 (the issue's rule) and by the held crossing (0.1 s above
    0.5); the slip starts earlier.  The second start's filtered first crossing is one GNSS fix's spike
    (p(slip) 0.61 from the fix at 22.80 s, back to 0.36 and 0.16 by the wheel odometry, above 0.5 again
    from the fix at 23.20 s): Kim's recursion alone found it 0.26 s later (README); the backward
    likelihood (the default) finds it earlier."""
    cfg, res = _smoothed('ugv', 'ugv.yaml')
    s = res.summary()
    assert s['smoothed_position_rmse'] <= 0.7 * s['filtered_position_rmse']
    a = res.arrays
    pf, ps = a['probabilities'], a['smoothed_probabilities']
    true = _true_models('ugv', a['stamps'], cfg.model_names)
    assert _brier(ps, true) < _brier(pf, true)
    t = a['stamps'] * 1e-9
    df, ds = _switch_delays(pf, true, t), _switch_delays(ps, true, t)
    dfh, dsh = _switch_delays(pf, true, t, 0.1), _switch_delays(ps, true, t, 0.1)
    print('ugv switch delays, first crossing', df, '->', ds, '; held', dfh, '->', dsh)
    assert len(df) == 4  # slip start, end, start, end
    assert all(s_ <= f_ for s_, f_ in zip(ds, df))
    assert all(s_ <= f_ for s_, f_ in zip(dsh, dfh))
    assert ds[0] < df[0] and ds[2] < df[2]  # the slip starts: earlier
    assert dsh[0] < dfh[0] and dsh[2] < dfh[2]
    # the second start's first filtered crossing is a spike: it does not hold for 0.1 s
    assert df[2] < dfh[2] - 0.2


def test_unknown_probabilities_code_is_an_error() -> None:
    """The backward mode recursion by name: an unknown name is an error naming the known ones."""
    with pytest.raises(ValueError, match='backward_likelihood'):
        probabilities_code('kims')
    assert probabilities_code('kim') == PROBABILITIES['kim']
    J, n = 1, 1
    v, m, c = np.ones(J), np.ones((J, n)), np.ones((J, n, n))
    own, angle = np.ones((J, n), np.bool_), np.zeros(n, np.bool_)
    args = (v, m, c, c, c, m, own, angle, np.eye(J), True, v, m, c, v.copy(), m.copy(), c.copy())
    with pytest.raises(ValueError, match='unknown probabilities code'):
        backward_step(*args, m.copy(), c.copy(), True, max(PROBABILITIES.values()) + 1)


def test_cli_smooth_writes_both_contracts(tmp_path: Path) -> None:
    """replay --smooth --output: the filtered and smoothed topics, equally many, stamped alike; the
    summary gains the smoothed fields; augmented_linear is refused with one line (exit 2)."""
    out, summary = tmp_path / 'out', tmp_path / 's.json'
    argv = ['replay', str(BAGS / 'maneuver'), '--params', str(CONFIG / 'maneuver_imm.yaml')]
    assert (
        main([*argv, '--smooth', '--output', str(out), '--summary', str(summary), '--quiet']) == 0
    )
    reader = open_reader(out)
    try:
        counts = {c.topic: c.msgcount for c in reader.connections}
        stamps: dict[str, list[int]] = {}
        for conn, t, _ in reader.messages():
            stamps.setdefault(conn.topic, []).append(t)
    finally:
        reader.close()
    for key in ('state', 'covariance', 'model_probabilities', 'odometry'):
        assert counts[f'/mm_estimator/smoothed/{key}'] == counts[f'/mm_estimator/{key}'] == 1200
        assert stamps[f'/mm_estimator/smoothed/{key}'] == stamps[f'/mm_estimator/{key}']
    s = json.loads(summary.read_text())
    assert set(s['smoothed_initial_state']) == {'x', 'y', 'vx', 'vy'}
    assert abs(sum(s['smoothed_most_probable_share']) - 1) < 1e-12
    assert s['smoothed_position_rmse'] < s['filtered_position_rmse']
    # again onto the same output: --overwrite replaces it
    assert main([*argv, '--smooth', '--output', str(out), '--overwrite', '--quiet']) == 0
    bad = ['replay', str(BAGS / 'damper_drift'), '--params', str(CONFIG / 'damper_augmented.yaml')]
    assert main([*bad, '--smooth', '--quiet']) == 2


def test_validate_report_draws_filtered_and_smoothed(tmp_path: Path) -> None:
    """validate --report --smooth: the probability figure has a filtered and a smoothed line per model;
    --smooth without --report is refused."""
    from mm_estimator.offline.report import probability_figure
    from mm_estimator.offline.validate import validate_bag

    cfg = load_config(CONFIG / 'maneuver_imm.yaml')
    result = validate_bag(BAGS / 'maneuver', cfg)
    _, res = _smoothed('maneuver', 'maneuver_imm.yaml')
    a = res.arrays
    t = (a['stamps'] - a['stamps'][0]) * 1e-9
    fig = probability_figure(result, (t, a['smoothed_probabilities']))
    lines = fig.axes[0].get_lines()
    assert len(lines) == 2 * len(cfg.models)
    assert np.array_equal(lines[1].get_ydata(), a['smoothed_probabilities'][:, 0])
    argv = ['validate', str(BAGS / 'maneuver'), '--params', str(CONFIG / 'maneuver_imm.yaml')]
    assert main([*argv, '--smooth']) == 2
    assert main([*argv, '--smooth', '--report', str(tmp_path / 'r')]) == 0
    assert (tmp_path / 'r' / 'probabilities.png').stat().st_size > 0


def test_smooth_empty_bag(tmp_path: Path) -> None:
    """A bag without a configured topic: an empty output bag with both contracts, null smoothed fields."""
    out = tmp_path / 'out'
    cfg = load_config(CONFIG / 'damper.yaml')
    res = smooth_replay(BAGS / 'maneuver', cfg, out)
    s = res.summary()
    assert s['processed'] == 0 and s['smoothed_initial_state'] is None
    reader = open_reader(out)
    try:
        topics = {c.topic for c in reader.connections}
    finally:
        reader.close()
    assert '/mm_estimator/smoothed/state' in topics and '/mm_estimator/state' in topics


@pytest.mark.parametrize('cached', [False, True])
@pytest.mark.parametrize(
    ('bag', 'params', 'entry'),
    [('damper', 'damper.yaml', 'backward_step'), ('maneuver', 'maneuver.yaml', 'backward_linear')],
)
def test_a_cold_smoother_cache_is_announced_once(
    bag: str,
    params: str,
    entry: str,
    cached: bool,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The smoother's kernels are not in make venv's warm-up: the first smoothing run says, before the
    backward pass, that it compiles them (one line on stderr); a cached one says nothing."""
    from mm_estimator import warmup
    from mm_estimator.offline import smooth

    asked: list[object] = []

    def is_cached(dispatcher: object) -> bool:
        asked.append(dispatcher)
        return cached

    monkeypatch.setattr(warmup, 'is_cached', is_cached)
    smooth_replay(BAGS / bag, load_config(CONFIG / params))
    err = capsys.readouterr().err
    assert asked == [getattr(smooth, entry)]  # the backward pass's entry for this bank, asked once
    assert err.count(smooth.COMPILING) == (0 if cached else 1)
