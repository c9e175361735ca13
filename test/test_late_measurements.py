"""Late measurements: a bounded history of the bank's states; a late one rolls back and re-applies, so
the estimates equal those of replaying the bag in stamp order."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mm_estimator.config.node_options import node_options
from mm_estimator.config.params import ConfigError, load_params_file, parse_config
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import stream_sorted
from mm_estimator.io.cdr import decode

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / 'bags' / 'two_sensors'


def messages(cfg, bag=BAG):
    """[(stamp, order, topic, decoded, k)] of the bag's configured topics in stamp order."""
    est = Estimator(cfg)
    items = [it for chunk in stream_sorted(bag, est.topic_types) for it in chunk]
    by_topic: dict[str, list[bytes]] = {}
    where = []
    for _, _, topic, raw in items:
        where.append(len(by_topic.setdefault(topic, [])))
        by_topic[topic].append(raw)
    decoded = {t: decode(est.topic_types[t], raws) for t, raws in by_topic.items()}
    return [(s, o, t, decoded[t], k) for (s, o, t, _), k in zip(items, where)]


def run(est, msgs):
    """The last estimate published for each (stamp, measurement)."""
    out = {}
    for _, _, topic, d, k in msgs:
        for p in est.handle_decoded(topic, d, k):
            out[(p.stamp_ns, p.measurement)] = p
    return out


def assert_same(got, want):
    assert got.keys() == want.keys()
    for key, p in want.items():
        q = got[key]
        np.testing.assert_allclose(q.probabilities, p.probabilities, rtol=0, atol=1e-9)
        np.testing.assert_allclose(q.mean, p.mean, rtol=0, atol=1e-9)
        np.testing.assert_allclose(q.covariance, p.covariance, rtol=0, atol=1e-9)


def delayed(msgs, delay_ns):
    """The messages in the order they arrive when each is delayed by delay_ns(topic, stamp)."""
    return sorted(msgs, key=lambda m: (m[0] + delay_ns(m[2], m[0]), m[1]))


def test_gnss_delayed_by_200_ms_gives_the_replay_estimates():
    cfg = parse_config(load_params_file(ROOT / 'config' / 'two_sensors.yaml'))
    msgs = messages(cfg)
    want = run(Estimator(cfg), msgs)
    late = delayed(msgs, lambda topic, _: 200_000_000 if topic == '/gps' else 0)
    assert late != msgs
    without = Estimator(cfg)
    run(without, late)
    assert without.counts['gps'].rejected['out_of_order'] > 50  # today: every fix lost
    est = Estimator(cfg, history_length=0.5)
    got = run(est, late)
    assert_same(got, want)
    assert est.history.rollbacks == est.counts['gps'].processed > 50
    assert sum(sum(c.rejected.values()) for c in est.counts.values()) == sum(
        sum(c.rejected.values()) for c in Estimator(cfg).counts.values()
    )
    for name, c in est.counts.items():
        assert c.rejected.get('out_of_order', 0) == 0, name


def test_random_per_topic_delays_give_the_replay_estimates():
    flat = load_params_file(ROOT / 'config' / 'two_sensors.yaml')
    # body velocity taken as world velocity: the orientation would be slerped between IMU messages
    # that arrived after a delayed twist, where replay in stamp order holds the last one
    flat = {k: v for k, v in flat.items() if not k.startswith('orientation_source')}
    flat.pop('measurement.wheel.rotate_by')
    flat['orientation_sources'] = []
    flat['measurement.wheel.variances'] = [0.0025, 0.0025]
    cfg = parse_config(flat)
    msgs = messages(cfg)
    want = run(Estimator(cfg), msgs)
    rng = np.random.default_rng(14)
    base = {'/gps': 250_000_000, '/wheel/odom': 40_000_000}
    jitter = {m[:3]: int(rng.integers(0, 60_000_000)) for m in msgs}
    late = sorted(msgs, key=lambda m: (m[0] + base[m[2]] + jitter[m[:3]], m[1]))
    est = Estimator(cfg, history_length=0.5)
    got = run(est, late)
    assert_same(got, want)
    assert est.history.rollbacks > 50


def test_older_than_the_history_stays_out_of_order():
    cfg = parse_config(load_params_file(ROOT / 'config' / 'two_sensors.yaml'))
    msgs = messages(cfg)
    late = delayed(msgs, lambda topic, _: 300_000_000 if topic == '/gps' else 0)
    est = Estimator(cfg, history_length=0.2, backward_jump_reset=1.0)
    run(est, late)
    fixes = len([m for m in msgs if m[2] == '/gps'])
    assert est.counts['gps'].rejected['out_of_order'] == fixes  # 300 ms late > 200 ms of history
    assert est.history.rollbacks == 0
    assert len(est.history) > 0
    horizon = est.bank.t_ns - 0.2e9
    assert all(a.t_ns >= horizon for a in est.history)


def test_history_length_must_not_exceed_backward_jump_reset():
    assert node_options({'node.history_length': 0.5}).history_length == 0.5
    with pytest.raises(ConfigError, match='history_length'):
        node_options({'node.history_length': 2.0})


def test_ekf_members_roll_back_too():
    """The jackal recording (unicycle EKF members, IMM in time) with its IMU 100 ms late."""
    flat = load_params_file(ROOT / 'config' / 'jackal.yaml')
    flat['measurements'] = ['wheel_yaw_rate', 'imu_yaw', 'gyro']
    flat = {k: v for k, v in flat.items() if not k.startswith('measurement.wheel_velocity.')}
    flat = {k: v for k, v in flat.items() if not k.startswith('orientation_source')}
    flat['orientation_sources'] = []
    cfg = parse_config(flat)
    msgs = messages(cfg, ROOT / 'bags' / 'jackal' / 'test2.bag')[:1000]
    want = run(Estimator(cfg), msgs)
    late = delayed(msgs, lambda topic, _: 100_000_000 if topic == '/imu/data' else 0)
    est = Estimator(cfg, history_length=0.3)
    assert_same(run(est, late), want)
    assert est.history.rollbacks > 50
