"""The model-kind extension point: a toy EKF kind declared once, here, runs everywhere a kind runs.

The toy (``heading_hold``: a vehicle that keeps its heading, states x, y, yaw, v) is declared in one
place, test/toy_kind.py (its parameters, packed parameters, derived quantity with its gradient, angle
state and compiled transition).  Registering it is all it takes: it is built from a spec, found in the
schema and the README tables, stepped by the compiled bank in static, floored and imm beside the
built-in kinds (the one-call kernel against the Python combiner, and against an EKF written here with
numpy), replayed from a params file, and run by the node's own executable over DDS, which loads it
as an extension (the parameter ``extensions``), equal to replay.  The other tests run over the registry (every registered
EKF kind's example), never over kind names.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import toy_kind
from scipy.stats import multivariate_normal
from toy_kind import heading_hold_fq

from mm_estimator.config import docs, schema
from mm_estimator.config.params import load_params_file, parse_config
from mm_estimator.core import dispatch, ekf_kernel, kernel
from mm_estimator.core.kinds import KINDS, build_model
from mm_estimator.core.member_bank import make_bank
from mm_estimator.core.models import van_loan
from mm_estimator.core.nonlinear import EKFMember
from mm_estimator.offline.replay import replay

ROOT = Path(__file__).resolve().parents[1]

# ----------------------------------------------------------------------------- the toy kind, declared once
# in test/toy_kind.py (the node's subprocess loads it from there as an extension)


@pytest.fixture(scope='module')
def toy():  # noqa: ANN201
    kind = toy_kind.register()
    yield kind
    toy_kind.unregister()


# ----------------------------------------------------------------------------- the registry


def ekf_kinds():  # noqa: ANN201
    return [k.name for k in KINDS.ekf_kinds()]


@pytest.mark.parametrize('name', ekf_kinds())
def test_every_registered_ekf_kind_has_an_analytic_jacobian(name):
    """F of every registered EKF kind's compiled transition (its example) is ∂f/∂x by central differences."""
    _check_jacobian(build_model('m', name, KINDS[name].example))


def test_the_toy_kind_has_an_analytic_jacobian(toy):
    _check_jacobian(build_model('toy', toy.name, toy.example))


def _check_jacobian(model):  # noqa: ANN001, ANN202
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 1.0, model.dim)
    T = 0.07
    f, F, Q = model.step(x, T)
    h = 1e-6
    for i in range(model.dim):
        e = np.zeros(model.dim)
        e[i] = h
        d = (model.step(x + e, T)[0] - model.step(x - e, T)[0]) / (2 * h)
        for a in model.angles:
            if a in model.states:
                r = model.states.index(a)
                d[r] = (d[r] * 2 * h + math.pi) % (2 * math.pi) / (2 * h) - math.pi / (2 * h)
        np.testing.assert_allclose(F[:, i], d, atol=1e-6, err_msg=f'{model.kind} column {i}')
    assert np.allclose(Q, Q.T) and np.linalg.eigvalsh(Q).min() >= -1e-12


def test_registering_gives_the_code_builder_schema_and_readme_tables(toy):
    """The toy's code is its transition's in the dispatch, its builder makes a NonlinearModel with its packed
    parameters, the schema holds its table (parse_config builds it) and the README tables list it."""
    assert (
        toy.code >= len(KINDS.ekf_kinds()) - 1
        and dispatch._TRANSITIONS[toy.code].fn is heading_hold_fq
    )
    model = build_model('t', toy.name, {'q_yaw': 0.02, 'q_v': 0.5})
    assert model.states == ('x', 'y', 'yaw', 'v') and model.ekf_ints == (3,)
    assert model.ekf_reals == (0.02, 0.5) and set(model.derived) == {'vx', 'vy'}
    assert 'heading_hold' in schema.MODEL_KINDS
    assert schema.declaration('model.t.q_v') is not None
    tables = docs.parameter_tables()
    assert '#### `kind: heading_hold`: a toy EKF kind of the tests' in tables
    assert '| `q_yaw` | double | `0.01` |' in tables
    lin = KINDS[toy_kind.LINEAR]  # the toy linear kind: its code is its F, Q's in the dispatch
    assert (
        lin.compiled is not None and dispatch._LINEAR[lin.code].fn is toy_kind.damped_velocity_fq
    )
    assert toy_kind.LINEAR in schema.MODEL_KINDS and schema.declaration('model.d.tau') is not None
    assert '#### `kind: damped_velocity`: a toy linear kind of the tests' in tables
    flat = {
        'state': ['x', 'y', 'vx'],
        'models': ['t', 'cv'],
        'model.t.kind': 'heading_hold',
        'model.t.q_v': 0.5,
        'model.cv.kind': 'constant_velocity',
        'model.cv.axes': ['x', 'y'],
        'model.cv.q': 0.1,
        'measurements': ['p'],
        'measurement.p.topic': '/p',
        'measurement.p.type': 'geometry_msgs/msg/PointStamped',
        'measurement.p.fields': ['point.x', 'point.y'],
        'measurement.p.states': ['x', 'y'],
        'measurement.p.noise': 'variances',
        'measurement.p.variances': [0.1, 0.1],
    }
    cfg = parse_config(flat)
    assert cfg.models[0].kind == 'heading_hold' and cfg.models[0].ekf_reals == (0.01, 0.5)
    with pytest.raises(schema.ConfigError, match='model.t.q_v'):
        parse_config(dict(flat, **{'model.t.q_v': -1.0}))


def test_an_unknown_kind_code_is_an_error_status_never_another_kinds_motion(toy):
    """A member whose kind is not registered: the compiled predict returns UNKNOWN_KIND and changes nothing,
    the bank step says so (and the member's Python predict raises), never runs another kind."""
    model = build_model('t', toy.name, toy.example)
    x, P = np.full(4, 0.5), np.eye(4)
    ints, reals = np.array([3], np.int64), np.array([0.02, 0.5])
    status = ekf_kernel.ekf_predict(np.array([toy.code, 0], np.int64), ints, reals,
                                    np.zeros(0, np.int64), x, P, 0.1)  # fmt: skip
    assert status == kernel.UNKNOWN_KIND and (x == 0.5).all() and (P == np.eye(4)).all()
    assert dispatch.transition(10_000, 0, x, 0.1, ints, reals, x.copy(), P.copy(), P.copy(), P.copy(),
                               P.copy()) == kernel.UNKNOWN_KIND  # fmt: skip
    bank = make_bank([model, build_model('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.1})],
                     np.array([0.5, 0.5]), ('x', 'y'), 'floored', 0.01)  # fmt: skip
    bank.packing._ekind[0, 1] = 0  # the address of the toy's transition: unknown
    idx = bank.measurement_indices(['x', 'y'])
    bank.step(1_000_000_000, idx, np.zeros(2), np.eye(2))
    with pytest.raises(ValueError, match='not registered'):
        bank.step(1_100_000_000, idx, np.zeros(2), np.eye(2))
    with pytest.raises(ValueError, match='not registered'):
        _predict_unregistered(model)


def _predict_unregistered(model):  # noqa: ANN001, ANN202
    f = EKFMember(model)
    f.kind = np.array([10_000, 0], np.int64)
    f.predict(0.1)


# ----------------------------------------------------------------------------- the bank


def _bank(toy, mode):  # noqa: ANN001, ANN202
    """The toy beside a unicycle (8 reals: a longer packed table than the toy's 2), a linear model and
    the toy linear kind (its compiled F, Q in the bank's linear part)."""
    models = [
        build_model('toy', toy.name, toy.example),
        build_model('u', 'unicycle', KINDS['unicycle'].example),
        build_model('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.2}),
        build_model('dv', toy_kind.LINEAR, KINDS[toy_kind.LINEAR].example),
    ]
    x0 = ([0, 0, 0.1, 3], [0, 0, 0.1, 3, 0.0, 0, 0, 0], [0, 0, 3, 0.3], [0, 0, 2, 0.1])
    models = [m.with_initial(np.array(x, float), np.eye(m.dim), False) for m, x in zip(models, x0)]
    M = np.full((4, 4), 0.05) + np.eye(4) * 0.8
    return make_bank(models, np.array([0.3, 0.3, 0.2, 0.2]), ('x', 'y', 'vx', 'vy', 'yaw'), mode,
                     0.02, M if mode == 'imm' else None)  # fmt: skip


ROWS = [('x', 'y'), ('v',), ('yaw',), ('vx', 'vy')]


def _run(bank, steps=80, seed=5):  # noqa: ANN001, ANN202
    rng = np.random.default_rng(seed)
    t = 1_000_000_000
    out, inputs = [], []
    for k in range(steps):
        t += int(rng.integers(10, 60)) * 1_000_000
        r = ROWS[k % len(ROWS)]
        z = rng.normal(0, 0.3, len(r)) + np.array([0.1 * k if q == 'x' else 0.0 for q in r])
        if r == ('yaw',):
            z[0] = math.pi - 0.02 if k % 8 == 2 else 0.1
        angle = np.array([q == 'yaw' for q in r])
        res = bank.step(t, bank.measurement_indices(r), z, 0.05 * np.eye(len(r)), angle)
        mean, cov = bank.fused()
        assert res.status == 'updated'
        inputs.append((t, r, z))
        out.append(
            np.concatenate([bank.probabilities, mean, cov.ravel(), bank.model_estimate(0)[0]])
        )
    return np.array(out), inputs


@pytest.mark.parametrize('mode', ['static', 'floored', 'imm'])
def test_the_toy_in_the_compiled_bank_equals_the_python_combiner(toy, mode):
    """The bank of the toy, a unicycle and a constant velocity model: the one-call compiled step
    (ekf_kernel.bank_step) gives what the Python combiner (each member's predict and update) gives."""
    one = _bank(toy, mode)
    assert one._compiled
    python = _bank(toy, mode)
    python._compiled = False
    a, _ = _run(one)
    b, _ = _run(python)
    scale = np.maximum(1.0, np.abs(b).max(axis=0))
    assert (np.abs(a - b) <= 1e-9 * scale).all()
    assert np.isfinite(a).all()
    if mode != 'static':
        assert (a[:, :4] >= 0.02 - 1e-12).all()  # the floor


def test_the_toy_in_a_static_bank_is_the_ekf_written_here(toy):
    """Static mode: the toy's own estimate and probability follow an EKF written here with numpy (its
    transition's Python body, h and H by hand) and the lecture's Bayes recursion."""
    bank = _bank(toy, 'static')
    got, inputs = _run(bank)
    others = _bank(toy, 'static')
    others._compiled = False
    ref, _ = _run(others)  # the other models' likelihoods, from the combiner
    x = np.array([0, 0, 0.1, 3.0])
    P = np.eye(4)
    last = None
    reals, ints = np.array([toy.example['q_yaw'], toy.example['q_v']]), np.array([3])
    for k, (t, r, z) in enumerate(inputs):
        if last is not None:
            T = (t - last) * 1e-9
            f, F, Q = np.empty(4), np.empty((4, 4)), np.empty((4, 4))
            heading_hold_fq.py_func(x, T, ints, reals, f, F, Q, None, None)
            x, P = f, F @ P @ F.T + Q
            x[2] = (x[2] + math.pi) % (2 * math.pi) - math.pi
        last = t
        h, H = [], []
        for q in r:
            c, s = math.cos(x[2]), math.sin(x[2])
            h.append(
                {'x': x[0], 'y': x[1], 'v': x[3], 'yaw': x[2], 'vx': x[3] * c, 'vy': x[3] * s}[q]
            )
            H.append({'x': [1, 0, 0, 0], 'y': [0, 1, 0, 0], 'v': [0, 0, 0, 1], 'yaw': [0, 0, 1, 0],
                      'vx': [0, 0, -x[3] * s, c], 'vy': [0, 0, x[3] * c, s]}[q])  # fmt: skip
        H = np.array(H, float)
        y = z - np.array(h)
        if r == ('yaw',):
            y = (y + math.pi) % (2 * math.pi) - math.pi
        R = 0.05 * np.eye(len(r))
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ y
        x[2] = (x[2] + math.pi) % (2 * math.pi) - math.pi
        IKH = np.eye(4) - K @ H
        P = IKH @ P @ IKH.T + K @ R @ K.T
        np.testing.assert_allclose(got[k, -4:], x, rtol=1e-9, atol=1e-9)
        loglik = multivariate_normal(np.zeros(len(r)), S).logpdf(y)
        assert np.isfinite(loglik)
    assert np.allclose(got[:, :4].sum(axis=1), 1.0)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)


# ----------------------------------------------------------------------------- a linear kind, compiled


def test_the_linear_toy_is_van_loans_discretisation(toy):
    """damped_velocity's compiled F(T), Q(T) (called from Python) equal Van Loan's of its A, Q_c."""
    for tau, q in ((2.0, 0.3), (0.5, 4.0)):
        m = build_model('d', toy_kind.LINEAR, {'axes': ('x', 'y'), 'tau': tau, 'q': q})
        assert m.states == ('x', 'y', 'vx', 'vy') and m.form.ints == (2,)
        for T in (1e-3, 0.03, 0.5, 3.0):
            F, Q = m.discretise(T)
            F2, Q2 = van_loan(*_damped_matrices(tau, q), T)
            # scipy's expm of Van Loan's 8 x 8 block is good to about 1e-11 at T/τ = 6
            np.testing.assert_allclose(F, F2, rtol=0, atol=1e-10)
            np.testing.assert_allclose(Q, Q2, rtol=0, atol=1e-10 * np.abs(Q2).max())


def _damped_matrices(tau, q):  # noqa: ANN001, ANN202
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    A[2, 2] = A[3, 3] = -1.0 / tau
    return A, np.diag([0.0, 0.0, q, q])


@pytest.mark.parametrize('mode', ['static', 'floored', 'imm'])
def test_the_linear_toy_in_the_linear_bank_equals_filterpy(toy, mode):
    """Two damped_velocity models beside a constant velocity one in the linear bank (the kernel calls
    the toy's compiled F, Q by address): each model's estimate, the probabilities and the fusion equal
    filterpy KalmanFilters fed Van Loan's F, Q (test_nonlinear's oracle: the lecture's Bayes, floor
    and IMM mixing) to 1e-9."""
    import dataclasses

    from test_nonlinear import BankOracle, _bank_data

    from mm_estimator.core.bank import FilterBank

    rng = np.random.default_rng(8)
    specs = [(2.0, 0.3), (0.4, 1.5)]
    models = [build_model(f'd{k}', toy_kind.LINEAR, {'axes': ('x', 'y'), 'tau': t, 'q': q})
              for k, (t, q) in enumerate(specs)]  # fmt: skip
    models.append(build_model('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.2}))
    x0 = np.array([0.0, 0.0, 3.0, 0.3])
    models = [m.with_initial(x0 + rng.normal(0, 0.3, 4), _spd(rng, 4), False) for m in models]
    exact = [dataclasses.replace(m, discretise=_van_loan_of(*_damped_matrices(t, q)))
             for m, (t, q) in zip(models, specs)] + [models[2]]  # fmt: skip
    priors = np.array([0.3, 0.3, 0.4])
    floor = 0.0 if mode == 'static' else 0.02
    M = np.array([[0.9, 0.05, 0.05], [0.05, 0.9, 0.05], [0.1, 0.1, 0.8]])
    fused = ('x', 'y', 'vx', 'vy')
    bank = make_bank(models, priors, fused, mode, floor, M if mode == 'imm' else None)
    assert isinstance(bank, FilterBank) and list(bank._kind[:2]) == [kernel.COMPILED] * 2
    oracle = BankOracle(exact, priors, mode, floor, M)
    for t, rows, z, R in _bank_data():
        assert bank.step(t, bank.measurement_indices(rows), z, R).status == 'updated'
        oracle.step(t, rows, z, R)
        assert np.abs(bank.probabilities - oracle.p).max() <= 1e-9
        for j, f in enumerate(oracle.f):
            x, P = bank.model_estimate(j)
            assert np.abs(x - f.x).max() <= 1e-9 * max(1.0, np.abs(f.x).max())
            assert np.abs(P - f.P).max() <= 1e-9 * max(1.0, np.abs(f.P).max())
        mean, cov = bank.fused()
        m2, c2 = oracle.fused(fused)
        assert np.abs(mean - m2).max() <= 1e-9 * max(1.0, np.abs(m2).max())
        assert np.abs(cov - c2).max() <= 1e-9 * max(1.0, np.abs(c2).max())


def _van_loan_of(A, Qc):  # noqa: ANN001, ANN202
    return lambda dt: van_loan(A, Qc, dt)


def _spd(rng, n):  # noqa: ANN001, ANN202
    A = rng.normal(size=(n, n)) * 0.2
    return A @ A.T + np.eye(n)


def test_an_unknown_linear_kind_code_is_an_error_status(toy):
    """A compiled linear form whose address is unknown (the second model): the step and the predict say
    so and change nothing (the first model is not predicted either)."""
    m = build_model('d', toy_kind.LINEAR, toy_kind.KINDS[toy_kind.LINEAR].example)
    cv = build_model('cv', 'constant_velocity', {'axes': ('x', 'y'), 'q': 0.1})
    bank = make_bank([cv, m], np.ones(2), ('x', 'y'), 'static')
    idx = bank.measurement_indices(['x', 'y'])
    bank.step(1_000_000_000, idx, np.zeros(2), np.eye(2))
    per_model = bank._power[0].size
    bank._ints[bank._ints.size - bank._power.size + per_model + 1] = 0  # its address
    x, P = bank.x.copy(), bank.P.copy()
    with pytest.raises(ValueError, match='not registered'):
        bank.step(1_100_000_000, idx, np.zeros(2), np.eye(2))
    with pytest.raises(ValueError, match='nothing predicted'):
        bank.predict_to(1_200_000_000)
    assert (bank.x == x).all() and (bank.P == P).all()


# ----------------------------------------------------------------------------- replay


def test_the_toy_replays_from_a_params_file(toy, tmp_path):
    """bags/ugv (a skid-steer robot that turns) with the ugv params, its slip model replaced by the toy,
    replayed: every measurement processed, none `numerical`, and the unicycle (which has a yaw rate)
    is the most probable model most of the time, the heading-holding toy in the turns' absence only."""
    flat = load_params_file(ROOT / 'config' / 'ugv.yaml')
    for key in [k for k in flat if k.startswith('model.slip.')]:
        del flat[key]
    flat.update(
        {
            'models': ['no_slip', 'toy'],
            'model.toy.kind': 'heading_hold',
            'model.toy.q_v': 0.5,
            'model.toy.prior': 0.2,
            'model.toy.initial_covariance': [1.0, 1.0, 0.1, 0.1],
            'state': ['x', 'y', 'yaw', 'v', 'wz', 'gyro_bias_z', 'vx', 'vy'],
            'measurement.wheel_speed.states': ['v'],
        }
    )
    cfg = parse_config(flat)
    assert [m.kind for m in cfg.models] == ['unicycle', 'heading_hold']
    assert {'antenna_x_gnss', 'antenna_y_gnss'} <= set(cfg.models[1].derived)  # it has a heading
    result = replay(ROOT / 'bags' / 'ugv', cfg, output=tmp_path / 'out')
    summary = result.summary()
    assert summary['processed'] > 1000
    assert summary['rejected_by_reason'].get('numerical', 0) == 0
    assert summary['models'] == ['no_slip', 'toy']
    assert summary['most_probable_share'][0] > 0.9  # the toy cannot turn: its yaw rate is 0 ...
    assert summary['mean_nis'][1] > 10 * summary['mean_nis'][0]  # ... with no uncertainty
    assert all(math.isfinite(v) for v in summary['final_state'].values())


# ----------------------------------------------------------------------------- the node, as an extension


def extension_params(tmp_path: Path) -> Path:
    """The toy EKF kind beside a constant velocity model and the toy linear kind, both loaded by the
    parameter ``extensions``; the turning target of test_message_type_extension as PointStamped."""
    from test_message_type_extension import TOPIC

    from mm_estimator.config.params import write_params_file

    flat = {
        'extensions': ['toy_kind:register'],
        'state': ['x', 'y', 'vx', 'vy'],
        'mode': 'floored',
        'min_probability': 0.01,
        'models': ['toy', 'cv', 'dv'],
        'model.toy.kind': toy_kind.NAME,
        'model.toy.q_v': 0.5,
        'model.toy.initial_state': [0.0, 0.0, 0.0, 1.0],
        'model.toy.initialize_from_first_measurement': True,
        'model.cv.kind': 'constant_velocity',
        'model.cv.axes': ['x', 'y'],
        'model.cv.q': 0.1,
        'model.cv.initialize_from_first_measurement': True,
        'model.dv.kind': toy_kind.LINEAR,
        'model.dv.axes': ['x', 'y'],
        'model.dv.tau': 2.0,
        'model.dv.q': 0.3,
        'model.dv.initialize_from_first_measurement': True,
        'measurements': ['p'],
        'measurement.p.topic': TOPIC,
        'measurement.p.type': 'geometry_msgs/msg/PointStamped',
        'measurement.p.fields': ['point.x', 'point.y'],
        'measurement.p.states': ['x', 'y'],
        'measurement.p.noise': 'variances',
        'measurement.p.variances': [0.04, 0.04],
        'measurement.p.frame_id': 'odom',
        'node.qos.reliability': 'reliable',
        'node.qos.depth': 1000,
        'node.qos.output_depth': 1000,
        'node.diagnostics_period': 0.25,
    }
    path = tmp_path / 'toy.yaml'
    write_params_file(path, flat)
    return path


def test_an_extension_that_cannot_be_loaded_is_a_start_up_error(tmp_path):
    flat = load_params_file(extension_params(tmp_path))
    for ref, why in (
        ('no_such_module_here', 'ModuleNotFoundError'),
        ('toy_kind:nope', 'AttributeError'),
        ('not a module', 'not a module name'),
    ):
        with pytest.raises(schema.ConfigError, match=rf"parameter extensions: '{ref}'.*{why}"):
            parse_config(dict(flat, extensions=[ref]))


def test_the_extension_parameter_registers_the_toy_for_replay(tmp_path):
    """parse_config imports the extension (the toy unregistered before), replay runs its bank."""
    from test_message_type_extension import N, write_bag

    toy_kind.unregister()
    try:
        assert toy_kind.NAME not in KINDS
        cfg = parse_config(load_params_file(extension_params(tmp_path)))
        assert [m.kind for m in cfg.models] == [
            toy_kind.NAME,
            'constant_velocity',
            toy_kind.LINEAR,
        ]
        result = replay(write_bag(tmp_path / 'p', 'geometry_msgs/msg/PointStamped'), cfg)
        assert result.processed == N and np.isfinite(result.means).all()
    finally:
        toy_kind.unregister()


def test_an_installed_entry_point_registers_the_toy(tmp_path, monkeypatch):
    """A distribution declaring ``toy = toy_kind:register`` in the group mm_estimator.extensions: the
    first parse_config loads it, with no parameter ``extensions``; a broken one is a start-up error
    naming the entry point."""
    import sys

    from mm_estimator.config import extensions

    dist = tmp_path / 'site' / 'toy_ext-1.0.dist-info'
    dist.mkdir(parents=True)
    (dist / 'METADATA').write_text('Metadata-Version: 2.1\nName: toy-ext\nVersion: 1.0\n')
    entry = dist / 'entry_points.txt'
    entry.write_text(f'[{extensions.GROUP}]\ntoy = toy_kind:register\n')
    monkeypatch.syspath_prepend(str(tmp_path / 'site'))
    flat = load_params_file(extension_params(tmp_path))
    del flat['extensions']
    toy_kind.unregister()
    try:
        monkeypatch.setattr(extensions, '_entry_points_loaded', False)
        assert parse_config(flat).models[0].kind == toy_kind.NAME
        entry.write_text(f'[{extensions.GROUP}]\ntoy = toy_kind:nothing_here\n')
        monkeypatch.setattr(extensions, '_entry_points_loaded', False)
        with pytest.raises(schema.ConfigError, match='entry point toy .*toy_kind:nothing_here'):
            parse_config(flat)
    finally:
        toy_kind.unregister()
        assert 'toy_kind' in sys.modules


@pytest.mark.ros
@pytest.mark.slow
def test_the_toy_through_the_node_over_dds_equals_replay(tmp_path) -> None:
    """The node's own executable in a subprocess, which knows the toy only from the parameter
    ``extensions`` (test/ on its PYTHONPATH): every output equals replay's to 1e-9."""
    from test_message_type_extension import write_bag
    from test_node_bags import run_and_compare
    from test_node_helpers import RosHarness, dds_env

    env = dds_env(60)
    here = str(Path(__file__).resolve().parent)
    env['PYTHONPATH'] = os.pathsep.join([here, *filter(None, [env.get('PYTHONPATH')])])
    bag = write_bag(tmp_path / 'p', 'geometry_msgs/msg/PointStamped')
    ros = RosHarness(env, 'mm_estimator_test_toy_kind')
    try:
        run_and_compare(
            ros, env, tmp_path, 'toy', 10.0, 0.0, bag=bag, params=extension_params(tmp_path)
        )
    finally:
        ros.close()
        toy_kind.unregister()
