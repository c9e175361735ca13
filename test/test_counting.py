"""Every message of a configured topic is processed or rejected exactly once, in replay's summary and in the
node's /diagnostics: ``processed + rejected = messages``, ``rejected`` is the sum of ``rejected_by_reason``,
and a corrupt buffer is one of those reasons (``corrupt_messages`` the same number, not an extra)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from mm_estimator.config.params import load_params_file, parse_config
from mm_estimator.io.bagio import TYPESTORE, open_reader
from mm_estimator.offline.replay import replay

ROOT = Path(__file__).resolve().parents[1]
FIX = 'geometry_msgs/msg/PoseWithCovarianceStamped'


def fix_raws(n: int) -> list[bytes]:
    reader = open_reader(ROOT / 'bags' / 'maneuver')
    try:
        conns = [c for c in reader.connections if c.topic == '/fix']
        out = []
        for _, _, raw in reader.messages(connections=conns):
            out.append(bytes(raw))
            if len(out) == n:
                return out
    finally:
        reader.close()
    return out


def every_kind_of_bad(raws: list[bytes]) -> tuple[list[bytes], set[str]]:
    """The messages with one of every kind of bad message mixed in; the reasons replay meets."""
    de, ser = TYPESTORE.deserialize_cdr, TYPESTORE.serialize_cdr

    def edit(raw: bytes, path: str, value: Any) -> bytes:
        msg = de(raw, FIX)
        obj = msg
        *head, last = path.split('.')
        for name in head:
            obj = getattr(obj, name)
        setattr(obj, last, value)
        return bytes(ser(msg, FIX))

    cov = de(raws[0], FIX).pose.covariance
    out = list(raws[:30])
    out += [
        raws[30][:30],  # truncated: decoding runs past the end
        raws[31][:8],  # too short even for header.stamp
        b'\x07\x07' + raws[32][2:],  # not CDR: bad encapsulation
        b'',  # empty
        edit(raws[33], 'header.stamp.sec', 0),  # with nanosec 0 below: zero stamp
        edit(raws[34], 'header.frame_id', 'map'),
        edit(raws[35], 'pose.pose.position.x', float('nan')),
        edit(raws[36], 'pose.pose.position.y', 1e12),
        edit(raws[37], 'pose.covariance', cov * -1.0),
        edit(raws[38], 'pose.covariance', cov * 1e30),
        edit(raws[39], 'pose.pose.position.y', 1e4),  # gated out (gate 5)
    ]
    out[34] = edit(out[34], 'header.stamp.nanosec', 0)
    out += list(raws[40:])
    reasons = {
        'corrupt', 'wrong_frame', 'not_finite', 'absurd_value', 'bad_covariance',
        'absurd_covariance', 'gated', 'zero_stamp',
    }  # fmt: skip
    return out, reasons


def write_raw_bag(path: Path, raws: list[bytes]) -> None:
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection('/fix', FIX, typestore=TYPESTORE)
        for i, raw in enumerate(raws):
            w.write(conn, 1_700_000_000_000_000_000 + i * 100_000_000, raw)


def params() -> dict[str, Any]:
    flat = load_params_file(ROOT / 'config' / 'maneuver.yaml')
    flat['measurement.fix.gate'] = 5.0
    return flat


def test_replay_counts_every_message_once(tmp_path: Path) -> None:
    raws, reasons = every_kind_of_bad(fix_raws(80))
    write_raw_bag(tmp_path / 'bad', raws)
    s = replay(tmp_path / 'bad', parse_config(params())).summary()
    by_reason = s['rejected_by_reason']['fix']
    assert set(by_reason) == reasons, by_reason
    assert s['processed'] + s['rejected'] == len(raws) == 81
    assert s['rejected'] == sum(by_reason.values())
    assert s['corrupt_messages'] == by_reason['corrupt'] == 4


@pytest.mark.ros
def test_node_diagnostics_count_every_message_once() -> None:
    import rclpy
    from rclpy.logging import LoggingSeverity
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from mm_estimator.ros.node import EstimatorRuntime

    raws, reasons = every_kind_of_bad(fix_raws(80))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=220 + os.getpid() % 10)  # no DDS test's range
    node = Node(
        'mm_estimator_counting_test',
        context=ctx,
        parameter_overrides=[Parameter(k, value=v) for k, v in params().items()],
    )
    node.get_logger().set_level(LoggingSeverity.FATAL)
    try:
        rt = EstimatorRuntime(node)
        rt.declare()
        rt.configure()
        rt.activate()
        for raw in raws:
            rt.on_message('/fix', raw)
        status = next(
            s
            for s in rt.diagnostics().status
            if s.name.startswith('mm_estimator: measurement fix')
        )
        v = {kv.key: kv.value for kv in status.values}
        by_reason = {
            k[len('rejected ') :]: int(n) for k, n in v.items() if k.startswith('rejected ')
        }
        # the node also meets the message stamped before the last one (the bag is not sorted for it)
        assert set(by_reason) >= reasons, by_reason
        assert int(v['received']) == len(raws)
        assert int(v['processed']) + int(v['rejected']) == len(raws)
        assert int(v['rejected']) == sum(by_reason.values())
        assert by_reason['corrupt'] == rt.est.corrupt == 4
    finally:
        node.destroy_node()
        ctx.try_shutdown()
