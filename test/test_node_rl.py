"""robot_localization's Jackal test file, converted by import-rl, in the live node: test2.bag played into the
node gives replay's numbers to 1e-9.

test2.bag's odometry is logged up to 16 ms after IMU messages stamped later (776 of its 6121 messages
arrive after one stamped later), so the node, which sees arrival order, must apply them in stamp order as
replay does: import-rl sets ``node.history_length`` to one period of RL's timer, 1 / ``frequency`` = 20 ms
(:func:`~mm_estimator.offline.import_rl.lag_window`), and the node rolls the bank back for each late one.

* in process: the bag's messages in log order through an Estimator with the converted file's history give,
  for every stamp, replay's estimate (bit for bit here);
* over DDS: the bag played into the node process (at 4x, reliable QoS as test_node_bags.py plays it);
  every stamp's last output (``node.publish_reapplied``) equals replay's to 1e-9.  The node publishes per
  measurement here (``output.publish_on:=measurement``; the converted file says ``rate``, whose ticks are
  on the node's clock), and its history is 0.5 s: a margin for what the transport and the executor may
  reorder at 4x on a loaded machine beyond the bag's own 16 ms (the in-process test shows that the
  converted 20 ms is enough for the bag's order); its subscriptions' depth, and the player's, is 20000
  (more than the bag's 6121 messages) instead of the converted queue_size 10: a burst from a player
  behind schedule overflowed 10 (CI saw 36 of 12243 measurements lost so), and a node slowed by a loaded
  machine fell more than 1000 messages behind the player at 4x (reliable KEEP_LAST histories drop their
  oldest sample when full: 380 and 1460 measurements lost so, at load 4-5).

Domain: ROS_DOMAIN_ID 62 + pid % 40 (dds_env).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_node_helpers import ROOT, RosHarness, dds_env
from test_node_late import assert_like_replay, run_delayed

from mm_estimator.config.node_options import node_options
from mm_estimator.config.params import load_config, load_params_file, params_text
from mm_estimator.estimator.routing import Estimator
from mm_estimator.io.bagio import open_reader
from mm_estimator.offline.replay import replay

BAG = ROOT / 'bags' / 'jackal' / 'test2.bag'
RL_FILE = ROOT / 'config' / 'robot_localization' / 'rl_test_ekf_bag2.yaml'


@pytest.fixture(scope='module')
def converted(tmp_path_factory: pytest.TempPathFactory):
    """(params file written as import-rl writes it, its flat parameters, the config, replay of test2.bag)."""
    path = tmp_path_factory.mktemp('rl') / 'jackal_rl.yaml'
    assert main_import(path) == 0
    cfg = load_config(path)
    return path, load_params_file(path), cfg, replay(BAG, cfg)


def main_import(path: Path) -> int:
    from mm_estimator.cli.main import main

    return main(['import-rl', str(RL_FILE), '--output', str(path)])


def last_per_stamp(stamps, means, covs):
    return {int(s): (m, c) for s, m, c in zip(stamps, means, covs)}


def test_converted_file_sets_one_timer_period_of_history(converted):
    path, flat, cfg, _ = converted  # flat: the file as written
    assert cfg.output.rate == 50.0  # RL's frequency
    assert node_options(flat).history_length == pytest.approx(1 / 50.0)


def test_log_order_with_the_converted_history_equals_replay(converted):
    path, flat, cfg, ref = converted
    opts = node_options(flat)
    est = Estimator(cfg, backward_jump_reset=opts.backward_jump_reset,
                    history_length=opts.history_length)  # fmt: skip
    reader = open_reader(BAG)
    got = {}
    late = 0
    newest = 0
    try:
        conns = [c for c in reader.connections if c.topic in est.topic_types]
        for conn, _, raw in reader.messages(connections=conns):  # log (arrival) order
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            late += stamp < newest
            newest = max(newest, stamp)
            for p in est.handle(conn.topic, msg):
                got[p.stamp_ns] = (p.mean, p.covariance)
    finally:
        reader.close()
    assert late == 776 and est.history.rollbacks == late  # each late one rolled back, none refused
    assert not any(c.rejected for c in est.counts.values()), est.counts
    want = last_per_stamp(ref.stamps_ns, ref.means, ref.covariances)
    assert sorted(got) == sorted(want)
    for s, (m, c) in want.items():
        np.testing.assert_allclose(got[s][0], m, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got[s][1], c, rtol=0, atol=1e-9)
    # without the history the same order refuses the late ones
    plain = Estimator(cfg)
    reader = open_reader(BAG)
    try:
        conns = [c for c in reader.connections if c.topic in plain.topic_types]
        for conn, _, raw in reader.messages(connections=conns):
            plain.handle(conn.topic, reader.deserialize(raw, conn.msgtype))
    finally:
        reader.close()
    assert plain.counts['odom0_twist'].rejected['out_of_order'] > 0


@pytest.fixture(scope='module')
def env() -> dict[str, str]:
    return dds_env(62)


@pytest.fixture(scope='module')
def ros(env: dict[str, str]):
    harness = RosHarness(env, 'mm_estimator_test_rl')
    yield harness
    harness.close()


def two_d_file(path: Path, tmp_path: Path) -> Path:
    """The converted file with ``two_d_mode: true`` (RL's forceTwoD; planar outputs)."""
    flat = load_params_file(path)
    flat['two_d_mode'] = True
    out = tmp_path / 'jackal_rl_2d.yaml'
    out.write_text(params_text(flat))
    return out


@pytest.mark.ros
@pytest.mark.parametrize('two_d', [False, True], ids=['3d', 'two_d_mode'])
def test_jackal_bag_into_node_with_converted_file_equals_replay(
    ros, env, tmp_path, converted, two_d
):
    """Every stamp's last output equals replay's (state, covariance, probabilities, odometry's 85 doubles)
    to 1e-9; with two_d_mode the odometry's z, roll, pitch are exactly 0."""
    path, _, cfg, ref = converted
    if two_d:
        path = two_d_file(path, tmp_path)
        cfg = load_config(path)
        assert cfg.two_d_mode
        ref = replay(BAG, cfg)
    n = len(ref.stamps_ns)
    topics = sorted({m.topic for m in cfg.measurements})
    tf: list = []
    sub = None
    if two_d:  # and the TF it publishes (odom -> base_link)
        from test_node_nav2 import tf_type

        tf, sub = ros.collect(tf_type(), '/tf', 50000, convert=transforms)
    try:
        got, statuses, summary = run_delayed(
            ros, env, tmp_path, BAG, cfg, n,
            ['-p', 'node.publish_reapplied:=true', '-p', 'output.publish_on:=measurement',
             '-p', 'node.history_length:=0.5', '-p', f'output.publish_tf:={str(two_d).lower()}',
             '-p', 'node.qos.depth:=20000'],
            ['--depth', '20000'], params=path, rate=4.0, topics=topics,
        )  # fmt: skip
    finally:
        if sub is not None:
            ros.node.destroy_subscription(sub)
    assert not any('rejected out_of_order' in s for s in map(str, statuses.values())), statuses
    assert len(got['stamps']) >= n, (len(got['stamps']), n, summary)
    assert_like_replay(got, ref, n, cfg)
    if two_d:  # position z and the quaternion's x, y
        assert not np.abs(got['odometry'][:, [2, 3, 4]]).any()
        rows = [r for batch in tf for r in batch]
        assert len(rows) > 100, len(rows)
        odom: dict[int, list[np.ndarray]] = {}
        for t, o in zip(got['stamps'].tolist(), got['odometry']):  # every output published at t
            odom.setdefault(int(t), []).append(o[:2])
        for stamp, x, y, z, qx, qy in rows:  # TF is one of the node's odometry poses, in the plane
            assert z == 0.0 and qx == 0.0 and qy == 0.0
            assert min(np.abs(np.subtract((x, y), o)).max() for o in odom[stamp]) < 1e-9


def transforms(msg) -> list[tuple[int, float, float, float, float, float]]:
    """(stamp, x, y, z, qx, qy) of each odom -> base_link transform of a TFMessage."""
    out = []
    for ts in msg.transforms:
        t, q = ts.transform.translation, ts.transform.rotation
        stamp = ts.header.stamp.sec * 1_000_000_000 + ts.header.stamp.nanosec
        out.append((stamp, t.x, t.y, t.z, q.x, q.y))
    return out
