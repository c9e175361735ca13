"""The batched replay of robot configurations (mm_estimator.estimator.merged) equals the general path.

Banks of EKF members step a bag's interleaved topics in compiled runs; every row the checks or the
step refuse goes through the general path.  Here: the converted robot_localization Jackal file (one
omnidirectional member, Odometry twist and three Imu measurements) and config/ugv.yaml (imm with
transition rates, two streams on one topic, a NavSatFix topic through the general path) replayed
both ways to 1e-9; the same with damaged messages (NaN, a bad quaternion, a zero stamp, a wrong
frame, a covariance not positive definite, a stamp going back, a corrupt buffer), counted and named
alike; and the vectorised readers equal to the readers message by message.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mm_estimator.cli.main import main
from mm_estimator.config.params import load_config, load_params_file, parse_config
from mm_estimator.core import member_run
from mm_estimator.estimator.routing import Estimator
from mm_estimator.estimator.streams import MixedBatch, Processed, StepBatch
from mm_estimator.io.bagio import stream_batches
from mm_estimator.io.batch_readers import batch_reader
from mm_estimator.io.member_step import FAST
from mm_estimator.io.message_types import message_type
from mm_estimator.io.messages import BadMessage
from mm_estimator.offline.replay import decoded_runs, merged_runs, replay

ROOT = Path(__file__).resolve().parents[1]
JACKAL = ROOT / 'bags' / 'jackal' / 'test2.bag'
UGV = ROOT / 'bags' / 'ugv' / 'ugv.mcap'
OCOV = message_type('sensor_msgs/msg/Imu').value_index()['orientation_covariance']


@pytest.fixture(scope='module')
def rl_params(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp('rl') / 'jackal_rl.yaml'
    src = ROOT / 'config' / 'robot_localization' / 'rl_test_ekf_bag2.yaml'
    assert main(['import-rl', str(src), '--output', str(out)]) == 0
    return out


def _general(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(Estimator, 'merged_path', lambda self: None)


def _compare(a: Any, b: Any) -> None:
    assert a.processed == b.processed > 0
    np.testing.assert_array_equal(a.stamps_ns, b.stamps_ns)
    for f in ('probabilities', 'means', 'covariances'):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=0, atol=1e-9)
    assert a.measurement == b.measurement
    assert a.status == b.status
    assert a.rejected == b.rejected and a.corrupt == b.corrupt
    assert a.nis_count == b.nis_count and a.nis_dof == b.nis_dof
    np.testing.assert_allclose(a.nis_sum, b.nis_sum, rtol=1e-12)


def _spy(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The rows each compiled run stepped."""
    rows: list[int] = []
    real = member_run.run_rows

    def spy(*args: Any) -> tuple[int, int]:
        got = real(*args)
        rows.append(got[0])
        return got

    monkeypatch.setattr(member_run, 'run_rows', spy)
    return rows


@pytest.mark.parametrize('case', ['rl', 'rl_two_d', 'ugv'])
def test_batched_replay_equals_general(
    case: str, rl_params: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg, bag = (
        (load_config(ROOT / 'config' / 'ugv.yaml'), UGV)
        if case == 'ugv'
        else (
            parse_config({**load_params_file(rl_params), 'two_d_mode': case == 'rl_two_d'}),
            JACKAL,
        )
    )
    assert Estimator(cfg).merged_path() is not None
    rows = _spy(monkeypatch)
    batched = replay(bag, cfg)
    assert sum(rows) > 0.9 * batched.processed  # the compiled runs did (nearly) all of it
    with monkeypatch.context() as m:
        _general(m)
        general = replay(bag, cfg)
    _compare(batched, general)


def test_general_path_configurations_keep_it() -> None:
    """config/jackal.yaml: the odometry is rotated by the IMU's orientation, an orientation source:
    no topic is batchable, the general path as before."""
    assert Estimator(load_config(ROOT / 'config' / 'jackal.yaml')).merged_path() is None


def _damage(runs: list[tuple[str, Any, int, int]], est: Estimator) -> None:
    """Damaged messages in place, a few of each kind, on both topics."""
    imu = [(d, k) for t, d, k0, k1 in runs if t == '/imu/data' for k in range(k0, k1)]
    odom = [
        (d, k)
        for t, d, k0, k1 in runs
        if t == '/jackal_velocity_controller/odom'
        for k in range(k0, k1)
    ]
    col = message_type('sensor_msgs/msg/Imu').value_index()
    rng = np.random.default_rng(7)
    pick = rng.choice(len(imu), 16, replace=False).tolist()
    for i, which in zip(
        pick, ['nan', 'quat', 'zero_stamp', 'cov', 'big', 'back', 'corrupt', 'noq'] * 2
    ):
        d, k = imu[i]
        v = d.values[k]
        if which == 'nan':
            v[col['angular_velocity.y']] = np.nan
        elif which == 'quat':
            v[0:4] = (0.5, 0.5, 0.5, 0.9)
        elif which == 'zero_stamp':
            d.stamps[k] = 0
        elif which == 'cov':
            v[col['angular_velocity_covariance'] + 4] = -1.0  # not positive definite
        elif which == 'big':
            v[col['linear_acceleration.z']] = 2e9
        elif which == 'back':
            d.stamps[k] -= 10_000_000
        elif which == 'corrupt':
            d.status[k] = 1
        else:
            v[col['orientation_covariance']] = -1.0  # no orientation
    for i in rng.choice(len(odom), 4, replace=False).tolist():
        d, k = odom[i]
        d.values[k, :] = np.where(np.arange(d.values.shape[1]) % 7 == 3, np.inf, d.values[k])


def _flatten(items: list[Processed | StepBatch]) -> tuple[np.ndarray, ...]:
    stamps, names, probs, means, covs = [], [], [], [], []
    for p in items:
        if isinstance(p, StepBatch):
            stamps += p.stamps_ns.tolist()
            names += p.names
            probs += list(p.probabilities)
            means += list(p.means)
            covs += list(p.covariances)
        else:
            stamps.append(p.stamp_ns)
            names.append(p.measurement)
            probs.append(p.probabilities)
            means.append(p.mean)
            covs.append(p.covariance)
    return np.array(stamps), np.array(names), np.array(probs), np.array(means), np.array(covs)


def test_damaged_messages_counted_alike(rl_params: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    flat = load_params_file(rl_params)
    cfg = parse_config({**flat, 'measurement.imu0_orientation.gate': 6.0})
    probe = Estimator(cfg)
    runs = list(decoded_runs(JACKAL, probe))
    _damage(runs, probe)
    a, b = Estimator(cfg), Estimator(cfg)
    merged = a.merged_path()
    assert merged is not None
    rows = _spy(monkeypatch)
    got_a = list(merged_runs(iter(runs), merged.handle))
    got_b = [p for t, d, k0, k1 in runs for k in range(k0, k1) for p in b.handle_decoded(t, d, k)]
    assert any(isinstance(p, MixedBatch) for p in got_a) and sum(rows) > 0
    fa, fb = _flatten(got_a), _flatten(got_b)
    assert len(fa[0]) == len(fb[0]) > 10000
    np.testing.assert_array_equal(fa[0], fb[0])
    assert fa[1].tolist() == fb[1].tolist()
    for x, y in zip(fa[2:], fb[2:]):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-9)
        assert np.isfinite(x).all()
    counts_a = {n: (c.received, c.processed, dict(c.rejected)) for n, c in a.counts.items()}
    counts_b = {n: (c.received, c.processed, dict(c.rejected)) for n, c in b.counts.items()}
    assert counts_a == counts_b
    reasons = {r for _, _, rej in counts_a.values() for r in rej}
    assert {'not_finite', 'bad_orientation', 'zero_stamp', 'bad_covariance', 'corrupt'} <= reasons
    assert a.corrupt == b.corrupt == 2


@pytest.mark.parametrize(
    ('mounting', 'two_d'),
    [((0.0, 0.0, 0.0), False), ((0.1, -0.2, 1.3), False), ((0.1, -0.2, 1.3), True)],
)
def test_vectorised_readers_equal_readers(
    rl_params: Path, mounting: tuple[float, ...], two_d: bool
) -> None:
    flat = {**load_params_file(rl_params), 'two_d_mode': two_d}
    flat.update(
        {
            f'measurement.{m}.mounting_rpy': list(mounting)
            for m in ('imu0_orientation', 'imu0_angular_velocity', 'imu0_acceleration')
        }  # fmt: skip
    )
    est = Estimator(parse_config(flat))
    ugv = Estimator(load_config(ROOT / 'config' / 'ugv.yaml'))
    checked = 0
    for e, bag in ((est, JACKAL), (ugv, UGV)):
        runs = list(decoded_runs(bag, e))
        if e is est:
            _damage(runs, e)
        for topic, streams in e.streams.items():
            ds = {id(d): d for t, d, _, _ in runs if t == topic}
            for s in streams:
                read = batch_reader(s.reader)
                if read is None:
                    continue
                for d in ds.values():
                    Z, R, ok = read(d.values)
                    for k in range(len(d.values)):
                        try:
                            z, Rk = s.reader.read(d.values[k])
                        except BadMessage:
                            assert not ok[k]
                            continue
                        if not ok[k]:  # left to the reader: no orientation to remove gravity with
                            assert topic == '/imu/data' and d.values[k, OCOV] == -1.0
                            continue
                        np.testing.assert_allclose(Z[k], z, rtol=0, atol=1e-12)
                        np.testing.assert_allclose(R[0 if len(R) == 1 else k], Rk, atol=1e-15)
                        checked += 1
    assert checked > 19000


def _j3(rl_params: Path) -> Any:
    """The converted file with --imm's hypotheses and an agile copy of RL's model: J = 3
    omnidirectional members, floored (bench/bench_member_path.py's configuration)."""
    out = rl_params.parent / 'jackal_rl_imm.yaml'
    src = ROOT / 'config' / 'robot_localization' / 'rl_test_ekf_bag2.yaml'
    assert main(['import-rl', str(src), '--imm', '--output', str(out)]) == 0
    flat = load_params_file(out)
    for key, value in list(flat.items()):
        if key.startswith('model.rl.'):
            flat['model.agile.' + key[len('model.rl.') :]] = value
    flat['model.agile.process_noise'] = [2.0 * v for v in flat['model.rl.process_noise']]
    flat.update({'models': ['rl', 'stationary', 'agile'], 'mode': 'floored'})
    flat.pop('mean_sojourn_times', None)
    for name in ('rl', 'stationary', 'agile'):
        flat[f'model.{name}.prior'] = 1.0 / 3
    return parse_config(flat)


def _same(got_a: list[Processed], got_b: list[Processed]) -> None:
    assert [(p.stamp_ns, p.measurement, p.status) for p in got_a] == [
        (p.stamp_ns, p.measurement, p.status) for p in got_b
    ]
    for p, q in zip(got_a, got_b):
        for f in ('probabilities', 'mean', 'covariance'):
            np.testing.assert_allclose(getattr(p, f), getattr(q, f), rtol=0, atol=1e-9)
        for f in ('nis', 'innovation', 'innovation_covariance', 'whitened'):
            x, y = getattr(p.step, f), getattr(q.step, f)
            assert (x is None) == (y is None), f
            if x is not None:
                np.testing.assert_allclose(x, y, rtol=0, atol=1e-9)


def _same_counts(a: Estimator, b: Estimator) -> None:
    counts_a = {n: (c.received, c.processed, dict(c.rejected)) for n, c in a.counts.items()}
    counts_b = {n: (c.received, c.processed, dict(c.rejected)) for n, c in b.counts.items()}
    assert counts_a == counts_b
    assert a.corrupt == b.corrupt


@pytest.mark.parametrize('path', ['rows', 'compiled'])
@pytest.mark.parametrize('j3', [False, True])
def test_per_message_member_path_equals_general(
    rl_params: Path, j3: bool, path: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The node's per-message path of EKF-member banks (MergedPath.handle_raw: one CDR message; 'rows':
    the streams' readers, its rows through the compiled run; 'compiled': the message in one compiled
    call, mm_estimator.io.member_step) gives what Estimator.handle_raw gives for every message of the
    bag, at J = 1 and J = 3; truncated buffers are counted as corrupt alike."""
    cfg = _j3(rl_params) if j3 else parse_config(load_params_file(rl_params))
    a, b = Estimator(cfg), Estimator(cfg)
    merged = a.merged_path()
    assert merged is not None and set(merged.topic_streams) == set(a.topic_types)
    assert set(merged.compiled) == set(a.topic_types)
    if path == 'rows':
        merged.compiled.clear()
    msgs = [
        (c.topics[k], raw)
        for c in stream_batches(JACKAL, a.topic_types)
        for k, raw in zip(c.topic.tolist(), c.raws)
    ]
    for i in range(500, len(msgs), 997):  # a few truncated buffers
        msgs[i] = (msgs[i][0], msgs[i][1][:40])
    rows = _spy(monkeypatch)
    got_a: list[Processed] = []
    got_b: list[Processed] = []
    fast = 0
    for topic, raw in msgs:
        got_a += merged.handle_raw(topic, raw)
        got_b += b.handle_raw(topic, raw)
        fast += path == 'compiled' and merged.compiled[topic].code == FAST
    assert len(got_a) > 10000
    if path == 'rows':
        assert sum(rows) > 0.9 * len(got_a)  # the compiled runs did them
    else:
        assert fast > 0.99 * len(msgs) and not rows  # one compiled call a message did them
    _same(got_a, got_b)
    _same_counts(a, b)
    assert a.corrupt > 5


def test_per_message_member_path_damaged(rl_params: Path) -> None:
    """The same with damaged messages (test_damaged_messages_counted_alike's), one message a call."""
    cfg = _j3(rl_params)
    probe = Estimator(cfg)
    runs = list(decoded_runs(JACKAL, probe))
    _damage(runs, probe)
    a, b = Estimator(cfg), Estimator(cfg)
    merged = a.merged_path()
    assert merged is not None
    got_a = [
        p for t, d, k0, k1 in runs for k in range(k0, k1) for p in merged.handle_decoded(t, d, k)
    ]
    got_b = [p for t, d, k0, k1 in runs for k in range(k0, k1) for p in b.handle_decoded(t, d, k)]
    assert len(got_a) > 10000
    _same(got_a, got_b)
    _same_counts(a, b)
    reasons = {r for c in a.counts.values() for r in c.rejected}
    assert {'not_finite', 'bad_orientation', 'zero_stamp', 'bad_covariance', 'corrupt'} <= reasons
