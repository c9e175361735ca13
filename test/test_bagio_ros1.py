"""ROS 1 bags read natively (``stream_batches(native_ros1=True)``: a bag chunk at a time, messages decoded
in the ROS 1 serialisation by :func:`~mm_estimator.io.cdr.decode_ros1_into`) against the former route
(rosbags converts every message to CDR): the same messages in the same order, equal values, stamps,
frames and statuses, damaged messages reported alike; on test2.bag and on ROS 1 bags written here
with every registered type."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag1 import Writer as Writer1
from rosbags.typesys import Stores, get_typestore
from test_cdr import random_message

from mm_estimator.io import ros1bag
from mm_estimator.io.bagio import TYPESTORE, BagError, open_reader, stream_batches
from mm_estimator.io.cdr import BAD_STRING, OK, TRUNCATED, decode
from mm_estimator.io.message_types import MESSAGE_TYPES

ROOT = Path(__file__).resolve().parents[1]
JACKAL = ROOT / 'bags' / 'jackal' / 'test2.bag'
ROS1 = get_typestore(Stores.ROS1_NOETIC)


def both_routes(bag, types, **kw):
    """(chunks, corrupt topics) of the former route, then of the native one."""
    out = []
    for native in (False, True):
        bad: list[str] = []
        chunks = list(stream_batches(bag, types, on_corrupt=bad.append, native_ros1=native, **kw))
        out.append((chunks, bad))
    return out


def assert_same(bag, types, **kw):
    """Both routes give the same messages, in the same chunks and order, decoding to equal values."""
    (a, bad_a), (b, bad_b) = both_routes(bag, types, **kw)
    assert bad_a == bad_b
    assert len(a) == len(b)
    count = 0
    for x, y in zip(a, b):
        assert not x.ros1 and y.ros1
        assert x.topics == y.topics
        np.testing.assert_array_equal(x.stamps, y.stamps)
        np.testing.assert_array_equal(x.order, y.order)
        np.testing.assert_array_equal(x.topic, y.topic)
        for k in np.unique(x.topic).tolist():
            sel = np.flatnonzero(x.topic == k).tolist()
            t = types[x.topics[k]]
            dx = decode(t, [x.raws[i] for i in sel])
            dy = decode(t, [y.raws[i] for i in sel], ros1=True)
            np.testing.assert_array_equal(dx.values, dy.values)
            np.testing.assert_array_equal(dx.stamps, dy.stamps)
            np.testing.assert_array_equal(dx.status, dy.status)
            assert (dx.status == OK).all()
            for i in range(len(sel)):
                assert dx.frame_id(i) == dy.frame_id(i)
                assert dx.child_frame_id(i) == dy.child_frame_id(i)
            count += len(sel)
    return count, bad_a


def test_test2_bag_read_natively_equals_the_conversion():
    reader = open_reader(JACKAL)
    types = {c.topic: c.msgtype for c in reader.connections if c.msgtype in MESSAGE_TYPES}
    chunks = len(reader.readers[0].chunks)
    reader.close()
    assert set(types.values()) >= {'sensor_msgs/msg/Imu', 'nav_msgs/msg/Odometry'}
    assert chunks > 1
    count, bad = assert_same(JACKAL, types)
    assert count == 6121 and bad == []
    # smaller chunks of the merge than the bag's chunks: cut alike
    assert assert_same(JACKAL, types, chunk=500)[0] == 6121


def ros1_raw(type_name, rng, frame):
    """A random message of a registered type in the ROS 1 serialisation (rosbags' conversion of its CDR)."""
    msg = random_message(type_name, rng, frame)
    return bytes(TYPESTORE.cdr_to_ros1(TYPESTORE.serialize_cdr(msg, type_name), type_name))


def write_ros1(path, rng, n=40, compression=None, damage=False, threshold=3000):
    """A ROS 1 bag of every registered type (one topic each), small chunks, log times out of stamp
    order and written out of log order (so the index goes back and forth between chunks); with ``damage`` some messages one byte
    short, one byte long, or shorter than a header.  Returns the topics and the damaged (topic, i)."""
    types = {f'/t{i}': t for i, t in enumerate(sorted(MESSAGE_TYPES))}
    damaged = []
    w = Writer1(path)
    if compression is not None:
        w.set_compression(compression)
    w.chunk_threshold = threshold
    with w:
        conns = {topic: w.add_connection(topic, t, typestore=ROS1) for topic, t in types.items()}
        items = []
        for topic, t in types.items():
            for i in range(n):
                raw = ros1_raw(t, rng, 'f' * int(rng.integers(0, 9)))
                if damage and i % 13 == 5:
                    kind = i // 13 % 3
                    raw = (raw[:-1], raw + b'\x00', raw[:10])[kind]
                    damaged.append((topic, i))
                log = 10**9 + 10**7 * i + int(rng.integers(-3, 4)) * 10**7
                written = log + int(rng.integers(-5, 6)) * 10**7  # written out of log order
                items.append((written, log, topic, raw))
        for _, log, topic, raw in sorted(items, key=lambda it: it[0]):
            w.write(conns[topic], log, raw)
    return types, damaged


@pytest.mark.parametrize(
    'compression',
    [None, Writer1.CompressionFormat.BZ2, Writer1.CompressionFormat.LZ4],
    ids=['none', 'bz2', 'lz4'],
)
def test_a_written_ros1_bag_of_every_type(tmp_path, compression):
    rng = np.random.default_rng(7)
    bag = tmp_path / 'all.bag'
    types, _ = write_ros1(bag, rng, compression=compression)
    with Reader1(bag) as r:
        assert len(r.chunks) > 5
    count, bad = assert_same(bag, types, chunk=64)
    assert count == 40 * len(types) and bad == []


def test_damaged_messages_are_reported_alike(tmp_path):
    rng = np.random.default_rng(11)
    bag = tmp_path / 'damaged.bag'
    types, damaged = write_ros1(bag, rng, compression=Writer1.CompressionFormat.BZ2, damage=True)
    count, bad = assert_same(bag, types, chunk=64)
    assert len(bad) == len(damaged) and sorted(bad) == sorted(t for t, _ in damaged)
    assert count == 40 * len(types) - len(damaged)


def test_the_ros1_decoder_rejects_short_buffers_with_a_reason():
    rng = np.random.default_rng(3)
    raw = ros1_raw('nav_msgs/msg/Odometry', rng, 'odom')
    cdr = TYPESTORE.ros1_to_cdr(raw, 'nav_msgs/msg/Odometry')
    d = decode(
        'nav_msgs/msg/Odometry', [raw, raw[:-1], raw[:11], raw[:18], raw + b'\x00'], ros1=True
    )
    assert d.status.tolist() == [OK, TRUNCATED, TRUNCATED, BAD_STRING, OK]
    ref = decode('nav_msgs/msg/Odometry', [cdr])
    np.testing.assert_array_equal(d.values[0], ref.values[0])
    np.testing.assert_array_equal(d.values[4], ref.values[0])
    assert d.frame_id(0) == 'odom' and d.child_frame_id(0) == ref.child_frame_id(0)


def overwrite_and_read(bag, types, at, data):
    """``data`` written over the bag's bytes at ``at``: a BagError on both routes."""
    raw = bytearray(bag.read_bytes())
    raw[at : at + len(data)] = data
    bag.write_bytes(bytes(raw))
    for native in (False, True):
        with pytest.raises(BagError, match='is corrupt: reading stopped after'):
            list(stream_batches(bag, types, native_ros1=native))


def test_a_corrupt_chunk_is_a_bag_error_on_both_routes(tmp_path):
    rng = np.random.default_rng(5)
    bag = tmp_path / 'corrupt.bag'
    types, _ = write_ros1(bag, rng, compression=Writer1.CompressionFormat.BZ2)
    with Reader1(bag) as r:
        chunk = sorted(r.chunks.values(), key=lambda c: c.datapos)[2]
    overwrite_and_read(bag, types, chunk.datapos + chunk.datasize // 2, bytes(16))


def test_a_record_that_is_not_a_message_is_a_bag_error(tmp_path):
    rng = np.random.default_rng(9)
    bag = tmp_path / 'records.bag'
    types, _ = write_ros1(bag, rng)  # uncompressed: the records are in the file as they are
    with Reader1(bag) as r:
        entry = r.indexes[r.connections[0].id][3]
        at = r.chunks[entry.chunk_pos].datapos + entry.offset
    # a header length past the chunk's end
    overwrite_and_read(bag, types, at, (10**6).to_bytes(4, 'little'))


def test_chunk_runs_with_and_without_the_decompression_thread(tmp_path):
    rng = np.random.default_rng(13)
    bag = tmp_path / 'runs.bag'
    write_ros1(bag, rng, compression=Writer1.CompressionFormat.BZ2)
    with Reader1(bag) as r:
        conns = r.connections[::2]
        a = list(ros1bag.chunk_runs(r, conns))
        b = list(ros1bag.chunk_runs(r, conns, prefetch=False))
        assert len(a) == len(b) > len(r.chunks)  # the index goes back and forth between chunks
        for x, y in zip(a, b):
            assert x.data == y.data
            for f in ('conn', 'starts', 'ends'):
                np.testing.assert_array_equal(getattr(x, f), getattr(y, f))
        # every message of the connections, in rosbags' own order, with its bytes
        got = [(conns[k].id, x.data[s:e]) for x in a for k, s, e in zip(x.conn, x.starts, x.ends)]
        assert got == [(c.id, bytes(raw)) for c, _, raw in r.messages(connections=conns)]
        runs = ros1bag.chunk_runs(r, conns)
        next(runs)
        runs.close()  # left early: the thread and the file are let go
