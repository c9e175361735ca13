"""The node's compiled per-message path (io/raw_step.py) against its general path, in-process.

The same raw CDR messages (a bundled bag with faults mixed in: a truncated buffer, a big-endian one,
a zero stamp, a wrong frame, a NaN, an outlier the gate rejects, changed and invalid message
covariances, a stamp older than the last) go through the node's callback twice: with the compiled
path, and with it switched off (every message through Estimator.handle_raw).  Published bytes, counters,
the bank's state, the NIS window and the whiteness monitor must be identical; and the compiled path
must have taken most messages (else the comparison would prove nothing).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mm_estimator.config.params import load_params_file
from mm_estimator.io.bagio import TYPESTORE, open_reader

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]


class Recorder:
    """Stands in for an rclpy Publisher: keeps what is published."""

    def __init__(self) -> None:
        self.data: list[bytes] = []

    def publish(self, data: bytes) -> None:
        assert type(data) is bytes
        self.data.append(data)

    def get_subscription_count(self) -> int:
        return 1


def _messages(bag: Path, topic: str) -> list[bytes]:
    reader = open_reader(bag)
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        return [bytes(raw) for _, _, raw in reader.messages(connections=conns)]
    finally:
        reader.close()


def _with_faults(raws: list[bytes], msgtype: str) -> list[bytes]:
    """The bag's messages with faults at fixed places (seeded, deterministic)."""
    de, ser = TYPESTORE.deserialize_cdr, TYPESTORE.serialize_cdr

    def edit(raw: bytes, change: Any, little_endian: bool = True) -> bytes:
        msg = de(raw, msgtype)
        change(msg)
        return bytes(ser(msg, msgtype, little_endian=little_endian))

    def scale_cov(k: float) -> Any:
        def change(msg: Any) -> None:
            msg.pose.covariance = msg.pose.covariance * k

        return change

    def setattr_(path: str, value: Any) -> Any:
        def change(msg: Any) -> None:
            obj = msg
            *head, last = path.split('.')
            for name in head:
                obj = getattr(obj, name)
            setattr(obj, last, value)

        return change

    out = list(raws[:40])
    out.append(raws[40][:30])  # truncated
    out.append(edit(raws[41], lambda m: None, little_endian=False))  # big endian, valid
    out.append(
        edit(edit(raws[42], setattr_('header.stamp.sec', 0)), setattr_('header.stamp.nanosec', 0))
    )
    out.append(edit(raws[43], setattr_('header.frame_id', 'map')))  # wrong frame
    out.append(edit(raws[44], setattr_('pose.pose.position.x', float('nan'))))  # NaN
    out.append(edit(raws[45], setattr_('pose.pose.position.y', 1e4)))  # gated out
    out.append(raws[39])  # older than the last processed
    out += [edit(r, scale_cov(2.0)) for r in raws[46:70]]  # a new covariance, then steady
    out.append(edit(raws[70], scale_cov(-1.0)))  # not positive definite
    out += raws[71:]  # back to the first covariance
    return out


def _runtime(params: dict[str, Any], domain: int) -> tuple[Any, Any, Any]:
    import rclpy
    from rclpy.logging import LoggingSeverity
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from mm_estimator.ros.node import EstimatorRuntime

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = Node(
        'mm_estimator_raw_step_test',
        context=ctx,
        parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
    )
    node.get_logger().set_level(LoggingSeverity.FATAL)
    runtime = EstimatorRuntime(node)
    runtime.declare()
    runtime.configure()
    runtime.activate()
    recorders = {key: Recorder() for key in runtime.publishers}
    runtime.publishers = dict(recorders)
    runtime.contract_publishers = [recorders[k] for k in ('model_probabilities', 'state',
                                                          'covariance', 'odometry')]  # fmt: skip
    return ctx, node, runtime


def _run(params: dict[str, Any], raws: list[bytes], compiled: bool) -> dict[str, Any]:
    domain = 150 + os.getpid() % 50
    ctx, node, rt = _runtime(params, domain)
    try:
        assert set(rt.raw_paths) == ({'/fix'} if compiled else {'/fix'})
        if not compiled:
            rt.raw_paths = {}
        est = rt.est
        general = [0]
        handle_raw = est.handle_raw

        def counted(topic: str, raw: bytes) -> Any:
            general[0] += 1
            return handle_raw(topic, raw)

        est.handle_raw = counted
        for raw in raws:
            rt.on_message('/fix', raw)
        diag = rt.diagnostics()  # flushes the compiled path's pending windows
        counts = est.counts['fix']
        ring = rt.monitor.rings['fix']
        return {
            'published': {k: list(r.data) for k, r in rt.publishers.items()},
            'received': counts.received,
            'processed': counts.processed,
            'rejected': dict(counts.rejected),
            'corrupt': est.corrupt,
            'skipped': rt.skipped_outputs,
            'x': est.bank.x.copy(),
            'P': est.bank.P.copy(),
            'p': est.bank.probabilities.copy(),
            't': est.bank.t_ns,
            'nis': (rt.nis.values.copy(), rt.nis.dof.copy(), rt.nis.count),
            'ring': (ring.buf.copy(), ring.count, rt.monitor.rejected),
            'diag': [  # the age of the last message is the wall clock's, not the estimator's
                (s.name, [(v.key, v.value) for v in s.values if not v.key.startswith('age of')])
                for s in diag.status
            ],
            'general': general[0],
        }
    finally:
        node.destroy_node()
        ctx.try_shutdown()


@pytest.mark.parametrize('scaled', [False, True], ids=['', 'noise-scales'])
@pytest.mark.parametrize('config', ['maneuver', 'maneuver_imm'])
def test_compiled_node_path_equals_the_general_path(config: str, scaled: bool) -> None:
    params = load_params_file(ROOT / 'config' / f'{config}.yaml')
    params['measurement.fix.gate'] = 5.0
    if scaled:  # measurement-fault hypotheses: model j takes s_j R (issue 22)
        params['model.ct_left.measurement_noise_scale.fix'] = 25.0
        params['model.ct_right.measurement_noise_scale.fix'] = 0.5
    raws = _with_faults(
        _messages(ROOT / 'bags' / 'maneuver', '/fix'), params['measurement.fix.type']
    )
    fast = _run(params, raws, compiled=True)
    slow = _run(params, raws, compiled=False)
    # every fault was met, and counted alike
    assert slow['corrupt'] == 1
    for reason in ('zero_stamp', 'wrong_frame', 'not_finite', 'gated', 'out_of_order',
                   'bad_covariance'):  # fmt: skip
        assert slow['rejected'].get(reason, 0) >= 1, (reason, slow['rejected'])
    assert slow['general'] == len(raws)
    # the compiled path took all but the unusual messages
    assert fast['general'] <= 20, fast['general']
    assert fast['processed'] == slow['processed'] > len(raws) - 20
    for key in ('received', 'processed', 'rejected', 'corrupt', 'skipped', 't', 'diag'):
        assert fast[key] == slow[key], key
    assert fast['published'].keys() == slow['published'].keys()
    for key, data in slow['published'].items():
        assert len(fast['published'][key]) == len(data) == slow['processed'], key
        assert fast['published'][key] == data, key  # byte for byte
    for key in ('x', 'P', 'p'):
        np.testing.assert_array_equal(fast[key], slow[key])
    for a, b in zip(fast['nis'] + fast['ring'], slow['nis'] + slow['ring']):
        np.testing.assert_array_equal(a, b)


def test_a_late_measurement_enters_the_windows_once() -> None:
    """With a history, a late message rolls the bank back and re-applies the later ones: the NIS window
    and the whiteness monitor get each measurement once (re-applied steps are not new data)."""
    params = load_params_file(ROOT / 'config' / 'maneuver.yaml')
    params['node.history_length'] = 1.0
    raws = _messages(ROOT / 'bags' / 'maneuver', '/fix')[:60]
    order = raws[:50] + [raws[52], raws[53], raws[50], raws[51]] + raws[54:]
    ctx, node, rt = _runtime(params, 150 + os.getpid() % 50)
    try:
        assert rt.raw_paths == {}  # a history: the general path
        for raw in order:
            rt.on_message('/fix', raw)
        est = rt.est
        assert est.history.rollbacks == 2 and est.history.reapplied == 4
        assert est.counts['fix'].processed == 60
        # the first message initialises the filters (no innovation); each of the others once
        assert rt.nis.count == 59
        assert rt.monitor.rings['fix'].count == 59
    finally:
        node.destroy_node()
        ctx.try_shutdown()


@pytest.mark.parametrize('K', [1, 5, 7, 23])
def test_batched_window_feeds_equal_one_at_a_time(K: int) -> None:
    """NisWindow.add_many and WhitenessMonitor.add_whitened_many (the compiled path's batches) leave
    the windows as K single adds would, also when a batch is longer than the window and holds NaN."""
    from mm_estimator.core.monitor import WhitenessMonitor
    from mm_estimator.ros.diagnostics import NisWindow

    rng = np.random.default_rng(K)
    J, m, size = 3, 2, 6
    one, many = NisWindow(J, size), NisWindow(J, size)
    w_one, w_many = (WhitenessMonitor(['a', 'b', 'c'], window=20) for _ in range(2))
    for _ in range(4):
        nis = rng.normal(size=(K, J))
        W = rng.normal(size=(K * 5, J, m))
        W[rng.integers(0, K * 5)] = np.nan
        for row in nis:
            one.add(row, m)
        many.add_many(nis, m)
        for w in W:
            w_one.add_whitened('fix', w)
        w_many.add_whitened_many('fix', W)
        np.testing.assert_array_equal(one.values, many.values)
        np.testing.assert_array_equal(one.dof, many.dof)
        assert one.count == many.count
        ring_one, ring_many = w_one.rings['fix'], w_many.rings['fix']
        np.testing.assert_array_equal(ring_one.buf, ring_many.buf)
        assert ring_one.count == ring_many.count and w_one.rejected == w_many.rejected
