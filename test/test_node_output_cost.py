"""What the node does per message besides the estimator, in-process (bench/bench_nav2.py measures the cost).

* A log line throttled by the node is decided before rclpy is called (rclpy identifies its caller
  first, milliseconds a line): at most one per period per call site, the others counted.
* An output topic without a matched subscription is neither encoded nor published; one with a
  subscription gets the bytes it got before (the same as with every topic subscribed).
* /tf without a subscriber: nothing published, counted; with one, published.
* The member path's NIS and whitened innovations fed in batches (WindowFeed) leave the windows as
  one add per measurement does.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_raw_step import _messages

from mm_estimator.config.params import load_params_file

ROOT = Path(__file__).resolve().parents[1]


def test_throttle_logs_once_per_period_per_key(monkeypatch: pytest.MonkeyPatch) -> None:
    from mm_estimator.ros import node as node_module

    now = [1_000_000_000]
    monkeypatch.setattr(node_module.time, 'monotonic_ns', lambda: now[0])
    throttle = node_module.Throttle(5.0)
    assert throttle('a') and throttle('b')
    assert not throttle('a') and not throttle('b')
    now[0] += 4_999_999_999
    assert not throttle('a')
    now[0] += 1
    assert throttle('a') and throttle('b')  # 5 s after each was logged
    assert not throttle('a') and throttle.suppressed == 4


def test_window_feed_equals_one_add_per_measurement() -> None:
    """Measurements of two sizes and names interleaved, a NaN, more than one batch and a window
    shorter than a batch: the NIS window and the whiteness rings equal those of single adds."""
    from mm_estimator.core.monitor import WhitenessMonitor
    from mm_estimator.ros.diagnostics import NisWindow, WindowFeed

    rng = np.random.default_rng(7)
    J = 3
    one, many = NisWindow(J, 50), NisWindow(J, 50)
    w_one, w_many = (WhitenessMonitor(['a', 'b', 'c'], window=40) for _ in range(2))
    feed = WindowFeed(many, w_many, size=16)
    for k in range(300):
        name, m = ('imu', 1) if k % 3 else ('gnss', 2)
        nis, w = rng.normal(size=J) ** 2, rng.normal(size=(J, m))
        if k == 123:
            w[1, 0] = np.nan
        one.add(nis, m)
        w_one.add_whitened(name, w)
        feed.add(name, nis, w)
        nis[:] = -1.0  # the caller's buffers are reused: the feed keeps copies
        w[:] = -1.0
        if k % 37 == 0:
            feed.flush()
    feed.flush()
    np.testing.assert_array_equal(one.values, many.values)
    np.testing.assert_array_equal(one.dof, many.dof)
    assert one.count == many.count == 300
    for name in ('imu', 'gnss'):
        np.testing.assert_array_equal(w_one.rings[name].buf, w_many.rings[name].buf)
        assert w_one.rings[name].count == w_many.rings[name].count
    assert w_one.rejected == w_many.rejected == 1


class Recorder:
    """Stands in for an rclpy Publisher: keeps what is published; ``subscribers`` matched."""

    def __init__(self, subscribers: int) -> None:
        self.subscribers = subscribers
        self.data: list[bytes] = []

    def publish(self, data: bytes) -> None:
        assert type(data) is bytes
        self.data.append(data)

    def get_subscription_count(self) -> int:
        return self.subscribers


def _published(
    params: dict[str, Any], raws: list[bytes], subscribed: set[str], compiled: bool
) -> dict[str, list[bytes]]:
    import rclpy
    from rclpy.logging import LoggingSeverity
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from mm_estimator.io.raw_step import KEYS
    from mm_estimator.ros.node import EstimatorRuntime

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=150 + os.getpid() % 50)
    node = Node(
        'mm_estimator_output_cost_test',
        context=ctx,
        parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
    )
    node.get_logger().set_level(LoggingSeverity.FATAL)
    try:
        rt = EstimatorRuntime(node)
        rt.declare()
        rt.configure()
        rt.activate()
        if not compiled:
            rt.raw_paths = {}
        recorders = {key: Recorder(int(key in subscribed)) for key in rt.publishers}
        rt.publishers = dict(recorders)
        rt.contract_publishers = [recorders[k] for k in KEYS]
        for raw in raws:
            rt.on_message('/fix', raw)
        assert rt.est is not None and rt.est.counts['fix'].processed > 100
        return {k: r.data for k, r in recorders.items()}
    finally:
        node.destroy_node()
        ctx.try_shutdown()


@pytest.mark.ros
@pytest.mark.parametrize('compiled', [True, False], ids=['compiled-path', 'general-path'])
def test_outputs_go_only_to_topics_with_subscribers(compiled: bool) -> None:
    params = load_params_file(ROOT / 'config' / 'maneuver.yaml')
    raws = _messages(ROOT / 'bags' / 'maneuver', '/fix')[:300]
    every = _published(
        params, raws, {'model_probabilities', 'state', 'covariance', 'odometry'}, compiled
    )
    some = _published(params, raws, {'odometry', 'state'}, compiled)
    none = _published(params, raws, set(), compiled)
    assert all(len(v) > 100 for v in every.values())
    assert some['odometry'] == every['odometry'] and some['state'] == every['state']
    assert some['model_probabilities'] == some['covariance'] == []
    assert all(v == [] for v in none.values())


@pytest.mark.ros
def test_tf_is_published_only_while_tf_has_a_subscriber() -> None:
    import rclpy
    from rclpy.logging import LoggingSeverity
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from mm_estimator.ros.node import EstimatorRuntime
    from mm_estimator.ros.tf import TF_QOS, tf_message_type

    tf_type = tf_message_type()
    if tf_type is None:
        pytest.skip('tf2_msgs is not installed (make tf2-msgs)')
    params = load_params_file(ROOT / 'config' / 'maneuver.yaml')
    params['output.publish_tf'] = True
    raws = _messages(ROOT / 'bags' / 'maneuver', '/fix')[:200]
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=150 + os.getpid() % 50)
    node = Node(
        'mm_estimator_tf_cost_test',
        context=ctx,
        parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
    )
    node.get_logger().set_level(LoggingSeverity.FATAL)
    listener = Node('tf_cost_listener', context=ctx)
    try:
        rt = EstimatorRuntime(node)
        rt.declare()
        rt.configure()
        rt.activate()
        tf = rt.tf
        assert tf is not None and tf.publisher is not None
        for raw in raws[:100]:
            rt.on_message('/fix', raw)
        assert tf.published == 0 and tf.unheard == 99  # the last estimate is still held
        listener.create_subscription(tf_type, '/tf', lambda msg: None, TF_QOS, raw=True)
        deadline = time.monotonic() + 20
        while tf.publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        for raw in raws[100:]:
            rt.on_message('/fix', raw)
        assert tf.published == 100 and tf.unheard == 99
        values = dict(tf.diagnostics())
        assert values['tf published'] == 100 and values['tf not published (no subscriber)'] == 99
    finally:
        listener.destroy_node()
        node.destroy_node()
        ctx.try_shutdown()
